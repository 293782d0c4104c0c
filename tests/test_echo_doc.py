"""docs/agents.md's example agent works as written: the doc's module is the shipped
agents/shells/echo.py, it is registered by its one entry point (the line the doc shows is
pyproject.toml's, and the installed metadata has it), and `twotank run` runs it against a real sim
plant on 127.0.0.1 (real processes, a real router)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib

import numpy as np

from agents.bus.registry import kinds, lookup
from agents.core import plugins
from agents.loop.simulate import load_trace

from conftest import ROOT

DOC = ROOT / "docs" / "agents.md"


def doc_module() -> str:
    """The first ```python block of docs/agents.md section 1."""
    text = DOC.read_text(encoding="utf-8")
    sec = text[text.index("## 1. A complete minimal agent module"):text.index("## 2.")]
    m = re.search(r"```python\n(.*?)```", sec, re.S)
    assert m, "docs/agents.md section 1 has no python block"
    return m.group(1)


def test_doc_example_is_the_shipped_echo_module():
    assert doc_module() == (ROOT / "agents" / "shells" / "echo.py").read_text(encoding="utf-8")
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["twotank.agents"]
    assert declared["echo"] == "agents.shells.echo" and "echo" in kinds()
    assert plugins.entry_points(plugins.AGENTS_GROUP)["echo"].value == declared["echo"]  # installed as declared
    text = DOC.read_text(encoding="utf-8")
    assert f'[project.entry-points."twotank.agents"]\necho = "{declared["echo"]}"\n' in text  # the line, as the doc shows it
    spec = lookup("echo")
    assert spec.kind == "echo" and spec.config.__name__ == "EchoConfig" and not spec.clock


def test_echo_agent_runs_against_a_real_plant(tmp_path, env):
    deploy = tmp_path / "echo.toml"
    deploy.write_text('scenario = "paper-nominal"\nmode = "lockstep"\n[[rigs]]\nname = "e"\n'
                      '[rigs.agents.plant]\nkind = "plant"\n[rigs.agents.controller]\nkind = "controller"\nlaw = "bc"\n'
                      '[rigs.agents.scheduler]\nkind = "scheduler"\n[rigs.agents.echo]\nkind = "echo"\nevery = 7\n')
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", str(deploy), "--out", str(out),
                        "--no-progress", "--set", "duration_s=6"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    echoed = {e["seq"]: e for e in events if e["kind"] == "echo.h1"}
    trace = load_trace(out / "e.npz")
    # every 7th sample of the 61 (the last ones may still be in flight when the run stops)
    assert set(range(0, 50, 7)) <= set(echoed) <= set(range(0, 61, 7)), sorted(echoed)
    for seq, e in echoed.items():
        assert e["source"] == "echo" and e["data"]["h1_cm"] == trace["h1_cm"][seq]
    assert np.isfinite(trace["h1_cm"]).all()
    log = (out / "logs" / "e.echo.log").read_text()
    assert "up: twotank/e/alive/echo" in log
