"""Serial round trip through the rig bridge: board sample frame received → pump frame written.

Runs ``twotank run deploy/rig-emulated.toml`` (emulator on a pty, bridge, scheduler, NTSMC
controller, metrics, router) in realtime and prints the bridge's figures from its ``run.end``
event: the path is pty → bridge → Zenoh → controller → Zenoh → bridge → pty write.

    PYTHONPATH=. python bench/bench_serial.py [--duration 30] [--ts 0.1 0.02]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(duration_s: float, ts_s: float) -> dict:
    with tempfile.TemporaryDirectory() as d:
        link, out = f"{d}/rig", f"{d}/run"
        cmd = [sys.executable, "-m", "agents.apps.cli", "run", "deploy/rig-emulated.toml", "--out", out,
               "--set", f"duration_s={duration_s}", "--set", f"ts_s={ts_s}",
               "--set", f"rigs.0.agents.plant.port={link}", "--set", f"rigs.0.agents.board.link={link}"]
        p = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True)
        if p.returncode != 0:
            raise SystemExit(f"run failed ({p.returncode}):\n{p.stderr[-2000:]}")
        evs = [json.loads(x) for x in Path(out, "events.jsonl").read_text().splitlines()]
        return next(e["data"] for e in evs if e["kind"] == "run.end" and e["source"] == "plant")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--ts", type=float, nargs="+", default=[0.1, 0.02])
    a = ap.parse_args()
    print(f"{'Ts (s)':>7} {'samples':>8} {'rtt p50 (ms)':>13} {'rtt p99 (ms)':>13} {'corrupted':>10} {'lost':>5}")
    for ts in a.ts:
        d = run(a.duration, ts)
        print(f"{ts:7.3f} {d['samples']:8d} {d.get('latency_p50_ms', float('nan')):13.2f} "
              f"{d.get('latency_p99_ms', float('nan')):13.2f} {d['corrupted']:10d} {d['lost']:5d}")


if __name__ == "__main__":
    main()
