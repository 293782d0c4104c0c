"""``twotank demo``: the paper's comparison in one command.

First version: the closed loop of NTSMC, BC and IBC on the ``paper-external`` scenario, simulated
in this process (``twotank simulate paper-external``); the comparison table goes to stdout, the
summary and the traces to ``--out`` (default runs/paper-external-<timestamp>/).
"""

from __future__ import annotations

import argparse
import sys

from agents.simulate import DEFAULT_LAWS, default_out_dir, run_comparison
from agents.runtime.config import ConfigError
from agents.scenario import load_scenario
from agents.summary import format_table

SCENARIO = "paper-external"


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank demo", description=(
        f"Simulate the paper's comparison ({', '.join(DEFAULT_LAWS)}) on the {SCENARIO} scenario, print "
        "the comparison table, write summary.json and one .npz trace per law."))
    ap.add_argument("--out", metavar="DIR", help=f"output directory (default runs/{SCENARIO}-<timestamp>/)")
    args = ap.parse_args(argv)
    try:
        scenario = load_scenario(SCENARIO)
        out, summary, _ = run_comparison(scenario, DEFAULT_LAWS, args.out or default_out_dir(scenario.name))
    except (ConfigError, ValueError) as e:
        print(f"twotank demo: error: {e}", file=sys.stderr)
        return 2
    print(format_table(summary))
    print(f"\nsummary: {out / 'summary.json'}\ntraces:  {', '.join(str(out / f'{law}.npz') for law in DEFAULT_LAWS)}")
    return 0
