"""One-sensor operation: an extended-Kalman observer of h2 from h1 and u, wrapped around any
model-based law (``controllers.<law>.h2_from = "observer"``).

Model (the controller's, docs/laws.md; levels cm, time s, u V):

    ḣ1 = -c2·√h1 + a·√h2,        ḣ2 = -c·√h2 + c1·u,        y = h1 (+ noise of variance R)

The observer carries the prediction x̂⁻ = (ĥ1⁻, ĥ2⁻) for the current sample and its covariance
P⁻ (2×2, symmetric: p11, p12, p22; cm²). At sample k, with the measured h1:

    correct   S = p11 + R,  K = (p11, p12)/S,  ν = h1 - ĥ1⁻            (innovation, cm)
              x̂ = x̂⁻ + K·ν   (ĥ2 kept in [0, h_max]),  P = (I - K·H)·P⁻,  H = (1, 0)
    control   u = law(h1 measured, ĥ2)                                  (the wrapped law's step)
    predict   x̂⁻' = the model integrated over Ts under u (agents.kernels.plant.model.step, RK4)
              P⁻' = F·P·Fᵀ + Ts·diag(q1, q2),  F = I + Ts·J(x̂)
              J = [[-c2/(2√ĥ1), a/(2√ĥ2)], [0, -c/(2√ĥ2)]]               (√ floored at h_floor_cm)

The observer starts at ĥ1⁻ = h1 and ĥ2⁻ = the model's rest level for h1, (c2/a)²·h1, with
P⁻ = diag(R, p2_0). S is a scalar (one sensor), so no matrix is inverted: every operation is
+ - * / and √, elementwise, and the kernel runs on floats or on numpy arrays of variants alike.

Convergence. The pair (J, H) is observable wherever a/(2√h2) ≠ 0, i.e. always (√h2 is floored):
h1's equation sees h2 through a·√h2. For a detectable linearisation with Q > 0 on the unmeasured
state the Riccati recursion converges and the error dynamics e⁺ = (I - K·H)·F·e are stable (the
standard EKF local result); with the default tuning at rest at 10 cm (paper-fit) the steady gain
is K ≈ (0.067, 0.21) and the error poles are z ≈ 0.939 and 0.991 (time constants 1.6 s and 11 s,
against 50 s for tank 2 alone). A wrong initial ĥ2 (tests/test_laws_more.py: h2 off by +3 or
-1.5 cm) is within 0.0015 cm after 10 s and 1e-5 cm after 60 s. With model mismatch the estimate is
biased: ĥ2 is the level that makes the *model's* h1 equation match the measured h1, which
is what a model-based law needs to hold h1 (docs/laws.md measures it).

Disturbances. An inflow into tank 2 is not in the model: ĥ2 follows it only through ν, at the
observer's speed (obs_q2_cm2_s); docs/laws.md measures the cost against the two-sensor law.

Pure kernel: numpy and the plant model kernel only.
"""

from __future__ import annotations

from collections import namedtuple

import msgspec

from agents.kernels.laws.base import LawSpec, require_h2_from
from agents.core.numeric import clip, sqrt_floor
from agents.kernels.plant.model import Coeffs, step as model_step

#: Internals the observer adds to the wrapped law's: ĥ2 (cm), the h1 innovation ν (cm).
OBS_INTERNALS = ("h2_hat", "h1_innov")

#: The observer's constants, appended to the wrapped law's (model of the controller, tuning).
OBS_FIELDS = ("o_c2", "o_a", "o_c", "o_c1", "o_hmax", "o_ts", "o_r", "o_q1", "o_q2", "o_p20", "o_hf")

_FLAT: dict[type, type] = {}  # inner P type -> the flat P type with the observer's fields appended


class _Levels:
    """What the wrapped law reads: h1 (measured) and h2 (estimated), cm; t, seq passed through."""

    __slots__ = ("t", "seq", "h1", "h2")

    def __init__(self, t, seq, h1, h2):
        self.t, self.seq, self.h1, self.h2 = t, seq, h1, h2


def _flat_type(inner_type: type) -> type:
    t = _FLAT.get(inner_type)
    if t is None:
        t = namedtuple(f"Observed{inner_type.__name__}", tuple(inner_type._fields) + OBS_FIELDS)
        t.__doc__ = f"{inner_type.__name__} with the observer's constants appended (o_*: cm, s, V)."
        _FLAT[inner_type] = t
    return t


def rest_h2(h1, P):
    """The model's rest level of tank 2 for tank 1 at h1: (c2/a)²·h1, cm."""
    return (P.o_c2 / P.o_a) ** 2 * h1


def _obs_init(P, h1):
    z = 0.0 * h1
    return (h1 + z, rest_h2(h1, P) + z, P.o_r + z, z, P.o_p20 + z)


def observed(spec):
    """The LawSpec of ``spec`` with h2 from the observer (same name; internals + OBS_INTERNALS)."""
    inner_prepare, inner_init, inner_step, inner_bumpless = spec.prepare, spec.init, spec.step, spec.bumpless
    n_obs = 5

    def prepare(gains, model, ts_s: float):
        """The wrapped law's constants (prepared for h2 from the sensor) and the observer's."""
        require_h2_from(gains, "observer")
        Pi = inner_prepare(msgspec.structs.replace(gains, h2_from="sensor"), model, ts_s)
        ts = float(ts_s)
        return _flat_type(type(Pi))(*Pi, model.c2, model.a, model.c, model.c1, model.h_max, ts,
                                    gains.obs_r_cm2, gains.obs_q1_cm2_s * ts, gains.obs_q2_cm2_s * ts,
                                    gains.obs_p2_0_cm2, gains.h_floor_cm)

    def init(P, sample):
        """(ĥ1⁻, ĥ2⁻, p11, p12, p22, *the wrapped law's state)."""
        obs = _obs_init(P, sample.h1)
        return obs + tuple(inner_init(P, _Levels(0.0, 0, sample.h1, obs[1])))

    def step(sample, reference, state, P):
        """Correct with h1, run the wrapped law on (h1, ĥ2), predict over Ts under its u."""
        h1p, h2p, p11, p12, p22 = state[:n_obs]
        h1 = sample.h1
        s = p11 + P.o_r
        k1, k2 = p11 / s, p12 / s
        nu = h1 - h1p
        h1e = clip(h1p + k1 * nu, 0.0, P.o_hmax)
        h2e = clip(h2p + k2 * nu, 0.0, P.o_hmax)
        p11, p12, p22 = (1.0 - k1) * p11, (1.0 - k1) * p12, p22 - k2 * p12
        u, inner_state, internals = inner_step(_Levels(sample.t, sample.seq, h1, h2e), reference,
                                               state[n_obs:], P)
        h1n, h2n = model_step(h1e, h2e, u, 0.0, 1.0,
                              Coeffs(P.o_c2, P.o_a, P.o_c, P.o_c1, 0.0, P.o_hmax), P.o_ts, 1)
        hf = P.o_hf
        f11 = 1.0 - P.o_ts * P.o_c2 / (2.0 * sqrt_floor(h1e, hf))
        r2 = 2.0 * sqrt_floor(h2e, hf)
        f12 = P.o_ts * P.o_a / r2
        f22 = 1.0 - P.o_ts * P.o_c / r2
        n11 = f11 * f11 * p11 + 2.0 * f11 * f12 * p12 + f12 * f12 * p22 + P.o_q1
        n12 = f22 * (f11 * p12 + f12 * p22)
        n22 = f22 * f22 * p22 + P.o_q2
        internals["h2_hat"] = h2e
        internals["h1_innov"] = nu
        return u, (h1n, h2n, n11, n12, n22) + tuple(inner_state), internals

    bumpless = None
    if inner_bumpless is not None:
        def bumpless(P, sample, reference, u_target):
            """The observer started afresh (its first correction leaves ĥ2 at the rest level, the
            innovation being 0) and the wrapped law's bumpless state on (h1, ĥ2)."""
            obs = _obs_init(P, sample.h1)
            return obs + tuple(inner_bumpless(P, _Levels(0.0, 0, sample.h1, obs[1]), reference, u_target))

    return LawSpec(spec.name, spec.gains, prepare, init, step, tuple(spec.internals) + OBS_INTERNALS, bumpless)
