"""The scheduler agent: the scenario's ``reference`` and ``disturbance`` for every sample, published
AHEAD of the plant, and ``events`` at each disturbance onset and end.

Both depend only on time (t_k = k·Ts), so they are never on the critical path of a step: driven by
the ``levels`` it sees, the scheduler keeps samples up to k + W published (W =
``lockstep.window``), refilling by half windows. The controller and the plant buffer them by
``seq``. Only sample 0 waits for them (nothing is published before the plant's first sample, so
no message is sent before every subscriber is there). Values come from
:mod:`agents.scheduler.kernel` (the same floats as the in-process simulator).
"""

from __future__ import annotations

from agents.runtime.agent import Agent, run_agent
from agents.scenario import Inflow
from agents.scheduler import kernel
from twotank_msgs.codec import BadMessage, Decoder, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Disturbance, Reference


def disturbance_edges(scenario) -> list[tuple[int, str, str, dict]]:
    """(seq, kind, message, data) of each disturbance's onset and end: the first sample k with
    t_k = k·Ts inside / past [t_start_s, t_end_s), sorted by seq."""
    ts, n = scenario.ts_s, scenario.n_samples
    out = []
    for i, ev in enumerate(scenario.disturbances):
        k0 = next((k for k in range(n + 1) if ev.t_start_s <= k * ts), None)
        k1 = next((k for k in range(k0 or 0, n + 1) if ev.t_end_s <= k * ts), None)
        what = (f"inflow {ev.q_cm3_s} cm³/s into tank 2" if type(ev) is Inflow
                else f"tank-1 outlet x{ev.scale}")
        data = {"index": i, "t_start_s": ev.t_start_s, "t_end_s": ev.t_end_s}
        if k0 is not None:
            out.append((k0, "disturbance.start", f"{what} from {ev.t_start_s} s", data))
        if k1 is not None:
            out.append((k1, "disturbance.end", f"{what} ends at {ev.t_end_s} s", data))
    return sorted(out, key=lambda e: e[0])


def body(agent: Agent) -> None:
    scen = agent.scenario
    ts, n = float(scen.ts_s), scen.n_samples
    window = agent.deploy.lockstep.window
    tab, events = kernel.table(scen.reference), scen.disturbances
    agent.subscribe_batched(Stream.LEVELS)
    ref_pub = agent.publisher(Stream.REFERENCE)
    dist_pub = agent.publisher(Stream.DISTURBANCE)
    agent.ready()
    edges = disturbance_edges(scen)
    dec = Decoder(Stream.LEVELS)
    next_seq = 0  # first sample not yet published
    seen = -1
    while not agent.stopping:
        item = agent.get(0.5)
        if item is None or item[0] != "levels":
            continue
        try:
            k = dec.decode(item[1]).seq
        except BadMessage as e:
            agent.event("scheduler.bad_message", str(e), severity="warning")
            continue
        if k <= seen:
            continue
        seen = k
        if next_seq <= min(n, k + window // 2):
            until = min(n, k + window)
            for j in range(next_seq, until + 1):
                t = j * ts
                r = kernel.reference(t, tab)
                d = kernel.disturbance(t, events)
                ref_pub.put(encode(Reference(t=t, seq=j, r=r.r, r_dot=r.r_dot, r_ddot=r.r_ddot)))
                dist_pub.put(encode(Disturbance(t=t, seq=j, q_in=d.q_in, outlet1_scale=d.outlet1_scale)))
            next_seq = until + 1
        while edges and edges[0][0] <= k:
            seq, kind, msg, data = edges.pop(0)
            agent.event(kind, msg, seq=seq, t=seq * ts, data=data)


def main(argv: list[str]) -> int:
    return run_agent("scheduler", argv, body)
