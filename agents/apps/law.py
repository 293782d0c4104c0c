"""``twotank law new NAME``, ``twotank law check FILE[:attr]`` and ``twotank law gate DEPLOY``: a
user's own control law, from a starting file to a checked one and one the safety gate lets through.

``law new NAME [--dir DIR] [--force]`` writes ``DIR/NAME.py`` — a commented PI law on h1 with
units, its gains Struct, bumpless restart, and a docstring saying what to fill in — and
``DIR/test_NAME.py``, a pytest file that runs the contract on it and simulates it against the
paper's profile. ``law check FILE[:attr] [--ts-s TS] [--realtime-share X] [--json]`` runs the
contract (:mod:`agents.kernels.laws.check`) and prints each check with PASS / FAIL and why; the
exit code is 0 when every check passed, 1 when one failed (2: bad arguments). A registered name
(``twotank law check bc``) is checked the same way. ``law gate DEPLOY.toml [--set KEY=VALUE]...
[--json]`` runs the safety gate of a deploy file (:mod:`agents.apps.launcher.gate`: the law on the
rig's plants) and starts nothing: exit 0 when it passes (or the deploy has no hardware plant side
to gate), 3 when it refuses, 2 on a bad deploy file.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import msgspec

from agents.apps.cli import describe
from agents.apps.launcher import gate as safety_gate
from agents.bus.deploy import load_deploy
from agents.core.config import ConfigError
from agents.kernels.laws import names as law_names
from agents.kernels.laws.check import REALTIME_SHARE, check_law
from agents.loop.scenario import absolute_file_overrides

#: A law's name: its gains' tag, a file's stem, a --set key's part.
NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,63}$")

LAW_TEMPLATE = '''"""{name}: a PI law on the tank-1 level h1 — your own control law, in one file.

What to fill in (each place is marked TODO):
  1. {cls}: the gains, each with its unit in its name, a default and a check;
  2. prepare(): the constants computed once from the gains, the controller's model and Ts;
  3. init() and bumpless(): the law's state at the first sample, and after a restart;
  4. step(): the law itself, u = f(levels, reference, state) in V.

As written it is a PI with a model feed-forward:

    e = r - h1                                         [cm]
    u = u_ff(r) + kp·e + ki·σ                          [V], clamped to [u_min_v, u_max_v]
    σ[k+1] = σ[k] + Ts·e                               [cm·s], held while u is clamped and e
                                                       pushes further out (anti-windup)
    u_ff(r) = c·c2·√r / (a·c1)                         the model's steady voltage at h1 = r

step() runs on plain floats (one run) and on numpy arrays (a batch: sweeps, tuning, the safety
gate), elementwise identical: use agents.core.numeric's clip, where and sqrt_floor, never math,
min/max or an `if` on a level. Return a new state; never change the one you are given.

    twotank law check {name}.py                        the contract, check by check
    twotank simulate paper-nominal -c {name}.py -c bc  against the paper's BC
    python -m pytest test_{name}.py                    the tests written beside this file

docs/first-law.md walks through it, docs/laws.md says what every law shares.
"""

from typing import NamedTuple

from agents.core.numeric import clip, sqrt_floor, where
from agents.kernels.laws.base import LawGains, check_context, finite, nonnegative


class {cls}(LawGains, tag="{name}", tag_field="law"):
    """The law's gains (its name is the tag: [controllers.{name}] in a scenario, --set
    controllers.{name}.kp_v_per_cm=4 on the command line). LawGains adds u_min_v, u_max_v (the
    clamp, V) and h_floor_cm (the floor under square roots, cm).

    kp_v_per_cm: proportional gain, V per cm of error.
    ki_v_per_cm_s: integral gain, V per cm·s of accumulated error.
    feedforward_scale: the share of the model's steady voltage added (1: all of it, 0: none).
    """

    # TODO 1: your gains (units in the names, every one defaulted)
    kp_v_per_cm: float = 5.0
    ki_v_per_cm_s: float = 0.005
    feedforward_scale: float = 1.0

    def check(self) -> None:
        """Raise ValueError naming the first bad gain (run on construction and on every --set)."""
        super().check()
        nonnegative(self, "kp_v_per_cm", "ki_v_per_cm_s")
        finite(self, "feedforward_scale")


class P(NamedTuple):
    """The prepared constants (floats; every sample reads them)."""

    kp: float          # V/cm
    ki: float          # V/(cm·s)
    ff: float          # u_ff = ff·√r, V/cm^½
    ts: float          # the sample period Ts, s
    u_min: float       # V
    u_max: float       # V
    h_floor: float     # cm


GAINS = {cls}
INTERNALS = ("e1", "p", "i", "u_ff", "u_raw")  # what step reports besides u (plotted by the recorder)


def prepare(gains: {cls}, model, ts_s: float) -> P:
    """The constants of the law from its gains, the controller's model coefficients (model.c2,
    .a, .c, .c1: agents.kernels.plant.model.Coeffs) and the sample period ts_s (s)."""
    gains.check()
    check_context(model, ts_s)
    # TODO 2: what your law computes once
    ff = gains.feedforward_scale * model.c * model.c2 / (model.a * model.c1)
    return P(kp=gains.kp_v_per_cm, ki=gains.ki_v_per_cm_s, ff=ff, ts=float(ts_s),
             u_min=gains.u_min_v, u_max=gains.u_max_v, h_floor=gains.h_floor_cm)


def init(p: P, sample) -> tuple:
    """The state at the first sample: (σ, cm·s), zero (the shape of sample.h1: float or array)."""
    # TODO 3: your state, a tuple
    return (0.0 * sample.h1,)


def bumpless(p: P, sample, reference, u_target) -> tuple:
    """The state whose first step on (sample, reference) outputs u_target (V, clipped into the
    pump range first): how a controller restarted mid-run takes over where the pump was.

        σ = (u* - u_ff(r) - kp·(r - h1)) / ki          [cm·s]
    """
    if p.ki == 0.0:
        return init(p, sample)
    u_t = clip(u_target, p.u_min, p.u_max)
    rest = p.ff * sqrt_floor(reference.r, p.h_floor) + p.kp * (reference.r - sample.h1)
    return ((u_t - rest) / p.ki,)


def step(sample, reference, state, p: P):
    """One sample: sample.h1, sample.h2 (cm), sample.t (s); reference.r (cm), .r_dot (cm/s),
    .r_ddot (cm/s²). Returns (u V clamped, the new state, internals {{name: value}})."""
    (sigma,) = state
    # TODO 4: your law
    e = reference.r - sample.h1
    u_ff = p.ff * sqrt_floor(reference.r, p.h_floor)
    pterm = p.kp * e
    iterm = p.ki * sigma
    u_raw = u_ff + pterm + iterm
    u = clip(u_raw, p.u_min, p.u_max)
    hold = ((u_raw > p.u_max) & (e > 0.0)) | ((u_raw < p.u_min) & (e < 0.0))  # anti-windup
    sigma = sigma + where(hold, 0.0, p.ts * e)                                  # a new value, not +=
    return u, (sigma,), {{"e1": -e, "p": pterm, "i": iterm, "u_ff": u_ff, "u_raw": u_raw}}
'''

TEST_TEMPLATE = '''"""Tests of the law in {name}.py: the contract (twotank law check) and a closed loop on the paper's
profile. Run: python -m pytest test_{name}.py"""

from pathlib import Path

import numpy as np

from agents.kernels.laws import load_file
from agents.kernels.laws.check import check_law
from agents.loop.scenario import load_scenario
from agents.loop.simulate import simulate

LAW = Path(__file__).with_name("{name}.py")


def test_the_contract_holds():
    report = check_law(LAW)
    assert report.passed, "\\n".join(report.lines())


def test_it_holds_every_plateau_of_the_paper_profile_within_the_pump_range():
    spec = load_file(LAW)
    scenario = load_scenario("paper-nominal", laws=[spec])
    run = simulate(scenario, scenario.gains(spec))
    assert np.all((run.u_cmd_v >= 0.0) & (run.u_cmd_v <= 12.0))   # the law's commands, V
    for plateau in run.metrics.plateaus:            # the last 20 s of each plateau, % of r (eq. 47)
        assert plateau.steady_error_pct < 2.0, plateau
'''


def class_name(name: str) -> str:
    """The gains class of law ``name``: my_pi -> MyPiGains."""
    return "".join(p[:1].upper() + p[1:] for p in re.split(r"[_-]+", name) if p) + "Gains"


def new(name: str, folder: Path, force: bool = False) -> list[Path]:
    """Write ``folder/NAME.py`` and ``folder/test_NAME.py`` (ValueError naming what is wrong: a
    bad name, a registered law's name, a file that exists without ``force``)."""
    if not NAME_RE.match(name):
        raise ValueError(f"law name {name!r}: letters, digits, '_' and '-', starting with a letter (it becomes "
                         f"the file's name and the --set key controllers.{name}.FIELD)")
    if name in law_names():
        raise ValueError(f"law name {name!r} is a registered law's: choose another (registered: {', '.join(law_names())})")
    files = {folder / f"{name}.py": LAW_TEMPLATE.format(name=name, cls=class_name(name)),
             folder / f"test_{name}.py": TEST_TEMPLATE.format(name=name)}
    taken = [str(p) for p in files if p.exists()]
    if taken and not force:
        raise ValueError(f"{', '.join(taken)} {'exist' if len(taken) > 1 else 'exists'}: give another name or --dir, or --force to overwrite")
    folder.mkdir(parents=True, exist_ok=True)
    for p, text in files.items():
        p.write_text(text, encoding="utf-8")
    return list(files)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="twotank law", description=describe(__doc__))
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="{new,check}")
    pn = sub.add_parser("new", help="write a starting law file NAME.py (a PI on h1) and its test_NAME.py")
    pn.add_argument("name", metavar="NAME", help="the law's name (its file's stem and its gains' tag)")
    pn.add_argument("--dir", type=Path, default=Path("."), help="where to write the two files (default: here)")
    pn.add_argument("--force", action="store_true", help="overwrite files that exist")
    pc = sub.add_parser("check", help="run the law contract on a law file, print each check; exit 1 on a failure")
    pc.add_argument("law", metavar="FILE[:attr]|NAME", help="a law file (path/to/my_pi.py, my_pi.py:MyPI) or a registered law")
    pc.add_argument("--ts-s", type=float, default=0.1, help="the sample period the step time is held against, s (default 0.1)")
    pc.add_argument("--realtime-share", type=float, default=REALTIME_SHARE,
                    help=f"the share of Ts a step may take at most (p99; default {REALTIME_SHARE:g})")
    pc.add_argument("--json", action="store_true", help="print the report as JSON (law, source, ts_s, checks, passed)")
    pg = sub.add_parser("gate", help="run the safety gate of a deploy file (the law on the rig's plants), start nothing; "
                                     "exit 3 if it refuses")
    pg.add_argument("deploy", metavar="DEPLOY.toml", help="a deploy file whose plant side is a rig or the board simulator")
    pg.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                    help="override a deploy or scenario field, as twotank run --set does (repeatable)")
    pg.add_argument("--json", action="store_true", help="print the verdict as JSON (passed, reasons, figures, gate)")
    return ap


def cli(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if args.cmd == "new":
        try:
            files = new(args.name, args.dir, args.force)
        except (ValueError, OSError) as e:
            print(f"twotank law new: {e}", file=sys.stderr)
            return 2
        print(f"twotank law new: wrote {files[0]} and {files[1]}; next: twotank law check {files[0]}")
        return 0
    return check(args) if args.cmd == "check" else gate(args)


def check(args) -> int:
    """``twotank law check``: the report on stdout (text or JSON); 0 every check passed, 1 not."""
    try:
        report = check_law(args.law, ts_s=args.ts_s, realtime_share=args.realtime_share)
    except ValueError as e:
        print(f"twotank law check: {e}", file=sys.stderr)
        return 2
    if args.json:
        doc = {**msgspec.to_builtins(report), "passed": report.passed,
               "checks": [{"name": c.name, "passed": c.passed, "why": c.why} for c in report.checks]}
        print(msgspec.json.encode(doc).decode())
    else:
        print("\n".join(report.lines()))
    return 0 if report.passed else 1


def gate(args) -> int:
    """``twotank law gate``: the verdict on stdout (text or JSON); 0 passed, 3 refused, 2 a bad deploy."""
    try:
        loaded = load_deploy(args.deploy, absolute_file_overrides(args.overrides))
    except ConfigError as e:
        print(f"twotank law gate: error: {e}", file=sys.stderr)
        return 2
    try:  # the law runs here: a law file imported, its gains typed (one line naming what is wrong)
        verdict = safety_gate.gate(loaded)
    except (ConfigError, ValueError) as e:
        print(f"twotank law gate: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(msgspec.json.encode(verdict).decode())
    else:
        print("\n".join(safety_gate.lines(verdict)))
    return 0 if verdict.passed else safety_gate.REFUSED_RC
