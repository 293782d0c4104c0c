"""Simulated sensors (``[sensors]``), model files (``plant.file`` / ``model.file`` / ``[[rigs]] model``)
and the open-loop ``staircase`` law: the inputs of the identification (issue "From a rig's recording
to its model")."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from agents.kernels.laws import get
from agents.kernels.laws import staircase as st
from agents.kernels.plant import sensors
from agents.kernels.plant.model import PlantParams, coefficients, preset
from agents.core.config import ConfigError
from agents.bus.deploy import load_deploy
from agents.loop.scenario import Sensors, load_model_file, load_scenario
from agents.loop import batch
from agents.loop.simulate import load_trace, simulate

ROOT = Path(__file__).resolve().parent.parent
SHORT = ["duration_s=60", "controllers.staircase.step_s=10"]


def twotank(*args, cwd=ROOT, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


# -- sensors ----------------------------------------------------------------------------------------

def test_noise_stream_gives_the_rows_of_the_noise_table():
    spec = Sensors(noise_std_cm=0.05, seed=7)
    table = sensors.noise_table(spec, 2 * sensors.BLOCK + 5)
    stream = sensors.NoiseStream(spec)
    rows = [stream.row(k) for k in range(len(table))]
    assert np.array_equal(np.array(rows), table)
    assert abs(table.std() - 0.05) < 0.002  # σ as asked
    assert not np.array_equal(table, sensors.noise_table(Sensors(noise_std_cm=0.05, seed=8), len(table)))


def test_quantised_readings_are_multiples_of_the_quantum_floats_and_arrays_alike():
    h = np.linspace(0.0, 30.0, 1001)
    e = sensors.noise_table(Sensors(noise_std_cm=0.1, seed=1), len(h))[:, 0]
    arr = sensors.measure(h, e, 0.046)
    flt = np.array([sensors.measure(float(a), float(b), 0.046) for a, b in zip(h, e)])
    assert np.array_equal(arr, flt)
    assert np.allclose(arr / 0.046, np.round(arr / 0.046), atol=1e-9, rtol=0)
    assert np.max(np.abs(arr - (h + e))) <= 0.023 + 1e-12


def test_simulate_with_sensors_reads_noisy_levels_of_the_same_true_plant():
    clean = load_scenario("identify-staircase", SHORT + ["sensors.noise_std_cm=0"])
    noisy = load_scenario("identify-staircase", SHORT)
    a, b = simulate(clean, clean.gains("staircase")), simulate(noisy, noisy.gains("staircase"))
    assert np.array_equal(a.u_cmd_v, b.u_cmd_v)  # open loop: the same input, so the same true levels
    assert np.array_equal(a.h1_true_cm, b.h1_true_cm) and np.array_equal(a.h2_true_cm, b.h2_true_cm)
    assert np.array_equal(a.h1_cm, a.h1_true_cm)  # without noise the readings are the true levels
    e = sensors.noise_table(noisy.sensors, noisy.n_samples + 1)
    assert np.allclose(b.h1_cm - b.h1_true_cm, e[:, 0], atol=1e-12)
    assert np.allclose(b.h2_cm - b.h2_true_cm, e[:, 1], atol=1e-12)
    again = simulate(noisy, noisy.gains("staircase"))
    assert np.array_equal(again.h1_cm, b.h1_cm)  # seeded
    q = load_scenario("identify-staircase", SHORT + ["sensors.quantum_cm=0.05"])
    c = simulate(q, q.gains("staircase"))
    assert np.allclose(c.h1_cm / 0.05, np.round(c.h1_cm / 0.05), atol=1e-9, rtol=0)


def test_closed_loop_law_sees_the_readings_and_batch_equals_single_runs():
    scen = load_scenario("experiment-external", ["duration_s=100", "sensors.noise_std_cm=0.05",
                                                 "sensors.quantum_cm=0.01", "sensors.seed=3"])
    clean = load_scenario("experiment-external", ["duration_s=100"])
    ref = simulate(scen, scen.gains("bc"))
    assert not np.array_equal(ref.u_cmd_v, simulate(clean, clean.gains("bc")).u_cmd_v)  # the law saw the noise
    kp = [0.9, 0.95]
    res = batch.run(scen, scen.gains("bc"), plant={"Kp_scale": kp}, trace=True)  # the scenario's noise stream
    for i, v in enumerate(kp):
        one = load_scenario("experiment-external", ["duration_s=100", "sensors.noise_std_cm=0.05",
                                                    "sensors.quantum_cm=0.01", "sensors.seed=3",
                                                    f"plant.Kp_scale={v}"])
        r = simulate(one, one.gains("bc"))
        for name in r.keys():  # the readings, the true levels, u_cmd_v, u_applied_v, ...: every field
            assert np.array_equal(res.variant(i)[name], r[name]), name
        assert res.metrics[i] == r.metrics


def test_bad_sensors_table_is_a_named_error():
    with pytest.raises(ConfigError, match="sensors.noise_std_cm"):
        load_scenario("paper-nominal", ["sensors.noise_std_cm=-1"])
    with pytest.raises(ConfigError, match="noise_cm"):
        load_scenario("paper-nominal", ["sensors.noise_cm=0.1"])


def test_distributed_lockstep_staircase_with_noise_equals_simulate_bit_for_bit(tmp_path):
    """The sim plant draws the same seeded noise as the in-process loop: same trace, bit for bit,
    and the staircase (an open-loop law) comes from the controller agent."""
    p = twotank("run", "deploy/identify-staircase.toml", "--out", str(tmp_path), "--no-progress",
                *[a for s in SHORT for a in ("--set", s)])
    assert p.returncode == 0, p.stderr
    scen = load_scenario("identify-staircase", SHORT)
    ref = simulate(scen, scen.gains("staircase"))
    tr = load_trace(tmp_path / "ident.npz")
    for name in ref.keys():
        if name not in ("h1_true_cm", "h2_true_cm"):  # the bus carries the readings only
            assert np.array_equal(tr[name], ref[name]), name
    assert (tmp_path / "identify-staircase.mcap").is_file()
    assert json.loads((tmp_path / "summary.json").read_text())["runs"][0]["controller"] == "staircase"


# -- the staircase law ------------------------------------------------------------------------------

def test_staircase_holds_each_level_for_its_step_then_the_last():
    g = st.StaircaseGains(levels_v=[3.0, 5.0, 7.0], step_s=100.0, t_start_s=20.0)
    P = st.prepare(g, coefficients(preset("paper-fit")), 0.1)
    got = [st.voltage(t, P) for t in (0.0, 119.9, 120.0, 219.9, 220.0, 1e6)]
    assert got == [(3.0, 0), (3.0, 0), (5.0, 1), (5.0, 1), (7.0, 2), (7.0, 2)]
    # a batch sample (h1 an array) gets an array of the same shape
    smp = type("S", (), {"t": 150.0, "h1": np.array([1.0, 2.0]), "h2": np.array([1.0, 1.0])})()
    ref = type("R", (), {"r": 4.0})()
    u, state, internals = st.step(smp, ref, (), P)
    assert np.array_equal(u, [5.0, 5.0]) and np.array_equal(internals["e1"], [-3.0, -2.0])


def test_staircase_prbs_is_a_maximal_length_sequence_within_the_pump_range():
    bits = st.prbs_bits(1)
    assert len(bits) == 127 and sorted(set(bits)) == [-1.0, 1.0] and sum(bits) == 1.0  # 64 ones, 63 zeros
    assert len({st.prbs_bits(1)[i:] + st.prbs_bits(1)[:i] for i in range(127)}) == 127  # period 127
    g = st.StaircaseGains(levels_v=[11.8], prbs_amplitude_v=0.5, prbs_period_s=2.0)
    P = st.prepare(g, coefficients(preset("paper-fit")), 0.1)
    us = {st.voltage(t, P)[0] for t in np.arange(0.0, 254.0, 2.0)}
    assert us == {11.3, 12.0}  # 11.8 ± 0.5, clamped at u_max_v


@pytest.mark.parametrize("field, value, match", [
    ("levels_v", [], "levels_v needs"), ("levels_v", [4.0, 13.0], r"levels_v\[1\]"),
    ("step_s", 0.0, "step_s"), ("prbs_amplitude_v", -1.0, "prbs_amplitude_v"),
])
def test_staircase_bad_gains_are_named(field, value, match):
    with pytest.raises(ValueError, match=match):
        msgspec.convert({"law": "staircase", field: value}, get("staircase").gains)


def test_simulate_cli_runs_the_scenarios_own_law_without_controller(tmp_path):
    p = twotank("simulate", "identify-staircase", "--out", str(tmp_path), *[a for s in SHORT for a in ("--set", s)])
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "staircase.npz").is_file() and not (tmp_path / "ntsmc.npz").exists()


# -- model files ------------------------------------------------------------------------------------

MODEL = 'description = "a rig"\nKp_cm3_s_V = 6.9\nd1_cm = 0.74\n[identification]\nrms_cm = 0.05\n'


def test_model_file_relative_to_the_scenario_file_and_on_the_command_line_to_cwd(tmp_path, monkeypatch):
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "rig.toml").write_text(MODEL)
    scen = (ROOT / "deploy/scenarios/experiment-external.toml").read_text()
    sdir = tmp_path / "scen"
    sdir.mkdir()
    (sdir / "s.toml").write_text(scen.replace("[plant]\npreset = \"paper-fit\"\n",
                                              "[model]\nfile = \"../models/rig.toml\"\n\n[plant]\npreset = \"paper-fit\"\n"))
    sc = load_scenario(sdir / "s.toml")
    want = msgspec.structs.replace(PlantParams(), Kp_cm3_s_V=6.9, d1_cm=0.74)  # the preset is paper-fit
    want = msgspec.structs.replace(want, orifice_area_scale=3.443)
    assert sc.model_params() == want and sc.plant_params().Kp_scale == 0.9
    monkeypatch.chdir(tmp_path)
    sc2 = load_scenario("experiment-external", ["model.file=models/rig.toml"])
    assert sc2.model_params() == want and Path(sc2.model.file).is_absolute()
    sc3 = load_scenario("paper-nominal", ["plant.file=models/rig.toml", "plant.Kp_scale=0.5"])
    assert sc3.plant_params() == msgspec.structs.replace(want, Kp_scale=0.5)
    assert sc3.model_params() == want  # no [model]: the plant's base (its file) without overrides


@pytest.mark.parametrize("text, field", [
    ("Kp_cm3_s_v = 6.9\n", "Kp_cm3_s_v"),  # misspelled
    ("Kp_cm3_s_V = \"strong\"\n", "Kp_cm3_s_V"),  # wrong type
    ("d1_cm = -0.2\n", "d1_cm"),  # not physical
    ("preset = \"paper-fitt\"\n", "preset"),
    ("Kp_cm3_s_V = \n", "not valid TOML"),
])
def test_bad_model_file_names_the_file_and_the_field(tmp_path, text, field):
    bad = tmp_path / "bad-model.toml"
    bad.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_scenario("paper-nominal", [f"model.file={bad}"])
    assert str(bad) in str(ei.value) and field in str(ei.value).replace("`", ""), str(ei.value)


def test_missing_model_file_is_an_error_and_a_file_replaces_the_preset(tmp_path):
    with pytest.raises(ConfigError, match="no-such-model.toml: no such file"):
        load_scenario("paper-nominal", [f"plant.file={tmp_path / 'no-such-model.toml'}"])
    (tmp_path / "m.toml").write_text(MODEL)
    sc = load_scenario("paper-nominal", [f"model.file={tmp_path / 'm.toml'}", "model.preset=table1"])
    assert sc.model_params() == load_model_file(tmp_path / "m.toml")
    assert load_model_file(tmp_path / "m.toml").Kp_cm3_s_V == 6.9


def test_a_rigs_model_file_in_a_deploy_file_replaces_the_scenarios_model(tmp_path):
    (tmp_path / "rig").mkdir()
    (tmp_path / "rig" / "model.toml").write_text(MODEL)
    dep = (ROOT / "deploy/paper-nominal.toml").read_text().replace(
        'scenario = "paper-nominal"', 'scenario = "experiment-external"').replace(
        'name = "nominal"', 'name = "nominal"\nmodel = "rig/model.toml"')
    (tmp_path / "d.toml").write_text(dep)
    loaded = load_deploy(tmp_path / "d.toml")
    assert loaded.scenarios["nominal"].model_params() == load_model_file(tmp_path / "rig" / "model.toml")
    (tmp_path / "d2.toml").write_text(dep.replace("rig/model.toml", "rig/absent.toml"))
    with pytest.raises(ConfigError, match="absent.toml: no such file"):
        load_deploy(tmp_path / "d2.toml")
