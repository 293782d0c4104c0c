"""``ntsmc``: nonsingular terminal sliding mode (paper, section 3, eq. 17-19), and
``ntsmc-smooth``: a smoothed variant that is NOT the paper's law.

Derivation (levels cm, time s, u V). Model (eq. 7 corrected; a = tank 2 → 1 coefficient,
c = tank 2's own outflow, a = c when S1 = S2):

    ḣ1 = -c2·√h1 + a·√h2,        ḣ2 = -c·√h2 + c1·u

Coordinates (eq. 13): x1 = h1, x2 = ḣ1 = -c2·√h1 + a·√h2. Then

    ẋ2 = -(c2/2)·ḣ1/√h1 + (a/2)·ḣ2/√h2
       = -(c2/2)·x2/√x1 - a·c/2 + (a·c1/(2√h2))·u  =  f(x) + g(x)·u

    f = -(c2/2)·x2/√x1 - a·c/2          [cm/s²]   (eq. 15 prints an extra ½: x2/(2√x1))
    g = a·c1 / (2√h2)                   [cm/(s²·V)], √h2 = (x2 + c2·√x1)/a  (eq. 16)

Tracking errors (eq. 18) e1 = x1 - r, e2 = x2 - ṙ; sliding variable (eq. 17) and law (eq. 19),
with sign(S) replaced by sat(S/φ) as section 5 says:

    S = e1 + (1/β)·e2^(p/q)
    u = -g⁻¹·( f - r̈ + β·(q/p)·e2^(2-p/q) + (L + μ)·sat(S/φ) )

p, q positive odd, 1 < p/q < 2 (paper: p = 5, q = 3, β = 17, L = 1.1, μ = 1.3). Powers of a
negative number are signed powers sign(e)·|e|^a.

Length unit. The law is not unit-invariant: e1, e2, S, L, μ, φ and the powers are evaluated in
``length_unit`` ("m" or "cm"); f, g, r̈ are converted (all scale by λ, λ = 0.01 m/cm). Off the
boundary layer (|S| > φ) and with u unsaturated, e2 obeys ė2 = -β(q/p)·e2^(1/3) ∓ (L+μ): it
settles at |e2| = ((L+μ)·p/(β·q))³ = 0.013 length_unit/s. In cm that caps the approach to the
reference at 0.013 cm/s (a 6 cm error takes ~8 minutes); in metres it is 1.3 cm/s, faster than
the pump can fill, so the approach is pump-limited — the behaviour the paper shows. Default: "m".

Chattering. d(e2^(1/3))/de2 is infinite at e2 = 0: near the sliding surface the law's gain from
e2 to u is unbounded, and sampled at Ts it flips between the pump limits however wide φ is (φ only
smooths the S term). The printed law chatters 0 ↔ 12 V; tests/test_laws.py and docs/laws.md
measure it.

``ntsmc-smooth`` (not the paper's law) keeps f, g, the surface and the structure, and changes
two things: (1) e2^(2-p/q) becomes a smoothed signed power, linear with slope ε^(1-p/q) for
|e2| < ε (``eps_e2``), so the gain at e2 = 0 is finite; (2) its default gains are sized to the
pump's authority (g·12 V ≈ 3·10⁻³ cm/s²) and evaluated in cm. Near the reference the loop is then
the feedback-linearised ë1 = -K2·ė1 - K1·e1 with K2 = β(q/p)·ε^(1-p/q) and K1 = (L+μ)/φ; the
defaults (β = 0.05, ε = 0.02 cm/s, L = μ = 0.01 cm/s², φ = 0.5 cm) give K2 = 0.41 1/s and
K1 = 0.04 1/s², a critically damped pair (ζ ≈ 1.0) at ω = 0.2 rad/s; away from it, the terminal
surface and the saturated reaching term act as in the paper's law.

√h1, √h2 are floored at h_floor_cm (g stays finite with tank 2 empty, and u > 0 restarts the
pump). Pure kernel; floats (fast path) or numpy arrays (a batch), elementwise identical.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

from agents.kernels.laws.base import LawSpec, ModelGains, check_context, nonnegative, positive, require_h2_from
from agents.core.numeric import clip, sat, spow, sqrt_floor, where

#: metres (or cm) per cm: the factor from the lab's cm to the law's length unit.
UNIT_SCALE = {"m": 0.01, "cm": 1.0}


class NTSMCGains(ModelGains, tag="ntsmc", tag_field="law"):
    """The paper's NTSMC gains (section 6.2), in ``length_unit`` (s for time).

    L: disturbance bound (length/s²); mu: reaching margin (length/s²); beta: surface gain;
    p, q: positive odd integers, 1 < p/q < 2; phi_boundary: boundary layer of sat(S/φ) (length;
    the paper gives none: 0.003 m, chosen by the sweep of docs/sweeps.md — the median-best steady
    error over 200 uncertain plants of experiment-external (1.2 % against 3.1 % at 0.01 m), the
    paper's "≤ 2 %" on its own plant (0.69 / 1.57 / 0.82 %), 22 % less TV(u) than 0.01 m, for
    more overshoot on the 8 cm step (11.4 % against 6.4 %; the paper reports 10 %));
    length_unit: "m" (what the paper's gains imply) or "cm".
    """

    L: float = 1.1
    mu: float = 1.3
    beta: float = 17.0
    p: int = 5
    q: int = 3
    phi_boundary: float = 0.003
    length_unit: Literal["m", "cm"] = "m"

    def check(self) -> None:
        super().check()
        positive(self, "L", "mu", "beta", "phi_boundary")
        for n in ("p", "q"):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0 or v % 2 == 0:
                raise ValueError(f"{self.law_name()} gains: {n} must be a positive odd integer, got {v!r}")
        if not 1.0 < self.p / self.q < 2.0:
            raise ValueError(f"{self.law_name()} gains: need 1 < p/q < 2, got p={self.p}, q={self.q}")
        if self.length_unit not in UNIT_SCALE:
            raise ValueError(f"{self.law_name()} gains: length_unit must be 'm' or 'cm', got {self.length_unit!r}")


class NTSMCSmoothGains(NTSMCGains, tag="ntsmc-smooth", tag_field="law"):
    """NOT the paper's law: NTSMC with a linear region |e2| < eps_e2 (length/s) in e2^(2-p/q) and
    gains sized to the pump (see the module docstring), evaluated in cm by default."""

    L: float = 0.01
    mu: float = 0.01
    beta: float = 0.05
    phi_boundary: float = 0.5
    eps_e2: float = 0.02
    length_unit: Literal["m", "cm"] = "cm"

    def check(self) -> None:
        super().check()
        nonnegative(self, "eps_e2")


class NTSMCP(NamedTuple):
    """Precomputed constants (model in cm, law terms in length_unit)."""

    c2: float
    a: float
    half_c2: float      # c2/2
    ac_half: float      # a·c/2, cm/s²
    two_over_ac1: float  # 2/(a·c1) = √h2/g
    lam: float          # length_unit per cm
    inv_lam: float
    inv_beta: float
    bqp: float          # β·q/p
    pq: float           # p/q
    a2: float           # 2 - p/q
    Lmu: float          # L + μ
    inv_phi: float
    eps: float          # linear region of the e2 power, length/s (0: the paper's law)
    eps_slope: float    # ε^(a2 - 1), slope of the linear region
    u_min: float
    u_max: float
    h_floor: float


INTERNALS = ("S", "e1", "e2", "f", "g", "u_raw")


def f_g(h1, h2, model, h_floor_cm: float = 0.0):
    """(f cm/s², g cm/(s²·V)) of ẋ2 = f + g·u at levels h1, h2 (cm), for model Coeffs."""
    r1, r2 = sqrt_floor(h1, h_floor_cm), sqrt_floor(h2, h_floor_cm)
    x2 = -model.c2 * r1 + model.a * r2
    return -0.5 * model.c2 * x2 / r1 - 0.5 * model.a * model.c, 0.5 * model.a * model.c1 / r2


def approach_rate_cap(gains: NTSMCGains) -> float:
    """((L+μ)·p/(β·q))³: the |e2| the reaching phase settles at, in length_unit/s."""
    return ((gains.L + gains.mu) * gains.p / (gains.beta * gains.q)) ** 3


def prepare(gains: NTSMCGains, model, ts_s: float) -> NTSMCP:
    """Constants of ntsmc / ntsmc-smooth from the gains and the controller's model Coeffs."""
    gains.check()
    require_h2_from(gains, "sensor")
    check_context(model, ts_s)
    lam = UNIT_SCALE[gains.length_unit]
    pq = gains.p / gains.q
    eps = float(getattr(gains, "eps_e2", 0.0))
    return NTSMCP(c2=model.c2, a=model.a, half_c2=0.5 * model.c2, ac_half=0.5 * model.a * model.c,
                  two_over_ac1=2.0 / (model.a * model.c1), lam=lam, inv_lam=1.0 / lam,
                  inv_beta=1.0 / gains.beta, bqp=gains.beta / pq, pq=pq, a2=2.0 - pq,
                  Lmu=gains.L + gains.mu, inv_phi=1.0 / gains.phi_boundary, eps=eps,
                  eps_slope=eps ** (1.0 - pq) if eps > 0.0 else 0.0,
                  u_min=gains.u_min_v, u_max=gains.u_max_v, h_floor=gains.h_floor_cm)


def init(P: NTSMCP, sample) -> tuple:
    """Stateless."""
    return ()


def step(sample, reference, state, P: NTSMCP):
    """NTSMC (eq. 19): (u V, (), internals {S length, e1 cm, e2 cm/s, f cm/s², g cm/(s²·V), u_raw V})."""
    hf = P.h_floor
    r1 = sqrt_floor(sample.h1, hf)
    r2 = sqrt_floor(sample.h2, hf)
    x2 = -P.c2 * r1 + P.a * r2
    f = -P.half_c2 * x2 / r1 - P.ac_half
    e1 = sample.h1 - reference.r
    e2 = x2 - reference.r_dot
    e1u = P.lam * e1
    e2u = P.lam * e2
    S = e1u + P.inv_beta * spow(e2u, P.pq)
    if type(P.eps) is float:  # one experiment: plain-float branch, no numpy
        if P.eps > 0.0:  # ntsmc-smooth: finite gain at e2 = 0
            pw = where(abs(e2u) < P.eps, P.eps_slope * e2u, spow(e2u, P.a2))
        else:
            pw = spow(e2u, P.a2)
    else:  # a batch: eps is per variant (an array), so the choice is elementwise
        pw = where((P.eps > 0.0) & (abs(e2u) < P.eps), P.eps_slope * e2u, spow(e2u, P.a2))
    w = P.bqp * pw + P.Lmu * sat(S * P.inv_phi)  # length/s²
    # u = -(f - r̈ + w/λ)/g, with 1/g = √h2·2/(a·c1)
    u_raw = -(f - reference.r_ddot + w * P.inv_lam) * (P.two_over_ac1 * r2)
    u = clip(u_raw, P.u_min, P.u_max)
    return u, state, {"S": S, "e1": e1, "e2": e2, "f": f, "g": 1.0 / (P.two_over_ac1 * r2), "u_raw": u_raw}


#: The two laws of this module (entry points ``twotank.laws``: ntsmc, ntsmc-smooth).
NTSMC = LawSpec("ntsmc", NTSMCGains, prepare, init, step, INTERNALS)
NTSMC_SMOOTH = LawSpec("ntsmc-smooth", NTSMCSmoothGains, prepare, init, step, INTERNALS)
