"""The lab service under a class: ``twotank lab serve`` with N users polling their pages while M
simulation experiments go through the queue, then a kill -9 mid-run and the restart.

    python bench/bench_lab_service.py [--users 50] [--experiments 200] [--duration-s 10] [--poll-s 1.0]
                                      [--queued 20] [--keep DIR]

1. The service (a child process, as a lab starts it) on a fresh data directory, with the
   simulation target (deploy/paper-nominal.toml, lock-step, recorded) on ``sim_workers`` slots.
   Each user logs in (a real HTTP session: cookie, CSRF token, the login's scrypt).
2. Load: the users submit ``--experiments`` experiments between them (by the form, as a browser
   does) and poll as their experiment's open page does (its status once per ``--poll-s``, the
   experiments page every ``--list-every`` polls) until every experiment has ended.
3. Floor: the same users polling the same pages for ``--floor-s`` more, nothing running.
   Printed: the pages' p50 / p99 latency under load (ms; the target: p99 ≤ 100 ms) and their
   ratio to the floor, experiments per minute (first start → last end), how many ended in each
   state (0 lost: every one completed, none missing).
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
    """One student with their experiment's page open: as its script does, the page's status once
    per ``poll_s`` (the experiment they watch: their oldest one not ended, then their last), and
    their experiments page every ``list_every`` polls; they submit their share first, by the form."""

    def __init__(self, name: str, port: int, poll_s: float, list_every: int, stop: threading.Event):
        super().__init__(daemon=True, name=name)
        self.web = Web("127.0.0.1", port)
        self.poll_s, self.list_every, self.stop = poll_s, list_every, stop
        self.lat: list[float] = []
        self.ids: list[int] = []
        self.ended: set[int] = set()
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
        k = 0
        while not self.stop.is_set():
            if k % self.list_every == 0:
                self.timed("/experiments")
            watched = next((i for i in self.ids if i not in self.ended), self.ids[-1] if self.ids else None)
            if watched is not None:
                r = self.timed(f"/experiments/{watched}/status.json")
                if r.status == 200 and r.json()["state"] in FINAL:
                    self.ended.add(watched)
            k += 1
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


def load_phase(args, tmp: Path) -> Path:
    data = tmp / "data"
    port = free_port()
    cfg = write_config(tmp / "lab.toml", port, data, f'[targets.sim]\nkind = "simulation"\ndeploy = "{ROOT / "deploy" / "paper-nominal.toml"}"\n',
                       extra=f"sim_workers = {args.sim_workers}\n[quota]\nexperiments_per_day = 100000\n")
    names = make_users(data, args.users)
    svc = Service(cfg, port, tmp / "service.log").start()
    try:
        per_user = [args.experiments // args.users + (i < args.experiments % args.users) for i in range(args.users)]
        stop = threading.Event()
        users = [User(n, port, args.poll_s, args.list_every, stop) for n in names]
        for u, k in zip(users, per_user):
            assert u.web.login(u.name, PASSWORD).status == 303
            u.todo, u.duration_s = k, args.duration_s
        t0 = time.monotonic()
        for u in users:
            u.start()
        next_line = t0 + 60.0
        while (done := ended(data)) < args.experiments:
            time.sleep(1.0)
            if time.monotonic() >= next_line:
                next_line += 60.0
                print(f"  {time.monotonic() - t0:4.0f} s: {done}/{args.experiments} ended; "
                      f"load {os.getloadavg()[0]:.1f}", flush=True)
        marks = [len(u.lat) for u in users]
        time.sleep(args.floor_s)  # the floor: the same users, the same pages, nothing running
        stop.set()
        for u in users:
            u.join(30)
        loaded = [x for u, m in zip(users, marks) for x in u.lat[:m]]
        floor = [x for u, m in zip(users, marks) for x in u.lat[m:]]
        report(args, users, loaded, floor, data)
    finally:
        svc.stop()
    return data


def ended(data: Path) -> int:
    """Experiments in a final state, read from the store (read-only: the service writes it)."""
    c = sqlite3.connect(f"file:{data / 'lab.sqlite3'}?mode=ro", uri=True, timeout=5)
    try:
        return c.execute(f"SELECT COUNT(*) FROM experiments WHERE state IN ({','.join('?' * len(FINAL))})",
                         FINAL).fetchone()[0]
    finally:
        c.close()


def report(args, users, lat, floor, data: Path) -> None:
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
    ap.add_argument("--poll-s", type=float, default=1.0, help="each user's polling period, s (the page's)")
    ap.add_argument("--list-every", type=int, default=10, help="each user's experiments page every this many polls")
    ap.add_argument("--floor-s", type=float, default=10.0, help="the idle floor's length, s")
    ap.add_argument("--sim-workers", type=int, default=2)
    ap.add_argument("--queued", type=int, default=20)
    ap.add_argument("--keep", type=Path, default=None, help="keep the data directories here")
    args = ap.parse_args()
    print(f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; {args.users} users polling every {args.poll_s:g} s "
          f"(their list every {args.list_every} polls), "
          f"{args.experiments} experiments of {args.duration_s:g} s (paper-nominal, lock-step, recorded)", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-lab-service-") as t:
        tmp = args.keep or Path(t)
        tmp.mkdir(parents=True, exist_ok=True)
        load_phase(args, tmp)
        return crash_phase(args, tmp)


if __name__ == "__main__":
    raise SystemExit(main())
