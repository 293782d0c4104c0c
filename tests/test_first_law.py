"""docs/first-law.md, run as written: every command of its ``sh`` blocks, in order, in a scratch
folder beside the repository's ``deploy/`` (the page's commands are run from the repository's
root), with the exit code the page gives (``# exit N``; else 0), and the figures the page quotes
checked against what the commands wrote. Two tests: the page's sections 1-3 (law new, law check,
its tests, the comparison with BC), and sections 1 and 4 (the safety gate refusing a law, and the
starting law through the gate to the emulated rig: deploy/rig-emulated.toml as shipped, its pty
link shared: a realtime test).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "first-law.md"


def sections() -> dict[str, list[tuple[str, int]]]:
    """Heading ("1. A starting file") -> its commands (line, expected exit code), in order."""
    out: dict[str, list[tuple[str, int]]] = {}
    head, in_sh = "", False
    for line in PAGE.read_text(encoding="utf-8").splitlines():
        if line.startswith("## "):
            head = line[3:].strip()
        elif line.strip() == "```sh":
            in_sh = True
        elif line.strip() == "```":
            in_sh = False
        elif in_sh and line.strip() and not line.strip().startswith("#"):
            cmd, _, note = line.partition("  #")
            m = re.search(r"exit (\d+)", note)
            out.setdefault(head, []).append((cmd.strip(), int(m.group(1)) if m else 0))
    return out


@pytest.fixture
def workdir(tmp_path):
    (tmp_path / "deploy").symlink_to(ROOT / "deploy")
    return tmp_path


def run_section(head: str, cwd: Path) -> list[subprocess.CompletedProcess]:
    """The commands of the section whose heading starts with ``head``, as a shell runs them."""
    (name,) = [h for h in sections() if h.startswith(head)]
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    done = []
    for cmd, rc in sections()[name]:
        p = subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=60)
        assert p.returncode == rc, f"{cmd}\nexit {p.returncode}, the page says {rc}:\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
        done.append(p)
    return done


def test_the_page_has_its_commands():
    s = sections()
    assert [h.split(".")[0] for h in s] == ["1", "2", "3", "4"], list(s)
    assert sum(len(c) for c in s.values()) == 8


def test_a_starting_file_checked_and_compared_with_bc(workdir):
    run_section("1.", workdir)
    assert (workdir / "my-laws" / "my_pi.py").is_file() and (workdir / "my-laws" / "test_my_pi.py").is_file()
    check, tests = run_section("2.", workdir)
    assert "PASS: every check passed" in check.stdout and "2 passed" in tests.stdout
    run_section("3.", workdir)
    runs = {r["controller"]: r for r in json.loads((workdir / "runs" / "first-law" / "summary.json").read_text())["runs"]}
    plateaus = {law: runs[law]["metrics"]["plateaus"] for law in ("my_pi", "bc")}
    page = PAGE.read_text(encoding="utf-8")
    worst_error = max(p["steady_error_pct"] for p in plateaus["my_pi"])
    worst_over = {law: max(p["overshoot_pct"] for p in ps) for law, ps in plateaus.items()}
    quoted = (f"within {worst_error:.2f} % of its reference but overshoots by {worst_over['my_pi']:.2f} %",
              f"BC overshoots by {worst_over['bc']:.2f} %")
    for q in quoted:
        assert q in " ".join(page.split()), q
    assert (workdir / "runs" / "first-law" / "report.md").is_file()


@pytest.mark.realtime  # the emulated rig, deploy/rig-emulated.toml's own pty link
def test_through_the_gate_to_the_emulated_rig(workdir):
    run_section("1.", workdir)
    refused, passed, report = run_section("4.", workdir)
    quoted = re.search(r"^      (- pump at a limit .*)$", PAGE.read_text(encoding="utf-8"), re.M).group(1)
    assert "the safety gate REFUSES this run" in refused.stderr and f"  {quoted}\n" in refused.stderr, refused.stderr
    assert sorted(f.name for f in (workdir / "runs" / "first-law-refused").iterdir()) == ["manifest.json", "summary.json"]
    assert "safety gate passed" in passed.stderr and "15 s run on the rig (nominal)" in passed.stderr, passed.stderr
    man = json.loads((workdir / "runs" / "first-law-rig" / "manifest.json").read_text())
    assert man["gate"]["state"] == "passed" and man["gate"]["verdict"]["figures"]["plants"] == 1000
    law_file = man["rigs"][0]["controllers"][0]["law_file"]
    assert law_file["path"] == str((workdir / "my-laws" / "my_pi.py").resolve()) and len(law_file["sha256"]) == 64
    assert "## Safety gate" in (workdir / "runs" / "first-law-rig" / "report.md").read_text()
