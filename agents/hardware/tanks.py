"""The rig's two tanks behind an emulated board (the Python emulator, :mod:`agents.hardware.emulator`,
and the board simulator, :mod:`agents.hardware.boardsim`): the sim plant's own kernel advanced in the
caller's time, with the scenario's disturbances on the experiment clock and the board's digital
outputs (protocol v2: tank 1's outlet valve, the inflow into tank 2).

Pure kernel: numpy-level code of the plant and scheduler kernels, no I/O.
"""

from __future__ import annotations

import math

import msgspec

from agents.kernels.plant.model import PlantParams, coefficients, step
from agents.hardware.outputs import manual, pour_rate_cm3_s
from agents.hardware.protocol import INFLOW2, OUTLET1_VALVE
from agents.loop.scenario import Scenario
from agents.kernels.reference import disturbance


def plant_of(overrides: dict[str, float], scenario: Scenario) -> PlantParams:
    """The emulated tanks' PlantParams: the scenario's plant with an emulated rig's ``plant``
    overrides (model mismatch: the real rig is not its model)."""
    base = scenario.plant_params()
    return msgspec.structs.replace(base, **overrides) if overrides else base


class Tanks:
    """The rig's two tanks behind an emulated board: the plant kernel (:func:`agents.kernels.plant.model.step`,
    the sim plant's integration step) advanced in the caller's time (s) under the pump voltage in
    force, with the scenario's disturbances on the experiment clock.

    The experiment clock starts at ``start(now)`` (the first valid pump command). Until then the
    tanks are held at the scenario's initial levels: the host's startup time must not drain them
    (the sim plant starts at those levels at sample 0 however long its peers take to come up).
    Below ``dead_zone_v`` (or the plant's own ``pump_dead_zone_v``, the larger) the pump moves
    no water: the plant kernel's dead zone (:func:`agents.kernels.plant.model.pump_voltage`), so
    the emulated rig and a simulated plant with the same dead zone agree.

    Disturbances: those of the scenario that an output in ``driven`` applies (the rig file's
    outputs, on a board that drives them) come only from the board's outputs — valve closed: no
    outflow from tank 1; inflow on: ``inflow2_cm3_s`` into tank 2 (None: the scenario's pour
    rate) — and the others on the scenario's schedule, as a perfect operator would make them.
    ``set_level`` puts a tank at a level (the calibration rehearsal).
    """

    def __init__(self, plant: PlantParams, scenario: Scenario, now: float, dead_zone_v: float = 0.0,
                 driven=(), inflow2_cm3_s: float | None = None):
        self.scenario = scenario
        self.events = manual(scenario.disturbances, driven)  #: the scenario's disturbances played by hand
        self.inflow2_cm3_s = pour_rate_cm3_s(scenario.disturbances) if inflow2_cm3_s is None else inflow2_cm3_s
        self.h_max_cm = plant.h_max_cm
        if dead_zone_v > plant.pump_dead_zone_v:
            plant = msgspec.structs.replace(plant, pump_dead_zone_v=dead_zone_v)
        self.k = coefficients(plant)
        self.h_step_s = scenario.ts_s / scenario.substeps  # the integration step the sim plant uses
        self.h1, self.h2 = scenario.initial.h1_cm, scenario.initial.h2_cm
        self.dead_zone_v = plant.pump_dead_zone_v
        self.t_plant = now
        self.t_exp0: float | None = None  #: the caller's time of the experiment's start

    def start(self, now: float) -> None:
        """Start the experiment clock at ``now`` (no-op once started)."""
        if self.t_exp0 is None:
            self.t_exp0 = now

    def set_level(self, tank: int, h_cm: float) -> float:
        """Put tank 1 or 2 at ``h_cm`` (clamped to 0..h_max); the level set, cm. ValueError on a bad
        tank or a level that is not a finite number."""
        if tank not in (1, 2):
            raise ValueError(f"tank {tank!r}: 1 or 2")
        if not math.isfinite(h_cm):
            raise ValueError(f"level {h_cm!r} cm is not a finite number")
        h = min(max(h_cm, 0.0), self.h_max_cm)
        if tank == 1:
            self.h1 = h
        else:
            self.h2 = h
        return h

    def advance(self, now: float, u_v: float, outputs: int = 0) -> None:
        """Integrate from ``t_plant`` to ``now`` (s) under a pump voltage ``u_v`` (V) and the
        board's digital ``outputs`` (bits) held constant."""
        dt = now - self.t_plant
        if dt <= 0:
            return
        if self.t_exp0 is None:
            self.t_plant = now
            return
        q, outlet = disturbance(self.t_plant - self.t_exp0, self.events)
        if outputs & OUTLET1_VALVE:
            outlet = 0.0
        if outputs & INFLOW2:
            q += self.inflow2_cm3_s
        n = max(1, math.ceil(dt / self.h_step_s - 1e-9))
        self.h1, self.h2 = step(self.h1, self.h2, u_v, q, outlet, self.k, dt, n)
        self.t_plant = now
