"""The rig's imperfections in simulation: a pump dead zone (``plant.pump_dead_zone_v``) and sensor
offsets and gains (``[sensors] offset1_cm`` …), in the kernels, so the float run, the batch engine,
the distributed sim plant and the emulated rig's tanks agree bit for bit; the defaults change
nothing (issue "From the rig's model to gains it can use")."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from agents.core.config import ConfigError
from agents.hardware.tanks import Tanks
from agents.kernels.plant import model, sensors
from agents.kernels.plant.model import PlantParams, coefficients, preset
from agents.loop import batch
from agents.loop.scenario import load_scenario
from agents.loop.simulate import load_trace, simulate

ROOT = Path(__file__).resolve().parent.parent


def twotank(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


# -- the pump's dead zone ----------------------------------------------------------------------------

def test_dead_zone_moves_no_water_below_it_and_changes_nothing_above():
    k = coefficients(msgspec.structs.replace(preset("paper-fit"), pump_dead_zone_v=0.5))
    k0 = coefficients(preset("paper-fit"))
    assert k0.u_dz == 0.0 and k.u_dz == 0.5
    assert model.step(5.0, 3.0, 0.49, 0.0, 1.0, k, 0.1) == model.step(5.0, 3.0, 0.0, 0.0, 1.0, k0, 0.1)
    assert model.step(5.0, 3.0, 0.5, 0.0, 1.0, k, 0.1) == model.step(5.0, 3.0, 0.5, 0.0, 1.0, k0, 0.1)
    assert model.step(5.0, 3.0, 0.49, 0.0, 1.0, k, 0.1) != model.step(5.0, 3.0, 0.49, 0.0, 1.0, k0, 0.1)
    # arrays, and a per-variant dead zone: each element as its float run
    u = np.array([0.2, 0.49, 0.5, 3.0])
    dz = np.array([0.5, 0.5, 0.5, 4.0])
    kk = k._replace(u_dz=dz)
    h1, h2 = model.step(np.full(4, 5.0), np.full(4, 3.0), u, 0.0, 1.0, kk, 0.1)
    for i in range(4):
        assert (h1[i], h2[i]) == model.step(5.0, 3.0, float(u[i]), 0.0, 1.0, k._replace(u_dz=float(dz[i])), 0.1)


@pytest.mark.parametrize("bad", [-0.1, 12.5, float("nan")])
def test_a_bad_dead_zone_is_named(bad):
    with pytest.raises(ValueError, match="pump_dead_zone_v"):
        PlantParams(pump_dead_zone_v=bad)
    with pytest.raises(ConfigError, match="pump_dead_zone_v"):
        load_scenario("paper-nominal", [f"plant.pump_dead_zone_v={bad}"])


def test_simulated_plant_with_a_dead_zone_under_a_voltage_inside_it_drains_as_with_the_pump_off():
    sets = ["duration_s=100", "plant.pump_dead_zone_v=0.5", "initial.h1_cm=10", "initial.h2_cm=8"]
    inside = load_scenario("paper-nominal", sets + ["controllers.constant.u_v=0.45"])
    off = load_scenario("paper-nominal", sets + ["controllers.constant.u_v=0.0"])
    free = load_scenario("paper-nominal", sets[:1] + sets[2:] + ["controllers.constant.u_v=0.45"])
    a, b, c = (simulate(s, s.gains("constant")) for s in (inside, off, free))
    assert np.array_equal(a.h1_true_cm, b.h1_true_cm) and np.array_equal(a.h2_true_cm, b.h2_true_cm)
    assert a.h2_true_cm[-1] < c.h2_true_cm[-1] - 0.01  # without the dead zone 0.45 V fills tank 2 a little
    assert np.all(a.u_applied_v == 0.45)  # the plant side applied it: the pump did not turn


def test_emulated_rigs_tanks_use_the_kernels_dead_zone():
    scen = load_scenario("paper-nominal", ["initial.h1_cm=10", "initial.h2_cm=8"])
    t = Tanks(scen.plant_params(), scen, 0.0, dead_zone_v=0.5)
    t.start(0.0)
    t.advance(1.0, 0.45)
    k = coefficients(msgspec.structs.replace(scen.plant_params(), pump_dead_zone_v=0.5))
    assert (t.h1, t.h2) == model.step(10.0, 8.0, 0.45, 0.0, 1.0, k, 1.0, 10)
    assert (t.h1, t.h2) == model.step(10.0, 8.0, 0.0, 0.0, 1.0, coefficients(scen.plant_params()), 1.0, 10)


# -- sensor offsets and gains ------------------------------------------------------------------------

def test_sensor_offsets_and_gains_make_the_readings_and_the_defaults_are_the_level_itself():
    h = np.array([0.0, 4.0, 12.345])
    assert sensors.measure(12.345, 0.0, 0.0) == 12.345
    assert np.array_equal(sensors.measure(h, 0.0, 0.0), h)
    assert sensors.measure(10.0, 0.0, 0.0, gain=1.02, offset=0.3) == 1.02 * 10.0 + 0.3
    ro = sensors.Readout(q=0.05, g1=1.0, o1=0.3, g2=0.98, o2=-0.3)
    m1, m2 = sensors.read(ro, 10.0, 5.0, 0.01, 0.0)
    assert m1 == round((10.0 + 0.3 + 0.01) / 0.05) * 0.05 and m2 == round((0.98 * 5.0 - 0.3) / 0.05) * 0.05
    a1, a2 = sensors.read(ro, np.array([10.0]), np.array([5.0]), 0.01, 0.0)
    assert (a1[0], a2[0]) == (m1, m2)
    scen = load_scenario("paper-nominal", ["duration_s=50", "sensors.offset1_cm=0.3", "sensors.gain2=1.05"])
    assert sensors.active(scen.sensors) and not sensors.active(load_scenario("paper-nominal").sensors)
    r = simulate(scen, scen.gains("bc"))
    assert np.array_equal(r.h1_cm, r.h1_true_cm + 0.3) and np.array_equal(r.h2_cm, 1.05 * r.h2_true_cm)
    assert abs(r.h1_cm[-1] - r.r_cm[-1]) < abs(r.h1_true_cm[-1] - r.r_cm[-1])  # BC tracks the reading


def test_bad_sensor_calibration_is_named():
    with pytest.raises(ConfigError, match="offset1_cm"):
        load_scenario("paper-nominal", ["sensors.offset1_cm=11"])
    with pytest.raises(ConfigError, match="gain2"):
        load_scenario("paper-nominal", ["sensors.gain2=0"])


IMPERFECT = ["duration_s=120", "plant.pump_dead_zone_v=0.5", "sensors.offset1_cm=0.3", "sensors.offset2_cm=-0.3",
             "sensors.gain1=1.01", "sensors.noise_std_cm=0.03", "sensors.quantum_cm=0.0457", "sensors.seed=5"]


def test_batch_equals_single_runs_with_a_dead_zone_and_sensor_offsets():
    scen = load_scenario("experiment-external", IMPERFECT)
    dz = [0.5, 6.0]  # 6 V: the pump stops whenever BC asks for less
    res = batch.run(scen, scen.gains("bc"), plant={"pump_dead_zone_v": dz}, trace=True)
    for i, v in enumerate(dz):
        one = load_scenario("experiment-external", IMPERFECT + [f"plant.pump_dead_zone_v={v}"])
        r = simulate(one, one.gains("bc"))
        for name in r.keys():
            assert np.array_equal(res.variant(i)[name], r[name]), name
        assert res.metrics[i] == r.metrics
    assert not np.array_equal(res.variant(0).h1_true_cm, res.variant(1).h1_true_cm)


def test_batch_varies_sensor_offsets_per_variant():
    scen = load_scenario("paper-nominal", ["duration_s=50"])
    res = batch.run_block(scen, scen.gains("bc"), {"sensors": {"offset1_cm": np.array([0.0, 0.3]),
                                                               "gain2": np.array([1.0, 1.02])}}, 2,
                          seed=1, trace=True, messages=True)
    for i, (o, g) in enumerate([(0.0, 1.0), (0.3, 1.02)]):
        one = load_scenario("paper-nominal", ["duration_s=50", f"sensors.offset1_cm={o}", f"sensors.gain2={g}"])
        r = simulate(one, one.gains("bc"))
        for name in r.keys():
            assert np.array_equal(res.variant(i)[name], r[name]), name


def test_distributed_lockstep_run_with_a_dead_zone_and_sensor_offsets_equals_simulate(tmp_path):
    sets = IMPERFECT[1:] + ["duration_s=40", "controllers.staircase.levels_v=[0.4, 6.0, 0.6, 8.0]",
                            "controllers.staircase.step_s=10"]
    p = twotank("run", "deploy/identify-staircase.toml", "--out", str(tmp_path), "--no-progress",
                *[a for s in sets for a in ("--set", s)])
    assert p.returncode == 0, p.stderr
    scen = load_scenario("identify-staircase", sets)
    ref = simulate(scen, scen.gains("staircase"))
    tr = load_trace(tmp_path / "ident.npz")
    for name in ref.keys():
        if name not in ("h1_true_cm", "h2_true_cm"):  # the bus carries the readings only
            assert np.array_equal(tr[name], ref[name]), name
