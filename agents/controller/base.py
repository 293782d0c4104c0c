"""What every control law shares: the gains base struct (pump limits, level floor) and the
named-error checks used by the laws' ``prepare``.

Pure: msgspec, math and the core's pump limits only.
"""

from __future__ import annotations

import math

import msgspec

from agents.core.limits import PUMP_MAX_V, PUMP_MIN_V


class LawGains(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Fields every law has.

    u_min_v, u_max_v: the pump command is clamped to [u_min_v, u_max_v] inside the law, V.
    h_floor_cm: the level floor under the laws' square roots, cm (√max(h, h_floor_cm)): an empty
      tank (tank 2 empties on the 16 → 8 cm descent) gives finite f, g and u, so the pump restarts.
    """

    u_min_v: float = PUMP_MIN_V
    u_max_v: float = PUMP_MAX_V
    h_floor_cm: float = 0.1

    def __post_init__(self):
        self.check()

    def check(self) -> None:
        """Raise ValueError naming the first bad field and its value."""
        finite(self, "u_min_v", "u_max_v", "h_floor_cm")
        if not 0.0 <= self.u_min_v < self.u_max_v <= 100.0:
            raise ValueError(f"{self.law_name()} gains: need 0 <= u_min_v < u_max_v <= 100, "
                             f"got u_min_v={self.u_min_v!r}, u_max_v={self.u_max_v!r}")
        positive(self, "h_floor_cm")

    @classmethod
    def law_name(cls) -> str:
        return cls.__struct_config__.tag or cls.__name__


def finite(gains, *names: str) -> None:
    """Every named field of ``gains`` is a finite number."""
    for n in names:
        v = getattr(gains, n)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{gains.law_name()} gains: {n} must be a finite number, got {v!r}")


def positive(gains, *names: str) -> None:
    """Every named field of ``gains`` is finite and > 0."""
    finite(gains, *names)
    for n in names:
        v = getattr(gains, n)
        if not v > 0.0:
            raise ValueError(f"{gains.law_name()} gains: {n} must be > 0, got {v!r}")


def nonnegative(gains, *names: str) -> None:
    """Every named field of ``gains`` is finite and >= 0."""
    finite(gains, *names)
    for n in names:
        v = getattr(gains, n)
        if not v >= 0.0:
            raise ValueError(f"{gains.law_name()} gains: {n} must be >= 0, got {v!r}")


def check_context(model, ts_s: float) -> None:
    """The model coefficients and the sample period a law is prepared with are usable."""
    if not (isinstance(ts_s, (int, float)) and math.isfinite(ts_s) and ts_s > 0.0):
        raise ValueError(f"ts_s must be a finite sample period > 0 s, got {ts_s!r}")
    for n in ("c2", "a", "c", "c1"):
        v = getattr(model, n)
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"model coefficient {n} must be finite and > 0, got {v!r}")
