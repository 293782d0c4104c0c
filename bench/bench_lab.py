"""The lab's speed ladder, in ONE run: floor → bare loop → minimal lab → full lab, and start-up.

    python bench/bench_lab.py [--steps 3000] [--repeat 3] [--startup-runs 5] [--modes router,peer] [--no-compile]
    python bench/bench_lab.py --compare-batches [--repeat 4] [--modes router,peer]

Every figure is measured in this run, on this machine, with the agents' process placement
(``zenoh.cpu_placement``, the default). Rungs, each through a ``twotank router`` and with peer
links:

1. floor: the bare Zenoh round trip between two processes (40 B, callback → queue hand-off;
   bench/bench_bus.py's chain), µs per round trip;
2. bare lock-step loop: two raw zenoh-python processes, plant ↔ controller, the lab's messages
   (``twotank_msgs`` codec), kernels (``agents.kernels.plant.model.step``, the deploy file's law) and
   step order, and nothing else (no runtime, scheduler, safety, params, liveliness);
2b. the bare loop with four passive subscribers of both its streams (Zenoh FIFO channels drained
   every 10 ms, on the listener core; with peer links each dials the plant and the controller, as
   the lab's peers do) — as many listeners as the full lab has on ``levels`` (scheduler, metrics,
   recorder, the launcher's trace): what per-sample listeners cost before any of the lab's code
   (the router's fan-out, or with peer links the publishers' own writes to every listener);
2c. the same four listeners reading the loop's messages 32 at a time, as the lab's observers do in
   a lock-step run (the plant and the controller also put each message, with the next ones, in a
   ``Batch`` on a batch key: agents/bus/feed.py): the floor of the lab's design;
3. minimal lab: ``twotank run`` of deploy/paper-nominal.toml with only plant, controller and
   scheduler;
4. full lab: ``twotank run deploy/paper-nominal.toml`` as shipped (recorder, metrics and the
   launcher's trace included).

``--compare-batches`` measures only the full lab, alternating run by run the deploy file as shipped
(the observers read the per-sample streams in batches of ``lockstep.observer_batch``) and the same
with ``lockstep.observer_batch=1`` (every observer reads every sample alone, as before the batches):
a step and the CPU per step of each process, medians over ``--repeat`` rounds.

For each: × real time of the loop (sample 0 → N; the plant's ``run.end`` for the lab) and of the
whole command (exec → exit: start-up and teardown included), µs per step, and the ratios to the
floor and to the bare loop. Then start-up (exec of ``twotank run`` → its "agents up" line) and
teardown (the plant's last sample → the command's exit) over ``--startup-runs`` short runs, and
where the CPU of a full-lab step goes (per process, on both cores).

Targets (issue 11): start-up ≤ 1.5 s, teardown ≤ 1 s; full lab ≥ 150× via the router and ≥ 250×
with peer links; a step ≤ 1.5× "the bare plant ↔ controller round trip measured with the same
process placement", read here (and in docs/performance.md) as a step of the bare loop (rung 2: plant ↔
controller, the same placement); the step's ratio to the floor (rung 1, a bare ping-pong with
neither plant nor controller) is printed beside it. The machine may be shared: read the ratios, which
come from the same run, before the absolute figures. Where PYTHONDONTWRITEBYTECODE is set (this
project's machines), the project's modules are compiled to bytecode first, as pip does for an
installed package (``--no-compile``: not; bench_bus.compile_project).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import bench_bus  # noqa: E402
from agents.apps.launcher import free_port  # noqa: E402
from agents.bus.session import _cpus  # noqa: E402

ENV = dict(os.environ, PYTHONPATH=str(ROOT))
DEPLOY = "deploy/paper-nominal.toml"

#: The bare lock-step loop: argv = role mode endpoint deploy steps. The plant prints its loop time.
BARE = r'''
import json, queue, sys, time, zenoh
role, mode, ep, deploy, n = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5])
nl, idx, batch = int(sys.argv[6]), sys.argv[7], int(sys.argv[8])  # listeners, a listener's index, batch size (0: none)
from agents.bus.deploy import load_deploy
from agents.bus.session import place_threads
from agents.kernels.plant import model
from agents.kernels.plant.model import coefficients
from agents.kernels import reference as kernel
from twotank_msgs.codec import BatchDecoder, Decoder, encode, encode_batch
from twotank_msgs.messages import Levels, Pump
loaded = load_deploy(deploy, [f"duration_s={n * 0.1:g}"])
rig = loaded.deploy.rigs[0].name
scen = loaded.scenarios[rig]
c = zenoh.Config()
c.insert_json5("mode", json.dumps(mode))
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
c.insert_json5("scouting/delay", "0")
eps = ep.split(",")  # via a router: its endpoint; peer links: the plant's, then the controller's
if mode != "peer":
    listen, dial = [], eps[:1]
elif role == "plant":
    listen, dial = eps[:1], []
elif role == "controller":
    listen, dial = eps[1:2], eps[:1]
else:  # a listener dials both, as the lab's peers do
    listen, dial = [], eps
if listen:
    c.insert_json5("listen/endpoints", json.dumps(listen))
if dial:
    c.insert_json5("connect/endpoints", json.dumps(dial))
    c.insert_json5("connect/timeout_ms", "-1")
    c.insert_json5("connect/retry", '{"period_init_ms": 20, "period_max_ms": 100, "period_increase_factor": 2}')
place_threads("listener" if role == "listener" else "critical", eps[:1])
s = zenoh.open(c)
q = queue.SimpleQueue()
inkey, outkey = ("bare/pump", "bare/levels") if role == "plant" else ("bare/levels", "bare/pump")
sub = s.declare_subscriber(inkey, lambda smp: q.put(smp.payload.to_bytes()))
pub = s.declare_publisher(outkey, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
bpub = s.declare_publisher(outkey.replace("bare/", "bare/batch/"), congestion_control=zenoh.CongestionControl.BLOCK)
buf = []


def put(data):  # each message alone to the loop, and (2c) in batches to the listeners
    pub.put(data)
    if batch:
        buf.append(data)
        if len(buf) >= batch:
            bpub.put(encode_batch(outkey.split("/")[-1], buf))
            buf.clear()


tok = s.liveliness().declare_token("bare/alive/" + role)
ts, N, sub_n = float(scen.ts_s), scen.n_samples, int(scen.substeps)
if role == "listener":  # a passive subscriber of both streams (FIFO, drained every 10 ms), as the lab's listeners
    streams = ("levels", "pump")
    subs = [s.declare_subscriber(f"bare/batch/{k}" if batch else f"bare/{k}", zenoh.handlers.FifoChannel(1_000_000))
            for k in streams]
    unbatch = [BatchDecoder(k).decode for k in streams]
    while mode == "peer" and len(list(s.info.peers_zid())) < 2:  # linked to the plant AND the controller
        time.sleep(0.005)
    tok2 = s.liveliness().declare_token("bare/alive/listener" + idx)
    got, last = 0, time.monotonic()
    while got < 2 * N + 1 and not (got and time.monotonic() - last > 2.0):  # all, or the loop is over
        for x, ub in zip(subs, unbatch):
            while (smp := x.try_recv()) is not None:
                got, last = got + (len(ub(smp.payload.to_bytes())) if batch else 1), time.monotonic()
        time.sleep(0.01)
elif role == "plant":
    want = {"bare/alive/controller"} | {f"bare/alive/listener{i}" for i in range(nl)}
    ls = s.liveliness().declare_subscriber("bare/alive/*", zenoh.handlers.FifoChannel(64), history=True)
    seen = set()
    while not want <= seen:
        seen.add(str(ls.recv().key_expr))
    kt = coefficients(scen.plant_params())
    h1, h2, u_applied = float(scen.initial.h1_cm), float(scen.initial.h2_cm), 0.0
    dec, step, get = Decoder("pump"), model.step, q.get
    events = scen.disturbances
    print("start", flush=True)
    t0 = time.perf_counter()
    for k in range(N + 1):
        t = k * ts
        put(encode(Levels(t=t, seq=k, h1=h1, h2=h2, u_applied=u_applied,
                          overflow=bool(model.overflowing(h1, h2, kt)), u_cmd_last=u_applied)))
        if k == N:
            break
        p = dec.decode(get(timeout=10))
        u = min(12.0, max(0.0, p.u))
        d = kernel.disturbance(t, events)
        h1, h2 = step(h1, h2, u, d.q_in, d.outlet1_scale, kt, ts, sub_n)
        u_applied = u
    print(time.perf_counter() - t0, h1, flush=True)
else:
    cfg = loaded.find_kind(rig, "controller").config
    spec, gains = cfg.law_gains(scen)
    P = spec.prepare(gains, coefficients(scen.model_params()), ts)
    tab = kernel.table(scen.reference)
    dec, get, state = Decoder("levels"), q.get, None
    while True:
        lv = dec.decode(get())
        if state is None:
            state = spec.init(P, lv)
        u, state, _ = spec.step(lv, kernel.reference(lv.t, tab), state, P)
        put(encode(Pump(t=lv.t, seq=lv.seq, u=float(u), source="controller")))
        if lv.seq == N:
            break
if buf:  # the last batch
    bpub.put(encode_batch(outkey.split("/")[-1], buf))
s.close()
'''


def bare_loop(mode: str, n: int, listeners: int = 0, port: int | None = None, batch: int = 0) -> dict:
    """The bare lock-step loop (module docstring, rung 2) over ``n`` samples, with ``listeners``
    passive subscribers of both its streams (rung 2b; ``batch`` > 0: reading batches of that many
    messages, rung 2c): loop_s (the plant's
    sample 0 -> N), whole_s (router and both processes spawned -> all exited), and, as
    bench_bus.run_deploy gives them, ``cpu`` (per process, schedstat sampled every 0.1 s), ``t_up``
    (the loop's start) and ``ends`` (for bench_bus.breakdown)."""
    ep = f"tcp/127.0.0.1:{port or free_port()}"
    if mode == "peer":  # the controller listens too: every listener dials both, as the lab's peers do
        ep += f",tcp/127.0.0.1:{free_port()}"
    procs: dict[str, subprocess.Popen] = {}
    t0 = time.perf_counter()
    try:
        if mode == "router":
            procs["router"] = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen", ep,
                                                "--cpu-placement"], cwd=ROOT, env=ENV, stderr=subprocess.DEVNULL)
        zmode = "client" if mode == "router" else "peer"
        args = [zmode, ep, DEPLOY, str(n), str(listeners)]
        procs["bare/plant"] = plant = subprocess.Popen([sys.executable, "-c", BARE, "plant", *args, "-", str(batch)],
                                                       cwd=ROOT, env=ENV, stdout=subprocess.PIPE, text=True)
        procs["bare/controller"] = subprocess.Popen([sys.executable, "-c", BARE, "controller", *args, "-", str(batch)],
                                                    cwd=ROOT, env=ENV)
        for i in range(listeners):
            procs[f"bare/listener{i}"] = subprocess.Popen([sys.executable, "-c", BARE, "listener", *args, str(i),
                                                           str(batch)], cwd=ROOT, env=ENV)
        lines: list[tuple[float, str]] = []
        reader = threading.Thread(target=lambda: lines.extend((time.perf_counter(), ln) for ln in plant.stdout),
                                  daemon=True)
        reader.start()
        series: dict[str, list] = {}
        while plant.poll() is None and time.perf_counter() - t0 < 300:
            now = time.perf_counter()
            for label, p in procs.items():
                st = bench_bus._schedstat(p.pid)
                if st is not None:
                    series.setdefault(label, []).append((now, st))
            time.sleep(0.1)
        for p in procs.values():
            if p is not procs.get("router"):
                p.wait(60)
        reader.join(5)
        whole = time.perf_counter() - t0
        t_start = next(t for t, ln in lines if ln.startswith("start"))
        loop_s = float(next(ln for _, ln in lines if not ln.startswith("start")).split()[0])
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
                p.wait(10)
    return {"loop_s": loop_s, "whole_s": whole, "samples": n, "cpu": series, "t_up": t_start,
            "ends": [{"wall_s": loop_s, "samples": n}]}


MINIMAL = """# bench/bench_lab.py: deploy/paper-nominal.toml with only the plant, the controller and the scheduler
scenario = "paper-nominal"
mode = "lockstep"
[zenoh]
mode = "client"
[router]
listen = ["tcp/127.0.0.1:0"]
[lockstep]
timeout_s = 2.0
window = 200
[safety]
overflow_cm = 29.0
overflow_release_cm = 28.0
watchdog_periods = 3
[[rigs]]
name = "nominal"
[rigs.agents.plant]
kind = "plant"
[rigs.agents.controller]
kind = "controller"
law = "ntsmc"
[rigs.agents.scheduler]
kind = "scheduler"
"""


def port_on_core(i: int) -> int:
    """A free port whose endpoint places a run's critical path on CPU ``i`` (mod the CPU count;
    :func:`agents.bus.session.place_threads` picks the core from the port): every rung of a
    round then shares one core, whatever else the machine runs on the other."""
    cpus = _cpus()
    while True:
        p = free_port()
        if zlib.crc32(str(p).encode()) % len(cpus) == i % len(cpus):
            return p


def lab(deploy: str, n: int, peer: bool, port: int | None = None) -> dict:
    """``twotank run`` of ``deploy`` over ``n`` samples: bench_bus.run_deploy's result plus loop_s
    (the plant's run.end wall_s), whole_s, up_s (exec → "agents up") and down_s (last sample → exit)."""
    sets = [f"duration_s={n * 0.1:g}"] + (['zenoh.mode="peer"'] if peer else [])
    if port and not peer:
        sets.append(f'router.listen=["tcp/127.0.0.1:{port}"]')
    t0 = time.perf_counter()
    r = bench_bus.run_deploy(deploy, *sets)
    end = r["ends"][0]
    r.update(loop_s=end["wall_s"], whole_s=r["wall_s"], samples=end["samples"],
             up_s=(r["t_up"] - t0) if r["t_up"] else float("nan"))
    r["down_s"] = r["whole_s"] - r["up_s"] - r["loop_s"]
    # CPU spent by every process of the run until "agents up" (schedstat, interpolated at that
    # instant; a process's time before its first 0.1 s sample is missed: a lower bound). Unlike
    # the wall time, it hardly depends on what else the machine runs.
    at = [bench_bus._at(ser, r["t_up"]) for ser in r["cpu"].values()] if r["t_up"] else []
    r["up_cpu_s"] = sum(a[0] for a in at if a is not None) / 1e9
    return r


def cpu_per_step(r: dict) -> dict[str, float]:
    """µs of CPU per step of each process of a lab run, over the middle 80 % of its loop."""
    e = r["ends"][0]
    ta, tb = r["t_up"] + 0.1 * e["wall_s"], r["t_up"] + 0.9 * e["wall_s"]
    out = {}
    for label, ser in r["cpu"].items():
        a, b = bench_bus._at(ser, ta), bench_bus._at(ser, tb)
        if a and b:
            out[label.split("/")[-1]] = (b[0] - a[0]) / (0.8 * e["samples"]) / 1e3
    return out


def compare_batches(n: int, repeat: int, modes: list[str]) -> None:
    """The full lab with the observers' batches and without (observer_batch=1), alternating."""
    variants = (("batches", []), ("alone", ["lockstep.observer_batch=1"]))
    print(f"\nfull lab ({DEPLOY}, {n} samples), with the observers' batches (as shipped) and without "
          f"(lockstep.observer_batch=1), alternating, {repeat} rounds: medians (best)")
    for mode in modes:
        got: dict[str, list] = {v: [] for v, _ in variants}
        for i in range(repeat):
            for name, sets in (variants if i % 2 == 0 else variants[::-1]):
                extra = sets + (['zenoh.mode="peer"'] if mode == "peer" else [])
                r = bench_bus.run_deploy(DEPLOY, f"duration_s={n * 0.1:g}", *extra)
                e = r["ends"][0]
                got[name].append((e["wall_s"] / e["samples"] * 1e6, cpu_per_step(r)))
        print(f"   {'via a Python router' if mode == 'router' else 'peer links'}:")
        for name, _ in variants:
            steps = [s for s, _ in got[name]]
            procs = sorted({k for _, c in got[name] for k in c})
            med = {k: statistics.median([c.get(k, 0.0) for _, c in got[name]]) for k in procs}
            print(f"     {name:8s} a step {statistics.median(steps):6.1f} us ({min(steps):6.1f}), "
                  f"{0.1e6 / statistics.median(steps):5.0f}x real time; CPU us a step: "
                  + ", ".join(f"{k} {v:.0f}" for k, v in med.items()))


def _pick(runs: list[dict], best: bool) -> dict:
    """The run with the shortest loop (best) or the median one (runs of one rung)."""
    runs = sorted(runs, key=lambda x: x["loop_s"])
    return runs[0] if best else runs[(len(runs) - 1) // 2]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=3000, help="lock-step samples per run (Ts = 0.1 s)")
    ap.add_argument("--repeat", type=int, default=3,
                    help="rounds over every rung, interleaved (a burst of load hits one round, not one rung)")
    ap.add_argument("--startup-runs", type=int, default=5, help="short runs (10 samples) timing start-up and teardown")
    ap.add_argument("--modes", default="router,peer", help="router, peer or both (default)")
    ap.add_argument("--no-compile", action="store_true",
                    help="do not compile the project to bytecode first (see bench_bus.compile_project)")
    ap.add_argument("--compare-batches", action="store_true",
                    help="only the full lab, with the observers' batches and without, alternating (see above)")
    args = ap.parse_args()
    n, modes = args.steps, args.modes.split(",")
    print(f"bench_lab: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start "
          f"(a shared machine shows in the absolute figures; the ratios come from this same run)")
    print(bench_bus.compile_project(args.no_compile))
    if args.compare_batches:
        compare_batches(n, max(2, args.repeat), modes)
        print(f"\nload average at end {os.getloadavg()[0]:.2f}")
        return 0
    runs: dict[tuple[str, str], list] = {}
    with tempfile.TemporaryDirectory() as d:
        minimal = Path(d) / "paper-nominal-minimal.toml"
        minimal.write_text(MINIMAL.replace('scenario = "paper-nominal"',
                                           f'scenario = "{(ROOT / "deploy/scenarios/paper-nominal.toml").as_posix()}"'))
        for i in range(args.repeat):
            for mode in modes:
                # Via the router, round i puts every rung's critical path on core i (mod the cores);
                # peer runs' ports are the launcher's, their core is whichever it gives.
                peer = mode == "peer"
                port = (lambda: None) if peer else (lambda: port_on_core(i))
                rt = bench_bus.round_trip(mode, n, True, port())
                runs.setdefault((mode, "floor"), []).append({"loop_s": rt * n, "samples": n})
                runs.setdefault((mode, "bare"), []).append(bare_loop(mode, n, 0, port()))
                runs.setdefault((mode, "bare+4"), []).append(bare_loop(mode, n, 4, port()))
                runs.setdefault((mode, "bare+4b"), []).append(bare_loop(mode, n, 4, port(), batch=32))
                runs.setdefault((mode, "minimal"), []).append(lab(str(minimal), n, peer, port()))
                runs.setdefault((mode, "full"), []).append(lab(DEPLOY, n, peer, port()))
        ups = [lab(DEPLOY, 10, False) for _ in range(args.startup_runs)]

    sim = n * 0.1
    print(f"\n1-4. lock-step, {n} samples of Ts = 0.1 s ({sim:g} s simulated) per run, {args.repeat} rounds; "
          f"placement as the agents (one core for the critical path)")
    labels = {"floor": "1. floor: bare round trip", "bare": "2. bare lock-step loop (2 processes)",
              "bare+4": "2b. bare loop + 4 passive listeners", "bare+4b": "2c. the same, reading batches of 32",
              "minimal": "3. minimal lab (plant, ctrl, sched)",
              "full": "4. full lab (paper-nominal.toml)"}
    for mode in modes:
        print(f"\n   {'via a Python router' if mode == 'router' else 'peer links'}: best of {args.repeat} "
              f"(median of {args.repeat})")
        print(f"   {'':38s} {'x real time':>16s} {'(whole cmd)':>16s} {'per step us':>16s} {'/ floor':>14s} "
              f"{'/ bare':>14s}")
        rungs = [rung for rung in labels if (mode, rung) in runs]
        picks = {best: {rung: _pick(runs[(mode, rung)], best) for rung in rungs} for best in (True, False)}
        for rung in rungs:
            label = labels[rung]
            cells = []
            for best in (True, False):
                x, fl, bare = picks[best][rung], picks[best]["floor"], picks[best]["bare"]
                step = x["loop_s"] / x["samples"]
                cells.append((sim / x["loop_s"], sim / x["whole_s"] if "whole_s" in x else None, step * 1e6,
                              step / (fl["loop_s"] / fl["samples"]), step / (bare["loop_s"] / bare["samples"])))
            (a1, w1, s1, f1, b1), (a2, w2, s2, f2, b2) = cells
            whole = f"{w1:7.1f}x ({w2:5.1f}x)" if w1 is not None else " " * 16
            print(f"   {label:38s} {a1:7.1f}x ({a2:5.1f}x) {whole} {s1:7.1f} ({s2:6.1f}) {f1:5.2f}x ({f2:4.2f}x) "
                  f"{b1:5.2f}x ({b2:4.2f}x)")
        full, fl, bare = picks[True]["full"], picks[True]["floor"], picks[True]["bare"]
        step = full["loop_s"] / full["samples"]
        tgt = 150 if mode == "router" else 250
        print(f"   full lab (best round): {sim / full['loop_s']:.1f}x real time (target >= {tgt}x), a step "
              f"{step / (bare['loop_s'] / bare['samples']):.2f}x the bare loop (target <= 1.5x; "
              f"{step / (fl['loop_s'] / n):.2f}x the floor)")
        per_round = [(f["loop_s"] / f["samples"]) / (r["loop_s"] / r["samples"])
                     for f, r in zip(runs[(mode, "full")], runs[(mode, "floor")])]
        per_bare = [(f["loop_s"] / f["samples"]) / (b["loop_s"] / b["samples"])
                    for f, b in zip(runs[(mode, "full")], runs[(mode, "bare")])]
        print(f"   full lab / floor, round by round: {', '.join(f'{x:.2f}x' for x in per_round)}; "
              f"/ bare loop: {', '.join(f'{x:.2f}x' for x in per_bare)}")
        print("   where the CPU goes (median round), bare loop:")
        print(bench_bus.breakdown(picks[False]["bare"]))
        print("   full lab:")
        print(bench_bus.breakdown(picks[False]["full"]))

    print(f"\n5. start-up and teardown of `twotank run {DEPLOY}` (router, 10 samples), over {len(ups)} runs")
    if ups:
        up, down = [u["up_s"] for u in ups], [u["down_s"] for u in ups]
        print(f"   exec -> 'agents up': median {statistics.median(up):.2f} s, min {min(up):.2f}, max {max(up):.2f} "
              f"(target <= 1.5 s)")
        print(f"   last sample -> exit: median {statistics.median(down):.2f} s, min {min(down):.2f}, max {max(down):.2f} "
              f"(target <= 1 s)")
        cpu = [u["up_cpu_s"] for u in ups]
        print(f"   CPU of all processes until 'agents up': median {statistics.median(cpu):.2f} s (at least; on "
              f"{os.cpu_count()} idle cores the start-up cannot take less than about {statistics.median(cpu) / (os.cpu_count() or 1):.2f} s)")
        lx = [r for k, v in runs.items() if k[1] == "full" for r in v]
        if lx:
            print("   full-lab runs above, start-up / teardown: " + ", ".join(f"{r['up_s']:.2f} / {r['down_s']:.2f}" for r in lx))
    print(f"\nload average at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
