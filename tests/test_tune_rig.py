"""Tuning for the rig that exists: the tuning plants read through noisy sensors (a model file's, a
scenario's, or a 10-bit ADC's), the objective's TV(u) is measured with that noise, a gain that
ends at a search bound is named, and a model file's uncertainty is the plants of `twotank tune
--uncertainty` and of a sweep spec's ``uncertainty`` (issue "From the rig's model to gains it can
use"). The shipped deploy/gains/*-rig.toml come from bench/bench_tune_rig.py."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.apps.sweep import app as A
from agents.apps.sweep import spec as S
from agents.apps.sweep import tune as T
from agents.core.config import ConfigError
from agents.loop.plants import ADC10_SENSORS
from agents.loop.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
MODEL = """preset = "paper-fit"
Kp_scale = 0.9
s1_scale = 1.1
[uncertainty]
quantities = ["Kp_cm3_s_V", "s1_cm2", "s2_cm2"]
mean = [6.9183, 0.42952, 0.62303]
covariance = [[0.0004, 0.0, 0.0], [0.0, 1e-6, 0.0], [0.0, 0.0, 1e-6]]
[sensors]
noise_std_cm = 0.04
quantum_cm = 0.0457
"""


def twotank(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_tuning_plants_read_through_noisy_sensors_by_default():
    sc = load_scenario("paper-external")
    cols = T.plant_sample(None, sc, 5, 1)
    assert np.all(cols["sensors"]["noise_std_cm"] == ADC10_SENSORS.noise_std_cm)
    assert np.all(cols["sensors"]["quantum_cm"] == ADC10_SENSORS.quantum_cm)
    noisy = load_scenario("paper-external", ["sensors.noise_std_cm=0.07"])
    assert np.all(T.plant_sample(None, noisy, 5, 1)["sensors"]["noise_std_cm"] == 0.07)  # the scenario's
    spec = S.SweepSpec(scenario="-", laws=["bc"], vary={"sensors.noise_std_cm": S.Uniform(0.0, 0.1)})
    own = T.plant_sample(spec, sc, 5, 1)["sensors"]
    assert set(own) == {"noise_std_cm"} and own["noise_std_cm"].std() > 0  # the spec's own


def test_the_objectives_tv_is_measured_with_the_sensor_noise():
    sc = load_scenario("paper-external", ["duration_s=200"])
    noisy = T.plant_sample(None, sc, 3, 1)
    clean = {g: c for g, c in noisy.items() if g != "sensors"}
    clean["sensors"] = {"noise_std_cm": np.zeros(3)}
    _, pn = T.evaluate(sc, sc.gains("bc"), [{}], noisy, 3, T.Weights(), 0)
    _, pc = T.evaluate(sc, sc.gains("bc"), [{}], clean, 3, T.Weights(), 0)
    assert np.all(pn[0]["tv_u_v"] > 5 * pc[0]["tv_u_v"])  # the noise reaches the pump, and J sees it


def test_a_gain_that_ends_at_a_search_bound_is_named():
    sc = load_scenario("paper-external")
    sp = T.space("ibc", sc.gains("ibc"), sc)
    hi = 10.0 ** sp.hi[1]
    warn = T.bound_warnings(sp, {"k1_per_s": 0.032, "k2_per_s": 0.98 * hi, "ki_per_s2": 0.001})
    assert len(warn) == 1 and warn[0].startswith("k2_per_s ended at 98 % of its upper search bound")
    assert not T.bound_warnings(sp, {"k1_per_s": 0.032, "k2_per_s": 0.11, "ki_per_s2": 0.001})
    bound = (sp.ki_alpha + 0.032) * (sp.ki_alpha + 0.11)
    low = T.bound_warnings(sp, {"k1_per_s": 0.032, "k2_per_s": 0.11, "ki_per_s2": 0.0101 * bound})
    assert len(low) == 1 and "ki_per_s2 ended at 99 % of its lower search bound" in low[0]


def test_tune_warns_when_the_optimum_lies_beyond_a_bound(tmp_path):
    """BC's k1 with noisy sensors wants ≈ 0.05 1/s (bench/bench_tune_rig.py); within ±5 % of 0.032
    the search ends at the upper bound, and says so on stdout, stderr and in the gains file."""
    out = tmp_path / "bc.toml"
    p = twotank("tune", "bc", "--set", "duration_s=300", "--range", "1.05", "--fix", "k2_per_s", "--budget", "12",
                "--plants", "3", "--holdout", "4", "--popsize", "6", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "k1_per_s ended at" in p.stdout and "upper search bound" in p.stdout, p.stdout
    assert "sensor noise 0.0228 cm, quantum 0.0457 cm" in p.stdout  # the held-out comparison's sensors
    assert "# warning: k1_per_s ended at" in out.read_text()


def test_tune_with_a_model_file_samples_its_plants_and_uses_it_as_the_controllers_model(tmp_path):
    model = tmp_path / "rig-model.toml"
    model.write_text(MODEL)
    out = tmp_path / "g.toml"
    p = twotank("tune", "bc", "--uncertainty", str(model), "--set", "duration_s=200", "--budget", "6",
                "--plants", "2", "--holdout", "3", "--popsize", "6", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "sensor noise 0.04 cm, quantum 0.0457 cm" in p.stdout, p.stdout
    assert f"--uncertainty {model}" in out.read_text().splitlines()[0]
    cols = T.model_sample(str(model), 200, 3)
    assert cols["plant"]["Kp_scale"].std() == pytest.approx(0.02 / 6.9183, rel=0.15)  # σ(Kp)/Kp
    bad = tmp_path / "plain.toml"
    bad.write_text('preset = "paper-fit"\n')
    q = twotank("tune", "bc", "--uncertainty", str(bad), "--budget", "6")
    assert q.returncode == 2 and "plain.toml: no [uncertainty]" in q.stderr, q.stderr


def test_a_sweep_spec_names_a_model_file_as_its_plants(tmp_path):
    model = tmp_path / "rig" / "m.toml"
    model.parent.mkdir()
    model.write_text(MODEL)
    spec = tmp_path / "sw.toml"
    spec.write_text('scenario = "paper-external"\nlaws = ["bc", "ibc"]\nvariants = 6\nseed = 4\n'
                    'uncertainty = "rig/m.toml"\nset = ["duration_s=100"]\n'
                    '[vary."initial.h1_cm"]\ndist = "uniform"\nlow = 3.5\nhigh = 4.5\n')
    p = A.plan(S.load_spec(spec), spec)
    assert p.groups[0][0].model.file == str(model)  # the controller's model is the model file
    sc, cfg, cols, b, ids, seed, limits = A.block_payload(p, 0, 0, np.arange(6))
    assert np.array_equal(cols["plant"]["Kp_scale"], p.plants.cols["plant"]["Kp_scale"][p.design.draw])
    assert np.all(cols["sensors"]["noise_std_cm"] == 0.04) and "h1_cm" in cols["initial"]
    out = tmp_path / "out"
    assert twotank("sweep", str(spec), "--out", str(out)).returncode == 0
    rows = list(csv.DictReader(open(out / "runs.csv")))
    assert len(rows) == 12 and rows[0]["uncertainty.Kp_cm3_s_V"] == rows[1]["uncertainty.Kp_cm3_s_V"]
    assert rows[0]["uncertainty.Kp_cm3_s_V"] != rows[2]["uncertainty.Kp_cm3_s_V"]
    spec.write_text(spec.read_text().replace("rig/m.toml", "rig/none.toml"))
    with pytest.raises(ConfigError, match="sw.toml: uncertainty: .*none.toml"):
        A.plan(S.load_spec(spec), spec)
