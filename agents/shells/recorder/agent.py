"""The recorder agent (``twotank agent recorder --config DEPLOY.toml [--out DIR] [--run NAME]``).

Subscribes ``twotank/**`` and the liveliness of every agent (``twotank/*/alive/*``, history on) and
writes, in its own process so it never slows the control loop:

- ``DIR/<run>.rrd`` — the Rerun recording (entities, timelines, blueprint: :mod:`.mapping`),
  finalised on SIGTERM/SIGINT so ``rerun rrd verify`` passes;
- ``DIR/<run>.mcap`` — the raw bus (:mod:`.archive`), flushed every ``flush_s`` so a SIGKILL leaves
  a file readable up to its last flush;
- optionally a live gRPC stream bound to ``grpc`` (``HOST:PORT``): on any machine that can reach it,
  ``rerun --connect rerun+http://HOST:PORT/proxy`` (or, through an SSH tunnel,
  ``ssh -N -L 9876:127.0.0.1:PORT user@HOST`` then ``rerun --connect rerun+http://127.0.0.1:9876/proxy``).

Subscriber callbacks only stamp the receive time and hand the bytes to a bounded inbox; the body
(this process's worker) decodes, maps, batches and writes. A full inbox drops and counts (it should
not happen: the figures are in bench/bench_recorder.py); the count is logged, published as a warning
event when it grows, and written into the archive's ``twotank.recorder`` metadata at the end.

It records what belongs to the run and nothing else (:mod:`.intake`): the run's rigs, messages
that decode as their key's stream, from the agent that owns the key, within the key's budget; the
rest is dropped and counted by reason (``recorder.rejected`` events, the archive's metadata). A
stranger's rig names never reach the layout (the blueprint is the run's rigs'), a flood never
reaches the files: their size stays bounded by the run's length whatever arrives.

A restarted recorder does not touch the files of the one it replaces: it writes the next free name,
``<run>.1.rrd`` / ``<run>.1.mcap`` (then ``.2``, ...), under the same Rerun recording id (derived from
the output directory and run name), so opening all the .rrd files of a run in the viewer shows one
recording with a gap where the recorder was down.
"""

from __future__ import annotations

import argparse
import socket
import threading
import time
import uuid
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import zenoh
from msgspec import Meta

from agents.bus.agent import WAKE, Agent
from agents.bus.lifecycle import SeenOnce
from agents.bus.manifest import build_manifest, firmware_of, flat, read_manifest
from agents.bus.registry import AgentKind
from agents.shells.recorder.intake import Intake
from twotank_msgs import keys
from twotank_msgs.codec import BadMessage, BatchDecoder
from twotank_msgs.keys import SAMPLED, Stream

_DATA, _LIVE, _BATCH = "d", "l", "b"
LINGER_QUIET_S = 0.2  #: the stop linger ends after this long without a sample or token change, s


class RecorderConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The recorder's deploy table (``[rigs.agents.recorder]``, on any one rig: it records every rig).

    out_dir: directory of the files (``twotank run --out DIR`` / ``--out`` override it).
    run: file stem (default: the deploy file's stem).
    grpc: ``HOST:PORT`` to serve the live stream on (``0.0.0.0:9876``: every interface of the lab
      host; ``:9876``: the address this host reaches its router by — on the lab host, its lab
      address, whatever it is; empty: no live stream).
    web: ``HOST:PORT`` to serve Rerun's web viewer on (HTTP), bound to HOST only, showing the live
      stream of ``grpc`` (which it needs): a colleague opens the printed address in a browser,
      nothing to install. Empty: no web viewer.
    grpc_memory_limit: what the gRPC server keeps for viewers that connect late (Rerun syntax).
    batch_rows, batch_ms: Rerun batching (rows over all entities, ms), whichever comes first.
    flush_s: the archive is flushed (its chunk closed and written) at least this often, s.
    inbox: capacity of the callback → worker queue, items.
    inbox_bytes: and in payload bytes: what does not fit is dropped and counted (a flood of large
      payloads cannot grow the recorder without bound).
    linger_s: after SIGTERM/SIGINT, keep recording up to this long (s) before closing, and stop
      earlier once nothing has come for LINGER_QUIET_S: samples in flight and the other agents'
      tokens going away (stopped together with the recorder) still get in.
    compact: once the run ends, merge the .rrd's chunks (``rrd.compact``: a finished recording then
      opens in a web viewer in seconds, not minutes; ~2 s for a 3-rig 1000 s run).
    """

    kind: Literal["recorder"] = "recorder"
    out_dir: str = "runs"
    run: str = ""
    grpc: Annotated[str, Meta(pattern=r"^$|^[^:\s]*:\d{1,5}$")] = ""
    web: Annotated[str, Meta(pattern=r"^$|^[^:\s]*:\d{1,5}$")] = ""
    grpc_memory_limit: str = "1GiB"
    batch_rows: Annotated[int, Meta(ge=1, le=10_000_000)] = 4096
    batch_ms: Annotated[float, Meta(gt=0.0, le=60_000.0)] = 200.0
    flush_s: Annotated[float, Meta(gt=0.0, le=3600.0)] = 1.0
    inbox: Annotated[int, Meta(ge=1000, le=100_000_000)] = 1_000_000
    inbox_bytes: Annotated[int, Meta(ge=1 << 20, le=1 << 36)] = 256 << 20
    linger_s: Annotated[float, Meta(ge=0.0, le=60.0)] = 0.5
    compact: bool = True
    host: str = ""

    def __post_init__(self):
        if self.web and not self.grpc:
            raise ValueError(f"recorder web = {self.web!r} needs grpc = \"HOST:PORT\" too: the web viewer "
                             f"reads the live stream from the recorder's gRPC server")
        if self.web and self.grpc and grpc_bind(self.web)[1] == grpc_bind(self.grpc)[1] \
                and grpc_bind(self.web)[0] == grpc_bind(self.grpc)[0]:
            raise ValueError(f"recorder web = {self.web!r} and grpc = {self.grpc!r}: two servers, two ports")


def grpc_bind(spec: str, toward: list[str] | None = None) -> tuple[str, int] | None:
    """``"HOST:PORT"`` → (host, port); ``""`` → None; ``":PORT"`` → this host's address on the way
    to the first endpoint of ``toward`` (the router the recorder connects to: on the lab host, its
    lab address; 127.0.0.1 for a router on this host), so that the live stream follows the router's
    address. ValueError naming a bad port."""
    if not spec:
        return None
    host, _, port = spec.rpartition(":")
    p = int(port)
    if not 0 < p < 65536:
        raise ValueError(f"recorder grpc {spec!r}: port {p} is not in 1..65535")
    return (host or address_toward(toward or []), p)


def address_toward(endpoints: list[str]) -> str:
    """The local address this host uses to reach the first of ``endpoints`` (``tls/HOST:PORT``):
    where a server for the lab's other hosts binds. 127.0.0.1 without an endpoint."""
    if not endpoints:
        return "127.0.0.1"
    host, _, port = endpoints[0].partition("/")[2].rpartition(":")
    host = host.strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as s:  # connect() on UDP sends nothing: a route lookup
        s.connect((host, int(port or 7447)))
        return s.getsockname()[0]


def output_paths(out_dir: Path, run: str) -> tuple[Path, Path]:
    """(rrd, mcap) paths: ``<run>.rrd/.mcap``, or the next ``<run>.N.*`` if either exists."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stem, n = run, 0
    while (out_dir / f"{stem}.rrd").exists() or (out_dir / f"{stem}.mcap").exists():
        n += 1
        stem = f"{run}.{n}"
    return out_dir / f"{stem}.rrd", out_dir / f"{stem}.mcap"


def recording_id(out_dir: Path, run: str) -> str:
    """The Rerun recording id of a run: the same for every file of it (restarts included)."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"twotank:{out_dir.resolve()}/{run}"))


class ByteBudget:
    """Payload bytes waiting between the Zenoh callbacks and the worker, bounded: ``take(n)`` is
    False (and counted in ``dropped``) when ``n`` more would exceed ``limit``; ``give(n)`` once
    written. Thread-safe (callbacks take, the worker gives)."""

    def __init__(self, limit: int):
        self.limit, self.used, self.dropped = int(limit), 0, 0
        self._lock = threading.Lock()

    def take(self, n: int) -> bool:
        with self._lock:
            if self.used + n > self.limit:
                self.dropped += 1
                return False
            self.used += n
            return True

    def give(self, n: int) -> None:
        with self._lock:
            self.used -= n


class RunManifest:
    """The run's manifest (:mod:`agents.bus.manifest`) in the recording: the Rerun recording
    property ``manifest`` and the MCAP metadata record ``twotank.manifest`` (both :func:`flat`:
    str → str, the whole manifest as JSON under ``manifest_json``) at the start; each board's
    firmware, once its hello is seen (the rig bridge's ``serial.connected`` event), as the
    property ``firmware`` and a ``twotank.firmware`` metadata record (rig → version)."""

    def __init__(self, manifest: dict, name: str, rrdw, arch):
        self.manifest, self.name, self.rrdw, self.arch = manifest, name, rrdw, arch
        self.firmware: dict[str, str] = {r["name"]: r["firmware"] for r in manifest.get("rigs", []) if r.get("firmware")}

    def start(self) -> None:
        props = flat(self.manifest)
        started = self.manifest.get("started", {}).get("wall_time")
        self.rrdw.send_run_info(self.name, int(started * 1e9) if isinstance(started, (int, float)) else None)
        self.rrdw.send_properties("manifest", props)
        self.arch.add_metadata("twotank.manifest", props)

    def on_event(self, rig: str, ev) -> None:
        got = firmware_of([(rig, ev)])
        if got and self.firmware.get(rig) != got[rig]:
            self.firmware.update(got)
            self.rrdw.send_properties("firmware", self.firmware)
            self.arch.add_metadata("twotank.firmware", self.firmware)


def run_manifest(agent: Agent) -> dict:
    """The launcher's manifest (``--manifest FILE``), else one built from this recorder's deploy
    file (a recorder started on its own: no operator, agents' hosts as their tables say)."""
    path = getattr(agent.args, "manifest", None)
    if path:
        try:
            return read_manifest(path)
        except ValueError as e:
            agent.event("recorder.manifest", f"{e}: the recording's manifest is built from the deploy file instead",
                        severity="error")
    return build_manifest(agent.loaded, overrides=agent.args.overrides or (), host=agent.config.host or "recorder")


class Recorder:
    """One recorder run: the files, the counts, and what to do on each sample and token change.

    ``subscribe`` declares the callbacks (they stamp the receive time and hand off:
    ``(_DATA, key, payload, recv_ns)``, ``(_BATCH, key, payload, recv_ns)`` and ``(_LIVE, key, up,
    recv_ns)``, to :meth:`on_data`, :meth:`on_batch` and :meth:`on_liveliness`); ``open`` opens the
    files (before the token goes up: what the recorder has received is on disk by its next flush);
    ``record`` is the loop until stopped, ``drain`` the linger and the last items, ``close`` the
    footers, ``finish`` the ``recorder.finished`` event."""

    def __init__(self, agent: Agent, out: str | None, run: str | None):
        cfg: RecorderConfig = agent.config
        opts = agent.args
        self.agent, self.cfg = agent, cfg
        self.out_dir = Path(getattr(opts, "out", None) or out or cfg.out_dir)
        self.name = getattr(opts, "run", None) or run or cfg.run or Path(agent.loaded.path).stem
        keys.check_name("run", self.name.replace(".", "_"))
        self.rigs = [r.name for r in agent.deploy.rigs]
        self.rrd_path, self.mcap_path = output_paths(self.out_dir, self.name)
        self.rid = recording_id(self.out_dir, self.name)
        agent.inbox.capacity = cfg.inbox
        self.budget = ByteBudget(cfg.inbox_bytes)
        self.stats = {"messages": 0, "liveliness": 0, "batches": 0, "bad_batches": 0}
        self.intake = run_intake(agent)
        self.reported_rejected = 0
        self._batch_dec: dict[str, BatchDecoder] = {}
        self.events_seen = SeenOnce()  #: an event an agent sent again after a router outage: recorded once
        self.reported_drops = 0
        self.subs: list = []
        self.rrdw = self.arch = self.web = self.web_log = self.info = None
        self.timing: dict[str, float] = {}  # backlog_at_stop, drain_s, close_s

    def subscribe(self) -> None:
        """Everything under ``twotank/**`` and every liveliness token (history on). In a lock-step
        run whose observers read batches (:attr:`Agent.feed`), the per-sample streams from their
        batch keys instead, and the other streams by name: each message of a batch is recorded as
        if it had come alone on its stream's key, at the batch's arrival time."""
        put, now, take = self.agent.inbox.put, time.time_ns, self.budget.take

        def handoff(tag: str):
            def on_sample(s: zenoh.Sample) -> None:  # never blocks: stamp and hand off
                b = s.payload.to_bytes()
                if take(len(b)):
                    put((tag, str(s.key_expr), b, now()))
            return on_sample

        on_sample, on_batch = handoff(_DATA), handoff(_BATCH)

        def on_token(s: zenoh.Sample) -> None:
            put((_LIVE, str(s.key_expr), s.kind == zenoh.SampleKind.PUT, now()))

        sess = self.agent.session
        if self.agent.feed is None:
            self.subs = [sess.declare_subscriber(keys.ALL, on_sample)]
        else:
            self.subs = [sess.declare_subscriber(keys.batch_all(st) if st in SAMPLED else keys.stream_all(st),
                                                 on_batch if st in SAMPLED else on_sample) for st in Stream]
        self.subs.append(sess.liveliness().declare_subscriber(keys.alive_all("*"), on_token, history=True))
        self.agent.on_item(_DATA, self.on_data)
        self.agent.on_item(_BATCH, self.on_batch)
        self.agent.on_item(_LIVE, self.on_liveliness)

    def connects(self) -> list[str]:
        """The router endpoints this recorder connects to (``grpc = ":PORT"`` binds toward them)."""
        return list(self.agent.args.connect or self.agent.deploy.zenoh.connect)

    def open(self) -> None:
        """The .rrd writer (and its live stream) and the .mcap archive."""
        archive, _, RrdWriter = _writers()
        cfg, rigs, rid = self.cfg, self.rigs, self.rid
        self.rrdw = RrdWriter(self.rrd_path, rigs=rigs, grpc_bind=grpc_bind(cfg.grpc, self.connects()), recording_id=rid,
                              batch_rows=cfg.batch_rows, batch_ms=cfg.batch_ms,
                              grpc_memory_limit=cfg.grpc_memory_limit, compact=cfg.compact)
        self.arch = archive.ArchiveWriter(self.mcap_path, metadata={
            "run": self.name, "rigs": ",".join(rigs), "recording_id": rid, "deploy": self.agent.loaded.path,
            "mode": self.agent.deploy.mode, "started_ns": str(time.time_ns())})
        self._to_ns = archive.seconds_to_ns
        self.info = RunManifest(run_manifest(self.agent), self.name, self.rrdw, self.arch)
        self.info.start()
        self.agent.log.info("writing %s and %s%s", self.rrd_path, self.mcap_path,
                            f"; live stream at {self.rrdw.grpc_uri}" if self.rrdw.grpc_uri else "")

    def start_web(self) -> None:
        """The web viewer, if asked for: a ``rerun --serve-web --bind HOST`` child showing our
        gRPC stream."""
        if not self.cfg.web:
            return
        # imported here: socket + subprocess cost every agent process ~10 ms of start-up
        # (python -X importtime; they all import this module for RecorderConfig), for an option
        from agents.shells.recorder.webviewer import WebViewer, browser_host, check_bindable, page_url

        (whost, wport), (ghost, gport) = grpc_bind(self.cfg.web, self.connects()), grpc_bind(self.cfg.grpc, self.connects())
        check_bindable(whost, wport, "recorder web")
        self.web_log = open(self.out_dir / f"{self.rrd_path.stem}.web.log", "wb")
        self.web = WebViewer(whost, wport, [f"rerun+http://{browser_host(ghost)}:{gport}/proxy"], log=self.web_log)
        self.web.wait_up()
        self.agent.log.info("web viewer on %s:%d: open %s", whost, wport, page_url(whost, wport, ghost, gport))

    # -- the handlers -------------------------------------------------------------------------------
    def on_data(self, key: str, payload: bytes, recv_ns: int) -> None:
        """A sample: mapped into the .rrd and archived at its experiment time, if it is the run's
        (:class:`~.intake.Intake`: well-formed, from its key's owner, within its budget); else counted."""
        self.budget.give(len(payload))
        self._record(key, payload, recv_ns)

    def on_batch(self, key: str, payload: bytes, recv_ns: int) -> None:
        """A Batch on a batch key: each of its messages recorded as :meth:`on_data` does, under its
        stream's key; an undecodable batch: counted and reported (an event), nothing recorded."""
        self.budget.give(len(payload))
        skey = keys.unbatch(key)
        if skey is None:
            self.intake.rejected["not_a_stream"] = self.intake.rejected.get("not_a_stream", 0) + 1
            return
        stream = skey.rsplit("/", 1)[1]
        dec = self._batch_dec.get(stream) or self._batch_dec.setdefault(stream, BatchDecoder(stream))
        try:
            items = dec.decode(payload)
        except BadMessage as e:
            self.stats["bad_batches"] += 1
            self.agent.event("recorder.bad_message", f"{key}: {e}", severity="warning")
            return
        self.stats["batches"] += 1
        for item in items:
            self._record(skey, bytes(item), recv_ns)

    def _record(self, key: str, payload: bytes, recv_ns: int) -> None:
        msg = self.intake.admit(key, payload)  # the run's own, well-formed, within its key's budget: else counted
        if msg is None:
            return
        rig, kind, _ = keys.parse(key)
        if kind == "events" and not self.events_seen.first(payload):  # sent again after an outage: once
            return
        self.rrdw.log_message(key, msg, recv_ns)
        if kind == "events":
            self.info.on_event(rig, msg)  # a board's firmware, from the bridge's serial.connected
        self.arch.write(key, payload, self._to_ns(msg.t), recv_ns, msg.seq)
        self.stats["messages"] += 1

    def on_liveliness(self, key: str, up: bool, recv_ns: int) -> None:
        """A token of the run's agents came or went: logged and archived at its rig's latest time."""
        if not self.intake.admit_token(key):
            return
        rig = keys.parse(key)[0]
        self.rrdw.log_liveliness(key, up, recv_ns)
        t, seq = self.rrdw.mapper.latest(rig)
        self.arch.write_liveliness(key, up, self._to_ns(t), recv_ns, seq)
        self.stats["liveliness"] += 1

    # -- the loop -----------------------------------------------------------------------------------
    def record(self) -> None:
        """Until stopped: the inbox in bursts (then a look at the clock: Rerun batches, the
        archive's flush, the drop count)."""
        agent, flush_s = self.agent, self.cfg.flush_s
        get, get_nowait, dispatch = agent.inbox.get, agent.inbox.get_nowait, agent.dispatch
        next_flush = time.monotonic() + flush_s
        while not agent.stopping:
            item = get(0.05)
            n = 0
            while item is not None and n < 5000:  # a burst, then look at the clock
                dispatch(item)
                n += 1
                item = get_nowait()
            dispatch(item)
            self.rrdw.tick()
            if time.monotonic() >= next_flush:
                self.arch.flush()
                next_flush = time.monotonic() + flush_s
                self.report_drops()

    def report_drops(self) -> None:
        dropped = self.agent.inbox.dropped + self.budget.dropped
        if dropped > self.reported_drops:
            self.reported_drops = dropped
            self.agent.event("recorder.dropped", f"inbox full: {dropped} samples dropped so far",
                             severity="warning", data={"dropped": dropped})
        rejected = self.intake.n_rejected
        if rejected > self.reported_rejected:
            self.reported_rejected = rejected
            self.agent.event("recorder.rejected", f"{rejected} messages not the run's (not recorded): "
                             f"{self.intake.rejected}", severity="warning", data=dict(self.intake.rejected))

    def drain(self) -> None:
        """Stop: linger (in-flight samples, the others' tokens going), then write what is queued;
        the linger ends early once nothing has come for LINGER_QUIET_S (twotank run stops the
        recorder after the other agents: by then their tokens are gone already)."""
        agent = self.agent
        get, get_nowait, dispatch = agent.inbox.get, agent.inbox.get_nowait, agent.dispatch
        t_stop = time.monotonic()
        self.timing["backlog_at_stop"] = backlog = agent.inbox.pending()
        agent.log.info("stopping: %d items (%d bytes) still to write", backlog, self.budget.used)
        t_end = time.monotonic() + self.cfg.linger_s
        quiet_until = time.monotonic() + LINGER_QUIET_S
        while (now_s := time.monotonic()) < t_end and now_s < quiet_until:
            item = get(0.02)
            if item is not None and item[0] != WAKE:
                dispatch(item)
                quiet_until = time.monotonic() + LINGER_QUIET_S
        for s in self.subs:
            s.undeclare()
        while (item := get_nowait()) is not None:
            dispatch(item)
        self.timing["drain_s"] = time.monotonic() - t_stop

    def close(self) -> None:
        """The archive's metadata and both files' footers (the data is in them already: flushed as
        it came); the web viewer stopped."""
        stats, rrdw = self.stats, self.rrdw
        dropped = self.agent.inbox.dropped + self.budget.dropped
        self.arch.add_metadata("twotank.recorder", dict(stats, dropped=dropped, rows=rrdw.n_rows,
                                                        duplicate_events=self.events_seen.copies,
                                                        rejected=self.intake.n_rejected,
                                                        **{f"rejected.{k}": v for k, v in self.intake.rejected.items()}))
        t_close = time.monotonic()
        self.arch.close()
        rrdw.close()
        if self.web is not None:
            self.web.stop()
        if self.web_log is not None:
            self.web_log.close()
        self.timing["close_s"] = close_s = time.monotonic() - t_close
        self.agent.log.info("closed %s and %s: %d messages, %d liveliness changes, %d not the run's %s, %d dropped; "
                            "footers written in %.3f s", self.rrd_path.name, self.mcap_path.name, stats["messages"],
                            stats["liveliness"], self.intake.n_rejected, self.intake.rejected, dropped, close_s)
        done = rrdw.compaction or {}
        if "error" in done:
            self.agent.event("recorder.compact_failed", f"{self.rrd_path.name} left as written: {done['error']}",
                             severity="warning")
        elif done:
            self.timing["compact_s"] = done["s"]
            self.agent.log.info("compacted %s: %s -> %s chunks, %.1f -> %.1f MB in %.2f s", self.rrd_path.name,
                                done["chunks_written"], done["chunks"], done["bytes_before"] / 1e6,
                                done["bytes_after"] / 1e6, done["s"])

    def finish(self) -> None:
        """What the launcher waits for (then it checks the footers itself): the files are complete."""
        _, recover, _ = _writers()
        rrd, mcap = self.rrd_path, self.mcap_path
        complete = {"rrd": recover.rrd_complete(rrd), "mcap": recover.mcap_complete(mcap)}
        ok = all(complete.values())
        incomplete = ", ".join(k for k, v in complete.items() if not v)
        self.agent.event("recorder.finished", f"wrote {rrd.name} and {mcap.name}"
                         f"{'' if ok else ' (INCOMPLETE: ' + incomplete + ')'}",
                         severity="info" if ok else "error",
                         data={"rrd": str(rrd), "mcap": str(mcap), "rrd_complete": complete["rrd"],
                               "mcap_complete": complete["mcap"], "messages": self.stats["messages"],
                               "dropped": self.agent.inbox.dropped + self.budget.dropped, **self.timing})


def run_intake(agent: Agent) -> Intake:
    """The recorder's :class:`~.intake.Intake` for the run of ``agent``'s deploy file: every rig,
    its N and Ts, its agents, its controller."""
    loaded = agent.loaded
    rigs = {}
    for rig in (r.name for r in loaded.deploy.rigs):
        scen, ctrl = loaded.scenarios[rig], loaded.find_kind(rig, "controller")
        rigs[rig] = (scen.n_samples, float(scen.ts_s), {a.name for a in loaded.rig_agents(rig)},
                     ctrl.name if ctrl is not None else None)
    return Intake(rigs)


def _writers():
    """(archive, recover, RrdWriter): the modules that import Rerun and mcap."""
    # Rerun and mcap are imported here, not at the top: every process that loads a deploy file
    # naming a recorder imports this module (for RecorderConfig), and `import rerun` costs
    # 0.3-0.7 s of CPU (mcap 0.03-0.05 s; python -X importtime) in each.
    from agents.shells.recorder import archive, recover
    from agents.shells.recorder.rrd import RrdWriter

    return archive, recover, RrdWriter


def make_body(out: str | None, run: str | None):
    """A body writing into ``out`` (else the config's ``out_dir``) under the stem ``run`` (else the
    config's ``run``, else the deploy file's stem); the ``--out``/``--run`` options win."""
    def body(agent: Agent) -> None:
        rec = Recorder(agent, out, run)
        rec.subscribe()
        rec.open()  # the files are open before the token goes up
        agent.ready()
        try:
            rec.start_web()
            rec.record()
            rec.drain()
        finally:
            rec.close()
        rec.finish()

    return body


def options(p: argparse.ArgumentParser) -> None:
    """The recorder's own options (``twotank run`` passes ``--out`` the run's directory)."""
    p.add_argument("--out", default=None, metavar="DIR", help="directory of the .rrd/.mcap (overrides out_dir)")
    p.add_argument("--run", default=None, metavar="NAME", help="file stem (overrides run)")
    p.add_argument("--manifest", default=None, metavar="FILE",
                   help="the run's manifest (JSON, twotank run writes it) for the recording; default: built here")


AGENT = AgentKind("recorder", RecorderConfig, make_body(None, None), outputs=True, stops_last=True, options=options)
