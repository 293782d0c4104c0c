"""The lab service under a class: ``twotank lab serve`` with N users polling their pages while M
simulation experiments go through the queue, then a kill -9 mid-run and the restart.

    python bench/bench_lab_service.py [--users 50] [--experiments 200] [--duration-s 10] [--poll-s 1.0]
                                      [--queued 20] [--keep DIR]

1. The service (a child process, as a lab starts it) on a fresh data directory, with the
   simulation target (deploy/paper-nominal.toml, lock-step, recorded) on ``sim_workers`` slots.
   Each user logs in (a real HTTP session: cookie, CSRF token, the login's scrypt).
2. Floor: the pages' latency with the service idle (each user fetches their experiments page and a
   status once per ``--poll-s``, for a few seconds).
3. Load: the users submit ``--experiments`` experiments between them (by the form, as a browser
   does) and keep polling (the experiments page, then each of their experiments' status) until every
   experiment has ended. Printed: the pages' p50 / p99 latency (ms; the target: p99 ≤ 100 ms) and
   their ratio to the floor, experiments per minute (first start → last end), how many ended in
   each state (0 lost: every one completed, none missing).
4. Crash: the service restarted with one simulation slot on the realtime deploy file
   (deploy/paper-realtime.toml, recorded by the service), ``--queued`` + 1 experiments submitted;
   once the first runs and records, kill -9 of the service; the store read as the dead service
   left it (1 running, ``--queued`` queued); the restart: the running one ``interrupted`` with an
   .rrd that ``rerun rrd verify`` passes, the queued ones still queued (or started since, none lost).

Figures carry this machine's load (printed): the ratios come from the same run.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import sqlite3
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from labweb import Service, Web, rrd_verify, write_config  # noqa: E402

from agents.apps.lab import auth  # noqa: E402
from agents.apps.lab.store import FINAL, Store  # noqa: E402
from agents.apps.launcher import free_port  # noqa: E402

PASSWORD = "bench-password"


class User(threading.Thread):
    """One student: logs in, submits their share, polls their pages until told to stop."""

    def __init__(self, name: str, port: int, poll_s: float, stop: threading.Event):
        super().__init__(daemon=True, name=name)
        self.web = Web("127.0.0.1", port)
        self.poll_s, self.stop = poll_s, stop
        self.lat: list[float] = []
        self.ids: list[int] = []
        self.final: dict[int, str] = {}
        self.errors = 0
        self.todo = 0
        self.duration_s = 10.0

    def timed(self, path: str):
        t0 = time.perf_counter()
        r = self.web.get(path)
        self.lat.append(time.perf_counter() - t0)
        if r.status != 200:
            self.errors += 1
        return r

    def run(self) -> None:
        time.sleep(random.uniform(0, self.poll_s))
        for _ in range(self.todo):
            self.ids.append(self.web.submit(scenario="paper-nominal", target="sim", law="bc",
                                            duration_s=str(self.duration_s)))
        while not self.stop.is_set():
            self.timed("/experiments")
            for eid in [i for i in self.ids if i not in self.final] or self.ids[:1]:
                r = self.timed(f"/experiments/{eid}/status.json")
                if r.status == 200 and r.json()["state"] in FINAL:
                    self.final[eid] = r.json()["state"]
            self.stop.wait(self.poll_s * random.uniform(0.8, 1.2))


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] * 1e3 if xs else float("nan")


def make_users(data: Path, n: int) -> list[str]:
    """n students in the store (the same code as ``twotank lab user add``: scrypt hash)."""
    store = Store(data / "lab.sqlite3")
    names = [f"s{i:02d}" for i in range(n)]
    h = auth.hash_password(PASSWORD)  # one hash for all: 50 logins still each verify scrypt
    for nm in names:
        store.add_user(nm, "student", h)
    return names


def idle_floor(names, port, poll_s, seconds):
    """The pages' latency with the service idle: the users polling, nothing submitted."""
    stop = threading.Event()
    users = [User(n, port, poll_s, stop) for n in names]
    for u in users:
        assert u.web.login(u.name, PASSWORD).status == 303
        u.start()
    time.sleep(seconds)
    stop.set()
    for u in users:
        u.join(30)
    return [x for u in users for x in u.lat]


def load_phase(args, tmp: Path) -> Path:
    data = tmp / "data"
    port = free_port()
    cfg = write_config(tmp / "lab.toml", port, data, f'[targets.sim]\nkind = "simulation"\ndeploy = "{ROOT / "deploy" / "paper-nominal.toml"}"\n',
                       extra=f"sim_workers = {args.sim_workers}\n[quota]\nexperiments_per_day = 100000\n")
    names = make_users(data, args.users)
    svc = Service(cfg, port, tmp / "service.log").start()
    try:
        floor = idle_floor(names, port, args.poll_s, args.floor_s)
        per_user = [args.experiments // args.users + (i < args.experiments % args.users) for i in range(args.users)]
        stop = threading.Event()
        users = [User(n, port, args.poll_s, stop) for n in names]
        for u, k in zip(users, per_user):
            assert u.web.login(u.name, PASSWORD).status == 303
            u.todo, u.duration_s = k, args.duration_s
        t0 = time.monotonic()
        for u in users:
            u.start()
        while not all(len(u.final) == u.todo for u in users):
            time.sleep(1.0)
            done = sum(len(u.final) for u in users)
            print(f"  {time.monotonic() - t0:6.0f} s: {done}/{args.experiments} ended", flush=True, end="\r")
        stop.set()
        for u in users:
            u.join(30)
        print()
        report(args, users, floor, data)
    finally:
        svc.stop()
    return data


def report(args, users, floor, data: Path) -> None:
    lat = [x for u in users for x in u.lat]
    c = sqlite3.connect(data / "lab.sqlite3")
    rows = c.execute("SELECT state, COUNT(*) FROM experiments GROUP BY state").fetchall()
    first, last = c.execute("SELECT MIN(started), MAX(ended) FROM experiments").fetchone()
    c.close()
    states = dict(rows)
    n = sum(states.values())
    print(f"pages: {len(lat)} requests by {args.users} users; p50 {pct(lat, 0.5):.1f} ms, p99 {pct(lat, 0.99):.1f} ms "
          f"(target p99 <= 100 ms); idle floor p50 {pct(floor, 0.5):.1f} ms, p99 {pct(floor, 0.99):.1f} ms "
          f"-> p99 {pct(lat, 0.99) / pct(floor, 0.99):.1f}x the floor; {sum(u.errors for u in users)} errors")
    print(f"experiments: {n} of {args.experiments} stored, {states}; "
          f"{n / ((last - first) / 60):.1f} per minute ({last - first:.0f} s, {args.sim_workers} simulation slots); "
          f"lost: {args.experiments - states.get('completed', 0)}")


def crash_phase(args, tmp: Path) -> int:
    data = tmp / "crash"
    port = free_port()
    cfg = write_config(tmp / "crash.toml", port, data, f'[targets.rt]\nkind = "simulation"\ndeploy = "{ROOT / "deploy" / "paper-realtime.toml"}"\n',
                       extra="sim_workers = 1\n[quota]\nexperiments_per_day = 100000\n")
    make_users(data, 1)
    svc = Service(cfg, port, tmp / "crash.log").start()
    w = svc.web()
    assert w.login("s00", PASSWORD).status == 303
    ids = [w.submit(scenario="paper-nominal", target="rt", law="bc", duration_s="120" if i == 0 else "5")
           for i in range(args.queued + 1)]
    w.wait_state(ids[0], ("running",), 60)
    run = data / "experiments" / f"{ids[0]:06d}" / "run"
    while not list(run.glob("*.rrd")):
        time.sleep(0.2)
    time.sleep(3.0)
    svc.stop(signal.SIGKILL)
    c = sqlite3.connect(data / "lab.sqlite3")
    left = dict(c.execute("SELECT state, COUNT(*) FROM experiments GROUP BY state").fetchall())
    c.close()
    print(f"kill -9 with {left}: the store as the dead service left it")
    t0 = time.monotonic()
    svc.start()
    s = w.wait_state(ids[0], ("interrupted",), 120)
    t_rec = time.monotonic() - t0
    rrd = next(run.glob("*.rrd"))
    v = rrd_verify(rrd)
    hist = [[t["state"] for t in w.status(i)["transitions"]] for i in ids[1:]]
    kept = sum(h[0] == "queued" and "interrupted" not in h and h[-1] in ("queued", "running", "completed") for h in hist)
    print(f"restart: #{ids[0]} {s['state']} after {t_rec:.1f} s ({s['message']}); {rrd.name} "
          f"{'passes' if v.returncode == 0 else 'FAILS'} rerun rrd verify; {kept} of {args.queued} queued kept "
          f"({sum(h[-1] == 'queued' for h in hist)} still queued, the rest started since)")
    for i in ids[1:]:
        w.post(f"/experiments/{i}/cancel", {})
    svc.stop()
    return 0 if v.returncode == 0 and kept == args.queued and left == {"running": 1, "queued": args.queued} else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--users", type=int, default=50)
    ap.add_argument("--experiments", type=int, default=200)
    ap.add_argument("--duration-s", type=float, default=10.0, help="each experiment's duration (lock-step), s")
    ap.add_argument("--poll-s", type=float, default=1.0, help="each user's polling period, s")
    ap.add_argument("--floor-s", type=float, default=5.0, help="the idle floor's length, s")
    ap.add_argument("--sim-workers", type=int, default=2)
    ap.add_argument("--queued", type=int, default=20)
    ap.add_argument("--keep", type=Path, default=None, help="keep the data directories here")
    args = ap.parse_args()
    print(f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; {args.users} users polling every {args.poll_s:g} s, "
          f"{args.experiments} experiments of {args.duration_s:g} s (paper-nominal, lock-step, recorded)", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-lab-service-") as t:
        tmp = args.keep or Path(t)
        tmp.mkdir(parents=True, exist_ok=True)
        load_phase(args, tmp)
        return crash_phase(args, tmp)


if __name__ == "__main__":
    raise SystemExit(main())
