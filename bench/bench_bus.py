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
import queue
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents.launcher import free_port  # noqa: E402

ENV = dict(os.environ, PYTHONPATH=str(ROOT))

PINGPONG = r'''
import json, queue, sys, time, zenoh
role, mode, ep, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
c = zenoh.Config()
c.insert_json5("mode", json.dumps(mode))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
if mode == "peer" and role == "ping":
    c.insert_json5("listen/endpoints", json.dumps([ep]))
else:
    c.insert_json5("connect/endpoints", json.dumps([ep]))
    c.insert_json5("connect/timeout_ms", "-1")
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


def round_trip(mode: str, n: int) -> float:
    """Mean seconds per round trip of the bare ping-pong chain (mode: 'router' or 'peer')."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs = []
    try:
        if mode == "router":
            procs.append(subprocess.Popen([sys.executable, "-m", "agents.cli", "router", "--listen", ep],
                                          cwd=ROOT, env=ENV, stderr=subprocess.DEVNULL))
        zmode = "client" if mode == "router" else "peer"
        ping = subprocess.Popen([sys.executable, "-c", PINGPONG, "ping", zmode, ep, str(n)], env=ENV,
                                stdout=subprocess.PIPE, text=True)
        procs.append(ping)
        if mode == "peer":
            time.sleep(0.5)
        procs.append(subprocess.Popen([sys.executable, "-c", PINGPONG, "pong", zmode, ep, "0"], env=ENV))
        out, _ = ping.communicate(timeout=120)
        return float(out.strip())
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(10)


def run_deploy(deploy: str, *sets: str) -> dict:
    """`twotank run` a deploy file; the `run.end` events' data (per plant) and the launcher's wall."""
    with tempfile.TemporaryDirectory() as d:
        args = [sys.executable, "-m", "agents.cli", "run", deploy, "--out", d, "--no-progress"]
        for s in sets:
            args += ["--set", s]
        t0 = time.perf_counter()
        p = subprocess.run(args, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=600)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"{deploy} {sets}: exit {p.returncode}\n{p.stderr[-2000:]}")
        ends = [json.loads(x) for x in (Path(d) / "events.jsonl").read_text().splitlines() if '"run.end"' in x]
        return {"ends": [e["data"] for e in ends], "wall_s": wall}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=3000, help="lock-step samples per run (Ts = 0.1 s)")
    ap.add_argument("--quick", action="store_true", help="shorter realtime runs")
    args = ap.parse_args()
    n = args.steps
    print(f"bench_bus: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start "
          "(shared machine: figures are pessimistic)")

    rt_router = round_trip("router", n)
    rt_peer = round_trip("peer", n)
    print("\n1. bare Zenoh round-trip chain (2 processes, 40 B, callback->queue hand-off)")
    print(f"   via a Python router : {rt_router * 1e6:7.1f} us/round trip  ({0.1 / rt_router:6.0f}x real time at Ts=0.1 s)")
    print(f"   peer to peer        : {rt_peer * 1e6:7.1f} us/round trip  ({0.1 / rt_peer:6.0f}x real time at Ts=0.1 s)")

    dur = f"duration_s={n * 0.1:g}"
    res = {
        "paper-nominal, router": (run_deploy("deploy/paper-nominal.toml", dur), rt_router, 150),
        "paper-nominal, peer links": (run_deploy("deploy/paper-nominal.toml", dur, 'zenoh.mode="peer"'), rt_peer, 250),
        "paper-comparison (3 rigs), router": (run_deploy("deploy/paper-comparison.toml", dur), rt_router, None),
    }
    print(f"\n2. lock-step, {n} samples of Ts = 0.1 s per rig (plant's sample 0 -> N, start-up excluded)")
    print(f"   {'run':36s} {'x real time':>12s} {'per step':>10s} {'/ round trip':>13s}  target")
    for name, (r, rt, target) in res.items():
        for i, e in enumerate(r["ends"]):
            per = e["wall_s"] / e["samples"]
            tgt = f">= {target}x, <= 1.5x rt" if target else "(3 rigs share 2 cores)"
            label = name if len(r["ends"]) == 1 else f"{name} #{i}"
            print(f"   {label:36s} {e['x_real_time']:11.1f}x {per * 1e6:8.1f}us {per / rt:12.2f}x  {tgt}")
        print(f"   {'':36s} (whole `twotank run`, start-up and teardown included: {r['wall_s']:.1f} s)")

    print("\n3. realtime (wall clock): period jitter = lateness of each sample after its deadline;"
          " latency = levels k published -> pump k received by the plant")
    for ts, dur_s in ((0.1, 10.0 if args.quick else 30.0), (0.01, 5.0 if args.quick else 15.0)):
        r = run_deploy("deploy/paper-realtime.toml", f"ts_s={ts}", f"duration_s={dur_s}")
        e = r["ends"][0]
        print(f"   Ts = {ts:5.3f} s, {e['samples']:5d} samples: jitter p50 {e.get('lateness_p50_ms', float('nan')):.3f} ms,"
              f" p99 {e.get('lateness_p99_ms', float('nan')):.3f} ms (target <= 2);"
              f" latency p50 {e.get('latency_p50_ms', float('nan')):.3f} ms, p99 {e.get('latency_p99_ms', float('nan')):.3f} ms"
              f" (target <= 3); watchdog trips {e['watchdog_trips']}")
    print(f"\nload average at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
