"""Fit a plant's physical parameters to recordings: nonlinear least squares on the simulation error.

Method (docs/identification.md has the why): **simulation error** (output error). For parameters
θ and each recording's initial true levels x0, the model (:func:`agents.kernels.identify.simulate`,
the plant kernel itself) is run open loop over the whole recording with the recorded input; the
residuals are y_sim,k − m_k for both tanks at every sample k of the estimation part, and
``scipy.optimize.least_squares`` (trust-region reflective, bounds, finite-difference Jacobian)
minimises their sum of squares. With white sensor noise this is the maximum-likelihood estimate and
is unbiased; one-step-ahead prediction at Ts = 0.1 s would compare level changes of ~0.001 cm per
sample with 0.05 cm of noise fed through √h (errors in the regressors: biased, badly conditioned).

Every recording has its own x0 (two nuisance parameters), shared θ. The last ``holdout`` fraction
of each recording is not fitted: the model is simulated through it from the start (input only, no
measurement used), and its residual RMS there is the held-out fit.

Intervals: from the Jacobian J at the optimum (in the fitted coordinates), cov = s²·(JᵀJ)⁻¹ with
s² = RSS/(m − p), through an SVD: a direction of JᵀJ with a singular value below 1e-9 of the largest
is not determined by the data, and every parameter with a component > 0.05 along it gets an
infinite interval. 95 % = ±1.96·σ (residuals assumed white: with model error the true uncertainty
is larger). A parameter whose 95 % half-width exceeds ``max_rel_ci`` of its value (Kp, s1, s2) or
``ABS_CI_LIMIT`` (dead zone, offsets) is reported **not identified**, named, with the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agents.kernels.identify import DEFAULT_FIT, PARAMS, Physical, physical_of, simulate
from agents.apps.identify.recording import fit_input
from agents.core.result import Result
from agents.kernels.plant.model import PlantParams

#: 95 % half-width above which an absolute parameter is not identified (its unit).
ABS_CI_LIMIT = {"dead_zone": 0.2, "offset1": 0.2, "offset2": 0.2}
#: Bounds of the fitted coordinates: factors on the prior, or the parameter itself.
BOUNDS = {"Kp": (0.05, 20.0), "s1": (0.05, 20.0), "s2": (0.05, 20.0), "dead_zone": (0.0, 6.0),
          "offset1": (-5.0, 5.0), "offset2": (-5.0, 5.0)}
Z95 = 1.959963984540054
METHOD = "simulation error (output error), scipy.optimize.least_squares (trf, finite-difference Jacobian)"


class FitError(ValueError):
    """The fit cannot be done as asked (bad --fit names, nothing to fit on)."""


@dataclass
class RecordingFit:
    """One recording through the identified model: readings y1, y2 (N+1), x0 (cm), the index of the
    first held-out sample, residual RMS (cm) on the fitted part and on the held-out part (None if none);
    ``u``: the input the model was driven with (N,) V (:func:`agents.apps.identify.recording.fit_input`)."""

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

    def value(self, name: str) -> float:
        return getattr(self.identified, name)

    def rel_ci(self, name: str) -> float:
        v = abs(self.value(name))
        return self.ci95[name] / v if v > 0 else math.inf


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def fit(recordings: list[Result], prior: PlantParams, names=DEFAULT_FIT, *, holdout: float = 0.25,
        start: Physical | None = None, max_rel_ci: float = 0.05, substeps: int = 1) -> FitResult:
    """Fit ``names`` (of :data:`PARAMS`) to ``recordings`` starting from ``prior`` (the parameters
    not fitted stay at ``start``, default the prior's: no dead zone, no offsets)."""
    # lazy: scipy.optimize costs ~0.3 s to import, and scipy is an optional extra ([test]): the
    # module (and `twotank identify --help`) loads without it
    from scipy.optimize import least_squares

    names = tuple(names)
    _check(recordings, names, holdout)
    p0 = physical_of(prior)
    base = start or p0
    U = [fit_input(r).tolist() for r in recordings]  # the voltage the plant side applied
    M1 = [r.h1_cm for r in recordings]  # the levels as read
    M2 = [r.h2_cm for r in recordings]
    kh = [max(2, int(math.floor((1.0 - holdout) * (r.n_samples + 1)))) for r in recordings]
    est = [np.isfinite(M1[i][:kh[i]]) & np.isfinite(M2[i][:kh[i]]) for i in range(len(recordings))]
    n_theta = len(names)

    def unpack(x):
        vals = base._asdict()
        for j, nm in enumerate(names):
            vals[nm] = float(x[j]) * getattr(p0, nm) if PARAMS[nm].relative else float(x[j])
        ph = Physical(**vals)  # plain floats: the plant kernel's fast path
        x0s = [(float(x[n_theta + 2 * i]), float(x[n_theta + 2 * i + 1])) for i in range(len(recordings))]
        return ph, x0s

    def residuals(x):
        ph, x0s = unpack(x)
        out = []
        for i, rec in enumerate(recordings):
            y1, y2 = simulate(ph, prior, U[i][:kh[i] - 1], rec.ts_s, x0s[i], substeps)
            e = est[i]
            out.append((np.asarray(y1) - M1[i][:kh[i]])[e])
            out.append((np.asarray(y2) - M2[i][:kh[i]])[e])
        return np.concatenate(out)

    x_init, lo, hi = [], [], []
    for nm in names:
        v = getattr(base, nm)
        x_init.append(v / getattr(p0, nm) if PARAMS[nm].relative else v)
        lo.append(BOUNDS[nm][0])
        hi.append(BOUNDS[nm][1])
    for rec in recordings:  # x0: the first readings minus the offsets in force
        x_init += [max(0.0, float(rec.h1_cm[0]) - base.offset1), max(0.0, float(rec.h2_cm[0]) - base.offset2)]
        lo += [0.0, 0.0]
        hi += [prior.h_max_cm, prior.h_max_cm]
    x_init = np.clip(np.array(x_init), np.array(lo) + 1e-9, np.array(hi) - 1e-9)
    sol = least_squares(residuals, x_init, bounds=(lo, hi), method="trf", x_scale="jac",
                        xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=30 * (len(x_init) + 1))
    ph, x0s = unpack(sol.x)
    m = sol.fun.size
    ci95, notid, corr = _intervals(sol, names, p0, ph, max_rel_ci)
    fits = [_recording_fit(rec, ph, base, prior, U[i], x0s[i], kh[i], M1[i], M2[i], substeps)
            for i, rec in enumerate(recordings)]
    return FitResult(names=names, prior=base, identified=ph, ci95=ci95, not_identified=notid, fits=fits,
                     prior_params=prior, holdout=holdout, n_residuals=m, rms_cm=math.sqrt(float(sol.fun @ sol.fun) / m),
                     success=bool(sol.success), message=str(sol.message), nfev=int(sol.nfev), correlations=corr)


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


def _intervals(sol, names: tuple, p0: Physical, ph: Physical, max_rel_ci: float):
    """(95 % half-widths in each parameter's unit, the not-identified ones with the reason, the
    correlations of the estimates) from the least-squares solution ``sol`` (see the module docstring)."""
    n_theta = len(names)
    m, p = sol.fun.size, sol.x.size
    s2 = float(sol.fun @ sol.fun) / max(1, m - p)
    # covariance through the SVD of J (in the fitted coordinates)
    _, sv, vt = np.linalg.svd(sol.jac, full_matrices=False)
    tol = sv[0] * 1e-9 if sv.size and sv[0] > 0 else 0.0
    ok = sv > tol
    cov = (vt[ok].T / sv[ok] ** 2) @ vt[ok] * s2
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    undetermined = np.zeros(p, dtype=bool)
    for row in vt[~ok]:
        undetermined |= np.abs(row) > 0.05
    ci95, notid, corr = {}, {}, {}
    for j, nm in enumerate(names):
        scale = getattr(p0, nm) if PARAMS[nm].relative else 1.0
        half = math.inf if undetermined[j] else Z95 * sd[j] * scale
        ci95[nm] = half
        v = getattr(ph, nm)
        info = PARAMS[nm]
        if not math.isfinite(half):
            notid[nm] = (f"{info.what} ({nm}) is not determined by these recordings: the data give the same "
                         f"fit for a whole range of its values (the input never excited it, or it cannot be "
                         f"told apart from another parameter)")
        elif info.relative and half > max_rel_ci * abs(v):
            notid[nm] = (f"{info.what} ({nm}) = {v:.4g} {info.unit} ± {half:.3g} (95 %, {100 * half / abs(v):.1f} % "
                         f"of its value, above {100 * max_rel_ci:g} %): the recordings do not excite it enough "
                         f"(too short, or too few distinct levels)")
        elif not info.relative and half > ABS_CI_LIMIT[nm]:
            notid[nm] = (f"{info.what} ({nm}) = {v:.4g} {info.unit} ± {half:.3g} (95 %, above {ABS_CI_LIMIT[nm]:g} "
                         f"{info.unit}): the recordings do not excite it enough")
    with np.errstate(invalid="ignore", divide="ignore"):
        for a in range(n_theta):
            for b in range(a + 1, n_theta):
                if sd[a] > 0 and sd[b] > 0 and not (undetermined[a] or undetermined[b]):
                    corr[f"{names[a]}/{names[b]}"] = float(cov[a, b] / (sd[a] * sd[b]))
    return ci95, notid, corr


def _recording_fit(rec, ph: Physical, base: Physical, prior: PlantParams, u: list, x0, k: int, m1, m2,
                   substeps: int) -> RecordingFit:
    """One recording's simulation under the identified ``ph`` from its fitted x0 (cm) and under the
    start ``base``, with the residual RMS (cm) of the fitted part (samples < k) and of the held-out rest."""
    y1, y2 = (np.asarray(v) for v in simulate(ph, prior, u, rec.ts_s, x0, substeps))
    q1, q2 = simulate(base, prior, u, rec.ts_s, (float(rec.h1_cm[0]), float(rec.h2_cm[0])), substeps)
    rf = (_rms(y1[:k] - m1[:k]), _rms(y2[:k] - m2[:k]))
    rh = (_rms(y1[k:] - m1[k:]), _rms(y2[k:] - m2[k:])) if k < rec.n_samples + 1 else None
    return RecordingFit(rec, y1, y2, (float(x0[0]), float(x0[1])), k, rf, rh, np.asarray(q1), np.asarray(q2),
                        np.asarray(u, dtype=np.float64))


__all__ = ["ABS_CI_LIMIT", "FitError", "FitResult", "METHOD", "RecordingFit", "fit"]
