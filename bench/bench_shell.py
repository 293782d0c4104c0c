"""Shell benchmark: the Python cost per lock-step step of the controller's declared handlers,
next to the same work written inline (the floor), no bus.

    PYTHONPATH=. python bench/bench_shell.py [--steps 20000] [--repeats 7]

Per step the controller gets reference k and levels k and answers pump k: decode both, the law
(deploy/paper-nominal.toml's), encode pump and controller internals. The floor does exactly that
in one loop; the shell goes through the runtime as the agent does (Agent.dispatch -> on()'s
decode -> on_pair's LeadJoin -> LawShell.answer -> publishers), with the Zenoh side stubbed out
(subscribe/publish are no-ops). The difference is what the declarative shell costs per step, to
set beside bench_bus.py's per-step wall time (~300 us on 2 shared cores). Prints the minimum and
median over ``--repeats`` runs (the machine is shared: the minimum is the least disturbed).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents.shells.controller import LawShell  # noqa: E402
from agents.kernels.plant.model import coefficients  # noqa: E402
from agents.bus.agent import Agent  # noqa: E402
from agents.bus.deploy import load_deploy  # noqa: E402
from twotank_msgs.codec import Decoder, encode  # noqa: E402
from twotank_msgs.keys import Stream  # noqa: E402
from twotank_msgs.messages import Controller, Levels, Pump, Reference  # noqa: E402


class NullPublisher:
    def put(self, _payload: bytes) -> None:
        pass


def bus_items(n: int) -> list[tuple]:
    """The inbox items of n steps: reference k (ahead), then levels k."""
    items = []
    for k in range(n):
        items.append(("reference", encode(Reference(t=k * 0.1, seq=k, r=10.0, r_dot=0.0, r_ddot=0.0)), None))
        items.append(("levels", encode(Levels(t=k * 0.1, seq=k, h1=5.0 + 1e-4 * k, h2=4.0, u_applied=1.0,
                                              overflow=False, u_cmd_last=1.0)), None))
    return items


def offline_agent(loaded, entry) -> Agent:
    """An Agent with the runtime's handler machinery and no session (Zenoh calls stubbed)."""
    a = Agent.__new__(Agent)
    a.kind, a.name, a.rig = entry.kind, entry.name, entry.rig
    a.config, a.scenario, a.deploy = entry.config, loaded.scenarios[entry.rig], loaded.deploy
    a._handlers, a._alive, a._joins, a.bad_messages = {}, {}, [], 0
    a._handlers["alive"] = a._on_alive_item
    a.params, a._on_set = None, None
    a.subscribe = lambda *_a, **_k: None
    a.serve_params = lambda *_a, **_k: None
    a.publisher = lambda *_a, **_k: NullPublisher()
    a.event = lambda *_a, **_k: None
    return a


def floor(loaded, entry, items: list[tuple]) -> float:
    """s per step: the controller's work written inline."""
    scen = loaded.scenarios[entry.rig]
    spec, gains = entry.config.law_gains(scen)
    P = spec.prepare(gains, coefficients(scen.model_params()), float(scen.ts_s))
    pump_pub, ctrl_pub = NullPublisher(), NullPublisher()
    dec_lv, dec_ref = Decoder(Stream.LEVELS), Decoder(Stream.REFERENCE)
    refs, state, step, law = {}, None, spec.step, spec.name
    t0 = time.perf_counter()
    for tag, data, _ in items:
        if tag == "reference":
            r = dec_ref.decode(data)
            refs[r.seq] = r
            continue
        lv = dec_lv.decode(data)
        ref = refs.pop(lv.seq)
        if state is None:
            state = spec.init(P, lv)
        u, state, internals = step(lv, ref, state, P)
        u = float(u)
        pump_pub.put(encode(Pump(t=lv.t, seq=lv.seq, u=u, source="controller")))
        ctrl_pub.put(encode(Controller(t=lv.t, seq=lv.seq, law=law, u=u,
                                       internals={key: float(v) for key, v in internals.items()})))
    return (time.perf_counter() - t0) / (len(items) // 2)


def shell(loaded, entry, items: list[tuple]) -> float:
    """s per step: the same through the controller's declared handlers, as serve() runs them."""
    a = offline_agent(loaded, entry)
    law = LawShell(a)
    join = a.on_pair(Stream.LEVELS, Stream.REFERENCE, law.answer, wait_s=1.0, on_missing=law.no_reference)
    law.declare_publishers()
    dispatch, wait, flush = a.dispatch, join.wait, join.flush
    t0 = time.perf_counter()
    for item in items:
        wait(0.5)
        dispatch(item)
        flush()
    return (time.perf_counter() - t0) / (len(items) // 2)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    loaded = load_deploy(str(ROOT / "deploy" / "paper-nominal.toml"), [])
    entry = loaded.find_kind(loaded.deploy.rigs[0].name, "controller")
    items = bus_items(args.steps)
    res: dict[str, list[float]] = {"floor": [], "shell": []}
    for _ in range(args.repeats):  # interleaved: both see the same load
        res["floor"].append(floor(loaded, entry, items))
        res["shell"].append(shell(loaded, entry, items))
    print(f"bench_shell: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} "
          f"(shared machine); controller law {entry.config.law}, {args.steps} steps x {args.repeats}")
    for name, xs in res.items():
        print(f"   {name:6s} {min(xs) * 1e6:6.2f} us/step min, {statistics.median(xs) * 1e6:6.2f} median")
    extra = min(res["shell"]) - min(res["floor"])
    print(f"   the declared shell costs {extra * 1e6:.2f} us/step more than the inline floor "
          f"({min(res['shell']) / min(res['floor']):.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
