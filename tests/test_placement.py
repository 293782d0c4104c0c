"""CPU placement (agents.bus.session.place_threads), seen from outside on a real `twotank run`:
in lock-step the plant (critical path) is pinned to one core and the metrics agent (a listener)
to the others; in realtime nothing is pinned (a realtime loop waits on the clock, and pinned to one
core a run would lose half the machine when it is loaded); and an agent starts one OpenBLAS thread,
not one per CPU, unless the user says how many."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from test_agents_safety import REALTIME, Lab, _pid_of


def allowed_cpus(pid: int) -> set[int]:
    return os.sched_getaffinity(pid)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="placement needs two CPUs")
@pytest.mark.parametrize("mode", ["lockstep", pytest.param("realtime", marks=pytest.mark.realtime)])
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


def _blas_threads(verb: str, env: dict[str, str]) -> tuple[str, int]:
    """(OPENBLAS_NUM_THREADS, threads of the process) of ``twotank VERB --help`` run through the
    CLI's entry point, as the launcher and every agent are (the verb's modules imported), then numpy."""
    import subprocess
    import sys
    code = ("import agents.apps.cli\n"
            f"try:\n    agents.apps.cli.main([{verb!r}, '--help'])\nexcept SystemExit:\n    pass\n"
            "import numpy, os, sys\n"
            "print(os.environ.get('OPENBLAS_NUM_THREADS', 'unset'), len(os.listdir('/proc/self/task')), file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60, check=True)
    value, threads = out.stderr.split()[-2:]
    return value, int(threads)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="OpenBLAS starts one thread per CPU")
@pytest.mark.parametrize("verb", ["agent", "run"])
def test_a_lab_process_starts_one_openblas_thread_unless_the_user_sets_how_many(verb):
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parent.parent)
    default, n_default = _blas_threads(verb, env)
    user, n_user = _blas_threads(verb, {**env, "OPENBLAS_NUM_THREADS": "2"})
    assert (default, user) == ("1", "2")
    assert n_user == n_default + 1, (n_default, n_user)  # the user's pool: one more thread
