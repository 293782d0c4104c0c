"""Predict, then run: `twotank predict DEPLOY.toml` gives each figure's band from the rig's model file
and its uncertainty; `twotank run --predict` keeps it as DIR/prediction.json, and `twotank report`
shows the measured figures next to their bands, marking those outside (issue "From the rig's model
to gains it can use"). The emulated rig's chain is tests/test_model_chain.py."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.apps import predict as P
from agents.core.config import ConfigError
from agents.loop.scenario import load_scenario
from agents.loop.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent
MODEL = """preset = "paper-fit"
Kp_scale = 0.9
s1_scale = 1.1
[uncertainty]
quantities = ["Kp_cm3_s_V", "s1_cm2"]
mean = [6.9183, 0.42952]
covariance = [[0.0009, 0.0], [0.0, 4e-7]]
[sensors]
noise_std_cm = 0.05
"""


def twotank(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def deploy(tmp_path: Path, model: str | None = "m.toml", law: str = "ibc") -> Path:
    """A lock-step deploy of one simulated rig: its plant is the model file's (the scenario's
    [plant] file), read through the model's sensor noise; the rig names the model file."""
    (tmp_path / "m.toml").write_text(MODEL)
    scen = tmp_path / "scen.toml"
    scen.write_text('name = "pred"\nduration_s = 600.0\n[plant]\nfile = "m.toml"\n[sensors]\nnoise_std_cm = 0.05\n'
                    'seed = 21\n[reference]\npoints = [[0.0, 4.0], [50.0, 10.0], [300.0, 10.0], [350.0, 14.0], '
                    '[600.0, 14.0]]\n')
    dep = tmp_path / "dep.toml"
    dep.write_text(f'scenario = "scen.toml"\nmode = "lockstep"\n[[rigs]]\nname = "r"\n'
                   + (f'model = "{model}"\n' if model else "")
                   + f'[rigs.agents.plant]\nkind = "plant"\n[rigs.agents.controller]\nkind = "controller"\nlaw = "{law}"\n'
                   '[rigs.agents.scheduler]\nkind = "scheduler"\n[rigs.agents.metrics]\nkind = "metrics"\n')
    return dep


def test_band_and_compare_mark_what_falls_outside():
    b = P.band(np.array([1.0, 2.0, np.nan, 3.0, np.inf]))
    assert b["n"] == 5 and b["n_defined"] == 4 and b["p5"] == 1.0 and b["p95"] == np.inf
    pred = {"rigs": {"r": {"bands": {"tv_u_v": {"p5": 10.0, "p50": 20.0, "p95": 30.0},
                                     "iae_cm_s": {"p5": 1.0, "p50": 2.0, "p95": 3.0},
                                     "p0.steady_error_pct": {"p5": 0.1, "p50": 0.2, "p95": 0.3},
                                     "p0.overshoot_pct": {"p5": 1.0, "p50": 2.0, "p95": 3.0}}}}}
    summ = {"runs": [{"rig": "r", "metrics": {"tv_u_v": 25.0, "iae_cm_s": 9.0,
                                              "plateaus": [{"steady_error_pct": 0.2, "overshoot_pct": None}]}},
                     {"rig": "other", "metrics": {"tv_u_v": 1.0}}]}
    rows = {r["metric"]: r["inside"] for r in P.compare(pred, summ)}
    assert rows == {"tv_u_v": True, "iae_cm_s": False, "p0.steady_error_pct": True, "p0.overshoot_pct": None}


def test_predict_then_run_the_report_holds_each_figure_against_its_band(tmp_path):
    dep = deploy(tmp_path)
    p = twotank("predict", str(dep), "--variants", "40", "--out", str(tmp_path / "p.json"))
    assert p.returncode == 0, p.stderr
    assert "p0.steady_error_pct" in p.stdout and "40 plants of" in p.stdout
    pred = json.loads((tmp_path / "p.json").read_text())
    b = pred["rigs"]["r"]["bands"]["p0.steady_error_pct"]
    assert 0.0 <= b["p5"] <= b["p50"] <= b["p95"] < 2.0
    out = tmp_path / "run"
    q = twotank("run", str(dep), "--predict", "--predict-variants", "40", "--out", str(out), "--no-progress")
    assert q.returncode == 0, q.stderr
    assert json.loads((out / "prediction.json").read_text())["rigs"]["r"]["bands"] == pred["rigs"]["r"]["bands"]
    r = twotank("report", str(out), "--no-figures")
    assert r.returncode == 0, r.stderr
    md = (out / "report.md").read_text()
    assert "## Measured vs predicted" in md and "plateau 1 (10 cm): steady error (%)" in md
    rows = P.compare(pred, json.loads((out / "summary.json").read_text()))
    assert len([x for x in rows if x["metric"].endswith("steady_error_pct")]) == 2
    outside = [x for x in rows if x["inside"] is False]
    assert md.count("| **outside** |") == len(outside)  # the report marks exactly the figures outside their band
    known = [x for x in rows if x["inside"] is not None]
    assert f"{len(known) - len(outside)} of {len(known)} inside" in r.stdout, r.stdout
    for x in outside:
        assert f"outside: r {x['metric']} = " in r.stdout


def test_the_predicted_steady_error_bands_hold_nine_runs_in_ten(tmp_path):
    """The band is p5–p95 over plants drawn from the model, each with its own noise: runs of the
    model's plant under other noise seeds fall inside it about 90 % of the time (the band is
    calibrated; a single run falls outside one time in ten per figure, by construction)."""
    dep = deploy(tmp_path)
    pred = P.predict(dep, n=60, seed=3)["rigs"]["r"]["bands"]
    scen = [load_scenario(tmp_path / "scen.toml", [f"model.file={tmp_path / 'm.toml'}", f"sensors.seed={s}"])
            for s in range(30)]
    inside = []
    for sc in scen:
        m = simulate(sc, sc.gains("ibc")).metrics
        for i, p in enumerate(m.plateaus):
            b = pred[f"p{i}.steady_error_pct"]
            inside.append(b["p5"] <= p.steady_error_pct <= b["p95"])
    assert 0.75 <= np.mean(inside) <= 1.0, np.mean(inside)


def test_a_rig_without_a_model_file_or_without_uncertainty_is_named(tmp_path):
    with pytest.raises(ConfigError, match="rig 'r' names no model file"):
        P.predict(deploy(tmp_path, model=None))
    plain = tmp_path / "plain.toml"
    plain.write_text('preset = "paper-fit"\n')
    with pytest.raises(ConfigError, match="plain.toml: no \\[uncertainty\\]"):
        P.predict(deploy(tmp_path, model="plain.toml"))
    p = twotank("run", str(deploy(tmp_path, model="plain.toml")), "--predict", "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "--predict" in p.stderr and "no [uncertainty]" in p.stderr
    assert math.isnan(P.band(np.array([np.nan, np.nan]))["p50"])


def test_inflate_widens_the_bands_from_the_same_model(tmp_path):
    """``twotank predict --inflate F`` draws the plants with the model's standard deviations × F:
    the same model and seed give wider bands (a rig known to be off by more than its fit says);
    F = 0 is the identified plant alone; a bad F is one line naming the option."""
    dep = deploy(tmp_path)

    def width(inflate: float) -> float:
        b = P.predict(dep, n=40, seed=5, inflate=inflate)["rigs"]["r"]["bands"]["iae_cm_s"]
        return b["p95"] - b["p5"]

    w0, w1, w4 = width(0.0), width(1.0), width(4.0)
    assert w0 < w1 < w4 and w4 > 2.0 * w1, (w0, w1, w4)
    p = twotank("predict", str(dep), "--variants", "20", "--inflate", "4", "--out", str(tmp_path / "p.json"))
    assert p.returncode == 0, p.stderr
    assert json.loads((tmp_path / "p.json").read_text())["rigs"]["r"]["inflate"] == 4.0
    bad = twotank("predict", str(dep), "--inflate", "-1")
    assert bad.returncode == 2 and "--inflate must be a number in 0..100, got -1.0" in bad.stderr
