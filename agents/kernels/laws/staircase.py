"""``staircase``: an open-loop identification input — a staircase of pump voltages, optionally with a
PRBS on top (CONVENTIONS.md: open-loop runs keep ``pump`` coming from the controller agent, so the
plant side's safety, the ACL and the recorder treat it as any law).

    step i = floor((t - t_start_s) / step_s), clamped to 0..len(levels_v)-1 (before t_start_s: step 0)
    u(t)   = clamp(levels_v[i] + prbs_amplitude_v · b(t), u_min_v, u_max_v)
    b(t)   = ±1, the bit floor(t / prbs_period_s) (mod 127) of the maximal-length LFSR sequence
             x⁷ + x⁶ + 1 started from ``prbs_seed`` (0 when prbs_amplitude_v = 0)

t is the sample's experiment time (s): the law reads nothing else of the sample, so the input is
the same whatever the plant does (the plant side still clamps, and its watchdog and overflow
interlock still act). After the last step the last level is held. The reference is not used;
the internals report it (``e1`` = h1 − r) and the step index.

Pure kernel; works on floats or numpy arrays (the batch axis is the sample's h1).
"""

from __future__ import annotations

import math
from typing import Annotated, NamedTuple

import msgspec
from msgspec import Meta

from agents.kernels.laws.base import LawGains, check_context, finite, nonnegative, positive
from agents.core.numeric import clip

#: Period of the PRBS (the LFSR x⁷ + x⁶ + 1 of 7 bits has period 2⁷ − 1).
PRBS_LENGTH = 127

#: The default staircase, V: up 4 → 11 V and down to 3.9 V; on paper-fit (u ≈ 2.25·√h1 at rest)
#: h1 ≈ 3.2, 7.1, 12.6, 19.8, 23.9, 16.0, 9.7, 4.9, 3.0 cm.
DEFAULT_LEVELS_V = (4.0, 6.0, 8.0, 10.0, 11.0, 9.0, 7.0, 5.0, 3.9)


class StaircaseGains(LawGains, tag="staircase", tag_field="law"):
    """levels_v: the pump voltage of each step, V (in order); step_s: how long each is held, s;
    t_start_s: when step 1 starts (step 0 runs from t = 0 until t_start_s + step_s), s;
    prbs_amplitude_v: amplitude of the ±PRBS added to the level (0: none), V;
    prbs_period_s: how long one PRBS bit is held, s; prbs_seed: LFSR start state, 1..127."""

    levels_v: list[float] = msgspec.field(default_factory=lambda: list(DEFAULT_LEVELS_V))
    step_s: float = 240.0
    t_start_s: float = 0.0
    prbs_amplitude_v: float = 0.0
    prbs_period_s: float = 10.0
    prbs_seed: Annotated[int, Meta(ge=1, le=PRBS_LENGTH)] = 1

    def check(self) -> None:
        super().check()
        if not self.levels_v:
            raise ValueError("staircase gains: levels_v needs at least one voltage")
        for i, v in enumerate(self.levels_v):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"staircase gains: levels_v[{i}] must be a finite voltage, got {v!r}")
            if not self.u_min_v <= v <= self.u_max_v:
                raise ValueError(f"staircase gains: levels_v[{i}] = {v!r} V is outside "
                                 f"[u_min_v, u_max_v] = [{self.u_min_v}, {self.u_max_v}] V")
        positive(self, "step_s", "prbs_period_s")
        nonnegative(self, "t_start_s", "prbs_amplitude_v")
        finite(self, "prbs_amplitude_v")


class StaircaseP(NamedTuple):
    levels: tuple[float, ...]  # V
    step_s: float
    t_start_s: float
    amp: float  # V
    bit_s: float
    bits: tuple[float, ...]  # ±1, PRBS_LENGTH of them
    u_min: float
    u_max: float


INTERNALS = ("e1", "step")
GAINS = StaircaseGains  # the law's gains (agents.kernels.laws: this module is the law)


def prbs_bits(seed: int) -> tuple[float, ...]:
    """The ±1 sequence (one period, 127 bits) of the LFSR x⁷ + x⁶ + 1 from state ``seed`` (1..127)."""
    state, out = seed, []
    for _ in range(PRBS_LENGTH):
        out.append(1.0 if state & 1 else -1.0)
        fb = ((state >> 6) ^ (state >> 5)) & 1
        state = ((state << 1) | fb) & 0x7F
    return tuple(out)


def prepare(gains: StaircaseGains, model, ts_s: float) -> StaircaseP:
    """The staircase as tuples (model and ts_s are checked, not used)."""
    gains.check()
    check_context(model, ts_s)
    return StaircaseP(levels=tuple(float(v) for v in gains.levels_v), step_s=float(gains.step_s),
                      t_start_s=float(gains.t_start_s), amp=float(gains.prbs_amplitude_v),
                      bit_s=float(gains.prbs_period_s), bits=prbs_bits(gains.prbs_seed),
                      u_min=float(gains.u_min_v), u_max=float(gains.u_max_v))


def init(P: StaircaseP, sample) -> tuple:
    """Stateless."""
    return ()


def voltage(t: float, P: StaircaseP) -> tuple[float, int]:
    """(u V, step index) at experiment time t (s)."""
    i = int(math.floor((t - P.t_start_s) / P.step_s)) if t >= P.t_start_s else 0
    i = min(i, len(P.levels) - 1)
    u = P.levels[i]
    if P.amp > 0.0:
        u += P.amp * P.bits[int(t // P.bit_s) % PRBS_LENGTH]
    return clip(u, P.u_min, P.u_max), i


def step(sample, reference, state, P: StaircaseP):
    """(u V, (), {"e1": h1 - r cm, "step": index}); u has the shape of the sample's h1."""
    u, i = voltage(float(sample.t), P)
    e1 = sample.h1 - reference.r
    zero = 0.0 * e1
    return u + zero, state, {"e1": e1, "step": i + zero}
