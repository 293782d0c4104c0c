"""The emulated rig's chain, shortened: identify → tune → predict → run (bench/bench_model_chain.py
runs it at real speed; its figures are in docs/identification.md).

The emulated board (deploy/rig/emulated.toml: 10-bit ADC, 2 mV sensor noise, 0.5 V pump dead zone,
here with a pump 10 % weaker and a tank-1 outlet 10 % larger than the scenario's plant, its
``[emulator.plant]``) drives tanks 40 times faster than paper-fit (outlet areas and pump × 40: the
same levels at rest, time constants / 40), at Ts = 0.2 s, as tests/test_identify_rig.py does:

1. the identification staircase in realtime (10 s), ``twotank identify`` on its archive: a model
   file with its uncertainty and the sensors' noise and quantum (the ADC's);
2. ``twotank tune ibc --uncertainty MODEL.toml`` on a 30 s step to 10 cm (IBC's gains × 40 and
   ki × 40², the twin's time scale, as the start; a small budget);
3. ``twotank run DEPLOY --predict`` with the rig's model file and the tuned gains (the prediction
   from the model's plants), then ``twotank report``: the measured steady error beside its band.

The claim a test can hold on a shared machine: the measured steady error is within three
half-widths of the band's middle (the bench holds it to the band itself, at real speed, where a
host stall costs 1/40 of what it costs here); the report marks exactly what is outside.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from agents.apps import predict as P
from agents.kernels.identify import physical_of
from agents.loop.scenario import load_model_file, read_model_file

ROOT = Path(__file__).resolve().parent.parent
SPEEDUP = 40.0
TRUTH = {"Kp_scale": 0.9, "s1_scale": 1.1}  # the emulated tanks against the twin (its [emulator.plant])
ADC_STEP_CM = 5.0 / 1023.0 * 9.3458  # one count of the board's 10-bit ADC on tank 1


def twotank(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def sets(pairs) -> list[str]:
    return [a for s in pairs for a in ("--set", s)]


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """The twin, the rig file and the identified model file (step 1)."""
    d = tmp_path_factory.mktemp("chain")
    twin = d / "twin.toml"
    twin.write_text(f'preset = "paper-fit"\norifice_area_scale = {3.443 * SPEEDUP!r}\nKp_cm3_s_V = {7.687 * SPEEDUP!r}\n')
    shipped = (ROOT / "deploy" / "rig" / "emulated.toml").read_text()
    assert "\nboard_watchdog_ms = 500 " in shipped and "\npump_dead_zone_v = 0.5 " in shipped
    rig = d / "emulated.toml"  # a pump command every 0.2 s: the board's watchdog at 2 s (test_identify_rig)
    rig.write_text(shipped.replace("\nboard_watchdog_ms = 500 ", "\nboard_watchdog_ms = 2000 ")
                   + "\n[emulator.plant]\n" + "".join(f"{k} = {v!r}\n" for k, v in TRUTH.items()))
    link = d / "rig"
    wiring = [f"rigs.0.agents.plant.config={rig}", f"rigs.0.agents.board.config={rig}",
              f"rigs.0.agents.plant.port={link}", f"rigs.0.agents.board.link={link}"]
    p = twotank("run", "deploy/identify-rig-emulated.toml", "--out", str(d / "ident"), "--no-progress",
                *sets([f"plant.file={twin}", "controllers.staircase.levels_v=[4.0, 10.0, 6.0, 3.9]",
                       "controllers.staircase.step_s=2.5", "duration_s=10.0", "ts_s=0.2", *wiring]))
    assert p.returncode == 0, p.stderr[-3000:]
    model = d / "model.toml"
    q = twotank("identify", str(d / "ident" / "identify-rig-emulated.mcap"), "--prior", str(twin), "--out", str(model))
    assert q.returncode == 0, q.stdout + q.stderr
    return {"dir": d, "twin": twin, "rig": rig, "link": link, "model": model, "identify": q.stdout}


@pytest.mark.realtime
def test_identify_gives_a_model_with_its_uncertainty_and_the_adcs_noise(chain):
    got = physical_of(load_model_file(chain["model"]))
    truth = physical_of(load_model_file(chain["twin"]))
    errs = {"Kp": got.Kp / (truth.Kp * 0.9) - 1.0, "s1": got.s1 / (truth.s1 * 1.1) - 1.0, "s2": got.s2 / truth.s2 - 1.0}
    assert all(abs(e) < 0.05 for e in errs.values()), errs  # test_identify_rig's bound on a loaded host
    mf = read_model_file(chain["model"])
    assert mf.uncertainty.quantities == ["Kp_cm3_s_V", "s1_cm2", "s2_cm2"]
    assert mf.sensors.quantum_cm == pytest.approx(ADC_STEP_CM, rel=1e-3)  # the ADC's step, from the readings
    assert 0.0 < mf.sensors.noise_std_cm < 0.1


@pytest.mark.realtime
def test_tune_predict_run_the_measured_steady_error_against_its_band(chain):
    d, K = chain["dir"], SPEEDUP
    scen = d / "step.toml"
    scen.write_text(f'name = "chain-step"\nduration_s = 30.0\nts_s = 0.2\n[plant]\nfile = "twin.toml"\n'
                    f'[reference]\npoints = [[0.0, 4.0], [{50.0 / K!r}, 10.0]]\n[controllers.ibc]\n'
                    f"k1_per_s = {0.032 * K!r}\nk2_per_s = {0.11 * K!r}\nki_per_s2 = {0.001 * K * K!r}\n")
    gains = d / "ibc.toml"
    t = twotank("tune", "ibc", "--scenario", str(scen), "--uncertainty", str(chain["model"]), "--range", "2",
                "--budget", "12", "--plants", "4", "--holdout", "6", "--popsize", "6", "--out", str(gains))
    assert t.returncode == 0, t.stderr
    assert "sensor noise" in t.stdout and f"quantum {ADC_STEP_CM:.3g} cm" in t.stdout, t.stdout
    dep = d / "dep.toml"
    src = (ROOT / "deploy" / "rig-emulated.toml").read_text()
    dep.write_text(src.replace('scenario = "paper-nominal"', f'scenario = "{scen}"')
                   .replace('name = "nominal"', 'name = "nominal"\nmodel = "model.toml"')
                   .replace('law = "ntsmc-smooth"', 'law = "ibc"\ngains = { file = "ibc.toml" }'))
    out = d / "run"
    r = twotank("run", str(dep), "--predict", "--predict-variants", "60", "--out", str(out), "--no-progress",
                *sets([f"rigs.0.agents.plant.config={chain['rig']}", f"rigs.0.agents.board.config={chain['rig']}",
                       f"rigs.0.agents.plant.port={chain['link']}", f"rigs.0.agents.board.link={chain['link']}"]))
    assert r.returncode == 0, r.stderr[-3000:]
    pred = json.loads((out / "prediction.json").read_text())
    assert pred["rigs"]["nominal"]["law"] == "ibc" and pred["rigs"]["nominal"]["model"] == str(chain["model"])
    rep = twotank("report", str(out), "--no-figures")
    assert rep.returncode == 0, rep.stderr
    rows = P.compare(pred, json.loads((out / "summary.json").read_text()))
    md = (out / "report.md").read_text()
    assert md.count("| **outside** |") == sum(x["inside"] is False for x in rows)
    steady = next(x for x in rows if x["metric"] == "p0.steady_error_pct")
    half = (steady["p95"] - steady["p5"]) / 2.0
    print(f"emulated rig {K:g}x: steady error {steady['measured']:.3f} %, predicted "
          f"{steady['p5']:.3f} … {steady['p95']:.3f} % (inside: {steady['inside']})")
    assert abs(steady["measured"] - steady["p50"]) <= 3.0 * max(half, 0.01), steady
