"""``bc`` and ``ibc``: backstepping (paper, section 4, eq. 29-32) and integral backstepping.

Derivation (levels cm, time s, u V). The model (docs/laws.md; eq. 7 corrected: the tank-2 → 1 term
is a·√h2, not c1·√h2):

    ḣ1 = -c2·√h1 + a·√h2,        ḣ2 = -c·√h2 + c1·u

Triangular form (eq. 29) with η = a·√h2 (cm/s, the inflow into tank 1 as a level rate):

    ḣ1 = φ(h1) + η,  φ(h) = -c2·√h
    η̇  = a·ḣ2 / (2√h2) = -a·c/2 + (a·c1 / (2√h2))·u  =: v

(the paper prints +c²/2 in eq. 29; the derivation gives -a·c/2 = -c²/2 for S1 = S2, and eq. 32
already uses the corrected sign). The paper's virtual control (eq. 31) and its inversion (eq. 32):

    v = -k2·(φ(r) + η + k1·(h1 - r))                                   [cm/s²]
    u = 2√h2 / (a·c1) · (v + a·c/2)                                    [V]

k1, k2 in 1/s (paper: k1 = 0.032, k2 = 0.11). Note that eq. 31 has no ṙ term, so the law lags a
ramp: linearised about h1 = r, with α = c2/(2√r),

    ż1 = -α·z1 + δη - ṙ,   δη̇ = -k2·δη - k1·k2·z1 - α·ṙ      (z1 = h1 - r, δη = η - c2·√r)

the ramp error settles at z1 = -ṙ·(1 + α/k2) / (α + k1) (≈ -3.2 cm on the 4 → 10 cm ramp,
0.12 cm/s at 10 cm, paper-fit: 32 %, the paper's "27 %"), while with an exact model the error on a hold goes to 0 (the
equilibrium of the loop is h1 = r, η = c2·√r, v = 0). A real static error comes from model
mismatch: with the controller's (c2, a, c1) different from the plant's, the hold equilibrium is
at v ≠ 0 and φ_model(r) + η ≠ 0, which k1·z1 must balance (see docs/laws.md for the figures).

``ibc`` adds the integral of the tracking error inside the virtual control:

    ξ̇ = h1 - r                                                         [cm·s]
    v = -k2·(φ(r) + η + k1·(h1 - r) + ki·ξ)          ki in 1/s²

At rest with a mismatched model the integrator takes whatever offset v needs, so h1 = r exactly.
Linearised about rest at h1 = r (constant r, exact model), (z1, δη, ξ) has the characteristic
polynomial

    χ(s) = s³ + (α + k2)·s² + k2·(α + k1)·s + k2·ki,    α = c2 / (2√r)

and Routh–Hurwitz (all coefficients > 0 and a2·a1 > a0) gives

    0 < ki < (α + k1)·(α + k2)

α > 0 shrinks as r grows, so ki < k1·k2 (0.00352 1/s² with the paper's gains) is stable at every
level. The default ki = 0.001 1/s² (≈ 0.28·k1·k2; closed-loop poles at 10 cm: -0.080 and
-0.019 ± 0.032j 1/s) settles the mismatch offset in a few minutes without much extra overshoot.
Anti-windup: conditional integration — ξ is held while the unclamped u is beyond a pump limit and
the error pushes further into it (u > u_max with h1 < r, or u < u_min with h1 > r), and while
|h1 - r| >= int_band_cm (1 cm): BC's ramp lag (3-5 cm on the paper's ramps) is not a static error,
and integrating it would only wind ξ up. Discrete: ξ[k+1] = ξ[k] + Ts·(h1 - r) (forward Euler).

√h2 and √r are floored at h_floor_cm, so an empty tank 2 gives u > 0 whenever h1 < r and the
pump restarts. Pure kernels: floats (fast path, agents.core.numeric) or numpy arrays (a batch).
"""

from __future__ import annotations

from typing import NamedTuple

from agents.kernels.laws.base import LawSpec, ModelGains, check_context, nonnegative, positive, require_h2_from
from agents.core.numeric import clip, sqrt_floor, where


class BCGains(ModelGains, tag="bc", tag_field="law"):
    """Backstepping gains (paper section 6.2): k1_per_s (position, 1/s), k2_per_s (η loop, 1/s)."""

    k1_per_s: float = 0.032
    k2_per_s: float = 0.11

    def check(self) -> None:
        super().check()
        positive(self, "k1_per_s", "k2_per_s")


class IBCGains(ModelGains, tag="ibc", tag_field="law"):
    """Integral backstepping gains: BC's k1_per_s, k2_per_s and ki_per_s2, the integral gain (1/s²);
    int_band_cm: the error is integrated only while |h1 - r| < int_band_cm (cm; 1e9 = always).

    Stable about every set point for 0 <= ki_per_s2 < k1_per_s·k2_per_s (see the module docstring).
    """

    k1_per_s: float = 0.032
    k2_per_s: float = 0.11
    ki_per_s2: float = 0.001
    int_band_cm: float = 1.0

    def check(self) -> None:
        super().check()
        positive(self, "k1_per_s", "k2_per_s", "int_band_cm")
        nonnegative(self, "ki_per_s2")


class BCP(NamedTuple):
    """Precomputed constants of bc / ibc (cm, s, V)."""

    c2: float          # tank-1 outflow, cm^½/s
    a: float           # tank-2 → tank-1, cm^½/s
    ac_half: float     # a·c/2, cm/s²
    two_over_ac1: float  # 2/(a·c1), s²·V/cm^{3/2}
    k1: float
    k2: float
    ki: float          # 0 for bc
    band: float        # integrate only while |h1 - r| < band, cm
    ts: float
    u_min: float
    u_max: float
    h_floor: float


BC_INTERNALS = ("e1", "eta", "v", "u_raw")
IBC_INTERNALS = ("e1", "eta", "v", "xi", "u_raw")


def ki_bound(k1_per_s: float, k2_per_s: float, c2: float, r_cm: float) -> float:
    """The Routh–Hurwitz bound on ki (1/s²) of the linearised ibc loop at set point r_cm:
    (α + k1)(α + k2) with α = c2/(2√r)."""
    alpha = c2 / (2.0 * r_cm**0.5)
    return (alpha + k1_per_s) * (alpha + k2_per_s)


def char_poly(k1_per_s: float, k2_per_s: float, ki_per_s2: float, c2: float, r_cm: float):
    """Coefficients [1, a2, a1, a0] of the linearised ibc loop's characteristic polynomial at r_cm."""
    alpha = c2 / (2.0 * r_cm**0.5)
    return [1.0, alpha + k2_per_s, k2_per_s * (alpha + k1_per_s), k2_per_s * ki_per_s2]


def _prepare(gains, model, ts_s: float, ki: float, band: float) -> BCP:
    gains.check()
    require_h2_from(gains, "sensor")
    check_context(model, ts_s)
    return BCP(c2=model.c2, a=model.a, ac_half=0.5 * model.a * model.c,
               two_over_ac1=2.0 / (model.a * model.c1), k1=gains.k1_per_s, k2=gains.k2_per_s,
               ki=ki, band=band, ts=float(ts_s), u_min=gains.u_min_v, u_max=gains.u_max_v,
               h_floor=gains.h_floor_cm)


def prepare_bc(gains: BCGains, model, ts_s: float) -> BCP:
    """Constants of bc from its gains and the controller's model Coeffs."""
    return _prepare(gains, model, ts_s, 0.0, 0.0)


def prepare_ibc(gains: IBCGains, model, ts_s: float) -> BCP:
    """Constants of ibc from its gains and the controller's model Coeffs."""
    return _prepare(gains, model, ts_s, gains.ki_per_s2, gains.int_band_cm)


def init_bc(P: BCP, sample) -> tuple:
    """bc is stateless."""
    return ()


def init_ibc(P: BCP, sample) -> tuple:
    """ibc's state: (ξ,) the error integral, cm·s, starting at 0 (shaped like the sample)."""
    return (0.0 * sample.h1,)


def bumpless_ibc(P: BCP, sample, reference, u_target) -> tuple:
    """(ξ,) such that the first step_ibc on (sample, reference) outputs u_target (V), cm·s.

    u* = clip(u_target, u_min, u_max); with G = 2√h2/(a·c1) (√h2 floored) the law inverts to

        v* = u*/G - a·c/2,    ξ = (-v*/k2 - (η - c2·√r + k1·(h1 - r))) / ki

    Clipping u* first keeps ξ within what the conditional integration could have built (the
    output is unsaturated, at a pump limit at most). ki = 0 (no integrator): ξ = 0.
    """
    hf = P.h_floor
    r2 = sqrt_floor(sample.h2, hf)
    r = reference.r
    v_t = clip(u_target, P.u_min, P.u_max) / (P.two_over_ac1 * r2) - P.ac_half
    rest = P.a * r2 - P.c2 * sqrt_floor(r, hf) + P.k1 * (sample.h1 - r)
    if P.ki == 0.0:
        return (0.0 * sample.h1,)
    return ((-v_t / P.k2 - rest) / P.ki,)


def step_bc(sample, reference, state, P: BCP):
    """Backstepping (eq. 31-32): (u V, (), internals {e1 cm, eta cm/s, v cm/s², u_raw V})."""
    hf = P.h_floor
    r2 = sqrt_floor(sample.h2, hf)
    r = reference.r
    e1 = sample.h1 - r
    eta = P.a * r2
    v = -P.k2 * (eta - P.c2 * sqrt_floor(r, hf) + P.k1 * e1)
    u_raw = P.two_over_ac1 * r2 * (v + P.ac_half)
    u = clip(u_raw, P.u_min, P.u_max)
    return u, state, {"e1": e1, "eta": eta, "v": v, "u_raw": u_raw}


def step_ibc(sample, reference, state, P: BCP):
    """Integral backstepping: (u V, (ξ',), internals {e1, eta, v, xi cm·s, u_raw V})."""
    (xi,) = state
    hf = P.h_floor
    r2 = sqrt_floor(sample.h2, hf)
    r = reference.r
    e1 = sample.h1 - r
    eta = P.a * r2
    v = -P.k2 * (eta - P.c2 * sqrt_floor(r, hf) + P.k1 * e1 + P.ki * xi)
    u_raw = P.two_over_ac1 * r2 * (v + P.ac_half)
    u = clip(u_raw, P.u_min, P.u_max)
    # Conditional integration: hold ξ while saturated and the error would drive u further out.
    hold = ((u_raw > P.u_max) & (e1 < 0.0)) | ((u_raw < P.u_min) & (e1 > 0.0)) | (abs(e1) >= P.band)
    xi_new = xi + where(hold, 0.0, P.ts * e1)
    return u, (xi_new,), {"e1": e1, "eta": eta, "v": v, "xi": xi, "u_raw": u_raw}


#: The two laws of this module (entry points ``twotank.laws``: bc, ibc).
BC = LawSpec("bc", BCGains, prepare_bc, init_bc, step_bc, BC_INTERNALS)
IBC = LawSpec("ibc", IBCGains, prepare_ibc, init_ibc, step_ibc, IBC_INTERNALS, bumpless_ibc)
