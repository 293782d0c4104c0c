"""``twotank run``'s command line: parse, check the deploy file and ``--out`` before anything
starts (exit 2 naming what is wrong), run, print the comparison table."""

from __future__ import annotations

import argparse
import json
import getpass
import os
import sys
from pathlib import Path

from agents.core.config import ConfigError, read_toml
from agents.core.paths import output_dir
from agents.apps.launcher.lab import run
from agents.apps.launcher.limited import run_limited, said
from agents.bus.toolsession import add_connect, normalize_endpoint
from agents.bus.deploy import load_deploy
from agents.loop.scenario import absolute_file_overrides
from agents.core.summary import default_out_dir, format_table, read_summary


#: CPU time and wall time of ``--predict`` of a law file, in its limited child, at most (s)
PREDICT_CPU_S, PREDICT_TIMEOUT_S = 300, 600.0


def parser() -> argparse.ArgumentParser:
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
    add_connect(ap, required=False, help="the router to use, one that runs on its own (repeatable; replaces "
                "zenoh.connect, for the launcher and every agent it starts; no router is started), e.g. "
                "tls/10.0.0.2:7447")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--host", metavar="HOST", default=None,
                    help="a lab across hosts: start only the agents whose `host` is HOST and supervise every "
                         "agent of the deploy file (tokens, trace, summary.json); default: start them all here")
    ap.add_argument("--no-table", action="store_true", help="do not print the comparison table at the end")
    ap.add_argument("--operator", metavar="NAME", default=default_operator(),
                    help="who runs it, in the run's manifest (default: $USER, else the login name)")
    ap.add_argument("--note", action="append", default=[], dest="notes", metavar="TEXT",
                    help="a note for the run's manifest (what, why, what was special); repeatable")
    ap.add_argument("--gate", choices=("on", "off"), default="on",
                    help="the safety gate before a rig or boardsim plant side (default on: the law runs on the "
                         "batch engine over the rig's plants first, and a failed criterion refuses the run, "
                         "exit code 3); off: the instructor's, written into the manifest")
    ap.add_argument("--predict", action="store_true",
                    help="before the run, predict each figure's band from the rigs' model files (twotank predict) "
                         "into DIR/prediction.json; twotank report DIR holds the measured figures against it")
    ap.add_argument("--predict-variants", type=int, default=200, metavar="N", help="plants for --predict (default 200)")
    return ap


def cli(argv: list[str]) -> int:
    """``twotank run``: see ``twotank run --help``; the exit code of :func:`agents.apps.launcher.lab.run`."""
    args = parser().parse_args(argv)
    # model files given on the command line are relative to this directory; the agents run elsewhere
    args.overrides = absolute_file_overrides(args.overrides)
    try:
        connect = [normalize_endpoint(ep) for ep in args.connect]
    except ConfigError as e:
        print(f"twotank run: error: --connect: {e}", file=sys.stderr)
        return 2
    if connect:  # as overrides: the agents it starts get them too (--set), and the manifest says them
        args.overrides += [f"zenoh.connect={json.dumps(connect)}", "router.start=false"]
    try:
        not_a_scenario(args.deploy)
        loaded = load_deploy(args.deploy, args.overrides)
        out = output_dir(args.out or default_out_dir(Path(args.deploy).stem), empty=True)
    except ConfigError as e:
        print(f"twotank run: error: {e}", file=sys.stderr)
        return 2
    if args.predict and not predicted(args, loaded, out):
        return 2
    rc = run(loaded, args.overrides, out, progress=not args.no_progress, host=args.host, operator=args.operator,
             notes=args.notes, command=["twotank", "run", *argv], gate=args.gate)
    if rc == 0 and not args.no_table and (out / "summary.json").is_file():
        print(format_table(read_summary(out / "summary.json")))
    return rc


def predicted(args, loaded, out: Path) -> bool:
    """``--predict``: the prediction of every rig into ``out/prediction.json`` (printed); False
    (the error printed) when it cannot be made. A law file (a user's code, run only by its
    controller) is predicted in a limited child process (``twotank predict``), not in this one."""
    if loaded.law_files():
        return predicted_apart(args, Path(out).resolve() / "prediction.json")
    # lazy: agents.apps.predict (the batch engine) costs ~20 ms of import (python -X importtime) that
    # a run without --predict does not need
    from agents.apps import predict as P

    try:
        pred = P.predict(args.deploy, overrides=args.overrides, n=args.predict_variants)
    except (ConfigError, ValueError) as e:
        print(f"twotank run: error: --predict: {e}", file=sys.stderr)
        return False
    print("\n".join(P.table(pred)))
    print(f"wrote {P.write(pred, out / 'prediction.json')}")
    return True


def predicted_apart(args, path: Path) -> bool:
    """``twotank predict DEPLOY --set ... --out PATH`` in a limited child (:mod:`.limited`), its
    table printed; False (its error printed) when it made none."""
    p = run_limited(["predict", str(Path(args.deploy).resolve()), *(a for o in args.overrides for a in ("--set", o)),
                     "--variants", str(args.predict_variants), "--out", str(path)],
                    timeout_s=PREDICT_TIMEOUT_S, cpu_s=PREDICT_CPU_S, what="twotank-predict")
    if p is None or p.returncode != 0 or not path.is_file():
        why = f"took more than {PREDICT_TIMEOUT_S:g} s" if p is None else said(p)
        print(f"twotank run: error: --predict: {why.removeprefix('twotank predict: error: ')}", file=sys.stderr)
        return False
    print(p.stdout.rstrip())
    return True


def default_operator() -> str:
    """$USER, else the login name of the process (``getpass``), else "unknown"."""
    try:
        return os.environ.get("USER") or getpass.getuser()
    except (OSError, KeyError):
        return "unknown"


def not_a_scenario(path: str) -> None:
    """ConfigError saying so when ``path`` is a scenario file (what ``twotank simulate`` takes), not
    a deploy file: it has a scenario's fields and no ``rigs``."""
    doc = read_toml(path)
    if "rigs" not in doc and ({"reference", "plant", "controllers"} & set(doc) or "name" in doc):
        raise ConfigError(f"{path} is a scenario file, not a deploy file: run it in one process with "
                          f"`twotank simulate {path}`, or distributed with a deploy file that names it "
                          f"(scenario = \"{Path(path).stem}\"; e.g. deploy/paper-nominal.toml)")

