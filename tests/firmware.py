"""Helpers of the firmware-in-the-loop tests: build the firmware and the board simulator once per
session (a missing toolchain skips, or fails under CI=true), start `twotank emulate-rig --firmware`
as a user does, talk to it as a bare host over a real pty, read its board-time trace."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from agents.hardware import protocol as p

ROOT = Path(__file__).resolve().parent.parent
ARDUINO = ROOT / "deploy" / "arduino"
TOOLS = ("avr-gcc", "avr-g++", "cc", "pkg-config")


def build(tmp_root: Path) -> tuple[Path, Path]:
    """(firmware .elf, harness): built with deploy/arduino/build.sh and build-boardsim.sh into
    tmp_root. Skips when the toolchain is not installed, unless CI=true (then: fail)."""
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if not missing and subprocess.run(["pkg-config", "--exists", "simavr"]).returncode != 0:
        missing.append("libsimavr-dev")
    if missing:
        msg = (f"firmware-in-the-loop toolchain missing: {', '.join(missing)} (apt-get install gcc-avr avr-libc "
               "arduino-core-avr simavr libsimavr-dev libsimavrparts1 libelf-dev pkg-config)")
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    out = {}
    for script, name, what in (("build.sh", "twotank_rig.elf", "firmware"),
                               ("build-boardsim.sh", "twotank_boardsim", "harness")):
        d = tmp_root / what
        r = subprocess.run(["bash", str(ARDUINO / script)], env={**os.environ, "BUILD_DIR": str(d)},
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, f"{script} failed:\n{r.stdout}\n{r.stderr}"
        out[what] = d / name
    return out["firmware"], out["harness"]


def rig_file(path: Path, link: str, harness: Path, firmware: Path, extra: str = "") -> Path:
    """A rig file for the simulated board: the paper's calibration, the built binaries."""
    path.write_text(f"""
description = "firmware in the loop (tests)"
port = "{link}"
baud = 115200
board_watchdog_ms = 500
[calibration.h1]
gain_cm_per_v = 9.3458
offset_cm = 0.0
[calibration.h2]
gain_cm_per_v = 8.5106
offset_cm = 0.0
[boardsim]
firmware = "{firmware}"
harness = "{harness}"
{extra}
""")
    return path


class Board:
    """`twotank emulate-rig --firmware ELF` as a subprocess, with its trace file."""

    def __init__(self, tmp: Path, binaries, *sets: str, scenario: str = "paper-nominal", name: str = "board"):
        firmware, harness = binaries
        self.link = str(tmp / f"{name}-link")
        self.trace_path = tmp / f"{name}-trace.jsonl"
        self.log_path = tmp / f"{name}.log"
        args = [sys.executable, "-m", "agents.apps.cli", "emulate-rig", "--firmware", str(firmware), "--link", self.link,
                "--scenario", scenario, "--trace", str(self.trace_path), "--set", f"harness={harness}"]
        for s in sets:
            args += ["--set", s]
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=self.log, text=True, cwd=ROOT,
                                     env={**os.environ, "PYTHONPATH": str(ROOT)})
        line = self.proc.stdout.readline().strip()
        assert line.startswith("/dev/"), f"no pty from the board simulator: {line!r}\n{self.log_path.read_text()}"

    def trace(self) -> list[dict]:
        """The trace so far (board time ``t`` in s)."""
        text = self.trace_path.read_text()
        return [json.loads(x) for x in text.splitlines()[:-1] if x]  # the last line may be half written

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            rc = self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait(10)
        self.log.close()
        return rc


class Host:
    """A bare host on the port: writes frames (or raw bytes), collects board frames."""

    def __init__(self, link: str):
        self.port = serial.Serial(link, 115200, timeout=0.05)
        self.port.reset_input_buffer()
        self.parser = p.Parser(p.BOARD_FRAMES)
        self.seq = 0
        self.sent = bytearray()  #: every byte written (for a mirror receiver)

    def read(self) -> bytes:
        """What the board has sent: as soon as one byte is there (at most the port's 50 ms timeout),
        with whatever else has arrived by then. (``port.read(512)`` would wait the whole timeout
        for 512 bytes: every frame a 50 ms late, every sample answered up to 50 ms late.)"""
        data = self.port.read(1)
        return data + self.port.read(self.port.in_waiting) if data else data

    def write(self, data: bytes) -> None:
        self.sent.extend(data)
        self.port.write(data)

    def send(self, make) -> int:
        self.seq += 1
        self.write(p.encode(make(self.seq)))
        return self.seq

    def take_sent(self) -> bytes:
        out = bytes(self.sent)
        self.sent.clear()
        return out

    def frames(self, duration_s: float, pump_mv: int | None = None, until=None) -> list:
        """Board frames over ``duration_s`` (or until ``until(frame)`` is true); answer each sample
        with P(pump_mv) if given."""
        out, end = [], time.monotonic() + duration_s
        while time.monotonic() < end:
            for f in self.parser.feed(self.read()):
                out.append(f)
                if pump_mv is not None and type(f) is p.Sample:
                    self.send(lambda s: p.PumpCmd(s, pump_mv))
                if until is not None and until(f):
                    return out
        return out

    def samples_n(self, n: int, pump_mv: int | None = None, timeout_s: float = 60.0) -> list:
        """The next ``n`` samples (n periods of board time, however slow the loaded host makes the
        board), answering each with P(pump_mv) if given."""
        got: list = []
        end = time.monotonic() + timeout_s
        while len(got) < n and time.monotonic() < end:
            for f in self.parser.feed(self.read()):
                if type(f) is p.Sample:
                    got.append(f)
                    if pump_mv is not None:
                        self.send(lambda s: p.PumpCmd(s, pump_mv))
        assert len(got) >= n, f"{len(got)} of {n} samples within {timeout_s} s"
        return got

    def next_sample(self, timeout_s: float = 15.0, after_seq: int | None = None):
        """The next sample frame (with seq > after_seq if given)."""
        got = self.frames(timeout_s, until=lambda f: type(f) is p.Sample and (after_seq is None or f.seq > after_seq))
        s = [f for f in got if type(f) is p.Sample]
        assert s, f"no sample within {timeout_s} s"
        return s[-1]

    def hello(self, timeout_s: float = 15.0):
        self.send(p.VersionReq)
        got = self.frames(timeout_s, until=lambda f: type(f) is p.Hello)
        assert got and type(got[-1]) is p.Hello, f"no hello within {timeout_s} s"
        return got[-1]

    def close(self):
        self.port.close()


def samples(frames):
    return [f for f in frames if type(f) is p.Sample]
