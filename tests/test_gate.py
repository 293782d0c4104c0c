"""The safety gate before the hardware (agents/apps/launcher/gate.py, agents/loop/gate.py), on
deploy/rig-emulated.toml as shipped: it refuses, with its reasons, a law that overflows the rig on a
fraction of its plants and a law that drains tank 2, and lets BC and IBC through.

``twotank run`` as a user runs it, against an emulated board started on its own (as a real rig's
board is: always on), proves that nothing is started when the gate refuses: exit code 3, one line
per failed criterion, no agent, no log, no trace, and the board's own stop line counts 0 pump
commands — while the same deploy with BC passes the gate, runs, and the board counts its commands.
``--gate off`` runs the refused law, and the manifest says so. The verdict and its figures are in
the manifest, summary.json and ``twotank report``.

The 1000 s profile runs on fewer plants here than the shipped 1,000 (``--set gate.plants=N``);
bench/bench_gate.py times the full gate.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from agents.apps.launcher.gate import gate, gated_rigs, manifest_entry, rig_plants, rig_sensors
from agents.apps.law import new
from agents.bus.deploy import load_deploy
from agents.core.config import ConfigError
from agents.loop.gate import spread_plants
from agents.loop.scenario import load_scenario
from labnet import wait_for

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy" / "rig-emulated.toml"
PLANTS = 150  #: plants per gate in these tests (the deploy's default: 1,000)
OVERFLOW = ['rigs.0.agents.controller.law="constant"', "rigs.0.agents.controller.gains.u_v=11.7"]


def wrong_sign(folder: Path) -> Path:
    """The starting file of ``twotank law new`` with the error's sign flipped (e = h1 - r): the pump
    stops whenever the level is below its reference, and both tanks drain."""
    path = new("wrong_sign", folder)[0]
    text = path.read_text()
    old = "    e = reference.r - sample.h1\n"
    assert text.count(old) == 1
    path.write_text(text.replace(old, "    e = sample.h1 - reference.r\n"))
    return path


def test_it_refuses_a_law_that_overflows_a_fraction_of_the_plants():
    v = gate(load_deploy(DEPLOY, OVERFLOW + [f"gate.plants={PLANTS}"]))
    assert not v.passed and len(v.reasons) == 1, v.reasons
    m = re.match(r"overflow: (\d+) of (\d+) plants \([\d.]+%\) trip the overflow interlock at 29 cm; on plant \d+ "
                 r"\(.*Kp_scale ×[\d.]+\) it holds the pump at 0 V for \d+ s \(\d+ trips\)$", v.reasons[0])
    assert m, v.reasons[0]
    n, of = int(m.group(1)), int(m.group(2))
    assert of == PLANTS and 0 < n < PLANTS / 2, v.reasons  # a fraction: the nominal plant itself stays below 29 cm
    assert v.figures["overflow_plants"] == n and v.figures["plants"] == PLANTS
    assert "law constant" in v.gate and f"{PLANTS} plants" in v.gate and "0.0457 cm quantum" in v.gate


def test_it_refuses_a_law_that_drains_tank_2(tmp_path):
    law = wrong_sign(tmp_path)
    # 40 plants: with both tanks near empty the plant kernel refines every step x16 (agents.kernels.plant.model)
    v = gate(load_deploy(DEPLOY, [f"rigs.0.agents.controller.law={{ file = \"{law}\" }}", "gate.plants=40"]))
    assert not v.passed
    dry2 = [r for r in v.reasons if r.startswith("tank 2 runs dry")]
    assert dry2 and re.search(r"on 40 of 40 plants \(at most 10% allowed\)$", dry2[0]), v.reasons
    assert any(r.startswith("pump at a limit") for r in v.reasons)  # one line per failed criterion
    assert v.figures["dry2_share_max"] > 0.5


@pytest.mark.parametrize("law", ["bc", "ibc"])
def test_it_lets_bc_and_ibc_through(law):
    v = gate(load_deploy(DEPLOY, [f'rigs.0.agents.controller.law="{law}"', f"gate.plants={PLANTS}"]))
    assert v.passed and v.reasons == [], v.reasons
    f = v.figures
    assert f["overflow_plants"] == 0 and f["dry2_share_max"] < 0.1 and f["saturated_share_max"] < 0.75
    assert 0.5 < f["tv_v_per_s_median"] < 25  # the rig's sensor noise is in the loop: the command moves


def test_a_law_that_raises_or_chatters_is_refused(tmp_path):
    chatter = gate(load_deploy(DEPLOY, ['rigs.0.agents.controller.law="ntsmc"', f"gate.plants=40"]))
    assert not chatter.passed and any(r.startswith("TV(u) up to ") and "the command chatters" in r
                                      for r in chatter.reasons), chatter.reasons
    path = new("raiser", tmp_path)[0]
    path.write_text(path.read_text().replace("    (sigma,) = state\n", "    (sigma,) = state\n    1 / 0\n"))
    v = gate(load_deploy(DEPLOY, [f"rigs.0.agents.controller.law={{ file = \"{path}\" }}", "gate.plants=10"]))
    assert not v.passed and re.match(r"the law raised in the gate's simulation .*ZeroDivisionError: division by "
                                     r"zero \(raiser\.py, line \d+, in step\)$", v.reasons[0]), v.reasons


def test_the_plants_the_sensors_and_the_gate_table():
    scen = load_scenario("paper-nominal")
    p = spread_plants(scen.plant_params(), 500, 0.05, 7)
    kp = p.cols["plant"]["Kp_scale"]
    assert kp[0] == 1.0 and 0.04 < kp.std() < 0.06 and kp.min() >= 0.85 and kp.max() <= 1.15
    assert (spread_plants(scen.plant_params(), 500, 0.05, 7).cols["plant"]["s1_scale"] == p.cols["plant"]["s1_scale"]).all()
    loaded = load_deploy(DEPLOY)
    assert gated_rigs(loaded) == ["nominal"] and gated_rigs(load_deploy(ROOT / "deploy" / "paper-nominal.toml")) == []
    noise, quantum = rig_sensors(loaded, "nominal")
    assert quantum == pytest.approx(9.3458 * 5.0 / 1023) and noise == pytest.approx(quantum / 2)
    assert rig_sensors(load_deploy(DEPLOY, ["gate.noise_std_cm=0.1"]), "nominal")[0] == 0.1
    for bad, field in (("gate.plantz=3", "plantz"), ("gate.plants=0", "plants"), ("gate.tv_max_v_per_s=-1", "tv_max_v_per_s")):
        with pytest.raises(ConfigError, match=field):
            load_deploy(DEPLOY, [bad])
    assert manifest_entry(load_deploy(ROOT / "deploy" / "paper-nominal.toml"), "on", None)["state"] == "not needed"


# -- twotank run, as a user runs it ---------------------------------------------------------------

DEPLOY_NO_BOARD = """
scenario = "paper-nominal"
mode = "realtime"
[safety]
overflow_cm = 29.0
overflow_release_cm = 28.0
watchdog_periods = 3
[gate]
plants = {plants}
[[rigs]]
name = "nominal"
[rigs.agents.plant]
kind = "rig"
config = "{rig}"
[rigs.agents.controller]
kind = "controller"
law = "{law}"
[rigs.agents.scheduler]
kind = "scheduler"
[rigs.agents.metrics]
kind = "metrics"
"""


def twotank(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


class Board:
    """``twotank emulate-rig`` on its own pty in ``folder`` (a real rig's board is always on)."""

    def __init__(self, folder: Path):
        text = (ROOT / "deploy" / "rig" / "emulated.toml").read_text()
        folder.mkdir(parents=True, exist_ok=True)
        self.link = folder / "pty"
        self.rig = folder / "rig.toml"
        self.rig.write_text(re.sub(r'(?m)^port = "[^"]*"', f'port = "{self.link}"', text))
        self.proc = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "emulate-rig", "--config", str(self.rig)],
                                     cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert wait_for(lambda: self.link.exists(), timeout_s=20, period_s=0.05), "the emulated board did not come up"

    def stop(self) -> str:
        """SIGTERM; the board's log (its stop line: samples, watchdog trips, pump commands)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=20)
        return err


def pump_commands(board_log: str) -> int:
    m = re.search(r"emulate-rig: stopped after \d+ samples \(.*, (\d+) pump commands\)", board_log)
    assert m, board_log
    return int(m.group(1))


def processes_naming(text: str) -> list[str]:
    """The command lines of this machine's processes that name ``text`` (a test's own temp path)."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if text in cmd:
                found.append(cmd)
    return found


@pytest.mark.realtime  # real runs on the emulated board, on the wall clock
def test_run_refuses_and_starts_nothing_then_bc_passes_and_runs(tmp_path):
    board = Board(tmp_path)
    try:
        bad = tmp_path / "bad.toml"
        bad.write_text(DEPLOY_NO_BOARD.format(plants=PLANTS, rig=board.rig, law="constant"))
        out = tmp_path / "refused"
        p = twotank("run", str(bad), "--out", str(out), "--no-progress",
                    "--set", "rigs.0.agents.controller.gains.u_v=11.7", cwd=tmp_path)
        assert p.returncode == 3, p.stdout + p.stderr
        assert "the safety gate REFUSES this run" in p.stderr and "  - overflow: " in p.stderr, p.stderr
        assert "nothing was started" in p.stderr and "agents up" not in p.stderr
        assert sorted(f.name for f in out.iterdir()) == ["manifest.json", "summary.json"]  # no logs/, no trace
        assert processes_naming(str(bad)) == []
        man = json.loads((out / "manifest.json").read_text())
        assert man["gate"]["state"] == "refused" and man["gate"]["verdict"]["reasons"][0].startswith("overflow: ")
        summary = json.loads((out / "summary.json").read_text())
        assert summary["status"] == "refused by the safety gate" and summary["runs"] == []
        assert summary["manifest"]["gate"] == man["gate"]
        r = twotank("report", str(out), "--no-figures", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        report = (out / "report.md").read_text()
        assert "## Safety gate" in report and "**refused**" in report and "- overflow: " in report
        assert "safety gate refused" in r.stdout
        assert board.proc.poll() is None
    finally:
        log = board.stop()
    assert pump_commands(log) == 0, log  # the board's own count: the pump never got a frame

    board = Board(tmp_path / "b")
    try:
        good = tmp_path / "good.toml"
        good.write_text(DEPLOY_NO_BOARD.format(plants=PLANTS, rig=board.rig, law="bc"))
        out = tmp_path / "passed"
        p = twotank("run", str(good), "--out", str(out), "--no-progress", "--set", "duration_s=3", cwd=tmp_path)
        assert p.returncode == 0, p.stdout + p.stderr[-3000:]
        assert "safety gate passed" in p.stderr
        man = json.loads((out / "manifest.json").read_text())
        assert man["gate"]["state"] == "passed" and man["gate"]["mode"] == "on"
        assert man["gate"]["verdict"]["figures"]["plants"] == PLANTS
        assert json.loads((out / "summary.json").read_text())["manifest"]["gate"]["state"] == "passed"
    finally:
        log = board.stop()
    assert pump_commands(log) > 20, log  # the same count, now that a run went through the gate


@pytest.mark.realtime
def test_gate_off_runs_the_refused_law_and_the_manifest_says_so(tmp_path):
    out = tmp_path / "off"
    rig = tmp_path / "rig.toml"
    rig.write_text(re.sub(r'(?m)^port = "[^"]*"', f'port = "{tmp_path / "pty"}"',
                          (ROOT / "deploy" / "rig" / "emulated.toml").read_text()))
    args = ["run", str(DEPLOY), "--out", str(out), "--no-progress", "--gate", "off", "--set", "duration_s=2",
            "--set", f"rigs.0.agents.plant.config={rig}", "--set", f"rigs.0.agents.board.config={rig}"]
    for s in OVERFLOW:
        args += ["--set", s]
    p = twotank(*args, cwd=tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    assert "the safety gate is OFF (--gate off)" in p.stderr
    man = json.loads((out / "manifest.json").read_text())
    assert man["gate"]["mode"] == "off" and man["gate"]["state"] == "off" and man["gate"]["verdict"] is None
    assert "--gate" in man["command"] and "off" in man["command"]


def test_the_plants_centre_on_the_model_file_the_deploy_names(tmp_path):
    model = tmp_path / "identified.toml"
    model.write_text('description = "an identified rig"\npreset = "paper-fit"\nKp_scale = 0.9\ns1_scale = 1.1\n')
    loaded = load_deploy(DEPLOY, [f"rigs.0.model={model}", "gate.plants=50"])
    plants = rig_plants(loaded, "nominal")
    kp, s1 = plants.cols["plant"]["Kp_scale"], plants.cols["plant"]["s1_scale"]
    assert kp[0] == 0.9 and s1[0] == 1.1 and 0.75 < kp.min() and kp.max() < 1.05
    assert f"model file {model}" in plants.source
    v = gate(loaded)
    assert f"model file {model}" in v.gate


def test_the_plants_are_the_model_files_identified_uncertainty_when_it_has_one(tmp_path):
    """A model file with [uncertainty] (twotank identify's): the gate's plants are its plant ± that
    uncertainty (plants_from_model, the one sampler of tune, sweep and predict), read through its
    [sensors]; a wide identified uncertainty on Kp refuses a law the default spread lets through."""
    from agents.loop.plants import plants_from_model

    def model(sd_kp: float) -> Path:
        m = tmp_path / f"identified-{sd_kp:g}.toml"
        m.write_text(f'preset = "paper-fit"\nKp_scale = 0.9\n[uncertainty]\nquantities = ["Kp_cm3_s_V", "s1_cm2"]\n'
                     f'mean = [6.9183, 0.42952]\ncovariance = [[{sd_kp**2!r}, 0.0], [0.0, 4e-7]]\n'
                     f'[sensors]\nnoise_std_cm = 0.02\nquantum_cm = 0.01\n')
        return m

    tight = model(0.02)
    loaded = load_deploy(DEPLOY, [f"rigs.0.model={tight}", "gate.plants=40", "gate.seed=3"])
    plants = rig_plants(loaded, "nominal")
    want = plants_from_model(tight, 40, 3)
    assert "identified uncertainty (Kp_cm3_s_V, s1_cm2)" in plants.source
    for g in ("plant", "sensors"):
        for f, v in want.cols[g].items():
            assert np.array_equal(plants.cols[g][f], v), (g, f)
    assert set(plants.cols["sensors"]["noise_std_cm"]) == {0.02} and set(plants.cols["sensors"]["quantum_cm"]) == {0.01}
    assert gate(loaded).passed  # bc's default gains on a well-identified rig
    # [gate] noise_std_cm still overrides the identified sensors
    loud = rig_plants(load_deploy(DEPLOY, [f"rigs.0.model={tight}", "gate.plants=5", "gate.noise_std_cm=0.2"]), "nominal")
    assert set(loud.cols["sensors"]["noise_std_cm"]) == {0.2}
    # a constant 11 V holds the tight model's plants at ~16 cm; a wide uncertainty on Kp (sd 36 %) overflows some
    law = ['rigs.0.agents.controller.law="constant"', "rigs.0.agents.controller.gains.u_v=11.0", "gate.plants=60"]
    narrow = gate(load_deploy(DEPLOY, [f"rigs.0.model={tight}", *law]))
    wide = gate(load_deploy(DEPLOY, [f"rigs.0.model={model(2.5)}", *law]))
    assert not any(r.startswith("overflow") for r in narrow.reasons), narrow.reasons
    assert any(r.startswith("overflow") for r in wide.reasons), wide.reasons


def test_the_verdict_does_not_depend_on_the_workers():
    one = gate(load_deploy(DEPLOY, OVERFLOW + ["gate.plants=30"]))
    two = gate(load_deploy(DEPLOY, OVERFLOW + ["gate.plants=30", "gate.workers=2"]))
    assert one.reasons == two.reasons and one.reasons
    assert {k: v for k, v in one.figures.items() if k != "wall_s"} == {k: v for k, v in two.figures.items() if k != "wall_s"}


def test_law_gate_runs_the_gate_alone_and_starts_nothing(tmp_path):
    args = ["law", "gate", str(DEPLOY), "--set", "gate.plants=40", "--json"]
    for s in OVERFLOW:
        args[3:3] = ["--set", s]
    p = twotank(*args, cwd=tmp_path)
    assert p.returncode == 3, p.stdout + p.stderr
    v = json.loads(p.stdout)
    assert v["passed"] is False and v["reasons"][0].startswith("overflow: ") and v["figures"]["plants"] == 40
    assert list(tmp_path.iterdir()) == []  # nothing written, nothing started
    ok = twotank("law", "gate", str(ROOT / "deploy" / "paper-nominal.toml"), cwd=tmp_path)
    assert ok.returncode == 0 and "nothing to gate" in ok.stdout, ok.stdout + ok.stderr
    bad = twotank("law", "gate", str(DEPLOY), "--set", "gate.plantz=3", cwd=tmp_path)
    assert bad.returncode == 2 and "plantz" in bad.stderr
