"""``bc-std``: textbook backstepping on the two-tank model, with the virtual control's derivative
and ṙ, r̈ feed-forward (NOT the paper's eq. 31, which has neither).

Derivation (levels cm, time s, u V). With η = a·√h2 (cm/s, tank 2's inflow into tank 1 as a
level rate) the model is in strict-feedback form:

    ḣ1 = -c2·√h1 + η,        η̇ = a·ḣ2/(2√h2) = -a·c/2 + (a·c1/(2√h2))·u =: v

Step 1. z1 = h1 - r. Choosing η as a virtual control, α = c2·√h1 + ṙ - k1·z1 would give
ż1 = -k1·z1. With z2 = η - α (cm/s) the real ż1 is

    ż1 = -c2·√h1 + η - ṙ = -k1·z1 + z2

Step 2. α̇ is known from the model (ḣ1 = -c2·√h1 + η is computed from h1, h2):

    α̇ = (c2/(2√h1))·ḣ1 + r̈ - k1·(ḣ1 - ṙ)                                  [cm/s²]
    ż2 = v - α̇,    v = α̇ - λ·z1 - k2·z2,    u = 2√h2/(a·c1)·(v + a·c/2)   [V]

Lyapunov function V = ½·λ·z1² + ½·z2² (cm²/s², λ > 0 in 1/s² weighs the two errors):

    V̇ = λ·z1·(-k1·z1 + z2) + z2·(-λ·z1 - k2·z2) = -λ·k1·z1² - k2·z2² < 0

so (z1, z2) → 0 exponentially while u is not saturated: the error dynamics are exactly linear,
ż1 = -k1·z1 + z2, ż2 = -λ·z1 - k2·z2, characteristic polynomial s² + (k1 + k2)·s + k1·k2 + λ,
whatever the reference — a ramp is tracked with no lag (the paper's BC lags it by
ṙ·(1 + α/k2)/(α + k1)).

Gains for this saturated plant. The pump gives v only in [-a·c/2, a·c1·12 V/(2√h2) - a·c/2]:
-0.0030 … +0.0021 cm/s² at 10 cm (paper-fit), -0.0030 … +0.0010 cm/s² at 16 cm. Near the
reference, v ≈ -(k1·k2 + λ)·z1 - (k1 + k2)·ż1, so a 0.5 cm error stays inside the pump's authority
only while k1·k2 + λ ≲ 0.004 1/s²: the loop cannot be faster than ω ≈ 0.06 rad/s, the plant's own
scale (tank time constants 130 s and 50 s at 10 cm). The defaults k1 = 0.04 1/s, k2 = 0.1 1/s,
λ = 0.001 1/s² give s² + 0.14·s + 0.005: ω = 0.071 rad/s, ζ = 0.99 (no linear overshoot), about
BC's speed (its s² + 0.118·s + 0.0044 at 10 cm). Faster gains only saturate the pump longer and
overshoot on the way out of saturation (V̇ < 0 needs u unsaturated: the guarantee is local to the
region where the pump has the authority; in saturation the pump pushes at its limit in the right
direction and the law has no state to wind up). The paper's ramps (0.12 cm/s up, 0.16 cm/s down)
need more than the pump can give, so bc-std still arrives late at the end of a ramp — by what the
pump allows, not by a missing feed-forward (docs/laws.md).

Model mismatch is not removed: with the controller's c2, c1 wrong the hold equilibrium of the
true plant is off the model's, and the static error is what λ·z1 + k2·z2 must balance.

√h1, √h2 are floored at h_floor_cm. Pure kernel; floats (fast path) or numpy arrays (a batch).
"""

from __future__ import annotations

from typing import NamedTuple

from agents.kernels.laws.base import ModelGains, check_context, positive, require_h2_from
from agents.core.numeric import clip, sqrt_floor


class BCStdGains(ModelGains, tag="bc-std", tag_field="law"):
    """Textbook backstepping: k1_per_s (z1 loop, 1/s), k2_per_s (z2 loop, 1/s), lambda_per_s2
    (the weight of z1 in V and in v, 1/s²). Error poles: roots of s² + (k1+k2)s + k1k2 + λ."""

    k1_per_s: float = 0.04
    k2_per_s: float = 0.1
    lambda_per_s2: float = 0.001

    def check(self) -> None:
        super().check()
        positive(self, "k1_per_s", "k2_per_s", "lambda_per_s2")


class BCStdP(NamedTuple):
    """Precomputed constants of bc-std (cm, s, V)."""

    c2: float
    a: float
    half_c2: float       # c2/2
    ac_half: float       # a·c/2, cm/s²
    two_over_ac1: float  # 2/(a·c1)
    k1: float
    k2: float
    lam: float
    u_min: float
    u_max: float
    h_floor: float


INTERNALS = ("e1", "z2", "alpha", "v", "u_raw")
GAINS = BCStdGains  # the law's gains (agents.kernels.laws: this module is the law)


def prepare(gains: BCStdGains, model, ts_s: float) -> BCStdP:
    """Constants of bc-std from its gains and the controller's model Coeffs."""
    gains.check()
    require_h2_from(gains, "sensor")
    check_context(model, ts_s)
    return BCStdP(c2=model.c2, a=model.a, half_c2=0.5 * model.c2, ac_half=0.5 * model.a * model.c,
                  two_over_ac1=2.0 / (model.a * model.c1), k1=gains.k1_per_s, k2=gains.k2_per_s,
                  lam=gains.lambda_per_s2, u_min=gains.u_min_v, u_max=gains.u_max_v,
                  h_floor=gains.h_floor_cm)


def init(P: BCStdP, sample) -> tuple:
    """Stateless."""
    return ()


def step(sample, reference, state, P: BCStdP):
    """(u V, (), internals {e1 = z1 cm, z2 cm/s, alpha cm/s, v cm/s², u_raw V})."""
    hf = P.h_floor
    r1 = sqrt_floor(sample.h1, hf)
    r2 = sqrt_floor(sample.h2, hf)
    z1 = sample.h1 - reference.r
    c2r1 = P.c2 * r1
    eta = P.a * r2
    h1_dot = eta - c2r1
    alpha = c2r1 + reference.r_dot - P.k1 * z1
    z2 = eta - alpha
    alpha_dot = P.half_c2 * h1_dot / r1 + reference.r_ddot - P.k1 * (h1_dot - reference.r_dot)
    v = alpha_dot - P.lam * z1 - P.k2 * z2
    u_raw = P.two_over_ac1 * r2 * (v + P.ac_half)
    u = clip(u_raw, P.u_min, P.u_max)
    return u, state, {"e1": z1, "z2": z2, "alpha": alpha, "v": v, "u_raw": u_raw}
