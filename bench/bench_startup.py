"""Start-up and teardown of ``twotank run``, phase by phase, next to a floor measured in the same run.

    python bench/bench_startup.py [--runs 5] [--deploy deploy/paper-nominal.toml] [--no-compile]
    python bench/bench_startup.py --compare-bytecode [--runs 8]

Each run is ``twotank run DEPLOY --set duration_s=1`` (10 lock-step samples: the loop itself is
negligible). Times are from the exec of the command (wall clock), read from what the run leaves:
the router's log line "router listening" (polled every 5 ms), each agent's log ("session open",
"up", "SIGTERM: stopping", "closed"; stamped to the ms), the launcher's "agents up" line, the
plant's ``run.end`` event, and the command's exit. Floors, in the same run: ``python -c pass``
(an interpreter's start), one process that imports zenoh, opens a client session to an
already-listening router and declares a token, and one agent alone (``twotank agent scheduler``,
``twotank agent recorder``: exec → its token up, the router already listening): a lab cannot be up
before its slowest agent alone would be.

Targets (issue 11): exec → every agent up ≤ 1.5 s; last sample → exit (teardown) ≤ 1 s. The machine
may be shared: read the ratios to the floors, which come from the same run. Where
PYTHONDONTWRITEBYTECODE is set, the project's modules are compiled to bytecode first (as pip does
for an installed package; ``--no-compile``: not).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents.apps.launcher import free_port  # noqa: E402
from bench_bus import compile_project  # noqa: E402

ENV = dict(os.environ, PYTHONPATH=str(ROOT))
STAMP = re.compile(r"^(\d\d):(\d\d):(\d\d)\.(\d\d\d) ")

ONE_SESSION = r'''
import json, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"client"')
c.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
tok = s.liveliness().declare_token("bench/alive/one")
print(time.time(), flush=True)
s.close()
'''


def _wall_of(line: str, day: dt.date) -> float | None:
    """The wall time (Unix s) of a log line stamped HH:MM:SS.mmm (local time, ``day``)."""
    m = STAMP.match(line)
    if not m:
        return None
    h, mi, s, ms = (int(x) for x in m.groups())
    return dt.datetime(day.year, day.month, day.day, h, mi, s, ms * 1000).timestamp()


def agent_times(logs: Path, t0: float) -> dict[str, dict[str, float]]:
    """Per agent log: seconds after ``t0`` of its session open, token up, SIGTERM and close."""
    day = dt.date.today()
    out: dict[str, dict[str, float]] = {}
    for f in sorted(logs.glob("*.log")):
        if f.name == "router.log":
            continue
        marks: dict[str, float] = {}
        for line in f.read_text(errors="replace").splitlines():
            w = _wall_of(line, day)
            if w is None:
                continue
            for key, pat in (("open", "session open"), ("up", ": up: "), ("term", "SIGTERM"), ("closed", ": closed"),
                             ("run.end", "event run.end")):
                if pat in line and key not in marks:
                    marks[key] = w - t0
        out[f.stem] = marks
    return out


def one_run(deploy: str, root: Path = ROOT, env: dict | None = None) -> dict[str, float]:
    """One short ``twotank run`` of the checkout at ``root``: its phases, s after the exec, and
    ``cpu``: the CPU time (user + system, s) of all its processes."""
    with tempfile.TemporaryDirectory() as d:
        args = [sys.executable, "-m", "agents.apps.cli", "run", deploy, "--out", d, "--no-progress", "--no-table",
                "--set", "duration_s=1"]
        cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.time()
        p = subprocess.Popen(args, cwd=root, env=env or ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True)
        marks: dict[str, float] = {}

        def read_err():
            for line in p.stderr:
                if " agents up on " in line and "up" not in marks:
                    marks["agents up"] = time.time() - t0

        def watch_router():
            log = Path(d) / "logs" / "router.log"
            while p.poll() is None and "router listening" not in marks:
                if log.exists():
                    marks.setdefault("router spawned", time.time() - t0)
                    if b"router listening" in log.read_bytes():
                        marks["router listening"] = time.time() - t0
                time.sleep(0.005)

        threads = [threading.Thread(target=f, daemon=True) for f in (read_err, watch_router)]
        for t in threads:
            t.start()
        p.wait(300)
        marks["exit"] = time.time() - t0
        cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the agents and the router: reaped by the launcher
        marks["cpu"] = cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime
        for t in threads:
            t.join(5)
        if p.returncode != 0:
            raise RuntimeError(f"twotank run exited {p.returncode}")
        ag = agent_times(Path(d) / "logs", t0)
    opens = [m["open"] for m in ag.values() if "open" in m]
    ups = [m["up"] for m in ag.values() if "up" in m]
    terms = [m["term"] for m in ag.values() if "term" in m]
    closes = [m["closed"] for m in ag.values() if "closed" in m]
    plant = next((m for k, m in ag.items() if k.endswith(".plant")), {})
    marks.update({"first agent session open": min(opens), "last agent session open": max(opens),
                  "last agent token up": max(ups), "first SIGTERM": min(terms), "last agent closed": max(closes)})
    # the plant's last sample: its run.end event follows it at once (its log stamps it)
    marks["last sample (run.end)"] = plant.get("run.end", float("nan"))
    return marks


def agent_alone(kind: str, ep: str, out: str) -> float:
    """Seconds from the exec of ``twotank agent KIND`` (deploy/paper-nominal.toml, rig nominal) to
    its "up" line, with a router already listening at ``ep`` and nothing else running."""
    args = [sys.executable, "-m", "agents.apps.cli", "agent", kind, "--config", "deploy/paper-nominal.toml", "--rig",
            "nominal", "--name", kind, "--connect", ep] + (["--out", out] if kind == "recorder" else [])
    t0 = time.time()
    p = subprocess.Popen(args, cwd=ROOT, env=dict(ENV, PYTHONUNBUFFERED="1"), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        for line in p.stdout:
            if ": up: " in line:
                return time.time() - t0
        raise RuntimeError(f"twotank agent {kind} exited before coming up")
    finally:
        p.terminate()
        p.communicate(timeout=30)


def floors(n: int) -> dict[str, float]:
    """Medians over ``n``: an interpreter's start; import zenoh + open a client session to a router
    that already listens + declare a token; one agent alone (the scheduler, the recorder), exec to
    its token up."""
    py, sess, sched, rec = [], [], [], []
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen", ep], cwd=ROOT, env=ENV,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        router.stdout.readline()  # "router listening on ..."
        for _ in range(n):
            t0 = time.time()
            subprocess.run([sys.executable, "-c", "pass"], check=True)
            py.append(time.time() - t0)
            t0 = time.time()
            out = subprocess.run([sys.executable, "-c", ONE_SESSION, ep], check=True, capture_output=True, text=True)
            sess.append(float(out.stdout.split()[0]) - t0)
            with tempfile.TemporaryDirectory() as d:
                sched.append(agent_alone("scheduler", ep, d))
                rec.append(agent_alone("recorder", ep, d))
    finally:
        router.terminate()
        router.wait(10)
    return {"python -c pass": statistics.median(py), "one client session + token": statistics.median(sess),
            "scheduler alone": statistics.median(sched), "recorder alone": statistics.median(rec)}


def compare_bytecode(deploy: str, n: int) -> None:
    """``n`` runs each, alternating: this checkout with the project's bytecode, and a copy of it
    without (agents/, twotank_msgs/, deploy/; PYTHONDONTWRITEBYTECODE set: compiled from source in
    every process, as an editable checkout is where that variable is set)."""
    print(compile_project())
    res: dict[str, list] = {"with bytecode": [], "without (from source)": []}
    with tempfile.TemporaryDirectory() as d:
        bare = Path(d) / "checkout"
        for sub in ("agents", "twotank_msgs", "deploy"):
            shutil.copytree(ROOT / sub, bare / sub, ignore=shutil.ignore_patterns("__pycache__"))
        variants = (("with bytecode", ROOT, ENV),
                    ("without (from source)", bare, dict(ENV, PYTHONPATH=str(bare), PYTHONDONTWRITEBYTECODE="1")))
        for _ in range(n):
            for name, root, env in variants:
                m = one_run(deploy, root, env)
                res[name].append((m["agents up"], m["cpu"]))
    print(f"\n`twotank run {deploy} --set duration_s=1`, {n} runs each, alternating: median (min .. max)")
    for name, v in res.items():
        up, cpu = [x[0] for x in v], [x[1] for x in v]
        print(f"  {name:24s} exec -> agents up {statistics.median(up):.2f} s ({min(up):.2f} .. {max(up):.2f}), "
              f"CPU of all its processes {statistics.median(cpu):.2f} s ({min(cpu):.2f} .. {max(cpu):.2f})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--deploy", default="deploy/paper-nominal.toml")
    ap.add_argument("--no-compile", action="store_true",
                    help="do not compile the project to bytecode first (see bench_bus.compile_project)")
    ap.add_argument("--compare-bytecode", action="store_true",
                    help="only: --runs runs each with and without the project's bytecode, alternating")
    args = ap.parse_args()
    print(f"bench_startup: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start (a shared "
          f"machine shows in the absolute figures; the ratios come from this same run)")
    if args.compare_bytecode:
        compare_bytecode(args.deploy, args.runs)
        return 0
    print(compile_project(args.no_compile))
    fl = floors(args.runs)
    runs = [one_run(args.deploy) for _ in range(args.runs)]
    after = floors(args.runs)  # again after the runs: the load may have changed
    fl = {k: min(v, after[k]) for k, v in fl.items()}
    base = fl["recorder alone"]
    print(f"\nfloors (the lower of two medians of {args.runs}, before and after the runs): "
          + ", ".join(f"{k} {v:.2f} s" for k, v in fl.items()))
    print(f"\n`twotank run {args.deploy} --set duration_s=1`, s after exec: median (min .. max) over {args.runs} runs")
    keys = ["router spawned", "router listening", "first agent session open", "last agent session open",
            "last agent token up", "agents up", "last sample (run.end)", "first SIGTERM", "last agent closed", "exit"]
    for k in keys:
        vals = [r[k] for r in runs if k in r]
        if vals:
            print(f"  {k:28s} {statistics.median(vals):6.2f}  ({min(vals):.2f} .. {max(vals):.2f})")
    up = [r["agents up"] for r in runs]
    down = [r["exit"] - r["last sample (run.end)"] for r in runs]
    print(f"\n  exec -> agents up: {statistics.median(up):.2f} s = {statistics.median(up) / base:.2f}x the recorder "
          f"alone, {statistics.median(up) / fl['scheduler alone']:.2f}x the scheduler alone (target <= 1.5 s)")
    print(f"  last sample -> exit (teardown): {statistics.median(down):.2f} s (target <= 1 s)")
    print(f"\nload average at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
