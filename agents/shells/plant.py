"""The sim plant (``twotank agent plant``): the plant-side shell (:mod:`agents.shells.plantside`:
safety, watchdog, presence, the waits, events, parameters, the lock-step and realtime clocks) over
the simulated tanks, :class:`SimTanks`.

How a sample is read: the scenario's TRUE plant (:func:`agents.kernels.plant.model.step`, its
substeps) is measured through the scenario's ``[sensors]`` (noise, quantisation;
:mod:`agents.kernels.plant.sensors`) — row k of the seeded noise at sample k, drawn in blocks, the
rows the in-process loop uses — so a distributed run stays the in-process one, bit for bit; the
safety kernel's overflow interlock sees the readings, as on a rig. How a command is applied: the
voltage the safety decides is held over the next period, integrated at once under the disturbance
of that sample (in realtime a disturbance that comes late leaves the one in force).
"""

from __future__ import annotations

from typing import Literal

import msgspec

from agents.kernels.plant import model, sensors
from agents.bus.agent import Agent
from agents.bus.registry import AgentKind
from agents.shells.plantside import NOMINAL, Backend, PlantSide, Reading


class PlantAgentConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The sim plant. wait_for: agents of the rig to wait for (by liveliness) before sample 0
    (None: every other agent of the rig in the deploy file, and the recorders of other rigs)."""

    kind: Literal["plant"] = "plant"
    wait_for: list[str] | None = None
    host: str = ""  #: informative: the host it runs on in a lab layout


class SimTanks(Backend):
    """The simulated tanks: true levels ``h1``, ``h2`` (cm) integrated over each period under the
    voltage applied (V) and the disturbance in force; read through the sensors."""

    disturbances = True
    ran = "simulated"

    def __init__(self, scen):
        self.ts, self.sub = float(scen.ts_s), int(scen.substeps)
        self.k_true = model.coefficients(scen.plant_params())
        self.h1, self.h2 = float(scen.initial.h1_cm), float(scen.initial.h2_cm)  # the true levels, cm
        self.noise = sensors.NoiseStream(scen.sensors) if sensors.active(scen.sensors) else None
        self.readout = sensors.readout(scen.sensors)  # quantum, gains, offsets
        self.u = 0.0  # the voltage held over the last period, V
        self.d = NOMINAL  # the disturbance in force (q_in cm³/s, outlet1_scale)

    def read(self, k: int) -> Reading:
        """Sample ``k``: the readings of the true levels (noise row k), the voltage of the period
        before, and whether the true levels overflow."""
        h1, h2 = self.h1, self.h2
        if self.noise is not None:
            e1, e2 = self.noise.row(k)
            m1, m2 = sensors.read(self.readout, h1, h2, e1, e2)
        else:
            m1, m2 = h1, h2
        return m1, m2, self.u, bool(model.overflowing(h1, h2, self.k_true))

    def disturb(self, k: int, d: tuple[float, float] | None) -> None:
        if d is not None:
            self.d = d

    def apply(self, u_v: float, seq: int | None) -> None:
        """Hold ``u_v`` (V) over the next period: the true levels one period ahead."""
        self.u = u_v
        q, o = self.d
        self.h1, self.h2 = model.step(self.h1, self.h2, u_v, q, o, self.k_true, self.ts, self.sub)


def body(agent: Agent) -> None:
    PlantSide(agent, SimTanks(agent.scenario)).serve()


AGENT = AgentKind("plant", PlantAgentConfig, body, clock=True, critical=True)
