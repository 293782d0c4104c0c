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

A restarted recorder does not touch the files of the one it replaces: it writes the next free name,
``<run>.1.rrd`` / ``<run>.1.mcap`` (then ``.2``, ...), under the same Rerun recording id (derived from
the output directory and run name), so opening all the .rrd files of a run in the viewer shows one
recording with a gap where the recorder was down.
"""

from __future__ import annotations

import argparse
import threading
import time
import uuid
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import zenoh
from msgspec import Meta

from agents.runtime.agent import WAKE, Agent
from agents.runtime.manifest import build_manifest, firmware_of, flat, read_manifest
from agents.runtime.registry import AgentKind
from twotank_msgs import keys

_DATA, _LIVE = "d", "l"
LINGER_QUIET_S = 0.2  #: the stop linger ends after this long without a sample or token change, s


class RecorderConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The recorder's deploy table (``[rigs.agents.recorder]``, on any one rig: it records every rig).

    out_dir: directory of the files (``twotank run --out DIR`` / ``--out`` override it).
    run: file stem (default: the deploy file's stem).
    grpc: ``HOST:PORT`` to serve the live stream on (``0.0.0.0:9876``: every interface of the lab
      host; empty: no live stream).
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
    """

    kind: Literal["recorder"] = "recorder"
    out_dir: str = "runs"
    run: str = ""
    grpc: Annotated[str, Meta(pattern=r"^$|^[^:\s]+:\d{1,5}$")] = ""
    web: Annotated[str, Meta(pattern=r"^$|^[^:\s]+:\d{1,5}$")] = ""
    grpc_memory_limit: str = "1GiB"
    batch_rows: Annotated[int, Meta(ge=1, le=10_000_000)] = 4096
    batch_ms: Annotated[float, Meta(gt=0.0, le=60_000.0)] = 200.0
    flush_s: Annotated[float, Meta(gt=0.0, le=3600.0)] = 1.0
    inbox: Annotated[int, Meta(ge=1000, le=100_000_000)] = 1_000_000
    inbox_bytes: Annotated[int, Meta(ge=1 << 20, le=1 << 36)] = 256 << 20
    linger_s: Annotated[float, Meta(ge=0.0, le=60.0)] = 0.5
    host: str = ""

    def __post_init__(self):
        if self.web and not self.grpc:
            raise ValueError(f"recorder web = {self.web!r} needs grpc = \"HOST:PORT\" too: the web viewer "
                             f"reads the live stream from the recorder's gRPC server")
        if self.web and self.grpc and grpc_bind(self.web)[1] == grpc_bind(self.grpc)[1] \
                and grpc_bind(self.web)[0] == grpc_bind(self.grpc)[0]:
            raise ValueError(f"recorder web = {self.web!r} and grpc = {self.grpc!r}: two servers, two ports")


def grpc_bind(spec: str) -> tuple[str, int] | None:
    """``"HOST:PORT"`` → (host, port); ``""`` → None. ValueError naming a bad port."""
    if not spec:
        return None
    host, _, port = spec.rpartition(":")
    p = int(port)
    if not 0 < p < 65536:
        raise ValueError(f"recorder grpc {spec!r}: port {p} is not in 1..65535")
    return host, p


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
    """The run's manifest (:mod:`agents.runtime.manifest`) in the recording: the Rerun recording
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


def make_body(out: str | None, run: str | None):
    """A body writing into ``out`` (else the config's ``out_dir``) under the stem ``run`` (else the
    config's ``run``, else the deploy file's stem); the ``--out``/``--run`` options win."""
    def body(agent: Agent) -> None:
        cfg: RecorderConfig = agent.config
        opts = agent.args
        out_dir = Path(getattr(opts, "out", None) or out or cfg.out_dir)
        name = getattr(opts, "run", None) or run or cfg.run or Path(agent.loaded.path).stem
        keys.check_name("run", name.replace(".", "_"))
        rigs = [r.name for r in agent.deploy.rigs]
        rrd_path, mcap_path = output_paths(out_dir, name)
        rid = recording_id(out_dir, name)
        agent.inbox.capacity = cfg.inbox
        put, now = agent.inbox.put, time.time_ns
        budget = ByteBudget(cfg.inbox_bytes)
        take = budget.take

        def on_sample(s: zenoh.Sample) -> None:  # never blocks: stamp and hand off
            b = s.payload.to_bytes()
            if take(len(b)):
                put((_DATA, str(s.key_expr), b, now()))

        def on_token(s: zenoh.Sample) -> None:
            put((_LIVE, str(s.key_expr), s.kind == zenoh.SampleKind.PUT, now()))

        sess = agent.session
        subs = [sess.declare_subscriber(keys.ALL, on_sample),
                sess.liveliness().declare_subscriber(keys.alive_all("*"), on_token, history=True)]

        # Rerun and mcap are imported here, not at the top: every process that loads a deploy file
        # naming a recorder imports this module (for RecorderConfig), and `import rerun` costs
        # 0.3-0.7 s of CPU (mcap 0.03-0.05 s; python -X importtime) in each. The files are open
        # before the token goes up: what the recorder has received is on disk by its next flush.
        from agents.recorder import archive
        from agents.recorder.rrd import RrdWriter

        rrdw = RrdWriter(rrd_path, rigs=rigs, grpc_bind=grpc_bind(cfg.grpc), recording_id=rid,
                         batch_rows=cfg.batch_rows, batch_ms=cfg.batch_ms, grpc_memory_limit=cfg.grpc_memory_limit)
        arch = archive.ArchiveWriter(mcap_path, metadata={
            "run": name, "rigs": ",".join(rigs), "recording_id": rid, "deploy": agent.loaded.path,
            "mode": agent.deploy.mode, "started_ns": str(time.time_ns())})
        info = RunManifest(run_manifest(agent), name, rrdw, arch)
        info.start()
        agent.log.info("writing %s and %s%s", rrd_path, mcap_path,
                       f"; live stream at {rrdw.grpc_uri}" if rrdw.grpc_uri else "")
        agent.ready()

        stats = {"messages": 0, "liveliness": 0, "foreign": 0}
        reported_drops = 0

        give = budget.give

        def handle(item) -> None:
            tag, key, payload, recv_ns = item
            if tag == _DATA:
                give(len(payload))
                try:
                    rig, kind, _ = keys.parse(key)
                except ValueError:
                    stats["foreign"] += 1  # under twotank/ but not the lab's layout: not ours to record
                    return
                if kind in ("alive", "params"):
                    stats["foreign"] += 1
                    return
                msg = rrdw.ingest(key, payload, recv_ns)
                if kind == "events" and msg is not None:
                    info.on_event(rig, msg)
                if msg is not None:
                    arch.write(key, payload, archive.seconds_to_ns(msg.t), recv_ns, msg.seq)
                else:  # undecodable: archived as is, at the rig's latest time
                    t, seq = rrdw.mapper.latest(rig)
                    arch.write(key, payload, archive.seconds_to_ns(t), recv_ns, seq)
                stats["messages"] += 1
            elif tag == _LIVE:
                rig = keys.parse(key)[0]
                rrdw.log_liveliness(key, payload, recv_ns)
                t, seq = rrdw.mapper.latest(rig)
                arch.write_liveliness(key, payload, archive.seconds_to_ns(t), recv_ns, seq)
                stats["liveliness"] += 1

        web = web_log = None
        try:
            if cfg.web:  # the web viewer: a `rerun --serve-web --bind HOST` child showing our gRPC stream
                from agents.recorder.webviewer import WebViewer, browser_host, check_bindable, page_url

                (whost, wport), (ghost, gport) = grpc_bind(cfg.web), grpc_bind(cfg.grpc)
                check_bindable(whost, wport, "recorder web")
                web_log = open(out_dir / f"{rrd_path.stem}.web.log", "wb")
                web = WebViewer(whost, wport, [f"rerun+http://{browser_host(ghost)}:{gport}/proxy"], log=web_log)
                web.wait_up()
                agent.log.info("web viewer on %s:%d: open %s", whost, wport, page_url(whost, wport, ghost, gport))
            get, get_nowait = agent.inbox.get, agent.inbox.get_nowait
            next_flush = time.monotonic() + cfg.flush_s
            while not agent.stopping:
                item = get(0.05)
                n = 0
                while item is not None and n < 5000:  # a burst, then look at the clock
                    if item[0] != WAKE:
                        handle(item)
                    n += 1
                    item = get_nowait()
                if item is not None and item[0] != WAKE:
                    handle(item)
                rrdw.tick()
                if time.monotonic() >= next_flush:
                    arch.flush()
                    next_flush = time.monotonic() + cfg.flush_s
                    if agent.inbox.dropped + budget.dropped > reported_drops:
                        reported_drops = agent.inbox.dropped + budget.dropped
                        agent.event("recorder.dropped", f"inbox full: {reported_drops} samples dropped so far",
                                    severity="warning", data={"dropped": reported_drops})
            t_stop = time.monotonic()
            backlog = agent.inbox.pending()
            agent.log.info("stopping: %d items (%d bytes) still to write", backlog, budget.used)
            # Stop: linger (in-flight samples, the others' tokens going), then write what is queued;
            # the linger ends early once nothing has come for LINGER_QUIET_S (twotank run stops
            # the recorder after the other agents: by then their tokens are gone already).
            t_end = time.monotonic() + cfg.linger_s
            quiet_until = time.monotonic() + LINGER_QUIET_S
            while (now_s := time.monotonic()) < t_end and now_s < quiet_until:
                item = get(0.02)
                if item is not None and item[0] != WAKE:
                    handle(item)
                    quiet_until = time.monotonic() + LINGER_QUIET_S
            for s in subs:
                s.undeclare()
            item = get_nowait()
            while item is not None:
                if item[0] != WAKE:
                    handle(item)
                item = get_nowait()
            t_drained = time.monotonic()
        finally:
            dropped = agent.inbox.dropped + budget.dropped
            arch.add_metadata("twotank.recorder", dict(stats, dropped=dropped, undecodable=rrdw.n_bad,
                                                       rows=rrdw.n_rows))
            t_close = time.monotonic()
            arch.close()  # the data is in the files already (flushed as it came): footers only
            rrdw.close()
            if web is not None:
                web.stop()
            if web_log is not None:
                web_log.close()
            close_s = time.monotonic() - t_close
            agent.log.info("closed %s and %s: %d messages, %d liveliness changes, %d undecodable, %d dropped; "
                           "footers written in %.3f s", rrd_path.name, mcap_path.name, stats["messages"],
                           stats["liveliness"], rrdw.n_bad, dropped, close_s)
        # What the launcher waits for (then it checks the footers itself): the files are complete.
        from agents.recorder.recover import mcap_complete, rrd_complete

        complete = {"rrd": rrd_complete(rrd_path), "mcap": mcap_complete(mcap_path)}
        agent.event("recorder.finished", f"wrote {rrd_path.name} and {mcap_path.name}"
                    f"{'' if all(complete.values()) else ' (INCOMPLETE: ' + ', '.join(k for k, v in complete.items() if not v) + ')'}",
                    severity="info" if all(complete.values()) else "error",
                    data={"rrd": str(rrd_path), "mcap": str(mcap_path), "rrd_complete": complete["rrd"],
                          "mcap_complete": complete["mcap"], "messages": stats["messages"], "dropped": dropped,
                          "backlog_at_stop": backlog, "drain_s": t_drained - t_stop, "close_s": close_s})

    return body


def options(p: argparse.ArgumentParser) -> None:
    """The recorder's own options (``twotank run`` passes ``--out`` the run's directory)."""
    p.add_argument("--out", default=None, metavar="DIR", help="directory of the .rrd/.mcap (overrides out_dir)")
    p.add_argument("--run", default=None, metavar="NAME", help="file stem (overrides run)")
    p.add_argument("--manifest", default=None, metavar="FILE",
                   help="the run's manifest (JSON, twotank run writes it) for the recording; default: built here")


AGENT = AgentKind("recorder", RecorderConfig, make_body(None, None), outputs=True, stops_last=True, options=options)
