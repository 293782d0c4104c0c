"""Bus benchmark: lock-step speed, per-step time vs the bare Zenoh round trip, realtime jitter/latency.

    PYTHONPATH=. python bench/bench_bus.py [--steps 3000] [--quick]

Prints, in one run:
1. the bare round-trip chain: two processes ping-ponging 40-byte messages (callback -> queue ->
   main thread, the agents' hand-off) through a `twotank router`, and peer to peer;
2. lock-step x real time of deploy/paper-nominal.toml (through the router, and with peer links)
   and deploy/paper-comparison.toml (three rigs on one router), from the plant's `run.end` event
   (sample 0 to sample N, start-up excluded), and the per-step time next to the round trip;
3. realtime period jitter (deadline -> publish lateness) and sample -> pump-command latency,
   p50/p99, at Ts = 0.1 s and 0.01 s.
Targets (issue 3): lock-step >= 150x via the router, >= 250x peer to peer; per-step <= 1.5x the
round trip; jitter p99 <= 2 ms; latency p99 <= 3 ms. The machine is shared: figures are pessimistic.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents.apps.launcher import free_port  # noqa: E402

ENV = dict(os.environ, PYTHONPATH=str(ROOT))
PLACED = True  # zenoh.cpu_placement of every run (--no-placement: false)


def compile_project(skip: bool = False) -> str:
    """Compile ``agents`` and ``twotank_msgs`` to bytecode (``__pycache__``, as pip does for an
    installed package) when this Python would not write it itself (PYTHONDONTWRITEBYTECODE, set on
    the project's machines: an editable checkout then compiles its ~100 modules from source in every
    process, 0.05-0.1 s of CPU each); ``skip``: leave the checkout as it is. The line that says so."""
    import compileall

    if not sys.dont_write_bytecode:
        return "bytecode: Python writes it as it imports (the runs after the first use it)"
    if skip:
        return ("bytecode: none written (PYTHONDONTWRITEBYTECODE is set, --no-compile): every process compiles "
                "the project's modules from source")
    ok = all(compileall.compile_dir(ROOT / pkg, quiet=1) for pkg in ("agents", "twotank_msgs"))
    return ("bytecode: PYTHONDONTWRITEBYTECODE is set here, so the project's modules were compiled first "
            f"(python -m compileall agents twotank_msgs{', with errors' if not ok else ''}), as pip does for "
            "an installed package; --no-compile measures without")

PINGPONG = r'''
import json, queue, sys, time, zenoh
role, mode, ep, n, placed = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5] == "1"
c = zenoh.Config()
c.insert_json5("mode", json.dumps(mode))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
if mode == "peer" and role == "ping":
    c.insert_json5("listen/endpoints", json.dumps([ep]))
else:
    c.insert_json5("connect/endpoints", json.dumps([ep]))
    c.insert_json5("connect/timeout_ms", "-1")
if placed:
    from agents.bus.session import place_threads
    place_threads("critical", [ep])  # the agents' placement (zenoh.cpu_placement)
s = zenoh.open(c)
inkey, outkey = ("bench/pong", "bench/ping") if role == "ping" else ("bench/ping", "bench/pong")
q = queue.SimpleQueue()
sub = s.declare_subscriber(inkey, lambda smp: q.put(smp.payload.to_bytes()))
pub = s.declare_publisher(outkey, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
tok = s.liveliness().declare_token("bench/alive/" + role)
if role == "ping":
    ls = s.liveliness().declare_subscriber("bench/alive/pong", zenoh.handlers.FifoChannel(8), history=True)
    ls.recv(); time.sleep(0.3)
    for i in range(200): pub.put(b"x" * 40); q.get(timeout=10)
    t0 = time.perf_counter()
    for i in range(n): pub.put(b"x" * 40); q.get(timeout=10)
    print((time.perf_counter() - t0) / n)
    pub.put(b"stop")
else:
    while True:
        b = q.get()
        if b == b"stop": break
        pub.put(b)
s.close()
'''


def round_trip(mode: str, n: int, placed: bool = True, port: int | None = None) -> float:
    """Mean seconds per round trip of the bare ping-pong chain (mode: 'router' or 'peer'); placed:
    the three processes on one core as the agents' critical path (agents/bus/session.py), else
    left to the kernel (zenoh.cpu_placement = false); port: the endpoint's (default: a free one)."""
    port = port or free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env, flag = ENV, "1" if placed else "0"
    procs = []
    try:
        if mode == "router":
            procs.append(subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen", ep]
                                          + (["--cpu-placement"] if placed else []),
                                          cwd=ROOT, env=env, stderr=subprocess.DEVNULL))
        zmode = "client" if mode == "router" else "peer"
        ping = subprocess.Popen([sys.executable, "-c", PINGPONG, "ping", zmode, ep, str(n), flag], env=env,
                                stdout=subprocess.PIPE, text=True)
        procs.append(ping)
        if mode == "peer":
            time.sleep(0.5)
        procs.append(subprocess.Popen([sys.executable, "-c", PINGPONG, "pong", zmode, ep, "0", flag], env=env))
        out, _ = ping.communicate(timeout=120)
        return float(out.strip())
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(10)


def _descendants(pid: int) -> list[int]:
    """Every descendant process of ``pid`` (from /proc/<pid>/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = list(Path(f"/proc/{p}/task").glob("*/children"))
        except OSError:  # it exited meanwhile
            continue
        for ch in tasks:
            try:
                kids = [int(x) for x in ch.read_text().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out


def _label(pid: int) -> str | None:
    """The agent name (``--name``), ``router`` or ``launcher`` of a process of a `twotank run`."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    argv = [a.decode() for a in argv]
    if "--name" in argv:
        i = argv.index("--name")
        rig = argv[argv.index("--rig") + 1] if "--rig" in argv else ""
        return f"{rig}/{argv[i + 1]}"
    if "router" in argv:
        return "router"
    return None


def _schedstat(pid: int) -> tuple[int, int, int] | None:
    """(ns on a CPU, ns runnable but waiting for a CPU, times scheduled in), summed over the threads."""
    run = wait = n = 0
    try:
        for t in Path(f"/proc/{pid}/task").iterdir():
            try:
                a, b, c = (int(x) for x in (t / "schedstat").read_text().split())
            except (OSError, ValueError):
                continue
            run, wait, n = run + a, wait + b, n + c
    except OSError:
        return None
    return run, wait, n


def run_deploy(deploy: str, *sets: str) -> dict:
    """`twotank run` a deploy file; the `run.end` events' data (per plant), the launcher's wall and
    ``cpu``: per process (agent name, router, launcher), its scheduler counters sampled every 0.1 s
    as [(t, (run_ns, wait_ns, slices))], t on this process's perf_counter, plus ``t_up``: when the
    launcher said every agent was up (the plants start stepping then)."""
    with tempfile.TemporaryDirectory() as d:
        args = [sys.executable, "-m", "agents.apps.cli", "run", deploy, "--out", d, "--no-progress"]
        if not PLACED:
            sets = (*sets, "zenoh.cpu_placement=false")
        for s in sets:
            args += ["--set", s]
        t0 = time.perf_counter()
        p = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        err: list[str] = []
        t_up: list[float] = []

        def read_err():
            for line in p.stderr:
                err.append(line)
                if not t_up and " agents up on " in line:
                    t_up.append(time.perf_counter())

        reader = threading.Thread(target=read_err, daemon=True)
        reader.start()
        series: dict[str, list] = {"launcher": []}
        labels: dict[int, str | None] = {}
        while p.poll() is None and time.perf_counter() - t0 < 600:
            now = time.perf_counter()
            for pid in [p.pid] + _descendants(p.pid):
                if pid not in labels:
                    labels[pid] = "launcher" if pid == p.pid else _label(pid)
                st = _schedstat(pid) if labels[pid] else None
                if st is not None:
                    series.setdefault(labels[pid], []).append((now, st))
            time.sleep(0.1)  # coarse: reading /proc costs CPU too, and the window is interpolated
        if p.poll() is None:
            p.kill()
        p.wait()
        reader.join(5)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"{deploy} {sets}: exit {p.returncode}\n{''.join(err)[-2000:]}")
        ends = [json.loads(x) for x in (Path(d) / "events.jsonl").read_text().splitlines() if '"run.end"' in x]
        return {"ends": [e["data"] for e in ends], "wall_s": wall, "cpu": series, "t_up": t_up[0] if t_up else None}


TICK = r'''
import sys, time
ts, n = float(sys.argv[1]), int(sys.argv[2])
late, nxt = [], time.perf_counter()
for k in range(n):
    nxt += ts
    while (r := nxt - time.perf_counter()) > 0:
        time.sleep(r)
    late.append(time.perf_counter() - nxt)
late.sort()
print(late[len(late) // 2] * 1e3, late[min(len(late) - 1, int(0.99 * len(late)))] * 1e3, late[-1] * 1e3)
'''


def deadline_floor(ts: float, duration_s: float) -> subprocess.Popen:
    """A bare Python deadline loop (sleep to ``next += Ts``, nothing else) for ``duration_s``, run next
    to a realtime run: its lateness p50/p99/max (ms, on stdout) is what the machine itself allows
    (a VM whose vCPUs are paused for tens of ms shows it here too)."""
    return subprocess.Popen([sys.executable, "-c", TICK, str(ts), str(int(duration_s / ts))],
                            stdout=subprocess.PIPE, text=True)


def _at(series: list, t: float) -> tuple[float, ...] | None:
    """A process's counters at time t, interpolated between the two samples around it."""
    for (ta, a), (tb, b) in zip(series, series[1:]):
        if ta <= t <= tb:
            f = (t - ta) / (tb - ta) if tb > ta else 0.0
            return tuple(x + f * (y - x) for x, y in zip(a, b))
    return None


def breakdown(r: dict) -> str:
    """Per process, over the middle 80 % of the run (start-up and teardown excluded): CPU time,
    time runnable but waiting for a core, and times scheduled in, per step. Shows who shares the
    2 cores with the critical path (plant -> router -> controller -> router -> plant)."""
    if r["t_up"] is None or not r["ends"]:
        return "   (no breakdown: start of the run not seen)"
    e = max(r["ends"], key=lambda x: x["wall_s"])
    ta, tb = r["t_up"] + 0.1 * e["wall_s"], r["t_up"] + 0.9 * e["wall_s"]
    steps = 0.8 * e["samples"] * len(r["ends"])  # steps of every rig in the window
    rows, tot_run, tot_wait = [], 0.0, 0.0
    for name, ser in sorted(r["cpu"].items()):
        a, b = _at(ser, ta), _at(ser, tb)
        if a is None or b is None:
            continue
        run_ns, wait_ns, sl = ((y - x) / steps for x, y in zip(a, b))
        tot_run += run_ns
        tot_wait += wait_ns
        rows.append(f"{name}: cpu {run_ns / 1e3:5.1f} / wait {wait_ns / 1e3:5.1f} us, {sl:4.1f} wake-ups")
    per = e["wall_s"] / e["samples"] * 1e6 / len(r["ends"])
    head = (f"   per step ({per:.0f} us of wall, {2 * per:.0f} us of 2 cores): all processes cpu {tot_run / 1e3:.0f} us,"
            f" runnable-waiting {tot_wait / 1e3:.0f} us")
    return head + "\n" + "\n".join("     " + "; ".join(rows[i:i + 2]) for i in range(0, len(rows), 2))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=3000, help="lock-step samples per run (Ts = 0.1 s)")
    ap.add_argument("--quick", action="store_true", help="shorter realtime runs")
    ap.add_argument("--no-placement", action="store_true",
                    help="run everything with zenoh.cpu_placement = false (the kernel places the processes)")
    ap.add_argument("--parts", default="rt,lockstep,realtime",
                    help="comma-separated subset of rt,lockstep,realtime,comparison to run (default: all but "
                         "comparison is implied by lockstep)")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    n = args.steps
    print(f"bench_bus: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start "
          "(shared machine: figures are pessimistic)")

    nan = float("nan")
    global PLACED
    placed = PLACED = not args.no_placement
    rts = {(m, pl): round_trip(m, n, pl) if "rt" in parts else nan
           for m in ("router", "peer") for pl in ((True, False) if placed else (False,))}
    rt_router, rt_peer = rts[("router", placed)], rts[("peer", placed)]
    print("\n1. bare Zenoh round-trip chain (2 processes, 40 B, callback->queue hand-off)")
    for (m, pl), rt in rts.items():
        where = "on one core, as the agents" if pl else "spread by the kernel     "
        label = "via a Python router" if m == "router" else "peer to peer       "
        print(f"   {label}, {where}: {rt * 1e6:7.1f} us/round trip  ({0.1 / rt:6.0f}x real time at Ts=0.1 s)")
    print(f"   (per-step ratios below are against the chain placed as the agents are: "
          f"{'one core' if placed else 'spread'}; zenoh.cpu_placement = {str(placed).lower()})")

    dur = f"duration_s={n * 0.1:g}"
    res = {}
    if "lockstep" in parts:
        res["paper-nominal, router"] = (run_deploy("deploy/paper-nominal.toml", dur), rt_router, 150)
        res["paper-nominal, peer links"] = (run_deploy("deploy/paper-nominal.toml", dur, 'zenoh.mode="peer"'), rt_peer, 250)
    if "lockstep" in parts or "comparison" in parts:
        res["paper-comparison (3 rigs), router"] = (run_deploy("deploy/paper-comparison.toml", dur), rt_router, None)
    print(f"\n2. lock-step, {n} samples of Ts = 0.1 s per rig (plant's sample 0 -> N, start-up excluded)")
    print(f"   {'run':36s} {'x real time':>12s} {'per step':>10s} {'/ round trip':>13s} {'(/ spread rt)':>14s}  target")
    for name, (r, rt, target) in res.items():
        rt_spread = rts[("router" if rt is rt_router else "peer", False)]
        for i, e in enumerate(r["ends"]):
            per = e["wall_s"] / e["samples"]
            tgt = f">= {target}x, <= 1.5x rt" if target else "(3 rigs share 2 cores)"
            label = name if len(r["ends"]) == 1 else f"{name} #{i}"
            print(f"   {label:36s} {e['x_real_time']:11.1f}x {per * 1e6:8.1f}us {per / rt:12.2f}x {per / rt_spread:13.2f}x  {tgt}")
        print(f"   {'':36s} (whole `twotank run`, start-up and teardown included: {r['wall_s']:.1f} s)")
        print(breakdown(r))

    print("\n3. realtime (wall clock): period jitter = lateness of each sample after its deadline;"
          " latency = levels k published -> pump k received by the plant")
    for ts, dur_s in ((0.1, 10.0 if args.quick else 30.0), (0.01, 5.0 if args.quick else 15.0)) * ("realtime" in parts):
        floor = deadline_floor(ts, dur_s + 3.0)  # covers the run (start-up ~2-3 s)
        r = run_deploy("deploy/paper-realtime.toml", f"ts_s={ts}", f"duration_s={dur_s}")
        f50, f99, fmax = (float(x) for x in floor.communicate(timeout=60)[0].split())
        e = r["ends"][0]
        print(f"   Ts = {ts:5.3f} s, {e['samples']:5d} samples: jitter p50 {e.get('lateness_p50_ms', float('nan')):.3f} ms,"
              f" p99 {e.get('lateness_p99_ms', float('nan')):.3f} ms (target <= 2);"
              f" latency p50 {e.get('latency_p50_ms', float('nan')):.3f} ms, p99 {e.get('latency_p99_ms', float('nan')):.3f} ms"
              f" (target <= 3); watchdog trips {e['watchdog_trips']}")
        print(f"   {'':20s} machine floor (bare Python deadline loop at the same Ts, same time): lateness p50 "
              f"{f50:.3f} ms, p99 {f99:.3f} ms, max {fmax:.1f} ms")
    print(f"\nload average at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
