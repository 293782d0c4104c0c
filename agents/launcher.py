"""``twotank run DEPLOY.toml [--out DIR] [--set KEY=VALUE]...``: a whole lab on this host.

1. Loads and checks the deploy file (every agent table, every scenario): a bad field is an error
   naming it, before anything starts (exit 2).
2. Starts a router (``twotank router``, a Python process in router mode) on 127.0.0.1 on a free
   port, unless the deploy file says otherwise (``[router]``), and waits until it says it listens
   (so every session below connects at its first attempt); or, in ``zenoh.mode = "peer"``, no
   router: each agent gets a listen port and the endpoints of all the others.
3. Opens its own session, subscribes to every rig's streams (the trace), declares the token
   ``twotank/<rig>/alive/launcher`` of each rig (the plants wait for it: nothing is missed), and
   starts every agent as its own OS process: ``python -m agents.cli agent KIND --config DEPLOY
   --rig RIG --name NAME --connect ENDPOINT [--set ...]`` (its log in ``DIR/logs/``).
4. Waits until every agent's liveliness token is up, runs to the end (every plant has published
   its last sample, every metrics agent its final metrics) with a progress bar on stderr (sim
   time, × real time, ETA; plain lines when stderr is not a tty).
5. Stops everything (SIGTERM, wait, SIGKILL as a last resort, by pid): the agents, then the
   recorders — waited for as long as they need to finish their files (they report it with the event
   ``recorder.finished``; the launcher checks the footers itself and says loudly if a file is
   incomplete, with the ``twotank export`` line that rebuilds it) — then the router. Writes
   ``DIR/summary.json`` (:mod:`agents.summary`, the file ``twotank simulate`` writes),
   ``DIR/<rig>.npz`` (the trace, in :func:`agents.simulate.save_trace`'s format) and
   ``DIR/events.jsonl``; exits 0.

The run's manifest (:mod:`agents.runtime.manifest`: project version and git commit, the deploy,
scenario, gains, model and rig files with their hashes and text, rigs, firmware, calibration, the
laws' gains, hosts, start time, ``--operator`` and ``--note``) is written to ``DIR/manifest.json``
before any agent starts, handed to the recorders (``--manifest``: Rerun recording properties, MCAP
metadata) and put in summary.json (``manifest``, with the firmware each board's hello reported).
The launcher's trace includes the rig's ``operator`` stream: when the person at the rig marked a
disturbance (``twotank operator``), the summary's metrics are computed again from the trace with
the marked window (:mod:`agents.metrics.marks`, on the metrics kernel), and each disturbance
says which times it used (``time_source`` "marked" / "scheduled", ``scheduled_t_start_s``...;
the run's ``disturbance_times``).

Every end writes them — a normal end, Ctrl-C, an agent lost, a stall — with a ``status``
("completed", "interrupted", "aborted: controller lost at t = 12.3 s", "aborted: stalled at t = …")
and what was captured (samples per rig, whether the recording is complete). The trace's ``u`` is what
the plant applied (``u_applied``), its ``u_cmd`` the rig's controller's commands; commands from any
other source are counted in the summary, never stored as the law's output. The trace is kept as raw
bytes up to MAX_TRACE_BYTES (events: MAX_EVENT_BYTES); beyond, samples are dropped and counted.
``--out`` is resolved against the caller's working directory (the agents run from the install root).

An agent that dies or never comes up: a message naming it, everything else stopped, exit 1 —
unless its deploy table says ``restart = "on-failure"``: then a death with a non-zero exit code
(kill -9 included) restarts it, up to MAX_RESTARTS times with a doubling backoff from
RESTART_BACKOFF_S, logged and published as the event ``agent.restarted`` (source ``launcher``,
data: agent, restarts, exit_code), and the run goes on. The plant side meanwhile does what the
safety rules say (a controller's loss: pump 0) and publishes ``agent.lost`` / ``agent.up``.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from agents.core.config import ConfigError
from agents.runtime.deploy import Loaded, load_deploy
from agents.runtime.manifest import build_manifest, write_manifest
from agents.summary import default_out_dir

ROOT = Path(__file__).resolve().parent.parent
LAUNCHER = "launcher"
MAX_RESTARTS = 3  #: restarts per agent with restart = "on-failure"
FINAL_METRICS_WAIT_S = 3.0  #: after the last sample, how long to wait for the metrics agents' final figures
RECORDER_MAX_WAIT_S = 600.0  #: the longest the launcher waits for a recorder to finish its files, s
MAX_TRACE_BYTES = 512 << 20  #: raw payload bytes of the trace the launcher keeps (every rig, every stream)
MAX_EVENT_BYTES = 32 << 20  #: and of the events
RESTART_BACKOFF_S = 0.5  #: wait before the first restart, doubled at each next one


#: A realtime run whose clock has not moved for this long (and this many sample periods) while its
#: agents still hold their tokens is stalled (a frozen plant or rig bridge): the run is aborted,
#: its outputs written (the deploy file's ``stall_s`` overrides it).
STALL_REALTIME_S, STALL_REALTIME_SAMPLES = 10.0, 20


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (bind to 0, read it, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def resolve_endpoint(ep: str) -> str:
    """``tcp/HOST:0`` → ``tcp/HOST:<free port>``; other endpoints unchanged."""
    proto, _, addr = ep.partition("/")
    host, _, port = addr.rpartition(":")
    if port == "0":
        return f"{proto}/{host}:{free_port()}"
    return ep


def connectable(ep: str) -> str:
    """The endpoint a local client connects to for a listen endpoint (0.0.0.0 / [::] → 127.0.0.1)."""
    proto, _, addr = ep.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::"):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


class Proc:
    """A child process of the launcher: what it is, its Popen, its log file."""

    def __init__(self, label: str, argv: list[str], log_path: Path, env: dict, stop_phase: int = 0):
        self.label = label
        self.stop_phase = stop_phase  # stop_all stops lower phases first (STOP_* below)
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.popen = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                      env=env)  # the caller's cwd: relative paths mean what they said

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self):
        return self.popen.poll()

    def tail(self, n: int = 8) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + ln for ln in lines[-n:])

    def close_log(self):
        try:
            self._log.close()
        except Exception:
            pass


#: What ``twotank router`` prints once its session is open and listening (agents.runtime.router).
ROUTER_READY = b"router listening on"


def wait_listening(router: Proc, timeout_s: float, stop: threading.Event | None = None) -> bool:
    """Wait until ``router`` has printed :data:`ROUTER_READY` in its log (it listens: a client
    connecting now gets in at its first attempt, with no retry backoff). False if it exited, did
    not listen within ``timeout_s``, or ``stop`` was set."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
        try:
            if ROUTER_READY in router.log_path.read_bytes():
                return True
        except OSError:
            pass
        if router.poll() is not None:
            return False
        time.sleep(0.005)
    return False


#: stop_all's order: the agents, then those that record the others (they see them go), then the router.
STOP_AGENT, STOP_RECORDER, STOP_ROUTER = 0, 1, 2


def stop_all(procs: list[Proc], grace_s: float = 5.0, recorder_wait_s: float = RECORDER_MAX_WAIT_S) -> None:
    """SIGTERM every live process, wait up to ``grace_s``, SIGKILL what is left (by pid), reap all;
    phase by phase (:data:`STOP_AGENT`, then :data:`STOP_RECORDER`, then :data:`STOP_ROUTER`): a
    recorder stopped after the agents has already seen every other token go away, so it need not
    linger for them (its teardown was a fixed 0.5 s wait), and the router goes last. A recorder is
    not given a fixed grace: it is waited for while it writes what it has (saying so every 5 s), up
    to ``recorder_wait_s``; the router stays up meanwhile, so its ``recorder.finished`` gets out."""
    for phase in sorted({p.stop_phase for p in procs}):
        group = [p for p in procs if p.stop_phase == phase]
        for p in group:
            if p.poll() is None:
                try:
                    p.popen.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        patient = phase == STOP_RECORDER
        t0 = time.monotonic()
        deadline = t0 + (recorder_wait_s if patient else grace_s)
        for p in group:
            while True:
                rem = max(0.0, deadline - time.monotonic())
                try:
                    p.popen.wait(min(rem, 5.0) if patient else rem)
                    break
                except subprocess.TimeoutExpired:
                    if patient and time.monotonic() < deadline:
                        print(f"twotank run: waiting for {p.label} to finish its files "
                              f"({time.monotonic() - t0:.0f} s)", file=sys.stderr)
                        continue
                    print(f"twotank run: {p.label} (pid {p.pid}) ignored SIGTERM: killing it", file=sys.stderr)
                    p.popen.kill()
                    p.popen.wait()
                    break
            p.close_log()
        if patient and group:
            time.sleep(0.2)  # its last event (recorder.finished) through the router before the router stops


class Collector:
    """Raw samples of every rig's streams, kept as bytes by the Zenoh callbacks (decoded at the end,
    so the callbacks only append), plus liveliness and the plants' progress."""

    def __init__(self, rigs: list[str]):
        self.raw: dict[tuple[str, str], list[bytes]] = {}
        self.events: list[bytes] = []
        self.event_rigs: list[str] = []  #: the rig (key) of each of ``events``
        self.alive: set[tuple[str, str]] = set()
        self.gone: list[tuple[str, str]] = []
        self.progress: dict[str, int] = {r: -1 for r in rigs}
        self.final_metrics: dict[str, bytes] = {}
        self.channels: list = []
        self.lock = threading.Lock()
        self.bytes = {"trace": 0, "events": 0}  #: raw payload bytes kept
        self.limit = {"trace": MAX_TRACE_BYTES, "events": MAX_EVENT_BYTES}
        self.dropped: dict[str, int] = {}  #: "<rig>/<stream>" -> samples not kept (bound reached, oversized)

    def drain(self) -> None:
        """Move what the channels hold into the raw lists (within the byte bounds: what does not fit,
        or is larger than its stream's decoder accepts, is dropped and counted); update progress and
        final metrics."""
        from twotank_msgs.codec import MAX_BYTES_OF, BadMessage, Decoder

        for rig, stream, sub in self.channels:
            lst = self.events if stream == "events" else self.raw.setdefault((rig, stream), [])
            pool = "events" if stream == "events" else "trace"
            cap, limit = MAX_BYTES_OF[stream], self.limit[pool]
            got, lost = [], 0
            while True:
                smp = sub.try_recv()
                if smp is None:
                    break
                b = smp.payload.to_bytes()
                if len(b) > cap or self.bytes[pool] + len(b) > limit:
                    lost += 1
                    continue
                self.bytes[pool] += len(b)
                got.append(b)
            if lost:
                self.dropped[f"{rig}/{stream}"] = self.dropped.get(f"{rig}/{stream}", 0) + lost
            if not got:
                continue
            lst.extend(got)
            if stream == "events":
                self.event_rigs.extend([rig] * len(got))
            try:
                if stream == "levels":
                    self.progress[rig] = max(self.progress[rig], max(Decoder("levels").decode(b).seq for b in got[-3:]))
                elif stream == "metrics":
                    dec = Decoder("metrics")
                    for b in got:
                        if dec.decode(b).final:
                            self.final_metrics[rig] = b
            except BadMessage:
                pass

    def on_stream(self, rig: str, stream: str):
        lst = self.raw.setdefault((rig, stream), [])
        append = lst.append
        if stream == "levels":
            from twotank_msgs.codec import Decoder

            dec = Decoder("levels")
            prog = self.progress

            def cb(sample, _a=append, _d=dec, _r=rig):
                b = sample.payload.to_bytes()
                _a(b)
                try:
                    s = _d.decode(b).seq
                    if s > prog[_r]:
                        prog[_r] = s
                except ValueError:
                    pass
            return cb
        if stream == "metrics":
            from twotank_msgs.codec import Decoder

            dec = Decoder("metrics")

            def cbm(sample, _a=append, _d=dec, _r=rig):
                b = sample.payload.to_bytes()
                _a(b)
                try:
                    if _d.decode(b).final:
                        self.final_metrics[_r] = b
                except ValueError:
                    pass
            return cbm
        return lambda sample, _a=append: _a(sample.payload.to_bytes())

    def on_alive(self, sample):
        import zenoh

        from twotank_msgs import keys

        try:
            rig, _, name = keys.parse(str(sample.key_expr))
        except ValueError:
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add((rig, name))
            else:
                self.alive.discard((rig, name))
                self.gone.append((rig, name))


class Progress:
    """A progress line on stderr: sim time, × real time, ETA (redrawn on a tty, plain lines else)."""

    def __init__(self, total_s: float, stream=sys.stderr):
        self.total, self.stream = total_s, stream
        self.tty = stream.isatty()
        self.t0 = time.monotonic()
        self.last_plain = -1.0

    def update(self, sim_s: float, final: bool = False) -> None:
        wall = time.monotonic() - self.t0
        rate = sim_s / wall if wall > 0 else 0.0
        eta = (self.total - sim_s) / rate if rate > 0 else float("inf")
        frac = min(1.0, sim_s / self.total) if self.total > 0 else 1.0
        text = f"sim {sim_s:8.1f} / {self.total:g} s  {rate:7.1f}x real time  ETA {eta:5.1f} s" if eta != float("inf") \
            else f"sim {sim_s:8.1f} / {self.total:g} s  (starting)"
        if self.tty:
            bar = "#" * int(frac * 30)
            self.stream.write(f"\r[{bar:<30}] {text}" + ("\n" if final else ""))
            self.stream.flush()
        elif final or frac - self.last_plain >= 0.1:
            self.last_plain = frac
            self.stream.write(f"twotank run: {frac * 100:5.1f}%  {text}\n")
            self.stream.flush()


def _decode_all(raw: list[bytes], stream: str) -> list:
    from twotank_msgs.codec import BadMessage, Decoder

    dec, out = Decoder(stream), []
    for b in raw:
        try:
            out.append(dec.decode(b))
        except BadMessage:
            pass
    return out


def build_trace(col: Collector, rig: str, n: int, controller: str | None = None):
    """(RunResult-like arrays, missing, commands) from the collected samples of ``rig``: t, h1, h2,
    r over k = 0..N; u over k = 0..N-1, what the plant applied over [t_k, t_k+1) (``u_applied`` of
    levels k+1); internals, and in ``commands["u_cmd"]`` the commands of ``controller`` (the rig's
    controller agent: a pump message's ``source``), over k = 0..N-1 (by seq; the last copy of a seq
    wins). ``commands``: {"u_cmd", "source", "by_source" (count per source), "unexpected" (commands
    from any other source: counted, never taken as the law's output)}."""
    from agents.simulate import RunResult

    lv = {m.seq: m for m in _decode_all(col.raw.get((rig, "levels"), []), "levels")}
    rf = {m.seq: m for m in _decode_all(col.raw.get((rig, "reference"), []), "reference")}
    pumps = _decode_all(col.raw.get((rig, "pump"), []), "pump")
    by_source: dict[str, int] = {}
    for m in pumps:
        by_source[m.source] = by_source.get(m.source, 0) + 1
    pu = {m.seq: m for m in pumps if controller is None or m.source == controller}
    ct = {m.seq: m for m in _decode_all(col.raw.get((rig, "controller"), []), "controller")}
    missing = {"levels": [k for k in range(n + 1) if k not in lv], "reference": [k for k in range(n + 1) if k not in rf],
               "pump": [k for k in range(n) if k not in pu]}
    nan = float("nan")
    t = np.array([lv[k].t if k in lv else k * 0.0 + nan for k in range(n + 1)])
    h1 = np.array([lv[k].h1 if k in lv else nan for k in range(n + 1)])
    h2 = np.array([lv[k].h2 if k in lv else nan for k in range(n + 1)])
    r = np.array([rf[k].r if k in rf else nan for k in range(n + 1)])
    u = np.array([lv[k + 1].u_applied if k + 1 in lv else nan for k in range(n)])
    u_cmd = np.array([pu[k].u if k in pu else nan for k in range(n)])
    commands = {"u_cmd": u_cmd, "source": controller or "", "by_source": by_source,
                "unexpected": sum(c for s, c in by_source.items() if controller is not None and s != controller)}
    law = next(iter(ct.values())).law if ct else ""
    names = list(ct[0].internals) if 0 in ct else (list(next(iter(ct.values())).internals) if ct else [])
    internals = {nm: np.array([ct[k].internals.get(nm, nan) if k in ct else nan for k in range(n)]) for nm in names}
    return RunResult(scenario="", law=law, t=t, h1=h1, h2=h2, r=r, u=u, internals=internals), missing, commands


def agent_argv(loaded: Loaded, entry, connect: list[str], listen: list[str], overrides: list[str],
               mode: str | None) -> list[str]:
    argv = [sys.executable, "-m", "agents.cli", "agent", entry.kind, "--config", str(Path(loaded.path).resolve()),
            "--rig", entry.rig, "--name", entry.name]
    for ep in connect:
        argv += ["--connect", ep]
    for ep in listen:
        argv += ["--listen", ep]
    if mode:
        argv += ["--mode", mode]
    for s in overrides:
        argv += ["--set", s]
    if entry.spec.clock or entry.spec.wait_for_launcher:
        # the plant side (sim plant or rig bridge) is the clock: it starts once the launcher's
        # trace listens; so does the scheduler's first window (the trace has every reference)
        argv += ["--wait-for", LAUNCHER]
    return argv


def _write_events(path: Path, raw: list[bytes]) -> None:
    with open(path, "wb") as f:
        for ev in _decode_all(list(raw), "events"):
            f.write(msgspec.json.encode(ev) + b"\n")


def _host_of(entry) -> str:
    """The deploy file's ``host`` of an agent entry ("" if its table names none)."""
    return getattr(entry.config, "host", "")


def _grace(seconds: float) -> None:
    time.sleep(seconds)


def event_counts(raw: list[bytes]) -> dict[str, dict[str, int]]:
    """Per event kind: how many were published, and how many their sources suppressed (the
    ``suppressed`` counts of the per-kind rate limit, agents.runtime.events)."""
    out: dict[str, dict[str, int]] = {}
    for ev in _decode_all(list(raw), "events"):
        c = out.setdefault(ev.kind, {"published": 0, "suppressed": 0})
        c["published"] += 1
        s = ev.data.get("suppressed", 0)
        c["suppressed"] += s if isinstance(s, int) and not isinstance(s, bool) else 0
    return dict(sorted(out.items()))


def recording_files(out: Path, since: float) -> dict[str, bool]:
    """The .rrd / .mcap files the run's recorders wrote under ``out`` (modified after ``since``,
    a time.time()), and whether each has its footer."""
    from agents.recorder.recover import mcap_complete, rrd_complete

    files = {}
    for f in sorted(out.glob("*.rrd")) + sorted(out.glob("*.mcap")):
        try:
            if f.stat().st_mtime < since:
                continue
        except OSError:
            continue
        files[f.name] = rrd_complete(f) if f.suffix == ".rrd" else mcap_complete(f)
    return files


def captured_prefix(res, n: int) -> int:
    """How many samples k = 0.. have their levels k and k+1 and reference k in the trace: the span
    metrics can be computed over (n for a complete run)."""
    ok = np.isfinite(res.h1[1:n + 1]) & np.isfinite(res.h1[:n]) & np.isfinite(res.r[:n]) & np.isfinite(res.u[:n])
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if bad.size else n


def rig_events(col: Collector, kind: str) -> list[tuple[str, Any]]:
    """(rig, Event) of every collected event of ``kind``, in arrival order."""
    from twotank_msgs.codec import BadMessage, Decoder

    dec, out = Decoder("events"), []
    for rig, b in zip(col.event_rigs, col.events):
        try:
            ev = dec.decode(b)
        except BadMessage:
            continue
        if ev.kind == kind:
            out.append((rig, ev))
    return out


def marked_times(scen, col: Collector, rig: str, res, m: int, metrics):
    """(metrics, windows): the disturbance windows of ``rig`` from its operator's marks
    (:mod:`agents.metrics.marks`) and, when any disturbance was marked, the metrics computed again
    from the trace's captured prefix (samples 0..m-1) with them; else ``metrics`` as they were."""
    from agents.metrics import marks

    wins = marks.windows(scen.disturbances, _decode_all(col.raw.get((rig, "operator"), []), "operator"))
    if marks.any_marked(wins) and m >= 2:
        metrics = marks.metrics_with_windows(scen, wins, res.t[:m], res.h1[:m], res.h2[:m], res.r[:m], res.u[:m])
        used = ", ".join(f"#{w.index} {w.t_start_s:g}-{w.t_end_s:g} s (scheduled {w.scheduled_t_start_s:g})"
                         for w in wins if w.time_source == marks.MARKED)
        print(f"twotank run: rig {rig}: disturbance metrics from the operator's marks: {used}", file=sys.stderr)
    return metrics, wins


def _times_of(wins) -> str:
    marked = sum(w.time_source == "marked" for w in wins)
    return "none" if not wins else "marked" if marked == len(wins) else "scheduled" if not marked else "partly marked"


def write_outputs(loaded: Loaded, col: Collector, out: Path, status: str, wall: float, since: float,
                  manifest: dict | None = None) -> None:
    """DIR/summary.json and DIR/<rig>.npz from what was collected, whatever the end (``status``).
    Metrics: the final ones of the rig's metrics agent when the run completed, else computed from
    the captured prefix of the trace (samples 0..m-1 with their levels and reference); computed
    from the trace with the operator-marked disturbance times when any was marked (each
    disturbance says which times it used: ``time_source``). ``manifest``: the run's
    (:mod:`agents.runtime.manifest`), with the firmware the boards reported."""
    from agents.metrics.marks import annotate
    from agents.runtime.manifest import firmware_of, with_firmware
    from agents.simulate import compute_metrics, save_trace
    from agents.summary import build_run_entry, write_summary
    from twotank_msgs.codec import Decoder
    from twotank_msgs.messages import Metrics

    dep, rigs = loaded.deploy, [r.name for r in loaded.deploy.rigs]
    entries, captured = [], {}
    for rig in rigs:
        scen = loaded.scenarios[rig]
        n = scen.n_samples
        ctrl = loaded.find_kind(rig, "controller")
        res, missing, commands = build_trace(col, rig, n, ctrl.name if ctrl else None)
        res.scenario = scen.name
        res.law = res.law or (getattr(ctrl.config, "law", "") if ctrl else "")
        m = captured_prefix(res, n)
        captured[rig] = {"samples": int(np.isfinite(res.h1).sum()), "complete_span": m,
                         "t_s": m * scen.ts_s, "commands_by_source": commands["by_source"],
                         "unexpected_commands": commands["unexpected"]}
        lost = {k: len(v) for k, v in missing.items() if v}
        if lost and status == "completed":
            print(f"twotank run: rig {rig}: samples missing from the trace: {lost}", file=sys.stderr)
        if commands["unexpected"]:
            print(f"twotank run: rig {rig}: {commands['unexpected']} pump command(s) from other sources than "
                  f"{commands['source']!r} ({commands['by_source']}): counted, not in the trace", file=sys.stderr)
        save_trace(out / f"{rig}.npz", res, extra={"u_cmd": commands["u_cmd"], "status": np.array(status),
                                                    "complete_span": np.array(m)})
        metrics = None
        if rig in col.final_metrics and status == "completed":
            metrics = Decoder("metrics").decode(col.final_metrics[rig])
            if metrics.from_seq:  # a metrics agent that joined mid-run: the trace has it all
                print(f"twotank run: rig {rig}: the metrics agent's figures start at sample "
                      f"{metrics.from_seq} (partial); the summary's are computed from the trace", file=sys.stderr)
                metrics = None
        elif status == "completed" and loaded.find_kind(rig, "metrics") is not None:
            print(f"twotank run: rig {rig}: no final metrics from its metrics agent within "
                  f"{FINAL_METRICS_WAIT_S:g} s of the last sample; the summary's are computed from the trace",
                  file=sys.stderr)
        if metrics is None:
            metrics = Metrics(t=m * scen.ts_s, seq=m) if m < 2 else \
                compute_metrics(scen, res.t[:m], res.h1[:m], res.h2[:m], res.r[:m], res.u[:m])
        metrics, wins = marked_times(scen, col, rig, res, m, metrics)
        last = max(0, min(m, n))
        entry = build_run_entry(rig, res.law, res.h1[last], res.h2[last], metrics, wall_s=wall,
                                real_time_factor=m * scen.ts_s / wall if wall > 0 else None,
                                status=status, unexpected_commands=commands["unexpected"],
                                disturbance_times=_times_of(wins))
        entry["metrics"]["disturbances"] = annotate(entry["metrics"].get("disturbances") or [], wins)
        entries.append(entry)
    files = recording_files(out, since)
    if any(not ok for ok in files.values()):
        bad = ", ".join(f for f, ok in files.items() if not ok)
        stem = next(iter(files)).rsplit(".", 1)[0]
        print(f"\ntwotank run: *** THE RECORDING IS INCOMPLETE: {bad} has no footer (its recorder was "
              f"killed or failed). Rebuild it up to its last flush with:\n    twotank export {out} "
              f"--rrd {out / (stem + '.recovered.rrd')} --mcap {out / (stem + '.recovered.mcap')}\n",
              file=sys.stderr)
    first = loaded.scenarios[rigs[0]]
    write_summary(out, first.name, entries, status=status, duration_s=first.duration_s, ts_s=first.ts_s,
                  substeps=first.substeps, source="twotank run", deploy=str(loaded.path), mode=dep.mode,
                  captured=captured, recording={"files": files, "complete": all(files.values())},
                  events=event_counts(col.events), trace_dropped=col.dropped,
                  **({"manifest": with_firmware(manifest, firmware_of(rig_events(col, "serial.connected")))}
                     if manifest is not None else {}))
    total = max(loaded.scenarios[r].n_samples * loaded.scenarios[r].ts_s for r in rigs)
    if status == "completed":
        on_rig = [r for r in rigs if loaded.find_kind(r, "rig") is not None]
        what = ("simulated" if not on_rig else
                f"run on the rig{'s' if len(on_rig) > 1 else ''} ({', '.join(on_rig)})" if len(on_rig) == len(rigs)
                else f"run (on the rig: {', '.join(on_rig)}; simulated: "
                     f"{', '.join(r for r in rigs if r not in on_rig)})")
        print(f"twotank run: {total:g} s {what} in {wall:.2f} s ({total / wall if wall > 0 else 0:.1f}x real "
              f"time); wrote {out / 'summary.json'}, {', '.join(f'{r}.npz' for r in rigs)}, events.jsonl",
              file=sys.stderr)
    else:
        print(f"twotank run: {status}; wrote what was captured: {out / 'summary.json'}, "
              f"{', '.join(f'{r}.npz' for r in rigs)}, events.jsonl", file=sys.stderr)


def run(loaded: Loaded, overrides: list[str], out: Path, *, progress: bool = True, host: str | None = None,
        operator: str = "", notes: list[str] | tuple[str, ...] = (), command: list[str] | None = None) -> int:
    import zenoh

    from agents.runtime.session import open_session, place_threads, run_rate_limits
    from twotank_msgs import keys
    from twotank_msgs.keys import Stream

    dep = loaded.deploy
    out = Path(out).resolve()  # the caller's working directory: the agents run from the install root
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    t_started = time.time() - 1.0
    manifest = build_manifest(loaded, overrides=overrides, operator=operator, notes=notes, started=t_started + 1.0,
                              command=command, host=host)
    manifest_path = write_manifest(out / "manifest.json", manifest)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONUNBUFFERED"] = "1"
    procs: list[Proc] = []
    agent_procs: dict[tuple[str, str], Proc] = {}
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    session = None
    decls: list[Any] = []
    rigs = [r.name for r in dep.rigs]
    col = Collector(rigs)
    rc = 1
    status = "aborted: the launcher failed"  # what summary.json says, whatever the end
    t_run: float | None = None
    n_of = {r: loaded.scenarios[r].n_samples for r in rigs}
    ts_of = {r: loaded.scenarios[r].ts_s for r in rigs}

    def lost_at(rig: str, name: str) -> str:
        try:
            col.drain()  # the rig's progress as of now
        except Exception:
            pass
        k = max(col.progress.get(rig, 0), 0)
        who = name if len(rigs) == 1 else f"{rig}/{name}"
        return f"aborted: {who} lost at t = {k * ts_of[rig]:.1f} s"

    try:
        # -- the Zenoh layout ------------------------------------------------------------------
        peer = dep.zenoh.mode == "peer"
        agent_listen: dict[tuple[str, str], list[str]] = {}
        own_listen: list[str] = []
        if peer:
            for a in loaded.agents:
                agent_listen[(a.rig, a.name)] = [f"tcp/127.0.0.1:{free_port()}"]
            everyone = [ep for eps in agent_listen.values() for ep in eps]
            # The launcher listens too, before any agent starts: each agent's first connect reaches
            # it at once (dialing agents that are still starting would wait on connect retries, and
            # samples published meanwhile would be missing from the trace).
            own_listen = [f"tcp/127.0.0.1:{free_port()}"]
            connect_of = {key: [ep for ep in everyone if ep not in agent_listen[key]] + own_listen
                          for key in agent_listen}
            own_connect = []
        else:
            if dep.router.start:
                listen = [resolve_endpoint(ep) for ep in dep.router.listen]
                argv = [sys.executable, "-m", "agents.cli", "router"] + [x for ep in listen for x in ("--listen", ep)]
                if dep.zenoh.cpu_placement and dep.mode == "lockstep":
                    argv.append("--cpu-placement")
                for name, hz in run_rate_limits(dep.mode, dep.router.pump_rate_limit_hz).items():
                    argv += ["--rate-limit", f"{name}={hz:g}"]
                if dep.router.config:
                    argv += ["--config", str((Path(loaded.path).parent / dep.router.config).resolve())]
                router = Proc("router", argv, out / "logs" / "router.log", env, stop_phase=STOP_ROUTER)
                procs.append(router)
                if not wait_listening(router, dep.lockstep.start_timeout_s, stop):
                    if stop.is_set():
                        print("twotank run: interrupted while starting", file=sys.stderr)
                        status = "interrupted"
                        return 130
                    status = "aborted: the router did not start"
                    code = router.poll()
                    print(f"twotank run: the router {'exited with code %s' % code if code is not None else 'did not listen'}"
                          f" {'before listening' if code is not None else f'after {dep.lockstep.start_timeout_s} s'}; "
                          f"its log ({router.log_path}):\n{router.tail()}", file=sys.stderr)
                    return 1
                connect = [connectable(ep) for ep in listen]
            else:
                connect = list(dep.zenoh.connect)
                if not connect:
                    raise ConfigError(f"{loaded.path}: router.start is false but zenoh.connect is empty")
            connect_of = {(a.rig, a.name): connect for a in loaded.agents}
            own_connect = connect
        if dep.zenoh.cpu_placement and dep.mode == "lockstep":  # the trace is a listener: off the critical path's core
            place_threads("listener", own_connect + own_listen + [ep for eps in agent_listen.values() for ep in eps])
        session = open_session(dep.zenoh, mode="peer" if peer else "client", connect=own_connect,
                               listen=own_listen if peer else None, connect_timeout_ms=-1 if peer else 15000)
        # The trace waits in Zenoh FIFO channels (no Python work per sample: the launcher takes no
        # CPU from the agents on the critical path) and is drained every 50 ms by the loop below.
        for rig in rigs:
            for s in (Stream.LEVELS, Stream.REFERENCE, Stream.PUMP, Stream.CONTROLLER, Stream.METRICS, Stream.EVENTS,
                      Stream.OPERATOR):
                sub = session.declare_subscriber(keys.stream(rig, s), zenoh.handlers.FifoChannel(1_000_000))
                decls.append(sub)
                col.channels.append((rig, s.value, sub))
        decls.append(session.liveliness().declare_subscriber(keys.alive_all("*"), col.on_alive, history=True))
        for rig in rigs:
            decls.append(session.liveliness().declare_token(keys.alive(rig, LAUNCHER)))

        # -- the agents --------------------------------------------------------------------------
        entries_of = {(a.rig, a.name): a for a in loaded.agents}
        restarts: dict[tuple[str, str], int] = {}

        def spawn(a) -> Proc:
            key = (a.rig, a.name)
            argv = agent_argv(loaded, a, connect_of[key], agent_listen.get(key, []), overrides,
                              "peer" if peer else None)
            if a.spec.outputs:  # e.g. the recorder: its .rrd/.mcap go next to summary.json
                argv += ["--out", str(out.resolve())]  # absolute: whatever the agent's working directory
                argv += ["--manifest", str(manifest_path)]  # what was run, into the recording
            n = restarts.get(key, 0)
            log = out / "logs" / (f"{a.rig}.{a.name}.log" if n == 0 else f"{a.rig}.{a.name}.{n}.log")
            p = Proc(f"agent {a.rig}/{a.name} ({a.kind})", argv, log, env,
                     stop_phase=STOP_RECORDER if a.spec.stops_last else STOP_AGENT)
            procs.append(p)
            agent_procs[key] = p
            return p

        local = [a for a in loaded.agents if host is None or _host_of(a) == host]
        if host is not None:  # a lab across hosts: this host's agents, the others are someone else's
            remote = [f"{a.rig}/{a.name} ({_host_of(a) or 'no host'})" for a in loaded.agents if a not in local]
            print(f"twotank run: host {host!r}: starting {', '.join(f'{a.rig}/{a.name}' for a in local) or 'no agent'}"
                  f"; supervising {', '.join(remote) or 'no other agent'}", file=sys.stderr)
        for a in local:
            spawn(a)

        def dead() -> Proc | None:
            return next((p for p in procs if p.poll() is not None), None)

        want = {(a.rig, a.name) for a in loaded.agents}  # local and remote: every token
        deadline = time.monotonic() + dep.lockstep.start_timeout_s
        while not want <= col.alive:
            if stop.is_set():
                print("twotank run: interrupted while starting", file=sys.stderr)
                status = "interrupted"
                return 130
            d = dead()
            if d is not None:
                print(f"twotank run: {d.label} exited with code {d.poll()} before coming up; its log "
                      f"({d.log_path}):\n{d.tail()}", file=sys.stderr)
                status = f"aborted: {d.label} exited with code {d.poll()} before coming up"
                return 1
            if time.monotonic() > deadline:
                missing = ", ".join(f"{r}/{n}" for r, n in sorted(want - col.alive))
                status = f"aborted: {missing} not up after {dep.lockstep.start_timeout_s} s"
                print(f"twotank run: agent(s) {missing} not up after {dep.lockstep.start_timeout_s} s "
                      f"(no liveliness token); logs in {out / 'logs'}", file=sys.stderr)
                return 1
            time.sleep(0.01)
        print(f"twotank run: {len(want)} agents up on {len(rigs)} rig(s) "
              f"({'peer links' if peer else 'via ' + ', '.join(own_connect)}); {dep.mode}", file=sys.stderr)

        # -- the run ---------------------------------------------------------------------------
        metrics_rigs = {a.rig for a in loaded.agents if a.spec.final_metrics}
        total = max(n_of[r] * ts_of[r] for r in rigs)
        bar = Progress(total) if progress else None
        t_run = time.monotonic()
        last_prog, last_change = None, time.monotonic()
        all_in_at: float | None = None  # when every rig's last sample was in
        stall_s = dep.stall_s or (dep.lockstep.timeout_s * 3 + 10.0 if dep.mode == "lockstep" else
                                  max(STALL_REALTIME_S, STALL_REALTIME_SAMPLES * max(ts_of.values())))
        n_gone = 0
        pending: dict[tuple[str, str], tuple[float, int]] = {}  # agent -> (restart at, exit code)
        pubs: dict[str, Any] = {}

        def event_pub(rig: str):
            if rig not in pubs:
                pubs[rig] = session.declare_publisher(keys.stream(rig, Stream.EVENTS))
                decls.append(pubs[rig])
            return pubs[rig]

        from twotank_msgs.codec import encode
        from twotank_msgs.messages import Event

        # After a death, the plants get a few periods to act on it (pump 0, events) before the stop.
        grace_s = max(1.0, 5 * max(ts_of.values()))
        while True:
            if stop.is_set():
                print("\ntwotank run: interrupted", file=sys.stderr)
                status = "interrupted"
                return 130
            with col.lock:
                gone = col.gone[n_gone:]
                n_gone = len(col.gone)
            for rig, name in gone:
                if host is not None and (rig, name) in entries_of and (
                        (rig, name) not in agent_procs or agent_procs[(rig, name)].poll() is None):
                    # Across hosts a lost token is a cable or a router as often as a dead agent: the
                    # plant side's safety acts on it; the run ends only if the clock stalls (below).
                    print(f"\ntwotank run: agent {rig}/{name} (host {_host_of(entries_of[(rig, name)])!r}) went away "
                          f"(liveliness token lost); the run goes on", file=sys.stderr)
                    continue
                if (rig, name) in agent_procs and entries_of[(rig, name)].restart == "never":
                    p = agent_procs[(rig, name)]
                    time.sleep(0.2)  # let the exit code land
                    code = p.poll()
                    print(f"\ntwotank run: agent {rig}/{name} went away (liveliness token lost"
                          f"{'' if code is None else f', exit code {code}'}); stopping everything. "
                          f"Log ({p.log_path}):\n{p.tail()}", file=sys.stderr)
                    status = lost_at(rig, name)
                    _grace(grace_s)
                    return 1
            now = time.monotonic()
            for key, p in list(agent_procs.items()):  # restart = "on-failure": a failed agent comes back
                code = p.poll()
                if code is None or code == 0 or entries_of[key].restart != "on-failure" or key in pending:
                    continue
                n = restarts.get(key, 0)
                if n >= MAX_RESTARTS:
                    print(f"\ntwotank run: {p.label} failed again (exit code {code}) after {n} restarts: giving up",
                          file=sys.stderr)
                    continue  # dead() below ends the run
                procs.remove(p)
                p.close_log()
                pending[key] = (now + RESTART_BACKOFF_S * 2 ** n, code)
                print(f"\ntwotank run: {p.label} died (exit code {code}); restarting it in "
                      f"{RESTART_BACKOFF_S * 2 ** n:g} s (restart {n + 1} of {MAX_RESTARTS})", file=sys.stderr)
            for key, (at, code) in list(pending.items()):
                if now < at:
                    continue
                del pending[key]
                restarts[key] = restarts.get(key, 0) + 1
                p = spawn(entries_of[key])
                rig = key[0]
                k = max(col.progress.get(rig, 0), 0)
                msg = (f"agent {rig}/{key[1]} restarted (restart {restarts[key]} of {MAX_RESTARTS}, "
                       f"it exited with code {code}); log {p.log_path.name}")
                print(f"twotank run: {msg}", file=sys.stderr)
                try:
                    event_pub(rig).put(encode(Event(t=k * ts_of[rig], seq=k, source=LAUNCHER, kind="agent.restarted",
                                                    severity="warning", message=msg,
                                                    data={"agent": key[1], "restarts": restarts[key], "exit_code": code})))
                except Exception as e:  # e.g. a router whose ACL does not let the operator role put events
                    print(f"twotank run: could not publish agent.restarted: {e}", file=sys.stderr)
            d = dead()
            if d is not None:
                print(f"\ntwotank run: {d.label} died (exit code {d.poll()}); stopping everything. "
                      f"Log ({d.log_path}):\n{d.tail()}", file=sys.stderr)
                who = next(((r, nm) for (r, nm), q in agent_procs.items() if q is d), None)
                status = lost_at(*who) if who else f"aborted: {d.label} died"
                _grace(grace_s)
                return 1
            col.drain()
            prog = dict(col.progress)
            all_in = all(prog[r] >= n_of[r] for r in rigs)
            if all_in and all_in_at is None:
                all_in_at = time.monotonic()
            # The metrics agents' final figures normally follow the last sample at once; one that
            # missed samples (a realtime link or router lost) may never send them: the trace has it all.
            done = all_in and (metrics_rigs <= set(col.final_metrics)
                               or time.monotonic() - all_in_at > FINAL_METRICS_WAIT_S)
            sim = min(max(prog[r], 0) * ts_of[r] for r in rigs)
            if bar:
                bar.update(sim, final=done)
            if done:
                break
            if prog != last_prog:
                last_prog, last_change = prog, time.monotonic()
            elif time.monotonic() - last_change > stall_s:
                print(f"\ntwotank run: no progress for {stall_s:g} s (samples reached: {prog}); stopping",
                      file=sys.stderr)
                status = f"aborted: stalled at t = {sim:.1f} s (no progress for {stall_s:g} s)"
                return 1
            time.sleep(0.05)
        status = "completed"
        rc = 0
        return 0
    except ConfigError as e:
        print(f"twotank run: {e}", file=sys.stderr)
        status = f"aborted: {e}"
        return 2
    finally:
        wall = time.monotonic() - t_run if t_run is not None else 0.0
        stop_all(procs)
        procs.clear()
        try:
            time.sleep(0.05)
            col.drain()
        except Exception:
            pass
        try:  # every end: the summary, the traces (what was captured) and the state of the recording
            write_outputs(loaded, col, out, status, wall, t_started, manifest)
        except Exception as e:  # never lose events.jsonl to a failing summary
            import traceback

            print(f"twotank run: could not write the summary: {e}\n{traceback.format_exc()}", file=sys.stderr)
        _write_events(out / "events.jsonl", col.events)  # also after a failure: what happened
        for d in decls:
            try:
                d.undeclare()
            except Exception:
                pass
        if session is not None:
            session.close()
        for s, h in old.items():
            signal.signal(s, h)
        _ = rc


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="twotank run",
        description="Start a router and every agent of a deploy file (each its own process), run the "
                    "scenario to its end, write DIR/summary.json (as twotank simulate does), DIR/<rig>.npz "
                    "and DIR/events.jsonl.")
    ap.add_argument("deploy", metavar="DEPLOY.toml", help="a deploy file (deploy/*.toml)")
    ap.add_argument("--out", metavar="DIR", help="output directory (default runs/<deploy>-<timestamp>/)")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                    help="override a deploy field (mode=realtime, rigs.0.agents.controller.law=\"bc\") or, "
                         "for any other key, a scenario field (duration_s=20); repeatable")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--host", metavar="HOST", default=None,
                    help="a lab across hosts: start only the agents whose `host` is HOST and supervise every "
                         "agent of the deploy file (tokens, trace, summary.json); default: start them all here")
    ap.add_argument("--no-table", action="store_true", help="do not print the comparison table at the end")
    ap.add_argument("--operator", metavar="NAME", default=default_operator(),
                    help="who runs it, in the run's manifest (default: $USER, else the login name)")
    ap.add_argument("--note", action="append", default=[], dest="notes", metavar="TEXT",
                    help="a note for the run's manifest (what, why, what was special); repeatable")
    args = ap.parse_args(argv)
    from agents.scenario import absolute_file_overrides

    # model files given on the command line are relative to this directory; the agents run elsewhere
    args.overrides = absolute_file_overrides(args.overrides)
    try:
        not_a_scenario(args.deploy)
        loaded = load_deploy(args.deploy, args.overrides)
        if args.out:
            check_out_dir(Path(args.out))
    except ConfigError as e:
        print(f"twotank run: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else default_out_dir(Path(args.deploy).stem)
    rc = run(loaded, args.overrides, out, progress=not args.no_progress, host=args.host, operator=args.operator,
             notes=args.notes, command=["twotank", "run", *argv])
    if rc == 0 and not args.no_table and (out / "summary.json").is_file():
        from agents.summary import format_table, read_summary

        print(format_table(read_summary(out / "summary.json")))
    return rc


def default_operator() -> str:
    """$USER, else the login name of the process (``getpass``), else "unknown"."""
    import getpass

    try:
        return os.environ.get("USER") or getpass.getuser()
    except (OSError, KeyError):
        return "unknown"


def not_a_scenario(path: str) -> None:
    """ConfigError saying so when ``path`` is a scenario file (what ``twotank simulate`` takes), not
    a deploy file: it has a scenario's fields and no ``rigs``."""
    from agents.runtime.config import read_toml

    doc = read_toml(path)
    if "rigs" not in doc and ({"reference", "plant", "controllers"} & set(doc) or "name" in doc):
        raise ConfigError(f"{path} is a scenario file, not a deploy file: run it in one process with "
                          f"`twotank simulate {path}`, or distributed with a deploy file that names it "
                          f"(scenario = \"{Path(path).stem}\"; e.g. deploy/paper-nominal.toml)")


def check_out_dir(out: Path) -> None:
    """ConfigError when ``--out`` already holds files: a second run would mix its files with the
    first's (recordings get .1 names, the summary is overwritten). An empty directory is fine."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        held = sorted(p.name for p in out.iterdir())[:4]
        raise ConfigError(f"--out {out} is not empty (it holds {', '.join(held)}{', ...' if len(held) == 4 else ''}): "
                          f"give a new directory, or leave --out out for a fresh runs/<deploy>-<time>/")
