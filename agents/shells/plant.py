"""The sim-plant agent: the clock of its rig. Publishes ``levels``, applies ``pump`` and
``disturbance`` through the safety kernel (:mod:`agents.kernels.plant.safety`), integrates the model
(:func:`agents.kernels.plant.model.step`, the scenario's TRUE plant and substeps).

Lock-step protocol (``mode = "lockstep"``, simulation only; the step order of
:mod:`agents.loop.simulate`, so the trace is the in-process one, bit for bit)::

    start   every agent declares its subscribers, then its liveliness token. The plant waits
            for the tokens of ``wait_for`` (default: every other agent of its rig, plus the
            launcher's) — whoever shows a token is ready to receive.
    step k  plant      publishes Levels(seq=k, t=k·Ts, h1, h2, u_applied=u_{k-1})
            scheduler  on levels k: keeps reference/disturbance published up to k + W (ahead)
            controller on levels k: reference k is already buffered → publishes Pump(seq=k)
            plant      waits for pump k (and disturbance k, already buffered), applies safety
                       (clamp; a no-op for a law that clamps), steps the model over Ts, k += 1
    end     after levels N (t = N·Ts) the plant publishes the event ``run.end`` and idles
            until it is stopped.

Exactly one round trip (levels k → controller → pump k) is on a step's critical path; whatever
depends only on time was published ahead, and metrics / recorder only listen. A pump k that does
not come within ``lockstep.timeout_s`` (or a disturbance k) is handled as the safety rules say:
pump 0 (and nominal disturbance) for that step plus a ``lockstep.timeout`` event; the run never
hangs. Once the controller's token has gone, the plant no longer waits for its commands (the
pump is held at 0 by the watchdog); once the scheduler's token has gone, it no longer waits for
disturbances (nominal ones are used).

Realtime (``mode = "realtime"``): a deadline loop, ``next += Ts``, on the wall clock. Between
deadlines the plant drains its inbox (pump commands, disturbances, liveliness); at each deadline
it applies the latest accepted command (watchdog: none fresh for ``safety.watchdog_periods``
periods → 0 V), steps the model over Ts and publishes the next sample. It measures its lateness
(deadline → publish) and the sample → pump-command latency, reported in the ``run.end`` event's
data (p50/p99, ms).

Sensors: with the scenario's ``[sensors]`` (noise, quantisation; :mod:`agents.kernels.plant.sensors`) the
plant publishes readings of its true levels — row k of the seeded noise at sample k, drawn in
blocks, the rows the in-process loop uses — so a distributed run stays the in-process one, bit for
bit; the safety kernel's overflow interlock sees the readings, as on a rig.

Liveliness: the plant follows every agent of its rig and publishes ``agent.lost`` / ``agent.up``
when one goes away / comes back (:mod:`agents.kernels.plant.presence`).

Parameters (``twotank/<rig>/params/<plant>``): the safety limits (``[safety]`` of the deploy file).
Pump messages that do not decode (garbage, NaN, ±inf, out of ±100 V) are rejected and counted;
those whose seq answers no recent sample (older than ``safety.watchdog_periods`` samples, from the
future, or older than the last accepted one) are ignored and counted (``stale_seq``, one
``safety.stale_seq`` event per second at most).
"""

from __future__ import annotations

import time
from typing import Literal

import msgspec

from agents.loop.step import plant_side
from agents.core.numeric import percentiles
from agents.kernels.plant import model, sensors
from agents.kernels.plant.presence import Presence
from agents.kernels.plant.safety import Safety, rules_of
from agents.core.pairing import SeqJoin
from agents.bus.agent import Agent
from agents.bus.registry import AgentKind
from twotank_msgs.codec import BadMessage, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Disturbance, Levels, Pump

# Realtime pump commands wait in a Zenoh ring of PUMP_RING samples (beyond it a flood's oldest are
# dropped in Zenoh's threads, not by Python callbacks contending for the GIL) that the loop polls
# every PUMP_POLL_S: arrival times, hence the watchdog's ages and the latency figures, are exact to
# that. The router of a realtime run cuts a flood per client long before (tests/test_flood.py).
PUMP_RING, PUMP_POLL_S = 100_000, 0.002
LAUNCHER = "launcher"  #: the agent name the launcher's liveliness token uses on each rig


class PlantAgentConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The sim plant. wait_for: agents of the rig to wait for (by liveliness) before sample 0
    (None: every other agent of the rig in the deploy file)."""

    kind: Literal["plant"] = "plant"
    wait_for: list[str] | None = None
    host: str = ""  #: informative: the host it runs on in a lab layout


class PlantLoop:
    """State shared by both time modes: the model, the safety kernel, the inbox handling."""

    def __init__(self, agent: Agent):
        self.agent = agent
        scen = agent.scenario
        self.ts, self.n, self.sub = float(scen.ts_s), scen.n_samples, int(scen.substeps)
        self.k_true = model.coefficients(scen.plant_params())
        self.h1, self.h2 = float(scen.initial.h1_cm), float(scen.initial.h2_cm)  # the true levels, cm
        # the readings published (and seen by the safety kernel, as on a rig): the true levels, or
        # with the scenario's [sensors] + seeded noise, quantised, row k at sample k (as simulate does)
        self.noise = sensors.NoiseStream(scen.sensors) if sensors.active(scen.sensors) else None
        self.readout = sensors.readout(scen.sensors)  # quantum, gains, offsets
        self.m1, self.m2 = self.h1, self.h2
        self.safety = Safety(rules_of(agent.deploy.safety, self.ts))
        ctrl = agent.loaded.find_kind(agent.rig, "controller")
        self.controller = ctrl.name if ctrl else None
        sched = agent.loaded.find_kind(agent.rig, "scheduler")
        self.scheduler = sched.name if sched else None
        self.has_scheduler = sched is not None
        self.presence = Presence(e.name for e in agent.loaded.rig_agents(agent.rig) if e.name != agent.name)
        # pump and disturbance of each sample by seq, from the current sample on (the floor)
        self.join = SeqJoin(("pump", "disturbance"), limit=None)
        self.pumps: dict[int, float] = self.join.buffers["pump"]
        self.dists: dict[int, tuple[float, float]] = self.join.buffers["disturbance"]
        self.pump_rx: dict[int, float] = {}  # seq -> wall time of arrival (latency figures)
        self.alive: set[str] = set()
        self.latest_u: float | None = None  # realtime: newest command not yet handed to safety
        self.lv_pub = agent.publisher(Stream.LEVELS, express=True)
        self.now = 0.0  # the safety kernel's clock: t_k in lock-step, wall time since start in realtime
        self.k, self.t, self.realtime = 0, 0.0, False  # the sample the handlers act for (at())

    def publish_events(self, events, seq: int, t: float) -> None:
        for ev in events:
            self.agent.event(ev.kind, ev.message, severity=ev.severity, seq=seq, t=t,
                             data={**ev.data, **self.safety.counters()})

    # -- the handlers (declared in body(); self.k, self.t: the current sample) --------------------
    def declare(self) -> None:
        """On pump, on disturbance (by seq, for the current sample on), on every watched agent's
        liveliness."""
        a = self.agent
        # lock-step: every step waits for its command: a callback, no polling; realtime: a flood on
        # pump must not hold the clock (bench/soak.py --flood-s): a ring the loop polls
        ring = None if a.deploy.mode == "lockstep" else PUMP_RING
        a.on(Stream.PUMP, self.on_pump, on_bad=self.on_bad_pump, ring=ring)
        a.on(Stream.DISTURBANCE, self.on_disturbance, on_bad=self.on_bad_disturbance)
        a.on_alive(None, self.on_alive)

    def on_pump(self, p: Pump) -> None:
        """A command whose seq answers no recent sample is ignored (safety rule 5); lock-step: kept
        for its sample; realtime: the newest, handed to safety by the loop."""
        ok, evs = self.safety.check_seq(p.seq, self.k, self.now)
        if evs:
            self.publish_events(evs, self.k, self.t)
        if not ok:
            return
        if self.realtime:
            self.latest_u = p.u
            self.pump_rx.setdefault(p.seq, time.perf_counter())
        else:
            self.join.add("pump", p.seq, p.u)  # below the current sample: dropped

    def on_bad_pump(self, e: BadMessage) -> None:
        self.publish_events(self.safety.reject(e.reason[:200], self.now), self.k, self.t)

    def on_disturbance(self, d: Disturbance) -> None:
        self.join.add("disturbance", d.seq, (d.q_in, d.outlet1_scale))

    def on_bad_disturbance(self, e: BadMessage) -> None:
        self.agent.event("plant.bad_message", str(e), severity="warning", seq=self.k, t=self.t)

    def on_alive(self, name: str, up: bool) -> None:
        (self.alive.add if up else self.alive.discard)(name)
        ev = self.presence.change(name, up)
        if ev is not None:
            self.agent.event(ev.kind, ev.message, severity=ev.severity, seq=self.k, t=self.t, data=ev.data)
        if name == self.controller:
            self.publish_events(self.safety.controller_alive(up, self.now), self.k, self.t)

    def at(self, k: int, t: float, realtime: bool) -> None:
        """The sample the handlers act for: ``k`` at ``t`` (s); realtime: commands go to the loop."""
        self.k, self.t, self.realtime = k, t, realtime

    def levels(self, seq: int, t: float, u_applied: float) -> None:
        """Publish sample ``seq``: the readings of the true levels (set self.m1, self.m2)."""
        if self.noise is not None:
            e1, e2 = self.noise.row(seq)
            self.m1, self.m2 = sensors.read(self.readout, self.h1, self.h2, e1, e2)
        else:
            self.m1, self.m2 = self.h1, self.h2
        self.lv_pub.put(encode(Levels(t=t, seq=seq, h1=self.m1, h2=self.m2, u_applied=u_applied,
                                      overflow=bool(model.overflowing(self.h1, self.h2, self.k_true)),
                                      u_cmd_last=self.safety.u_last)))

    def wait_start(self, wait_for: list[str]) -> None:
        """Block until every agent of ``wait_for`` shows its liveliness token (or time out)."""
        a = self.agent
        deadline = time.monotonic() + a.deploy.lockstep.start_timeout_s
        self.at(0, 0.0, realtime=False)
        while not a.stopping and not set(wait_for) <= self.alive:
            a.dispatch(a.inbox.get(max(0.01, min(0.5, deadline - time.monotonic()))))
            if time.monotonic() > deadline:
                missing = sorted(set(wait_for) - self.alive)
                raise TimeoutError(f"agents {missing} of rig {a.rig} not up after "
                                   f"{a.deploy.lockstep.start_timeout_s} s")
        a.log.info("all of %s up: starting", sorted(wait_for))

    def on_limits(self, limits) -> None:
        """On a parameter set (the ``[safety]`` limits, checked): the safety rules from it."""
        self.safety.rules = rules_of(limits, self.ts)

    def end(self, wall_s: float, extra: dict) -> None:
        a = self.agent
        sim_s = self.n * self.ts
        data = {"samples": self.n, "sim_s": sim_s, "wall_s": wall_s,
                "x_real_time": sim_s / wall_s if wall_s > 0 else 0.0, **self.safety.counters(), **extra}
        a.event("run.end", f"run finished: {sim_s:g} s simulated in {wall_s:.2f} s", seq=self.n, t=sim_s, data=data)

    # -- lock-step ---------------------------------------------------------------------------
    def run_lockstep(self) -> None:
        a = self.agent
        get, dispatch, timeout = a.inbox.get, a.dispatch, a.deploy.lockstep.timeout_s
        ts, n, sub, kt, safety = self.ts, self.n, self.sub, self.k_true, self.safety
        pumps, dists, done = self.pumps, self.dists, self.join.done
        ctrl, sched = self.controller, self.scheduler
        u_applied = 0.0
        t_start = time.perf_counter()
        for k in range(n + 1):
            t = k * ts
            self.now, self.k, self.t = t, k, t
            self.levels(k, t, u_applied)
            if k == n or a.stopping:
                break
            need_pump = ctrl is not None and (ctrl in self.alive)
            # as for the pump: a scheduler whose token is gone sends nothing, so don't wait for it
            need_dist = sched is not None and (sched in self.alive)
            deadline = None
            while (need_pump and k not in pumps) or (need_dist and k not in dists):
                if a.stopping:
                    return
                if deadline is None:
                    deadline = time.monotonic() + timeout
                rem = deadline - time.monotonic()
                item = get(rem) if rem > 0 else None
                if item is None:
                    missing = [w for w, ok in (("pump", not need_pump or k in pumps),
                                               ("disturbance", not need_dist or k in dists)) if not ok]
                    a.event("lockstep.timeout", f"no {' and '.join(missing)} for sample {k} within {timeout} s: "
                            f"pump 0 V{' and no disturbance' if 'disturbance' in missing else ''} for this step",
                            severity="error", seq=k, t=t)
                    break
                dispatch(item)
                need_pump = need_pump and ctrl in self.alive
                need_dist = need_dist and sched in self.alive
            a.take_params(k, t)  # a set queued applies from this sample on (on_limits)
            u_cmd = pumps.get(k)
            if u_cmd is not None:
                self.publish_events(safety.command(u_cmd, t), k, t)
            else:
                self.publish_events(safety.reject(f"no pump command for sample {k}", t), k, t) \
                    if ctrl in self.alive else None
            q, o = dists.get(k, (0.0, 1.0))
            done(k)  # sample k's pump and disturbance are used: forgotten, and dropped if they still come
            # the plant side of the closed-loop step, as the in-process loop runs it (agents.loop.step)
            self.h1, self.h2, u, evs = plant_side(safety, t, self.m1, self.m2, self.h1, self.h2, q, o, kt, ts, sub)
            if evs:
                self.publish_events(evs, k, t)
            u_applied = u
        self.end(time.perf_counter() - t_start, {})

    # -- realtime ------------------------------------------------------------------------------
    def run_realtime(self) -> None:
        a = self.agent
        get, get_nowait, dispatch, safety = a.get, a.inbox.get_nowait, a.dispatch, self.safety
        ts, n, sub, kt, step = self.ts, self.n, self.sub, self.k_true, model.step
        lateness, latency, pub_at = [], [], {}
        u_applied = 0.0
        dist = (0.0, 1.0)
        t0 = time.perf_counter()
        nxt = t0
        for k in range(n + 1):
            t = k * ts
            self.now = time.perf_counter() - t0
            self.at(k, t, realtime=True)
            pub_at[k] = time.perf_counter()
            self.levels(k, t, u_applied)
            lateness.append(pub_at[k] - nxt)
            if k == n or a.stopping:
                break
            nxt += ts
            # Drain the inbox until the deadline, then what had already arrived by then (bounded, so
            # a flood cannot hold the clock): after a stall of this process, the commands waiting
            # in the inbox are still fresh and must reach the watchdog before it decides.
            backlog = None
            while True:
                rem = nxt - time.perf_counter()
                if rem > 0:
                    item = get(rem, poll_s=PUMP_POLL_S)
                else:
                    if backlog is None:
                        a.drain()
                        backlog = min(a.inbox.pending(), 1000)
                    if backlog <= 0:
                        break
                    backlog -= 1
                    item = get_nowait()
                if item is not None:
                    self.now = time.perf_counter() - t0
                    dispatch(item)
                    if self.latest_u is not None:
                        self.publish_events(safety.command(self.latest_u, self.now), k, t)
                        self.latest_u = None
                if a.stopping:
                    return
            self.now = time.perf_counter() - t0
            a.take_params(k, t)  # a set queued applies from this sample on (on_limits)
            for s in [s for s in self.pump_rx if s in pub_at]:
                latency.append(self.pump_rx.pop(s) - pub_at[s])
            u, evs = safety.output(self.now, self.m1, self.m2)
            if evs:
                self.publish_events(evs, k, t)
            dist = self.dists.get(k, dist)  # a late disturbance keeps the last one in force
            self.join.done(k)
            self.h1, self.h2 = step(self.h1, self.h2, u, dist[0], dist[1], kt, ts, sub)
            u_applied = u
            pub_at.pop(k - 10, None)
        ms = lambda d: {key: v * 1e3 for key, v in percentiles(d).items()}  # noqa: E731
        extra = {**{f"lateness_{q}_ms": v for q, v in ms(lateness[1:]).items()},
                 **{f"latency_{q}_ms": v for q, v in ms(latency).items()}}
        self.end(time.perf_counter() - t0, extra)


def body(agent: Agent) -> None:
    loop = PlantLoop(agent)
    h_max_cm = agent.scenario.plant_params().h_max_cm

    def below_brim(lim):  # as load_deploy: an interlock above the brim could never fire
        if not lim.overflow_cm < h_max_cm:
            raise ValueError(f"overflow_cm = {lim.overflow_cm} cm must be below h_max_cm = {h_max_cm} cm")

    agent.serve_params(agent.deploy.safety, validate=below_brim, on_set=loop.on_limits)
    loop.declare()
    cfg = agent.config
    wait_for = list(cfg.wait_for) if cfg.wait_for is not None else \
        [e.name for e in agent.loaded.rig_agents(agent.rig) if e.name != agent.name]
    wait_for += [w for w in agent.args.wait_for if w not in wait_for]
    if cfg.wait_for is None:  # a recorder on another rig records this one too: sample 0 waits for it
        for rig, name in agent.loaded.recorders_elsewhere(agent.rig):
            agent.watch(name, rig)
            wait_for += [name] if name not in wait_for else []
    for name in set(wait_for) | loop.presence.names:  # every agent of the rig: agent.lost / agent.up
        agent.watch(name)
    agent.ready()
    loop.wait_start(wait_for)
    if agent.stopping:
        return
    loop.presence.start()
    if agent.deploy.mode == "lockstep":
        loop.run_lockstep()
    else:
        loop.run_realtime()
    loop.at(loop.n, loop.n * loop.ts, realtime=True)
    while not agent.stopping:  # the run is over: stay up (token, params, liveliness events) until stopped
        agent.dispatch(agent.inbox.get(0.5))  # (not agent.get: a realtime pump ring stays undrained)


AGENT = AgentKind("plant", PlantAgentConfig, body, clock=True, critical=True)
