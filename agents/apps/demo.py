"""``twotank demo``: the paper's comparison in one command, as a distributed lab on this machine.

Runs ``deploy/paper-demo.toml`` with the launcher (``twotank run``): a local router on 127.0.0.1,
three rigs (NTSMC, BC, IBC) on the ``paper-external`` scenario, each rig its own plant, controller,
scheduler and metrics processes, lock-step, and a recorder. Prints the comparison table and where
everything went: summary.json, one .npz trace per rig, the Rerun recording (.rrd) and the MCAP
archive, and a Markdown report with figures when matplotlib is installed (the ``report`` extra).
``--in-process`` runs the same comparison in this process instead (``twotank simulate``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.apps.launcher import ROOT
from agents.apps.launcher import cli as run_cli
from agents.apps.results.report import cli as report_cli
from agents.loop.simulate import cli as simulate_cli
from agents.core.summary import default_out_dir, read_summary

DEPLOY = ROOT / "deploy" / "paper-demo.toml"
SCENARIO = "paper-external"


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank demo", description=__doc__.split("\n\n")[1])
    ap.add_argument("--out", metavar="DIR", help="output directory (default runs/paper-demo-<timestamp>/)")
    ap.add_argument("--in-process", action="store_true", help="simulate in this process (twotank simulate)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="as for twotank run")
    args = ap.parse_args(argv)
    if args.in_process:
        extra = ["--out", args.out] if args.out else []
        return simulate_cli([SCENARIO, *extra, *(x for s in args.set for x in ("--set", s))])
    if args.out is None:
        args.out = str(default_out_dir(DEPLOY.stem))
    rc = run_cli([str(DEPLOY), "--out", args.out, *(x for s in args.set for x in ("--set", s))])  # prints the table
    if rc != 0:
        return rc
    out = Path(args.out)
    lines = [f"\nsummary:  {out / 'summary.json'}",
             f"traces:   {', '.join(str(p) for p in sorted(out.glob('*.npz')))}"]
    rec = read_summary(out / "summary.json").get("recording", {})
    rrd = sorted(out.glob("*.rrd"))
    if rrd and rec.get("complete", True):
        lines.append(f"recording: {rrd[0]}   (open it: twotank view {out}; in a browser: --web 127.0.0.1:9090)")
    elif rrd:  # the launcher said so loudly already; do not pretend the recording is there
        lines.append(f"recording: INCOMPLETE ({', '.join(f for f, ok in rec.get('files', {}).items() if not ok)}): "
                     f"twotank export {out} --rrd OUT.rrd --mcap OUT.mcap rebuilds it")
    if report_cli([str(out)]) == 0:  # tables always; figures when matplotlib (the `report` extra) is there
        lines.append(f"report:    {out / 'report.md'}")
    print("\n".join(lines))
    return 0
