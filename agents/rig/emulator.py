"""``twotank emulate-rig``: the Arduino rig on a pseudo-terminal, with the plant model behind it.

The emulated board speaks deploy/arduino/PROTOCOL.md exactly as the firmware does (hello at boot
and on ``V``, a sample every period, pump commands, the command watchdog), and the emulated rig
has the imperfections of the real one, each in :class:`EmulatorConfig`: 10-bit ADC quantisation
on a 5 V reference, sensor noise (seeded), a sensor offset, a pump dead zone, and optionally a
model mismatch (plant overrides on top of the scenario's plant). The scenario's disturbances act on
the emulated tanks; their clock starts at the first valid pump command (when the experiment starts).
Until then the tanks are held at the scenario's initial levels, as the sim plant is at sample 0.

Unplugging: SIGUSR1 toggles the cable. Unplugged, the pty is closed and the ``--link`` symlink
removed (the host sees the device vanish) while the board keeps running, so its watchdog stops the
pump; plugged back, a new pty is opened and linked at the same path (its path printed again).
SIGTERM / SIGINT close the pty, remove the link and exit 0.

stdout carries one line per (re)plug: the pty's path. Everything else goes to stderr.

``--firmware ELF`` runs the rig's compiled firmware in an AVR simulator instead of this Python
board (:mod:`agents.rig.boardsim`), with the same plant (:class:`Tanks`) behind it.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import select
import signal
import sys
import time
import tty
from pathlib import Path
from typing import Annotated, Literal

import msgspec
from msgspec import Meta

from agents.core.config import ConfigError, apply_overrides, decode, read_toml
from agents.plant.model import PlantParams, coefficients, step
from agents.rig import protocol as proto
from agents.rig.config import EmulatorConfig, SensorSim
from agents.runtime.registry import AgentKind
from agents.scenario import Scenario, load_scenario
from agents.scheduler.kernel import disturbance

_Cfg = dict(frozen=True, forbid_unknown_fields=True)


def plant_of(cfg: EmulatorConfig, scenario: Scenario) -> PlantParams:
    """The emulated tanks' PlantParams: the scenario's plant with the emulator's ``plant`` overrides."""
    return msgspec.structs.replace(scenario.plant_params(), **cfg.plant) if cfg.plant else scenario.plant_params()


class Tanks:
    """The rig's two tanks behind an emulated board: the plant kernel (:func:`agents.plant.model.step`,
    the sim plant's integration step) advanced in the caller's time (s) under the pump voltage in
    force, with the scenario's disturbances on the experiment clock.

    The experiment clock starts at ``start(now)`` (the first valid pump command). Until then the
    tanks are held at the scenario's initial levels: the host's startup time must not drain them
    (the sim plant starts at those levels at sample 0 however long its peers take to come up).
    Below ``dead_zone_v`` the pump moves no water.
    """

    def __init__(self, plant: PlantParams, scenario: Scenario, now: float, dead_zone_v: float = 0.0):
        self.scenario = scenario
        self.k = coefficients(plant)
        self.h_step_s = scenario.ts_s / scenario.substeps  # the integration step the sim plant uses
        self.h1, self.h2 = scenario.initial.h1_cm, scenario.initial.h2_cm
        self.dead_zone_v = dead_zone_v
        self.t_plant = now
        self.t_exp0: float | None = None  #: the caller's time of the experiment's start

    def start(self, now: float) -> None:
        """Start the experiment clock at ``now`` (no-op once started)."""
        if self.t_exp0 is None:
            self.t_exp0 = now

    def advance(self, now: float, u_v: float) -> None:
        """Integrate from ``t_plant`` to ``now`` (s) under a pump voltage ``u_v`` (V) held constant."""
        dt = now - self.t_plant
        if dt <= 0:
            return
        if self.t_exp0 is None:
            self.t_plant = now
            return
        u = 0.0 if u_v < self.dead_zone_v else u_v
        q, outlet = disturbance(self.t_plant - self.t_exp0, self.scenario.disturbances)
        n = max(1, math.ceil(dt / self.h_step_s - 1e-9))
        self.h1, self.h2 = step(self.h1, self.h2, u, q, outlet, self.k, dt, n)
        self.t_plant = now


class Board:
    """The emulated board and tanks. Time ``now`` is a monotonic clock in s, passed in by the caller.

    ``receive(data, now)`` feeds host bytes and returns the bytes to answer (hellos);
    ``tick(now, late)`` takes a sample and returns its frame. Both first advance the tanks to ``now``.
    """

    def __init__(self, cfg: EmulatorConfig, scenario: Scenario, now: float):
        self.cfg, self.scenario = cfg, scenario
        self.tanks = Tanks(plant_of(cfg, scenario), scenario, now, cfg.pump_dead_zone_v)
        self.rng = random.Random(cfg.seed)
        self.adc_max = (1 << cfg.adc_bits) - 1
        self.pump_max_mv = int(round(cfg.pump_max_v * 1000))
        self.boot(now)

    def boot(self, now: float) -> None:
        """Power-on state: pump off and tripped, seq 0, boot settings."""
        self.seq = 0
        self.period_ms, self.watchdog_ms = self.cfg.period_ms, self.cfg.watchdog_ms
        self.pump_mv = 0
        self.tripped = True
        self.t_cmd = now
        self.cmd_seq = 0
        self.rx_bad = 0
        self.rx_error = False
        self.parser = proto.Parser(proto.HOST_FRAMES)
        self.watchdog_trips = 0

    # -- the tanks ---------------------------------------------------------------------------
    @property
    def h1(self) -> float:
        return self.tanks.h1

    @property
    def h2(self) -> float:
        return self.tanks.h2

    def advance(self, now: float) -> None:
        """Integrate the tanks to ``now`` under the pump voltage in force."""
        # the 8-bit PWM of the firmware: the pump gets the command to the nearest duty step
        duty = proto.pwm_duty(self.pump_mv, self.pump_max_mv)
        self.tanks.advance(now, duty / 255.0 * self.pump_max_mv / 1000.0)

    def _watchdog(self, now: float) -> None:
        t_trip = self.t_cmd + self.watchdog_ms / 1000.0
        if not self.tripped and now > t_trip:
            self.advance(t_trip)  # the pump stopped at the trip time, not at the next wake-up
            self.pump_mv = 0
            self.tripped = True
            self.watchdog_trips += 1

    def _adc(self, h_cm: float, s: SensorSim) -> int:
        v = h_cm / s.gain_cm_per_v + s.offset_v
        if s.noise_v > 0:
            v += self.rng.gauss(0.0, s.noise_v)
        a = int(round(v / self.cfg.vref_v * self.adc_max))
        return 0 if a < 0 else (self.adc_max if a > self.adc_max else a)

    # -- the protocol ------------------------------------------------------------------------
    def hello(self) -> bytes:
        return proto.encode(proto.Hello(self.seq, proto.PROTO_VERSION, self.cfg.fw, self.period_ms,
                                        self.watchdog_ms, self.adc_max, int(round(self.cfg.vref_v * 1000)),
                                        self.pump_max_mv))

    def receive(self, data: bytes, now: float) -> bytes:
        self._watchdog(now)
        self.advance(now)
        before = self._bad()
        out = b""
        for f in self.parser.feed(data):
            typ = type(f)
            self.cmd_seq = f.seq
            if typ is proto.PumpCmd:
                self.pump_mv = min(f.mv, self.pump_max_mv)
                self.tripped = False
                self.t_cmd = now
                self.tanks.start(now)
            elif typ is proto.SetWatchdog:
                self.watchdog_ms = f.ms
            elif typ is proto.SetPeriod:
                self.period_ms = f.ms
            elif typ is proto.VersionReq:
                self.pump_mv, self.tripped = 0, True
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
        frame = proto.encode(proto.Sample(self.seq, a1, a2, self.pump_mv, self.cmd_seq, self.rx_bad, st))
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


def split_overrides(overrides: list[str]) -> tuple[list[str], list[str]]:
    """(emulator overrides, scenario overrides): by whether the key's head is an EmulatorConfig field."""
    emu, scen = [], []
    for item in overrides:
        head = item.partition("=")[0].strip().split(".")[0]
        (emu if head in EmulatorConfig.__struct_fields__ else scen).append(item)
    return emu, scen


def load_config(path: str | None, overrides: list[str]) -> tuple[EmulatorConfig, str | None]:
    """The EmulatorConfig from a rig file's ``[emulator]`` table (or defaults), with overrides; and
    the rig file's ``port`` (the default link path)."""
    doc, port, source = {}, None, "emulator config"
    if path:
        raw = read_toml(path)
        doc = raw.get("emulator", {})
        port = raw.get("port")
        source = f"{path} [emulator]"
    apply_overrides(doc, overrides)
    return decode(doc, EmulatorConfig, source), port


def serve(cfg: EmulatorConfig, scenario: Scenario, link: str | None, log=print, should_stop=None) -> int:
    """Run the emulated board (the deadline loop ``next += period``) until SIGTERM/SIGINT, or, when
    ``should_stop`` is given (the agent runtime owns those signals), until it returns True."""
    stop = {"stop": False, "toggle": 0}
    rfd, wfd = os.pipe()
    os.set_blocking(rfd, False)
    os.set_blocking(wfd, False)
    old_wakeup = signal.set_wakeup_fd(wfd)

    def on_stop(signum, _frame):
        stop["stop"] = True

    def on_usr1(signum, _frame):
        stop["toggle"] += 1

    handlers = [(signal.SIGUSR1, on_usr1)]
    if should_stop is None:
        handlers += [(signal.SIGTERM, on_stop), (signal.SIGINT, on_stop)]
        should_stop = lambda: stop["stop"]  # noqa: E731
    prev = {s: signal.signal(s, h) for s, h in handlers}
    now = time.monotonic()
    board = Board(cfg, scenario, now)
    pty: Pty | None = Pty(link)
    print(pty.path, flush=True)
    log(f"emulate-rig: board on {pty.path}{f' (linked at {link})' if link else ''}, period {board.period_ms} ms")
    pty.write(board.hello())
    nxt = now + board.period_ms / 1000.0
    late_ticks = 0
    try:
        while not should_stop():
            if stop["toggle"]:
                stop["toggle"] -= 1
                if pty is not None:
                    pty.close()
                    pty = None
                    log("emulate-rig: unplugged (pty closed)")
                else:
                    now = time.monotonic()
                    if cfg.reset_on_replug:
                        board.advance(now)
                        board.boot(now)
                    pty = Pty(link)
                    print(pty.path, flush=True)
                    log(f"emulate-rig: plugged in again on {pty.path}")
                    if cfg.reset_on_replug:
                        pty.write(board.hello())
                continue
            timeout = max(0.0, nxt - time.monotonic())
            fds = [rfd] + ([pty.master] if pty is not None else [])
            r, _, _ = select.select(fds, [], [], timeout)
            if rfd in r:
                try:
                    os.read(rfd, 64)
                except OSError:
                    pass
            now = time.monotonic()
            if pty is not None and pty.master in r:
                data = pty.read()
                if data:
                    reply = board.receive(data, now)
                    if reply:
                        pty.write(reply)
            if now >= nxt:
                late = now - nxt >= board.period_ms / 1000.0
                if late:  # missed ticks are skipped (as the firmware does), not sent in a burst
                    late_ticks += 1
                    nxt = now
                frame = board.tick(nxt, late)
                nxt += board.period_ms / 1000.0
                if pty is not None:
                    pty.write(frame)
            else:
                board._watchdog(now)
    finally:
        if pty is not None:
            pty.close()
        signal.set_wakeup_fd(old_wakeup)
        signal.signal(signal.SIGUSR1, prev[signal.SIGUSR1])  # SIGTERM/SIGINT stay handled: a second one
        # while closing must not kill the process with a non-zero status
        os.close(rfd)
        os.close(wfd)
        log(f"emulate-rig: stopped after {board.seq} samples ({late_ticks} late, "
            f"{board.watchdog_trips} watchdog trips, {board.rx_bad} bad host frames)")
    return 0


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank emulate-rig", description=__doc__.split("\n\n")[0])
    ap.add_argument("--link", default=None, metavar="PATH",
                    help="also make PATH a symlink to the pty (default: the rig file's port, if --config)")
    ap.add_argument("--config", default=None, metavar="RIG.toml",
                    help="a rig file (deploy/rig/*.toml): its [emulator] table and its port")
    ap.add_argument("--scenario", default="paper-nominal", metavar="NAME",
                    help="scenario (name under deploy/scenarios or a path): plant, initial levels, disturbances")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                    help="override an emulator field (adc_bits=24, h1.noise_v=0, plant.Kp_scale=0.9, ...) "
                         "or a scenario field (initial.h1_cm=10); with --firmware, a [boardsim] field")
    ap.add_argument("--firmware", default=None, metavar="ELF",
                    help="run the compiled firmware (build.sh's .elf) in the AVR simulator instead of this "
                         "Python emulation (agents.rig.boardsim; the rig file's [boardsim] table); "
                         "`--firmware build` builds it first")
    ap.add_argument("--trace", default=None, metavar="FILE",
                    help="with --firmware: write the board's frames, duty changes and ticks (board time) "
                         "to FILE as JSON lines")
    args = ap.parse_args(argv)
    if args.firmware is not None:
        from agents.rig.boardsim import cli_serve

        return cli_serve(args)
    emu_over, scen_over = split_overrides(args.overrides)
    try:
        cfg, port = load_config(args.config, emu_over)
        scenario = load_scenario(args.scenario, scen_over)
    except ConfigError as e:
        print(f"twotank emulate-rig: {e}", file=sys.stderr)
        return 2
    link = args.link or port
    return serve(cfg, scenario, link, log=lambda m: print(m, file=sys.stderr, flush=True))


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
    path = cfg.config
    if path and not os.path.isabs(path):
        path = str(Path(agent.loaded.path).parent / path)
    emu, port = load_config(path or None, [])
    link = cfg.link or port
    if not link:
        raise ConfigError(f"{agent.loaded.path}: emulator {agent.name}: no link path (give `link` or a rig file with a port)")
    agent.ready()  # no bus traffic: the token only tells the launcher the board is powered
    serve(emu, agent.scenario, link, log=agent.log.info, should_stop=lambda: agent.stopping)


#: ``twotank agent emulator --config DEPLOY.toml``: the emulator of a deploy file, with that
#: deploy's scenario (and its ``--set`` overrides). On the critical path: it is the rig's board.
AGENT = AgentKind("emulator", EmulatorAgentConfig, _agent_body, critical=True)


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
