"""``twotank calibrate --config RIG.toml [--level H1,H2]...``: fit the sensors, write the rig file.

For each known pair of levels (typed at the prompt, or given with ``--level`` for scripts and
tests), it averages ``--samples`` raw readings of both sensors from the board, then fits
level_cm = gain·V + offset per sensor (:func:`agents.hardware.calibration.fit`) and rewrites the
``[calibration.h1]`` / ``[calibration.h2]`` tables of the rig file (the rest of the file is kept).
The pump is held off throughout (the board is sent ``V``, which stops it).

``--rehearse FIFO`` rehearses it on the emulated rig: before each point the emulator behind the
control FIFO (``twotank emulate-rig --control FIFO``) is told to put its tanks at the levels, so the
readings change as a real rig's do. Readings that do not change between points (a sensor not
connected, a level not really changed) are said as such.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
import tomllib
from pathlib import Path

import msgspec
import serial

from agents.hardware import protocol as proto
from agents.hardware.config import RigFile
from agents.hardware.calibration import SensorCal, fit
from agents.core.config import ConfigError, decode, read_toml


def parse_levels(text: str) -> tuple[float, float]:
    """``"H1,H2"`` or ``"H1 H2"`` (cm) → (h1, h2); ValueError naming the text."""
    parts = [x for x in re.split(r"[,\s]+", text.strip()) if x]
    try:
        h1, h2 = (float(x) for x in parts)
    except ValueError:
        raise ValueError(f"levels {text!r}: give two numbers in cm, tank 1 then tank 2 (e.g. 10,12.5)") from None
    return h1, h2


def replace_table(text: str, header: str, values: dict[str, float]) -> str:
    """TOML ``text`` with table ``[header]`` replaced by ``values`` (appended if absent). Pure."""
    body = "".join(f"{k} = {v:.6g}\n" for k, v in values.items())
    pat = re.compile(rf"^\[{re.escape(header)}\][^\n]*\n(?:(?!\[)[^\n]*\n?)*", re.M)
    new = f"[{header}]\n{body}\n"
    if pat.search(text):
        return pat.sub(lambda _m: new, text, count=1)
    return text.rstrip("\n") + "\n\n" + new


class Board:
    """Raw readings from the board on ``port`` (the pump held off)."""

    def __init__(self, rf: RigFile):
        self.port = serial.Serial(rf.port, rf.baud, timeout=0.05)
        self.port.reset_input_buffer()
        self.parser = proto.Parser(proto.BOARD_FRAMES)
        self.port.write(proto.encode(proto.VersionReq(1)))
        self.hello = self._wait(lambda f: type(f) is proto.Hello, rf.hello_timeout_s, "hello")

    def _wait(self, want, timeout_s, what):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for f in self.parser.feed(self.port.read(256)):
                if want(f):
                    return f
        raise TimeoutError(f"no {what} from the board within {timeout_s} s")

    def average(self, n: int) -> tuple[float, float]:
        """Mean raw (adc1, adc2) over the next ``n`` samples."""
        self.port.reset_input_buffer()
        self.parser.reset_sequence()
        a1 = a2 = 0
        for _ in range(n):
            s = self._wait(lambda f: type(f) is proto.Sample, 5.0, "sample")
            a1, a2 = a1 + s.adc1, a2 + s.adc2
        return a1 / n, a2 / n

    def close(self):
        self.port.close()


def tell_emulator(fifo: str, h1: float, h2: float) -> None:
    """Write ``levels H1 H2`` to an emulator's control FIFO (``twotank emulate-rig --control``);
    OSError naming the FIFO when no emulator reads it (opened without blocking: never hangs)."""
    try:
        fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
    except OSError as e:
        raise OSError(f"rehearsal: no emulator reads the control FIFO {fifo} ({e.strerror}); start "
                      f"`twotank emulate-rig --control {fifo}`") from None
    try:
        os.write(fd, f"levels {h1!r} {h2!r}\n".encode())
    finally:
        os.close(fd)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="twotank calibrate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, metavar="RIG.toml", help="the rig file to calibrate (rewritten)")
    ap.add_argument("--port", default="", help="override the rig file's port")
    ap.add_argument("--level", action="append", default=[], metavar="H1,H2",
                    help="known levels of tank 1 and tank 2, cm (repeatable; none: prompt for them)")
    ap.add_argument("--samples", type=int, default=20, help="raw readings averaged per point (default 20)")
    ap.add_argument("--dry-run", action="store_true", help="print the fit, do not write the file")
    ap.add_argument("--rehearse", default=None, metavar="FIFO",
                    help="rehearsal on the emulated rig: before each point, tell the emulator reading this "
                         "control FIFO (`twotank emulate-rig --control FIFO`) to put the tanks at the levels")
    return ap


def _levels(given: list[tuple[float, float]]):
    """The points' levels: those given, else prompted for until an empty line."""
    if given:
        yield from given
        return
    while True:
        text = input("levels of tank 1 and tank 2 in cm (e.g. 10,12.5; empty line to finish): ")
        if not text.strip():
            return
        try:
            yield parse_levels(text)
        except ValueError as e:
            print(e)


def _read_points(board: Board, levels, args) -> tuple[list, list]:
    """(h1 points, h2 points) as (raw mean, level cm), one per level pair."""
    pts1, pts2 = [], []
    settle_s = 3 * board.hello.period_ms / 1000.0 + 0.05  # the emulator takes the levels within a period
    for h1, h2 in _levels(levels):
        if args.rehearse:
            tell_emulator(args.rehearse, h1, h2)
            time.sleep(settle_s)
        a1, a2 = board.average(args.samples)
        print(f"  h1 = {h1:g} cm: raw {a1:.1f}    h2 = {h2:g} cm: raw {a2:.1f}")
        pts1.append((a1, h1))
        pts2.append((a2, h2))
    return pts1, pts2


def cli(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    path = Path(args.config)
    try:
        rf = decode(read_toml(path), RigFile, str(path))
        levels = [parse_levels(t) for t in args.level]
    except (ConfigError, ValueError) as e:
        print(f"twotank calibrate: {e}", file=sys.stderr)
        return 2
    if args.port:
        rf = msgspec.structs.replace(rf, port=args.port)
    try:
        board = Board(rf)
    except (serial.SerialException, OSError, TimeoutError) as e:
        print(f"twotank calibrate: {rf.port}: {e}", file=sys.stderr)
        return 1
    try:
        pts1, pts2 = _read_points(board, levels, args)
    except (OSError, TimeoutError) as e:
        print(f"twotank calibrate: {e}", file=sys.stderr)
        return 1
    finally:
        board.close()
    h = board.hello
    try:
        f1 = fit(pts1, h.adc_max, h.vref_mv / 1000, sensor="h1")
        f2 = fit(pts2, h.adc_max, h.vref_mv / 1000, sensor="h2")
    except ValueError as e:  # no / bad points, or a line outside SensorCal's bounds: file untouched
        print(f"twotank calibrate: {e}", file=sys.stderr)
        return 1
    text = path.read_text(encoding="utf-8")
    for name, f in (("h1", f1), ("h2", f2)):
        print(f"{name}: level_cm = {f.cal.gain_cm_per_v:.4f} cm/V * V + {f.cal.offset_cm:+.3f} cm "
              f"(rms {f.rms_cm:.3f} cm over {f.n} points)")
        text = replace_table(text, f"calibration.{name}", {"gain_cm_per_v": f.cal.gain_cm_per_v,
                                                           "offset_cm": f.cal.offset_cm})
    decode(tomllib.loads(text), RigFile, str(path))  # never write a file the bridge cannot read
    if not args.dry_run:
        path.write_text(text, encoding="utf-8")
        print(f"wrote [calibration.h1] and [calibration.h2] of {path}")
    return 0


__all__ = ["SensorCal", "cli", "parse_levels", "replace_table"]
