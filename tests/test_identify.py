"""`twotank identify`: from a recording of the identification staircase to a model file that makes
the model-based laws right (issue "From a rig's recording to its model").

The staircase is shortened (9 steps of 60 s instead of 240 s: the same code path, 540 s of data)."""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import msgspec
import numpy as np
import pytest

from agents.kernels import identify as kernel
from agents.apps.identify import recording
from agents.apps.identify.fit import fit
from agents.kernels.plant.model import preset
from agents.loop.scenario import load_model_file, load_scenario
from agents.loop.simulate import run_comparison, simulate

ROOT = Path(__file__).resolve().parent.parent
SHORT = ["controllers.staircase.step_s=60", "duration_s=540"]
TRUTH = kernel.physical_of(msgspec.structs.replace(preset("paper-fit"), Kp_scale=0.9, s1_scale=1.1))


def twotank(*args, cwd=ROOT, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def staircase_run(tmp_path_factory):
    """A noisy (0.05 cm) shortened staircase of experiment-external's rig: pump 10 % weaker, tank-1
    outlet 10 % larger than paper-fit (deploy/scenarios/identify-staircase.toml)."""
    out = tmp_path_factory.mktemp("staircase")
    scen = load_scenario("identify-staircase", SHORT)
    assert scen.sensors.noise_std_cm == 0.05
    assert scen.plant_params().Kp_scale == 0.9 and scen.plant_params().s1_scale == 1.1
    run_comparison(scen, ["staircase"], out)
    return out


def steady_errors(model_file: str | None) -> list[float]:
    over = [f"model.file={model_file}"] if model_file else []
    scen = load_scenario("experiment-external", over)
    res = simulate(scen, scen.gains("bc"))
    return [p.steady_error_pct for p in res.metrics.plateaus]


def test_identified_from_a_noisy_staircase_within_1_percent_then_bc_holds_every_plateau(staircase_run, tmp_path):
    model = tmp_path / "rig-model.toml"
    p = twotank("identify", str(staircase_run), "--out", str(model))
    assert p.returncode == 0, p.stderr
    for name in ("Kp", "s1", "s2", "95 % interval", "held-out fit"):
        assert name in p.stdout
    got = kernel.physical_of(load_model_file(model))
    for name in ("Kp", "s1", "s2"):
        assert abs(getattr(got, name) / getattr(TRUTH, name) - 1.0) < 0.01, (name, getattr(got, name), getattr(TRUTH, name))
    # the fit report, next to the model file
    for f in ("rig-model-fit.csv", "rig-model-params.csv", "rig-model-fit.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    nominal = steady_errors(None)
    identified = steady_errors(str(model))
    print(f"BC steady error on experiment-external: nominal model {nominal}, identified model {identified}")
    assert min(nominal) > 3.0  # 4.6 / 3.6 / 5.1 % with paper-fit as the model
    assert len(identified) == 3 and max(identified) < 1.0


def test_the_archive_of_a_distributed_run_gives_the_trace_of_its_run_directory(tmp_path):
    """The recorder's .mcap (levels' u_applied as the input) and the launcher's trace (pump commands)
    are the same recording: identify reads either. (300 s of lock-step: long enough that the
    recorder, which loads Rerun after its token is up, has its archive open before the run ends even
    on a loaded machine.)"""
    p = twotank("run", "deploy/identify-staircase.toml", "--out", str(tmp_path), "--no-progress",
                "--set", "controllers.staircase.step_s=30", "--set", "duration_s=270")
    assert p.returncode == 0, p.stderr
    assert "ignored SIGTERM" not in p.stderr, p.stderr
    (a,) = recording.read([tmp_path])
    (b,) = recording.read([tmp_path / "identify-staircase.mcap"])
    assert a.rig == b.rig == "ident" and a.ts_s == b.ts_s == 0.1
    assert a.keys() == b.keys() and "u_applied_v" in a and "u_cmd_v" in a
    for name in a.keys():
        assert np.array_equal(a[name], b[name], equal_nan=True), name
    assert np.array_equal(recording.fit_input(a), recording.fit_input(b))
    assert len(set(a.u_applied_v.tolist())) == 9  # the nine steps


def test_a_recording_that_never_excites_the_parameters_is_named_not_a_confident_answer(tmp_path):
    """At rest under a constant voltage only the ratios Kp/s1, Kp/s2 show: no model file, exit 3,
    the parameters named with their (infinite or wide) intervals."""
    from agents.kernels.plant.model import coefficients, steady_state

    h2, u = steady_state(10.0, coefficients(preset("paper-fit")))
    scen = load_scenario("step-10cm", ["duration_s=120", "initial.h1_cm=10.0", f"initial.h2_cm={h2!r}",
                                       "sensors.noise_std_cm=0.05", "reference.points=[[0.0, 10.0]]"])
    res = simulate(scen, msgspec.structs.replace(scen.gains("constant"), u_v=u))
    from agents.loop.simulate import save_trace
    from agents.core.summary import build_run_entry, write_summary

    save_trace(tmp_path / "constant.npz", res)
    write_summary(tmp_path, scen.name, [build_run_entry("constant", "constant", res.final_h1_cm, res.final_h2_cm,
                                                        res.metrics)], ts_s=scen.ts_s)
    p = twotank("identify", str(tmp_path))
    assert p.returncode == 3, p.stdout + p.stderr
    assert "not identified" in p.stderr and "NOT IDENTIFIED" in p.stdout
    assert "pump constant (Kp)" in p.stderr
    assert not (tmp_path / "model.toml").exists()
    assert (tmp_path / "model-params.csv").is_file()  # the report says it too


def test_identification_fits_the_voltage_applied_where_the_interlock_cut_the_pump(tmp_path):
    """A staircase whose levels reach a low overflow interlock (9 cm, a deploy's [safety]): the
    plant side cut the pump in 330 of its 5,400 samples. Identification fits the voltage the plant
    applied (u_applied_v), so it still finds the rig within 1 %; the law's commands (u_cmd_v, what a
    `twotank simulate` trace held as u before the one result type) would put Kp, s1, s2 50-80 % off."""
    from agents.core.limits import SafetyLimits
    from agents.core.summary import build_run_entry, write_summary
    from agents.loop.simulate import save_trace

    scen = load_scenario("identify-staircase", SHORT)
    res = simulate(scen, scen.gains("staircase"), safety=SafetyLimits(overflow_cm=9.0, overflow_release_cm=8.5))
    cut = res.u_cmd_v != res.u_applied_v
    assert cut.sum() > 100 and (res.u_applied_v[cut] == 0.0).all()
    save_trace(tmp_path / "staircase.npz", res)
    write_summary(tmp_path, scen.name, [build_run_entry("staircase", "staircase", res.final_h1_cm, res.final_h2_cm,
                                                        res.metrics)], ts_s=scen.ts_s)
    model = tmp_path / "model.toml"
    p = twotank("identify", str(tmp_path), "--out", str(model))
    assert p.returncode == 0, p.stdout + p.stderr
    assert "the plant side cut the pump" in p.stdout  # the report names the spans it left out
    got = kernel.physical_of(load_model_file(model))
    for name in ("Kp", "s1", "s2"):
        assert abs(getattr(got, name) / getattr(TRUTH, name) - 1.0) < 0.01, (name, getattr(got, name))
    as_commanded = fit([dataclasses.replace(res, u_applied_v=res.u_cmd_v)], preset("paper-fit"))
    assert abs(as_commanded.value("Kp") / TRUTH.Kp - 1.0) > 0.2  # what fitting the commands gave


def test_dead_zone_never_reached_by_the_staircase_is_named(staircase_run):
    recs = recording.read([staircase_run])
    res = fit(recs, preset("paper-fit"), ("Kp", "s1", "dead_zone"))
    assert set(res.not_identified) == {"dead_zone"}, res.not_identified
    assert "pump dead zone (dead_zone)" in res.not_identified["dead_zone"]
    assert abs(res.value("Kp") / TRUTH.Kp - 1.0) < 0.01  # what is identified stays right


def test_sensor_offsets_are_identified(tmp_path):
    """A rig whose tank-1 sensor reads 0.3 cm high: fitting the offsets finds it (and the plant)."""
    scen = load_scenario("identify-staircase", SHORT)
    res = simulate(scen, scen.gains("staircase"), metrics=False)
    rec = dataclasses.replace(res, h1_cm=res.h1_cm + 0.3, source="sim", rig="staircase")
    out = fit([rec], preset("paper-fit"), ("Kp", "s1", "s2", "offset1", "offset2"))
    assert not out.not_identified
    assert abs(out.value("offset1") - 0.3) < 0.03 and abs(out.value("offset2")) < 0.03
    assert abs(out.value("Kp") / TRUTH.Kp - 1.0) < 0.01 and abs(out.value("s1") / TRUTH.s1 - 1.0) < 0.01


@pytest.mark.parametrize("args, match", [
    (["/nonexistent/run"], "/nonexistent/run: no such file or directory"),
    (["{run}", "--fit", "Kp,bogus"], "unknown parameter(s) bogus; known: Kp, s1, s2"),
    (["{run}", "--holdout", "1.5"], "--holdout"),
    (["{run}", "--prior", "{run}/absent.toml"], "absent.toml: no such file"),
    (["{run}", "--start", "Kp=strong"], "'strong' is not a number"),
])
def test_bad_arguments_are_named_errors(staircase_run, args, match):
    p = twotank("identify", *[a.format(run=staircase_run) for a in args])
    assert p.returncode == 2 and match in p.stderr, p.stderr


def test_a_file_that_is_not_a_recording_is_named(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello")
    p = twotank("identify", str(bad))
    assert p.returncode == 2 and "notes.mcap" in p.stderr and "not an MCAP" in p.stderr, p.stderr


def test_several_recordings_are_fitted_together():
    """Two short staircases (different steps and noise seeds): one set of parameters, each its own start."""
    recs = []
    for seed, levels in ((1, "[4.0, 8.0, 11.0]"), (2, "[10.0, 6.0, 3.9]")):
        scen = load_scenario("identify-staircase", ["controllers.staircase.step_s=90", "duration_s=270",
                                                    f"sensors.seed={seed}", f"controllers.staircase.levels_v={levels}"])
        recs.append(dataclasses.replace(simulate(scen, scen.gains("staircase"), metrics=False), source=f"sim{seed}"))
    out = fit(recs, preset("paper-fit"))
    assert len(out.fits) == 2 and not out.not_identified
    for name in ("Kp", "s1", "s2"):
        assert abs(out.value(name) / getattr(TRUTH, name) - 1.0) < 0.01, name
    assert all(f.rms_holdout_cm[0] < 0.07 for f in out.fits)  # the noise (0.05 cm), nothing left


def test_without_scipy_the_hint_names_an_extra_that_installs_it(staircase_run):
    """`twotank identify` without scipy says which extra to install: that extra exists in
    pyproject.toml and holds scipy (the hint used to name an extra that did not exist)."""
    code = ("import sys; sys.modules['scipy'] = None\n"   # scipy is not installed, as far as this process sees
            "from agents.apps.cli import main\n"
            f"sys.exit(main(['identify', {str(staircase_run)!r}]))")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    hint = re.search(r'pip install -e "\.\[(\w+)\]"', p.stderr)
    assert hint, p.stderr
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert hint.group(1) in extras, (hint.group(1), sorted(extras))
    assert any(re.match(r"scipy\b", req) for req in extras[hint.group(1)]), extras[hint.group(1)]
