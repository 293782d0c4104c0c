"""The pump's physical limits and the plant side's safety limits (the deploy file's ``[safety]``).

Written once here: the safety kernel (:mod:`agents.kernels.plant.safety`), the laws' default clamp
(:class:`agents.kernels.laws.base.LawGains`), the closed loop (:mod:`agents.loop.simulate`) and the rig
bridge read them from this module.
"""

from __future__ import annotations

from typing import Annotated

import msgspec
from msgspec import Meta

#: The pump's rated range, V: no command outside it ever reaches the pump.
PUMP_MIN_V = 0.0
PUMP_MAX_V = 12.0
#: The pump's rated maximum in the rig protocol's unit (mV, the ``P`` frame).
PUMP_MAX_MV = int(PUMP_MAX_V * 1000)


class SafetyLimits(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The plant side's safety rules (see :mod:`agents.kernels.plant.safety`).

    u_min_v, u_max_v: the pump's range, V (commands are clamped into it).
    overflow_cm: interlock level: above it (either tank) the pump is held at 0 ...
    overflow_release_cm: ... until both tanks are back below this level, cm.
    watchdog_periods: no fresh pump command for this many sample periods → pump 0.
    """

    # Bounds a safety rule may not leave: the pump is rated 12 V; the tanks are about 30 cm
    # tall (load_deploy also checks overflow_cm against each rig's h_max_cm, or the interlock
    # could never fire); a watchdog of more than 100 periods is no watchdog.
    u_min_v: Annotated[float, Meta(ge=PUMP_MIN_V, le=PUMP_MAX_V)] = PUMP_MIN_V
    u_max_v: Annotated[float, Meta(gt=PUMP_MIN_V, le=PUMP_MAX_V)] = PUMP_MAX_V
    overflow_cm: Annotated[float, Meta(gt=0.0, le=30.0)] = 29.0
    overflow_release_cm: Annotated[float, Meta(gt=0.0, le=30.0)] = 28.0
    watchdog_periods: Annotated[float, Meta(gt=0.0, le=100.0)] = 3.0

    def __post_init__(self):
        if not self.u_min_v < self.u_max_v:
            raise ValueError(f"safety: u_min_v ({self.u_min_v}) must be < u_max_v ({self.u_max_v})")
        if not self.overflow_release_cm <= self.overflow_cm:
            raise ValueError(f"safety: overflow_release_cm ({self.overflow_release_cm}) must be <= "
                             f"overflow_cm ({self.overflow_cm})")


class GateLimits(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The safety gate's plants and criteria: the deploy file's ``[gate]`` (see
    :mod:`agents.loop.gate`). Before a run whose plant side is hardware or the board simulator,
    the law runs on ``plants`` plants sampled around the rig's model; the run is refused if any of
    them trips the overflow interlock, or on any of them

    dry_share_max: a tank's true level sits below 0.1 cm (dry) for more than this share of the run
      (the 16 → 8 cm descent of the paper's profile empties tank 2 for up to ~4 % of it);
    saturated_share_max: the pump command sits at a pump limit (0 or 12 V) for more than this share;
    tv_max_v_per_s: the command's total variation TV(u) = Σ|u[k+1] − u[k]| exceeds this many V per
      second of run (ntsmc-smooth on the rig's sensors: ≈ 15 V/s; the printed ntsmc, which slams
      0 ↔ 12 V: ≈ 35 V/s).

    Shares and rates are of max(the run's duration, ``min_run_s``): a short run's transient — a
    law's first climb at 12 V, its first jumps — is not held against it as if it lasted.

    spread: with no identified uncertainty (a model file's), the plants are the model with Kp, s1
      and s2 each scaled by 1 + spread·N(0, 1), truncated at ±3 spread (0.05: a 95 % interval of ±10 %).
    noise_std_cm, quantum_cm: the sensors the plants are read through; None: the model file's
      ``[sensors]``, else a 10-bit ADC on the rig file's calibration (quantum = gain · 5 V / 1023,
      noise half of it).
    seed: the draws' seed (the same deploy and seed give the same plants and verdict).
    workers: processes the plants are shared between (spawned for the gate and gone before its
      verdict; 1: the launcher's own process). The verdict does not depend on it.
    """

    plants: Annotated[int, Meta(ge=1, le=100_000)] = 1000
    seed: Annotated[int, Meta(ge=0, le=2**63 - 1)] = 0
    spread: Annotated[float, Meta(ge=0.0, le=0.3)] = 0.05
    dry_share_max: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.1
    saturated_share_max: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.75
    tv_max_v_per_s: Annotated[float, Meta(gt=0.0, le=1e4)] = 25.0
    min_run_s: Annotated[float, Meta(ge=0.0, le=1e6)] = 100.0
    workers: Annotated[int, Meta(ge=1, le=64)] = 1
    noise_std_cm: Annotated[float, Meta(ge=0.0, le=10.0)] | None = None
    quantum_cm: Annotated[float, Meta(ge=0.0, le=10.0)] | None = None


def not_a_plant_sample(seq: int, t: float, u_applied: float, n: int, ts_s: float) -> str | None:
    """Why a levels message (sample ``seq`` at ``t`` s, ``u_applied`` V) cannot be a sample of the
    plant side of a run of ``n`` samples at Ts = ``ts_s`` s, or None: the plant side stamps sample
    k at t = k·Ts for k = 0..n, and applies only voltages in the pump's range."""
    if seq > n:
        return f"seq {seq} is past the run's last sample {n}"
    if abs(t - seq * ts_s) > 0.5 * ts_s:
        return f"t = {t} s does not match seq {seq} (Ts = {ts_s} s)"
    if not PUMP_MIN_V <= u_applied <= PUMP_MAX_V:
        return f"u_applied = {u_applied} V is outside the pump's {PUMP_MIN_V:g}..{PUMP_MAX_V:g} V"
    return None
