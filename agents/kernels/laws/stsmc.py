"""``stsmc``: super-twisting (second-order) sliding mode on a first-order sliding variable — the
usual chattering-free remedy for the paper's NTSMC (which chatters 0 ↔ 12 V on every hold).

Derivation (levels cm, time s, u V). As for NTSMC (agents/kernels/laws/ntsmc.py): x2 = ḣ1 =
-c2·√h1 + a·√h2 from the model, ẋ2 = f + g·u with f = -(c2/2)·x2/√h1 - a·c/2 (cm/s²),
g = a·c1/(2√h2) (cm/(s²·V)). Errors e1 = h1 - r (cm), e2 = x2 - ṙ (cm/s), ξ = ∫e1 dt (cm·s).
The sliding variable has relative degree 1 in u:

    σ = e2 + λ1·e1 + λ0·ξ                                                   [cm/s]
    σ̇ = f + g·u - r̈ + λ1·e2 + λ0·e1 + Δ                                     [cm/s²]

(Δ: what the model misses — parameter mismatch, an inflow into tank 2.) The law inverts the
model and lets the super-twisting algorithm (Levant 1993) act on σ:

    u = g⁻¹·(-f + r̈ - λ1·e2 - λ0·e1 + w)
    w = -k1·|σ|^½·sign(σ) + ν,    ν̇ = -k2·sign(σ)

so that σ̇ = -k1·|σ|^½·sign(σ) + ν + Δ. u is continuous in time (the discontinuous sign is
integrated), hence no 0 ↔ 12 V chattering.

Gain conditions. With |Δ̇| ≤ C (cm/s³) and the model inversion exact in the control gain,
Levant's sufficient condition for σ = σ̇ = 0 in finite time is

    k2 > C,        k1² ≥ 4·C·(k2 + C)/(k2 - C)

(with a control gain known only within [Km, KM] around 1 — a pump 10 % weaker than the model —
the conditions scale by Km, KM). On σ = 0 the error obeys ë1 + λ1·ė1 + λ0·e1 = 0 (exact model),
or with the model's biased ḣ1 estimate (x2 off by δ when c2 is wrong) the λ0·ξ term takes -δ and
e1 → 0 still: this is why σ carries the integral (λ0 = 0 gives the plain first-order surface,
whose static error is -δ/λ1).

The pump's authority bounds both. w must stay within g·[0, 12 V] - (f - r̈ + λ1·e2 + λ0·e1):
about ±0.003 cm/s² around the hold equilibrium at 10 cm (paper-fit). A perturbation is matched,
so the pump can cancel an inflow q_d into tank 2 only while q_d ≤ Kp·u_eq(r) (the pump cannot
pump out): 7.1 V of pump flow at 10 cm, 6.4 V at 8 cm — the experiments' 50 cm³/s pours (6.5 V)
are at that edge, and their onset is a jump in Δ (|Δ̇| unbounded), after which σ re-converges.
The mismatch's Δ varies with the levels on the plant's time scale (50–130 s): it moves by
≈ 2·10⁻³ cm/s² over a transition of ≈ 100 s, C ≈ 2·10⁻⁵ cm/s³ on the paper's profile. Defaults:
k2 = 5·10⁻⁵ cm/s³ (2.5·C), k1 = 0.02 cm^½/s^(3/2) (≥ √(4C(k2 + C)/(k2 - C)) = 0.0137; the
conditions hold for C ≤ 2.8·10⁻⁵ cm/s³); λ1 = 0.1 1/s, λ0 = 0.0025 1/s² (a double pole at
-0.05 1/s on the surface, about as fast as the pump allows, see bc-std). Sampled at Ts, the
algorithm keeps |σ| = O(k2·Ts²) and ν dithers by k2·Ts = 5·10⁻⁶ cm/s² a sample (≈ 0.01 V of u
at 10 cm): a small residual chattering, measured in docs/laws.md with the trade-off of larger gains
(faster rejection, larger TV(u)).

Anti-windup: ν and ξ are held while the unclamped u is beyond a pump limit and the term would
push it further out; ξ also while |e1| ≥ int_band_cm (the ramp lag is not a static error).
Discrete (forward Euler): ν[k+1] = ν[k] - Ts·k2·sign(σ[k]), ξ[k+1] = ξ[k] + Ts·e1[k].

√h1, √h2 are floored at h_floor_cm. Pure kernel; floats (fast path) or numpy arrays (a batch).
"""

from __future__ import annotations

from typing import NamedTuple

from agents.kernels.laws.base import ModelGains, check_context, nonnegative, positive, require_h2_from
from agents.core.numeric import clip, sign, sqrt_floor, where


class STSMCGains(ModelGains, tag="stsmc", tag_field="law"):
    """Super-twisting: k1 (cm^½/s^(3/2)), k2 (cm/s³), the surface σ = e2 + λ1·e1 + λ0·∫e1 with
    lambda1_per_s (1/s) and lambda0_per_s2 (1/s², 0: no integral), int_band_cm (cm)."""

    k1: float = 0.02
    k2: float = 5e-5
    lambda1_per_s: float = 0.1
    lambda0_per_s2: float = 0.0025
    int_band_cm: float = 1.0

    def check(self) -> None:
        super().check()
        positive(self, "k1", "k2", "lambda1_per_s", "int_band_cm")
        nonnegative(self, "lambda0_per_s2")


class STSMCP(NamedTuple):
    """Precomputed constants of stsmc (cm, s, V)."""

    c2: float
    a: float
    half_c2: float
    ac_half: float
    two_over_ac1: float  # √h2/g
    k1: float
    k2_ts: float         # k2·Ts, cm/s²
    l1: float
    l0: float
    band: float
    ts: float
    u_min: float
    u_max: float
    h_floor: float


INTERNALS = ("sigma", "e1", "e2", "nu", "xi", "w", "u_raw")
GAINS = STSMCGains  # the law's gains (agents.kernels.laws: this module is the law)


def prepare(gains: STSMCGains, model, ts_s: float) -> STSMCP:
    """Constants of stsmc from its gains and the controller's model Coeffs."""
    gains.check()
    require_h2_from(gains, "sensor")
    check_context(model, ts_s)
    return STSMCP(c2=model.c2, a=model.a, half_c2=0.5 * model.c2, ac_half=0.5 * model.a * model.c,
                  two_over_ac1=2.0 / (model.a * model.c1), k1=gains.k1, k2_ts=gains.k2 * ts_s,
                  l1=gains.lambda1_per_s, l0=gains.lambda0_per_s2, band=gains.int_band_cm,
                  ts=float(ts_s), u_min=gains.u_min_v, u_max=gains.u_max_v, h_floor=gains.h_floor_cm)


def init(P: STSMCP, sample) -> tuple:
    """(ν cm/s², ξ cm·s), both 0 (shaped like the sample)."""
    z = 0.0 * sample.h1
    return (z, z)


def _terms(sample, reference, xi, P: STSMCP):
    """(e1 cm, e2 cm/s, σ cm/s, b cm/s², 1/g s²·V/cm) with u = (b + w)/g, b = -f + r̈ - λ1·e2 - λ0·e1."""
    hf = P.h_floor
    r1 = sqrt_floor(sample.h1, hf)
    r2 = sqrt_floor(sample.h2, hf)
    x2 = P.a * r2 - P.c2 * r1
    f = -P.half_c2 * x2 / r1 - P.ac_half
    e1 = sample.h1 - reference.r
    e2 = x2 - reference.r_dot
    sigma = e2 + P.l1 * e1 + P.l0 * xi
    b = -f + reference.r_ddot - P.l1 * e2 - P.l0 * e1
    return e1, e2, sigma, b, P.two_over_ac1 * r2


def bumpless(P: STSMCP, sample, reference, u_target) -> tuple:
    """(ν, 0) such that the first step on (sample, reference) outputs u_target (V): with ξ = 0,
    u* = clip(u_target), ν = u*·g - b + k1·|σ|^½·sign(σ)."""
    z = 0.0 * sample.h1
    e1, e2, sigma, b, inv_g = _terms(sample, reference, z, P)
    u_t = clip(u_target, P.u_min, P.u_max)
    return (u_t / inv_g - b + P.k1 * sign(sigma) * sqrt_floor(abs(sigma)), z)


def step(sample, reference, state, P: STSMCP):
    """Super-twisting: (u V, (ν', ξ'), internals {sigma cm/s, e1 cm, e2 cm/s, nu, w cm/s², xi cm·s, u_raw V})."""
    nu, xi = state
    e1, e2, sigma, b, inv_g = _terms(sample, reference, xi, P)
    sg = sign(sigma)
    w = nu - P.k1 * sg * sqrt_floor(abs(sigma))
    u_raw = (b + w) * inv_g
    u = clip(u_raw, P.u_min, P.u_max)
    hi, lo = u_raw > P.u_max, u_raw < P.u_min
    # ν̇ = -k2·sign σ raises u for σ < 0: held while that pushes u further beyond a limit
    nu_new = nu + where((hi & (sg < 0.0)) | (lo & (sg > 0.0)), 0.0, -P.k2_ts * sg)
    hold = (hi & (e1 < 0.0)) | (lo & (e1 > 0.0)) | (abs(e1) >= P.band)
    xi_new = xi + where(hold, 0.0, P.ts * e1)
    return u, (nu_new, xi_new), {"sigma": sigma, "e1": e1, "e2": e2, "nu": nu, "xi": xi, "w": w, "u_raw": u_raw}


def max_perturbation_rate(k1: float, k2: float) -> float:
    """The largest bound C on |Δ̇| (cm/s³) for which (k1, k2) meet Levant's sufficient condition
    k2 > C, k1² ≥ 4·C·(k2 + C)/(k2 - C): the root in (0, k2) of 4C² + (4k2 + k1²)·C - k1²·k2 = 0."""
    b = 4.0 * k2 + k1 * k1
    return (-b + (b * b + 16.0 * k1 * k1 * k2) ** 0.5) / 8.0
