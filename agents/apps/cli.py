"""``twotank``: the lab's command line. Each verb lives in its own module, imported only when used
(agents start fast, and a verb's dependencies are not everyone's)."""

from __future__ import annotations

import importlib
import os
import sys

from agents.core.doc import describe  # noqa: F401  (verbs import it from here too)

#: verb -> ("module:function", one-line help). The function takes argv (after the verb), returns the exit code.
VERBS: dict[str, tuple[str, str]] = {
    "demo": ("agents.apps.demo:cli", "run the paper's comparison (NTSMC, BC, IBC) on the embedded default"),
    "simulate": ("agents.loop.simulate:cli", "run a scenario's closed loop in one process, print the comparison"),
    "run": ("agents.apps.launcher:cli", "start a router and every agent of a deploy file, run it to the end"),
    "agent": ("agents.bus.agentcli:cli", "run one agent: twotank agent KIND --config DEPLOY.toml --name NAME"),
    "router": ("agents.bus.router:cli", "run a Zenoh router alone (for a lab host)"),
    "param": ("agents.apps.param:cli", "read or change an agent's parameters at run time"),
    "emulate-rig": ("agents.apps.emulate:cli", "emulate the Arduino rig on a pseudo-terminal"),
    "calibrate": ("agents.apps.calibrate:cli", "record raw sensor readings at known levels, write the calibration"),
    "identify": ("agents.apps.identify.cli:cli", "fit a rig's physical parameters to its recordings, write a model file"),
    "replay": ("agents.apps.results.replay:cli", "republish an MCAP archive on Zenoh"),
    "export": ("agents.apps.results.export:cli", "rebuild a run's .rrd and .mcap from its archive (also one cut short)"),
    "view": ("agents.apps.results.view:cli", "open a recording in the Rerun viewer, or serve it to browsers (--web)"),
    "report": ("agents.apps.results.report:cli", "turn run directories into a Markdown report with figures"),
    "monitor": ("agents.apps.monitor:cli", "read-only terminal dashboard of a running lab"),
    "operator": ("agents.apps.operator:cli", "the console at the rig: coming disturbances, what to do, marks of when they happened"),
    "secrets": ("agents.bus.secrets:cli", "write per-role credentials for the lab router"),
    "sweep": ("agents.apps.sweep.app:cli", "Monte-Carlo / grid sweeps of laws over uncertain plants, on the batch kernel"),
    "tune": ("agents.apps.sweep.tune:cli", "tune a law's gains for a robust objective over a sample of plants"),
    "lab": ("agents.apps.lab.cli:cli", "the shared remote lab: accounts, queue, live view and results in the browser"),
    "law": ("agents.apps.law:cli", "your own law: law new NAME writes a starting file, law check FILE runs the contract"),
    "predict": ("agents.apps.predict:cli", "the band (p5-p95) of each figure a rig run will measure, from its model's uncertainty"),
}

#: Verbs whose process is one of the lab's (the launcher, an agent): one OpenBLAS thread unless the
#: user set OPENBLAS_NUM_THREADS. They do no BLAS work worth a second thread, and the pool's thread
#: spins at numpy's import on the cores the lab's other processes start on (0.1 s of CPU per agent;
#: the launcher's CPU until "agents up" 0.42-0.45 -> 0.28-0.29 s) and shares an agent's pinned core.
ONE_BLAS_THREAD = {"run", "agent"}


def resolve(target: str):
    """The function named by "module:function"."""
    mod, _, fn = target.partition(":")
    return getattr(importlib.import_module(mod), fn)


def version() -> str:
    """``twotank-lab X.Y.Z (wire schema vN)``: the installed distribution and the message contract."""
    # lazy: only --version reads them, and every verb (each agent process too) starts here:
    # importlib.metadata ~25 ms, twotank_msgs ~20 ms of start-up (python -X importtime, shared machine)
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version
    from twotank_msgs import SCHEMA_VERSION

    try:
        v = dist_version("twotank-lab")
    except PackageNotFoundError:  # run from a source tree that was not installed
        v = "(not installed)"
    return f"twotank-lab {v} (wire schema v{SCHEMA_VERSION})"


def _usage() -> str:
    w = max(len(v) for v in VERBS)
    lines = ["usage: twotank VERB [ARGS...]   (twotank VERB --help for a verb's options; twotank --version)", "",
             "verbs:"]
    for verb, (target, help_) in VERBS.items():
        lines.append(f"  {verb:<{w}}  {help_}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] in ("--version", "-V", "version"):
        print(version())
        return 0
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        print(f"twotank: unknown verb {verb!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    if verb in ONE_BLAS_THREAD:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before the verb's module imports numpy
    try:
        fn = resolve(VERBS[verb][0])
    except ModuleNotFoundError as e:
        print(f"twotank {verb}: not available in this build ({e})", file=sys.stderr)
        return 2
    return int(fn(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
