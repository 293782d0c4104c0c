"""Benchmark of the safety gate (agents.apps.launcher.gate) against its floor, one in-process
``simulate`` run of the same scenario, both in this process. Prints figures, asserts nothing.

    flock /work/suite.lock python bench/bench_gate.py [--deploy deploy/rig-emulated.toml]
        [--law bc] [--plants 1000] [--repeat 3]

1. The floor: ``simulate`` of the deploy's scenario (paper-nominal: 1000 s at Ts = 0.1 s, 10,000
   samples) under the law, on plain floats: best of ``--repeat``, wall and CPU time.
2. The gate as ``twotank run`` runs it: the law on ``--plants`` plants around the rig's model on
   the batch engine, through the plant side's safety, with the rig's sensors, and its verdict:
   best of ``--repeat``, wall and CPU time, and each as a ratio to the floor's.
   Target (issue 28): the gate ≤ ~20× the floor. ``--workers 2`` shares the plants between two
   spawned processes ([gate] workers): their CPU time is counted too.

Both are timed in the same process, one after the other, so a loaded machine loads both; the CPU
times (time.process_time) are the figure a shared machine changes least. The load average is
printed first.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents.apps.launcher.gate import gate  # noqa: E402
from agents.bus.deploy import load_deploy  # noqa: E402
from agents.loop.simulate import simulate  # noqa: E402


def cpu_s() -> float:
    """CPU seconds of this process and of its children that ended (a gate's workers)."""
    return time.process_time() + resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime + \
        resource.getrusage(resource.RUSAGE_CHILDREN).ru_stime


def timed(fn, repeat: int):
    """(best wall s, best CPU s, last result) of ``repeat`` calls of fn()."""
    walls, cpus, out = [], [], None
    for _ in range(repeat):
        w, c = time.perf_counter(), cpu_s()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(cpu_s() - c)
    return min(walls), min(cpus), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--deploy", default="deploy/rig-emulated.toml")
    ap.add_argument("--law", default="bc", help="the controller's law (a registered name)")
    ap.add_argument("--plants", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workers", type=int, default=1, help="[gate] workers (processes sharing the plants)")
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} on {os.cpu_count()} CPUs")
    loaded = load_deploy(args.deploy, [f'rigs.0.agents.controller.law="{args.law}"', f"gate.plants={args.plants}", f"gate.workers={args.workers}"])
    rig = loaded.deploy.rigs[0].name
    scen = loaded.scenarios[rig]
    _, gains = loaded.find_kind(rig, "controller").config.law_gains(scen)
    print(f"\nscenario {scen.name}: {scen.duration_s:g} s at Ts = {scen.ts_s:g} s ({scen.n_samples} samples), law {args.law}")
    fw, fc, _ = timed(lambda: simulate(scen, gains), args.repeat)
    print(f"1. floor, one simulate run:             wall {fw:7.3f} s   CPU {fc:7.3f} s   (best of {args.repeat})")
    gw, gc, v = timed(lambda: gate(loaded), args.repeat)
    print(f"2. gate, {args.plants} plants, {args.workers} worker(s): wall {gw:7.3f} s   CPU {gc:7.3f} s   (best of {args.repeat})")
    print(f"   ratio gate / floor:                  wall {gw / fw:7.1f}x   CPU {gc / fc:7.1f}x   (target <= ~20x)")
    print(f"   verdict: {'passed' if v.passed else 'refused'}; {v.gate}")
    for r in v.reasons:
        print(f"     - {r}")
    print("   figures: " + ", ".join(f"{k} {x:.4g}" for k, x in v.figures.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
