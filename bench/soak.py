"""Soak: a long lock-step run and a long realtime run with faults injected; prints the figures.

    PYTHONPATH=. python bench/soak.py                       # 1 h simulated lock-step + 10 min realtime
    PYTHONPATH=. python bench/soak.py --lockstep-s 300 --realtime-s 60   # shorter
    PYTHONPATH=. python bench/soak.py --lockstep-s 0 --realtime-s 0 --flood-s 5   # the plant's clock under a flood

Each run is deploy/paper-nominal.toml with its router and agents as separate processes (as in
tests/test_faults.py), watched by an independent observer session that checks every ``levels``
sample by sequence number. The memory (RSS) of every process is sampled over the run.

Realtime faults: kill -9 of the controller (restarted 2 s later), malformed input on every key
and on the params queryables, a flood of garbage on ``pump``, and (``--router-fault``) kill -9 of
the router (restarted 2 s later; the samples the plant published while no router existed reach
nobody: they are counted as "outage", not as lost). Printed at the end: faults injected and
survived, inputs tried and rejected, samples lost, RSS over time, router reconnection time.
"""

from __future__ import annotations

import argparse
import math
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import zenoh  # noqa: E402

from labnet import REPO, Observer, RigProcs, client_config, rss_kb, wait_for  # noqa: E402
from agents.bus.session import run_rate_limits  # noqa: E402
from twotank_msgs import keys  # noqa: E402
from twotank_msgs.codec import BadMessage, Decoder  # noqa: E402
from twotank_msgs.keys import Stream  # noqa: E402

RIG = "nominal"
AGENTS = {"plant": "plant", "controller": "controller", "scheduler": "scheduler", "metrics": "metrics"}
BASE = ["rigs.0.agents.plant.wait_for=[\"controller\", \"scheduler\", \"metrics\"]"]


class Rss:
    """RSS samples (kB) of every process of a RigProcs over time."""

    def __init__(self, lab: RigProcs):
        self.lab, self.rows = lab, []

    def sample(self, t: float) -> None:
        self.rows.append((t, {n: rss_kb(p.pid) for n, p in self.lab.procs.items() if p.poll() is None}))

    def report(self, title: str) -> None:
        names = sorted({n for _, r in self.rows for n in r})
        print(f"  RSS over time, MB ({title}):")
        print("    " + f"{'t [s]':>8}" + "".join(f"{n:>12}" for n in names))
        step = max(1, len(self.rows) // 8)
        for t, r in self.rows[::step] + self.rows[-1:]:
            print("    " + f"{t:8.0f}" + "".join(f"{r.get(n, 0) / 1024:12.1f}" for n in names))
        t_end = self.rows[-1][0]  # baseline: the first sample after 20 % of the run (imports, buffers warm)
        first, last = next(r for r in self.rows if r[0] >= 0.2 * t_end), self.rows[-1]
        growth = {n: (last[1].get(n, 0) - first[1].get(n, 0)) / 1024 for n in names}
        print("    growth after warm-up, MB: " + ", ".join(f"{n} {g:+.1f}" for n, g in growth.items()))


def lost_samples(obs: Observer, k0: int, k1: int, exclude: set[int] = frozenset()) -> int:
    seen = {lv.seq for lv, _ in obs.decoded(Stream.LEVELS)}
    missing = [k for k in range(k0, k1 + 1) if k not in seen and k not in exclude]
    if missing:
        print(f"  missing samples: {missing[:10]}{' ...' if len(missing) > 10 else ''}")
    return len(missing)


def lockstep(duration_s: float, tmp: Path) -> dict:
    lab = RigProcs(REPO / "deploy" / "paper-nominal.toml", RIG, AGENTS,
                   BASE + ["mode=lockstep", f"duration_s={duration_s}"], tmp)
    obs = lab.start_all(observer=True)
    rss, t0 = Rss(lab), time.time()
    n = int(round(duration_s / 0.1))
    try:
        while not any(ev.kind == "run.end" for ev, _ in obs.decoded(Stream.EVENTS)):
            rss.sample(time.time() - t0)
            if not all(lab.alive(x) for x in lab.procs):
                raise RuntimeError(f"a process died: {[x for x in lab.procs if not lab.alive(x)]}")
            time.sleep(1.0)
        wait_for(lambda: len(obs.decoded(Stream.LEVELS)) >= n + 1, timeout_s=10)
        rss.sample(time.time() - t0)
        wall = time.time() - t0
        lost = lost_samples(obs, 0, n)
        end = next(ev for ev, _ in obs.decoded(Stream.EVENTS) if ev.kind == "run.end")
        print(f"lock-step: {duration_s:g} s simulated, {n + 1} samples, wall {wall:.0f} s "
              f"({end.data.get('x_real_time', 0):.0f}x real time), lost {lost}")
        rss.report("lock-step")
        return {"samples": n + 1, "lost": lost}
    finally:
        obs.close()
        lab.stop_all()


def fuzz(fz, rng: random.Random, k: int) -> tuple[int, int]:
    """Malformed inputs on every key and params queryable: (tried, undecodable pump commands sent)."""
    from test_faults import fuzz_payloads

    tried, bad, dec = 0, 0, Decoder(Stream.PUMP)
    for st in Stream:
        for p in fuzz_payloads(rng, st, max(0, k - 50)):
            fz.put(keys.stream(RIG, st), p)
            tried += 1
            if st is Stream.PUMP:
                try:
                    dec.decode(p)
                except BadMessage:
                    bad += 1
            time.sleep(0.002)
    for name in ("plant", "controller"):
        for payload in (b"\xff", b"[1]", b'{"nope": 1}', b'{"u_max_v": -1}'):
            list(fz.get(keys.params(RIG, name), payload=payload, timeout=3.0))
            tried += 1
    return tried, bad


def realtime(duration_s: float, tmp: Path, router_fault: bool) -> dict:
    lab = RigProcs(REPO / "deploy" / "paper-nominal.toml", RIG, AGENTS,
                   BASE + ["mode=realtime", f"duration_s={duration_s}", "lockstep.window=20"], tmp)
    obs = lab.start_all(observer=True)
    rss, t0 = Rss(lab), time.time()
    rng = random.Random(1)
    faults, survived, tried, bad_sent, outage = 0, 0, 0, 0, set()
    reconnect_s = None
    n = int(round(duration_s / 0.1))

    def last() -> int:
        lv = obs.decoded(Stream.LEVELS)
        return lv[-1][0].seq if lv else -1

    def rejected() -> int:
        return max([ev.data.get("rejected", 0) for ev, _ in obs.decoded(Stream.EVENTS) if ev.kind == "safety.rejected"],
                   default=0)

    plan = {0.3: "controller", 0.5: "fuzz", 0.7: "router" if router_fault else None}
    done = set()
    try:
        wait_for(lambda: last() >= 0, timeout_s=90)
        t_run = time.time()
        while not any(ev.kind == "run.end" for ev, _ in obs.decoded(Stream.EVENTS)):
            frac = (time.time() - t_run) / duration_s
            for at, what in plan.items():
                if frac >= at and at not in done and what:
                    done.add(at)
                    if what == "controller":
                        faults += 1
                        k = last()
                        lab.kill9("controller")
                        time.sleep(2.0)
                        lab.start("controller")
                        ok = wait_for(lambda: any(lv.u_applied > 0 for lv, _ in obs.decoded(Stream.LEVELS)
                                                  if lv.seq > k + 25), timeout_s=30)
                        survived += ok and all(lab.alive(x) for x in lab.procs)
                    elif what == "router":
                        faults += 1
                        k = last()
                        lab.kill9("router")
                        time.sleep(2.0)
                        t_up = time.time()
                        lab.start_router()
                        ok = wait_for(lambda: last() > k + 25, timeout_s=60)
                        reconnect_s = next((w for lv, w in obs.decoded(Stream.LEVELS) if w > t_up), time.time()) - t_up
                        first_back = min((lv.seq for lv, w in obs.decoded(Stream.LEVELS) if w > t_up), default=k)
                        outage = set(range(k + 1, first_back))
                        survived += ok and all(lab.alive(x) for x in lab.procs)
                    elif what == "fuzz":
                        r0 = rejected()
                        fz = zenoh.open(client_config(lab.endpoint))
                        t_, b_ = fuzz(fz, rng, last())
                        for _ in range(3000):
                            fz.put(keys.stream(RIG, Stream.PUMP), rng.randbytes(rng.randint(1, 40)))
                        fz.close()
                        tried, bad_sent = t_ + 3000, b_
                        wait_for(lambda: rejected() >= r0 + b_, timeout_s=20)
                        fuzz_rejected = rejected() - r0
            rss.sample(time.time() - t0)
            if not all(lab.alive(x) for x in lab.procs):
                raise RuntimeError(f"a process died: {[x for x in lab.procs if not lab.alive(x)]}")
            time.sleep(1.0)
        wait_for(lambda: last() >= n, timeout_s=10)
        rss.sample(time.time() - t0)
        lost = lost_samples(obs, 0, n, outage)
        applied = [lv.u_applied for lv, _ in obs.decoded(Stream.LEVELS)]
        unsafe = sum(1 for u in applied if not (math.isfinite(u) and 0.0 <= u <= 12.0))
        print(f"realtime: {duration_s:g} s, {n + 1} samples, lost {lost}"
              f"{f', outage (no router) {len(outage)}' if outage else ''}, unsafe pump values applied {unsafe}")
        print(f"  faults injected {faults}, survived {survived}; inputs tried {tried}, undecodable pump commands "
              f"{bad_sent}, rejected by the plant {locals().get('fuzz_rejected', 0)} (the flood's are shed by its "
              f"bounded inbox or rejected)")
        if reconnect_s is not None:
            print(f"  router kill -9 + restart: first sample back {reconnect_s:.2f} s after the new router started")
        rss.report("realtime")
        return {"lost": lost, "faults": faults, "survived": survived, "tried": tried, "unsafe": unsafe}
    finally:
        obs.close()
        lab.stop_all()


def flood_clock(phase_s: float, tmp: Path) -> dict:
    """A flood on one key from a broken client (realtime, the plain router `twotank run` starts, with
    its size filter): ``phase_s`` s quiet, then 1 MiB puts on pump as fast as the client can, then
    small garbage on pump as fast as it can. Per phase: the plant's sample period at the observer
    (p50 / p99 / max, ms), samples published against the expected, and the plant's events."""
    limits = run_rate_limits("realtime")  # the router twotank run starts for a realtime run
    lab = RigProcs(REPO / "deploy" / "paper-nominal.toml", RIG, AGENTS,
                   BASE + ["mode=realtime", "duration_s=3600", "lockstep.window=20"], tmp,
                   router_args=[x for k, hz in limits.items() for x in ("--rate-limit", f"{k}={hz:g}")])
    obs = lab.start_all(observer=True)
    res: dict = {}
    try:
        wait_for(lambda: len(obs.decoded(Stream.LEVELS)) > 20, timeout_s=90)
        marks = {}
        phases = (("quiet", 0, 0.0), ("1 MiB puts, flat out", 1 << 20, 0.0), ("small garbage, 2,000/s", 6, 0.0005),
                  ("small garbage, flat out", 6, 0.0))
        for name, size, pause in phases:
            t0, n = time.time(), 0
            if size:  # the flooder is its own process (its GIL is not the observer's)
                code = (f"import sys, time, zenoh, json\nsys.path.insert(0, {str(REPO / 'tests')!r})\n"
                        f"from labnet import client_config\ns = zenoh.open(client_config({lab.endpoint!r}))\n"
                        f"pub = s.declare_publisher({keys.stream(RIG, Stream.PUMP)!r})\n"
                        f"b = b'\\xc1' * {size}\nt0, n = time.time(), 0\n"
                        f"while time.time() - t0 < {phase_s}:\n    pub.put(b)\n    n += 1\n"
                        f"    time.sleep({pause}) if {pause} else None\nprint(n)\ns.close()\n")
                out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=phase_s + 60)
                n = int(out.stdout.strip() or 0)
            else:
                time.sleep(phase_s)
            marks[name] = (t0, time.time(), n)
        time.sleep(1.5)
        lv = [(m.seq, w) for m, w in obs.decoded(Stream.LEVELS)]
        evs = [(e, w) for e, w in obs.decoded(Stream.EVENTS) if e.source == "plant"]
        for name, (t0, t1, n) in marks.items():
            ws = sorted(w for _, w in lv if t0 <= w <= t1)
            d = sorted((b - a) * 1e3 for a, b in zip(ws, ws[1:]))
            q = (lambda f: d[min(len(d) - 1, int(f * len(d)))]) if d else (lambda f: float("nan"))
            rej = [e for e, w in evs if t0 <= w <= t1 and e.kind == "safety.rejected"]
            res[name] = {"puts": n, "samples": len(ws), "expected": int((t1 - t0) / 0.1),
                         "period_p50_ms": q(0.5), "period_p99_ms": q(0.99), "period_max_ms": d[-1] if d else None,
                         "rejected_events": len(rej),
                         "rejected": max([e.data.get("rejected", 0) for e in rej], default=0)}
        res["alive"] = all(lab.alive(x) for x in lab.procs)
    finally:
        obs.close()
        lab.stop_all()
    for name, r in res.items():
        print(f"  {name}: {r}")
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lockstep-s", type=float, default=3600.0, help="simulated seconds of the lock-step run (0: skip)")
    ap.add_argument("--realtime-s", type=float, default=600.0, help="seconds of the realtime run (0: skip)")
    ap.add_argument("--router-fault", action="store_true", help="also kill -9 and restart the router (realtime)")
    ap.add_argument("--flood-s", type=float, default=0.0,
                    help="measure the plant's clock under a flood on pump, this long per phase (0: skip)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        res = {}
        if a.lockstep_s > 0:
            (Path(d) / "ls").mkdir()
            res["lockstep"] = lockstep(a.lockstep_s, Path(d) / "ls")
        if a.realtime_s > 0:
            (Path(d) / "rt").mkdir()
            res["realtime"] = realtime(a.realtime_s, Path(d) / "rt", a.router_fault)
        if a.flood_s > 0:
            (Path(d) / "fl").mkdir()
            print("flood on one key (realtime, Ts = 100 ms):")
            res["flood"] = flood_clock(a.flood_s, Path(d) / "fl")
    print("summary:", res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
