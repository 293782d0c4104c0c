"""``twotank emulate-rig``: an emulated rig board on a pseudo-terminal, the command line.

Without ``--firmware``: the Python emulation of the board (:mod:`agents.hardware.emulator`, the rig
file's ``[emulator]`` table). With ``--firmware ELF``: the rig's compiled firmware in the AVR
simulator (:mod:`agents.hardware.boardsim`, the rig file's ``[boardsim]`` table). Either way the
scenario's plant is behind the board, its pty is linked at ``--link`` (default: the rig file's
port), stdout carries one line per (re)plug (the pty's path) and SIGUSR1 / SIGUSR2 / SIGTERM are
the cable, the reset button and the stop.
"""

from __future__ import annotations

import argparse
import sys

from agents.core.config import ConfigError
from agents.hardware import boardsim, emulator
from agents.hardware.config import EmulatorConfig, split_overrides
from agents.loop.scenario import load_scenario


def parser() -> argparse.ArgumentParser:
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
                         "Python emulation (agents.hardware.boardsim; the rig file's [boardsim] table); "
                         "`--firmware build` builds it first")
    ap.add_argument("--control", default=None, metavar="FIFO",
                    help="create a control FIFO there (default: the rig file's [emulator] control) and take "
                         "commands from it: `level 1 12.5` puts tank 1 at 12.5 cm, `levels 12.5 8` both "
                         "(the calibration rehearsal)")
    ap.add_argument("--trace", default=None, metavar="FILE",
                    help="with --firmware: write the board's frames, duty changes and ticks (board time) "
                         "to FILE as JSON lines")
    return ap


def cli(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if args.firmware is not None:
        return boardsim.cli_serve(args)
    emu_over, scen_over = split_overrides(args.overrides, EmulatorConfig)
    try:
        if args.control is not None:
            emu_over.append(f"control={args.control}")
        cfg, port, outputs = emulator.load_config(args.config, emu_over)
        scenario = load_scenario(args.scenario, scen_over)
    except ConfigError as e:
        print(f"twotank emulate-rig: {e}", file=sys.stderr)
        return 2
    link = args.link or port
    try:
        return emulator.serve(cfg, scenario, link, log=lambda m: print(m, file=sys.stderr, flush=True), driven=outputs)
    except ConfigError as e:  # the control FIFO's path is taken
        print(f"twotank emulate-rig: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
