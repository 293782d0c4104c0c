"""The two seams between the lab service and the own-law issue (#28): ``check_law(path) -> LawReport``
(what ``twotank law check FILE`` says of an uploaded law) and ``gate(deploy, overrides, law) ->
Verdict(passed, reasons, figures)`` (the safety gate before a boardsim or rig run). The service
calls nothing else of them.

Until #28 lands, both are stand-ins, and say so in what they return:

- :func:`check_law` runs ``twotank law check FILE`` in a child process with CPU, memory and time
  limits when this build has that verb (the uploaded file is imported only there, never in the
  service). Without it, a static check that imports and runs nothing: the file is UTF-8 Python
  that parses and defines ``prepare``, ``init`` and ``step``; its report has ``contract_checked``
  False, and :func:`admissible` then lets the upload go to a ``simulation`` target only.
- :func:`gate` (run on the service's spawn pool, :mod:`.runner`) simulates the experiment's law
  in-process on the scenario's nominal plant, with the deploy file's safety limits, and refuses on
  an overflow, a tank run dry, the pump held at a limit for most of the run, or a TV(u) per
  second above :data:`TV_PER_S_MAX`. One plant, not the rig's identified uncertainty: #28's gate
  replaces it. An uploaded law is never gated here: it is refused (it never reaches a rig target).
"""

from __future__ import annotations

import ast
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import msgspec
import numpy as np

from agents.apps.cli import VERBS
from agents.apps.launcher.topology import child_env
from agents.core.config import ConfigError
from agents.core.limits import PUMP_MAX_V
from agents.bus.deploy import load_deploy
from agents.loop.simulate import simulate

#: What a law file must define (agents.kernels.laws.as_spec: GAINS, prepare, init, step, INTERNALS;
#: lower-case gains / internals on a class).
LAW_NAMES = (("GAINS", "gains"), ("prepare",), ("init",), ("step",), ("INTERNALS", "internals"))
CHECK_TIMEOUT_S = 60.0  #: wall time of one ``twotank law check`` at most, s
CHECK_CPU_S, CHECK_MEMORY_MB = 60, 2048  #: its CPU time and address space limits
SATURATED_SHARE_MAX = 0.5  #: share of the run the stand-in gate lets the pump sit at 0 V or at its top
TV_PER_S_MAX = 5.0  #: TV(u) per second of run the stand-in gate allows, V/s (BC on paper-nominal: ~0.01)
DRY_CM = 0.2  #: a tank below this level is empty, cm
DRY_SHARE_MAX = 0.05  #: share of the run a tank may sit empty (a step down drains tank 2 briefly)


class LawReport(msgspec.Struct, frozen=True):
    """What the law check said: ``passed``; ``checks`` (name, passed, why) in order;
    ``contract_checked``: the contract itself was run (``twotank law check``), not only the static
    stand-in; ``tool``: which check ran."""

    passed: bool
    checks: list[tuple[str, bool, str]]
    contract_checked: bool
    tool: str

    def reasons(self) -> list[str]:
        return [f"{name}: {why}" for name, ok, why in self.checks if not ok]


class Verdict(msgspec.Struct, frozen=True):
    """The safety gate's verdict: ``passed``, the failed criteria (one line each, with its
    figure), the figures it computed (name → value, units in the names) and which gate ran."""

    passed: bool
    reasons: list[str]
    figures: dict[str, float]
    gate: str


def has_law_verb() -> bool:
    """Whether this build has ``twotank law check`` (the own-law issue landed)."""
    return "law" in VERBS


def _limits() -> None:  # in the child, before it imports the uploaded file
    resource.setrlimit(resource.RLIMIT_CPU, (CHECK_CPU_S, CHECK_CPU_S + 5))
    mem = CHECK_MEMORY_MB << 20
    resource.setrlimit(resource.RLIMIT_AS, (mem, mem))


def _contract_check(path: Path) -> LawReport:
    """``twotank law check FILE`` in a child process (CPU, memory, time limits; an empty cwd)."""
    with tempfile.TemporaryDirectory(prefix="twotank-lawcheck-") as cwd:
        try:
            p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "law", "check", str(path)], cwd=cwd,
                               capture_output=True, text=True, timeout=CHECK_TIMEOUT_S, preexec_fn=_limits,
                               stdin=subprocess.DEVNULL, env=child_env())
        except subprocess.TimeoutExpired:
            return LawReport(False, [("law check", False, f"took more than {CHECK_TIMEOUT_S:g} s")], True, "twotank law check")
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip()]
    checks = [("twotank law check", p.returncode == 0, " / ".join(lines[-6:]) or f"exit code {p.returncode}")]
    return LawReport(p.returncode == 0, checks, True, "twotank law check")


def _static_check(source: bytes) -> LawReport:
    """The stand-in: UTF-8, parses as Python, defines prepare / init / step (nothing imported or run)."""
    checks: list[tuple[str, bool, str]] = []
    try:
        text = source.decode("utf-8")
    except UnicodeDecodeError as e:
        return LawReport(False, [("utf-8", False, f"the file is not UTF-8 text ({e.reason} at byte {e.start})")],
                         False, "static stand-in")
    checks.append(("utf-8", True, "text"))
    try:
        tree = ast.parse(text)
    except SyntaxError as e:
        checks.append(("python", False, f"not Python: {e.msg} (line {e.lineno})"))
        return LawReport(False, checks, False, "static stand-in")
    checks.append(("python", True, "parses"))
    bodies = [tree.body] + [n.body for n in tree.body if isinstance(n, ast.ClassDef)]  # the module, its classes
    defined = {n for body in bodies for n in _names(body)}
    missing = [alts[0] for alts in LAW_NAMES if not set(alts) & defined]
    checks.append(("law contract", not missing,
                   "defines GAINS, prepare, init, step and INTERNALS" if not missing else
                   f"not a law: it defines no {', '.join(missing)} (a law has GAINS, prepare, init, step and "
                   f"INTERNALS; docs/laws.md)"))
    return LawReport(not missing, checks, False, "static stand-in")


def _names(body: list) -> set[str]:
    """The names a module's (or a class's) statements define: functions, classes, assignments."""
    out = {n.name for n in body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))}
    for n in body:
        targets = n.targets if isinstance(n, ast.Assign) else [n.target] if isinstance(n, ast.AnnAssign) else []
        out |= {t.id for t in targets if isinstance(t, ast.Name)}
    return out


def check_law(path: str | Path) -> LawReport:
    """The check of the law file at ``path`` (seam: #28's ``twotank law check`` when present)."""
    path = Path(path)
    if has_law_verb():
        return _contract_check(path)
    return _static_check(path.read_bytes())


def admissible(report: LawReport, target_kind: str) -> str | None:
    """Why an uploaded law with this report may not go to a target of ``target_kind`` (None: it may)."""
    if not report.passed:
        return "the law check failed: " + "; ".join(report.reasons())
    if target_kind != "simulation" and not report.contract_checked:
        return (f"an uploaded law goes to a {target_kind} target only once `twotank law check` has run its "
                f"contract (not in this build: only a static check ran); run it on the simulation target")
    return None


def gate(deploy: str | Path, overrides: list[str], law_file: bool) -> Verdict:
    """The safety gate of an experiment: the deploy file with the experiment's ``overrides``
    (``law_file``: the law is an uploaded file). Stand-in: see the module docstring."""
    name = "stand-in: the nominal plant only (the gate of issue 28 samples the rig's uncertainty)"
    if law_file:
        return Verdict(False, ["no gate for an uploaded law in this build: it may not run on a rig"], {}, name)
    try:
        loaded = load_deploy(deploy, overrides)
    except ConfigError as e:
        return Verdict(False, [f"the experiment does not load: {e}"], {}, name)
    rig = loaded.deploy.rigs[0].name
    scen = loaded.scenarios[rig]
    _, gains = loaded.find_kind(rig, "controller").config.law_gains(scen)
    res = simulate(scen, gains, metrics=False, safety=loaded.deploy.safety)
    return judge(res, loaded.deploy.safety.overflow_cm, scen.duration_s, name)


def judge(res, overflow_cm: float, duration_s: float, name: str) -> Verdict:
    """The stand-in gate's criteria over one run ``res`` (t, h1, h2 in s / cm; u in V)."""
    u = np.asarray(res.u_applied if res.u_applied is not None else res.u, float)
    h1, h2 = np.asarray(res.h1, float), np.asarray(res.h2, float)
    fig = {"h1_max_cm": float(h1.max()), "h2_max_cm": float(h2.max()), "h_min_cm": float(min(h1.min(), h2.min())),
           "dry_share": float(np.mean(np.minimum(h1, h2) < DRY_CM)),
           "saturated_share": float(np.mean((u <= 1e-9) | (u >= PUMP_MAX_V - 1e-9))) if u.size else 0.0,
           "tv_u_per_s_v": float(np.abs(np.diff(u)).sum() / max(duration_s, 1e-9)) if u.size > 1 else 0.0}
    bad = []
    if max(fig["h1_max_cm"], fig["h2_max_cm"]) >= overflow_cm:
        bad.append(f"overflow: a tank reaches {max(fig['h1_max_cm'], fig['h2_max_cm']):.2f} cm "
                   f"(the interlock is at {overflow_cm:g} cm)")
    if fig["dry_share"] > DRY_SHARE_MAX:
        bad.append(f"a tank runs dry: below {DRY_CM:g} cm for {fig['dry_share']:.0%} of the run "
                   f"(at most {DRY_SHARE_MAX:.0%})")
    if fig["saturated_share"] > SATURATED_SHARE_MAX:
        bad.append(f"pump at a limit for {fig['saturated_share']:.0%} of the run (at most {SATURATED_SHARE_MAX:.0%})")
    if fig["tv_u_per_s_v"] > TV_PER_S_MAX:
        bad.append(f"TV(u) {fig['tv_u_per_s_v']:.3g} V/s (at most {TV_PER_S_MAX:g} V/s)")
    return Verdict(not bad, bad, fig, name)


def gate_job(deploy: str, overrides: list[str], law_file: bool) -> dict:
    """:func:`gate` as builtins, for the service's spawn pool."""
    return msgspec.to_builtins(gate(deploy, overrides, law_file))
