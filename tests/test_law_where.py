"""Where a user's law file runs: only in the controller agent whose deploy table names it, and in
the safety gate's limited child process — never in the launcher, the plant side, the scheduler, the
metrics agent or the recorder, which load the same deploy file and only read the law file.

Real ``twotank run`` processes, as a user starts them. The law (tests/test_registry.py's MY_PI) is
written in a temp directory behind a module top level that appends one JSON line per process that
imports it to a marker file: its pid, its argv, the secret environment variable the run was given
(if it sees it) and its address-space limit. The lock-step run is bit for bit the in-process
``simulate`` of the law, its internals are plotted by the recorder (from the controller's messages)
and the manifest names the file and its SHA-256. A law that does not run, or a gain of the wrong
type, fails in the controller with one line naming it; a misspelled gain or a file that is not a
law by its source is refused by the launcher before anything starts.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.kernels.laws import load_file
from agents.kernels.laws.source import read
from agents.loop.scenario import load_scenario
from agents.loop.simulate import load_trace, simulate
from test_law_error import RIG_DEPLOY, emulated_rig
from test_registry import MY_PI, TWO, traces_equal

SECRET = "TWOTANK_TEST_SECRET"  #: a credential in the caller's environment: a limited child never sees it

#: The agents of a lock-step rig (a recorder too: it loads the deploy file like every agent).
LOCKSTEP = """scenario = "paper-nominal"
mode = "lockstep"
[[rigs]]
name = "mine"
[rigs.agents.plant]
kind = "plant"
[rigs.agents.controller]
kind = "controller"
law = { file = "my_pi.py" }
gains = { kp_v_per_cm = 4.0 }
[rigs.agents.scheduler]
kind = "scheduler"
[rigs.agents.metrics]
kind = "metrics"
[rigs.agents.recorder]
kind = "recorder"
"""

def marked(folder: Path, tail: str = "") -> tuple[Path, Path]:
    """(the law file, its marker file) in ``folder``: MY_PI behind a top level that appends its
    process's pid, argv, the secret it sees and its address-space limit (bytes, -1: none) to the
    marker; ``tail`` after the law."""
    marker = folder / "imported-by.jsonl"
    head = ("import json as _json, os as _os, resource as _res, sys as _sys\n"
            f"with open({str(marker)!r}, 'a') as _f:\n"
            "    _f.write(_json.dumps({'pid': _os.getpid(), 'argv': _sys.argv[1:], "
            f"'secret': _os.environ.get({SECRET!r}), 'as': _res.getrlimit(_res.RLIMIT_AS)[0]}}) + '\\n')\n")
    law = folder / "my_pi.py"
    law.write_text(head + MY_PI + tail)
    return law, marker


def importers(marker: Path) -> list[dict]:
    return [json.loads(ln) for ln in marker.read_text().splitlines()] if marker.exists() else []


def run(*args: str, cwd: Path, timeout: float = 90) -> subprocess.CompletedProcess:
    """``twotank ARGS`` as a user runs it, with a credential in its environment."""
    env = {**os.environ, SECRET: "s3cret"}
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


def is_controller(row: dict, name: str = "controller") -> bool:
    a = row["argv"]
    return a[:2] == ["agent", "controller"] and a[a.index("--name") + 1] == name


def test_a_law_file_runs_only_in_its_controller_and_bit_for_bit_as_in_process(tmp_path):
    law, marker = marked(tmp_path)
    (tmp_path / "mine.toml").write_text(LOCKSTEP)
    out = tmp_path / "run"
    p = run("run", "mine.toml", "--out", str(out), "--no-progress", "--set", "duration_s=40", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    rows = importers(marker)  # read before this process imports the law itself (below)
    assert len(rows) == 1 and is_controller(rows[0]), rows  # not the launcher, plant, scheduler, metrics, recorder
    assert rows[0]["argv"][rows[0]["argv"].index("--rig") + 1] == "mine"
    # the run is the in-process simulate of the law, bit for bit
    spec = load_file(law)
    scen = load_scenario("paper-nominal", ["duration_s=40", "controllers.my_pi.kp_v_per_cm=4.0"], laws=[spec])
    ref = simulate(scen, scen.gains(spec))
    tr = load_trace(out / "mine.npz")
    traces_equal(tr, ref)
    assert ref.internals and all(np.array_equal(tr[f"internal.{k}"], v) for k, v in ref.internals.items())
    # the manifest names the file, its SHA-256, the law and the gains given; the summary the law
    man = json.loads((out / "manifest.json").read_text())
    ctl = man["rigs"][0]["controllers"][0]
    sha = hashlib.sha256(law.read_bytes()).hexdigest()
    assert ctl["law_file"] == {"path": str(law.resolve()), "sha256": sha} and ctl["law"] == "my_pi"
    assert ctl["gains"] == {"law": "my_pi", "kp_v_per_cm": 4.0}
    summary = json.loads((out / "summary.json").read_text())
    assert [r["controller"] for r in summary["runs"]] == ["my_pi"] and summary["status"] == "completed"
    # the recorder plots the law's internals: from the controller's messages, not from the law
    from rerun.chunk import RrdReader
    entities = {str(c.entity_path) for c in RrdReader(next(out.glob("*.rrd"))).stream().to_chunks()}
    assert {f"/mine/controller/{k}" for k in ("u", *spec.internals)} <= entities, sorted(entities)
    rep = run("report", str(out), "--no-figures", cwd=tmp_path)
    assert rep.returncode == 0 and "controller: law file " in rep.stdout and sha[:12] in rep.stdout, rep.stdout


def test_what_the_source_says_is_checked_before_anything_starts_and_the_rest_in_the_controller(tmp_path):
    law, marker = marked(tmp_path)
    (tmp_path / "mine.toml").write_text(LOCKSTEP)
    # a misspelled gain: the law file's source says its gains' fields, so the launcher refuses it
    p = run("run", "mine.toml", "--out", str(tmp_path / "a"), "--no-progress",
            "--set", "rigs.0.agents.controller.gains.kq_v_per_cm=4", cwd=tmp_path)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert "controller.gains: law 'my_pi' has no gain 'kq_v_per_cm' (fields: u_min_v, u_max_v, h_floor_cm, " \
           "kp_v_per_cm, ki_v_per_cm_s)" in p.stderr, p.stderr
    assert not (tmp_path / "a").exists() and not importers(marker)  # nothing started, nothing imported it
    # a gain of the wrong type: typed where the law runs, the controller says which, in one line
    p = run("run", "mine.toml", "--out", str(tmp_path / "b"), "--no-progress", "--set", "duration_s=5",
            "--set", 'rigs.0.agents.controller.gains.kp_v_per_cm="fast"', cwd=tmp_path)
    assert p.returncode == 1 and "agent mine/controller (controller) exited with code 2 before coming up" in p.stderr, \
        p.stderr[-3000:]
    log = (tmp_path / "b" / "logs" / "mine.controller.log").read_text().strip().splitlines()
    assert len(log) == 1 and re.search(r"law: .*paper-nominal\.toml: Expected `float`, got `str` "
                                       r"\(at `controllers\.my_pi\.kp_v_per_cm`\)$", log[0]), log
    rows = importers(marker)
    assert len(rows) == 1 and is_controller(rows[0]), rows
    # a law file that raises when it runs: the controller's one line, the file and the line named
    marker.unlink()
    law.write_text(law.read_text() + "\nraise RuntimeError('not today')\n")
    line = law.read_text().count("\n")
    p = run("run", "mine.toml", "--out", str(tmp_path / "c"), "--no-progress", "--set", "duration_s=5", cwd=tmp_path)
    said = f"law file {law}: does not import: RuntimeError: not today (line {line})"
    assert p.returncode == 1 and said in p.stderr, p.stderr[-3000:]
    rows = importers(marker)
    assert len(rows) == 1 and is_controller(rows[0]), rows


#: A law that is a class, its gains deriving from a gains class of the file.
AS_CLASS = TWO + '''

class Base(LawGains):
    lo_v: float = 0.0


class ClassGains(Base, tag="klass", tag_field="law"):
    """Fields: the project's LawGains', Base's, its own; a ClassVar is none."""
    hi_v: float = 1.0
    LIMIT: typing.ClassVar[float] = 2.0


class Klass:
    GAINS = ClassGains
    INTERNALS = ("e1",)
    prepare = staticmethod(prepare)
    init = staticmethod(init)
    step = staticmethod(step)
'''


@pytest.mark.parametrize("text, attr, name", [
    (MY_PI, "", "my_pi"), (TWO, "FAST", "fast"), (TWO, "SLOW", "slow"), (TWO, "", ""),
    ("import typing\n" + AS_CLASS, "Klass", "klass"),
    (MY_PI.replace('tag="my_pi"', "tag=NAME"), "", ""),   # computed: not read
])
def test_the_source_says_the_law_s_name_and_gains_fields_as_its_import_finds_them(tmp_path, text, attr, name):
    path = tmp_path / "law.py"
    path.write_text(text)
    src = read(path, attr)
    assert src.name == name and src.data == path.read_bytes()
    if name:
        spec = load_file(path, attr)
        assert spec.name == name and src.fields == tuple(spec.gains.__struct_fields__), (src.fields, spec.gains)


def test_a_file_whose_source_names_no_law_is_refused_before_anything_starts(tmp_path):
    bad = tmp_path / "my_pi.py"
    bad.write_text("GAINS = 1\n\n\nx = 1 / 0\n")  # Python, but no gains tagged with a name: not run to find out
    (tmp_path / "mine.toml").write_text(LOCKSTEP.replace("gains = { kp_v_per_cm = 4.0 }\n", ""))
    p = run("run", "mine.toml", "--out", str(tmp_path / "run"), "--no-progress", cwd=tmp_path)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert f"rigs[0].agents.controller.law: law file {bad}: its law's name cannot be read from it" in p.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.realtime  # the emulated rig, on the wall clock
def test_on_the_emulated_rig_the_gate_runs_a_law_file_in_a_limited_child_and_the_controller_runs_it(tmp_path):
    law, marker = marked(tmp_path)
    # deploy/rig-emulated.toml's agents (a recorder too), the law a file: gated
    (tmp_path / "rig.toml").write_text(RIG_DEPLOY.replace("raiser.py", "my_pi.py").format(rig=emulated_rig(tmp_path)))
    out = tmp_path / "run"
    p = run("run", "rig.toml", "--out", str(out), "--no-progress", "--set", "duration_s=8", "--set", "gate.plants=20",
            cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "safety gate passed" in p.stderr and "law my_pi" in p.stderr, p.stderr[-3000:]
    rows = importers(marker)
    gates = [r for r in rows if r["argv"][:2] == ["law", "gate"]]
    ctls = [r for r in rows if is_controller(r)]
    assert len(gates) == 1 and len(ctls) == 1 and len(rows) == 2, rows  # no other process imported it
    g = gates[0]
    assert g["argv"][2] == str((tmp_path / "rig.toml").resolve()) and "--json" in g["argv"]
    assert g["secret"] is None and ctls[0]["secret"] == "s3cret"  # the gate's child has no credentials
    assert 0 < g["as"] <= 2048 << 20 and g["as"] != resource.RLIM_INFINITY  # and its memory limit
    man = json.loads((out / "manifest.json").read_text())
    assert man["gate"]["state"] == "passed" and "law my_pi" in man["gate"]["verdict"]["gate"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["runs"][0]["controller"] == "my_pi"


def test_run_predict_of_a_law_file_runs_it_in_a_limited_child_not_in_the_launcher(tmp_path):
    """``twotank run --predict`` runs the law on the model's plants before the run: for a law file,
    in a limited ``twotank predict`` child (tests/test_predict.py's deploy, the law a file)."""
    from test_predict import deploy

    law, marker = marked(tmp_path)
    dep = deploy(tmp_path)
    dep.write_text(dep.read_text().replace('law = "ibc"', 'law = { file = "my_pi.py" }'))
    out = tmp_path / "run"
    p = run("run", str(dep), "--predict", "--predict-variants", "10", "--set", "duration_s=100", "--out", str(out),
            "--no-progress", cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "10 plants of" in p.stdout and f"wrote {out / 'prediction.json'}" in p.stdout, p.stdout
    assert json.loads((out / "prediction.json").read_text())["rigs"]["r"]["law"] == "my_pi"
    rows = importers(marker)
    assert sorted(r["argv"][0] for r in rows) == ["agent", "predict"] and any(is_controller(r) for r in rows), rows
    child = next(r for r in rows if r["argv"][0] == "predict")
    assert child["secret"] is None and 0 < child["as"] <= 2048 << 20, child
