"""`twotank tune`: candidates inside the stability bounds, a tuned objective no worse than the
start, a gains file that scenarios, deploy files and sweep specs take (`file = "…"`)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.kernels.laws.backstepping import ki_bound
from agents.kernels.plant.model import coefficients
from agents.core.config import ConfigError
from agents.bus.deploy import load_deploy
from agents.loop.scenario import load_scenario
from agents.apps.sweep import spec as S
from agents.apps.sweep import tune as T

ROOT = Path(__file__).resolve().parent.parent


def test_ibc_candidates_stay_inside_the_routh_hurwitz_bound():
    sc = load_scenario("experiment-external")
    sp = T.space("ibc", sc.gains("ibc"), sc)
    assert sp.names == ["k1_per_s", "k2_per_s", "ki_per_s2"]
    r_max = max(p[1] for p in sc.reference.points)
    c2 = coefficients(sc.model_params()).c2
    rng = np.random.default_rng(0)
    for _ in range(200):
        g = sp.gains(sp.lo + rng.uniform(0, 1, 3) * (sp.hi - sp.lo))
        for r in (4.0, 8.0, 10.0, r_max):  # the bound is tightest at the highest set point
            assert 0 < g["ki_per_s2"] < ki_bound(g["k1_per_s"], g["k2_per_s"], c2, r)
    nt = T.space("ntsmc", sc.gains("ntsmc"), sc, fix=("mu",))
    assert nt.names == ["L", "beta", "phi_boundary"]


def test_tune_improves_the_training_objective_and_reports_a_holdout():
    sc = load_scenario("experiment-external", ["duration_s=100"])
    r = T.tune("bc", sc, budget=12, plants=3, holdout=4, seed=1, popsize=6, log=lambda s: None)
    assert r["train_J"] <= r["start_J"]
    assert r["history"] and r["history"][-1]["evaluations"] >= 12
    assert set(r["holdout"]) == {"default", "tuned"}
    assert r["holdout"]["default"][1]["iae_cm_s"].shape == (4,)
    d = r["holdout"]["default"][0]
    j = T.objective(r["holdout"]["default"][1], T.Weights()).mean()
    assert d == pytest.approx(j)
    assert "held-out plants (4" in T.compare_table(r)


def test_twotank_tune_writes_a_gains_file_scenarios_deploys_and_sweeps_take(tmp_path):
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "c"), XDG_DATA_HOME=str(tmp_path / "d"),
               XDG_CACHE_HOME=str(tmp_path / "k"))
    gains = tmp_path / "gains" / "ibc.toml"
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "tune", "ibc", "--scenario", "experiment-external",
                        "--set", "duration_s=80", "--budget", "8", "--plants", "2", "--holdout", "3",
                        "--popsize", "4", "--out", str(gains)], capture_output=True, text=True, timeout=120,
                       cwd=ROOT, env=env)
    assert p.returncode == 0, p.stderr
    assert "defaults vs tuned ibc" in p.stdout and gains.exists()
    doc = gains.read_text()
    assert 'law = "ibc"' in doc and "ki_per_s2 = " in doc
    tuned = dict(S.read_gains_file(gains))
    # a scenario names it relative to itself; its own fields win over the file's
    scen = tmp_path / "scen" / "s.toml"
    scen.parent.mkdir()
    src = (ROOT / "deploy" / "scenarios" / "experiment-external.toml").read_text()
    scen.write_text(src + '\n[controllers.ibc]\nfile = "../gains/ibc.toml"\nint_band_cm = 2.0\n')
    g = load_scenario(scen).gains("ibc")
    assert g.ki_per_s2 == tuned["ki_per_s2"] and g.k1_per_s == tuned["k1_per_s"] and g.int_band_cm == 2.0
    # a deploy file: gains = { file = "…" }, relative to the deploy file
    dep = tmp_path / "dep.toml"
    dep.write_text(f'scenario = "{scen}"\nmode = "lockstep"\n[[rigs]]\nname = "a"\n[rigs.agents.plant]\nkind = "plant"\n'
                   '[rigs.agents.controller]\nkind = "controller"\nlaw = "ibc"\ngains = { file = "gains/ibc.toml" }\n')
    loaded = load_deploy(dep)
    ctl = next(a for a in loaded.agents if a.kind == "controller")
    _, gd = ctl.config.law_gains(loaded.scenarios["a"])
    assert gd.ki_per_s2 == tuned["ki_per_s2"]
    # a gains file of another law is refused, naming it
    dep.write_text(dep.read_text().replace('law = "ibc"', 'law = "bc"'))
    with pytest.raises(ConfigError, match="expected 'bc'"):
        load_deploy(dep)
    # a sweep spec: {name, law, file}
    spec = tmp_path / "sw.toml"
    spec.write_text(f'scenario = "experiment-external"\nlaws = ["ibc", {{name = "ibc-tuned", law = "ibc", file = "gains/ibc.toml"}}]\n')
    laws = S.law_configs(S.load_spec(spec), load_scenario("experiment-external"), spec)
    assert laws[1][1].k2_per_s == tuned["k2_per_s"] and laws[0][1].k2_per_s == 0.11
