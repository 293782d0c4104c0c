"""Benchmark of the in-process closed loop (agents.loop.simulate). Prints figures, asserts nothing.

    PYTHONPATH=. python bench/bench_simulate.py [--scenario paper-nominal] [--quick]

1. One 1000 s run per law (Ts = 0.1 s, 10,000 samples, RK4 with the scenario's substeps) on
   plain floats: wall time of the loop and of the whole call (schedule, prepare, trace arrays,
   metrics), and × real time. Target (issue 2): ≥ 20,000× real time. The floor, in the same run:
   the bare float loop (law step + plant step, bench/floors.py); the whole call's ratio to it, in
   CPU seconds of this process (what a shared machine's load inflates least), is the figure a
   change must not raise.
2. Batches of 1,000 and 10,000 variants (plant pump factor 0.8..1.2) on numpy: wall time,
   × real time per variant, peak RSS. Target: 10,000 variants in ≤ 10 s on 2 cores. The floor:
   the bare numpy loop over the same 1,000 plants (bench/floors.py), and the batch's ratio to it
   (CPU seconds).
3. The same closed loop (law bc, controller ZOH) integrated sample by sample with
   scipy.integrate.solve_ivp, as a wall-time ratio to the RK4 loop, and every method's error on
   h1 against a near-exact solution (solve_ivp DOP853, rtol = atol = 1e-12, per sample).

Figures depend on the load of the machine: the load average is printed first.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import floors  # noqa: E402  (bench/floors.py, beside this script)
from agents.loop import batch  # noqa: E402
from agents.loop import simulate as S  # noqa: E402
from agents.kernels.laws import LAWS  # noqa: E402
from agents.kernels.plant import model as plant_model  # noqa: E402
from agents.loop.scenario import load_scenario  # noqa: E402


def rss_mb(who=resource.RUSAGE_SELF) -> float:
    """Peak resident set size so far, MB (Linux reports KiB)."""
    return resource.getrusage(who).ru_maxrss / 1024.0


def bench_single(sc, repeat: int) -> None:
    sim_s = sc.n_samples * sc.ts_s
    print(f"\n1. one run: {sc.name}, {sim_s:g} s at Ts = {sc.ts_s} s ({sc.n_samples} samples), "
          f"RK4 x {sc.substeps}, plain floats; best / median of {repeat}")
    print(f"   {'law':<13} {'loop ms':>14} {'x real time':>18} {'whole call ms':>14} {'x real time':>12}"
          f" {'CPU ms: call / floor':>21} {'ratio':>6}")
    for law in LAWS:
        cfg = sc.gains(law)
        loops, calls, cpus, bare = [], [], [], []
        for _ in range(repeat):  # the floor interleaved with the runs: both under the same load
            c0 = time.process_time()
            floors.single(sc, law)
            bare.append(time.process_time() - c0)
            c0, t0 = time.process_time(), time.perf_counter()
            res = S.simulate(sc, cfg)
            calls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            loops.append(res.wall_s)
        lb, lm, cb, fb, ub = min(loops), statistics.median(loops), min(calls), min(bare), min(cpus)
        print(f"   {law:<13} {lb * 1e3:6.1f} / {lm * 1e3:5.1f} {sim_s / lb:9,.0f} / {sim_s / lm:6,.0f} "
              f"{cb * 1e3:14.1f} {sim_s / cb:12,.0f} {ub * 1e3:10.1f} / {fb * 1e3:8.1f} {ub / fb:6.2f}")


def bench_batch(sc, sizes, laws, workers_list) -> None:
    sim_s = sc.n_samples * sc.ts_s
    print(f"\n2. batches: {sc.name}, {sim_s:g} s each, plant Kp_scale = linspace(0.8, 1.2, B), numpy, "
          "blocks of 2048 variants, final levels only (no traces)")
    print(f"   {'law':<6} {'B':>6} {'workers':>7} {'wall s':>8} {'x real time / variant':>22} {'peak RSS MB':>12}")
    for law in laws:
        for b in sizes:
            for w in workers_list:
                t0 = time.perf_counter()
                res = batch.run(sc, sc.gains(law), plant={"Kp_scale": np.linspace(0.8, 1.2, b)}, workers=w,
                                metrics=False)
                wall = time.perf_counter() - t0
                mem = rss_mb() if w == 1 else max(rss_mb(), rss_mb(resource.RUSAGE_CHILDREN))
                print(f"   {law:<6} {b:>6} {w:>7} {wall:8.2f} {sim_s * b / wall:22,.0f} {mem:12.0f}"
                      f"   (h1 final {res.final_h1_cm.min():.3f}..{res.final_h1_cm.max():.3f} cm)")
    b = min(sizes)
    t0 = time.perf_counter()
    res = batch.run(sc, sc.gains(laws[0]), plant={"Kp_scale": np.linspace(0.8, 1.2, b)}, metrics=True)
    wall = time.perf_counter() - t0
    worst = max(p.steady_error_pct for m in res.metrics for p in m.plateaus)
    print(f"   {laws[0]:<6} {b:>6} {1:>7} {wall:8.2f} {sim_s * b / wall:22,.0f} {rss_mb():12.0f}"
          f"   with metrics=True (one Metrics per variant; worst steady error {worst:.2f} %)")
    print(f"   floor: the bare numpy loop over the same {b} plants, and the batch (workers 1, no metrics) / floor,"
          " CPU seconds, best of 3, interleaved:")
    for law in laws:
        kp = {"Kp_scale": np.linspace(0.8, 1.2, b)}
        cpus, bare = [], []
        for _ in range(3):
            t0 = time.process_time()
            floors.batch(sc, law, kp)
            bare.append(time.process_time() - t0)
            t0 = time.process_time()
            batch.run(sc, sc.gains(law), plant=kp, metrics=False)
            cpus.append(time.process_time() - t0)
        print(f"   {law:<6} {b:>6} floor {min(bare):6.2f} s, batch {min(cpus):6.2f} s: batch / floor "
              f"{min(cpus) / min(bare):5.2f}")


def closed_loop_ivp(sc, law: str, method: str, rtol: float, atol: float):
    """The closed loop with the plant integrated over each sample interval by solve_ivp (u, q_in
    and the outlet scale held: the controller's zero-order hold), in the documented step order."""
    from scipy.integrate import solve_ivp

    spec, cfg = LAWS[law], sc.gains(law)
    P = spec.prepare(cfg, plant_model.coefficients(sc.model_params()), sc.ts_s)
    kt = plant_model.coefficients(sc.plant_params())
    sch = S.schedule(sc)
    h1, h2 = sc.initial.h1_cm, sc.initial.h2_cm
    smp, ref = S.LevelsSample(0.0, 0, h1, h2), S.ReferenceSample()
    state = spec.init(P, smp)
    H1 = np.empty(sc.n_samples + 1)
    H1[0] = h1
    fun = plant_model.derivatives
    for k in range(sc.n_samples):
        t = float(sch.t[k])
        smp.t, smp.seq, smp.h1, smp.h2 = t, k, h1, h2
        ref.r, ref.r_dot, ref.r_ddot = float(sch.r[k]), float(sch.r_dot[k]), float(sch.r_ddot[k])
        u, state, _ = spec.step(smp, ref, state, P)
        inp = (min(max(u, 0.0), 12.0), float(sch.q_in[k]), float(sch.outlet1[k]))
        sol = solve_ivp(fun, (t, float(sch.t[k + 1])), (h1, h2), method=method, rtol=rtol, atol=atol,
                        args=(inp, kt))
        h1 = min(max(float(sol.y[0, -1]), 0.0), kt.h_max)
        h2 = min(max(float(sol.y[1, -1]), 0.0), kt.h_max)
        H1[k + 1] = h1
    return H1


def bench_ivp(sc, law: str) -> None:
    import msgspec

    print(f"\n3. accuracy and cost: {sc.name}, law {law}, the plant integrated between samples "
          "(controller ZOH); error = max |h1 - h1_ref| over the run")
    t0 = time.perf_counter()
    ref = closed_loop_ivp(sc, law, "DOP853", 1e-12, 1e-12)
    t_ref = time.perf_counter() - t0
    rows = []
    for sub in (1, 4, 64):
        s2 = msgspec.structs.replace(sc, substeps=sub)
        best = min(S.simulate(s2, s2.gains(law), metrics=False).wall_s for _ in range(3))
        h1 = S.simulate(s2, s2.gains(law), metrics=False).h1_cm
        rows.append((f"RK4 fixed, {sub} substep(s) per Ts (agents.loop.simulate)", best, np.abs(h1 - ref).max()))
    for method, rtol, atol in (("RK45", 1e-3, 1e-6), ("RK45", 1e-6, 1e-9), ("LSODA", 1e-6, 1e-9)):
        t0 = time.perf_counter()
        h1 = closed_loop_ivp(sc, law, method, rtol, atol)
        rows.append((f"solve_ivp {method}, rtol={rtol:g}, atol={atol:g}", time.perf_counter() - t0,
                     np.abs(h1 - ref).max()))
    rows.append(("solve_ivp DOP853, rtol=atol=1e-12 (the reference)", t_ref, 0.0))
    base = rows[0][1]
    print(f"   {'method':<55} {'wall s':>8} {'/ RK4x1':>9} {'max |err| cm':>13}")
    for name, wall, err in rows:
        print(f"   {name:<55} {wall:8.3f} {wall / base:9.1f} {err:13.2e}")
    print("   (python-control is not a dependency of this project; not measured)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_simulate", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-nominal")
    ap.add_argument("--quick", action="store_true", help="smaller batches, fewer repeats, no 10,000 batch")
    args = ap.parse_args(argv)
    sc = load_scenario(args.scenario)
    la = os.getloadavg()
    print(f"bench_simulate: python {sys.version.split()[0]}, numpy {np.__version__}, "
          f"{os.cpu_count()} CPUs, load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} "
          "(other work on the machine slows every figure)")
    bench_single(sc, 3 if args.quick else 7)
    if args.quick:
        bench_batch(sc, [1000], ["bc"], [1])
    else:
        bench_batch(sc, [1000, 10000], ["bc", "ntsmc"], [1, 2])
    bench_ivp(sc, "bc")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
