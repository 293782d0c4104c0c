"""The launcher's supervisor: starts the router and the agents, waits for every liveliness token,
watches the run to its end (every plant's last sample, every metrics agent's final figures), and
ends it early, by raising :class:`RunEnded` with the exit code and the ``status`` summary.json
gives, on Ctrl-C / SIGTERM ("interrupted"), an agent lost ("aborted: controller lost at t = 12.3 s"),
an agent that never comes up, a stall ("aborted: stalled at t = …"), or a controller's law that
raised (the event ``controller.law_error``: "law_error", once the plant side has had
``grace_s`` to stop the pump and say so).

An agent whose deploy table says ``restart = "on-failure"`` is restarted after a death with a
non-zero exit code (kill -9 included), up to MAX_RESTARTS times with a doubling backoff from
RESTART_BACKOFF_S, logged and published as the event ``agent.restarted`` (source ``launcher``,
data: agent, restarts, exit_code), and the run goes on. Across hosts (``--host``) a lost token of
an agent this launcher did not start is a cable or a router as often as a dead agent: the plant
side's safety acts on it, and the run ends only if the clock stalls.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from agents.apps.launcher.collector import FINAL_METRICS_WAIT_S, Collector
from agents.apps.launcher.guard import Guard
from agents.apps.launcher.procs import STOP_AGENT, STOP_RECORDER, STOP_ROUTER, Proc, stop_all, wait_listening
from agents.apps.launcher.progress import Progress
from agents.apps.launcher.topology import LAUNCHER, Key, Topology, agent_argv, child_env, host_of
from agents.bus.deploy import AgentEntry, Loaded
from twotank_msgs import keys
from twotank_msgs.codec import encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Event

MAX_RESTARTS = 3  #: restarts per agent with restart = "on-failure"
RESTART_BACKOFF_S = 0.5  #: wait before the first restart, doubled at each next one
#: A token's loss is judged this long after it (s): a router that dies takes every token with it, and
#: the session may hand over the first of their DELETEs before it has dropped the router's link.
LINK_SETTLE_S = 0.3
POLL_S = 0.05  #: the watch loop's period (drain the trace, check tokens and processes), s
#: A realtime run whose clock has not moved for this long (and this many sample periods) while its
#: agents still hold their tokens is stalled (a frozen plant or rig bridge): the run is aborted,
#: its outputs written (the deploy file's ``stall_s`` overrides it).
STALL_REALTIME_S, STALL_REALTIME_SAMPLES = 10.0, 20
#: The status of a run ended by a law that raised (the controller's ``controller.law_error``).
LAW_ERROR = "law_error"


class RunEnded(Exception):
    """The run ended before its last sample: ``rc`` the exit code, ``status`` what summary.json says."""

    def __init__(self, rc: int, status: str):
        super().__init__(status)
        self.rc, self.status = rc, status


def say(msg: str) -> None:
    print(msg, file=sys.stderr)


class Supervisor:
    """The processes of one run (``procs``: router and agents; ``agent_procs`` by (rig, name)) and
    the rules that end it. ``session``: the launcher's, set once open (for ``agent.restarted``)."""

    def __init__(self, loaded: Loaded, topo: Topology, overrides: list[str], out: Path, col: Collector,
                 stop: threading.Event, host: str | None = None, manifest: Path | None = None):
        self.loaded, self.topo, self.overrides, self.out, self.manifest = loaded, topo, overrides, out, manifest
        self.col, self.stop_requested, self.host = col, stop, host
        self.env = child_env()
        self.procs: list[Proc] = []
        self.agent_procs: dict[Key, Proc] = {}
        self.entries: dict[Key, AgentEntry] = {(a.rig, a.name): a for a in loaded.agents}
        self.restarts: dict[Key, int] = {}
        self.pending: dict[Key, tuple[float, int]] = {}  # agent -> (restart at, exit code)
        self.session: zenoh.Session | None = None
        self.pubs: dict[str, Any] = {}
        self.rigs = [r.name for r in loaded.deploy.rigs]
        self.n_of = {r: loaded.scenarios[r].n_samples for r in self.rigs}
        self.ts_of = {r: loaded.scenarios[r].ts_s for r in self.rigs}
        self._n_changes = 0
        self.lost_since: dict[Key, float] = {}  #: tokens lost, since when (monotonic)
        self.router_away: float | None = None  #: since when the router is gone (an outage), or None
        self.with_router: set[Key] = set()  #: tokens that went with the router (an outage)
        self.router: Proc | None = None
        self.guard: Guard | None = None  #: the last one out, if the launcher dies (:mod:`.guard`)
        # After a death, the plants get a few periods to act on it (pump 0, events) before the stop.
        self.grace_s = max(1.0, 5 * max(self.ts_of.values()))

    # -- starting ----------------------------------------------------------------------------

    def _interrupted(self, msg: str) -> None:
        if self.stop_requested.is_set():
            say(msg)
            raise RunEnded(130, "interrupted")

    def spawn_router(self) -> None:
        """Start the router of the topology, if it has one (:meth:`wait_router` waits for it)."""
        if self.topo.router_argv is not None:
            self.router = Proc("router", self.topo.router_argv, self.out / "logs" / "router.log", self.env,
                               stop_phase=STOP_ROUTER)
            self.procs.append(self.router)
            if self.guard is not None:
                self.guard.note(self.router.pid, "router")

    def wait_router(self) -> None:
        """Wait until the router started by :meth:`spawn_router` listens."""
        router = self.router
        if router is None:
            return
        timeout = self.loaded.deploy.lockstep.start_timeout_s
        if wait_listening(router, timeout, self.stop_requested):
            return
        self._interrupted("twotank run: interrupted while starting")
        code = router.poll()
        say(f"twotank run: the router {'exited with code %s' % code if code is not None else 'did not listen'}"
            f" {'before listening' if code is not None else f'after {timeout} s'}; "
            f"its log ({router.log_path}):\n{router.tail()}")
        raise RunEnded(1, "aborted: the router did not start")

    def spawn(self, a: AgentEntry) -> Proc:
        """Start agent ``a`` (its log: logs/<rig>.<name>.log, .<n>.log after its n-th restart)."""
        key = (a.rig, a.name)
        n = self.restarts.get(key, 0)
        log = self.out / "logs" / (f"{a.rig}.{a.name}.log" if n == 0 else f"{a.rig}.{a.name}.{n}.log")
        p = Proc(f"agent {a.rig}/{a.name} ({a.kind})", agent_argv(self.loaded, a, self.topo, self.overrides, self.out, self.manifest),
                 log, self.env, stop_phase=STOP_RECORDER if a.spec.stops_last else STOP_AGENT)
        self.procs.append(p)
        self.agent_procs[key] = p
        if self.guard is not None:
            self.guard.note(p.pid, f"{a.rig}.{a.name}")
        return p

    def dead(self) -> Proc | None:
        return next((p for p in self.procs if p.poll() is not None), None)

    def wait_up(self) -> None:
        """Wait until every agent's token (local and remote) is up."""
        want = set(self.entries)
        timeout = self.loaded.deploy.lockstep.start_timeout_s
        deadline = time.monotonic() + timeout
        while not want <= self.col.alive:
            self._interrupted("twotank run: interrupted while starting")
            d = self.dead()
            if d is not None:
                say(f"twotank run: {d.label} exited with code {d.poll()} before coming up; its log "
                    f"({d.log_path}):\n{d.tail()}")
                raise RunEnded(1, f"aborted: {d.label} exited with code {d.poll()} before coming up")
            if time.monotonic() > deadline:
                missing = ", ".join(f"{r}/{n}" for r, n in sorted(want - self.col.alive))
                say(f"twotank run: agent(s) {missing} not up after {timeout} s (no liveliness token); "
                    f"logs in {self.out / 'logs'}")
                raise RunEnded(1, f"aborted: {missing} not up after {timeout} s")
            time.sleep(0.01)

    # -- the run -----------------------------------------------------------------------------

    def watch(self, progress: bool) -> None:
        """Run to the end (returns), or raise :class:`RunEnded`; a progress bar if ``progress``."""
        end = EndWatch(self, Progress(max(self.n_of[r] * self.ts_of[r] for r in self.rigs)) if progress else None)
        while True:
            self._interrupted("\ntwotank run: interrupted")
            self._check_router()
            self._check_tokens()
            now = time.monotonic()
            self._schedule_restarts(now)
            self._restart_due(now)
            self._check_dead()
            self.col.drain()
            self._check_law_error()
            if end.done():
                return
            time.sleep(POLL_S)

    def lost_at(self, rig: str | None, name: str) -> str:
        """The status of a run ended by the loss of agent ``name`` of ``rig`` (None: the router,
        at the furthest rig's progress), at the rig's progress."""
        try:
            self.col.drain()  # the rig's progress as of now
        except Exception:  # noqa: BLE001 (a status must come out of any state of the session)
            pass
        rigs = [rig] if rig is not None else self.rigs
        t = max(max(self.col.progress.get(r, 0), 0) * self.ts_of[r] for r in rigs)
        who = name if rig is None or len(self.rigs) == 1 else f"{rig}/{name}"
        return f"aborted: {who} lost at t = {t:.1f} s"

    def _check_router(self) -> None:
        """The router this launcher started died: the run ends, naming it (its clients' tokens all
        went with it: none of them is to blame)."""
        r = self.router
        if r is None or r.poll() is None:
            return
        say(f"\ntwotank run: the router died (exit code {r.poll()}); every agent lost its link with it; "
            f"stopping everything. Log ({r.log_path}):\n{r.tail()}")
        status = self.lost_at(None, "router")
        time.sleep(self.grace_s)
        raise RunEnded(1, status)

    def _router_gone(self) -> bool:
        """Whether the launcher's session has lost its router (then every token went with it):
        this launcher's own router dead ends the run (:meth:`_check_router`); another router's
        outage is waited for (the stall rule ends the run if it does not come back)."""
        if self.router_away is not None:
            return True
        if self.col.linked():
            return False
        deadline = time.monotonic() + 1.0
        while self.router is not None and self.router.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)  # its exit status lands a moment after its sockets close
        self._check_router()
        return not self.col.linked()

    def _check_tokens(self) -> None:
        """Losses and returns of tokens: an agent of this host that went away ends the run (unless
        it is restarted); one of another host is reported, its loss and its return; a router
        outage is reported as such, once, with its end."""
        changes, self._n_changes = self.col.changes_since(self._n_changes)
        if self.router_away is not None and self.col.linked():
            say(f"twotank run: the router is back after {time.monotonic() - self.router_away:.1f} s")
            self.router_away = None
        for key, up, when in changes:
            if up:
                self._returned(key)
                continue
            time.sleep(max(0.0, when + LINK_SETTLE_S - time.monotonic()))
            if self._router_gone():
                self.with_router.add(key)  # its return is the router's: said once, above
                if self.router_away is None:
                    self.router_away = time.monotonic()
                    say(f"\ntwotank run: the router ({', '.join(self.topo.own_connect)}) went away (every "
                        f"liveliness token with it); the run goes on while it comes back (the plant side's "
                        f"safety acts meanwhile)")
                continue
            self.lost_since[key] = when
            p = self.agent_procs.get(key)
            if self.host is not None and key in self.entries and (p is None or p.poll() is None):
                say(f"\ntwotank run: agent {key[0]}/{key[1]} (host {host_of(self.entries[key])!r}) went away "
                    f"(liveliness token lost); the run goes on")
                continue
            if p is not None and self.entries[key].restart == "never":
                time.sleep(0.2)  # let the exit code land
                code = p.poll()
                say(f"\ntwotank run: agent {key[0]}/{key[1]} went away (liveliness token lost"
                    f"{'' if code is None else f', exit code {code}'}); stopping everything. "
                    f"Log ({p.log_path}):\n{p.tail()}")
                status = self.lost_at(*key)
                time.sleep(self.grace_s)
                raise RunEnded(1, status)

    def _returned(self, key: Key) -> None:
        """A token lost before is back: said for an agent of another host (one that went with the
        router comes back with it: the router's return is said once)."""
        since = self.lost_since.pop(key, None)
        if key in self.with_router:
            self.with_router.discard(key)
            return
        if key not in self.entries or self.host is None:
            return
        after = f" after {time.monotonic() - since:.1f} s" if since is not None else ""
        say(f"twotank run: agent {key[0]}/{key[1]} (host {host_of(self.entries[key])!r}) is back{after} "
            f"(liveliness token up)")

    def _check_law_error(self) -> None:
        """A controller's law raised: its commands stopped, the plant side's watchdog stops the
        pump; after ``grace_s`` (the stop and its events recorded) the run ends with ``law_error``."""
        if not self.col.law_errors:
            return
        rig, ev = self.col.law_errors[0]
        say(f"\ntwotank run: rig {rig}: {ev.source}: {ev.message}; stopping everything (status {LAW_ERROR})")
        time.sleep(self.grace_s)
        raise RunEnded(1, LAW_ERROR)

    def _schedule_restarts(self, now: float) -> None:
        """restart = "on-failure": a failed agent is taken out and comes back after its backoff."""
        for key, p in list(self.agent_procs.items()):
            code = p.poll()
            if code is None or code == 0 or self.entries[key].restart != "on-failure" or key in self.pending:
                continue
            n = self.restarts.get(key, 0)
            if n >= MAX_RESTARTS:
                say(f"\ntwotank run: {p.label} failed again (exit code {code}) after {n} restarts: giving up")
                continue  # _check_dead ends the run
            self.procs.remove(p)
            p.close_log()
            self.pending[key] = (now + RESTART_BACKOFF_S * 2 ** n, code)
            say(f"\ntwotank run: {p.label} died (exit code {code}); restarting it in "
                f"{RESTART_BACKOFF_S * 2 ** n:g} s (restart {n + 1} of {MAX_RESTARTS})")

    def _restart_due(self, now: float) -> None:
        for key, (at, code) in list(self.pending.items()):
            if now < at:
                continue
            del self.pending[key]
            self.restarts[key] = self.restarts.get(key, 0) + 1
            p = self.spawn(self.entries[key])
            msg = (f"agent {key[0]}/{key[1]} restarted (restart {self.restarts[key]} of {MAX_RESTARTS}, "
                   f"it exited with code {code}); log {p.log_path.name}")
            say(f"twotank run: {msg}")
            self._publish_restart(key, code, msg)

    def _publish_restart(self, key: Key, code: int, msg: str) -> None:
        rig = key[0]
        k = max(self.col.progress.get(rig, 0), 0)
        ev = Event(t=k * self.ts_of[rig], seq=k, source=LAUNCHER, kind="agent.restarted", severity="warning",
                   message=msg, data={"agent": key[1], "restarts": self.restarts[key], "exit_code": code})
        try:
            if rig not in self.pubs:
                self.pubs[rig] = self.session.declare_publisher(keys.stream(rig, Stream.EVENTS))
            self.pubs[rig].put(encode(ev))
        except Exception as e:  # noqa: BLE001 (e.g. a router whose ACL does not let the operator role put events)
            say(f"twotank run: could not publish agent.restarted: {e}")

    def _check_dead(self) -> None:
        d = self.dead()
        if d is None:
            return
        say(f"\ntwotank run: {d.label} died (exit code {d.poll()}); stopping everything. "
            f"Log ({d.log_path}):\n{d.tail()}")
        who = next((key for key, q in self.agent_procs.items() if q is d), None)
        status = self.lost_at(*who) if who else self.lost_at(None, d.label)
        time.sleep(self.grace_s)
        raise RunEnded(1, status)

    def stop(self) -> None:
        """Stop every process, in phases (:func:`agents.apps.launcher.procs.stop_all`); the router once
        every recorder's ``recorder.finished`` is in."""
        stop_all(self.procs, settled=self._recorders_finished)
        self.procs.clear()

    def _recorders_finished(self) -> bool:
        self.col.drain()
        return {k for k in self.agent_procs if self.entries[k].spec.stops_last} <= self.col.finished


class EndWatch:
    """When a run is over: every rig's last sample is in and every metrics agent's final figures
    (or FINAL_METRICS_WAIT_S passed: one that missed samples may never send them; the trace has it
    all); a stall (no progress for ``stall_s``) ends it with RunEnded."""

    def __init__(self, sup: Supervisor, bar: Progress | None):
        dep = sup.loaded.deploy
        self.sup, self.bar = sup, bar
        self.metrics_rigs = {a.rig for a in sup.loaded.agents if a.spec.final_metrics}
        self.stall_s = dep.stall_s or (dep.lockstep.timeout_s * 3 + 10.0 if dep.mode == "lockstep" else
                                       max(STALL_REALTIME_S, STALL_REALTIME_SAMPLES * max(sup.ts_of.values())))
        self.last_prog: dict[str, int] | None = None
        self.last_change = time.monotonic()
        self.all_in_at: float | None = None  # when every rig's last sample was in

    def done(self) -> bool:
        sup = self.sup
        prog = dict(sup.col.progress)
        all_in = all(prog[r] >= sup.n_of[r] for r in sup.rigs)
        if all_in and self.all_in_at is None:
            self.all_in_at = time.monotonic()
        done = all_in and (self.metrics_rigs <= set(sup.col.final_metrics)
                           or time.monotonic() - self.all_in_at > FINAL_METRICS_WAIT_S)
        sim = min(max(prog[r], 0) * sup.ts_of[r] for r in sup.rigs)
        if self.bar:
            self.bar.update(sim, final=done)
        if done:
            return True
        if prog != self.last_prog:
            self.last_prog, self.last_change = prog, time.monotonic()
        elif time.monotonic() - self.last_change > self.stall_s:
            say(f"\ntwotank run: no progress for {self.stall_s:g} s (samples reached: {prog}); stopping")
            if sup.router_away is not None:  # the router went and did not come back
                raise RunEnded(1, f"aborted: router lost at t = {sim:.1f} s (no router for "
                                  f"{time.monotonic() - sup.router_away:.0f} s)")
            raise RunEnded(1, f"aborted: stalled at t = {sim:.1f} s (no progress for {self.stall_s:g} s)")
        return False
