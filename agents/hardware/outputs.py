"""The rig's digital outputs (protocol v2: a solenoid valve on tank 1's outlet, an auxiliary inflow
into tank 2) and the scenario disturbances they apply.

A rig file lists the outputs its rig has wired (``outputs = ["outlet1_valve", "inflow2"]``). A
scenario disturbance is applied by an output when the output can make it: tank 1's outlet closed
(an ``outlet`` of scale 0) by ``outlet1_valve``, water poured into tank 2 (an ``inflow`` of positive
rate) by ``inflow2`` (at the rate of the rig's auxiliary pump: the scenario's rate is what the
emulated rig pours). The others — an outlet half open, a leak — stay the operator's, as on a rig
without outputs. The bridge, the emulated boards and the operator console all decide with
:func:`output_for`, so they agree on who applies what.

Pure kernel: standard library and the scenario's structs only.
"""

from __future__ import annotations

from agents.hardware.protocol import INFLOW2, OUTLET1_VALVE, OUTPUT_BITS
from agents.loop.scenario import Inflow, Outlet

OUTPUT_NAMES = tuple(OUTPUT_BITS)  #: "outlet1_valve", "inflow2"
DESCRIPTION = {"outlet1_valve": "tank 1's outlet valve", "inflow2": "the inflow into tank 2"}


def output_for(ev, outputs) -> str | None:
    """The output among ``outputs`` (names) that applies the scenario disturbance ``ev``, or None
    (the operator applies it)."""
    if type(ev) is Outlet and ev.scale == 0.0 and "outlet1_valve" in outputs:
        return "outlet1_valve"
    if type(ev) is Inflow and ev.q_cm3_s > 0.0 and "inflow2" in outputs:
        return "inflow2"
    return None


def bits_of(names) -> int:
    """The output bits of output names."""
    b = 0
    for n in names:
        b |= OUTPUT_BITS[n]
    return b


def names_of(bits: int) -> list[str]:
    """The output names of output bits."""
    return [n for n, b in OUTPUT_BITS.items() if bits & b]


def wanted_bits(q_in: float, outlet1_scale: float, outputs) -> int:
    """The outputs to set for the disturbances in force (a ``Disturbance`` message's q_in, cm³/s,
    and outlet1_scale), among the outputs the bridge applies."""
    b = 0
    if "outlet1_valve" in outputs and outlet1_scale == 0.0:
        b |= OUTLET1_VALVE
    if "inflow2" in outputs and q_in > 0.0:
        b |= INFLOW2
    return b


def manual(events, outputs) -> list:
    """The scenario's disturbances no output applies (the emulated tanks play these by hand)."""
    return [ev for ev in events if output_for(ev, outputs) is None]


def pour_rate_cm3_s(events) -> float:
    """The scenario's pour rate into tank 2 (its first inflow of positive rate, cm³/s; 0 if none):
    the emulated auxiliary inflow's rate."""
    return next((ev.q_cm3_s for ev in events if type(ev) is Inflow and ev.q_cm3_s > 0.0), 0.0)
