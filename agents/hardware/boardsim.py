"""The board simulator: the rig's compiled firmware running in simavr, closed over the plant model.

``twotank emulate-rig --firmware ELF`` (and the ``boardsim`` agent kind of a deploy file) starts the
C harness of deploy/arduino/boardsim (an ATmega2560 at 16 MHz running the firmware's .elf
unmodified, paced to the wall clock, its UART0 on a pseudo-terminal) and plays the rig around the
board: the tanks, the sensors and the pump. Where :mod:`agents.hardware.emulator` re-implements
PROTOCOL.md in Python, here the firmware itself answers the host, so its frame parser, watchdog,
PWM scaling and ADC reads are what the bridge talks to.

Where the plant runs: here, in Python, beside the harness, over a pipe (the harness's stdin and
stdout, one line per message; the protocol is in the harness's header). The plant is
:class:`agents.hardware.tanks.Tanks`, the sim plant's own kernel (:func:`agents.kernels.plant.model.step`):
one model of the tanks in the project, not a second one in C that could drift from it; presets,
model files, plant overrides and disturbances all come for free. The cost is small: the harness
reports a tick every ``tick_ms`` of board time (and each change of pin 9's duty, within 100 µs),
the plant integrates over exactly that board time under the duty in force, and answers with the
ADC0/ADC1 voltages, which the firmware reads at most one tick (+ the pipe) later. The plant runs on
the board's clock, not the wall clock: if the host is too loaded for the simulated MCU to keep real
time, board and tanks slow down together, as one rig.

The sensors are the rig file's calibration inverted (V = (level − offset_cm) / gain_cm_per_v), plus
optional noise; the pump is ``duty/255 · pump_max_v`` with an optional dead zone. The tanks are
held at the scenario's initial levels until the first valid pump command reaches the board (as in
the emulator), so sample 0 of a run is taken at those levels.

Signals: SIGUSR1 toggles the USB cable (unplugged: the pty closes and the link is removed, the MCU
keeps running so its watchdog stops the pump; plugged back: a new pty at the same link, and with
``reset_on_replug`` the MCU reboots, as a USB-powered Mega does). SIGUSR2 presses the reset
button (the MCU reboots, the port stays). SIGTERM / SIGINT stop the harness and exit 0.

stdout carries one line per (re)plug: the pty's path. Everything else goes to stderr, ending with
the board's figures: simulated vs wall time, CPU of the harness, slip, and the latency from a
sample leaving the board to the pump command answering it reaching the board and to pin 9's duty
following it (all in board time). ``--trace FILE`` writes every board frame, host frame, duty
change and tick as JSON lines (for tests and bench/bench_boardsim.py).

Protocol v2's digital outputs (tank 1's outlet valve on pin 22, the inflow into tank 2 on pin 23):
the harness reports them as it reports pin 9's duty (an ``o`` line on each change, within 100 µs)
and ``Rig._on_outputs`` gives them to the tanks (:class:`agents.hardware.tanks.Tanks`: valve closed, no
outflow from tank 1; inflow on, ``inflow2_cm3_s`` into tank 2). The scenario's disturbances that
the rig file's ``outputs`` apply come only from those pins; the others are played by hand.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import random
import select
import subprocess
import sys
import time
from pathlib import Path
from typing import Literal, NamedTuple

import msgspec

from agents.core.config import ConfigError, apply_overrides, decode, read_toml
from agents.core.paths import DEPLOY_DIR
from agents.hardware import protocol as proto
from agents.hardware.calibration import Calibration, SensorCal
from agents.hardware.config import BoardSimConfig, board_link, rig_file_path, rig_outputs, split_overrides
from agents.hardware.signals import Signals
from agents.hardware.tanks import Tanks, plant_of
from agents.bus.registry import AgentKind
from agents.loop.scenario import Scenario, load_scenario

_Cfg = dict(frozen=True, forbid_unknown_fields=True)

ARDUINO_DIR = DEPLOY_DIR / "arduino"


# --- building the firmware and the harness --------------------------------------------------------

#: what -> (build script, output file name, sources whose change makes the output stale)
BUILDS = {
    "firmware": ("build.sh", "twotank_rig.elf", ("build.sh", "twotank_rig/twotank_rig.ino")),
    "harness": ("build-boardsim.sh", "twotank_boardsim", ("build-boardsim.sh", "boardsim/twotank_boardsim.c")),
}


def build_cache() -> Path:
    """Where built firmware and harness are kept: ``$XDG_CACHE_HOME/twotank`` (~/.cache/twotank)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "twotank"


def ensure_built(what: str, log=print) -> Path:
    """The built ``what`` ("firmware" or "harness") in the build cache, (re)built by its script of
    deploy/arduino when missing or older than its sources. Concurrent callers build once (a lock
    file). ConfigError with the script's message when the toolchain is missing or the build fails."""
    script, name, sources = BUILDS[what]
    out_dir = build_cache() / what
    out = out_dir / name
    newest = max((ARDUINO_DIR / s).stat().st_mtime for s in sources)
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir.parent / f".{what}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another agent may be building it right now
        if out.exists() and out.stat().st_mtime >= newest:
            return out
        log(f"boardsim: building the {what} with deploy/arduino/{script} into {out_dir}")
        r = subprocess.run(["bash", str(ARDUINO_DIR / script)], env={**os.environ, "BUILD_DIR": str(out_dir)},
                           capture_output=True, text=True)
        if r.returncode != 0 or not out.exists():
            raise ConfigError(f"building the {what} failed (deploy/arduino/{script}): "
                              f"{(r.stderr or r.stdout).strip()[-2000:]}")
    return out


def resolve_binaries(cfg: BoardSimConfig, firmware: str = "", base: Path | None = None, log=print) -> tuple[Path, Path]:
    """(firmware .elf, harness binary): ``firmware`` (the command line's), else the config's, else
    built; a relative config path is relative to ``base`` (the rig file's folder)."""
    def pick(given: str, what: str) -> Path:
        if not given:
            return ensure_built(what, log)
        p = Path(given)
        if base is not None and not p.is_absolute():
            p = base / p
        if not p.is_file():
            raise ConfigError(f"boardsim: {what} {p} does not exist")
        return p

    return pick(firmware or cfg.firmware, "firmware"), pick(cfg.harness, "harness")


# --- the rig around the board ----------------------------------------------------------------------

def sensor_mv(h_cm: float, cal: SensorCal, noise_v: float, rng: random.Random, avcc_mv: int) -> int:
    """The voltage (mV, 0..avcc_mv) a sensor calibrated as ``cal`` puts on its ADC pin at level h_cm."""
    v = (h_cm - cal.offset_cm) / cal.gain_cm_per_v
    if noise_v > 0:
        v += rng.gauss(0.0, noise_v)
    mv = int(round(v * 1000.0))
    return 0 if mv < 0 else (avcc_mv if mv > avcc_mv else mv)


def percentiles_ms(xs: list[float]) -> dict[str, float]:
    """p50/p99/max of durations in s, as ms (empty: {})."""
    if not xs:
        return {}
    s = sorted(xs)
    q = lambda f: s[min(len(s) - 1, int(round(f * (len(s) - 1))))]  # noqa: E731
    return {"p50_ms": q(0.5) * 1e3, "p99_ms": q(0.99) * 1e3, "max_ms": s[-1] * 1e3, "n": len(s)}


class Rig:
    """The tanks, sensors and pump around the simulated board, driven by the harness's lines (board
    time in s): ``on_line`` returns the line to answer (the ADC inputs) or None."""

    def __init__(self, cfg: BoardSimConfig, cal: Calibration, scenario: Scenario, trace=None, driven=()):
        self.cfg, self.cal = cfg, cal
        self.tanks = Tanks(plant_of(cfg.plant, scenario), scenario, 0.0, cfg.pump_dead_zone_v, driven,
                           cfg.inflow2_cm3_s)
        self.outputs = 0  #: the firmware's digital outputs (pins 22, 23) in force
        self.rng = random.Random(cfg.seed)
        self.avcc_mv = int(round(cfg.avcc_v * 1000))
        self.duty = 0
        self.t = 0.0
        self.trace = trace
        self.board = proto.Parser(proto.BOARD_FRAMES)  # what the firmware says (for the figures)
        self.host = proto.Parser(proto.HOST_FRAMES)    # what reaches it (when the experiment starts)
        self.s_start: float | None = None  # board time the current board frame's '$' went out
        self.last_sample: tuple[float, float] | None = None  # (start, end) of the last S frame
        self.last_p: float | None = None  # end of the last P frame after the last sample
        self.wire, self.round_trip, self.to_duty = [], [], []  # s: S on the wire, S end -> P end, P end -> duty
        self.tick = (0.0, 0.0, 0.0, 0.0)  # last (board, wall, cpu, slip) times, s
        self.resets = 0
        self.pty_path = ""
        self._handlers = {"t": self._on_tick, "d": self._on_duty, "o": self._on_outputs, "reset": self._on_reset,
                          "pty": self._on_pty,
                          "tx": lambda r: self._board_bytes(int(r.split()[0]) / 1e6, bytes.fromhex(r.split()[1])),
                          "rx": lambda r: self._host_bytes(int(r.split()[0]) / 1e6, bytes.fromhex(r.split()[1])),
                          "unplugged": lambda r: self._trace(t=int(r.split()[0]) / 1e6, ev="unplugged")}

    def volts(self) -> float:
        return self.duty / 255.0 * self.cfg.pump_max_v

    def advance(self, t: float) -> None:
        self.tanks.advance(t, self.volts(), self.outputs)
        self.t = max(self.t, t)

    def adc_line(self) -> bytes:
        m1 = sensor_mv(self.tanks.h1, self.cal.h1, self.cfg.noise_v, self.rng, self.avcc_mv)
        m2 = sensor_mv(self.tanks.h2, self.cal.h2, self.cfg.noise_v, self.rng, self.avcc_mv)
        return b"a %d %d\n" % (m1, m2)

    def _trace(self, **rec) -> None:
        if self.trace is not None:
            self.trace.write(json.dumps(rec) + "\n")

    def on_line(self, line: str) -> bytes | None:
        """One line of the harness (its protocol is in the harness's header): the answer to send
        back (the ADC inputs, after a tick) or None. ValueError/IndexError on a malformed line."""
        tag, _, rest = line.partition(" ")
        handler = self._handlers.get(tag)
        return handler(rest) if handler is not None else None

    def _on_tick(self, rest: str) -> bytes:  # t T DUTY WALL CPU SLIP
        f = rest.split()
        t = int(f[0]) / 1e6
        self.advance(t)
        self.tick = (t, int(f[2]) / 1e6, int(f[3]) / 1e6, int(f[4]) / 1e6)
        self._trace(t=t, ev="tick", wall=self.tick[1], cpu=self.tick[2], slip=self.tick[3],
                    h1=self.tanks.h1, h2=self.tanks.h2, duty=self.duty, outputs=self.outputs)
        return self.adc_line()

    def _on_duty(self, rest: str) -> None:  # d T DUTY: the duty in force until T was the old one
        f = rest.split()
        t = int(f[0]) / 1e6
        self.advance(t)
        self.duty = int(f[1])
        self._trace(t=t, ev="duty", duty=self.duty, u=self.volts())
        if self.last_p is not None:
            self.to_duty.append(t - self.last_p)
            self.last_p = None

    def _on_outputs(self, rest: str) -> None:  # o T BITS: the outputs in force until T were the old ones
        f = rest.split()
        t = int(f[0]) / 1e6
        self.advance(t)
        self.outputs = int(f[1])
        self._trace(t=t, ev="outputs", outputs=self.outputs)

    def _on_reset(self, rest: str) -> None:
        self.resets += 1
        self.host.reset_sequence()
        self.board.reset_sequence()
        self._trace(t=int(rest.split()[0]) / 1e6, ev="reset")

    def _on_pty(self, rest: str) -> None:
        self.pty_path = rest.strip()

    def _board_bytes(self, t: float, data: bytes) -> None:
        if b"$" in data:
            self.s_start = t
        for fr in self.board.feed(data):
            rec = {"t": t, "ev": type(fr).__name__, **fr._asdict()}
            if type(fr) is proto.Sample:
                start = self.s_start if self.s_start is not None else t
                rec["t_start"] = start
                self.wire.append(t - start)
                self.last_sample, self.last_p = (start, t), None
            self._trace(**rec)

    def _host_bytes(self, t: float, data: bytes) -> None:
        for fr in self.host.feed(data):
            self._trace(t=t, ev=type(fr).__name__, **fr._asdict())
            if type(fr) is proto.PumpCmd:
                self.tanks.start(t)  # the experiment starts with the first pump command
                if self.last_sample is not None and self.last_p is None:
                    self.round_trip.append(t - self.last_sample[1])
                    self.last_p = t
                elif self.last_p is not None:
                    self.last_p = t

    def figures(self) -> dict[str, float]:
        """Board time, wall time, harness CPU, slip (s), their ratios, and the latencies (ms)."""
        t, wall, cpu, slip = self.tick
        out = {"board_s": t, "wall_s": wall, "cpu_s": cpu, "slip_s": slip,
               "board_per_wall": t / wall if wall > 0 else math.nan,
               "cpu_per_wall": cpu / wall if wall > 0 else math.nan, "resets": self.resets}
        for name, xs in (("sample_wire", self.wire), ("sample_to_cmd", self.round_trip), ("cmd_to_duty", self.to_duty)):
            out.update({f"{name}_{k}": v for k, v in percentiles_ms(xs).items()})
        c = self.host.counters()
        out["host_frames_bad"] = c.corrupted + c.truncated + c.out_of_order
        return out


# --- running it -------------------------------------------------------------------------------------

class Setup(NamedTuple):
    """What a rig file says of its simulated board: the ``[boardsim]`` table, the calibration (the
    sensors are its inverse), the ``port``, the file's folder, the ``outputs`` wired."""

    cfg: BoardSimConfig
    cal: Calibration
    port: str | None
    base: Path | None
    outputs: list[str]


def load_config(path: str | None, overrides: list[str]) -> Setup:
    """The Setup of a rig file (its ``[boardsim]`` table with overrides); defaults without a file."""
    doc, cal_doc, port, source, base, outputs = {}, {}, None, "boardsim config", None, []
    if path:
        raw = read_toml(path)
        doc, cal_doc, port = raw.get("boardsim", {}), raw.get("calibration", {}), raw.get("port")
        source, base, outputs = f"{path} [boardsim]", Path(path).resolve().parent, rig_outputs(raw, path)
    apply_overrides(doc, overrides)
    cfg = decode(doc, BoardSimConfig, source)
    cal = decode(cal_doc, Calibration, f"{path} [calibration]") if cal_doc else Calibration()
    return Setup(cfg, cal, port, base, outputs)


class Harness:
    """The harness process (deploy/arduino/boardsim) and its pipe: ``send`` a command line,
    ``lines`` the complete lines it wrote, ``close`` it and keep its last ``end`` line."""

    def __init__(self, cfg: BoardSimConfig, firmware: Path, harness: Path, link: str | None):
        args = [str(harness), "--elf", str(firmware), "--mcu", cfg.mcu, "--freq-hz", str(cfg.freq_hz),
                "--avcc-mv", str(int(round(cfg.avcc_v * 1000))), "--tick-us", str(int(round(cfg.tick_ms * 1000))),
                "--speed", repr(cfg.speed)] + (["--link", link] if link else [])
        self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0,
                                     start_new_session=True)  # a Ctrl-C reaches us; we stop it in order
        os.set_blocking(self.proc.stdout.fileno(), False)
        self.pending = b""
        self.end_line = ""  #: the harness's last words: "end T WALL CPU SLIP"

    def send(self, data: bytes) -> None:
        try:
            self.proc.stdin.write(data)
        except (BrokenPipeError, OSError):
            pass  # it ended: the loop sees its stdout close

    def lines(self) -> list[str] | None:
        """The complete lines available now ([] if none), None once the harness has ended."""
        try:
            chunk = self.proc.stdout.read(1 << 16)
        except BlockingIOError:
            return []
        if chunk is None:
            return []
        if not chunk:
            return None
        lines = (self.pending + chunk).split(b"\n")
        self.pending = lines.pop()
        out = [raw.decode("ascii", "replace") for raw in lines]
        for line in out:
            if line.startswith("end "):
                self.end_line = line
        return out

    def close(self) -> list[str]:
        """Stop it ("q", end of input; killed after 5 s); the lines it wrote meanwhile."""
        self.send(b"q\n")
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.set_blocking(self.proc.stdout.fileno(), True)
        rest = self.pending + (self.proc.stdout.read() or b"")
        self.proc.stdout.close()
        out = [raw.decode("ascii", "replace") for raw in rest.split(b"\n")]
        self.end_line = next((x for x in reversed(out) if x.startswith("end ")), self.end_line)
        return out


def _figures_line(fig: dict) -> str:
    return ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in fig.items())


def serve(cfg: BoardSimConfig, cal: Calibration, scenario: Scenario, link: str | None, firmware: Path,
          harness: Path, log=print, should_stop=None, trace_path: str | None = None, on_ready=None,
          driven=()) -> dict:
    """Run the harness with the firmware and the rig around it until SIGTERM/SIGINT (or, when
    ``should_stop`` is given, until it returns True), or the harness ends. Returns the figures
    (:meth:`Rig.figures`). ``on_ready(path)`` is called when the pty first exists. ``driven``: the
    rig file's outputs (their disturbances come from the firmware's output pins). Raises
    RuntimeError if the harness fails (naming its exit status; its own message is on stderr)."""
    sig = Signals(own_stop=should_stop is None)
    stopped = should_stop or sig.stopped
    trace = open(trace_path, "w", buffering=1) if trace_path else None  # line by line: readable while running
    rig = Rig(cfg, cal, scenario, trace, driven)
    h = Harness(cfg, firmware, harness, link)
    log(f"boardsim: {firmware.name} on {cfg.mcu} @ {cfg.freq_hz / 1e6:g} MHz (AVCC {cfg.avcc_v:g} V) in {harness} "
        f"(pid {h.proc.pid}){f', linked at {link}' if link else ''}")
    plugged, cpu0 = True, time.process_time()
    try:
        while not stopped():
            if sig.take("usr1"):
                h.send(b"u\n" if plugged else b"g\n" + (b"r\n" if cfg.reset_on_replug else b""))
                log("boardsim: unplugged (pty closed)" if plugged else
                    f"boardsim: plugged in again{' (the MCU reboots)' if cfg.reset_on_replug else ''}")
                plugged = not plugged
            if sig.take("usr2"):
                h.send(b"r\n")
                log("boardsim: reset button")
            r, _, _ = select.select([h.proc.stdout, sig.fd], [], [], 0.5)
            if sig.fd in r:
                sig.drain()
            lines = h.lines() if h.proc.stdout in r else []
            if lines is None or h.end_line:
                break
            answer = b""
            for line in lines:
                answer = _on_line(rig, line, log, on_ready) or answer  # only the newest ADC values matter
                if rig.pty_path and on_ready is not None:
                    on_ready(rig.pty_path)
                    on_ready = None
            if answer:
                h.send(answer)
    finally:
        for line in h.close():
            if line.startswith("t "):
                rig.on_line(line)
        if trace is not None:
            trace.close()
        sig.close()
    if h.end_line:
        f = h.end_line.split()
        rig.tick = (int(f[1]) / 1e6, int(f[2]) / 1e6, int(f[3]) / 1e6, int(f[4]) / 1e6)
    fig = rig.figures()
    fig["plant_cpu_s"] = time.process_time() - cpu0  # this process: the plant, the pipe, the trace
    if h.proc.returncode not in (0, None) and not stopped():
        raise RuntimeError(f"boardsim: the harness exited with status {h.proc.returncode} (see its message above)")
    log("boardsim: stopped: " + _figures_line(fig))
    return fig


def _on_line(rig: Rig, line: str, log, on_ready) -> bytes | None:
    """One line of the harness into the rig; a new pty's path goes to stdout (one line per plug)."""
    try:
        reply = rig.on_line(line)
    except (ValueError, IndexError):
        log(f"boardsim: unreadable line from the harness: {line[:120]!r}")
        return None
    if line.startswith("pty "):
        print(rig.pty_path, flush=True)
        log(f"boardsim: board on {rig.pty_path}")
    return reply


def cli_serve(args) -> int:
    """``twotank emulate-rig --firmware ELF ...`` (the emulator's command line, parsed)."""
    board_over, scen_over = split_overrides(args.overrides, BoardSimConfig)
    try:
        su = load_config(args.config, board_over)
        scenario = load_scenario(args.scenario, scen_over)
        log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
        firmware, harness = resolve_binaries(su.cfg, "" if args.firmware == "build" else args.firmware, su.base, log)
    except ConfigError as e:
        print(f"twotank emulate-rig: {e}", file=sys.stderr)
        return 2
    try:
        serve(su.cfg, su.cal, scenario, args.link or su.port, firmware, harness, log=log, trace_path=args.trace,
              driven=su.outputs)
    except RuntimeError as e:
        print(f"twotank emulate-rig: {e}", file=sys.stderr)
        return 1
    return 0


# --- as an agent of a deploy file -----------------------------------------------------------------

class BoardSimAgentConfig(msgspec.Struct, **_Cfg):
    """The board simulator as an entry of a deploy file (``kind = "boardsim"``, next to ``emulator``):
    ``config`` the rig file (relative to the deploy file) whose ``[boardsim]`` table, calibration
    and ``port`` it uses; ``link`` overrides the port; ``firmware`` overrides the table's .elf;
    ``trace`` writes the board's trace (JSON lines) there. On a real lab the entry is absent."""

    kind: Literal["boardsim"] = "boardsim"
    config: str = ""
    link: str = ""
    firmware: str = ""
    trace: str = ""
    host: str = ""


def _agent_body(agent) -> None:
    cfg: BoardSimAgentConfig = agent.config
    su = load_config(rig_file_path(cfg.config, agent.loaded.path), [])
    link = board_link(cfg.link, su.port, f"{agent.loaded.path}: boardsim {agent.name}")
    firmware, harness = resolve_binaries(su.cfg, cfg.firmware, su.base, agent.log.info)
    fig = serve(su.cfg, su.cal, agent.scenario, link, firmware, harness, log=agent.log.info,
                should_stop=lambda: agent.stopping, trace_path=cfg.trace or None, driven=su.outputs,
                on_ready=lambda _p: agent.ready())  # the token says: the board is powered, its port is there
    agent.event("boardsim.stats", "board simulator: " + _figures_line(fig), data=fig)


#: ``twotank agent boardsim --config DEPLOY.toml``: the board simulator of a deploy file, with that
#: deploy's scenario (and its ``--set`` overrides). Not placed on the critical core (simavr is a
#: busy process of its own; before the registry no CPU role was given to it either).
AGENT = AgentKind("boardsim", BoardSimAgentConfig, _agent_body, placed=False)

