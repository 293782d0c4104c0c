"""The rig's two tanks behind an emulated board (the Python emulator, :mod:`agents.rig.emulator`,
and the board simulator, :mod:`agents.rig.boardsim`): the sim plant's own kernel advanced in the
caller's time, with the scenario's disturbances on the experiment clock.

Pure kernel: numpy-level code of the plant and scheduler kernels, no I/O.
"""

from __future__ import annotations

import math

import msgspec

from agents.plant.model import PlantParams, coefficients, step
from agents.scenario import Scenario
from agents.scheduler.kernel import disturbance


def plant_of(overrides: dict[str, float], scenario: Scenario) -> PlantParams:
    """The emulated tanks' PlantParams: the scenario's plant with an emulated rig's ``plant``
    overrides (model mismatch: the real rig is not its model)."""
    base = scenario.plant_params()
    return msgspec.structs.replace(base, **overrides) if overrides else base


class Tanks:
    """The rig's two tanks behind an emulated board: the plant kernel (:func:`agents.plant.model.step`,
    the sim plant's integration step) advanced in the caller's time (s) under the pump voltage in
    force, with the scenario's disturbances on the experiment clock.

    The experiment clock starts at ``start(now)`` (the first valid pump command). Until then the
    tanks are held at the scenario's initial levels: the host's startup time must not drain them
    (the sim plant starts at those levels at sample 0 however long its peers take to come up).
    Below ``dead_zone_v`` the pump moves no water.
    """

    def __init__(self, plant: PlantParams, scenario: Scenario, now: float, dead_zone_v: float = 0.0):
        self.scenario = scenario
        self.k = coefficients(plant)
        self.h_step_s = scenario.ts_s / scenario.substeps  # the integration step the sim plant uses
        self.h1, self.h2 = scenario.initial.h1_cm, scenario.initial.h2_cm
        self.dead_zone_v = dead_zone_v
        self.t_plant = now
        self.t_exp0: float | None = None  #: the caller's time of the experiment's start

    def start(self, now: float) -> None:
        """Start the experiment clock at ``now`` (no-op once started)."""
        if self.t_exp0 is None:
            self.t_exp0 = now

    def advance(self, now: float, u_v: float) -> None:
        """Integrate from ``t_plant`` to ``now`` (s) under a pump voltage ``u_v`` (V) held constant."""
        dt = now - self.t_plant
        if dt <= 0:
            return
        if self.t_exp0 is None:
            self.t_plant = now
            return
        u = 0.0 if u_v < self.dead_zone_v else u_v
        q, outlet = disturbance(self.t_plant - self.t_exp0, self.scenario.disturbances)
        n = max(1, math.ceil(dt / self.h_step_s - 1e-9))
        self.h1, self.h2 = step(self.h1, self.h2, u, q, outlet, self.k, dt, n)
        self.t_plant = now
