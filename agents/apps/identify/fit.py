"""Fit a plant's physical parameters to recordings: nonlinear least squares on the simulation error.

Method (docs/identification.md has the why): **simulation error** (output error). For parameters
θ and the initial true levels x0 of each stretch of a recording, the model
(:func:`agents.kernels.identify.simulate`, the plant kernel itself) is run open loop over the
stretch with the voltage the plant side applied (``u_applied_v``,
:func:`agents.apps.identify.recording.fit_input`); the residuals are y_sim,k − m_k for both tanks
at every sample k of the estimation part, and ``scipy.optimize.least_squares`` (trust-region
reflective, bounds, finite-difference Jacobian) minimises their sum of squares. With white sensor
noise this is the maximum-likelihood estimate and is unbiased; one-step-ahead prediction at
Ts = 0.1 s would compare level changes of ~0.001 cm per sample with 0.05 cm of noise fed through
√h (errors in the regressors: biased, badly conditioned).

**Stretches.** Where the plant side cut the pump (its overflow interlock or watchdog:
:func:`agents.apps.identify.recording.cut_spans`) the recording is split: the cut span and one
sample on either side are left out (on a rig the stop's timing within a sample is not known), and
each stretch between cuts (at least ``MIN_STRETCH`` samples) has its own x0, two nuisance
parameters; θ is shared by every stretch of every recording. The last ``holdout`` fraction of each
recording is not fitted: the model is simulated through it (from each stretch's x0, or a stretch
that starts there from its first readings) and its residual RMS is the held-out fit.

Intervals: from the Jacobian J at the optimum (in the fitted coordinates), cov = s²·(JᵀJ)⁻¹ with
s² = RSS/(m − p), through an SVD: a direction of JᵀJ with a singular value below 1e-9 of the largest
is not determined by the data, and every parameter with a component > 0.05 along it gets an
infinite interval. The covariance is then scaled by max(1, held-out MS / fitted MS): model error
that the fitted part hides shows on the held-out part, and widens the intervals by it. 95 % =
±1.96·σ. A parameter whose 95 % half-width exceeds ``max_rel_ci`` of its value (Kp, s1, s2) or
``ABS_CI_LIMIT`` (dead zone, offsets) is reported **not identified**, named, with the reason.

**The dead zone** (below it the pump moves no water) changes the model only where it crosses a
voltage the input holds, so the cost is flat between those voltages and no gradient finds it: it is
fitted by its profile — for each interval between two consecutive distinct input voltages, the
other parameters fitted with the dead zone inside it — and its 95 % interval is the set of
intervals whose cost is within the likelihood-ratio bound (3.84·s²) of the best, its estimate the
middle of the best one. An input whose voltages step by δ through the dead zone identifies it to
±δ/2 (docs/identification.md has the recipe).

**Noise.** From the fitted residuals e of each tank: σ_total² = var(Δe)/2, the quantum q of the
readings, and the Gaussian part σ² = σ_total² − q²/12 (:func:`agents.kernels.identify.noise_of`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agents.apps.identify.recording import cut_spans, fit_input
from agents.core.result import Result
from agents.kernels.identify import DEFAULT_FIT, PARAMS, Physical, noise_of, physical_of, quantum_of, simulate
from agents.kernels.plant.model import PlantParams

#: 95 % half-width above which an absolute parameter is not identified (its unit).
ABS_CI_LIMIT = {"dead_zone": 0.2, "offset1": 0.2, "offset2": 0.2}
#: Bounds of the fitted coordinates: factors on the prior, or the parameter itself.
BOUNDS = {"Kp": (0.05, 20.0), "s1": (0.05, 20.0), "s2": (0.05, 20.0), "dead_zone": (0.0, 6.0),
          "offset1": (-5.0, 5.0), "offset2": (-5.0, 5.0)}
Z95 = 1.959963984540054
#: χ²(1) at 95 %: the likelihood-ratio bound of the dead zone's profile, in units of s².
CHI2_95 = 3.841458820694124
#: The shortest stretch between two pump cuts that is fitted, samples.
MIN_STRETCH = 20
#: The dead zone's profile visits at most this many intervals (thinned to quantiles beyond).
DZ_CANDIDATES = 60
METHOD = ("simulation error (output error) on the voltage the plant side applied, scipy.optimize.least_squares "
          "(trf, finite-difference Jacobian); the dead zone by its profile")


class FitError(ValueError):
    """The fit cannot be done as asked (bad --fit names, nothing to fit on)."""


@dataclass
class Stretch:
    """Samples k0..k1 (levels; inputs k0..k1-1) of recording ``rec`` simulated from one x0;
    levels k0..fit_end-1 are fitted (none when fit_end <= k0: the stretch is all held out)."""

    rec: int
    k0: int
    k1: int
    fit_end: int


@dataclass
class RecordingFit:
    """One recording through the identified model: readings y1, y2 (N+1; NaN where the pump was
    cut), x0 of its first stretch (cm), the index of the first held-out sample, residual RMS (cm) on
    the fitted part and on the held-out part (None if none); ``u``: the input the model was driven
    with (N,) V (the voltage applied); ``cuts``: the spans [k0, k1) of inputs left out."""

    recording: Result
    y1: np.ndarray
    y2: np.ndarray
    x0: tuple[float, float]
    k_holdout: int
    rms_fit_cm: tuple[float, float]
    rms_holdout_cm: tuple[float, float] | None
    y1_prior: np.ndarray | None = None
    y2_prior: np.ndarray | None = None
    u: np.ndarray | None = None
    cuts: list[tuple[int, int]] = field(default_factory=list)


@dataclass
class FitResult:
    names: tuple[str, ...]
    prior: Physical
    identified: Physical
    ci95: dict[str, float]  # 95 % half-width per fitted name, in its unit (inf: not determined)
    not_identified: dict[str, str]  # name -> why
    fits: list[RecordingFit]
    prior_params: PlantParams
    holdout: float
    n_residuals: int
    rms_cm: float  # all fitted residuals
    success: bool
    message: str
    nfev: int
    method: str = METHOD
    correlations: dict[str, float] = field(default_factory=dict)
    #: the covariance of the fitted quantities (names order; products of their units), inflated
    covariance: np.ndarray | None = None
    inflation: float = 1.0  #: the factor the covariance was scaled by (held-out MS / fitted MS, >= 1)
    #: per tank (σ_total, σ_gauss, quantum) in cm, from the residuals and the readings
    noise: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    dead_zone_range_v: tuple[float, float] | None = None  #: the dead zone's 95 % interval, V

    def value(self, name: str) -> float:
        return getattr(self.identified, name)

    def rel_ci(self, name: str) -> float:
        v = abs(self.value(name))
        return self.ci95[name] / v if v > 0 else math.inf

    @property
    def noise_std_cm(self) -> float:
        """The Gaussian sensor noise, cm: the RMS of both tanks' σ_gauss."""
        return math.sqrt((self.noise[0][1] ** 2 + self.noise[1][1] ** 2) / 2.0) if self.noise else math.nan

    @property
    def quantum_cm(self) -> float:
        """The readings' quantum, cm: tank 1's (the controlled level); 0 when not quantised."""
        return self.noise[0][2] if self.noise else 0.0


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def stretches(recordings: list[Result], U: list[np.ndarray], kh: list[int]):
    """(the stretches of every recording, the cut spans of each) (the module docstring)."""
    out, cuts = [], []
    for i, rec in enumerate(recordings):
        spans = cut_spans(rec, U[i])
        cuts.append(spans)
        n = rec.n_samples
        a = 0
        for k0, k1 in spans + [(n + 1, n + 1)]:
            b = max(k0 - 1, a)  # levels a..b: one sample before the cut left out
            if b - a >= MIN_STRETCH:
                out.append(Stretch(i, a, b, min(b + 1, kh[i])))
            a = min(k1 + 1, n)  # one sample after it too
    return out, cuts


class _Problem:
    """The least-squares problem of :func:`fit`: θ (``names``, the others at ``base``) and the x0 of
    every fitted stretch; residuals over the fitted parts."""

    def __init__(self, recordings, prior, names, base, p0, substeps, holdout):
        self.recs, self.prior, self.names, self.base, self.p0, self.sub = recordings, prior, names, base, p0, substeps
        self.U = [fit_input(r) for r in recordings]  # the voltage the plant side applied
        self.M1 = [r.h1_cm for r in recordings]  # the levels as read
        self.M2 = [r.h2_cm for r in recordings]
        self.kh = [max(2, int(math.floor((1.0 - holdout) * (r.n_samples + 1)))) for r in recordings]
        self.st, self.cuts = stretches(recordings, self.U, self.kh)
        self.fitted = [s for s in self.st if s.fit_end > s.k0 + 1]
        self.Ul = [u.tolist() for u in self.U]

    def physical(self, x, base=None) -> Physical:
        vals = (base or self.base)._asdict()
        for j, nm in enumerate(self.names):
            vals[nm] = float(x[j]) * getattr(self.p0, nm) if PARAMS[nm].relative else float(x[j])
        return Physical(**vals)  # plain floats: the plant kernel's fast path

    def x0s(self, x) -> list[tuple[float, float]]:
        n = len(self.names)
        return [(float(x[n + 2 * j]), float(x[n + 2 * j + 1])) for j in range(len(self.fitted))]

    def sim(self, ph: Physical, s: Stretch, x0, end: int):
        """Readings (y1, y2) of stretch ``s`` from x0 up to level ``end`` (exclusive)."""
        rec = self.recs[s.rec]
        return simulate(ph, self.prior, self.Ul[s.rec][s.k0:end - 1], rec.ts_s, x0, self.sub)

    def parts(self, ph: Physical, x0s):
        """Per fitted stretch the residuals (e1, e2) of its fitted part (NaN where a level is missing)."""
        out = []
        for s, x0 in zip(self.fitted, x0s):
            y1, y2 = self.sim(ph, s, x0, s.fit_end)
            out.append((np.asarray(y1) - self.M1[s.rec][s.k0:s.fit_end], np.asarray(y2) - self.M2[s.rec][s.k0:s.fit_end]))
        return out

    def residuals(self, x, base=None) -> np.ndarray:
        parts = self.parts(self.physical(x, base), self.x0s(x))
        r = np.concatenate([e for pair in parts for e in pair])
        return r[np.isfinite(r)]

    def start(self, base: Physical):
        x, lo, hi = [], [], []
        for nm in self.names:
            v = getattr(base, nm)
            x.append(v / getattr(self.p0, nm) if PARAMS[nm].relative else v)
            lo.append(BOUNDS[nm][0])
            hi.append(BOUNDS[nm][1])
        for s in self.fitted:  # x0: the first readings minus the offsets in force
            r = self.recs[s.rec]
            x += [_first(r.h1_cm, s.k0) - base.offset1, _first(r.h2_cm, s.k0) - base.offset2]
            lo += [0.0, 0.0]
            hi += [self.prior.h_max_cm, self.prior.h_max_cm]
        lo, hi = np.array(lo), np.array(hi)
        return np.clip(np.array(x, dtype=np.float64), lo + 1e-9, hi - 1e-9), lo, hi


def _first(m: np.ndarray, k0: int) -> float:
    """The first finite reading from sample k0 on (cm; 0 if none)."""
    v = m[k0:]
    v = v[np.isfinite(v)]
    return max(0.0, float(v[0])) if v.size else 0.0


def _solve(pb: _Problem, base: Physical, x_init=None):
    """least_squares of ``pb`` with the unfitted parameters at ``base``; the solution."""
    # lazy: scipy.optimize costs ~0.3 s to import, and scipy is an optional extra ([identify]):
    # the module (and `twotank identify --help`) loads without it
    from scipy.optimize import least_squares

    x0, lo, hi = pb.start(base)
    if x_init is not None:
        x0 = np.clip(x_init, lo + 1e-9, hi - 1e-9)
    return least_squares(lambda x: pb.residuals(x, base), x0, bounds=(lo, hi), method="trf", x_scale="jac",
                         xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=30 * (len(x0) + 1))


def fit(recordings: list[Result], prior: PlantParams, names=DEFAULT_FIT, *, holdout: float = 0.25,
        start: Physical | None = None, max_rel_ci: float = 0.05, substeps: int = 1) -> FitResult:
    """Fit ``names`` (of :data:`PARAMS`) to ``recordings`` starting from ``prior`` (the parameters
    not fitted stay at ``start``, default the prior's: no offsets)."""
    names = tuple(names)
    _check(recordings, names, holdout)
    p0 = physical_of(prior)
    base = start or p0
    cont = tuple(n for n in names if n != "dead_zone")
    pb = _Problem(recordings, prior, cont, base, p0, substeps, holdout)
    if not pb.fitted:
        raise FitError("nothing to fit: every stretch between the pump's cuts is shorter than "
                       f"{MIN_STRETCH} samples or held out")
    dz = None
    if "dead_zone" in names:
        base, dz, sol = _dead_zone_profile(pb, base)
    else:
        sol = _solve(pb, base)
    ph = pb.physical(sol.x, base)
    m = sol.fun.size
    fits = [_recording_fit(pb, i, ph, sol.x, base) for i in range(len(recordings))]
    inflation = _inflation(fits)
    ci95, notid, corr, cov = _intervals(sol, cont, p0, ph, max_rel_ci, inflation)
    if dz is not None:
        cov = _with_dead_zone(names, dz, ci95, notid, cov, cont)
    noise = _noise(pb, ph, sol.x)
    return FitResult(names=names, prior=start or p0, identified=ph, ci95=ci95, not_identified=notid, fits=fits,
                     prior_params=prior, holdout=holdout, n_residuals=m, rms_cm=math.sqrt(float(sol.fun @ sol.fun) / m),
                     success=bool(sol.success), message=str(sol.message), nfev=int(sol.nfev), correlations=corr,
                     covariance=cov, inflation=inflation, noise=noise,
                     dead_zone_range_v=None if dz is None else (dz[0], dz[1]))


def _check(recordings, names: tuple, holdout: float) -> None:
    """FitError naming what is wrong with the arguments of :func:`fit`."""
    bad = [n for n in names if n not in PARAMS]
    if bad or not names:
        raise FitError(f"--fit: unknown parameter(s) {', '.join(bad) or '(none given)'}; known: {', '.join(PARAMS)}")
    if len(set(names)) != len(names):
        raise FitError(f"--fit: a parameter is named twice in {', '.join(names)}")
    if not 0.0 <= holdout < 0.9:
        raise FitError(f"--holdout must be in [0, 0.9), got {holdout!r}")
    if not recordings:
        raise FitError("no recording to fit")


def _dz_intervals(pb: _Problem) -> list[tuple[float, float]]:
    """The dead zone's candidate intervals (lo, hi] between consecutive distinct voltages the fitted
    parts hold (V): inside one, the model is the same whatever the dead zone's value."""
    v = np.unique(np.concatenate([pb.U[s.rec][s.k0:s.fit_end - 1] for s in pb.fitted]))
    v = v[(v > 0.0) & (v <= BOUNDS["dead_zone"][1])]
    if v.size > DZ_CANDIDATES:
        v = np.unique(np.quantile(v, np.linspace(0.0, 1.0, DZ_CANDIDATES), method="inverted_cdf"))
    edges = np.concatenate(([0.0], v))
    return [(float(a), float(b)) for a, b in zip(edges[:-1], edges[1:])]


def _dead_zone_profile(pb: _Problem, base: Physical):
    """(base with the best dead zone, (lo, hi, above every voltage), the solution there): the
    profile over the candidate intervals (the module docstring): every interval's cost with the
    others at their fit without a dead zone, then a full fit at the 3 best and their neighbours."""
    cands = _dz_intervals(pb)
    if not cands:
        raise FitError("dead_zone: the input holds no positive voltage to tell a dead zone from")
    mid = lambda c: 0.5 * (c[0] + c[1])  # noqa: E731
    at = lambda c: base._replace(dead_zone=mid(c))  # noqa: E731
    sol0 = _solve(pb, base._replace(dead_zone=0.0))
    coarse = [float(np.sum(pb.residuals(sol0.x, at(c)) ** 2)) for c in cands]
    pick = set()
    for j in np.argsort(coarse)[:3]:
        pick |= {max(int(j) - 1, 0), int(j), min(int(j) + 1, len(cands) - 1)}
    full = {}
    for j in sorted(pick):
        s = _solve(pb, at(cands[j]), sol0.x)
        full[j] = (float(s.fun @ s.fun), s)
    best = min(full, key=lambda j: full[j][0])
    rss, sol = full[best]
    s2 = rss / max(1, sol.fun.size - sol.x.size - 1)
    ok = [j for j, (r, _) in full.items() if r <= rss + CHI2_95 * s2]
    lo, hi = min(cands[j][0] for j in ok), max(cands[j][1] for j in ok)
    top = best == len(cands) - 1 and len(cands) > 1  # above every voltage: the data only say "at least"
    return at(cands[best]), (lo, hi, top), sol


def _with_dead_zone(names, dz, ci95, notid, cov, cont) -> np.ndarray:
    """The dead zone's half-width (the profile's interval, half its width: the estimate is the best
    interval's middle) into ``ci95`` (and ``notid`` when it is not identified), and the covariance
    over ``names``: ``cov`` (over ``cont``) with the dead zone's σ = half/1.96, uncorrelated (the
    profile refits the others for each of its values)."""
    lo, hi, top = dz
    half = 0.5 * (hi - lo)
    ci95["dead_zone"] = math.inf if top else half
    if top:
        notid["dead_zone"] = (f"pump dead zone (dead_zone) is above every voltage the input holds ({lo:.3g} V): "
                              "record voltages above it too")
    elif half > ABS_CI_LIMIT["dead_zone"]:
        notid["dead_zone"] = (f"pump dead zone (dead_zone) lies somewhere in {lo:.3g} … {hi:.3g} V (95 %): the input's "
                              f"voltages step by more than {2 * ABS_CI_LIMIT['dead_zone']:g} V there; step through it finely")
    full = np.zeros((len(names), len(names)))
    idx = [names.index(n) for n in cont]
    if idx:
        full[np.ix_(idx, idx)] = cov
    j = names.index("dead_zone")
    full[j, j] = (ci95["dead_zone"] / Z95) ** 2
    return full


def _inflation(fits: list[RecordingFit]) -> float:
    """max(1, held-out mean square / fitted mean square) over the recordings' both tanks."""
    f = [x for r in fits for x in r.rms_fit_cm if math.isfinite(x)]
    h = [x for r in fits if r.rms_holdout_cm for x in r.rms_holdout_cm if math.isfinite(x)]
    if not f or not h:
        return 1.0
    return max(1.0, float(np.mean(np.square(h))) / float(np.mean(np.square(f))))


def _intervals(sol, names: tuple, p0: Physical, ph: Physical, max_rel_ci: float, inflation: float = 1.0):
    """(95 % half-widths in each parameter's unit, the not-identified ones with the reason, the
    correlations of the estimates, their covariance in their units) from the least-squares
    solution ``sol`` (see the module docstring)."""
    n_theta = len(names)
    m, p = sol.fun.size, sol.x.size
    s2 = float(sol.fun @ sol.fun) / max(1, m - p) * inflation
    # covariance through the SVD of J (in the fitted coordinates)
    _, sv, vt = np.linalg.svd(sol.jac, full_matrices=False)
    tol = sv[0] * 1e-9 if sv.size and sv[0] > 0 else 0.0
    ok = sv > tol
    cov = (vt[ok].T / sv[ok] ** 2) @ vt[ok] * s2
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    undetermined = np.zeros(p, dtype=bool)
    for row in vt[~ok]:
        undetermined |= np.abs(row) > 0.05
    scale = np.array([getattr(p0, nm) if PARAMS[nm].relative else 1.0 for nm in names])
    ci95, notid, corr = {}, {}, {}
    for j, nm in enumerate(names):
        half = math.inf if undetermined[j] else Z95 * sd[j] * scale[j]
        ci95[nm] = half
        why = _why_not(nm, getattr(ph, nm), half, max_rel_ci)
        if why:
            notid[nm] = why
    with np.errstate(invalid="ignore", divide="ignore"):
        for a in range(n_theta):
            for b in range(a + 1, n_theta):
                if sd[a] > 0 and sd[b] > 0 and not (undetermined[a] or undetermined[b]):
                    corr[f"{names[a]}/{names[b]}"] = float(cov[a, b] / (sd[a] * sd[b]))
    phys = cov[:n_theta, :n_theta] * np.outer(scale, scale)
    for j in range(n_theta):
        if undetermined[j]:
            phys[j, :] = phys[:, j] = 0.0
            phys[j, j] = math.inf
    return ci95, notid, corr, phys


def _why_not(nm: str, v: float, half: float, max_rel_ci: float) -> str:
    """Why parameter ``nm`` (value ``v``, 95 % half-width ``half``) is not identified ("" if it is)."""
    info = PARAMS[nm]
    if not math.isfinite(half):
        return (f"{info.what} ({nm}) is not determined by these recordings: the data give the same "
                f"fit for a whole range of its values (the input never excited it, or it cannot be "
                f"told apart from another parameter)")
    if info.relative and half > max_rel_ci * abs(v):
        return (f"{info.what} ({nm}) = {v:.4g} {info.unit} ± {half:.3g} (95 %, {100 * half / abs(v):.1f} % "
                f"of its value, above {100 * max_rel_ci:g} %): the recordings do not excite it enough "
                f"(too short, or too few distinct levels)")
    if not info.relative and half > ABS_CI_LIMIT[nm]:
        return (f"{info.what} ({nm}) = {v:.4g} {info.unit} ± {half:.3g} (95 %, above {ABS_CI_LIMIT[nm]:g} "
                f"{info.unit}): the recordings do not excite it enough")
    return ""


def _noise(pb: _Problem, ph: Physical, x) -> tuple:
    """Per tank (σ_total, σ_gauss, quantum) in cm: the residuals of the fitted parts, the readings."""
    parts = pb.parts(ph, pb.x0s(x))
    out = []
    for t, M in ((0, pb.M1), (1, pb.M2)):
        q = quantum_of(np.concatenate([M[s.rec][s.k0:s.fit_end] for s in pb.fitted]))
        total, gauss = noise_of([p[t] for p in parts], q)
        out.append((total, gauss, q))
    return tuple(out)


def _recording_fit(pb: _Problem, i: int, ph: Physical, x, base: Physical) -> RecordingFit:
    """Recording i under the identified ``ph`` (each stretch from its x0: fitted, or its first
    readings when it is all held out) and under the start ``base`` (from the first readings), NaN
    where the pump was cut; residual RMS (cm) of the fitted part and of the held-out rest."""
    rec = pb.recs[i]
    n, k = rec.n_samples, pb.kh[i]
    y1, y2, q1, q2 = (np.full(n + 1, np.nan) for _ in range(4))
    fitted = {id(s): x0 for s, x0 in zip(pb.fitted, pb.x0s(x))}
    first = None
    for s in (s for s in pb.st if s.rec == i):
        x0 = fitted.get(id(s)) or (_first(rec.h1_cm, s.k0) - ph.offset1, _first(rec.h2_cm, s.k0) - ph.offset2)
        first = first or x0
        y1[s.k0:s.k1 + 1], y2[s.k0:s.k1 + 1] = pb.sim(ph, s, x0, s.k1 + 1)
        b0 = (_first(rec.h1_cm, s.k0) - base.offset1, _first(rec.h2_cm, s.k0) - base.offset2)
        q1[s.k0:s.k1 + 1], q2[s.k0:s.k1 + 1] = pb.sim(base, s, b0, s.k1 + 1)
    m1, m2 = rec.h1_cm, rec.h2_cm
    rf = (_rms(y1[:k] - m1[:k]), _rms(y2[:k] - m2[:k]))
    rh = (_rms(y1[k:] - m1[k:]), _rms(y2[k:] - m2[k:])) if k < n + 1 else None
    return RecordingFit(rec, y1, y2, first or (math.nan, math.nan), k, rf, rh, q1, q2, pb.U[i], pb.cuts[i])


__all__ = ["ABS_CI_LIMIT", "FitError", "FitResult", "METHOD", "MIN_STRETCH", "RecordingFit", "Stretch", "fit",
           "stretches"]
