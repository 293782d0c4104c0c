"""``constant``: a fixed pump voltage, for step tests (open loop).

    u = clamp(u_v, u_min_v, u_max_v)

Internals: e1 = h1 - r (cm), so a step test still shows how far the level is from the reference.
Pure kernel; works on floats or numpy arrays.
"""

from __future__ import annotations

from typing import NamedTuple

from agents.kernels.laws.base import LawGains, check_context, finite
from agents.core.numeric import clip


class ConstantGains(LawGains, tag="constant", tag_field="law"):
    """u_v: the pump voltage held, V (clamped to [u_min_v, u_max_v])."""

    u_v: float = 6.0

    def check(self) -> None:
        super().check()
        finite(self, "u_v")


class ConstantP(NamedTuple):
    u: float  # the clamped voltage, V


INTERNALS = ("e1",)
GAINS = ConstantGains  # the law's gains (agents.kernels.laws: this module is the law)


def prepare(gains: ConstantGains, model, ts_s: float) -> ConstantP:
    """The clamped voltage (model and ts_s are checked, not used)."""
    gains.check()
    check_context(model, ts_s)
    return ConstantP(u=clip(float(gains.u_v), gains.u_min_v, gains.u_max_v))


def init(P: ConstantP, sample) -> tuple:
    """Stateless."""
    return ()


def step(sample, reference, state, P: ConstantP):
    """(u V, (), {"e1": h1 - r cm}); u has the shape of the sample (a float, or an array for a batch)."""
    e1 = sample.h1 - reference.r
    return P.u + 0.0 * e1, state, {"e1": e1}
