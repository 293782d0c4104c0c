"""The two seams between the lab service and the own-law issue (#28): ``check_law(path) -> LawReport``
(what ``twotank law check FILE`` says of an uploaded law) and ``gate(deploy, overrides) ->
Verdict(passed, reasons, figures, gate)`` (the safety gate before a boardsim or rig run). The service
calls nothing else of them.

- :func:`check_law` runs ``twotank law check FILE --json`` (:mod:`agents.kernels.laws.check`) in a
  limited child process (:mod:`agents.apps.launcher.limited`: CPU, memory and time limits, an empty
  working directory, no credentials in its environment): the uploaded file is imported there, never
  in the service. Its report has every check with pass / fail and why.
- :func:`gate` (run on the service's spawn pool, :mod:`.runner`) is the launcher's safety gate
  (:func:`agents.apps.launcher.gate.checked`: the law on the rig's plants, on the batch engine): in
  the pool's process for a registered law, in the same kind of limited child process (``twotank
  law gate DEPLOY --json``) for an uploaded one — the deploy loader only reads a law file, so the
  pool's process never runs it. ``twotank run`` gates the run again itself (its manifest carries
  that verdict).

An uploaded law's code runs in those children and in its experiment's controller agent only
(under the controller's ``limits``), never in the service, its pool, the launcher or another agent.
"""

from __future__ import annotations

import json
from pathlib import Path

import msgspec

from agents.apps.launcher import gate as safety_gate
from agents.apps.launcher.limited import run_limited, said
from agents.core.config import ConfigError
from agents.bus.deploy import load_deploy

CHECK_TIMEOUT_S = 60.0  #: wall time of one ``twotank law check`` at most, s
CHECK_CPU_S = 60  #: its CPU time limit, s (its address space: agents.apps.launcher.limited.MEMORY_MB)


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


def check_law(path: str | Path) -> LawReport:
    """``twotank law check FILE --json`` on the law file at ``path``, in a limited child process."""
    p = run_limited(["law", "check", str(Path(path).resolve()), "--json"], timeout_s=CHECK_TIMEOUT_S,
                    cpu_s=CHECK_CPU_S, what="twotank-lawcheck")
    if p is None:
        return LawReport(False, [("law check", False, f"took more than {CHECK_TIMEOUT_S:g} s")], True, "twotank law check")
    try:
        doc = json.loads(p.stdout)
        checks = [(c["name"], bool(c["passed"]), c["why"]) for c in doc["checks"]]
    except (ValueError, KeyError, TypeError):  # killed by a limit, or a crash: what it said
        checks = [("twotank law check", False, said(p))]
    return LawReport(p.returncode == 0 and all(ok for _, ok, _ in checks), checks, True, "twotank law check")


def admissible(report: LawReport, target_kind: str) -> str | None:
    """Why an uploaded law with this report may not go to a target of ``target_kind`` (None: it may)."""
    if not report.passed:
        return "the law check failed: " + "; ".join(report.reasons())
    if target_kind != "simulation" and not report.contract_checked:
        return (f"an uploaded law goes to a {target_kind} target only once `twotank law check` has run its "
                f"contract (not in this build: only a static check ran); run it on the simulation target")
    return None


def gate(deploy: str | Path, overrides: list[str]) -> Verdict:
    """The safety gate of an experiment: the deploy file with the experiment's ``overrides``, as
    ``twotank run`` gates it (:func:`agents.apps.launcher.gate.checked`: an uploaded law in a
    limited child process; the deploy loader here only reads it)."""
    try:
        loaded = load_deploy(deploy, overrides)
    except ConfigError as e:
        return Verdict(False, [f"the experiment does not load: {e}"], {}, "the safety gate")
    v = safety_gate.checked(loaded, overrides)
    return Verdict(v.passed, v.reasons, v.figures, v.gate)


def gate_job(deploy: str, overrides: list[str]) -> dict:
    """:func:`gate` as builtins, for the service's spawn pool."""
    return msgspec.to_builtins(gate(deploy, overrides))
