"""The board simulator: the rig's compiled firmware running in simavr, closed over the plant model.

``twotank emulate-rig --firmware ELF`` (and the ``boardsim`` agent kind of a deploy file) starts the
C harness of deploy/arduino/boardsim (an ATmega2560 at 16 MHz running the firmware's .elf
unmodified, paced to the wall clock, its UART0 on a pseudo-terminal) and plays the rig around the
board: the tanks, the sensors and the pump. Where :mod:`agents.rig.emulator` re-implements
PROTOCOL.md in Python, here the firmware itself answers the host, so its frame parser, watchdog,
PWM scaling and ADC reads are what the bridge talks to.

Where the plant runs: here, in Python, beside the harness, over a pipe (the harness's stdin and
stdout, one line per message; the protocol is in the harness's header). The plant is
:class:`agents.rig.emulator.Tanks`, the sim plant's own kernel (:func:`agents.plant.model.step`):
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

Protocol v2 (digital outputs: a valve, an auxiliary pump) is not in the firmware yet; when it is,
the harness reports the new output pins as it reports pin 9 (a ``do`` line) and :meth:`Rig.on_outputs`
gives them to the plant; that method is the hook.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import math
import os
import random
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated, Literal

import msgspec
from msgspec import Meta

from agents.plant.model import PlantParams
from agents.rig import protocol as proto
from agents.rig.calibration import Calibration, SensorCal
from agents.rig.emulator import Tanks
from agents.runtime.config import ConfigError, apply_overrides, decode, read_toml
from agents.scenario import Scenario, load_scenario

_Cfg = dict(frozen=True, forbid_unknown_fields=True)

ARDUINO_DIR = Path(__file__).resolve().parent.parent.parent / "deploy" / "arduino"


class BoardSimConfig(msgspec.Struct, **_Cfg):
    """The simulated board (the ``[boardsim]`` table of a rig file).

    firmware: the firmware's .elf ("" = build deploy/arduino/build.sh into the build cache, again
      whenever the sketch is newer). harness: the simulator binary ("" = build
      deploy/arduino/build-boardsim.sh likewise). mcu, freq_hz, avcc_v: the MCU, its clock and its
      analog supply (the ADC reference of the Mega: 5 V). pump_max_v: the pump voltage at 100 %
      duty (the motor driver's supply). pump_dead_zone_v: below it the pump moves no water.
      noise_v: rms noise on each sensor voltage (seeded by ``seed``). plant: PlantParams fields
      overriding the scenario's plant (model mismatch). tick_ms: how often (board time) the plant
      is advanced and the ADC inputs updated. speed: simulated seconds per wall second (1 =
      realtime, as a rig is; 0 = as fast as the host allows). reset_on_replug: the MCU reboots when
      the cable is plugged back (a USB-powered Mega).
    """

    firmware: str = ""
    harness: str = ""
    mcu: str = "atmega2560"
    freq_hz: Annotated[int, Meta(ge=1_000_000, le=32_000_000, multiple_of=1_000_000)] = 16_000_000
    avcc_v: Annotated[float, Meta(ge=1.0, le=6.0)] = 5.0
    pump_max_v: Annotated[float, Meta(gt=0.0, le=48.0)] = 12.0
    pump_dead_zone_v: Annotated[float, Meta(ge=0.0, le=12.0)] = 0.0
    noise_v: Annotated[float, Meta(ge=0.0, le=5.0)] = 0.0
    seed: int = 0
    plant: dict[str, float] = {}
    tick_ms: Annotated[float, Meta(ge=0.1, le=100.0)] = 10.0
    speed: Annotated[float, Meta(ge=0.0, le=100.0)] = 1.0
    reset_on_replug: bool = True

    def __post_init__(self):
        unknown = set(self.plant) - set(PlantParams.__struct_fields__)
        if unknown:
            raise ValueError(f"plant: unknown field(s) {sorted(unknown)}; known: {', '.join(PlantParams.__struct_fields__)}")
        if self.plant:
            msgspec.structs.replace(PlantParams(), **self.plant)  # a bad value fails here, named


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

    def __init__(self, cfg: BoardSimConfig, cal: Calibration, scenario: Scenario, trace=None):
        plant = msgspec.structs.replace(scenario.plant_params(), **cfg.plant) if cfg.plant else scenario.plant_params()
        self.cfg, self.cal = cfg, cal
        self.tanks = Tanks(plant, scenario, 0.0, cfg.pump_dead_zone_v)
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

    def volts(self) -> float:
        return self.duty / 255.0 * self.cfg.pump_max_v

    def advance(self, t: float) -> None:
        self.tanks.advance(t, self.volts())
        self.t = max(self.t, t)

    def adc_line(self) -> bytes:
        m1 = sensor_mv(self.tanks.h1, self.cal.h1, self.cfg.noise_v, self.rng, self.avcc_mv)
        m2 = sensor_mv(self.tanks.h2, self.cal.h2, self.cfg.noise_v, self.rng, self.avcc_mv)
        return b"a %d %d\n" % (m1, m2)

    def _trace(self, **rec) -> None:
        if self.trace is not None:
            self.trace.write(json.dumps(rec) + "\n")

    def on_outputs(self, t: float, outputs: int) -> None:
        """Protocol v2's digital outputs (valve, auxiliary pump) at board time t: not in the
        firmware yet. The harness will report them (a ``do`` line) and this gives them to the plant."""
        self._trace(t=t, ev="outputs", value=outputs)

    def on_line(self, line: str) -> bytes | None:
        tag, _, rest = line.partition(" ")
        f = rest.split()
        if tag == "t":  # t T DUTY WALL CPU SLIP
            t = int(f[0]) / 1e6
            self.advance(t)
            self.tick = (t, int(f[2]) / 1e6, int(f[3]) / 1e6, int(f[4]) / 1e6)
            self._trace(t=t, ev="tick", wall=self.tick[1], cpu=self.tick[2], slip=self.tick[3],
                        h1=self.tanks.h1, h2=self.tanks.h2, duty=self.duty)
            return self.adc_line()
        if tag == "d":  # d T DUTY: the duty in force until T was the old one
            t = int(f[0]) / 1e6
            self.advance(t)
            self.duty = int(f[1])
            self._trace(t=t, ev="duty", duty=self.duty, u=self.volts())
            if self.last_p is not None:
                self.to_duty.append(t - self.last_p)
                self.last_p = None
            return None
        if tag == "tx":
            self._board_bytes(int(f[0]) / 1e6, bytes.fromhex(f[1]))
            return None
        if tag == "rx":
            self._host_bytes(int(f[0]) / 1e6, bytes.fromhex(f[1]))
            return None
        if tag == "reset":
            t = int(f[0]) / 1e6
            self.resets += 1
            self.host.reset_sequence()
            self.board.reset_sequence()
            self._trace(t=t, ev="reset")
            return None
        if tag == "pty":
            self.pty_path = rest.strip()
            return None
        if tag == "unplugged":
            self._trace(t=int(f[0]) / 1e6, ev="unplugged")
        return None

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

def load_config(path: str | None, overrides: list[str]) -> tuple[BoardSimConfig, Calibration, str | None, Path | None]:
    """(BoardSimConfig from a rig file's ``[boardsim]`` table with overrides, its calibration, its
    ``port``, its folder); defaults without a file."""
    doc, cal_doc, port, source, base = {}, {}, None, "boardsim config", None
    if path:
        raw = read_toml(path)
        doc, cal_doc, port = raw.get("boardsim", {}), raw.get("calibration", {}), raw.get("port")
        source, base = f"{path} [boardsim]", Path(path).resolve().parent
    apply_overrides(doc, overrides)
    cfg = decode(doc, BoardSimConfig, source)
    cal = decode(cal_doc, Calibration, f"{path} [calibration]") if cal_doc else Calibration()
    return cfg, cal, port, base


def split_overrides(overrides: list[str]) -> tuple[list[str], list[str]]:
    """(board overrides, scenario overrides): by whether the key's head is a BoardSimConfig field."""
    board, scen = [], []
    for item in overrides:
        head = item.partition("=")[0].strip().split(".")[0]
        (board if head in BoardSimConfig.__struct_fields__ else scen).append(item)
    return board, scen


def serve(cfg: BoardSimConfig, cal: Calibration, scenario: Scenario, link: str | None, firmware: Path,
          harness: Path, log=print, should_stop=None, trace_path: str | None = None, on_ready=None) -> dict:
    """Run the harness with the firmware and the rig around it until SIGTERM/SIGINT (or, when
    ``should_stop`` is given, until it returns True), or the harness ends. Returns the figures
    (:meth:`Rig.figures`). ``on_ready(path)`` is called when the pty first exists. Raises
    RuntimeError if the harness fails (it names the exit status and its last words)."""
    stop = {"stop": False, "usr1": 0, "usr2": 0}
    rfd, wfd = os.pipe()
    os.set_blocking(rfd, False)
    os.set_blocking(wfd, False)
    old_wakeup = signal.set_wakeup_fd(wfd)
    handlers = [(signal.SIGUSR1, lambda *_: stop.__setitem__("usr1", stop["usr1"] + 1)),
                (signal.SIGUSR2, lambda *_: stop.__setitem__("usr2", stop["usr2"] + 1))]
    if should_stop is None:
        handlers += [(signal.SIGTERM, lambda *_: stop.__setitem__("stop", True)),
                     (signal.SIGINT, lambda *_: stop.__setitem__("stop", True))]
        should_stop = lambda: stop["stop"]  # noqa: E731
    prev = {s: signal.signal(s, h) for s, h in handlers}
    trace = open(trace_path, "w", buffering=1) if trace_path else None  # line by line: readable while running
    rig = Rig(cfg, cal, scenario, trace)
    args = [str(harness), "--elf", str(firmware), "--mcu", cfg.mcu, "--freq-hz", str(cfg.freq_hz),
            "--avcc-mv", str(int(round(cfg.avcc_v * 1000))), "--tick-us", str(int(round(cfg.tick_ms * 1000))),
            "--speed", repr(cfg.speed)]
    if link:
        args += ["--link", link]
    proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0,
                            start_new_session=True)  # a Ctrl-C reaches us, and we stop it in order
    os.set_blocking(proc.stdout.fileno(), False)
    log(f"boardsim: {firmware.name} on {cfg.mcu} @ {cfg.freq_hz / 1e6:g} MHz (AVCC {cfg.avcc_v:g} V) in {harness} "
        f"(pid {proc.pid}){f', linked at {link}' if link else ''}")
    plugged, pending, ended, last_words = True, b"", False, b""
    cpu0 = time.process_time()

    def send(data: bytes) -> None:
        try:
            proc.stdin.write(data)
        except (BrokenPipeError, OSError):
            pass

    try:
        while not ended:
            if should_stop():
                break
            if stop["usr1"]:
                stop["usr1"] -= 1
                if plugged:
                    send(b"u\n")
                    log("boardsim: unplugged (pty closed)")
                else:
                    send(b"g\n" + (b"r\n" if cfg.reset_on_replug else b""))
                    log(f"boardsim: plugged in again{' (the MCU reboots)' if cfg.reset_on_replug else ''}")
                plugged = not plugged
            if stop["usr2"]:
                stop["usr2"] -= 1
                send(b"r\n")
                log("boardsim: reset button")
            r, _, _ = select.select([proc.stdout, rfd], [], [], 0.5)
            if rfd in r:
                try:
                    os.read(rfd, 64)
                except OSError:
                    pass
            if proc.stdout not in r:
                if proc.poll() is not None:
                    break
                continue
            chunk = proc.stdout.read(1 << 16)
            if not chunk:  # the harness ended
                break
            pending += chunk
            lines = pending.split(b"\n")
            pending = lines.pop()
            answer = b""
            for raw in lines:
                line = raw.decode("ascii", "replace")
                if line.startswith("end "):
                    ended = True
                    last_words = raw
                    continue
                try:
                    reply = rig.on_line(line)
                except (ValueError, IndexError):
                    log(f"boardsim: unreadable line from the harness: {line[:120]!r}")
                    continue
                if line.startswith("pty "):
                    print(rig.pty_path, flush=True)
                    log(f"boardsim: board on {rig.pty_path}")
                    if on_ready is not None:
                        on_ready(rig.pty_path)
                        on_ready = None
                if reply:
                    answer = reply  # only the newest ADC values matter
            if answer:
                send(answer)
    finally:
        send(b"q\n")
        try:
            proc.stdin.close()
        except OSError:
            pass
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        os.set_blocking(proc.stdout.fileno(), True)
        rest = proc.stdout.read() or b""
        proc.stdout.close()
        for raw in (pending + rest).split(b"\n"):
            if raw.startswith(b"end "):
                last_words = raw
            elif raw.startswith(b"t "):
                rig.on_line(raw.decode("ascii", "replace"))
        if trace is not None:
            trace.close()
        signal.set_wakeup_fd(old_wakeup)
        for s in (signal.SIGUSR1, signal.SIGUSR2):  # SIGTERM/SIGINT stay handled: a second one while
            signal.signal(s, prev[s])               # closing must not kill us with a non-zero status
        os.close(rfd)
        os.close(wfd)
    if last_words:
        f = last_words.split()
        rig.tick = (int(f[1]) / 1e6, int(f[2]) / 1e6, int(f[3]) / 1e6, int(f[4]) / 1e6)
    fig = rig.figures()
    fig["plant_cpu_s"] = time.process_time() - cpu0  # this process: the plant, the pipe, the trace
    if proc.returncode not in (0, None) and not should_stop() and not stop["stop"]:
        raise RuntimeError(f"boardsim: the harness exited with status {proc.returncode} (see its message above)")
    log("boardsim: stopped: " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in fig.items()))
    return fig


def cli_serve(args) -> int:
    """``twotank emulate-rig --firmware ELF ...`` (the emulator's command line, parsed)."""
    board_over, scen_over = split_overrides(args.overrides)
    try:
        cfg, cal, port, base = load_config(args.config, board_over)
        scenario = load_scenario(args.scenario, scen_over)
        log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
        firmware, harness = resolve_binaries(cfg, "" if args.firmware == "build" else args.firmware, base, log)
    except ConfigError as e:
        print(f"twotank emulate-rig: {e}", file=sys.stderr)
        return 2
    try:
        serve(cfg, cal, scenario, args.link or port, firmware, harness, log=log, trace_path=args.trace)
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
    path = cfg.config
    if path and not os.path.isabs(path):
        path = str(Path(agent.loaded.path).parent / path)
    board, cal, port, base = load_config(path or None, [])
    link = cfg.link or port
    if not link:
        raise ConfigError(f"{agent.loaded.path}: boardsim {agent.name}: no link path (give `link` or a rig file with a port)")
    firmware, harness = resolve_binaries(board, cfg.firmware, base, agent.log.info)
    fig = serve(board, cal, agent.scenario, link, firmware, harness, log=agent.log.info,
                should_stop=lambda: agent.stopping, trace_path=cfg.trace or None,
                on_ready=lambda _p: agent.ready())  # the token says: the board is powered, its port is there
    agent.event("boardsim.stats", "board simulator: " + ", ".join(
        f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in fig.items()), data=fig)


def main(argv: list[str]) -> int:
    """``twotank agent boardsim --config DEPLOY.toml``: the board simulator of a deploy file, with
    that deploy's scenario (and its ``--set`` overrides)."""
    from agents.runtime.agent import run_agent

    return run_agent("boardsim", argv, _agent_body)


def cli(argv: list[str]) -> int:
    """``python -m agents.rig.boardsim`` = ``twotank emulate-rig --firmware``."""
    from agents.rig.emulator import cli as emulator_cli

    return emulator_cli(["--firmware", "build", *argv] if "--firmware" not in argv else argv)


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
