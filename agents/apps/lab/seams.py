"""The two seams between the lab service and the own-law issue (#28): ``check_law(path) -> LawReport``
(what ``twotank law check FILE`` says of an uploaded law) and ``gate(deploy, overrides, law_file) ->
Verdict(passed, reasons, figures, gate)`` (the safety gate before a boardsim or rig run). The service
calls nothing else of them.

- :func:`check_law` runs ``twotank law check FILE --json`` (:mod:`agents.kernels.laws.check`) in a
  child process with CPU, memory and time limits: the uploaded file is imported only there, never in
  the service. Its report has every check with pass / fail and why.
- :func:`gate` (run on the service's spawn pool, :mod:`.runner`) is the launcher's safety gate
  (:func:`agents.apps.launcher.gate.gate`: the law on the rig's plants, on the batch engine): in
  the pool's process for a registered law, in a limited child process (``twotank law gate DEPLOY
  --json``) for an uploaded one, which only the experiment's own processes ever import. ``twotank
  run`` gates the run again itself (its manifest carries that verdict).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import msgspec

from agents.apps.launcher import gate as safety_gate
from agents.apps.launcher.topology import child_env
from agents.core.config import ConfigError
from agents.bus.deploy import load_deploy

CHECK_TIMEOUT_S = 60.0  #: wall time of one ``twotank law check`` at most, s
CHECK_CPU_S, CHECK_MEMORY_MB = 60, 2048  #: its CPU time and address space limits
#: CPU time and wall time of one uploaded law's gate at most (1,000 plants of a 1000 s profile take
#: a few CPU seconds; a law that keeps the tanks near empty makes the plant model refine its steps)
GATE_CPU_S, GATE_TIMEOUT_S = 300, 600.0


class LawReport(msgspec.Struct, frozen=True):
    """What the law check said: ``passed``; ``checks`` (name, passed, why) in order;
    ``contract_checked``: the contract itself was run (``twotank law check``: always, since the
    own-law issue landed); ``tool``: which check ran."""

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


def _limits(cpu_s: int = CHECK_CPU_S) -> None:  # in the child, before it imports the uploaded file
    resource.setrlimit(resource.RLIMIT_CPU, (cpu_s, cpu_s + 5))
    mem = CHECK_MEMORY_MB << 20
    resource.setrlimit(resource.RLIMIT_AS, (mem, mem))


def _child(args: list[str], timeout_s: float, cpu_s: int) -> subprocess.CompletedProcess | None:
    """``twotank ARGS`` in a limited child process in an empty working directory (None: it timed out)."""
    with tempfile.TemporaryDirectory(prefix="twotank-lawcheck-") as cwd:
        try:
            return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, capture_output=True,
                                  text=True, timeout=timeout_s, preexec_fn=lambda: _limits(cpu_s),
                                  stdin=subprocess.DEVNULL, env=child_env())
        except subprocess.TimeoutExpired:
            return None


def _said(p: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip()]
    return " / ".join(lines[-6:]) or f"exit code {p.returncode}"


def check_law(path: str | Path) -> LawReport:
    """``twotank law check FILE --json`` on the law file at ``path``, in a limited child process."""
    p = _child(["law", "check", str(Path(path)), "--json"], CHECK_TIMEOUT_S, CHECK_CPU_S)
    if p is None:
        return LawReport(False, [("law check", False, f"took more than {CHECK_TIMEOUT_S:g} s")], True, "twotank law check")
    try:
        doc = json.loads(p.stdout)
        checks = [(c["name"], bool(c["passed"]), c["why"]) for c in doc["checks"]]
    except (ValueError, KeyError, TypeError):  # killed by a limit, or a crash: what it said
        checks = [("twotank law check", False, _said(p))]
    return LawReport(p.returncode == 0 and all(ok for _, ok, _ in checks), checks, True, "twotank law check")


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
    (``law_file``: the law is an uploaded file, gated in a limited child process)."""
    if law_file:
        return _gate_child(deploy, overrides)
    try:
        loaded = load_deploy(deploy, overrides)
    except ConfigError as e:
        return Verdict(False, [f"the experiment does not load: {e}"], {}, "the safety gate")
    v = safety_gate.gate(loaded)
    return Verdict(v.passed, v.reasons, v.figures, v.gate)


def _gate_child(deploy: str | Path, overrides: list[str]) -> Verdict:
    """``twotank law gate DEPLOY --set ... --json`` in a limited child process."""
    p = _child(["law", "gate", str(deploy), *(a for o in overrides for a in ("--set", o)), "--json"],
               GATE_TIMEOUT_S, GATE_CPU_S)
    if p is None:
        return Verdict(False, [f"the gate took more than {GATE_TIMEOUT_S:g} s"], {}, "the safety gate")
    try:
        return msgspec.json.decode(p.stdout.strip().splitlines()[-1], type=Verdict)
    except (msgspec.DecodeError, IndexError):
        return Verdict(False, [f"the gate did not give a verdict: {_said(p)}"], {}, "the safety gate")


def gate_job(deploy: str, overrides: list[str], law_file: bool) -> dict:
    """:func:`gate` as builtins, for the service's spawn pool."""
    return msgspec.to_builtins(gate(deploy, overrides, law_file))
