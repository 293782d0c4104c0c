"""CPU placement (agents.runtime.session.place_threads), seen from outside on a real `twotank run`:
in lock-step the plant (critical path) is pinned to one core and the metrics agent (a listener)
to the others; in realtime nothing is pinned (a realtime loop waits on the clock, and pinned to one
core a run would lose half the machine when it is loaded)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from test_agents_safety import REALTIME, Lab, _pid_of


def allowed_cpus(pid: int) -> set[int]:
    return os.sched_getaffinity(pid)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="placement needs two CPUs")
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_lockstep_pins_the_critical_path_realtime_pins_nothing(tmp_path: Path, mode):
    sets = ("duration_s=3000",) if mode == "lockstep" else (*REALTIME, "duration_s=60")
    lab = Lab(tmp_path, *sets)
    try:
        lab.wait_seq(20, timeout_s=90)
        marker = f"router.listen=[\"tcp/127.0.0.1:{lab.port}\"]"
        plant, metrics = (allowed_cpus(_pid_of(f"agent {k}", marker)) for k in ("plant", "metrics"))
    finally:
        lab.close()
    everything = os.sched_getaffinity(0)
    if mode == "lockstep":
        assert len(plant) == 1 and metrics == everything - plant, (plant, metrics)
    else:
        assert plant == everything and metrics == everything, (plant, metrics)
