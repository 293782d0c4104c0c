"""The rig bridge (``twotank agent rig``): the real rig over serial, on the bus as the sim plant is.

It opens the board's port (pyserial), speaks deploy/arduino/PROTOCOL.md, converts each board sample
to levels with the calibration (:mod:`agents.rig.calibration`) and publishes ``levels`` with the
sim plant's messages and keys; it writes the ``pump`` commands with the sim plant's safety
(:mod:`agents.plant.safety`: clamp, NaN, watchdog, controller token, overflow interlock).

The board is the clock: one ``levels`` per board sample, ``seq`` = board seq re-based so the run
starts at 0, ``t`` = seq·Ts. The cable may go: the bridge publishes ``serial.lost``, the pump is
off (the board's watchdog stops it; the bridge's safety holds 0 when the board comes back), it
retries every ``reconnect_s`` and resumes with ``serial.connected``; experiment time keeps running
(re-anchored on the wall clock if the board rebooted). Corrupted, truncated, out-of-order frames
are dropped and counted (``serial.stats`` events), never acted on.

Threads: a reader thread owns the port's lifecycle (open, handshake, read, reconnect) and hands
frames to the agent's inbox; the agent's thread does everything else and writes pump frames.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import serial
from msgspec import Meta

from agents.plant.agent import percentiles, rules_of
from agents.plant.presence import Presence
from agents.plant.safety import Safety
from agents.rig import protocol as proto
from agents.rig.calibration import Calibration, level_cm
from agents.rig.boardsim import BoardSimConfig
from agents.rig.emulator import EmulatorConfig
from agents.runtime.config import ConfigError, decode, read_toml
from twotank_msgs.codec import BadMessage, Decoder, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Levels

_Cfg = dict(frozen=True, forbid_unknown_fields=True)
LEVEL_MIN_CM, LEVEL_MAX_CM = -10.0, 200.0  # the wire bounds of twotank_msgs Level


class RigFile(msgspec.Struct, **_Cfg):
    """A rig file (deploy/rig/*.toml): one physical rig's port, link and calibration.

    port, baud: the board's serial port. calibration: gain/offset per sensor (``twotank calibrate``
    writes it). board_watchdog_ms: the board's pump watchdog, set at each connection.
    hello_timeout_s: wait for the board's hello after opening (a Mega with auto-reset boots in
    ~1.5 s). reconnect_s: retry period while the port is away. stats_period_s: how often the
    protocol counters are published (event ``serial.stats``).
    emulator: the emulated rig behind this file (``twotank emulate-rig --config``); ignored here.
    boardsim: the simulated board behind this file (``twotank emulate-rig --firmware``); ignored here.
    """

    port: str = "/dev/ttyACM0"
    baud: Annotated[int, Meta(ge=1200, le=4_000_000)] = 115200
    description: str = ""
    calibration: Calibration = Calibration()
    board_watchdog_ms: Annotated[int, Meta(ge=proto.WATCHDOG_MS[0], le=proto.WATCHDOG_MS[1])] = 500
    hello_timeout_s: Annotated[float, Meta(gt=0.0, le=60.0)] = 3.0
    reconnect_s: Annotated[float, Meta(gt=0.0, le=60.0)] = 0.5
    stats_period_s: Annotated[float, Meta(gt=0.0)] = 30.0
    emulator: EmulatorConfig | None = None
    boardsim: BoardSimConfig | None = None


class RigConfig(msgspec.Struct, **_Cfg):
    """The rig bridge's table in a deploy file (``kind = "rig"``).

    config: the rig file, relative to the deploy file ("" = defaults: /dev/ttyACM0, the paper's
      calibration). port: overrides the rig file's port. wait_for: agents of the rig whose
      liveliness the bridge waits for before sample 0 (None: every other agent of the rig).
    """

    kind: Literal["rig"] = "rig"
    config: str = ""
    port: str = ""
    wait_for: list[str] | None = None
    host: str = ""


def load_rig_file(cfg: RigConfig, deploy_path: str) -> RigFile:
    """The RigFile a bridge entry names (resolved relative to the deploy file), port override applied."""
    rf = RigFile()
    if cfg.config:
        p = Path(cfg.config)
        if not p.is_absolute():
            p = Path(deploy_path).parent / p
        rf = decode(read_toml(p), RigFile, str(p))
    if cfg.port:
        rf = msgspec.structs.replace(rf, port=cfg.port)
    return rf


class Link:
    """The serial link, run by a reader thread: open → handshake (V, wait H, W, T) → read frames
    into ``put`` as ("serial", frame, t_wall) → on loss ("serial_lost", reason, t) → retry.

    ``send(make)`` writes a host frame (``make(seq)`` builds it with the next command seq) if the
    link is up; it returns the write time or None. Thread-safe.
    """

    def __init__(self, rf: RigFile, period_ms: int, put, log):
        self.rf, self.period_ms, self.put, self.log = rf, period_ms, put, log
        self.lock = threading.Lock()
        self.port: serial.Serial | None = None
        self.cmd_seq = 0
        self.parser = proto.Parser(proto.BOARD_FRAMES)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="serial", daemon=True)

    def start(self):
        self.thread.start()

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2.0)
        self._drop_port()

    def send(self, make) -> float | None:
        with self.lock:
            if self.port is None:
                return None
            self.cmd_seq = (self.cmd_seq + 1) % proto.U32
            try:
                self.port.write(proto.encode(make(self.cmd_seq)))
                return time.monotonic()
            except (serial.SerialException, OSError):
                return None  # the reader thread sees the loss and reports it

    def _drop_port(self):
        with self.lock:
            port, self.port = self.port, None
        if port is not None:
            try:
                port.close()
            except Exception:
                pass

    def _open(self) -> tuple[serial.Serial, proto.Hello] | str:
        """Open and handshake; the port and the board's hello, or the reason it failed."""
        try:
            port = serial.Serial(self.rf.port, self.rf.baud, timeout=0.05, write_timeout=0.5)
        except (serial.SerialException, OSError, ValueError) as e:
            return f"cannot open {self.rf.port}: {e}"
        try:
            port.reset_input_buffer()
            self.parser.reset_sequence()
            with self.lock:
                self.cmd_seq = (self.cmd_seq + 1) % proto.U32
                port.write(proto.encode(proto.VersionReq(self.cmd_seq)))
            deadline = time.monotonic() + self.rf.hello_timeout_s
            while time.monotonic() < deadline and not self.stop.is_set():
                for f in self.parser.feed(port.read(256)):
                    if type(f) is proto.Hello:
                        if f.proto != proto.PROTO_VERSION:
                            port.close()
                            return f"board speaks protocol {f.proto}, this bridge {proto.PROTO_VERSION}"
                        self._settings(port)
                        return port, f
            port.close()
            return f"no hello from the board on {self.rf.port} within {self.rf.hello_timeout_s} s"
        except (serial.SerialException, OSError) as e:
            try:
                port.close()
            except Exception:
                pass
            return f"lost {self.rf.port} during the handshake: {e}"

    def _settings(self, port) -> None:
        """Send the session's W and T (after each hello: a board that rebooted is back at its boot
        settings)."""
        with self.lock:
            for make in (lambda s: proto.SetWatchdog(s, self.rf.board_watchdog_ms),
                         lambda s: proto.SetPeriod(s, self.period_ms)):
                self.cmd_seq = (self.cmd_seq + 1) % proto.U32
                port.write(proto.encode(make(self.cmd_seq)))

    def _run(self):
        last_reason = ""
        while not self.stop.is_set():
            got = self._open()
            if isinstance(got, str):
                if got != last_reason:  # one log line per distinct reason, not one per retry
                    self.log.warning("%s; retrying every %.1f s", got, self.rf.reconnect_s)
                    last_reason = got
                self.stop.wait(self.rf.reconnect_s)
                continue
            port, hello = got
            last_reason = ""
            with self.lock:
                self.port = port
            self.put(("serial", hello, time.monotonic()))
            try:
                while not self.stop.is_set():
                    data = port.read(port.in_waiting or 1)
                    if data:
                        now = time.monotonic()
                        for f in self.parser.feed(data):
                            if type(f) is proto.Hello:  # unasked: the board rebooted on the same port
                                self.log.warning("board on %s sent a hello unasked (it rebooted): "
                                                 "sending its settings again", self.rf.port)
                                self._settings(port)
                            self.put(("serial", f, now))
            except (serial.SerialException, OSError, TypeError) as e:
                # TypeError: pyserial on a closed fd during shutdown
                self._drop_port()
                if not self.stop.is_set():
                    self.put(("serial_lost", str(e), time.monotonic()))
                continue
            self._drop_port()


class Bridge:
    """The bridge's logic on the agent's thread: samples → levels, pump → safety → P frames."""

    def __init__(self, agent, rf: RigFile):
        self.agent, self.rf = agent, rf
        sc = agent.scenario
        self.ts_s = sc.ts_s
        self.period_ms = int(round(sc.ts_s * 1000))
        if abs(self.period_ms - sc.ts_s * 1000) > 1e-6 or not proto.PERIOD_MS[0] <= self.period_ms <= proto.PERIOD_MS[1]:
            raise ConfigError(f"ts_s = {sc.ts_s} s: the rig's board samples at whole milliseconds in "
                              f"{proto.PERIOD_MS} ms")
        self.n_last = sc.n_samples
        self.h_max_cm = sc.plant_params().h_max_cm
        self.safety = Safety(rules_of(agent.deploy.safety, sc.ts_s))
        self.cal: Calibration = rf.calibration
        self.hello: proto.Hello | None = None
        self.k = -1  # experiment sample index of the last published sample
        self.seq_offset: int | None = None  # k = board seq + offset (None: anchor on the next sample)
        self.last_board_seq: int | None = None
        self.last_sample_wall = 0.0
        self.u_written: float | None = None
        self.last_status = 0
        self.started = False  # sample 0 published: the experiment runs
        self.ended = False  # end() ran: the last sample is out and the pump is off for good
        self.lat: list[float] = []  # sample received -> pump frame written, s (bench figures)
        self.t_rx = 0.0
        self.dec = Decoder(Stream.PUMP)
        self.pub = agent.publisher(Stream.LEVELS, express=True)

    # -- safety events -----------------------------------------------------------------------
    def _events(self, evs):
        for e in evs:
            self.agent.event(e.kind, e.message, severity=e.severity, seq=max(self.k, 0),
                             t=max(self.k, 0) * self.ts_s, data=e.data)

    def _write_pump(self, u_v: float, t_rx: float | None = None):
        mv = proto.volts_to_mv(u_v, self.hello.pump_max_mv if self.hello else 12000)
        t = self.link.send(lambda s: proto.PumpCmd(s, mv))
        if t is not None:
            self.u_written = mv / 1000.0
            if t_rx is not None:
                self.lat.append(t - t_rx)

    # -- inbox handlers ----------------------------------------------------------------------
    def on_hello(self, h: proto.Hello, now: float):
        self.hello = h
        if self.last_board_seq is None or (h.seq - self.last_board_seq - 1) % proto.U32 >= proto.HALF:
            self.seq_offset = None  # first connection, or the board rebooted: re-anchor
        self.agent.event("serial.connected",
                         f"board on {self.rf.port}: protocol {h.proto}, firmware {h.fw // 10000}.{h.fw // 100 % 100}."
                         f"{h.fw % 100}, ADC 0..{h.adc_max} on {h.vref_mv} mV, pump {h.pump_max_mv} mV",
                         seq=max(self.k, 0), t=max(self.k, 0) * self.ts_s,
                         data={"port": self.rf.port, "fw": h.fw, "proto": h.proto, "adc_max": h.adc_max})
        self.u_written = None  # the board's pump is off after V; the safety decides what comes next

    def on_sample(self, s: proto.Sample, now: float) -> bool:
        """Publish the levels of a board sample; False once the run's last sample is out (then
        nothing more is published and the pump is held at 0)."""
        h = self.hello
        if h is None:
            return True
        if self.k >= self.n_last:
            self._write_pump(0.0)
            return False
        if self.seq_offset is None:
            if self.k < 0:
                k = 0
            else:  # resume: experiment time ran on while the link was away
                k = self.k + max(1, round((now - self.last_sample_wall) / self.ts_s))
            self.seq_offset = k - s.seq
        k = s.seq + self.seq_offset
        if k <= self.k:
            return True  # not newer than what was published (cannot happen with an in-order parser)
        self.k, self.last_board_seq, self.last_sample_wall = k, s.seq, now
        vref = h.vref_mv / 1000.0
        h1 = min(max(level_cm(s.adc1, self.cal.h1, h.adc_max, vref), LEVEL_MIN_CM), LEVEL_MAX_CM)
        h2 = min(max(level_cm(s.adc2, self.cal.h2, h.adc_max, vref), LEVEL_MIN_CM), LEVEL_MAX_CM)
        self._status(s, k)
        self.pub.put(encode(Levels(t=k * self.ts_s, seq=k, h1=h1, h2=h2, u_applied=s.pump_mv / 1000.0,
                                   overflow=max(h1, h2) >= self.h_max_cm, u_cmd_last=self.safety.u_last)))
        u, evs = self.safety.output(now, h1, h2)
        self._events(evs)
        if u == 0.0:  # the safety holds the pump off: say so at once (also keeps the board fed)
            self._write_pump(0.0)
        self.t_rx = now
        self.h = (h1, h2)
        return k < self.n_last

    def _status(self, s: proto.Sample, k: int):
        changed = s.status ^ self.last_status
        self.last_status = s.status
        for bit, kind in ((proto.ADC1_RAIL, "sensor.rail"), (proto.ADC2_RAIL, "sensor.rail"),
                          (proto.WATCHDOG, "board.watchdog")):
            if changed & bit and s.status & bit and not (bit == proto.WATCHDOG and k == 0):
                self.agent.event(kind, f"board status: {', '.join(proto.status_names(s.status))}",
                                 severity="warning", seq=k, t=k * self.ts_s, data={"status": s.status})

    def on_pump(self, payload: bytes, now: float):
        if self.ended:  # a late answer to the last levels must not restart the pump after the run
            self._write_pump(0.0)
            return
        try:
            msg = self.dec.decode(payload)
        except BadMessage as e:
            self._events(self.safety.reject(str(e), now))
            self._write_pump(0.0)
            return
        ok, evs = self.safety.check_seq(msg.seq, self.k, now)  # an old or future seq is no fresh command
        self._events(evs)
        if not ok:
            return
        self._events(self.safety.command(msg.u, now))
        u, evs = self.safety.output(now, *getattr(self, "h", (0.0, 0.0)))
        self._events(evs)
        self._write_pump(u, self.t_rx if msg.seq == self.k else None)

    def end(self, wall_s: float):
        """The ``run.end`` event (as the sim plant's): samples, wall time, serial round trip.
        From here on the pump stays at 0 V whatever pump commands still arrive."""
        self.ended = True
        self._write_pump(0.0)
        c = self.link.parser.counters()
        data = {"samples": self.n_last, "sim_s": self.n_last * self.ts_s, "wall_s": wall_s,
                **self.safety.counters(), **c._asdict(), **self.latency_ms()}
        self.agent.event("run.end", f"rig run finished at sample {self.k} ({wall_s:.1f} s wall)",
                         seq=self.k, t=self.k * self.ts_s, data=data)

    def latency_ms(self) -> dict[str, float]:
        """Sample frame received -> pump frame written, p50/p99 in ms (as the plant's latency_*)."""
        return {f"latency_{q}_ms": v * 1e3 for q, v in percentiles(self.lat).items()}

    def stats(self, final: bool = False):
        c = self.link.parser.counters()
        data = {**c._asdict(), **self.safety.counters(), "samples": self.k + 1}
        data.update(self.latency_ms())
        self.agent.event("serial.stats", f"serial link{' (final)' if final else ''}: {data}",
                         seq=max(self.k, 0), t=max(self.k, 0) * self.ts_s, data=data)


def _wait_for(agent, names: list[str], timeout_s: float) -> bool:
    """Wait until every named agent's token is up (tokens arrive as inbox items)."""
    missing = set(names)
    deadline = time.monotonic() + timeout_s
    held = []
    while missing and not agent.stopping and time.monotonic() < deadline:
        item = agent.inbox.get(timeout=0.1)
        if item is None:
            continue
        if item[0] == "alive" and item[2]:
            missing.discard(item[1])
        elif item[0] == "alive":
            missing.add(item[1])
        held.append(item)
    for item in held:  # the body sees the liveliness items too (the controller's state)
        if item[0] == "alive":
            agent.inbox.put(item)
    return not missing


def body(agent) -> None:
    cfg: RigConfig = agent.config
    rf = load_rig_file(cfg, agent.loaded.path)
    bridge = Bridge(agent, rf)
    ctl = agent.loaded.find_kind(agent.rig, "controller")
    others = [a.name for a in agent.loaded.rig_agents(agent.rig) if a.name != agent.name]
    wait = cfg.wait_for if cfg.wait_for is not None else others
    wait = list(dict.fromkeys(wait + list(agent.args.wait_for)))
    agent.subscribe(Stream.PUMP)
    presence = Presence(others)  # every agent of the rig: agent.lost / agent.up
    for n in set(wait) | set(others):
        agent.watch(n)
    agent.serve_params(rf.calibration)
    agent.ready()
    agent.log.info("waiting for %s", ", ".join(wait) or "nobody")
    if not _wait_for(agent, wait, agent.deploy.lockstep.start_timeout_s):
        if agent.stopping:
            return
        raise ConfigError(f"agents {wait} not all up within {agent.deploy.lockstep.start_timeout_s} s")
    link = Link(rf, bridge.period_ms, agent.inbox.put, agent.log)
    bridge.link = link
    link.start()
    next_stats = time.monotonic() + rf.stats_period_s
    t_start, done = time.monotonic(), False  # done: the run's last sample is out; idle, pump 0
    try:
        while not agent.stopping:
            item = agent.inbox.get(timeout=0.05)
            now = time.monotonic()
            if item is not None:
                tag, a, b = item
                if tag == "serial":
                    if type(a) is proto.Sample:
                        if bridge.k >= 0 and not presence.started:
                            presence.start()
                        if not bridge.on_sample(a, b) and not done:
                            done = True
                            bridge.end(time.monotonic() - t_start)
                    elif type(a) is proto.Hello:
                        bridge.on_hello(a, b)
                elif tag == "serial_lost":
                    agent.event("serial.lost", f"serial link to {rf.port} lost ({a}): pump off, retrying",
                                severity="error", seq=max(bridge.k, 0), t=max(bridge.k, 0) * bridge.ts_s,
                                data={"port": rf.port})
                elif tag == Stream.PUMP.value:
                    bridge.on_pump(a, now)
                elif tag == "alive":
                    ev = presence.change(a, bool(b))
                    if ev is not None:
                        bridge._events([ev])
                    if ctl is not None and a == ctl.name:
                        bridge._events(bridge.safety.controller_alive(bool(b), now))
                        if not b:
                            bridge._write_pump(0.0)
            new = agent.take_params(max(bridge.k, 0), max(bridge.k, 0) * bridge.ts_s)
            if new is not None:
                bridge.cal = new
            if now >= next_stats:
                next_stats += rf.stats_period_s
                bridge.stats()
    finally:
        bridge._write_pump(0.0)
        bridge.stats(final=True)
        link.close()


def main(argv: list[str]) -> int:
    from agents.runtime.agent import run_agent

    return run_agent("rig", argv, body)
