"""Recorder benchmark: prints (1) the sustained ingest rate of the recorder's worker into .rrd + MCAP
(bus bytes → decode → map → batched Rerun columns + MCAP chunks; samples/s, and how many were lost),
(2) the same with samples arriving through a real Zenoh router into the recorder agent's inbox
(publisher process → router → recorder process; lost = published − archived), and (3) the
lock-step speed of ``twotank run deploy/paper-nominal.toml`` with and without the recorder.

    PYTHONPATH=. python bench/bench_recorder.py [--samples 200000] [--duration-s 300]

Figures on a shared 2-core machine are pessimistic (other jobs run at the same time).
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from twotank_msgs import Controller, Levels, Pump, Reference, Stream, encode, keys  # noqa: E402
from agents.shells.recorder import archive  # noqa: E402
from agents.shells.recorder.rrd import RrdWriter  # noqa: E402


def bus(n: int, rig: str = "bench"):
    """n encoded samples in the mix of a run: levels, reference, pump, controller per step."""
    out = []
    for k in range(n // 4 + 1):
        t = k * 0.1
        out += [(keys.stream(rig, Stream.LEVELS), encode(Levels(t=t, seq=k, h1=5.0 + k * 1e-4, h2=6.0, u_applied=3.0))),
                (keys.stream(rig, Stream.REFERENCE), encode(Reference(t=t, seq=k, r=10.0))),
                (keys.stream(rig, Stream.PUMP), encode(Pump(t=t, seq=k, u=3.0))),
                (keys.stream(rig, Stream.CONTROLLER),
                 encode(Controller(t=t, seq=k, law="ntsmc", u=3.0, internals={"S": 0.1, "e1": 0.2, "e2": 0.3})))]
    return out[:n]


def bench_worker(n: int, tmp: Path) -> None:
    data = bus(n)
    w = RrdWriter(tmp / "bench.rrd", rigs=["bench"])
    a = archive.ArchiveWriter(tmp / "bench.mcap")
    t0 = time.perf_counter()
    next_flush = t0 + 1.0
    for key, b in data:
        now = time.time_ns()
        msg = w.ingest(key, b, now)
        a.write(key, b, archive.seconds_to_ns(msg.t), now, msg.seq)
        if time.perf_counter() >= next_flush:
            a.flush()
            next_flush += 1.0
    w.close()
    a.close()
    dt = time.perf_counter() - t0
    got = len(archive.read(tmp / "bench.mcap").records)
    print(f"worker (in process): {n} samples in {dt:.2f} s = {n / dt:,.0f} samples/s into .rrd + MCAP, "
          f"{n - got} lost, {w.n_rows} Rerun rows")


PUBLISHER = r"""
import sys, time, zenoh
sys.path.insert(0, sys.argv[3])
from bench.bench_recorder import bus
from agents.bus.deploy import ZenohConfig
from agents.bus.session import open_session
s = open_session(ZenohConfig(connect=[sys.argv[1]], connect_timeout_ms=10000), mode="client")
data = bus(int(sys.argv[2]), "bench")
pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in {k for k, _ in data}}
t0 = time.monotonic()
while not all(p.matching_status for p in pubs.values()) and time.monotonic() - t0 < 20:
    time.sleep(0.01)
t0 = time.perf_counter()
for k, b in data:
    pubs[k].put(b)
print(f"{time.perf_counter() - t0:.3f}", flush=True)
time.sleep(0.5)
s.close()
"""


def bench_agent(n: int, tmp: Path, env: dict) -> None:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    ep = f"tcp/127.0.0.1:{port}"
    dep = tmp / "bench.toml"
    dep.write_text('scenario = "paper-nominal"\n[[rigs]]\nname = "bench"\n[rigs.agents.recorder]\nkind = "recorder"\n')
    py = sys.executable
    router = subprocess.Popen([py, "-m", "agents.apps.cli", "router", "--listen", ep], cwd=ROOT, env=env,
                              stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    # the publisher offers each sample alone, as a realtime rig does: a lock-step recorder would read
    # the batch keys (agents/bus/feed.py), so this one reads every sample on its stream's key
    rec = subprocess.Popen([py, "-m", "agents.apps.cli", "agent", "recorder", "--config", str(dep), "--connect", ep,
                            "--out", str(tmp / "agent"), "--set", "lockstep.observer_batch=1"],
                           cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(3.0)  # the recorder imports Rerun and declares its subscribers
        pub = subprocess.run([py, "-c", PUBLISHER, ep, str(n), str(ROOT)], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=600)
        pub_s = float(pub.stdout.strip().splitlines()[-1])
        time.sleep(1.0)
    finally:
        rec.terminate()
        err = rec.communicate(timeout=120)[1]
        router.terminate()
        router.wait(10)
    got = sum(1 for r in archive.read(tmp / "agent" / "bench.mcap").records if not r.is_liveliness)
    m = re.search(r"(\d+) dropped", err)
    print(f"through Zenoh (publisher -> router -> recorder agent): {n} samples published in {pub_s:.2f} s "
          f"= {n / pub_s:,.0f} samples/s offered; archived {got}, lost {n - got}, inbox drops {m.group(1) if m else '?'}")


def run_speed(deploy: Path, duration_s: float, env: dict, tmp: Path, label: str) -> float:
    out = tmp / label
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", str(deploy), "--out", str(out),
                        "--set", f"duration_s={duration_s:g}", "--no-progress"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    m = re.search(r"\(([\d.]+)x real time\)", p.stderr)
    if p.returncode != 0 or not m:
        raise SystemExit(f"twotank run failed ({label}): {p.stderr[-2000:]}")
    return float(m.group(1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=200_000)
    ap.add_argument("--duration-s", type=float, default=300.0, help="scenario length of the lock-step runs")
    ap.add_argument("--repeats", type=int, default=3, help="lock-step runs per variant (median)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        env = dict(os.environ, PYTHONPATH=str(ROOT), XDG_CONFIG_HOME=str(tmp / "cfg"), XDG_DATA_HOME=str(tmp / "data"))
        os.environ.update(XDG_CONFIG_HOME=env["XDG_CONFIG_HOME"], XDG_DATA_HOME=env["XDG_DATA_HOME"])
        bench_worker(args.samples, tmp)
        bench_agent(args.samples, tmp, env)
        with_rec = ROOT / "deploy" / "paper-nominal.toml"
        text = with_rec.read_text()
        cut = text.index("[rigs.agents.recorder]")
        without = tmp / "paper-nominal-norec.toml"
        without.write_text(text[:cut])
        a = sorted(run_speed(without, args.duration_s, env, tmp, f"norec{i}") for i in range(args.repeats))
        b = sorted(run_speed(with_rec, args.duration_s, env, tmp, f"rec{i}") for i in range(args.repeats))
        ma, mb = a[len(a) // 2], b[len(b) // 2]
        print(f"lock-step paper-nominal {args.duration_s:g} s: without recorder {ma:.0f}x real time "
              f"(runs {', '.join(f'{x:.0f}' for x in a)}), with recorder {mb:.0f}x (runs {', '.join(f'{x:.0f}' for x in b)}): "
              f"{abs(1 - mb / ma) * 100:.1f} % {'slower' if mb < ma else 'faster'} with it (target: at most 10 % slower)")
    print(f"(2 cores, load average {os.getloadavg()[0]:.2f} at the end: other work on the machine slows every figure)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
