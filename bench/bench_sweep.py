"""Benchmark of `twotank sweep` (agents.apps.sweep). Prints figures, asserts nothing.

    python bench/bench_sweep.py [--variants 10000] [--workers 2] [--block 2048]

1. The headline: deploy/sweeps/paper-robustness.toml as shipped — NTSMC, BC and IBC on 10,000
   plants of paper-external (1000 s at Ts = 0.1 s: 10,000 samples; pump and both outlets ±15 %,
   sensor noise 0..0.1 cm), every metric, 30,000 (variant, law) runs — on ``--workers`` worker
   processes: wall time, runs/s, CPU seconds of the workers, their peak RSS. Target: ≤ 60 s on
   2 cores.
2. The floor, in the same run: the bare numpy loop (law step + plant step, nothing else:
   bench/floors.py) on 300 variants of the same scenario in this process, and the batch engine
   with every metric on the same 300 variants, CPU seconds, best of 3, interleaved: the engine's
   ratio to the floor is the figure a change must not raise (both measured under the same load).
   The headline's CPU per run is also given as a ratio to the floor's CPU per run.
3. Memory bounded by the block: peak RSS of one process running 1 block of 512 and 1 of 2048
   variants (the table of results is the only thing that grows with N: ~0.6 kB a run).

The machine is shared: the load average is printed before and after; the CPU seconds of (1) are
what the run would need on an idle machine (wall ≈ CPU / workers there).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import floors  # noqa: E402  (bench/floors.py, beside this script)
from agents.loop.scenario import load_scenario  # noqa: E402
from agents.loop.batch import run_block  # noqa: E402


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def headline(variants: int, workers: int, block: int, floor_ms: float) -> None:
    spec = ROOT / "deploy" / "sweeps" / "paper-robustness.toml"
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, XDG_CONFIG_HOME=f"{tmp}/c", XDG_DATA_HOME=f"{tmp}/d", XDG_CACHE_HOME=f"{tmp}/k")
        cmd = [sys.executable, "-m", "agents.apps.cli", "sweep", str(spec), "--out", f"{tmp}/out", "--workers",
               str(workers), "--no-figures", "--quiet", "--set", f"variants={variants}", "--set", f"block={block}"]
        c0, t0 = children_cpu(), time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
        wall, cpu = time.perf_counter() - t0, children_cpu() - c0
        if p.returncode != 0:
            print(p.stderr)
            raise SystemExit(1)
        rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        runs = variants * 3
        inner = [ln for ln in p.stdout.splitlines() if " runs in " in ln]
    print(f"\n1. {spec.name}: {variants:,} variants x 3 laws = {runs:,} runs of 1000 s (10,000 samples each), "
          f"every metric, {workers} worker(s), block {block}")
    print(f"   whole command (start-up, planning, Parquet + CSV): {wall:.1f} s wall, {runs / wall:,.0f} runs/s")
    if inner:
        print(f"   the sweep itself: {inner[0].strip()}")
    print(f"   CPU of the command and its workers: {cpu:.1f} s ({cpu / runs * 1e3:.2f} ms a run) -> "
          f"{cpu / workers:.1f} s on {workers} idle cores; peak RSS of a process {rss:.0f} MB")
    print(f"   CPU a run / the floor's CPU a run (2., 300 variants in one block): {cpu / runs * 1e3 / floor_ms:.2f}")
    print(f"   target: <= 60 s on 2 cores")


def floor(n: int) -> float:
    """Section 2; returns the floor's ms a run."""
    sc = load_scenario("paper-external")
    rng = np.random.default_rng(0)
    kp, s1 = rng.uniform(0.85, 1.15, n), rng.uniform(0.85, 1.15, n)
    plant = {"Kp_scale": kp, "s1_scale": s1}
    bare, eng = [], []  # CPU seconds of this process: what a shared machine's load does not inflate
    for _ in range(3):
        c0 = time.process_time()
        floors.batch(sc, "ibc", plant)
        bare.append(time.process_time() - c0)
        c0 = time.process_time()
        run_block(sc, sc.gains("ibc"), {"plant": plant}, n)
        eng.append(time.process_time() - c0)
    f, e = min(bare), min(eng)
    print(f"\n2. floor, same scenario, {n} variants of ibc in one process, CPU seconds, best of 3:")
    print(f"   the bare numpy loop (law + plant):     {f:.2f} s, {n / f:,.0f} runs per CPU s")
    print(f"   the batch engine with every metric:    {e:.2f} s, {n / e:,.0f} runs per CPU s")
    print(f"   engine / floor {e / f:.2f}")
    return f / n * 1e3


def memory() -> None:
    print("\n3. peak RSS of one process running one block (ibc, paper-external, 1000 s):")
    for b in (512, 2048):
        code = ("import numpy as np, resource; from agents.loop.scenario import load_scenario; "
                "from agents.loop.batch import run_block; sc = load_scenario('paper-external'); "
                f"run_block(sc, sc.gains('ibc'), {{'plant': {{'Kp_scale': np.linspace(0.85, 1.15, {b})}}}}, {b}); "
                "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT).stdout.strip()
        print(f"   block {b:>5}: {float(out):.0f} MB")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", type=int, default=10000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--block", type=int, default=2048)
    ap.add_argument("--floor-variants", type=int, default=300)
    a = ap.parse_args()
    print(f"bench_sweep: {os.cpu_count()} cores, {load()} (the machine may be shared: see the CPU figures)")
    floor_ms = floor(a.floor_variants)
    headline(a.variants, a.workers, a.block, floor_ms)
    memory()
    print(f"\n{load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
