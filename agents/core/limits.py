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
