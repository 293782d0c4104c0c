"""One ``twotank run``, start to end: plan the topology, start the router and (via a router) the
agents, open the launcher's session (the trace and the tokens; with peer links, before the agents
start), supervise the run, stop everything and write the outputs — whatever the end."""

from __future__ import annotations

import shutil
import signal
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable

from agents.core.config import ConfigError
from agents.apps.launcher import gate as safety_gate
from agents.apps.launcher.collector import Collector
from agents.apps.launcher.guard import Guard
from agents.apps.launcher.supervisor import RunEnded, Supervisor
from agents.apps.launcher.topology import Topology, local_agents, plan
from agents.bus.deploy import Loaded
from agents.bus.manifest import build_manifest, write_manifest
from agents.bus.session import open_session, place_threads


def open_trace_session(loaded: Loaded, topo: Topology):
    """The launcher's own Zenoh session: a client of the router, or a peer listening on its port."""
    zc = loaded.deploy.zenoh
    if zc.cpu_placement and loaded.deploy.mode == "lockstep":  # the trace is a listener: off the critical path's core
        place_threads("listener", topo.endpoints())
    return open_session(zc, mode="peer" if topo.peer else "client", connect=topo.own_connect,
                        listen=topo.own_listen if topo.peer else None,
                        connect_timeout_ms=-1 if topo.peer else 15000, zid=topo.own_zid)


class Run:
    """The state of one run that every end needs: where it writes, what it collected, its processes."""

    def __init__(self, loaded: Loaded, overrides: list[str], out: Path, host: str | None,
                 make_manifest: Callable[[], dict]):
        self.loaded, self.overrides, self.host = loaded, overrides, host
        self.out = Path(out).resolve()  # the caller's working directory: the agents run from the install root
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "logs").mkdir(exist_ok=True)
        self.t_started = time.time() - 1.0  # recording files modified after this are the run's
        self.make_manifest = make_manifest
        self.manifest: dict | None = None
        self.manifest_path = self.out / "manifest.json"
        self.stop = threading.Event()
        self.col = Collector([r.name for r in loaded.deploy.rigs],
                             {r: (sc.n_samples, sc.ts_s) for r, sc in loaded.scenarios.items()})
        self.sup: Supervisor | None = None
        self.topo: Topology | None = None
        self.session = None
        self.decls: list[Any] = []
        self.t_run: float | None = None  # when every agent was up
        self.guard: Guard | None = None

    def write_manifest(self) -> None:
        if self.manifest is None:
            self.manifest = self.make_manifest()
            write_manifest(self.manifest_path, self.manifest)

    def go(self, progress: bool) -> None:
        """Start everything and run to the end (raises RunEnded / ConfigError on another end)."""
        topo = self.topo = plan(self.loaded, self.host)
        self.sup = Supervisor(self.loaded, topo, self.overrides, self.out, self.col, self.stop, self.host,
                              self.manifest_path)
        self.guard = self.sup.guard = Guard(self.out, self.sup.env)  # before any process: it outlives a kill -9
        self.sup.spawn_router()
        self.write_manifest()  # while the router starts; before any agent (the recorders read it)
        local = local_agents(self.loaded, self.host)
        # Via a router, every agent starts while the router does: its imports take longer than the
        # router's start, so its first connect finds the router listening (measured: agents up
        # 1.54 -> 1.18 s, median of 8 runs each, against starting them after the launcher's
        # session). Nothing is missed: the plant sides and the scheduler wait for the launcher's
        # token before sample 0 and the first window. Peer links: the launcher listens before any
        # agent dials it. The slowest to come up (the recorder: Rerun's import) starts first.
        early = [] if topo.peer else sorted(local, key=lambda a: not a.spec.stops_last)
        for a in early:
            self.sup.spawn(a)
        self.sup.wait_router()
        self.session = self.sup.session = open_trace_session(self.loaded, topo)
        self.decls = self.col.listen(self.session, self.sup.rigs, batched=self.loaded.deploy.observer_batch() > 1,
                                     via_router=not topo.peer)
        for a in local:
            if a not in early:
                self.sup.spawn(a)
        self.sup.wait_up()
        # What writes the outputs (numpy, the summary, the metrics kernel: 0.2 s of imports) is
        # needed only at the end: imported now, while the lab runs, not before the router and
        # the agents are spawned (it held their start back) nor in the teardown.
        threading.Thread(target=_import_outputs, name="import-outputs", daemon=True).start()
        print(f"twotank run: {len(self.sup.entries)} agents up on {len(self.sup.rigs)} rig(s) "
              f"({topo.describe()}); {self.loaded.deploy.mode}", file=sys.stderr)
        self.t_run = time.monotonic()
        self.sup.watch(progress)

    def finish(self, status: str) -> None:
        """Stop every process, write summary.json, the traces and events.jsonl, close the session."""
        from agents.apps.launcher.outputs import write_events, write_outputs  # 0.2 s of imports off the start-up (go())
        wall = time.monotonic() - self.t_run if self.t_run is not None else 0.0
        if self.sup is not None:
            self.sup.stop()
        try:
            time.sleep(0.01)  # what the last agents sent, from the session's receive thread to its channels
            self.col.drain()
        except Exception:  # noqa: BLE001 (a session already gone: write what was collected)
            pass
        try:  # every end has one (also a run that ended before it was written)
            self.write_manifest()
        except Exception as e:  # noqa: BLE001 (the summary and the traces matter more)
            print(f"twotank run: could not write the manifest: {e}", file=sys.stderr)
        try:  # every end: the summary, the traces (what was captured) and the state of the recording
            write_outputs(self.loaded, self.col, self.out, status, wall, self.t_started, self.manifest)
        except Exception as e:  # noqa: BLE001 (never lose events.jsonl to a failing summary)
            print(f"twotank run: could not write the summary: {e}\n{traceback.format_exc()}", file=sys.stderr)
        write_events(self.out / "events.jsonl", self.col.events)  # also after a failure: what happened
        for d in self.decls + (list(self.sup.pubs.values()) if self.sup else []):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        if self.session is not None:
            self.session.close()
        if self.topo is not None and self.topo.private is not None:  # the router's socket and its ACL
            shutil.rmtree(self.topo.private, ignore_errors=True)


def _import_outputs() -> None:
    import agents.apps.launcher.outputs  # imported while the lab runs, not before the spawns: 0.2 s off the start-up


def run(loaded: Loaded, overrides: list[str], out: Path, *, progress: bool = True, host: str | None = None,
        operator: str = "", notes: list[str] | tuple[str, ...] = (), command: list[str] | None = None,
        gate: str = "on") -> int:
    """Run the lab of ``loaded`` (its ``--set`` ``overrides`` passed to every agent), writing into
    ``out``; ``host``: start only that host's agents, supervise all; ``operator``, ``notes``,
    ``command``: for the run's manifest; ``gate``: "on" runs the safety gate first when a rig's
    plant side is hardware or the board simulator (:mod:`.gate`), "off" does not (the manifest
    says so). The exit code: 0 completed, 1 aborted (an agent lost or not up, a stall, the router,
    a law that raised: status ``law_error``), 2 a configuration error, 3 refused by the safety gate
    (nothing started), 130 interrupted."""
    started = time.time()
    verdict = None
    if gate == "on" and safety_gate.gated_rigs(loaded):
        verdict = safety_gate.checked(loaded, overrides)  # a law file: in a limited child, not here
    safety_gate.say(verdict, gate, loaded)
    gate_entry = safety_gate.manifest_entry(loaded, gate, verdict)
    make = lambda: build_manifest(  # noqa: E731
        loaded, overrides=overrides, operator=operator, notes=notes, started=started, command=command, host=host,
        gate=gate_entry)
    if verdict is not None and not verdict.passed:
        refuse(loaded, Path(out).resolve(), make(), gate_entry)
        return safety_gate.REFUSED_RC
    r = Run(loaded, overrides, out, host, make)
    old = {s: signal.signal(s, lambda *_: r.stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    status, rc = "aborted: the launcher failed", 1  # what summary.json says, whatever the end
    try:
        r.go(progress)
        status, rc = "completed", 0
    except RunEnded as e:
        status, rc = e.status, e.rc
    except ConfigError as e:
        print(f"twotank run: {e}", file=sys.stderr)
        status, rc = f"aborted: {e}", 2
    finally:
        try:
            r.finish(status)
        finally:
            if r.guard is not None:
                r.guard.done()
            for s, h in old.items():
                signal.signal(s, h)
    return rc


def refuse(loaded: Loaded, out: Path, manifest: dict, gate_entry: dict) -> None:
    """A run the safety gate refused: ``out/manifest.json`` and ``out/summary.json`` (status
    "refused by the safety gate", no runs, the verdict in ``gate`` and in the manifest); nothing
    was started, nothing else is written."""
    from agents.apps.launcher.outputs import write_run_summary  # 0.2 s of imports off the start-up (go())
    out.mkdir(parents=True, exist_ok=True)
    write_manifest(out / "manifest.json", manifest)
    write_run_summary(loaded, out, [], REFUSED, {"gate": gate_entry, "manifest": manifest})
    print(f"twotank run: {REFUSED}; wrote {out / 'summary.json'} and manifest.json (the verdict)", file=sys.stderr)


#: The status of a run the safety gate refused.
REFUSED = "refused by the safety gate"
