"""The plant side of a rig: ONE shell, two backends (the clock of its rig, whichever plant it fronts).

The shell (:class:`PlantSide`) is everything a plant side does on the bus: it publishes ``levels``,
passes every ``pump`` command through the safety kernel (:mod:`agents.kernels.plant.safety`: clamp,
NaN, seq window, watchdog, controller token, overflow interlock), keeps the ``disturbance`` of each
sample, follows every agent of its rig (``agent.lost`` / ``agent.up``,
:mod:`agents.kernels.plant.presence`), waits before sample 0 for the launcher, the rig's agents and
the recorders of other rigs, publishes the safety events with the counters, serves the run-time
parameters (the deploy file's ``[safety]`` limits plus the backend's own) and ends the run with
``run.end``. A backend (:class:`Backend`) is what differs — how a sample is read and a command
applied, as ophyd-async's soft and real signal backends differ under one device:

- the simulated tanks (:class:`agents.shells.plant.SimTanks`, kind ``plant``): the scenario's true
  plant integrated between samples, read through its sensors; the shell's clock paces it;
- the serial board (:class:`agents.hardware.bridge.SerialBoard`, kind ``rig``): the protocol, the
  link and the calibration; the board is the clock (``paced``): it delivers its samples itself.

The deploy file's kind chooses the backend; the shell never asks which one it has.

Clocks (chosen once, in :meth:`PlantSide.__init__`: by ``paced`` and the deploy file's mode):

``lockstep`` (a self-paced backend, simulation only; the step order of :mod:`agents.loop.simulate`,
so the trace is the in-process one, bit for bit)::

    start   every agent declares its subscribers, then its liveliness token. The plant side waits
            for the tokens of ``wait_for`` (default: every other agent of its rig, the recorders of
            the other rigs, plus the launcher's) — whoever shows a token is ready to receive.
    step k  plant side publishes Levels(seq=k, t=k·Ts, read(k), u_cmd_last)
            scheduler  on levels k: keeps reference/disturbance published up to k + W (ahead)
            controller on levels k: reference k is already buffered → publishes Pump(seq=k)
            plant side waits for pump k (and disturbance k, already buffered), applies safety
                       (clamp; a no-op for a law that clamps), apply(u): the backend holds it over Ts
    end     after levels N (t = N·Ts) the plant side publishes the event ``run.end`` and idles
            until it is stopped.

Exactly one round trip (levels k → controller → pump k) is on a step's critical path. A pump k that
does not come within ``lockstep.timeout_s`` (or a disturbance k) is handled as the safety rules
say: pump 0 (and nominal disturbance) for that step plus a ``lockstep.timeout`` event; the run never
hangs. Once the controller's token has gone, the plant side no longer waits for its commands (the
pump is held at 0 by the watchdog); once the scheduler's token has gone, it no longer waits for
disturbances (nominal ones are used).

``realtime``, self-paced: a deadline loop, ``next += Ts``, on the wall clock. Between deadlines the
shell drains its inbox (pump commands, disturbances, liveliness); at each deadline it applies the
latest accepted command (watchdog: none fresh for ``safety.watchdog_periods`` periods → 0 V), the
backend holds it over Ts and the next sample is published. It measures its lateness (deadline →
publish) and the sample → pump-command latency, reported in ``run.end`` (p50/p99, ms).

``paced`` (the board is the clock, whatever the mode): each sample the backend reads by itself goes
to :meth:`PlantSide.sample` (published, then the safety's decision on it applied at once); each
command is applied when it comes (clamp → output → the backend writes it).

Commands: :meth:`PlantSide.on_pump` is the one place a pump message — decoded by the runtime
(``agent.on(Stream.PUMP)``, declared in :meth:`PlantSide.declare`; one that does not decode goes to
:meth:`PlantSide.on_bad_pump`) — is validated (safety rule 5: its seq must answer a recent sample;
then the kernel's clamp / NaN rules) and handed to the clock, which applies it. Pump messages that
do not decode (garbage, NaN, ±inf, out of ±100 V) are rejected and counted; those whose seq answers
no recent sample are ignored and counted (``stale_seq``, one ``safety.stale_seq`` event per second at
most). After the run's end no command is applied: the pump stays at 0 V.
"""

from __future__ import annotations

import time
from typing import Any

import msgspec

from agents.core.limits import SafetyLimits
from agents.core.numeric import percentiles
from agents.core.pairing import SeqJoin
from agents.kernels.plant.presence import Presence
from agents.kernels.plant.safety import Safety, SafetyEvent, rules_of
from agents.bus.agent import Agent
from agents.bus.lifecycle import LAUNCHER
from twotank_msgs.codec import BadMessage, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Disturbance, Levels, Pump

# Realtime pump commands wait in a Zenoh ring of PUMP_RING samples (beyond it a flood's oldest are
# dropped in Zenoh's threads, not by Python callbacks contending for the GIL) that the deadline loop
# polls every PUMP_POLL_S: arrival times, hence the watchdog's ages and the latency figures, are exact
# to that. The router of a realtime run cuts a flood per client long before (tests/test_flood.py).
# The paced clock (a board) blocks on its inbox instead: a command wakes it at once.
PUMP_RING, PUMP_POLL_S = 100_000, 0.002
NOMINAL = (0.0, 1.0)  #: (q_in cm³/s, outlet1_scale): no disturbance
JOIN_LIMIT = 100_000  #: pumps and disturbances kept per stream at most (a flood of future seqs cannot grow memory)

#: One sample as a backend reads it: (h1 cm, h2 cm, u_applied V over the last period, overflow).
Reading = tuple[float, float, float, bool]


class Backend:
    """How a sample is read and a command applied: all that the two plant sides do differently.

    ``paced``: False — the shell's clock asks for each sample (:meth:`read`) and calls
    :meth:`disturb` then :meth:`apply` once per period (the simulated tanks); True — the backend
    delivers its samples itself, calling ``side.sample(k, reading, now)`` from the inbox items it
    handles, and :meth:`apply` is called whenever the safety decides (the serial board).
    ``disturbances``: it applies disturbances (the shell subscribes ``disturbance`` for it).
    ``params``: its own run-time parameters (a msgspec Struct, None: none), served beside the safety
    limits under the same names (:func:`params_type`). ``ran``: how the run's time is spent, for
    the ``run.end`` message ("simulated", "on the rig")."""

    paced = False
    disturbances = False
    params: msgspec.Struct | None = None
    ran = "run"

    def bind(self, side: PlantSide) -> None:
        """The shell this backend serves (before anything else is called)."""
        self.side = side

    def read(self, k: int) -> Reading:
        """Sample ``k``'s levels (self-paced backends)."""
        raise NotImplementedError

    def apply(self, u_v: float, seq: int | None) -> None:
        """The pump's voltage from now on (V), decided by the safety; ``seq``: the command it carries
        out (None: the safety's decision at a sample, no new command)."""
        raise NotImplementedError

    def disturb(self, k: int, d: tuple[float, float] | None) -> None:
        """Sample ``k``'s disturbance (q_in cm³/s, outlet1_scale), None if none came for it."""

    def set_params(self, own: msgspec.Struct) -> None:
        """Its own parameters changed (a parameter set, checked)."""

    def start(self) -> None:
        """The wait is over: sample 0 may come (open the link)."""

    def idle(self, now: float) -> None:
        """Paced: after each inbox item and each 50 ms without one (periodic work)."""

    def safe(self) -> None:
        """The run is over (or the agent stops): everything in its safe state."""

    def figures(self) -> dict[str, Any]:
        """Its own figures for the ``run.end`` event."""
        return {}

    def close(self) -> None:
        """The agent stops."""


def params_type(own: msgspec.Struct | None) -> type:
    """The run-time parameters of a plant side: the ``[safety]`` limits (:class:`SafetyLimits`, its
    checks included) plus the fields of the backend's own Struct ``own`` (ValueError on a clash)."""
    if own is None:
        return SafetyLimits
    fields = msgspec.structs.fields(own)
    clash = sorted({f.name for f in fields} & set(SafetyLimits.__struct_fields__))
    if clash:
        raise ValueError(f"backend parameters {clash} clash with the safety limits")
    return msgspec.defstruct(f"{type(own).__name__}Params", [(f.name, f.type, getattr(own, f.name)) for f in fields],
                             bases=(SafetyLimits,), frozen=True, forbid_unknown_fields=True)


class PlantSide:
    """The shell: safety, watchdog, presence, the waits, events with counters, parameters, the clock;
    ``backend`` reads the samples and applies the commands."""

    def __init__(self, agent: Agent, backend: Backend):
        self.agent, self.backend = agent, backend
        scen = agent.scenario
        self.ts, self.n = float(scen.ts_s), scen.n_samples
        self.h_max_cm = scen.plant_params().h_max_cm
        self.safety = Safety(rules_of(agent.deploy.safety, self.ts))
        ctrl = agent.loaded.find_kind(agent.rig, "controller")
        self.controller = ctrl.name if ctrl else None
        sched = agent.loaded.find_kind(agent.rig, "scheduler")
        self.scheduler = sched.name if sched else None
        self.presence = Presence(e.name for e in agent.loaded.rig_agents(agent.rig) if e.name != agent.name)
        # pump and disturbance of each sample by seq, from the current sample on (the floor)
        self.join = SeqJoin(("pump", "disturbance"), limit=JOIN_LIMIT)
        self.pumps: dict[int, float] = self.join.buffers["pump"]
        self.dists: dict[int, tuple[float, float]] = self.join.buffers["disturbance"]
        self.pump_rx: dict[int, float] = {}  # seq -> wall time of arrival (latency figures)
        self.alive: set[str] = set()
        self.lv_pub = agent.publisher(Stream.LEVELS, express=True)
        self.now = 0.0  # the safety kernel's clock: t_k in lock-step, wall time in realtime
        self.k, self.t = 0, 0.0  # the sample the handlers act for
        self.m1 = self.m2 = 0.0  # the readings of sample k (cm): what the interlock sees
        self.ended = False  # run.end is out: no command is applied any more
        # the clock, chosen once: what runs the samples, what an accepted command does, whether the
        # safety's decisions go to the backend at once, how pump messages wait for the loop
        if backend.paced:
            self.run, self.accept, self.at_once, self.ring = self.run_paced, self.accept_now, True, None
        elif agent.deploy.mode == "lockstep":
            self.run, self.accept, self.at_once, self.ring = self.run_lockstep, self.accept_for_sample, False, None
        else:
            self.run, self.accept, self.at_once, self.ring = self.run_deadline, self.accept_latest, False, PUMP_RING
        backend.bind(self)

    # -- events ---------------------------------------------------------------------------------
    def event(self, kind: str, message: str, severity: str = "info", data: dict | None = None) -> None:
        """An event stamped with the current sample."""
        self.agent.event(kind, message, severity=severity, seq=self.k, t=self.t, data=data)

    def publish_events(self, events: list[SafetyEvent]) -> None:
        """The safety kernel's events, each with the counters, stamped with the current sample."""
        for ev in events:
            self.agent.event(ev.kind, ev.message, severity=ev.severity, seq=self.k, t=self.t,
                             data={**ev.data, **self.safety.counters()})

    # -- the handlers ---------------------------------------------------------------------------
    def declare(self) -> None:
        """On pump, on disturbance (if the backend applies them; by seq, for the current sample on),
        on every watched agent's liveliness."""
        a = self.agent
        # lock-step: every step waits for its command: a callback, no polling; realtime deadlines: a
        # flood on pump must not hold the clock (bench/soak.py --flood-s): a ring the loop polls
        a.on(Stream.PUMP, self.on_pump, on_bad=self.on_bad_pump, ring=self.ring)
        if self.backend.disturbances:
            a.on(Stream.DISTURBANCE, self.on_disturbance, on_bad=self.on_bad_disturbance)
        a.on_alive(None, self.on_alive)

    def on_pump(self, p: Pump) -> None:
        """THE command path: a decoded pump command, validated against the sample it answers (a seq
        answering no recent sample is ignored: safety rule 5), then accepted by the clock (which
        clamps or rejects it through the safety kernel and applies it)."""
        if self.ended:  # a late answer to the last levels must not restart the pump after the run
            return
        ok, evs = self.safety.check_seq(p.seq, self.k, self.now)
        if evs:
            self.publish_events(evs)
        if ok:
            self.accept(p)

    def accept_for_sample(self, p: Pump) -> None:
        """Lock-step: kept for its sample (the step applies it)."""
        self.join.add("pump", p.seq, p.u)  # below the current sample: dropped

    def accept_latest(self, p: Pump) -> None:
        """Realtime deadlines: to the safety kernel at once; the deadline applies what is in force."""
        self.publish_events(self.safety.command(p.u, self.now))
        self.pump_rx.setdefault(p.seq, time.perf_counter())

    def accept_now(self, p: Pump) -> None:
        """Paced: to the safety kernel, and what it decides to the backend, at once."""
        self.publish_events(self.safety.command(p.u, self.now))
        u, evs = self.safety.output(self.now, self.m1, self.m2)
        if evs:
            self.publish_events(evs)
        self.backend.apply(u, p.seq)

    def decided(self) -> None:
        """After a safety input that was no command (a rejection, the controller's token): paced,
        its decision to the backend at once; otherwise the next sample applies it."""
        if self.at_once:
            u, evs = self.safety.output(self.now, self.m1, self.m2)
            if evs:
                self.publish_events(evs)
            self.backend.apply(u, None)

    def on_bad_pump(self, e: BadMessage) -> None:
        self.publish_events(self.safety.reject(e.reason[:200], self.now))
        self.decided()

    def on_disturbance(self, d: Disturbance) -> None:
        self.join.add("disturbance", d.seq, (d.q_in, d.outlet1_scale))

    def on_bad_disturbance(self, e: BadMessage) -> None:
        self.event(f"{self.agent.kind}.bad_message", str(e), severity="warning")

    def on_alive(self, name: str, up: bool) -> None:
        (self.alive.add if up else self.alive.discard)(name)
        ev = self.presence.change(name, up)
        if ev is not None:
            self.event(ev.kind, ev.message, severity=ev.severity, data=ev.data)
        if name == self.controller and not self.ended:  # after run.end its going is the run's end, no trip
            self.publish_events(self.safety.controller_alive(up, self.now))
            self.decided()

    def on_params(self, new) -> None:
        """On a parameter set (checked): the safety rules from its limits, the backend's own part."""
        self.safety.rules = rules_of(new, self.ts)
        own = self.backend.params
        if own is not None:
            self.backend.params = msgspec.structs.replace(own, **{f: getattr(new, f) for f in own.__struct_fields__})
            self.backend.set_params(self.backend.params)

    # -- samples --------------------------------------------------------------------------------
    def publish(self, k: int, t: float, r: Reading) -> None:
        """Publish sample ``k`` at ``t`` (s): the backend's reading (the readings kept in m1, m2)."""
        self.m1, self.m2, u, overflow = r
        self.lv_pub.put(encode(Levels(t=t, seq=k, h1=self.m1, h2=self.m2, u_applied=u, overflow=overflow,
                                      u_cmd_last=self.safety.u_last)))

    def sample(self, k: int, r: Reading, now: float) -> None:
        """Paced: sample ``k`` the backend read at ``now`` (s, monotonic): published, the safety's
        decision on it applied, sample k's disturbance handed over; after sample N, ``run.end``."""
        self.now, self.k, self.t = now, k, k * self.ts
        self.publish(k, self.t, r)
        u, evs = self.safety.output(now, r[0], r[1])
        if evs:
            self.publish_events(evs)
        self.backend.apply(u, None)
        self.backend.disturb(k, self.dists.get(k))
        self.join.done(k)
        if k >= self.n:
            self.end(time.perf_counter() - self.t_start, {})

    def end(self, wall_s: float, extra: dict) -> None:
        """The ``run.end`` event: samples, times, the safety counters, the clock's and the backend's
        figures. From here on no command is applied."""
        self.ended = True
        self.backend.safe()
        sim_s = self.n * self.ts
        data = {"samples": self.n, "sim_s": sim_s, "wall_s": wall_s,
                "x_real_time": sim_s / wall_s if wall_s > 0 else 0.0, **self.safety.counters(), **extra,
                **self.backend.figures()}
        self.agent.event("run.end", f"run finished at sample {self.k}: {sim_s:g} s {self.backend.ran} in "
                         f"{wall_s:.2f} s", seq=self.k, t=self.k * self.ts, data=data)

    # -- start ----------------------------------------------------------------------------------
    def watch_rig(self) -> list[str]:
        """Watch every agent of the rig (and the recorders of other rigs); the agents to wait for."""
        a, cfg = self.agent, self.agent.config
        wait_for = list(cfg.wait_for) if cfg.wait_for is not None else \
            [e.name for e in a.loaded.rig_agents(a.rig) if e.name != a.name]
        wait_for += [w for w in a.args.wait_for if w not in wait_for]
        if cfg.wait_for is None:  # a recorder on another rig records this one too: sample 0 waits for it
            for rig, name in a.loaded.recorders_elsewhere(a.rig):
                a.watch(name, rig)
                wait_for += [name] if name not in wait_for else []
        for name in set(wait_for) | self.presence.names:  # every agent of the rig: agent.lost / agent.up
            a.watch(name)
        return wait_for

    def wait_start(self, wait_for: list[str]) -> None:
        """Block until every agent of ``wait_for`` shows its liveliness token (or time out)."""
        a = self.agent
        deadline = time.monotonic() + a.deploy.lockstep.start_timeout_s
        a.log.info("waiting for %s", ", ".join(sorted(wait_for)) or "nobody")
        while not a.stopping and not set(wait_for) <= self.alive:
            a.dispatch(a.inbox.get(max(0.01, min(0.5, deadline - time.monotonic()))))
            if not a.held and LAUNCHER in wait_for and LAUNCHER not in self.alive:  # a lab's next run:
                deadline = time.monotonic() + a.deploy.lockstep.start_timeout_s  # its launcher, whenever it comes
            if time.monotonic() > deadline:
                missing = sorted(set(wait_for) - self.alive)
                raise TimeoutError(f"agents {missing} of rig {a.rig} not up after "
                                   f"{a.deploy.lockstep.start_timeout_s} s")
        a.log.info("all of %s up: starting", sorted(wait_for))

    def below_brim(self, limits) -> None:
        """As load_deploy checks it: an interlock above the brim could never fire."""
        if not limits.overflow_cm < self.h_max_cm:
            raise ValueError(f"overflow_cm = {limits.overflow_cm} cm must be below h_max_cm = {self.h_max_cm} cm")

    def serve(self) -> None:
        """The agent's body: parameters, handlers, tokens, the wait, the clock, then idle (token,
        params, liveliness events) until stopped."""
        a, backend = self.agent, self.backend
        limits, own = a.deploy.safety, backend.params
        value = params_type(own)(**msgspec.structs.asdict(limits),
                                 **(msgspec.structs.asdict(own) if own is not None else {}))
        a.serve_params(value, validate=self.below_brim, on_set=self.on_params)
        self.declare()
        wait_for = self.watch_rig()
        a.ready()
        try:
            self.wait_start(wait_for)
            if a.stopping:
                return
            self.presence.start()
            backend.start()
            self.t_start = time.perf_counter()
            extra = self.run()
            if extra is not None and not self.ended:
                self.end(time.perf_counter() - self.t_start, extra)
            self.k, self.t = self.n, self.n * self.ts
            while not a.stopping:  # (not agent.get: a realtime pump ring stays undrained)
                a.dispatch(a.inbox.get(0.5))
        finally:
            backend.safe()
            a.log.info("pump 0 V and every output safe%s", f" ({a.ended})" if a.ended else "")
            backend.close()

    # -- the clocks -----------------------------------------------------------------------------
    def run_lockstep(self) -> dict | None:
        """Lock-step (see the module docstring); the run.end figures, None if stopped."""
        a, backend = self.agent, self.backend
        get, dispatch, timeout = a.inbox.get, a.dispatch, a.deploy.lockstep.timeout_s
        ts, n, safety, read, apply, disturb = self.ts, self.n, self.safety, backend.read, backend.apply, backend.disturb
        pumps, dists, done, alive, publish = self.pumps, self.dists, self.join.done, self.alive, self.publish
        ctrl, sched = self.controller, self.scheduler
        for k in range(n + 1):
            t = k * ts
            self.now, self.k, self.t = t, k, t
            publish(k, t, read(k))
            if k == n or a.stopping:
                break
            need_pump = ctrl is not None and (ctrl in alive)
            # as for the pump: a scheduler whose token is gone sends nothing, so don't wait for it
            need_dist = sched is not None and (sched in alive)
            deadline = None
            while (need_pump and k not in pumps) or (need_dist and k not in dists):
                if a.stopping:
                    return None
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
                need_pump = need_pump and ctrl in alive
                need_dist = need_dist and sched in alive
            a.take_params(k, t)  # a set queued applies from this sample on (on_params)
            u_cmd = pumps.get(k)
            if u_cmd is not None:
                self.publish_events(safety.command(u_cmd, t))
            elif ctrl in alive:
                self.publish_events(safety.reject(f"no pump command for sample {k}", t))
            disturb(k, dists.get(k, NOMINAL))
            done(k)  # sample k's pump and disturbance are used: forgotten, and dropped if they still come
            # the plant side of the closed-loop step as the in-process loop runs it (agents.loop.step):
            # the safety's output on the readings of sample k, then the backend holds it over Ts
            u, evs = safety.output(t, self.m1, self.m2)
            if evs:
                self.publish_events(evs)
            apply(u, k)
        return {}

    def run_deadline(self) -> dict | None:
        """Realtime, self-paced: the deadline loop; the run.end figures (lateness, latency), None if
        stopped."""
        a, backend = self.agent, self.backend
        get, get_nowait, dispatch, safety = a.get, a.inbox.get_nowait, a.dispatch, self.safety
        ts, n, read, apply, disturb = self.ts, self.n, backend.read, backend.apply, backend.disturb
        lateness, latency, pub_at = [], [], {}
        t0 = time.perf_counter()
        nxt = t0
        for k in range(n + 1):
            t = k * ts
            self.now, self.k, self.t = time.perf_counter() - t0, k, t
            pub_at[k] = time.perf_counter()
            self.publish(k, t, read(k))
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
                if a.stopping:
                    return None
            self.now = time.perf_counter() - t0
            a.take_params(k, t)  # a set queued applies from this sample on (on_params)
            for s in [s for s in self.pump_rx if s in pub_at]:
                latency.append(self.pump_rx.pop(s) - pub_at[s])
            u, evs = safety.output(self.now, self.m1, self.m2)
            if evs:
                self.publish_events(evs)
            disturb(k, self.dists.get(k))  # None: a late disturbance; the backend keeps the one in force
            self.join.done(k)
            apply(u, None)
            pub_at.pop(k - 10, None)
        ms = lambda d: {key: v * 1e3 for key, v in percentiles(d).items()}  # noqa: E731
        return {**{f"lateness_{q}_ms": v for q, v in ms(lateness[1:]).items()},
                **{f"latency_{q}_ms": v for q, v in ms(latency).items()}}

    def run_paced(self) -> None:
        """Paced: the backend's samples and the commands as they come, until stopped (the backend
        calls :meth:`sample`; the run ends at sample N, the board keeps sampling, the pump at 0)."""
        a, backend = self.agent, self.backend
        get, dispatch = a.inbox.get, a.dispatch
        while not a.stopping:
            item = get(0.05)
            self.now = time.monotonic()
            dispatch(item)
            a.take_params(self.k, self.t)
            backend.idle(self.now)
