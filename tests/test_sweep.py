"""Sweeps: the vectorised metrics against the scalar kernel, the sweep kernel against simulate,
its sensors / delay / interlock against their definitions, reproducibility however the work is
cut, spec errors that name the field, and `twotank sweep` end to end (real processes, files)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.loop import batch
from agents.loop import simulate as SIM
from agents.kernels.laws import get as get_law
from agents.kernels.metrics import MetricsKernel
from agents.kernels.plant import model as plant_model
from agents.kernels.plant.safety import Safety, SafetyRules
from agents.core.config import ConfigError
from agents.loop.scenario import load_scenario
from agents.kernels.reference import plateaus
from agents.apps.sweep import app, spec as S
from agents.loop.batch import run_block
from agents.kernels.batchmetrics import BatchMetrics, from_metrics

ROOT = Path(__file__).resolve().parent.parent


def same(a, b) -> bool:
    """Bit-equal, NaN equal to NaN."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


def test_batch_metrics_equal_the_scalar_kernel_bit_for_bit_in_any_chunking():
    sc = load_scenario("experiment-external", ["duration_s=700"])
    kp = [0.8, 1.0, 1.2]
    res = batch.run(sc, sc.gains("ibc"), plant={"Kp_scale": kp}, trace=True, metrics=False)
    n = sc.n_samples
    t, r = res.t_s[:n], res.r_cm[:n]
    H1, H2, U = res.h1_cm[:n], res.h2_cm[:n], res.u_applied_v
    for chunk in (n, 997, 64):
        bm = BatchMetrics.from_scenario(3, sc)
        for k0 in range(0, n, chunk):
            sl = slice(k0, k0 + chunk)
            bm.update(t[sl], H1[sl], H2[sl], r[sl], U[sl])
        got = bm.result()
        for i in range(3):
            mk = MetricsKernel.from_scenario(sc)
            mk.update(t, H1[:, i], H2[:, i], r, U[:, i])
            want = from_metrics(mk.snapshot())
            assert set(want) <= set(got)
            bad = [k for k, v in want.items() if not same(got[k][i], v)]
            assert not bad, (chunk, i, bad[:5], [(got[k][i], want[k]) for k in bad[:3]])
            assert bm.snapshot()[i] == mk.snapshot()  # the same figures as Metrics messages
    assert len(plateaus(sc.reference, sc.duration_s)) == 3 and "d1.rejection_time_s" in got


@pytest.mark.parametrize("law", ["bc", "ibc"])
def test_sweep_block_equals_simulate_bit_for_bit(law):
    sc = load_scenario("experiment-external", ["duration_s=600"])
    kp = np.array([0.85, 1.1])
    out = run_block(sc, sc.gains(law), {"plant": {"Kp_scale": kp}}, 2).columns
    for i, v in enumerate(kp):
        one = load_scenario("experiment-external", ["duration_s=600", f"plant.Kp_scale={float(v)!r}"])
        res = SIM.simulate(one, one.gains(law))
        want = from_metrics(res.metrics)
        bad = [k for k, x in want.items() if not same(out[k][i], x)]
        assert not bad, bad[:5]
        assert out["final_h1_cm"][i] == res.final_h1_cm and out["final_h2_cm"][i] == res.final_h2_cm
        assert out["final_h1_true_cm"][i] == res.h1_true_cm[-1] and out["final_h2_true_cm"][i] == res.h2_true_cm[-1]
        assert out["interlock_trips"][i] == 0


@pytest.mark.parametrize("case", ["u_max_v", "overflow"])
def test_sweep_block_equals_simulate_with_safety_limits_and_an_overflow_trip(case):
    """The sweep's plant side is the Safety kernel through agents.loop.step's step, as simulate's: with a
    non-default [safety] pump range (commands clamped to [0.5, 7.5] V), and when the overflow
    interlock trips (11-12 V open loop past a 25 cm interlock), a variant equals simulate with the
    same limits, bit for bit."""
    from agents.core.limits import SafetyLimits

    if case == "u_max_v":
        name, sets, law, cols, vals = "experiment-external", ["duration_s=400"], "ibc", "plant", [0.85, 1.1]
        limits = SafetyLimits(u_max_v=7.5, u_min_v=0.5)
    else:
        name, sets, law, cols, vals = "step-10cm", ["duration_s=400", "plant.preset=table1"], "constant", "gains", [12.0, 11.0]
        limits = SafetyLimits(overflow_cm=25.0, overflow_release_cm=24.0)
    sc = load_scenario(name, sets)
    key = "Kp_scale" if cols == "plant" else "u_v"
    blk = run_block(sc, sc.gains(law), {cols: {key: np.array(vals)}}, 2, limits=limits, trace=True, messages=True)
    out = blk.columns
    for i, v in enumerate(vals):
        over = f"plant.Kp_scale={v!r}" if cols == "plant" else f"controllers.constant.u_v={v!r}"
        one = load_scenario(name, [*sets, over])
        res = SIM.simulate(one, one.gains(law), safety=limits)
        # the sweep's metrics are simulate's (and the metrics agent's): on the readings and the
        # voltage applied, so they agree where the plant side clamped or cut the command too
        assert blk.metrics[i] == res.metrics
        bad = [k for k, x in from_metrics(res.metrics).items() if not same(out[k][i], x)]
        assert not bad, (case, i, bad[:5])
        assert not same(res.u_cmd_v, res.u_applied_v)
        for f in res.keys():
            assert same(blk.variant(i)[f], res[f]), f
        assert out["final_h1_cm"][i] == res.final_h1_cm and out["final_h2_cm"][i] == res.final_h2_cm
        if case == "u_max_v":
            assert res.u_applied_v.max() <= 7.5 and (res.u_cmd_v > 7.5).any()  # the limit is what bit
        else:
            assert out["interlock_trips"][i] >= 1 and (res.u_applied_v == 0.0).any() and (res.u_cmd_v > 0).all()


def _variant_cols(lo, hi, n=23):
    rng = np.random.default_rng(7)
    kp, s1 = rng.uniform(0.85, 1.15, n), rng.uniform(0.85, 1.15, n)
    sig, d = np.full(n, 0.05), np.arange(n) % 4
    return {"plant": {"Kp_scale": kp[lo:hi], "s1_scale": s1[lo:hi]}, "sensors": {"noise_std_cm": sig[lo:hi]},
            "delay": {"samples": d[lo:hi]}, "disturbances": {(0, "q_cm3_s"): np.linspace(0, 80, n)[lo:hi]}}


@pytest.mark.parametrize("law", ["ntsmc", "ibc"])
def test_a_variant_does_not_depend_on_its_block_or_chunk(law):
    sc = load_scenario("experiment-external", ["duration_s=200"])
    whole = run_block(sc, sc.gains(law), _variant_cols(0, 23), 23, seed=3, trace=True)
    parts = batch.concat([run_block(sc, sc.gains(law), _variant_cols(a, b), b - a, seed=3, variant_ids=np.arange(a, b),
                                    chunk_values=777, trace=True) for a, b in ((0, 1), (1, 9), (9, 23))])
    for k, v in whole.columns.items():
        assert same(v, parts.columns[k]), k
    for k in whole.keys():
        assert same(whole[k], parts[k]), k
    other_seed = run_block(sc, sc.gains(law), _variant_cols(0, 23), 23, seed=4)
    assert not same(whole.columns["iae_cm_s"], other_seed.columns["iae_cm_s"])


def test_delay_noise_and_quantisation_are_what_the_law_sees():
    sc = load_scenario("paper-nominal", ["duration_s=120"])
    cfg = sc.gains("bc")
    spec = get_law("bc")
    P = spec.prepare(cfg, plant_model.coefficients(sc.model_params()), sc.ts_s)
    cols = {"sensors": {"noise_std_cm": np.array([0.0, 0.2, 0.0]), "quantum_cm": np.array([0.0, 0.0, 0.25])},
            "delay": {"samples": np.array([7, 0, 0])}}
    out = run_block(sc, cfg, cols, 3, seed=1, trace=True)
    n = sc.n_samples
    h1, h2, y1, y2, u = out.h1_true_cm, out.h2_true_cm, out.h1_cm, out.h2_cm, out.u_cmd_v
    # variant 0: exact levels, the law sees sample k-7 (sample 0 before that)
    idx = np.maximum(np.arange(n) - 7, 0)
    assert np.array_equal(y1[:, 0], h1[:, 0]) and np.array_equal(y2[:, 0], h2[:, 0])
    # variant 1: Gaussian noise of 0.2 cm on both sensors, independent samples
    e = np.concatenate([y1[:, 1] - h1[:, 1], y2[:, 1] - h2[:, 1]])
    assert abs(e.std() - 0.2) < 0.01 and abs(e.mean()) < 0.01
    assert abs(np.corrcoef(e[:n - 1], e[1:n])[0, 1]) < 0.15  # white: ±0.03 is one standard error
    # variant 2: a 0.25 cm quantum
    assert np.array_equal(y1[:, 2], np.round(h1[:, 2] / 0.25) * 0.25)
    # and u_k is the law's output on what it saw (variant 0: the readings of sample k-7), at every sample
    st = ()
    ref = SIM.ReferenceSample()
    sch = SIM.schedule(sc)
    for k in (0, 5, 50, 400, n - 1):
        ref.r, ref.r_dot, ref.r_ddot = sch.r[k], sch.r_dot[k], sch.r_ddot[k]
        smp = SIM.LevelsSample(sch.t[k], k, float(y1[idx[k], 0]), float(y2[idx[k], 0]))
        assert spec.step(smp, ref, st, P)[0] == u[k, 0]
    assert out.columns["iae_cm_s"][0] != out.columns["iae_cm_s"][2]


def test_overflow_interlock_is_the_safety_kernels():
    sc = load_scenario("step-10cm", ["duration_s=400", "plant.preset=table1"])  # 12 V fills past the brim
    cfg = sc.gains("constant")
    res = run_block(sc, cfg, {"gains": {"u_v": np.array([12.0, 5.0])}}, 2, trace=True)
    out = {**res.columns, "h1": res.h1_true_cm, "h2": res.h2_true_cm}
    assert out["interlock_trips"][0] >= 1 and out["interlock_s"][0] > 0
    assert out["interlock_trips"][1] == 0 and out["interlock_s"][1] == 0
    assert out["h2"][:, 0].max() < 30.0
    # the command and the voltage applied differ exactly where the interlock held the pump at 0
    cut = res.u_cmd_v[:, 0] != res.u_applied_v[:, 0]
    assert cut.any() and (res.u_applied_v[cut, 0] == 0.0).all() and (res.u_cmd_v[:, 0] == 12.0).all()
    assert cut.sum() * sc.ts_s == pytest.approx(out["interlock_s"][0])
    assert np.array_equal(res.u_cmd_v[:, 1], res.u_applied_v[:, 1])
    # the scalar Safety state machine on the same levels takes the same decisions
    s = Safety(SafetyRules())
    n = sc.n_samples
    for k in range(n):
        s.command(12.0, k * sc.ts_s)
        ua, _ = s.output(k * sc.ts_s, float(out["h1"][k, 0]), float(out["h2"][k, 0]))
        assert ua == res.u_applied_v[k, 0], k
        nxt = plant_model.step(float(out["h1"][k, 0]), float(out["h2"][k, 0]), ua, 0.0, 1.0,
                               plant_model.coefficients(sc.plant_params()), sc.ts_s, sc.substeps)
        assert nxt == (out["h1"][k + 1, 0], out["h2"][k + 1, 0]), k
    assert s.interlock_trips == out["interlock_trips"][0]
    assert out["sat_s"][0] == pytest.approx(400.0)  # the constant 12 V sits at the pump limit


# --- specs ----------------------------------------------------------------------------------


def write_spec(tmp_path, body: str, name="s.toml") -> Path:
    p = tmp_path / name
    p.write_text(body, encoding="utf-8")
    return p


BASE = '''scenario = "paper-external"
laws = ["bc", "ibc"]
variants = 4
seed = 11
set = ["duration_s=60"]
'''


@pytest.mark.parametrize("body, needle", [
    (BASE + "varaints = 3\n", "varaints"),
    (BASE + '[vary."plant.Kp_scal"]\ndist = "uniform"\nlow = 0.9\nhigh = 1.1\n', "Kp_scal"),
    (BASE + '[vary."plant.Kp_scale"]\ndist = "uniform"\nlow = -0.5\nhigh = 1.1\n', "vary.plant.Kp_scale = -0.1"),
    (BASE + '[vary."plant.Kp_scale"]\ndist = "gauss"\nmean = 1.0\n', "gauss"),
    (BASE + '[vary."plant.Kp_scale"]\ndist = "normal"\nmean = 1.0\nstd = 0.1\nsigma = 2\n', "sigma"),
    (BASE + '[vary."controllers.ibc.ki"]\ndist = "list"\nvalues = [0.001]\n', "'ki'"),
    (BASE + '[vary."controllers.bc.k1_per_s"]\ndist = "list"\nvalues = [0.01, -1.0]\n', "k1_per_s"),
    (BASE + '[vary."disturbances.3.q_cm3_s"]\ndist = "list"\nvalues = [1.0]\n', "no index 3"),
    (BASE + '[vary."duration_z"]\ndist = "list"\nvalues = [1.0]\n', "duration_z"),
    (BASE.replace('["bc", "ibc"]', '["bc", "ibcx"]'), "ibcx"),
    (BASE + 'rank_by = "iae"\n', "'iae'"),
])
def test_spec_errors_name_the_field(tmp_path, body, needle):
    p = write_spec(tmp_path, body)
    with pytest.raises(ConfigError) as e:
        app.plan(S.load_spec(p), p)
    assert needle in str(e.value), str(e.value)


def test_design_crosses_axes_with_common_random_draws(tmp_path):
    p = write_spec(tmp_path, BASE + '''
[vary."plant.Kp_scale"]
dist = "normal"
mean = 1.0
std = 0.1
low = 0.9
high = 1.1
[vary."ts_s"]
dist = "list"
values = [0.1, 0.2]
[vary."controllers.ibc.ki_per_s2"]
dist = "grid"
low = 0.0005
high = 0.002
n = 3
log = true
[vary."delay_samples"]
dist = "uniform"
low = 0
high = 3
''')
    sp = S.load_spec(p)
    d = S.design(sp)
    assert d.n == 4 * 2 * 3
    kp = d.values["plant.Kp_scale"].reshape(6, 4)
    assert (kp == kp[0]).all() and ((kp >= 0.9) & (kp <= 1.1)).all()
    assert sorted(set(d.values["ts_s"])) == [0.1, 0.2]
    assert np.allclose(sorted(set(d.values["controllers.ibc.ki_per_s2"])), [0.0005, 0.001, 0.002])
    assert set(d.values["delay_samples"]) <= {0.0, 1.0, 2.0, 3.0}
    assert same(S.design(sp).values["plant.Kp_scale"], d.values["plant.Kp_scale"])
    pl = app.plan(sp, p)
    assert sorted(g[0].ts_s for g in pl.groups) == [0.1, 0.2]
    assert sorted(g[0].n_samples for g in pl.groups) == [300, 600]


def test_gains_file_and_named_entries(tmp_path):
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "ibc.toml").write_text('law = "ibc"\nki_per_s2 = 0.002\nk1_per_s = 0.05\n')
    p = write_spec(tmp_path, BASE.replace('["bc", "ibc"]', '["ibc", {name = "ibc-tuned", law = "ibc", file = "g/ibc.toml", gains = {k1_per_s = 0.04}}]'))
    laws = S.law_configs(S.load_spec(p), load_scenario("paper-external"), p)
    assert [n for n, _ in laws] == ["ibc", "ibc-tuned"]
    assert laws[1][1].ki_per_s2 == 0.002 and laws[1][1].k1_per_s == 0.04
    (tmp_path / "g" / "bc.toml").write_text('law = "bc"\nk1_per_s = 0.05\n')
    p2 = write_spec(tmp_path, BASE.replace('["bc", "ibc"]', '[{name = "x", law = "ibc", file = "g/bc.toml"}]'), "s2.toml")
    with pytest.raises(ConfigError, match="law 'bc'"):
        S.law_configs(S.load_spec(p2), load_scenario("paper-external"), p2)


# --- end to end -----------------------------------------------------------------------------

SPEC = BASE + '''
[vary."plant.Kp_scale"]
dist = "uniform"
low = 0.85
high = 1.15
[vary."plant.s1_scale"]
dist = "log-uniform"
low = 0.85
high = 1.15
[vary."sensors.noise_std_cm"]
dist = "uniform"
low = 0.0
high = 0.1
'''


def _env(tmp_path):
    env = dict(os.environ)
    for v in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        env[v] = str(tmp_path / v)
    return env


def test_twotank_sweep_writes_tables_and_is_the_same_on_one_or_two_workers(tmp_path):
    spec = write_spec(tmp_path, SPEC)
    outs = {}
    for w in (1, 2):
        out = tmp_path / f"out{w}"
        cmd = [sys.executable, "-m", "agents.apps.cli", "sweep", str(spec), "--out", str(out), "--workers", str(w)]
        if w == 1:
            cmd.append("--no-figures")
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT, env=_env(tmp_path))
        assert p.returncode == 0, p.stderr
        assert "ranking by p95 of iae_cm_s" in p.stdout and "ETA" in p.stderr
        outs[w] = out
    t1, t2 = app.read_table(outs[1] / "runs.parquet"), app.read_table(outs[2] / "runs.parquet")
    assert len(t1["variant"]) == 8 and list(t1["law"][:2]) == ["bc", "ibc"]
    for k in t1:
        if t1[k].dtype == object:
            assert list(t1[k]) == list(t2[k])
        else:
            assert same(t1[k], t2[k]), k
    assert (outs[1] / "table.txt").read_text() == (outs[2] / "table.txt").read_text()
    csv = (outs[1] / "runs.csv").read_text().splitlines()
    assert len(csv) == 9 and csv[0].startswith("variant,point,draw,law,plant.Kp_scale")
    assert float(csv[1].split(",")[4]) == t1["plant.Kp_scale"][0]
    for f in ("ecdf.png", "box.png", "worst_trace.png"):
        assert (outs[2] / "figures" / f).stat().st_size > 5000
    assert ((t1["plant.Kp_scale"] >= 0.85) & (t1["plant.Kp_scale"] <= 1.15)).all()
    # a variant's row is the kernel's result for its sampled values
    sc = load_scenario("paper-external", ["duration_s=60"])
    i = 3  # variant 1, ibc
    one = run_block(sc, sc.gains("ibc"), {"plant": {"Kp_scale": t1["plant.Kp_scale"][i:i + 1],
                                                    "s1_scale": t1["plant.s1_scale"][i:i + 1]},
                                          "sensors": {"noise_std_cm": t1["sensors.noise_std_cm"][i:i + 1]}},
                    1, seed=11, variant_ids=np.array([1])).columns
    assert one["iae_cm_s"][0] == t1["iae_cm_s"][i]


def test_twotank_sweep_bad_spec_exits_2_naming_the_field(tmp_path):
    spec = write_spec(tmp_path, BASE + "block = 0\n")
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "sweep", str(spec), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=60, cwd=ROOT, env=_env(tmp_path))
    assert p.returncode == 2 and "block" in p.stderr and "Traceback" not in p.stderr


def test_twotank_sweep_on_a_dask_cluster_gives_the_local_table(tmp_path):
    """A distributed LocalCluster of 2 worker processes on 127.0.0.1 (no dashboard) runs the
    blocks of `twotank sweep --scheduler`; the rows and the table are those of a local run."""
    import distributed  # the test extra has it: missing is a failure, not a skip

    spec = write_spec(tmp_path, SPEC)
    local = tmp_path / "local"
    app.run_sweep(spec, local, figs=False, progress=False, log=lambda s: None)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        remote = tmp_path / "dask"
        p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "sweep", str(spec), "--out", str(remote),
                            "--no-figures", "--scheduler", addr], capture_output=True, text=True, timeout=120,
                           cwd=ROOT, env=_env(tmp_path))
        assert p.returncode == 0, p.stderr
        with distributed.Client(addr) as c:
            assert len(c.scheduler_info()["workers"]) == 2
    assert f"Dask at {addr}" in p.stdout
    assert (local / "table.txt").read_text() == (remote / "table.txt").read_text()
    t1, t2 = app.read_table(local / "runs.parquet"), app.read_table(remote / "runs.parquet")
    for k in t1:
        assert (list(t1[k]) == list(t2[k])) if t1[k].dtype == object else same(t1[k], t2[k]), k
