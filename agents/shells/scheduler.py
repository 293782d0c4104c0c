"""The scheduler agent: the scenario's ``reference`` and ``disturbance`` for every sample, published
AHEAD of the plant, and ``events`` at each disturbance onset and end.

Both depend only on time (t_k = k·Ts), so they are never on the critical path of a step: driven by
the ``levels`` it sees, the scheduler keeps samples up to k + W published (W =
``lockstep.window``), refilling by half windows. The controller and the plant buffer them by
``seq``.

Who receives a window: the scheduler follows the liveliness of every other agent of its rig (a
token is declared after the agent's subscribers, so whoever shows one receives). The first window
(samples 0..W) goes out as soon as the agents the plant waits for are up (and those of
``--wait-for``: ``twotank run`` names its own trace, ``launcher``) — before the plant's
sample 0, so the controller has reference 0 when levels 0 comes. After that, any agent whose token
appears (a restarted controller or metrics agent, a late recorder) gets the window in force
republished at once (samples from the current one up to the end of the window), instead of
waiting up to W samples for the next refill. Values come from :mod:`agents.kernels.reference`
(the same floats as the in-process simulator).
"""

from __future__ import annotations

from typing import Literal

import msgspec

from agents.bus.agent import Agent
from agents.core.limits import not_a_plant_sample
from agents.bus.registry import AgentKind
from agents.loop.scenario import Inflow
from agents.kernels import reference as kernel
from twotank_msgs.codec import encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Disturbance, Levels, Reference


class SchedulerAgentConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The scheduler (reference, disturbance, events of the scenario)."""

    kind: Literal["scheduler"] = "scheduler"
    host: str = ""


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


def first_window_waits_for(agent: Agent) -> set[str]:
    """The agents whose tokens the first window waits for: those the plant side waits for (its
    ``wait_for``, default every agent of the rig) and the plant side itself, minus this one."""
    rig = agent.loaded.rig_agents(agent.rig)
    plant = agent.loaded.clock(agent.rig)
    names = {e.name for e in rig}
    if plant is not None and getattr(plant.config, "wait_for", None) is not None:
        names = set(plant.config.wait_for) | {plant.name}
    return {n for n in names if n != agent.name and n in {e.name for e in rig}}


class Schedule:
    """The scheduler's state on the bus: which agents are up, how far the window is published."""

    def __init__(self, agent: Agent, first: set[str]):
        scen = agent.scenario
        self.agent, self.first = agent, first
        self.ts, self.n = float(scen.ts_s), scen.n_samples
        self.window = agent.deploy.lockstep.window
        self.tab, self.events = kernel.table(scen.reference), scen.disturbances
        self.edges = disturbance_edges(scen)
        self.up: set[str] = set()
        self.sent = bytearray(self.n + 1)  # sent[j]: sample j's reference and disturbance went out
        self.started = False  # the first window went out
        self.seen = -1  # the latest levels seq seen
        self.ref_pub = agent.publisher(Stream.REFERENCE)
        self.dist_pub = agent.publisher(Stream.DISTURBANCE)

    def publish(self, j0: int, j1: int, again: bool = False) -> None:
        """Reference and disturbance of the samples j0..j1 (within 0..N) not sent yet (``again``:
        all of them)."""
        ts, tab, events, sent = self.ts, self.tab, self.events, self.sent
        for j in range(max(j0, 0), min(j1, self.n) + 1):
            if sent[j] and not again:
                continue
            sent[j] = 1
            t = j * ts
            r = kernel.reference(t, tab)
            d = kernel.disturbance(t, events)
            self.ref_pub.put(encode(Reference(t=t, seq=j, r=r.r, r_dot=r.r_dot, r_ddot=r.r_ddot)))
            self.dist_pub.put(encode(Disturbance(t=t, seq=j, q_in=d.q_in, outlet1_scale=d.outlet1_scale)))

    def on_alive(self, name: str, alive: bool) -> None:
        """The first window once every agent of ``first`` is up; afterwards, to a newcomer, the
        window in force at once."""
        if not alive:
            self.up.discard(name)
            return
        self.up.add(name)
        if self.started:
            lo = max(self.seen, 0)
            hi = min(self.n, lo + self.window)
            self.agent.log.info("%s is up: republishing samples %d..%d", name, lo, hi)
            self.publish(lo, hi, again=True)
        elif self.first <= self.up:
            self.started = True
            self.publish(0, min(self.n, self.window))

    def check_levels(self, lv: Levels) -> str | None:
        """Why ``lv`` cannot be a sample of this rig's plant side (:func:`agents.core.limits.not_a_plant_sample`), or None."""
        return not_a_plant_sample(lv.seq, lv.t, lv.u_applied, self.n, self.ts)

    def on_levels(self, lv: Levels) -> None:
        """Levels k: keep samples k..k + W published (refilled by half windows), and the events of
        the disturbance edges reached. Each levels refills what its own window lacks: one far ahead
        of the plant (none of its samples) never stops the refills of the plant's."""
        k, n, w = lv.seq, self.n, self.window
        if k == self.seen:
            return
        self.seen = k
        if self.sent.find(0, k, min(n, k + w // 2) + 1) != -1:  # a sample of the next half window is not out
            self.publish(k, min(n, k + w))
        while self.edges and self.edges[0][0] <= k:
            seq, kind, msg, data = self.edges.pop(0)
            self.agent.event(kind, msg, seq=seq, t=seq * self.ts, data=data)


def body(agent: Agent) -> None:
    first = first_window_waits_for(agent) | set(agent.args.wait_for)  # --wait-for: the launcher's trace
    sched = Schedule(agent, first)
    agent.on(Stream.LEVELS, sched.on_levels, batched=True, check=sched.check_levels)
    for name in {e.name for e in agent.loaded.rig_agents(agent.rig)} | first:
        if name != agent.name:
            agent.watch(name)
    # A recorder on another rig records this one: the first window waits for it too (the plant's
    # sample 0 does), and if it comes back, it gets the window in force at once.
    for rig, name in agent.loaded.recorders_elsewhere(agent.rig):
        agent.watch(name, rig)
        first.add(name)
    agent.on_alive(None, sched.on_alive)  # every agent watched above
    agent.ready()
    agent.serve()


AGENT = AgentKind("scheduler", SchedulerAgentConfig, body, wait_for_launcher=True,
                  publishes=("reference", "disturbance"))
