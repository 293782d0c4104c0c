"""``twotank emulate-rig``: the Arduino rig on a pseudo-terminal, with the plant model behind it.

The emulated board speaks deploy/arduino/PROTOCOL.md exactly as the firmware does (hello at boot
and on ``V``, a sample every period, pump commands, the command watchdog), and the emulated rig
has the imperfections of the real one, each in :class:`EmulatorConfig`: 10-bit ADC quantisation
on a 5 V reference, sensor noise (seeded), a sensor offset, a pump dead zone, and optionally a
model mismatch (plant overrides on top of the scenario's plant). The scenario's disturbances act on
the emulated tanks; their clock starts at the first valid pump command (when the experiment starts).
Until then the tanks are held at the scenario's initial levels, as the sim plant is at sample 0.

Signals (:mod:`agents.hardware.signals`): SIGUSR1 toggles the cable. Unplugged, the pty is closed and
the ``--link`` symlink removed (the host sees the device vanish) while the board keeps running, so
its watchdog stops the pump; plugged back, a new pty is opened and linked at the same path (its
path printed again). SIGUSR2 presses the reset button (the board reboots and says hello on the
same port). SIGTERM / SIGINT close the pty, remove the link and exit 0.

stdout carries one line per (re)plug: the pty's path. Everything else goes to stderr.

The command line is :mod:`agents.apps.emulate` (``twotank emulate-rig``; ``--firmware ELF`` runs
the rig's compiled firmware in an AVR simulator instead of this Python board,
:mod:`agents.hardware.boardsim`, with the same tanks, :class:`agents.hardware.tanks.Tanks`, behind it).
"""

from __future__ import annotations

import math
import os
import random
import select
import stat
import time
import tty
from pathlib import Path
from typing import Literal

import msgspec

from agents.core.config import ConfigError, apply_overrides, decode, read_toml
from agents.hardware import protocol as proto
from agents.hardware.config import EmulatorConfig, SensorSim, board_link, rig_file_path, rig_outputs
from agents.hardware.signals import Signals
from agents.hardware.tanks import Tanks, plant_of
from agents.bus.registry import AgentKind
from agents.loop.scenario import Scenario

_Cfg = dict(frozen=True, forbid_unknown_fields=True)


class Board:
    """The emulated board and tanks. Time ``now`` is a monotonic clock in s, passed in by the caller.

    ``receive(data, now)`` feeds host bytes and returns the bytes to answer (hellos);
    ``tick(now, late)`` takes a sample and returns its frame. Both first advance the tanks to ``now``.

    ``cfg.proto`` 2: the board drives both digital outputs (``O`` frames; the scenario's
    disturbances that the rig file's ``outputs`` apply come only from them); 1: a version-1 board
    (no outputs: an ``O`` is an unknown frame, every disturbance is played by hand).
    """

    def __init__(self, cfg: EmulatorConfig, scenario: Scenario, now: float, driven=()):
        self.cfg, self.scenario = cfg, scenario
        self.version = cfg.proto
        self.outputs_mask = proto.OUTPUTS_ALL if cfg.proto >= 2 else 0
        self.tanks = Tanks(plant_of(cfg.plant, scenario), scenario, now, cfg.pump_dead_zone_v,
                           driven if cfg.proto >= 2 else (), cfg.inflow2_cm3_s)
        self.rng = random.Random(cfg.seed)
        self.adc_max = (1 << cfg.adc_bits) - 1
        self.pump_max_mv = int(round(cfg.pump_max_v * 1000))
        self.pump_cmds = 0  #: pump command frames received since power-on (the stop line says how many)
        self.boot(now)

    def boot(self, now: float) -> None:
        """Power-on state: pump off and tripped, seq 0, boot settings."""
        self.seq = 0
        self.period_ms, self.watchdog_ms = self.cfg.period_ms, self.cfg.watchdog_ms
        self.pump_mv = 0
        self.outputs = 0
        self.tripped = True
        self.t_cmd = now
        self.cmd_seq = 0
        self.rx_bad = 0
        self.rx_error = False
        self.parser = proto.Parser(proto.HOST_FRAMES if self.version >= 2 else proto.HOST_FRAMES - proto.V2_ONLY)
        self.watchdog_trips = 0

    # -- the tanks ---------------------------------------------------------------------------
    @property
    def h1(self) -> float:
        return self.tanks.h1

    @property
    def h2(self) -> float:
        return self.tanks.h2

    def advance(self, now: float) -> None:
        """Integrate the tanks to ``now`` under the pump voltage and the outputs in force."""
        # the 8-bit PWM of the firmware: the pump gets the command to the nearest duty step
        duty = proto.pwm_duty(self.pump_mv, self.pump_max_mv)
        self.tanks.advance(now, duty / 255.0 * self.pump_max_mv / 1000.0, self.outputs)

    def _watchdog(self, now: float) -> None:
        """No valid P for watchdog_ms: pump off and outputs safe (as the firmware: also outputs an
        O set while the pump was tripped)."""
        t_trip = self.t_cmd + self.watchdog_ms / 1000.0
        if (not self.tripped or self.outputs) and now > t_trip:
            self.advance(t_trip)  # stopped at the trip time, not at the next wake-up (no-op if past)
            self.watchdog_trips += not self.tripped
            self.pump_mv, self.outputs, self.tripped = 0, 0, True

    def _adc(self, h_cm: float, s: SensorSim) -> int:
        v = h_cm / s.gain_cm_per_v + s.offset_v
        if s.noise_v > 0:
            v += self.rng.gauss(0.0, s.noise_v)
        a = int(round(v / self.cfg.vref_v * self.adc_max))
        return 0 if a < 0 else (self.adc_max if a > self.adc_max else a)

    # -- the protocol ------------------------------------------------------------------------
    def hello(self) -> bytes:
        return proto.encode(proto.Hello(self.seq, self.version, self.cfg.fw, self.period_ms, self.watchdog_ms,
                                        self.adc_max, int(round(self.cfg.vref_v * 1000)), self.pump_max_mv,
                                        self.outputs_mask), self.version)

    def receive(self, data: bytes, now: float) -> bytes:
        self._watchdog(now)
        self.advance(now)
        before = self._bad()
        out = b""
        for f in self.parser.feed(data):
            typ = type(f)
            self.cmd_seq = f.seq
            if typ is proto.PumpCmd:
                self.pump_cmds += 1
                self.pump_mv = min(f.mv, self.pump_max_mv)
                self.tripped = False
                self.t_cmd = now
                self.tanks.start(now)
            elif typ is proto.SetWatchdog:
                self.watchdog_ms = f.ms
            elif typ is proto.SetPeriod:
                self.period_ms = f.ms
            elif typ is proto.OutputsCmd:
                self.outputs = f.bits  # the parser took only bits of OUTPUTS_ALL: all this board's
            elif typ is proto.VersionReq:
                self.pump_mv, self.outputs, self.tripped = 0, 0, True
                out += self.hello()
        bad = self._bad() - before
        if bad:
            self.rx_bad = (self.rx_bad + bad) % proto.U32
            self.rx_error = True
        return out

    def _bad(self) -> int:
        c = self.parser.counters()
        return c.corrupted + c.truncated + c.out_of_order

    def tick(self, now: float, late: bool = False) -> bytes:
        self._watchdog(now)
        self.advance(now)
        a1, a2 = self._adc(self.h1, self.cfg.h1), self._adc(self.h2, self.cfg.h2)
        st = (proto.WATCHDOG if self.tripped else 0) | (proto.PUMP_ON if self.pump_mv > 0 else 0)
        st |= proto.ADC1_RAIL if a1 in (0, self.adc_max) else 0
        st |= proto.ADC2_RAIL if a2 in (0, self.adc_max) else 0
        st |= (proto.RX_ERROR if self.rx_error else 0) | (proto.LATE if late else 0)
        self.rx_error = False
        frame = proto.encode(proto.Sample(self.seq, a1, a2, self.pump_mv, self.cmd_seq, self.rx_bad, st, self.outputs),
                             self.version)
        self.seq = (self.seq + 1) % proto.U32
        return frame


class Pty:
    """The emulator's end of a pseudo-terminal, optionally linked at ``link`` (a symlink)."""

    def __init__(self, link: str | None):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line editing before the host configures the port
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.link = link
        self.dropped_bytes = 0
        if link:
            tmp = f"{link}.tmp{os.getpid()}"
            Path(tmp).unlink(missing_ok=True)
            os.symlink(self.path, tmp)
            os.replace(tmp, link)  # atomic: the host never sees a half-made link

    def write(self, data: bytes) -> None:
        """Write what fits; a full buffer (nobody reading) drops the rest, as a UART would."""
        try:
            n = os.write(self.master, data)
            self.dropped_bytes += len(data) - n
        except (BlockingIOError, OSError):
            self.dropped_bytes += len(data)

    def read(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def close(self) -> None:
        if self.link and os.path.islink(self.link) and os.readlink(self.link) == self.path:
            os.unlink(self.link)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


def load_config(path: str | None, overrides: list[str]) -> tuple[EmulatorConfig, str | None, list[str]]:
    """The EmulatorConfig from a rig file's ``[emulator]`` table (or defaults), with overrides; the
    rig file's ``port`` (the default link path) and its ``outputs`` (wired on the emulated rig)."""
    doc, port, outputs, source = {}, None, [], "emulator config"
    if path:
        raw = read_toml(path)
        doc = raw.get("emulator", {})
        port, outputs = raw.get("port"), rig_outputs(raw, path)
        source = f"{path} [emulator]"
    apply_overrides(doc, overrides)
    return decode(doc, EmulatorConfig, source), port, outputs


def parse_command(line: str) -> list[tuple[int, float]]:
    """A control line → [(tank, level_cm), ...]: ``level 1 12.5`` (tank 1 at 12.5 cm) or
    ``levels 12.5 8`` (both). ValueError naming the line and the expected forms."""
    words = line.split()
    try:
        if len(words) == 3 and words[0] == "level" and words[1] in ("1", "2"):
            out = [(int(words[1]), float(words[2]))]
        elif len(words) == 3 and words[0] == "levels":
            out = [(1, float(words[1])), (2, float(words[2]))]
        else:
            raise ValueError
    except ValueError:
        raise ValueError(f"control: {line.strip()[:80]!r}: expected `level 1|2 CM` or `levels H1_CM H2_CM`") from None
    for tank, h in out:
        if not math.isfinite(h):
            raise ValueError(f"control: {line.strip()[:80]!r}: level {h} cm of tank {tank} is not a finite number")
    return out


class Control:
    """The emulator's control FIFO at ``path``: created (a stale FIFO there is replaced), read
    without blocking (``fd`` for select; ``lines()``), removed by ``close``. The emulator keeps a
    writer end open itself, so a writer that comes and goes (``echo level 1 12.5 > PATH``) never
    leaves it at end-of-file."""

    def __init__(self, path: str):
        self.path = path
        if os.path.lexists(path):
            if not stat.S_ISFIFO(os.lstat(path).st_mode):
                raise ConfigError(f"control {path}: exists and is not a FIFO (remove it or pick another path)")
            os.unlink(path)
        os.mkfifo(path, 0o600)
        self.fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        self._keep = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
        self._pending = b""

    def lines(self) -> list[str]:
        try:
            data = os.read(self.fd, 4096)
        except (BlockingIOError, OSError):
            return []
        *done, self._pending = (self._pending + data).split(b"\n")
        if len(self._pending) > 4096:  # a line that long is no command
            self._pending = b""
        return [x.decode("utf-8", "replace") for x in done if x.strip()]

    def close(self) -> None:
        for fd in (self.fd, self._keep):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            if stat.S_ISFIFO(os.lstat(self.path).st_mode):
                os.unlink(self.path)
        except OSError:
            pass


class Emulation:
    """The emulated board on its pty, one step of the deadline loop (``next += period``) at a
    time: ``step(wake_fd)`` waits for host bytes or the next tick, ``cable()`` pulls or plugs the
    cable, ``reset()`` presses the reset button."""

    def __init__(self, cfg: EmulatorConfig, scenario: Scenario, link: str | None, log, driven=()):
        self.cfg, self.link, self.log = cfg, link, log
        now = time.monotonic()
        self.board = Board(cfg, scenario, now, driven)
        self.control = Control(cfg.control) if cfg.control else None
        if self.control is not None:
            log(f"emulate-rig: control FIFO {cfg.control} (e.g. `echo level 1 12.5 > {cfg.control}`)")
        self.pty: Pty | None = Pty(link)
        print(self.pty.path, flush=True)
        log(f"emulate-rig: board on {self.pty.path}{f' (linked at {link})' if link else ''}, "
            f"period {self.board.period_ms} ms")
        self.pty.write(self.board.hello())
        self.nxt = now + self.board.period_ms / 1000.0
        self.late_ticks = 0
        self.pump_off: tuple[float, str] | None = None  #: (wall time, by what) the pump last went to 0

    def cable(self) -> None:
        """Unplug (the pty closed, the link removed) or plug back (a new pty at the same link; the
        board reboots if ``reset_on_replug``)."""
        if self.pty is not None:
            self.pty.close()
            self.pty = None
            self.log("emulate-rig: unplugged (pty closed)")
            return
        if self.cfg.reset_on_replug:
            self._boot()
        self.pty = Pty(self.link)
        print(self.pty.path, flush=True)
        self.log(f"emulate-rig: plugged in again on {self.pty.path}")
        if self.cfg.reset_on_replug:
            self.pty.write(self.board.hello())

    def reset(self) -> None:
        """The reset button: the board reboots on the same port and says hello."""
        self._boot()
        self.log("emulate-rig: reset button")
        if self.pty is not None:
            self.pty.write(self.board.hello())

    def _boot(self) -> None:
        now = time.monotonic()
        self.board.advance(now)
        self.board.boot(now)
        self.nxt = now + self.board.period_ms / 1000.0

    def command(self, line: str) -> None:
        """One control line (:func:`parse_command`): the tanks set, or the error logged."""
        try:
            todo = parse_command(line)
        except ValueError as e:
            self.log(f"emulate-rig: {e}")
            return
        self.board.advance(time.monotonic())
        for tank, h in todo:
            got = self.board.tanks.set_level(tank, h)
            self.log(f"emulate-rig: control: tank {tank} set to {got:g} cm")

    def _timed(self, by: str, fn, *args):
        """``fn(*args)`` on the board, noting the wall time when it switched the pump off (a stop
        can be timed against it: :meth:`close` says it)."""
        was_on = self.board.pump_mv > 0
        out = fn(*args)
        if was_on and self.board.pump_mv == 0:
            self.pump_off = (time.time(), by)
        return out

    def step(self, wake_fd: int) -> None:
        """Wait (select) until host bytes, a control line, a wake-up on ``wake_fd`` or the next
        tick; serve them."""
        board, pty, ctl = self.board, self.pty, self.control
        fds = [wake_fd] + ([pty.master] if pty is not None else []) + ([ctl.fd] if ctl is not None else [])
        r, _, _ = select.select(fds, [], [], max(0.0, self.nxt - time.monotonic()))
        if ctl is not None and ctl.fd in r:
            for line in ctl.lines():
                self.command(line)
        now = time.monotonic()
        if pty is not None and pty.master in r:
            data = pty.read()
            reply = self._timed("a host command", board.receive, data, now) if data else b""
            if reply:
                pty.write(reply)
        if now < self.nxt:
            self._timed("the board's watchdog", board._watchdog, now)
            return
        late = now - self.nxt >= board.period_ms / 1000.0
        if late:  # missed ticks are skipped (as the firmware does), not sent in a burst
            self.late_ticks += 1
            self.nxt = now
        frame = self._timed("the board's watchdog", board.tick, self.nxt, late)
        self.nxt += board.period_ms / 1000.0
        if pty is not None:
            pty.write(frame)

    def close(self) -> None:
        if self.pty is not None:
            self.pty.close()
            self.pty = None
        if self.control is not None:
            self.control.close()
        b = self.board
        off = f"; pump {b.pump_mv} mV" + (f", last switched off by {self.pump_off[1]} at {self.pump_off[0]:.3f}"
                                          if self.pump_off else "")
        self.log(f"emulate-rig: stopped after {b.seq} samples ({self.late_ticks} late, "
                 f"{b.watchdog_trips} watchdog trips, {b.rx_bad} bad host frames, {b.pump_cmds} pump commands){off}")


def serve(cfg: EmulatorConfig, scenario: Scenario, link: str | None, log=print, should_stop=None,
          driven=()) -> int:
    """Run the emulated board until SIGTERM/SIGINT, or, when ``should_stop`` is given (the agent
    runtime owns those signals), until it returns True. SIGUSR1: the cable; SIGUSR2: reset.
    ``driven``: the rig file's outputs (their disturbances come from the board's outputs)."""
    sig = Signals(own_stop=should_stop is None)
    stopped = should_stop or sig.stopped
    em = None
    try:
        em = Emulation(cfg, scenario, link, log, driven)
        while not stopped():
            if sig.take("usr1"):
                em.cable()
            elif sig.take("usr2"):
                em.reset()
            else:
                em.step(sig.fd)
                sig.drain()
    finally:
        if em is not None:
            em.close()
        sig.close()
    return 0


class EmulatorAgentConfig(msgspec.Struct, **_Cfg):
    """The emulator as an entry of a deploy file (``kind = "emulator"``), so that ``twotank run``
    starts it with the rest: ``config`` the rig file (relative to the deploy file) whose
    ``[emulator]`` table and ``port`` it uses; ``link`` overrides the port. On a real lab the entry
    is simply absent."""

    kind: Literal["emulator"] = "emulator"
    config: str = ""
    link: str = ""
    host: str = ""


def _agent_body(agent) -> None:
    cfg: EmulatorAgentConfig = agent.config
    emu, port, outputs = load_config(rig_file_path(cfg.config, agent.loaded.path), [])
    link = board_link(cfg.link, port, f"{agent.loaded.path}: emulator {agent.name}")
    agent.ready()  # no bus traffic: the token only tells the launcher the board is powered
    serve(emu, agent.scenario, link, log=agent.log.info, should_stop=lambda: agent.stopping, driven=outputs)


#: ``twotank agent emulator --config DEPLOY.toml``: the emulator of a deploy file, with that
#: deploy's scenario (and its ``--set`` overrides). On the critical path: it is the rig's board.
AGENT = AgentKind("emulator", EmulatorAgentConfig, _agent_body, critical=True)

