"""What every control law shares: its descriptor (:class:`LawSpec`), the gains base struct (pump
limits, level floor) and the named-error checks used by the laws' ``prepare``.

Pure: msgspec, math and the core's pump limits only.
"""

from __future__ import annotations

import math
import traceback
from pathlib import Path
from typing import Callable, NamedTuple

import msgspec

from agents.core.limits import PUMP_MAX_V, PUMP_MIN_V


class LawSpec(NamedTuple):
    """A control law (the contract: agents.kernels.laws' docstring). A law module exports one (or
    is one: module-level GAINS, prepare, init, step, INTERNALS and, optionally, bumpless)."""

    name: str                    # its registered name = its gains' tag ("bc", "ntsmc-smooth", "my_pi")
    gains: type                  # the msgspec.Struct config of the law (tag = name, tag_field = "law")
    prepare: Callable            # prepare(gains, model: Coeffs, ts_s: float) -> P
    init: Callable               # init(P, sample) -> state
    step: Callable               # step(sample, reference, state, P) -> (u, new_state, internals)
    internals: tuple[str, ...]   # the keys of the internals dict
    bumpless: Callable | None = None  # bumpless(P, sample, reference, u_target V) -> state (None: stateless)


def error_line(exc: BaseException) -> str:
    """The last line of ``exc``'s traceback ("ZeroDivisionError: float division by zero") and where
    it was raised, the innermost frame ("(my_pi.py, line 42, in step)"): what a law error event,
    ``simulate``'s message and ``twotank law check`` say of a law that raised."""
    last = traceback.format_exception_only(type(exc), exc)[-1].strip()
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return last
    f = frames[-1]
    return f"{last} ({Path(f.filename).name}, line {f.lineno}, in {f.name})"


class LawError(RuntimeError):
    """A law raised during a run (its ``step``, ``init`` or ``bumpless``): which law, at which
    sample (``seq``, ``t_s`` s), the traceback's last line with where it was raised, and the
    levels the law was given then (``h1_cm``, ``h2_cm``: floats, or a batch's arrays)."""

    def __init__(self, law: str, seq: int, t_s: float, line: str, h1_cm=math.nan, h2_cm=math.nan):
        super().__init__(f"law {law!r} raised at sample {seq} (t = {t_s:g} s): {line}")
        self.law, self.seq, self.t_s, self.line, self.h1_cm, self.h2_cm = law, seq, t_s, line, h1_cm, h2_cm


def guarded(name: str, step: Callable) -> Callable:
    """``step`` (a law's) raising :class:`LawError` (naming law ``name``, the sample and the error's
    last line) instead of whatever the law raised: how a run says which law failed, and where."""
    def law_step(sample, reference, state, P):
        try:
            return step(sample, reference, state, P)
        except Exception as e:  # noqa: BLE001 (the law's code: whatever it raises)
            raise LawError(name, sample.seq, sample.t, error_line(e), sample.h1, sample.h2) from e
    return law_step


def first_state(spec: "LawSpec", P, sample):
    """``spec.init(P, sample)``, raising :class:`LawError` (at ``sample``) if the law's init raises."""
    try:
        return spec.init(P, sample)
    except Exception as e:  # noqa: BLE001 (the law's code)
        raise LawError(spec.name, sample.seq, sample.t, error_line(e), sample.h1, sample.h2) from e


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


H2_SOURCES = ("sensor", "observer")


class ModelGains(LawGains, frozen=True, forbid_unknown_fields=True):
    """Fields of every model-based law (one that reads h2): where h2 comes from, and the
    extended-Kalman observer's tuning when it comes from the observer (agents/kernels/laws/observer.py).

    h2_from: "sensor" (the measured h2, the default) or "observer" (h2 estimated from h1 and u on
      the controller's model: one-sensor operation). Chosen when the law is prepared; it cannot
      change at run time (the law's state differs).
    obs_r_cm2: variance of the h1 measurement, cm² (0.05 cm noise: 0.0025).
    obs_q1_cm2_s, obs_q2_cm2_s: process-noise intensities on h1 and h2, cm²/s: how much the
      model's ḣ1, ḣ2 are trusted (a larger q2 follows inflows into tank 2 and model error faster,
      and passes more h1 noise into ĥ2).
    obs_p2_0_cm2: initial variance of ĥ2, cm² (ĥ2 starts at the model's rest level for h1).
    """

    h2_from: str = "sensor"
    obs_r_cm2: float = 0.0025
    obs_q1_cm2_s: float = 1e-4
    obs_q2_cm2_s: float = 2e-3
    obs_p2_0_cm2: float = 25.0

    def check(self) -> None:
        super().check()
        if self.h2_from not in H2_SOURCES:
            raise ValueError(f"{self.law_name()} gains: h2_from must be one of {', '.join(map(repr, H2_SOURCES))}, "
                             f"got {self.h2_from!r}")
        positive(self, "obs_r_cm2", "obs_p2_0_cm2")
        nonnegative(self, "obs_q1_cm2_s", "obs_q2_cm2_s")


def require_h2_from(gains, source: str) -> None:
    """The law is prepared for h2 from ``source`` ("sensor" or "observer"): ValueError otherwise
    (a law prepared with the measured h2 cannot switch to the observer at run time, nor back)."""
    have = getattr(gains, "h2_from", "sensor")
    if have != source:
        raise ValueError(f"{gains.law_name()} gains: h2_from={have!r} needs the law prepared for it "
                         f"(agents.kernels.laws.spec_of(gains)); this one reads h2 from the {source}, "
                         f"and h2_from cannot change at run time")
