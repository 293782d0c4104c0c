"""What a kill -9 of the recorder loses: a realtime rig (deploy/paper-nominal.toml, every agent its own
process, the recorder's archive flushed every flush_s = 1 s), an independent observer that keeps every
message of the rig with its arrival time, the recorder killed at a random moment, then
`twotank export RUN_DIR --rrd --mcap`. Prints, per kill: the bytes and the seconds of bus traffic the
observer received before the kill that the recovered archive lacks, and whether the rebuilt .rrd
verifies. (The convention: "≤ 1 s lost" is wall-clock time, the flush interval.)

    PYTHONPATH=. python bench/bench_recorder_kill.py --kills 3
"""

from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

from labnet import REPO, Observer, RigProcs, wait_for  # noqa: E402

RIG = "nominal"
AGENTS = {"plant": "plant", "controller": "controller", "scheduler": "scheduler", "recorder": "recorder"}
SETS = ["mode=realtime", "duration_s=600", 'rigs.0.agents.plant.wait_for=["controller", "scheduler", "recorder"]']


def one(tmp: Path, rng: random.Random) -> dict:
    from agents.shells.recorder import archive

    out = tmp / "run"
    lab = RigProcs(REPO / "deploy" / "paper-nominal.toml", RIG, AGENTS, SETS, tmp)
    lab.start_router()
    obs = Observer(lab.endpoint, RIG, token=True)
    lab.extra = {"plant": ["--wait-for", Observer.NAME], "recorder": ["--out", str(out), "--run", "k"]}
    for n in AGENTS:
        lab.start(n)
    try:
        wait_for(lambda: (out / "k.mcap").exists() and len(obs.items) > 100, timeout_s=120)
        time.sleep(3.0 + rng.random() * 4.0)
        t_kill = time.time()
        lab.kill9("recorder")
    finally:
        time.sleep(0.5)
        obs.close()
        lab.stop_all()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", str(out), "--rrd", str(tmp / "r.rrd"),
                        "--mcap", str(tmp / "r.mcap")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    v = subprocess.run(["rerun", "rrd", "verify", str(tmp / "r.rrd")], capture_output=True, text=True, timeout=300)
    recs = [r for r in archive.read(tmp / "r.mcap").records if not r.is_liveliness]
    have = {(r.key, r.data) for r in recs}
    before = [(k, b, w) for k, b, w in obs.items if w <= t_kill and "/alive/" not in k]
    missing = [(k, b, w) for k, b, w in before if (k, b) not in have]
    last_ns = max(r.receive_ns for r in recs) if recs else 0
    return {"export_rc": p.returncode, "rrd_verify": v.returncode == 0, "messages_before_kill": len(before),
            "bytes_before_kill": sum(len(b) for _, b, _ in before), "messages_lost": len(missing),
            "bytes_lost": sum(len(b) for _, b, _ in missing),
            "s_lost": (t_kill - min(w for _, _, w in missing)) if missing else 0.0,
            "last_archived_before_kill_s": t_kill - last_ns / 1e9}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    rng = random.Random(a.seed)
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} (shared)")
    for i in range(a.kills):
        with tempfile.TemporaryDirectory() as d:
            r = one(Path(d), rng)
        print(f"kill {i + 1}: {r['messages_lost']} of {r['messages_before_kill']} messages "
              f"({r['bytes_lost']} of {r['bytes_before_kill']} bytes) received by the observer before the kill are "
              f"missing from the recovered archive, the oldest {r['s_lost']:.2f} s before the kill; last archived "
              f"sample {r['last_archived_before_kill_s']:.2f} s before it; export exit {r['export_rc']}, "
              f"rrd verify {'ok' if r['rrd_verify'] else 'FAILED'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
