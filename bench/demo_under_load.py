"""The README's demo on a loaded machine: `twotank demo` with extra CPU-bound processes running, then
its recording checked: `rerun rrd verify` on the .rrd, mcap's indexed reader on the .mcap, every
rig's levels and reference from sample 0 in the recording, the recorder's `recorder.finished` event,
and the run's status in summary.json. Prints the figures (and the machine's load).

    PYTHONPATH=. python bench/demo_under_load.py                 # 2 CPU hogs (the issue's setting)
    PYTHONPATH=. python bench/demo_under_load.py --hogs 0 --runs 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

HOG = "while True: pass"


def check(out: Path) -> dict:
    """The figures of one demo's output directory."""
    from mcap.reader import make_reader

    from agents.shells.recorder.recover import mcap_complete, rrd_complete
    from agents.shells.recorder.rrd import read_series

    rrd, mcap = out / "paper-demo.rrd", out / "paper-demo.mcap"
    res: dict = {"rrd_footer": rrd_complete(rrd), "mcap_footer": mcap_complete(mcap)}
    v = subprocess.run(["rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=600)
    res["rrd_verify"] = "ok" if v.returncode == 0 else (v.stdout + v.stderr).strip().splitlines()[-1:]
    try:
        with open(mcap, "rb") as f:
            r = make_reader(f)
            s = r.get_summary()
            res["mcap_indexed_messages"] = s.statistics.message_count if s is not None else None
            res["mcap_indexed_read"] = sum(1 for _ in r.iter_messages()) if s is not None else None
    except Exception as e:  # noqa: BLE001 - the figure is whether it reads
        res["mcap_indexed_read"] = f"fails: {e}"
    first = {}
    for rig in ("ntsmc", "bc", "ibc"):
        for ent in ("levels/h1", "reference/r"):
            s = read_series(rrd, f"/{rig}/{ent}") if res["rrd_footer"] else {"seq": []}
            first[f"{rig}/{ent}"] = (int(s["seq"][0]), int(s["seq"][-1]), len(s["seq"])) if len(s["seq"]) else None
    res["first_last_count"] = first
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()] if (out / "events.jsonl").exists() else []
    fin = [e for e in events if e["kind"] == "recorder.finished"]
    res["recorder_finished"] = {k: fin[0]["data"].get(k) for k in ("rrd_complete", "mcap_complete", "backlog_at_stop",
                                                                   "drain_s", "close_s")} if fin else None
    summ = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    res["status"] = summ.get("status")
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hogs", type=int, default=2, help="CPU-bound processes running meanwhile (default 2)")
    ap.add_argument("--runs", type=int, default=1, help="demo runs (default 1)")
    a = ap.parse_args()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with tempfile.TemporaryDirectory() as d:
        env.setdefault("XDG_CONFIG_HOME", str(Path(d) / "xdg"))
        env.setdefault("XDG_DATA_HOME", str(Path(d) / "xdg"))
        hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(a.hogs)]
        try:
            for i in range(a.runs):
                out = Path(d) / f"demo{i}"
                load0 = os.getloadavg()[0]
                t0 = time.monotonic()
                p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "demo", "--out", str(out)], cwd=ROOT, env=env,
                                   capture_output=True, text=True, timeout=1800)
                wall = time.monotonic() - t0
                print(f"demo {i + 1}/{a.runs} with {a.hogs} CPU hogs: exit {p.returncode}, {wall:.1f} s wall, "
                      f"load average {load0:.1f} -> {os.getloadavg()[0]:.1f} ({os.cpu_count()} CPUs, shared machine)")
                if p.returncode != 0:
                    print(p.stderr[-3000:])
                for line in p.stderr.splitlines():
                    if "recorder" in line or "INCOMPLETE" in line:
                        print("  launcher:", line)
                for k, v in check(out).items():
                    print(f"  {k}: {v}")
        finally:
            for h in hogs:
                h.kill()
                h.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
