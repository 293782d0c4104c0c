"""Scenario files and their loader (agents.loop.scenario, agents.core.config) and the scheduler kernel."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from agents.kernels.plant.model import coefficients, preset, steady_state
from agents.core.config import (MAX_DEPTH, MAX_DISTURBANCES, MAX_FILE_BYTES, MAX_ITEMS, MAX_PROFILE_POINTS,
                                ConfigError, apply_overrides, parse_value)
from agents.loop.scenario import SCENARIO_DIR, Inflow, Outlet, ReferenceProfile, find, load_scenario
from agents.kernels.reference import Plateau, disturbance, plateaus, reference, table

ROOT = Path(__file__).resolve().parents[1]
NOMINAL = (SCENARIO_DIR / "paper-nominal.toml").read_text(encoding="utf-8")
FILES = sorted(SCENARIO_DIR.glob("*.toml"))


# -- the shipped files ------------------------------------------------------------------------------

def test_the_shipped_scenarios_are_there():
    names = {f.stem for f in FILES}
    assert {"paper-nominal", "paper-external", "paper-parametric", "experiment-external",
            "experiment-parametric"} <= names


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_every_scenario_file_loads(path):
    sc = load_scenario(path)
    assert sc.name == path.stem  # the file name and the scenario name agree
    assert sc.description
    assert sc.n_samples == round(sc.duration_s / sc.ts_s)
    sc.plant_params(), sc.model_params()
    ps = plateaus(sc.reference, sc.duration_s)
    assert ps and all(p.t_end_s <= sc.duration_s for p in ps)
    for ev in sc.disturbances:
        assert 0.0 <= ev.t_start_s < ev.t_end_s <= sc.duration_s
    assert load_scenario(path.stem) == sc  # by name, too


def test_paper_disturbance_scenarios():
    ext = load_scenario("paper-external")
    assert ext.disturbances == [Inflow(t_start_s=460.0, t_end_s=480.0, q_cm3_s=7.687)]
    assert ext.disturbances[0].q_cm3_s == ext.plant_params().Kp_cm3_s_V  # one volt of pump flow
    par = load_scenario("paper-parametric")
    assert par.disturbances == [Outlet(t_start_s=430.0, t_end_s=515.0, scale=0.0)]
    nominal = load_scenario("paper-nominal")
    for sc in (ext, par):
        assert sc.reference == nominal.reference and sc.plant_params() == nominal.plant_params()
        assert sc.model_params() == sc.plant_params() == preset("paper-fit")  # exact model


@pytest.mark.parametrize("name, kind", [("experiment-external", Inflow), ("experiment-parametric", Outlet)])
def test_experiment_scenarios(name, kind):
    sc = load_scenario(name)
    assert [ev.t_start_s for ev in sc.disturbances] == [150.0, 500.0, 800.0]
    assert all(type(ev) is kind for ev in sc.disturbances)
    plant, model = sc.plant_params(), sc.model_params()
    assert model == preset("paper-fit")  # the controller's model: the plain preset
    assert plant.Kp_scale == 0.9 and plant.s1_scale == 1.1
    # the mismatch: the rig needs 1.1 / 0.9 = 22 % more voltage than the model says
    u_plant = steady_state(10.0, coefficients(plant))[1]
    u_model = steady_state(10.0, coefficients(model))[1]
    assert u_plant / u_model == pytest.approx(1.1 / 0.9)
    # each disturbance falls in a different plateau (10, 16, 8 cm)
    ps = plateaus(sc.reference, sc.duration_s)
    homes = [next(p.r_cm for p in ps if p.t_start_s <= ev.t_start_s < p.t_end_s) for ev in sc.disturbances]
    assert homes == [10.0, 16.0, 8.0]


# -- bad files --------------------------------------------------------------------------------------

def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text, encoding="utf-8")
    return p


@pytest.mark.parametrize("old, new, field", [
    ("duration_s = 1000.0", "duraton_s = 1000.0", "duraton_s"),  # misspelled
    ("preset = \"paper-fit\"", "preset = \"paper-fit\"\nKp_scael = 0.9", "Kp_scael"),  # misspelled, nested
    ("name = \"paper-nominal\"", "", "name"),  # missing required field
    ("points = ", "pts = ", "pts"),
    ("preset = \"paper-fit\"", "preset = \"paper-fitt\"", "plant.preset"),  # bad preset
    ("duration_s = 1000.0", "duration_s = -5.0", "duration_s"),  # negative duration
    ("ts_s = 0.1 ", "ts_s = 0.0 ", "ts_s"),
    ("ts_s = 0.1 ", "ts_s = \"fast\" ", "ts_s"),  # wrong type
    ("[300.0, 10.0], [350.0", "[300.0, 10.0], [300.0", "reference.points"),  # non-increasing times
    ("h1_cm = 4.0", "h1_cm = 31.0", "initial.h1_cm"),  # above the brim
    ("preset = \"paper-fit\"", "preset = \"paper-fit\"\nKp_scale = -1.0", "Kp_scale"),
])
def test_bad_file_is_a_named_error(tmp_path, old, new, field):
    assert old in NOMINAL
    path = write(tmp_path, NOMINAL.replace(old, new, 1))
    with pytest.raises(ConfigError) as ei:
        load_scenario(path)
    msg = str(ei.value)
    assert str(path) in msg
    assert field in msg.replace("`", "").replace("[", ".").replace("]", ""), msg


@pytest.mark.parametrize("event, field", [
    ('kind = "inflow"\nt_start_s = 460.0\nt_end_s = 460.0\nq_cm3_s = 7.687', "t_end_s"),  # end == start
    ('kind = "outlet"\nt_start_s = 500.0\nt_end_s = 430.0', "t_end_s"),  # end < start
    ('kind = "leak"\nt_start_s = 1.0\nt_end_s = 2.0', "kind"),  # unknown kind
    ('kind = "inflow"\nt_start_s = 1.0\nt_end_s = 2.0', "q_cm3_s"),  # missing field
    ('kind = "outlet"\nt_start_s = 1.0\nt_end_s = 2.0\nscale = -1.0', "scale"),
    ('kind = "inflow"\nt_start_s = 1.0\nt_end_s = 2.0\nq_cm3_s = 1.0\nduration = 3', "duration"),
])
def test_bad_disturbance_is_a_named_error(tmp_path, event, field):
    path = write(tmp_path, NOMINAL + "\n[[disturbances]]\n" + event + "\n")
    with pytest.raises(ConfigError) as ei:
        load_scenario(path)
    msg = str(ei.value)
    assert str(path) in msg and "disturbances[0]" in msg and field in msg, msg


def test_not_toml_missing_file_and_unknown_name(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(write(tmp_path, "name = \n"))
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="no scenario 'paper-nominl'.*paper-nominal"):
        find("paper-nominl")


# -- what a config file may hold (agents.core.config's bounds) ------------------------------------

def _twotank(*args, cwd):
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))


def _one_line_rc2(p, *parts):
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr[-2000:]
    for part in parts:
        assert part in p.stderr, p.stderr


def test_a_config_nested_10000_deep_is_one_line_naming_the_file_and_nothing_starts(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text(NOMINAL + "\nx = " + "[" * 10_000 + "]" * 10_000 + "\n")
    p = _twotank("simulate", str(deep), cwd=tmp_path)
    _one_line_rc2(p, f"{deep}: nested more than {MAX_DEPTH} levels deep")
    dep = tmp_path / "deep-deploy.toml"  # a deploy file nested deep in an inline table, for twotank run
    dep.write_text((ROOT / "deploy" / "paper-nominal.toml").read_text() + "\n[rigs.agents.plant.x]\ny = "
                   + "{a = " * 10_000 + "1" + "}" * 10_000 + "\n")
    p = _twotank("run", str(dep), "--out", str(tmp_path / "run"), cwd=tmp_path)
    _one_line_rc2(p, f"{dep}: nested more than {MAX_DEPTH} levels deep")
    assert not (tmp_path / "run").exists()  # nothing started
    # within what the parser can hold, but beyond the bound: the same error, with where it is
    with pytest.raises(ConfigError, match=rf"nested more than {MAX_DEPTH} levels deep \(at `a\.a\.a"):
        load_scenario(write(tmp_path, NOMINAL + "\n[" + ".".join(["a"] * (MAX_DEPTH + 1)) + "]\nb = 1\n"))
    with pytest.raises(ConfigError, match=f"--set value.*nested more than {MAX_DEPTH} levels"):
        load_scenario("paper-nominal", ["x=" + "[" * 5000 + "]" * 5000])


def test_a_config_file_over_the_size_bound_is_refused_before_it_is_parsed(tmp_path):
    """The issue's 38 MB scenario of 2.3 million profile points took 95 s and 775 MB before a 1 s
    run; a file over MAX_FILE_BYTES is refused unread (this one: 2.3 million points, 25 MB)."""
    big = tmp_path / "big.toml"
    pts = "[0.5, 5.0], " * 2_300_000
    big.write_text(NOMINAL.replace("points = [", "points = [" + pts, 1))
    p = _twotank("simulate", str(big), "--set", "duration_s=1", cwd=tmp_path)
    _one_line_rc2(p, f"{big}: {big.stat().st_size:,} bytes: a config file holds at most {MAX_FILE_BYTES:,} bytes")


def test_profile_points_list_lengths_and_disturbances_are_bounded(tmp_path):
    pts = ", ".join(f"[{0.1 * i:.1f}, 5.0]" for i in range(MAX_PROFILE_POINTS + 1))
    doc = f'name = "many-points"\nduration_s = 1\n[reference]\npoints = [{pts}]\n'
    assert len(doc) < MAX_FILE_BYTES  # the points bound, not the size bound
    path = write(tmp_path, doc)
    with pytest.raises(ConfigError, match=f"{path}: reference.points: {MAX_PROFILE_POINTS + 1:,} points: a profile "
                                          f"holds at most {MAX_PROFILE_POINTS:,}"):
        load_scenario(path)
    path = write(tmp_path, "x = [" + "1," * (MAX_ITEMS + 1) + "]\n" + NOMINAL)
    with pytest.raises(ConfigError, match=rf"{path}: {MAX_ITEMS + 1:,} entries in one array \(at `x`\): a config "
                                          rf"holds at most {MAX_ITEMS:,}"):
        load_scenario(path)
    event = '[[disturbances]]\nkind = "inflow"\nt_start_s = 1.0\nt_end_s = 2.0\nq_cm3_s = 1.0\n'
    path = write(tmp_path, NOMINAL + "\n" + event * (MAX_DISTURBANCES + 1))
    with pytest.raises(ConfigError, match=rf"{path}: .*length <= {MAX_DISTURBANCES} \(at `disturbances`\)"):
        load_scenario(path)
    load_scenario(write(tmp_path, NOMINAL + "\n" + event * 3))  # within the bounds: loads


# -- --set overrides --------------------------------------------------------------------------------

def test_overrides_on_a_scenario():
    sc = load_scenario("paper-external", ["duration_s=5000", "disturbances.0.q_cm3_s=5",
                                          "plant.Kp_scale=0.8", "initial.h2_cm=6.5", "name=\"x\""])
    assert sc.duration_s == 5000.0 and sc.n_samples == 50000
    assert sc.disturbances[0].q_cm3_s == 5.0 and sc.disturbances[0].t_start_s == 460.0
    assert sc.plant_params().Kp_scale == 0.8 and sc.model_params().Kp_scale == 1.0
    assert sc.initial.h2_cm == 6.5 and sc.initial.h1_cm == 4.0
    assert sc.name == "x"


def test_override_creates_nested_tables():
    sc = load_scenario("paper-nominal", ["model.preset=\"table1\"", "model.Kp_scale=1.2"])
    assert sc.model_params() == preset("table1").__class__(Kp_scale=1.2)
    assert sc.plant_params() == preset("paper-fit")
    doc = apply_overrides({}, ["a.b.c=3", "a.b.d=[1, 2]", "a.e='s'"])
    assert doc == {"a": {"b": {"c": 3, "d": [1, 2]}, "e": "s"}}


def test_override_values_are_toml_literals_or_bare_strings():
    assert parse_value("5") == 5 and parse_value("5.5") == 5.5 and parse_value("true") is True
    assert parse_value("[[0, 4], [10, 8]]") == [[0, 4], [10, 8]]
    assert parse_value("paper-fit") == "paper-fit"  # bare text: a string
    sc = load_scenario("paper-nominal", ["reference.points=[[0, 4], [10, 8]]", "plant.preset=table1"])
    assert sc.reference.points == [(0.0, 4.0), (10.0, 8.0)] and sc.plant_params() == preset("table1")


@pytest.mark.parametrize("item, match", [
    ("duration_s", "expected KEY=VALUE"),
    ("=5", "expected KEY=VALUE"),
    ("a..b=5", "expected KEY=VALUE"),
    ("disturbances.3.q_cm3_s=5", "has no element '3'"),
    ("disturbances.x.q_cm3_s=5", "has no element 'x'"),
    ("duration_s.x=5", "is a value, not a table"),
])
def test_bad_overrides(item, match):
    with pytest.raises(ConfigError, match=match):
        load_scenario("paper-external", [item])


def test_override_with_a_bad_value_or_name_fails_like_the_file():
    with pytest.raises(ConfigError, match="unknown field `duraton_s`"):
        load_scenario("paper-nominal", ["duraton_s=5"])
    with pytest.raises(ConfigError, match="duration_s"):
        load_scenario("paper-nominal", ["duration_s=-1"])
    with pytest.raises(ConfigError, match="model.preset"):
        load_scenario("paper-nominal", ["model.preset=nope"])


# -- the scheduler kernel ---------------------------------------------------------------------------

@pytest.mark.parametrize("t, r, r_dot", [
    (-1.0, 4.0, 0.0),  # before the first point: the first level
    (0.0, 4.0, 0.12),  # ramp 4 -> 10 cm over 50 s
    (25.0, 7.0, 0.12),
    (50.0, 10.0, 0.0),  # on a corner: the segment that starts there
    (100.0, 10.0, 0.0),
    (325.0, 13.0, 0.12),
    (625.0, 12.0, -0.16),  # 16 -> 8 cm over 50 s
    (650.0, 8.0, 0.0),
    (1000.0, 8.0, 0.0),
    (5000.0, 8.0, 0.0),  # after the last point: the last level
])
def test_reference_values(t, r, r_dot):
    ref = reference(t, table(load_scenario("paper-nominal").reference))
    assert ref.r == pytest.approx(r, abs=1e-12)
    assert ref.r_dot == pytest.approx(r_dot, abs=1e-12)
    assert ref.r_ddot == 0.0


def test_plateaus_of_the_paper_profile():
    prof = load_scenario("paper-nominal").reference
    assert plateaus(prof, 1000.0) == [
        Plateau(10.0, 4.0, 0.0, 50.0, 300.0),
        Plateau(16.0, 10.0, 300.0, 350.0, 600.0),
        Plateau(8.0, 16.0, 600.0, 650.0, 1000.0),
    ]
    assert plateaus(prof, 400.0) == [Plateau(10.0, 4.0, 0.0, 50.0, 300.0), Plateau(16.0, 10.0, 300.0, 350.0, 400.0)]
    # the last level is held past the last point when the run is longer
    assert plateaus(prof, 1500.0)[-1] == Plateau(8.0, 16.0, 600.0, 650.0, 1500.0)


def test_plateaus_with_a_leading_hold_and_merged_holds():
    prof = ReferenceProfile(points=[(0.0, 4.0), (20.0, 4.0), (50.0, 10.0), (80.0, 10.0), (100.0, 10.0)])
    assert plateaus(prof, 200.0) == [Plateau(4.0, 4.0, 0.0, 0.0, 20.0), Plateau(10.0, 4.0, 20.0, 50.0, 200.0)]
    assert plateaus(ReferenceProfile(points=[(0.0, 7.0)]), 30.0) == [Plateau(7.0, 7.0, 0.0, 0.0, 30.0)]



def test_plateaus_after_a_ramp_of_several_sloped_pieces():
    """A ramp 4 → 7 → 10 cm of two slopes leads to the 10 cm plateau from 4 cm at t = 0 (not from
    its last piece, 7 cm at 25 s); a later ramp after a hold starts afresh."""
    prof = ReferenceProfile(points=[(0.0, 4.0), (25.0, 7.0), (50.0, 10.0), (300.0, 10.0),
                                    (320.0, 12.0), (350.0, 16.0), (400.0, 16.0)])
    assert plateaus(prof, 400.0) == [Plateau(10.0, 4.0, 0.0, 50.0, 300.0), Plateau(16.0, 10.0, 300.0, 350.0, 400.0)]

def test_disturbance_kernel_sums_inflows_and_multiplies_scales():
    evs = [Inflow(t_start_s=10.0, t_end_s=20.0, q_cm3_s=5.0), Inflow(t_start_s=15.0, t_end_s=30.0, q_cm3_s=2.5),
           Outlet(t_start_s=12.0, t_end_s=18.0, scale=0.5), Outlet(t_start_s=16.0, t_end_s=17.0, scale=0.0)]
    assert disturbance(9.99, evs) == (0.0, 1.0)
    assert disturbance(10.0, evs) == (5.0, 1.0)  # [start, end)
    assert disturbance(15.0, evs) == (7.5, 0.5)
    assert disturbance(16.5, evs) == (7.5, 0.0)
    assert disturbance(20.0, evs) == (2.5, 1.0)
    assert disturbance(30.0, evs) == (0.0, 1.0)


def test_reference_profile_checks():
    with pytest.raises(ValueError, match="strictly increasing"):
        ReferenceProfile(points=[(0.0, 4.0), (math.nan, 5.0)])
    with pytest.raises(ValueError, match="at least one"):
        ReferenceProfile(points=[])
