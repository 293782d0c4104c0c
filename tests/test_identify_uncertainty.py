"""What `twotank identify` writes beside the model: the fit on the voltage applied, on the spans
the pump was not cut; the dead zone and sensor offsets of a simulated rig recovered within their
intervals by the documented recipes; the noise from the residuals; the model file's
``[uncertainty]`` and ``[sensors]``, and the plants drawn from them (:func:`plants_from_model`)
(issue "From the rig's model to gains it can use")."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.core.config import ConfigError
from agents.kernels.identify import PARAMS, physical_of
from agents.loop.plants import ADC10_SENSORS, plants_from_model
from agents.loop.scenario import load_model_file, load_scenario, read_model_file

ROOT = Path(__file__).resolve().parent.parent
SHORT = ["controllers.staircase.step_s=60", "duration_s=540"]


def twotank(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def within(model: Path, truth) -> dict[str, float]:
    """Each uncertain quantity's error in units of its 95 % half-width (|x| <= 1: inside); the
    plant's fields are the means."""
    mf = read_model_file(model)
    got = physical_of(load_model_file(model))
    name = {info.key: n for n, info in PARAMS.items()}
    out = {}
    for q, mean, half in zip(mf.uncertainty.quantities, mf.uncertainty.mean, mf.uncertainty.ci95):
        if not q.startswith("offset"):
            assert math.isclose(mean, getattr(got, name[q]))
        out[q] = (mean - getattr(truth, name[q])) / half
    return out


def test_the_issues_interlock_reproduction_identifies_within_its_intervals(tmp_path):
    """A pump 30 % stronger: the 11 V step reaches the 29 cm interlock, which cuts the pump for 38 s.
    Fitted on the voltage applied, on the stretches either side of the cut: every parameter within
    its stated interval, and the cut named (the commands would give Kp +2.4 %, s1 +4.2 %, s2 +8.2 %)."""
    sets = ["plant.Kp_scale=1.3", "plant.s1_scale=1.0"]
    run = tmp_path / "R"
    p = twotank("simulate", "identify-staircase", *[a for s in sets for a in ("--set", s)], "--out", str(run))
    assert p.returncode == 0, p.stderr
    q = twotank("identify", str(run))
    assert q.returncode == 0, q.stdout + q.stderr
    assert "input: the voltage the plant side applied" in q.stdout
    assert "the plant side cut the pump" in q.stdout and "over t = 1044.9–1083 s" in q.stdout, q.stdout
    truth = physical_of(load_scenario("identify-staircase", sets).plant_params())
    errs = within(run / "model.toml", truth)
    assert all(abs(e) <= 1.0 for e in errs.values()), errs
    assert "pump_cut_s_0 = [[1044.9" in (run / "model.toml").read_text()


def test_sensor_offsets_set_in_the_scenario_are_recovered_within_their_intervals(tmp_path):
    sets = SHORT + ["sensors.offset1_cm=0.3", "sensors.offset2_cm=-0.3"]
    run = tmp_path / "R"
    assert twotank("simulate", "identify-staircase", *[a for s in sets for a in ("--set", s)],
                   "--out", str(run)).returncode == 0
    q = twotank("identify", str(run), "--fit", "Kp,s1,s2,offset1,offset2")
    assert q.returncode == 0, q.stdout + q.stderr
    truth = physical_of(load_scenario("identify-staircase", sets).plant_params())._replace(offset1=0.3, offset2=-0.3)
    errs = within(run / "model.toml", truth)
    assert set(errs) == {"Kp_cm3_s_V", "s1_cm2", "s2_cm2", "offset1_cm", "offset2_cm"}
    assert all(abs(e) <= 1.0 for e in errs.values()), errs
    mf = read_model_file(run / "model.toml")
    assert abs(mf.sensors.offset1_cm - 0.3) < 0.03 and abs(mf.sensors.offset2_cm + 0.3) < 0.03


def test_the_dead_zone_recipe_brackets_a_half_volt_dead_zone(tmp_path):
    """deploy/scenarios/identify-dead-zone.toml (shortened to the test voltages 0.35 … 0.65 V):
    6 V alternating with test voltages 0.1 V apart; the profile puts the 0.5 V dead zone in
    0.45 … 0.55 V. The plant's Kp, s1, s2 come from a prior model file, whose uncertainty the new
    file carries over."""
    levels = "[6.0, 0.35, 6.0, 0.45, 6.0, 0.55, 6.0, 0.65, 6.0, 0.75]"
    sets = [f"controllers.staircase.levels_v={levels}", "duration_s=600"]
    run = tmp_path / "DZ"
    assert twotank("simulate", "identify-dead-zone", *[a for s in sets for a in ("--set", s)],
                   "--out", str(run)).returncode == 0
    truth = load_scenario("identify-dead-zone", sets).plant_params()
    prior = tmp_path / "prior.toml"
    ph = physical_of(truth)
    prior.write_text("preset = \"paper-fit\"\nKp_scale = 0.9\ns1_scale = 1.1\n[uncertainty]\n"
                     f"quantities = [\"Kp_cm3_s_V\"]\nmean = [{ph.Kp!r}]\ncovariance = [[1e-4]]\n")
    q = twotank("identify", str(run), "--prior", str(prior), "--fit", "dead_zone", "--holdout", "0.1")
    assert q.returncode == 0, q.stdout + q.stderr
    assert "(0.45 … 0.55 V)" in q.stdout, q.stdout
    mf = read_model_file(run / "model.toml")
    assert load_model_file(run / "model.toml").pump_dead_zone_v == pytest.approx(0.5)
    assert mf.uncertainty.quantities == ["pump_dead_zone_v", "Kp_cm3_s_V"]  # the prior's Kp carried over
    assert mf.uncertainty.covariance[1][1] == 1e-4 and mf.uncertainty.covariance[0][1] == 0.0
    assert mf.uncertainty.ci95[0] == pytest.approx(0.05)


def test_noise_and_quantum_are_estimated_from_the_residuals_and_the_readings(tmp_path):
    sets = SHORT + ["sensors.noise_std_cm=0.03", "sensors.quantum_cm=0.0457"]
    run = tmp_path / "R"
    assert twotank("simulate", "identify-staircase", *[a for s in sets for a in ("--set", s)],
                   "--out", str(run)).returncode == 0
    q = twotank("identify", str(run))
    assert q.returncode == 0, q.stdout + q.stderr
    mf = read_model_file(run / "model.toml")
    assert mf.sensors.quantum_cm == pytest.approx(0.0457, rel=1e-6)
    assert mf.sensors.noise_std_cm == pytest.approx(0.03, rel=0.1)
    assert "sensor noise from the residuals" in q.stdout


def test_plants_from_model_samples_the_identified_plant_with_its_noise(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text("preset = \"paper-fit\"\nKp_scale = 0.9\npump_dead_zone_v = 0.4\n[uncertainty]\n"
                 "quantities = [\"Kp_cm3_s_V\", \"s1_cm2\", \"pump_dead_zone_v\", \"offset1_cm\"]\n"
                 "mean = [6.9183, 0.39048, 0.4, 0.1]\n"
                 "covariance = [[0.01, 0.0001, 0.0, 0.0], [0.0001, 4e-6, 0.0, 0.0], [0.0, 0.0, 0.0025, 0.0],"
                 " [0.0, 0.0, 0.0, 0.0004]]\n"
                 "[sensors]\nnoise_std_cm = 0.02\nquantum_cm = 0.0457\n")
    a, b = plants_from_model(f, 4000, 7), plants_from_model(f, 4000, 7)
    assert all(np.array_equal(a.quantities[k], b.quantities[k]) for k in a.quantities)
    assert not np.array_equal(a.quantities["Kp_cm3_s_V"], plants_from_model(f, 4000, 8).quantities["Kp_cm3_s_V"])
    x = np.stack([a.quantities[k] for k in ("Kp_cm3_s_V", "s1_cm2", "pump_dead_zone_v", "offset1_cm")])
    assert np.allclose(x.mean(axis=1), [6.9183, 0.39048, 0.4, 0.1], rtol=0.01, atol=0.003)
    assert np.allclose(np.cov(x)[:2, :2], [[0.01, 0.0001], [0.0001, 4e-6]], rtol=0.1)
    p0 = a.plant(0)
    assert physical_of(p0).Kp == pytest.approx(a.quantities["Kp_cm3_s_V"][0])
    assert p0.pump_dead_zone_v == pytest.approx(a.quantities["pump_dead_zone_v"][0])
    assert np.all(a.cols["sensors"]["noise_std_cm"] == 0.02) and np.all(a.cols["sensors"]["quantum_cm"] == 0.0457)
    assert np.array_equal(a.cols["sensors"]["offset1_cm"], a.quantities["offset1_cm"])
    assert set(a.cols["plant"]) >= {"Kp_scale", "s1_scale", "d1_cm", "D1_cm"}  # every field: the scenario's replaced


def test_plants_from_a_model_without_uncertainty_is_a_named_error(tmp_path):
    f = tmp_path / "plain.toml"
    f.write_text("preset = \"paper-fit\"\n")
    with pytest.raises(ConfigError, match="plain.toml: no \\[uncertainty\\]"):
        plants_from_model(f, 10, 0)
    g = tmp_path / "bad.toml"
    g.write_text("[uncertainty]\nquantities = [\"Kp_cm3_s_V\"]\nmean = [7.0]\ncovariance = [[-1.0]]\n")
    with pytest.raises(ConfigError, match="positive semi-definite"):
        plants_from_model(g, 10, 0)
    assert ADC10_SENSORS.quantum_cm == pytest.approx(0.0457, rel=1e-3)
