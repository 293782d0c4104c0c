"""The one result type (agents/core/result.py): every producer gives the same fields with the same
values — the in-process run, the batch engine (a batch of one), the distributed lock-step run's
<rig>.npz and its .mcap archive read back; the command and the voltage applied differ exactly where
the plant side clamped or cut; dict, table and pandas access; traces of the previous format."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.apps.results.readback import read_results
from agents.core.limits import SafetyLimits
from agents.core.result import FIELDS, Result, load_trace, save_trace
from agents.core.summary import metrics_dict
from agents.loop import batch
from agents.loop.scenario import load_scenario
from agents.loop.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent
#: 12 V held on paper-nominal's rig: tank 2 passes 6 cm, the overflow interlock cuts the pump until
#: both levels are back under 5.5 cm, then lets it run again (several trips in 60 s)
TRIP = ["safety.overflow_cm=6", "safety.overflow_release_cm=5.5", 'rigs.0.agents.controller.law="constant"',
        "controllers.constant.u_v=12", "duration_s=60"]
LIMITS = SafetyLimits(overflow_cm=6.0, overflow_release_cm=5.5)


def same(a, b) -> bool:
    """Bit-equal, NaN equal to NaN."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


@pytest.fixture(scope="module")
def tripped_run(tmp_path_factory):
    """`twotank run` of paper-nominal (plant, controller, scheduler, metrics, recorder) with the
    interlock tripping: its directory, holding nominal.npz and paper-nominal.mcap."""
    out = tmp_path_factory.mktemp("trip")
    args = [sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out", str(out), "--no-progress"]
    for s in TRIP:
        args += ["--set", s]
    p = subprocess.run(args, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    return out


def test_every_producer_gives_the_same_field_values(tripped_run):
    scen = load_scenario("paper-nominal", [s for s in TRIP if not s.startswith(("safety.", "rigs."))])
    cfg = scen.gains("constant")
    producers = {
        "in-process": simulate(scen, cfg, safety=LIMITS),
        "batch of one": batch.run(scen, cfg, n_variants=1, limits=LIMITS, trace=True).variant(0),
        "lock-step .npz": load_trace(tripped_run / "nominal.npz"),
        "the .mcap read back": read_results(tripped_run / "paper-nominal.mcap", "nominal")[0],
    }
    ref = producers["in-process"]
    assert (ref.u_cmd_v != ref.u_applied_v).any()  # the interlock did cut: the two fields differ
    for name, res in producers.items():
        assert isinstance(res, Result) and res.n_samples == scen.n_samples, name
        over_bus = name in ("lock-step .npz", "the .mcap read back")
        for f in [*FIELDS, *(f"internal.{k}" for k in ref.internals)]:
            if over_bus and f in ("h1_true_cm", "h2_true_cm"):
                assert getattr(res, f) is None, (name, f)  # the bus carries the readings only
            else:
                assert same(res[f], ref[f]), (name, f)
        assert res.ts_s == scen.ts_s and res.law == "constant", name
    # and the figures: the batch's Metrics, the metrics agent's in summary.json, the in-process run's
    run = json.loads((tripped_run / "summary.json").read_text())["runs"][0]
    assert producers["batch of one"].metrics == ref.metrics
    assert run["metrics"] == json.loads(json.dumps(metrics_dict(ref.metrics)))


def test_command_and_voltage_applied_differ_exactly_where_the_plant_side_acted():
    """u_cmd_v is what the law sent, u_applied_v what the plant side applied: equal but where it
    clamped a command to its pump range or the interlock held the pump at 0 V; in process and in
    a batch alike, and the metrics are those of the voltage applied."""
    scen = load_scenario("paper-nominal", ["duration_s=60"])
    ntsmc = simulate(scen, scen.gains("ntsmc"), safety=SafetyLimits(u_max_v=10.0))  # chatters 0 ↔ 12 V
    clamped = ntsmc.u_cmd_v > 10.0
    assert clamped.any() and np.array_equal(ntsmc.u_cmd_v != ntsmc.u_applied_v, clamped)
    assert (ntsmc.u_applied_v[clamped] == 10.0).all() and ntsmc.metrics.u_max_v == 10.0
    const = load_scenario("paper-nominal", ["duration_s=60", "controllers.constant.u_v=12"])
    res = batch.run(const, const.gains("constant"), gains={"u_v": [12.0, 3.0]}, limits=LIMITS, trace=True)
    cut = res.u_cmd_v != res.u_applied_v
    assert cut[:, 0].any() and not cut[:, 1].any()  # 3 V never fills tank 2 to 6 cm
    assert (res.u_applied_v[cut] == 0.0).all()
    assert res.columns["interlock_s"][0] == pytest.approx(cut[:, 0].sum() * const.ts_s)
    assert res.metrics[0].u_min_v == 0.0 and res.metrics[0].u_mean_v < 12.0  # on the voltage applied


def test_dict_table_and_pandas_access(tmp_path):
    scen = load_scenario("experiment-external", ["duration_s=20", "sensors.noise_std_cm=0.05"])
    res = simulate(scen, scen.gains("ibc"))
    n = scen.n_samples
    assert "h1_true_cm" in res and "internal.xi" in res and res["internal.xi"] is res.internals["xi"]
    with pytest.raises(KeyError, match="h3_cm.*it has: t_s, seq"):
        res["h3_cm"]
    d = res.to_dict()
    assert list(d)[:3] == ["t_s", "seq", "h1_cm"] and d["u_applied_v"] is res.u_applied_v
    tab = res.table()
    assert all(len(v) == n + 1 for v in tab.values())
    assert np.isnan(tab["u_applied_v"][-1]) and np.array_equal(tab["u_applied_v"][:-1], res.u_applied_v)
    b = batch.run(scen, scen.gains("ibc"), plant={"Kp_scale": [0.9, 1.1]}, trace=True)
    bt = b.table()
    assert np.array_equal(bt["variant"], np.repeat([0, 1], n + 1))
    assert np.array_equal(bt["h1_cm"][n + 1:], b.h1_cm[:, 1]) and np.array_equal(bt["t_s"][n + 1:], b.t_s)
    if os.environ.get("CI") == "true":
        import pandas as pd  # here: pandas is optional; the test extra has it, so under CI a missing one fails
    else:
        pd = pytest.importorskip("pandas")
    df = res.to_pandas()
    assert isinstance(df, pd.DataFrame) and list(df.columns) == list(tab) and len(df) == n + 1
    assert np.array_equal(df["h1_cm"].to_numpy(), res.h1_cm)
    assert df["u_cmd_v"].isna().sum() == 1  # nothing is commanded over [t_N, t_N+1) in the run
    long = b.to_pandas()
    assert len(long) == 2 * (n + 1) and long.groupby("variant")["h1_cm"].last().tolist() == list(b.final_h1_cm)


def test_a_trace_of_the_previous_format_loads_with_what_its_u_meant(tmp_path):
    """Before the one result type: t, h1, h2, r and u, where u was the command in `twotank
    simulate`'s files (beside u_applied) and the voltage applied in `twotank run`'s (beside u_cmd)."""
    scen = load_scenario("paper-nominal", ["duration_s=10"])
    ref = simulate(scen, scen.gains("bc"))
    old = {"t": ref.t_s, "h1": ref.h1_cm, "h2": ref.h2_cm, "r": ref.r_cm, "scenario": np.array("paper-nominal"),
           "law": np.array("bc"), "internal.e1": ref.internals["e1"]}
    np.savez_compressed(tmp_path / "sim.npz", **old, u=ref.u_cmd_v, u_applied=ref.u_applied_v)
    np.savez_compressed(tmp_path / "run.npz", **old, u=ref.u_applied_v, u_cmd=ref.u_cmd_v,
                        status=np.array("completed"), complete_span=np.array(100))
    for name in ("sim", "run"):
        got = load_trace(tmp_path / f"{name}.npz")
        for f in ("t_s", "h1_cm", "h2_cm", "r_cm", "u_cmd_v", "u_applied_v", "internal.e1"):
            assert np.array_equal(got[f], ref[f]), (name, f)
        assert got.ts_s == 0.1 and got.law == "bc" and np.array_equal(got.seq, np.arange(101))
    assert load_trace(tmp_path / "run.npz").status == "completed"
    np.savez_compressed(tmp_path / "which.npz", **old, u=ref.u_cmd_v)
    with pytest.raises(ValueError, match=r"which\.npz.*neither u_applied nor u_cmd"):
        load_trace(tmp_path / "which.npz")
    np.savez_compressed(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match=r"other\.npz: not a trace"):
        load_trace(tmp_path / "other.npz")
    back = load_trace(save_trace(tmp_path / "new.npz", ref))  # and the current format, round trip
    assert back.keys() == ref.keys() and all(np.array_equal(back[k], ref[k]) for k in ref.keys())
