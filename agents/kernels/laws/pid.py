"""``pid``: the references' baseline, a PID on the tank-1 level with anti-windup and an optional
model feed-forward.

    e = r - h1                                                     [cm]
    u = u_ff(r) + kp·e + ki·σ + kd·(ṙ - ḣ1f)                       [V]
    σ[k+1] = σ[k] + Ts·e        (held while saturated and e pushes further out)
    ḣ1f: (h1[k] - h1[k-1])/Ts through a first-order low-pass of time constant td_filter_s
    u_ff(r) = c·c2·√r / (a·c1)  (the model's steady voltage at h1 = r) if ``feedforward``, else 0

The derivative acts on the measurement (ṙ comes exact from the reference), so a reference corner
gives no derivative kick. The feed-forward is this project's choice, not the references': with an
exact model it removes the work the integrator would otherwise do; with a mismatched model the
integrator removes the rest. Gains in V/cm, V/(cm·s), V·s/cm. Anti-windup: conditional
integration (σ held while the unclamped u is above u_max with e > 0, or below u_min with e < 0).

Pure kernel; floats (fast path) or numpy arrays (a batch), elementwise identical.
"""

from __future__ import annotations

from typing import NamedTuple

from agents.kernels.laws.base import LawGains, check_context, nonnegative
from agents.core.numeric import clip, sqrt_floor, where


class PIDGains(LawGains, tag="pid", tag_field="law"):
    """kp_v_per_cm, ki_v_per_cm_s, kd_v_s_per_cm: the P, I, D gains; td_filter_s: the derivative's
    low-pass time constant (s); feedforward: add the model's steady voltage at r."""

    kp_v_per_cm: float = 4.0
    ki_v_per_cm_s: float = 0.03
    kd_v_s_per_cm: float = 60.0
    td_filter_s: float = 2.0
    feedforward: bool = True

    def check(self) -> None:
        super().check()
        nonnegative(self, "kp_v_per_cm", "ki_v_per_cm_s", "kd_v_s_per_cm", "td_filter_s")


class PIDP(NamedTuple):
    kp: float
    ki: float
    kd: float
    ff: float          # u_ff = ff·√r, V/cm^½ (0 without feed-forward)
    inv_ts: float      # 1/Ts, 1/s
    ts: float          # Ts, s
    lp: float          # low-pass factor Ts/(td_filter_s + Ts)
    u_min: float
    u_max: float
    h_floor: float


INTERNALS = ("e1", "p", "i", "d", "u_ff", "u_raw")
GAINS = PIDGains  # the law's gains (agents.kernels.laws: this module is the law)


def prepare(gains: PIDGains, model, ts_s: float) -> PIDP:
    """Constants of the PID from its gains, the controller's model Coeffs and the period ts_s (s)."""
    gains.check()
    check_context(model, ts_s)
    ff = model.c * model.c2 / (model.a * model.c1) if gains.feedforward else 0.0
    return PIDP(kp=gains.kp_v_per_cm, ki=gains.ki_v_per_cm_s, kd=gains.kd_v_s_per_cm, ff=ff,
                inv_ts=1.0 / ts_s, ts=float(ts_s), lp=ts_s / (gains.td_filter_s + ts_s),
                u_min=gains.u_min_v, u_max=gains.u_max_v, h_floor=gains.h_floor_cm)


def init(P: PIDP, sample) -> tuple:
    """(σ cm·s, previous h1 cm, filtered ḣ1 cm/s), starting from rest at the first sample."""
    h1 = sample.h1
    return (0.0 * h1, h1 + 0.0 * h1, 0.0 * h1)


def bumpless(P: PIDP, sample, reference, u_target) -> tuple:
    """(σ, h1, 0) such that the first step on (sample, reference) outputs u_target (V).

    Starting with h1_prev = h1 and ḣ1f = 0 the first derivative term is kd·ṙ, so with
    u* = clip(u_target, u_min, u_max) (the anti-windup range)

        σ = (u* - u_ff(r) - kp·(r - h1) - kd·ṙ) / ki          [cm·s]

    ki = 0 (no integrator): σ = 0.
    """
    h1 = sample.h1
    if P.ki == 0.0:
        return init(P, sample)
    u_t = clip(u_target, P.u_min, P.u_max)
    rest = P.ff * sqrt_floor(reference.r, P.h_floor) + P.kp * (reference.r - h1) + P.kd * reference.r_dot
    return ((u_t - rest) / P.ki, h1 + 0.0 * h1, 0.0 * h1)


def step(sample, reference, state, P: PIDP):
    """PID: (u V, (σ', h1, ḣ1f'), internals {e1 = h1 - r cm, p, i, d, u_ff, u_raw V})."""
    sigma, h1_prev, dh1f = state
    h1 = sample.h1
    e = reference.r - h1
    dh1f = dh1f + P.lp * ((h1 - h1_prev) * P.inv_ts - dh1f)
    u_ff = P.ff * sqrt_floor(reference.r, P.h_floor)
    p = P.kp * e
    i = P.ki * sigma
    d = P.kd * (reference.r_dot - dh1f)
    u_raw = u_ff + p + i + d
    u = clip(u_raw, P.u_min, P.u_max)
    hold = ((u_raw > P.u_max) & (e > 0.0)) | ((u_raw < P.u_min) & (e < 0.0))
    sigma = sigma + where(hold, 0.0, P.ts * e)
    return u, (sigma, h1, dh1f), {"e1": -e, "p": p, "i": i, "d": d, "u_ff": u_ff, "u_raw": u_raw}
