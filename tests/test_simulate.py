"""The in-process closed loop (agents.loop.simulate), `twotank simulate` as a real subprocess, and the
summary.json it writes (agents.core.summary). Behaviour only; timings are in bench/bench_simulate.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from agents.core.result import Result
from agents.kernels.batchmetrics import from_metrics
from agents.loop import batch as B
from agents.loop import simulate as S
from agents.kernels.laws import LAWS
from agents.kernels.plant import model as plant_model
from agents.core.config import ConfigError
from agents.loop.scenario import SCENARIO_DIR, load_scenario
from agents.kernels import reference as sched
from agents.core.summary import build_run_entry, format_table, read_summary, write_summary

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted(f.stem for f in SCENARIO_DIR.glob("*.toml"))
PLATEAU_KEYS = {"r_cm", "rise_time_s", "overshoot_pct", "steady_error_pct", "ramp_end_error_pct", "u_steady_v"}


def twotank(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """`twotank ARGS...` as a real subprocess (python -m agents.apps.cli), from the repository root."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def with_variant(sc, kp_scale: float, h1_cm: float):
    """The scenario with the plant's pump factor and the initial h1 replaced (one batch variant)."""
    return msgspec.structs.replace(sc, plant=msgspec.structs.replace(sc.plant, Kp_scale=kp_scale),
                                   initial=msgspec.structs.replace(sc.initial, h1_cm=h1_cm))


# ---------------------------------------------------------------------------------------------
# The CLI, as a user meets it.


def test_simulate_cli_writes_summary_and_trace(tmp_path):
    out = tmp_path / "run"
    p = twotank("simulate", "paper-nominal", "--controller", "bc", "--out", str(out), "--set", "duration_s=100")
    assert p.returncode == 0, p.stderr
    assert "bc" in p.stdout and "steady error" in p.stdout  # the comparison table was printed

    doc = json.loads((out / "summary.json").read_text())
    assert doc["scenario"] == "paper-nominal"
    assert [r["controller"] for r in doc["runs"]] == ["bc"]
    run = doc["runs"][0]
    assert run["rig"] == "bc"
    assert set(run["final"]) == {"h1_cm", "h2_cm"}
    m = run["metrics"]
    for key in ("iae_cm_s", "u_max_v", "u_min_v", "tv_u_v", "plateaus", "disturbances"):
        assert key in m
    assert len(m["plateaus"]) == 1 and PLATEAU_KEYS <= set(m["plateaus"][0])
    assert m["plateaus"][0]["r_cm"] == 10.0
    assert m["disturbances"] == []
    assert 0.0 <= m["u_min_v"] <= m["u_max_v"] <= 12.0

    z = S.load_trace(out / "bc.npz")
    n = 1000  # 100 s at 0.1 s
    for name in ("t_s", "seq", "h1_cm", "h2_cm", "h1_true_cm", "h2_true_cm", "r_cm", "r_dot_cm_s", "r_ddot_cm_s2"):
        assert z[name].shape == (n + 1,), name
    for name in ("u_cmd_v", "u_applied_v", "q_in_cm3_s", "outlet1_scale"):
        assert z[name].shape == (n,), name
    assert z.t_s[-1] == pytest.approx(100.0) and z.t_s[1] == pytest.approx(0.1) and z.ts_s == 0.1
    assert {f"internal.{k}" for k in LAWS["bc"].internals} <= set(z.keys())
    assert z.rig == "bc" and z.law == "bc" and z.scenario == "paper-nominal"
    assert run["final"]["h1_cm"] == z.h1_cm[-1]
    assert ((z.u_applied_v >= 0.0) & (z.u_applied_v <= 12.0)).all() and (z.h1_cm >= 0.0).all()
    assert 9.0 < z.h1_cm[-1] < 11.0  # 50 s into the 10 cm plateau


def test_simulate_cli_misspelled_field_fails_naming_it(tmp_path):
    p = twotank("simulate", "paper-nominal", "--controller", "bc", "--out", str(tmp_path),
                "--set", "duraton_s=100")
    assert p.returncode != 0
    assert "duraton_s" in p.stderr
    p = twotank("simulate", "paper-nominal", "--controller", "bc", "--out", str(tmp_path),
                "--set", "controller.k1=0.05")
    assert p.returncode != 0
    assert "'k1'" in p.stderr and "k1_per_s" in p.stderr  # names the field and what bc has
    assert not (tmp_path / "summary.json").exists()


def test_simulate_cli_help_lists_scenarios_laws_and_set_syntax():
    p = twotank("simulate", "--help")
    assert p.returncode == 0
    for name in [*SCENARIOS, *LAWS, "--set", "controller.", "summary.json", ".npz"]:
        assert name in p.stdout


def test_same_scenario_twice_gives_identical_traces(tmp_path):
    """Bit for bit, across two processes (the npz files) and in-process."""
    for d in ("a", "b"):
        p = twotank("simulate", "experiment-external", "-c", "ntsmc", "-c", "ibc", "--out", str(tmp_path / d),
                    "--set", "duration_s=200")
        assert p.returncode == 0, p.stderr
    for law in ("ntsmc", "ibc"):
        a, b = S.load_trace(tmp_path / "a" / f"{law}.npz"), S.load_trace(tmp_path / "b" / f"{law}.npz")
        assert a.keys() == b.keys()
        for k in a.keys():
            assert np.array_equal(a[k], b[k]), (law, k)
    sa, sb = read_summary(tmp_path / "a"), read_summary(tmp_path / "b")
    for ra, rb in zip(sa["runs"], sb["runs"]):
        assert ra["metrics"] == rb["metrics"] and ra["final"] == rb["final"]


# ---------------------------------------------------------------------------------------------
# Step order and inputs.


@pytest.mark.parametrize("name", SCENARIOS)
def test_schedule_equals_scheduler_kernel_bit_for_bit(name):
    """The vectorised per-sample inputs are exactly what the scheduler agent computes per sample."""
    sc = load_scenario(name)
    sch = S.schedule(sc)
    tab = sched.table(sc.reference)
    assert len(sch.t) == sc.n_samples + 1
    for k in range(0, sc.n_samples + 1, 7):
        t = k * sc.ts_s
        assert sch.t[k] == t
        ref, dist = sched.reference(t, tab), sched.disturbance(t, sc.disturbances)
        assert (sch.r[k], sch.r_dot[k], sch.r_ddot[k]) == (ref.r, ref.r_dot, ref.r_ddot)
        assert (sch.q_in[k], sch.outlet1[k]) == (dist.q_in, dist.outlet1_scale)


def test_loop_follows_the_documented_step_order():
    """Replaying the documented order with the kernels, sample by sample, gives the same bits."""
    sc = load_scenario("experiment-external", ["duration_s=160"])  # model mismatch + one pour
    cfg = sc.gains("ibc")
    res = S.simulate(sc, cfg, metrics=False)
    spec = LAWS["ibc"]
    P = spec.prepare(cfg, plant_model.coefficients(sc.model_params()), sc.ts_s)
    k_true = plant_model.coefficients(sc.plant_params())
    tab = sched.table(sc.reference)
    h1, h2 = sc.initial.h1_cm, sc.initial.h2_cm
    state = spec.init(P, S.LevelsSample(0.0, 0, h1, h2))
    for k in range(sc.n_samples):
        t = k * sc.ts_s
        ref, dist = sched.reference(t, tab), sched.disturbance(t, sc.disturbances)
        u, state, _ = spec.step(S.LevelsSample(t, k, h1, h2), ref, state, P)
        assert u == res.u_cmd_v[k] and min(max(u, 0.0), 12.0) == res.u_applied_v[k]
        assert (dist.q_in, dist.outlet1_scale) == (res.q_in_cm3_s[k], res.outlet1_scale[k])
        h1, h2 = plant_model.step(h1, h2, min(max(u, 0.0), 12.0), dist.q_in, dist.outlet1_scale,
                                  k_true, sc.ts_s, sc.substeps)
        assert (h1, h2) == (res.h1_cm[k + 1], res.h2_cm[k + 1]) == (res.h1_true_cm[k + 1], res.h2_true_cm[k + 1])


def test_plant_only_run_settles_at_the_true_plants_steady_state():
    """`constant` at the model's steady voltage for 10 cm: the exact plant settles at 10 cm, the
    mismatched one (pump -10 %, outlet +10 %) lower — the loop drives the true plant."""
    k_model = plant_model.coefficients(load_scenario("step-10cm").model_params())
    _, u10 = plant_model.steady_state(10.0, k_model)
    sc = load_scenario("step-10cm", [f"controllers.constant.u_v={u10!r}"])
    exact = S.simulate(sc, sc.gains("constant"))
    assert exact.final_h1_cm == pytest.approx(10.0, abs=0.02)
    assert (exact.u_cmd_v == u10).all() and (exact.u_applied_v == u10).all()
    off = load_scenario("step-10cm", [f"controllers.constant.u_v={u10!r}", "plant.Kp_scale=0.9", "plant.s1_scale=1.1"])
    low = S.simulate(off, off.gains("constant"))
    k_true = plant_model.coefficients(off.plant_params())
    # at rest: c2·s1·√h1 = a·√h2 and c·√h2 = c1·u  →  √h1 = c1·u·a/(c·c2)
    h1_rest = (k_true.c1 * u10 * k_true.a / (k_true.c * k_true.c2)) ** 2
    assert low.final_h1_cm == pytest.approx(h1_rest, abs=0.05) and h1_rest < 9.0


# ---------------------------------------------------------------------------------------------
# Batch = single runs: the batch engine (agents.loop.batch) behind simulate, sweep and tune.


@pytest.mark.parametrize("law", list(LAWS))
def test_batch_equals_single_runs(law):
    """Variant i of a batch (plant pump factor, initial level, and a gain for the laws that have
    one) equals the single run of that variant: bit for bit for every law built from + - * / √.
    ntsmc / ntsmc-smooth use fractional powers: numpy's vectorised pow differs from libm's
    (math, float **) by up to 1 ulp on this build (AVX-512), and the sliding mode amplifies it
    through its switching, so for them the levels agree to 1e-2 cm instead."""
    sc = load_scenario("experiment-external", ["duration_s=200"])
    cfg = sc.gains(law)
    kp, h1s = [0.85, 0.9, 1.0], [4.0, 5.5, 6.0]
    gain = {"bc": "k1_per_s", "ibc": "ki_per_s2", "pid": "kp_v_per_cm", "constant": "u_v"}.get(law)
    gvals = [getattr(cfg, gain) * f for f in (1.0, 1.5, 0.5)] if gain else None
    br = B.run(sc, cfg, plant={"Kp_scale": kp}, h1_cm=h1s, trace=True,
               gains={gain: gvals} if gain else None, block=2)  # blocks of 2: 2 + 1 variants
    exact = not law.startswith("ntsmc")
    for i in range(3):
        cfg_i = msgspec.structs.replace(cfg, **{gain: gvals[i]}) if gain else cfg
        single = S.simulate(with_variant(sc, kp[i], h1s[i]), cfg_i)
        one = br.variant(i)
        assert one.keys() == single.keys()
        if exact:
            for name in single.keys():
                assert np.array_equal(single[name], one[name]), name
            assert br.final_h1_cm[i] == single.final_h1_cm and one.metrics == single.metrics
        else:
            assert np.abs(single.h1_cm - one.h1_cm).max() < 1e-2


def test_batch_variant_is_the_single_runs_result_and_trace_file(tmp_path):
    """One result type (agents.core.result.Result): variant i of a batch with trace and metrics
    is the Result simulate gives for it — every field and the metrics — and both write the same
    trace file."""
    sc = load_scenario("paper-nominal", ["duration_s=100"])
    cfg = sc.gains("bc")
    br = B.run(sc, cfg, plant={"Kp_scale": [0.9, 1.0]}, trace=True)
    single = S.simulate(with_variant(sc, 1.0, sc.initial.h1_cm), cfg)
    one = br.variant(1)
    assert isinstance(one, Result) and one.n_variants is None and br.n_variants == 2
    assert one.metrics == single.metrics
    a, b = S.save_trace(tmp_path / "a.npz", single), S.save_trace(tmp_path / "b.npz", one)
    ta, tb = S.load_trace(a), S.load_trace(b)
    assert ta.keys() == tb.keys() and "u_applied_v" in ta and "h1_true_cm" in ta
    for k in ta.keys():
        assert np.array_equal(ta[k], tb[k]), k
    with pytest.raises(ValueError, match="batch"):
        S.save_trace(tmp_path / "c.npz", br)


def test_batch_of_ntsmc_smooth_eps_variants_equals_single_runs():
    """A batch whose ntsmc-smooth variants differ in eps_e2 (eps an array, so the choice of the
    linear region is made per variant) runs, and each variant equals its single run (to 1e-2 cm,
    the fractional-power tolerance of test_batch_equals_single_runs)."""
    sc = load_scenario("experiment-external", ["duration_s=200"])
    cfg = sc.gains("ntsmc-smooth")
    eps = [0.01, 0.02]
    br = B.run(sc, cfg, gains={"eps_e2": eps}, trace=True)
    for i, e in enumerate(eps):
        single = S.simulate(sc, msgspec.structs.replace(cfg, eps_e2=e), metrics=False)
        one = br.variant(i)
        assert np.abs(single.h1_cm - one.h1_cm).max() < 1e-2
        assert np.abs(single.u_cmd_v - one.u_cmd_v).max() < 0.05


@pytest.mark.parametrize("law", ["bc", "ibc"])
def test_batch_metrics_equal_single_run_metrics(law):
    """Streamed in chunks of 7 samples (and blocks of 2 variants), the per-variant metrics are
    the single runs' metrics, bit for bit: the batch kernel (BatchMetrics) gives MetricsKernel's
    Metrics per variant, and its flat columns are the same figures."""
    sc = load_scenario("experiment-external", ["duration_s=200"])  # a plateau and one pour
    kp, h1s = [0.85, 1.0, 1.1], [4.0, 5.0, 4.5]
    cols = {"plant": {"Kp_scale": np.array(kp)}, "initial": {"h1_cm": np.array(h1s)}}
    parts = [B.run_block(sc, sc.gains(law), {g: {f: v[lo:hi] for f, v in c.items()} for g, c in cols.items()}, hi - lo,
                         messages=True, chunk_values=7 * (hi - lo)) for lo, hi in ((0, 2), (2, 3))]
    br = B.concat(parts)
    assert len(br.metrics) == 3
    for i in range(3):
        single = S.simulate(with_variant(sc, kp[i], h1s[i]), sc.gains(law))
        assert br.metrics[i] == single.metrics
        assert br.metrics[i].disturbances[0].peak_dev_cm is not None
        flat = from_metrics(single.metrics)
        assert all(br.columns[k][i] == v or (np.isnan(br.columns[k][i]) and np.isnan(v)) for k, v in flat.items())


def test_batch_in_worker_processes_equals_in_process():
    sc = load_scenario("paper-external", ["duration_s=100"])
    kp = np.linspace(0.8, 1.2, 6)
    here = B.run(sc, sc.gains("bc"), plant={"Kp_scale": kp}, metrics=False)
    spawned = B.run(sc, sc.gains("bc"), plant={"Kp_scale": kp}, workers=2)
    assert np.array_equal(here.final_h1_cm, spawned.final_h1_cm) and np.array_equal(here.final_h2_cm, spawned.final_h2_cm)
    assert len(spawned.metrics) == 6 and here.metrics is None
    assert here.final_h1_cm[0] < here.final_h1_cm[-1]  # a stronger pump, a higher level after 100 s of climb


def test_batch_rejects_bad_variants():
    sc = load_scenario("paper-nominal", ["duration_s=1"])
    with pytest.raises(ValueError, match="Kp_scal"):
        B.run(sc, sc.gains("bc"), plant={"Kp_scal": [1.0, 1.1]})
    with pytest.raises(ValueError, match="differ in length"):
        B.run(sc, sc.gains("bc"), plant={"Kp_scale": [1.0, 1.1]}, h1_cm=[4.0, 4.0, 4.0])
    with pytest.raises(ValueError, match="k9"):
        B.run(sc, sc.gains("bc"), gains={"k9": [1.0]})
    with pytest.raises(ValueError, match="need a seed"):
        B.run_block(sc, sc.gains("bc"), {"sensors": {"noise_std_cm": np.array([0.1])}}, 1)


# ---------------------------------------------------------------------------------------------
# The physics the comparison must show.


def test_exact_model_bc_has_no_static_error():
    """docs/laws.md: with an exact model the printed BC has no static error (the paper's 27/20/45 %
    is lag at the ramp ends)."""
    sc = load_scenario("paper-nominal")
    m = S.simulate(sc, sc.gains("bc")).metrics
    assert [p.r_cm for p in m.plateaus] == [10.0, 16.0, 8.0]
    for p in m.plateaus:
        assert p.steady_error_pct < 0.1
        assert p.ramp_end_error_pct > 10.0


def test_model_mismatch_integral_action_removes_the_static_error():
    """experiment-external (plant pump -10 %, outlet +10 % vs the model): BC keeps a static error,
    IBC's integrator removes most of it. The figures are printed (pytest -s) for docs/results.md."""
    sc = load_scenario("experiment-external")
    ms = {law: S.simulate(sc, sc.gains(law)).metrics for law in ("ntsmc", "bc", "ibc")}
    for law, m in ms.items():
        print(law, "steady error % per plateau:", [round(p.steady_error_pct, 2) for p in m.plateaus])
    for p_bc, p_ibc in zip(ms["bc"].plateaus, ms["ibc"].plateaus):
        assert p_bc.steady_error_pct > 1.0  # the model is wrong and nothing integrates
        assert p_ibc.steady_error_pct < p_bc.steady_error_pct
    assert max(p.steady_error_pct for p in ms["ibc"].plateaus) < max(p.steady_error_pct for p in ms["bc"].plateaus) / 2


# ---------------------------------------------------------------------------------------------
# Controller configuration and the summary API.


def test_controller_overrides_route_to_the_laws_that_have_the_field():
    assert S.route_overrides(["controller.k1_per_s=0.05", "duration_s=5"], ["ntsmc", "bc", "ibc"]) == [
        "controllers.bc.k1_per_s=0.05", "controllers.ibc.k1_per_s=0.05", "duration_s=5"]
    sc = load_scenario("paper-nominal", S.route_overrides(["controller.k1_per_s=0.05"], ["bc", "ntsmc"]))
    assert sc.gains("bc").k1_per_s == 0.05 and sc.gains("ibc").k1_per_s == LAWS["ibc"].gains().k1_per_s
    with pytest.raises(ConfigError, match="phi_bondary"):
        S.route_overrides(["controller.phi_bondary=0.1"], ["ntsmc", "bc"])


def test_scenario_file_gain_tables(tmp_path):
    src = (SCENARIO_DIR / "paper-nominal.toml").read_text()
    good = tmp_path / "g.toml"
    good.write_text(src + "\n[controllers.ntsmc-smooth]\nphi_boundary = 0.25\n[controllers.bc]\nk2_per_s = 0.2\n")
    sc = load_scenario(good)
    assert sc.gains("ntsmc-smooth").phi_boundary == 0.25 and sc.gains("bc").k2_per_s == 0.2
    assert sc.gains("ntsmc") == LAWS["ntsmc"].gains()
    bad = tmp_path / "b.toml"
    bad.write_text(src + "\n[controllers.bc]\nk2_per_sec = 0.2\n")
    with pytest.raises(ConfigError, match=r"k2_per_sec.*controllers\.bc"):
        load_scenario(bad)
    bad.write_text(src + "\n[controllers.bcc]\nk2_per_s = 0.2\n")
    with pytest.raises(ConfigError, match="bcc"):
        load_scenario(bad)


def test_summary_round_trip_and_table(tmp_path):
    sc = load_scenario("paper-external", ["duration_s=500"])
    runs = []
    for law in ("bc", "ibc"):
        res = S.simulate(sc, sc.gains(law))
        runs.append(build_run_entry(f"rig-{law}", law, res.final_h1_cm, res.final_h2_cm, res.metrics, note="x"))
    path = write_summary(tmp_path, sc.name, runs, source="test")
    doc = read_summary(path)
    assert doc["scenario"] == "paper-external" and doc["source"] == "test"
    assert [r["rig"] for r in doc["runs"]] == ["rig-bc", "rig-ibc"] and doc["runs"][0]["note"] == "x"
    assert "type" not in doc["runs"][0]["metrics"]  # the message envelope is not a figure
    assert doc["runs"][0]["metrics"]["disturbances"][0]["t_start_s"] == 460.0
    table = format_table(doc)
    assert "rig-bc/bc" in table and "rejection time" in table and "plateau 10 cm" in table
    (tmp_path / "bad.json").write_text('{"runs": [{}]}')
    with pytest.raises(ValueError, match="bad.json"):
        read_summary(tmp_path / "bad.json")
