"""The laws beyond the paper (bc-std, stsmc, lqi) and the h2 observer for one-sensor operation,
against the plant model: derivations (Lyapunov decrease, Riccati solution, gain schedule, gain
conditions), closed-loop behaviour, batches equal to floats, and a real distributed run.

Each closed loop is the plant kernel's ``step`` and a law at Ts = 0.1 s, written out here."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace as NS

import msgspec
import numpy as np
import pytest

from agents.kernels.laws import LAWS, LawConfig, get, spec_of
from agents.kernels.laws import bcstd, lqi, observer, stsmc
from agents.kernels.laws.backstepping import BCGains, IBCGains
from agents.kernels.laws.bcstd import BCStdGains
from agents.kernels.laws.lqi import LQIGains
from agents.kernels.laws.ntsmc import NTSMCSmoothGains
from agents.kernels.laws.stsmc import STSMCGains
from agents.kernels.plant import model as pm
from agents.core.config import ConfigError, decode

TS = 0.1
PAPER_FIT = pm.preset("paper-fit")
K = pm.coefficients(PAPER_FIT)
MISMATCHED = msgspec.structs.replace(PAPER_FIT, Kp_scale=0.9, s1_scale=1.1)  # the experiments' rig
ROOT = Path(__file__).resolve().parent.parent
NEW = ("bc-std", "stsmc", "lqi")
OBS = lambda g: msgspec.structs.replace(g, h2_from="observer")  # noqa: E731


def loop(gains, *, plant=PAPER_FIT, model=PAPER_FIT, h0=(4.0, 4.0), ref=None, duration_s=600.0,
         q=None, state=None):
    """Plant + law (spec_of(gains)); returns t, h1, h2, r, u arrays and the internals per name."""
    spec = spec_of(gains)
    kp = pm.coefficients(plant)
    P = spec.prepare(gains, pm.coefficients(model), TS)
    ref = ref or (lambda t: NS(r=10.0, r_dot=0.0, r_ddot=0.0))
    h1, h2 = h0
    state = state(P) if state else spec.init(P, NS(h1=h1, h2=h2))
    n = int(round(duration_s / TS))
    out, ints = np.empty((n, 5)), []
    for k in range(n):
        t = k * TS
        rf = ref(t)
        u, state, inn = spec.step(NS(t=t, seq=k, h1=h1, h2=h2), rf, state, P)
        out[k] = (t, h1, h2, rf.r, u)
        ints.append(inn)
        h1, h2 = pm.step(h1, h2, u, q(t) if q else 0.0, 1.0, kp, TS, 2)
    return (*out.T, {name: np.array([d[name] for d in ints]) for name in ints[0]})


def rest(h1_cm, plant=PAPER_FIT):
    return h1_cm, pm.steady_state(h1_cm, pm.coefficients(plant))[0]


def ramp(points):
    def ref(t):
        for (t0, r0), (t1, r1) in zip(points, points[1:]):
            if t0 <= t < t1:
                s = (r1 - r0) / (t1 - t0)
                return NS(r=r0 + s * (t - t0), r_dot=s, r_ddot=0.0)
        return NS(r=points[-1][1] if t >= points[-1][0] else points[0][1], r_dot=0.0, r_ddot=0.0)
    return ref


def switches(u):
    lo, hi = u[:-1], u[1:]
    return int(np.sum(((lo <= 0.01) & (hi >= 11.99)) | ((lo >= 11.99) & (hi <= 0.01))))


# --- registry, config ----------------------------------------------------------------------------


def test_new_laws_are_registered_decode_from_toml_and_reject_bad_gains():
    for name in NEW:
        spec = get(name)
        g = spec.gains()
        assert spec_of(g) is spec and msgspec.convert(msgspec.to_builtins(g), LawConfig) == g
    g = decode({"law": "stsmc", "k2": 1e-4}, LawConfig, "s.toml")
    assert g == STSMCGains(k2=1e-4)
    with pytest.raises(ConfigError, match="s.toml.*unknown field `k3`"):
        decode({"law": "stsmc", "k3": 1.0}, LawConfig, "s.toml")
    for make, match in [(lambda: BCStdGains(lambda_per_s2=0.0), "bc-std gains: lambda_per_s2 must be > 0, got 0.0"),
                        (lambda: STSMCGains(k1=math.nan), "stsmc gains: k1 must be a finite number, got nan"),
                        (lambda: LQIGains(r_u_per_v2=-1.0), "lqi gains: r_u_per_v2 must be > 0, got -1.0"),
                        (lambda: BCGains(h2_from="obsrver"), "bc gains: h2_from must be one of 'sensor', 'observer', got 'obsrver'"),
                        (lambda: IBCGains(obs_r_cm2=0.0), "ibc gains: obs_r_cm2 must be > 0, got 0.0")]:
        with pytest.raises(ValueError, match=match):
            make()
    # the observer is chosen when the law is prepared: a law prepared for the sensor refuses it
    with pytest.raises(ValueError, match="h2_from='observer' needs the law prepared for it"):
        get("bc").prepare(OBS(BCGains()), K, TS)
    with pytest.raises(ValueError, match="h2_from='sensor' needs the law prepared for it"):
        spec_of(OBS(BCGains())).prepare(BCGains(), K, TS)
    assert "h2_hat" in spec_of(OBS(LQIGains())).internals and spec_of(OBS(LQIGains())).name == "lqi"


# --- each law against the plant ----------------------------------------------------------------

#: (gains, duration from rest at 4 cm to 10 cm, tolerance on |h1 - 10| at the end (cm))
CASES = [(BCStdGains(), 500.0, 0.01), (STSMCGains(), 500.0, 0.01), (LQIGains(), 600.0, 0.02),
         (OBS(BCStdGains()), 500.0, 0.01), (OBS(IBCGains()), 600.0, 0.02), (OBS(LQIGains()), 600.0, 0.02),
         (OBS(NTSMCSmoothGains()), 600.0, 0.02)]


@pytest.mark.parametrize("gains, duration_s, tol_cm", CASES, ids=[f"{type(c[0]).__name__}-{c[0].h2_from}" for c in CASES])
def test_each_law_tracks_a_constant_reference_within_the_pump(gains, duration_s, tol_cm):
    t, h1, h2, r, u, _ = loop(gains, h0=rest(10.0), duration_s=200.0)
    assert np.all((u >= 0.0) & (u <= 12.0)) and np.max(np.abs(h1 - 10.0)) < 0.02
    t, h1, h2, r, u, _ = loop(gains, h0=rest(4.0), duration_s=duration_s)
    assert np.all(np.isfinite(u)) and np.all((u >= 0.0) & (u <= 12.0))
    assert abs(h1[-1] - 10.0) < tol_cm  # exact model: no steady error
    assert np.max(h1) < 10.5


@pytest.mark.parametrize("law", NEW)
def test_empty_tanks_give_no_nan_and_the_pump_restarts(law):
    for gains in (get(law).gains(), OBS(get(law).gains())):
        spec = spec_of(gains)
        P = spec.prepare(gains, K, TS)
        for h1, h2, r in [(0.0, 0.0, 10.0), (8.0, 0.0, 8.0), (0.0, 20.0, 5.0)]:
            u, _, inn = spec.step(NS(t=0.0, seq=0, h1=h1, h2=h2), NS(r=r, r_dot=0.0, r_ddot=0.0),
                                  spec.init(P, NS(h1=h1, h2=h2)), P)
            assert math.isfinite(u) and 0.0 <= u <= 12.0 and all(math.isfinite(v) for v in inn.values())
        t, h1, h2, r, u, _ = loop(gains, h0=(0.0, 0.0), duration_s=400.0)
        assert np.all(np.isfinite(u)) and h1[-1] > 5.0


BATCH = [BCStdGains(), STSMCGains(), LQIGains(), LQIGains(ramp_feedforward=True),
         OBS(BCGains()), OBS(IBCGains()), OBS(STSMCGains()), OBS(LQIGains())]


@pytest.mark.parametrize("gains", BATCH, ids=[f"{g.law_name()}-{g.h2_from}-{i}" for i, g in enumerate(BATCH)])
def test_arrays_give_elementwise_the_scalar_result(gains):
    """6 variants as numpy arrays equal the 6 float runs bit for bit (+ - * / √ only), in u,
    state and internals, with the true plant mismatched."""
    spec = spec_of(gains)
    P = spec.prepare(gains, K, TS)
    kp = pm.coefficients(MISMATCHED)
    H1, H2 = np.array([0.0, 4.0, 10.0, 16.0, 8.0, 29.0]), np.array([0.0, 4.0, 3.9, 30.0, 0.0, 11.0])
    r0 = np.array([10.0, 10.0, 16.0, 8.0, 8.0, 4.0])
    hs = [(float(a), float(b)) for a, b in zip(H1, H2)]
    S = spec.init(P, NS(h1=H1, h2=H2))
    ss = [spec.init(P, NS(h1=a, h2=b)) for a, b in hs]
    for k in range(300):
        rr = r0 + 0.01 * k * TS
        U, S, I = spec.step(NS(t=k * TS, seq=k, h1=H1, h2=H2), NS(r=rr, r_dot=np.full(6, 0.01), r_ddot=np.zeros(6)), S, P)
        assert U.shape == (6,)
        for i in range(6):
            u, ss[i], inn = spec.step(NS(t=k * TS, seq=k, h1=hs[i][0], h2=hs[i][1]),
                                      NS(r=float(rr[i]), r_dot=0.01, r_ddot=0.0), ss[i], P)
            assert U[i] == u and all(I[n][i] == inn[n] for n in spec.internals), (k, i)
            assert all(np.broadcast_to(a, (6,))[i] == b for a, b in zip(S, ss[i])), (k, i)
            hs[i] = pm.step(hs[i][0], hs[i][1], u, 0.0, 1.0, kp, TS, 2)
        H1, H2 = pm.step(H1, H2, U, 0.0, 1.0, kp, TS, 2)


# --- bc-std ------------------------------------------------------------------------------------


def test_bc_std_lyapunov_function_decreases_as_derived():
    """Along the continuous model under the unsaturated law, V = ½λz1² + ½z2² has
    V̇ = -λk1·z1² - k2·z2² exactly (random states and reference derivatives)."""
    g = BCStdGains()
    P = bcstd.prepare(g, K, TS)._replace(u_min=-1e9, u_max=1e9)
    rng = np.random.default_rng(1)
    for _ in range(200):
        h1, h2, r = rng.uniform(2.0, 25.0, 3)
        rd, rdd = rng.uniform(-0.1, 0.1), rng.uniform(-1e-3, 1e-3)
        u, _, inn = bcstd.step(NS(h1=h1, h2=h2), NS(r=r, r_dot=rd, r_ddot=rdd), (), P)
        z1, z2 = inn["e1"], inn["z2"]
        V = lambda x: 0.5 * g.lambda_per_s2 * x[0] ** 2 + 0.5 * x[1] ** 2  # noqa: E731
        d1, d2 = pm.derivatives(0.0, (h1, h2), (u, 0.0, 1.0), K)
        # z along the flow: d/dt of (z1, z2) from the exact derivatives (central difference in time)
        def z_at(dt):
            H1, H2 = h1 + dt * d1, h2 + dt * d2
            R = NS(r=r + dt * rd + 0.5 * dt * dt * rdd, r_dot=rd + dt * rdd, r_ddot=rdd)
            i = bcstd.step(NS(h1=H1, h2=H2), R, (), P)[2]
            return i["e1"], i["z2"]
        eps = 1e-4
        vdot = (V(z_at(eps)) - V(z_at(-eps))) / (2 * eps)
        expect = -g.lambda_per_s2 * g.k1_per_s * z1 ** 2 - g.k2_per_s * z2 ** 2
        assert vdot == pytest.approx(expect, rel=1e-4, abs=1e-12)


def test_bc_std_tracks_a_ramp_the_pump_can_follow_where_bc_lags():
    ref = ramp([(0.0, 10.0), (100.0, 10.0), (400.0, 13.0), (2000.0, 13.0)])  # 0.01 cm/s
    lag = {}
    for gains in (BCGains(), BCStdGains()):
        t, h1, h2, r, u, _ = loop(gains, h0=rest(10.0), ref=ref, duration_s=400.0)
        assert np.all((u > 0.0) & (u < 12.0))  # unsaturated: the law's own behaviour
        lag[gains.law_name()] = float(np.mean(np.abs((h1 - r)[(t >= 350.0) & (t < 400.0)])))
    alpha = K.c2 / (2 * math.sqrt(13.0))
    assert lag["bc"] == pytest.approx(0.01 * (1 + alpha / 0.11) / (alpha + 0.032), rel=0.1)  # ≈ 0.28 cm
    assert lag["bc-std"] < 0.01 * lag["bc"]


# --- stsmc -------------------------------------------------------------------------------------


def test_stsmc_gain_conditions():
    g = STSMCGains()
    c_max = stsmc.max_perturbation_rate(g.k1, g.k2)
    assert c_max == pytest.approx(2.8e-5, rel=0.03)
    assert c_max < g.k2  # k2 > C
    assert g.k1 ** 2 == pytest.approx(4 * c_max * (g.k2 + c_max) / (g.k2 - c_max), rel=1e-9)


def test_stsmc_removes_the_mismatch_error_without_chattering():
    h0 = rest(10.0, MISMATCHED)
    errs = {}
    for gains in (STSMCGains(), STSMCGains(lambda0_per_s2=0.0), BCGains()):
        t, h1, h2, r, u, _ = loop(gains, plant=MISMATCHED, h0=h0, duration_s=600.0)
        hold = u[t >= 300.0]
        assert switches(hold) == 0 and np.all((hold > 0.5) & (hold < 11.5))
        errs[(gains.law_name(), getattr(gains, "lambda0_per_s2", None))] = float(np.mean(np.abs(h1[t >= 580.0] - 10.0)))
        if gains.law_name() == "stsmc":
            # the sampled super-twisting's residual dither: a period-2 cycle of ≈ 0.06 V (the
            # printed NTSMC: 0 ↔ 12 V, > 3000 V of total variation in 150 s)
            assert np.ptp(hold) < 0.1 and np.sum(np.abs(np.diff(hold))) < 300.0
    assert errs[("stsmc", 0.0025)] < 0.005           # the integral in σ takes the model's ḣ1 bias
    assert errs[("stsmc", 0.0)] > 0.1                # without it: the bias δ/λ1 stays
    assert errs[("bc", None)] > 0.3


# --- lqi ---------------------------------------------------------------------------------------


def test_care_solves_the_riccati_equation_and_matches_scipy():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    g = LQIGains()
    A, B = lqi.linearised(K, 10.0, 10.0)
    Q, R = np.diag([g.q_h1_per_cm2, g.q_h2_per_cm2, g.q_int_per_cm2_s2]), np.array([[g.r_u_per_v2]])
    P = lqi.care(A, B, Q, R)
    assert np.allclose(A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T) @ P + Q, 0.0, atol=1e-9)
    assert np.allclose(P, scipy_linalg.solve_continuous_are(A, B, Q, R), rtol=1e-8)
    with pytest.raises(ValueError, match="not stabilisable"):
        lqi.care(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.ones((1, 1)))


def test_lqi_schedule_is_the_lq_gain_at_every_level_and_stable():
    g = LQIGains()
    kd = lqi.design(g, K)
    for r in (1.0, 4.0, 8.0, 16.0, 28.0):
        k = lqi.design(g, K, r)  # the CARE solved at r with weights Q·r_d/r
        assert np.allclose(k, kd * math.sqrt(g.r_design_cm / r), rtol=1e-8)
        A, B = lqi.linearised(K, r, g.r_design_cm)
        assert np.max(np.linalg.eigvals(A - B @ k[None, :]).real) < 0.0
    # and the linearised sampled law is this K: a small offset at 16 cm gives u - us = -K(16)·δ
    P = lqi.prepare(g, K, TS)
    h2s = pm.steady_state(16.0, K)[0]
    u, _, _ = lqi.step(NS(h1=16.1, h2=h2s + 0.2), NS(r=16.0, r_dot=0.0, r_ddot=0.0), (3.0,), P)
    k16 = lqi.design(g, K, 16.0)
    assert u == pytest.approx(pm.steady_state(16.0, K)[1] - k16 @ [0.1, 0.2, 3.0], rel=1e-9)


def test_lqi_removes_the_mismatch_error_and_the_ramp_feedforward_the_lag():
    t, h1, h2, r, u, _ = loop(LQIGains(), plant=MISMATCHED, h0=rest(10.0, MISMATCHED), duration_s=600.0)
    assert np.mean(np.abs(h1[t >= 580.0] - 10.0)) < 0.01
    ref = ramp([(0.0, 10.0), (100.0, 10.0), (400.0, 13.0), (2000.0, 13.0)])
    lag = {}
    for ff in (False, True):
        t, h1, h2, r, u, _ = loop(LQIGains(ramp_feedforward=ff), h0=rest(10.0), ref=ref, duration_s=400.0)
        lag[ff] = float(np.mean(np.abs((h1 - r)[(t >= 100.0) & (t < 250.0)])))
    # the rest-point law lags the ramp until its integrator has taken the offset ṙ causes
    assert lag[False] > 0.05 and lag[True] < 0.3 * lag[False]


# --- the observer ------------------------------------------------------------------------------


@pytest.mark.parametrize("dh2_cm", [3.0, -1.5])
def test_observer_estimate_converges_from_a_wrong_initial_h2(dh2_cm):
    """Held at 10 cm by bc with h2 from the observer, the observer started dh2_cm off the true
    h2: the estimate converges (|ĥ2 - h2| < 0.01 cm within 30 s, measured 2e-4 cm) and h1 stays near r."""
    gains = OBS(BCGains())
    h0 = rest(10.0)

    def wrong(P):
        s = spec_of(gains).init(P, NS(h1=h0[0], h2=h0[1]))
        return (s[0], s[1] + dh2_cm) + s[2:]

    t, h1, h2, r, u, inn = loop(gains, h0=h0, duration_s=300.0, state=wrong)
    err = np.abs(inn["h2_hat"] - h2)
    assert err[0] == pytest.approx(abs(dh2_cm), rel=0.05)
    assert np.max(err[t >= 30.0]) < 0.01
    assert np.all(np.diff(err[t >= 30.0]) <= 1e-12)  # and keeps shrinking
    assert np.max(np.abs(h1[t >= 250.0] - 10.0)) < 0.02


def test_observer_with_an_inflow_into_tank_2_costs_a_larger_peak():
    """An inflow the model does not know (50 cm³/s for 5 s at 100 s): the observer lags it, and
    the peak deviation of h1 under IBC is larger than with the measured h2, but recovers."""
    peak = {}
    for gains in (IBCGains(), OBS(IBCGains())):
        t, h1, h2, r, u, inn = loop(gains, h0=rest(10.0), duration_s=400.0,
                                    q=lambda t: 50.0 if 100.0 <= t < 105.0 else 0.0)
        peak[gains.h2_from] = float(np.max(np.abs(h1 - 10.0)))
        assert np.max(np.abs(h1[t >= 380.0] - 10.0)) < 0.05
    assert peak["observer"] > peak["sensor"]


# --- bumpless start ----------------------------------------------------------------------------


@pytest.mark.parametrize("gains", [STSMCGains(), LQIGains(), LQIGains(ramp_feedforward=True), OBS(IBCGains()), OBS(STSMCGains())],
                         ids=["stsmc", "lqi", "lqi-ff", "ibc-observer", "stsmc-observer"])
def test_bumpless_state_gives_the_target_as_first_output(gains):
    spec = spec_of(gains)
    P = spec.prepare(gains, K, TS)
    rng = np.random.default_rng(5)
    for _ in range(200):
        smp = NS(t=0.0, seq=0, h1=float(rng.uniform(0.5, 28.0)), h2=float(rng.uniform(0.5, 28.0)))
        ref = NS(r=float(rng.uniform(1.0, 20.0)), r_dot=float(rng.uniform(-0.1, 0.1)), r_ddot=0.0)
        u_t = float(rng.uniform(0.01, 11.99))
        u, _, _ = spec.step(smp, ref, spec.bumpless(P, smp, ref, u_t), P)
        assert abs(u - u_t) <= 1e-9
    smp, ref = NS(t=0.0, seq=0, h1=9.0, h2=4.0), NS(r=10.0, r_dot=0.0, r_ddot=0.0)
    assert spec.step(smp, ref, spec.bumpless(P, smp, ref, 50.0), P)[2]["u_raw"] == pytest.approx(12.0, abs=1e-9)


def test_stateless_new_law_needs_no_bumpless():
    assert LAWS["bc-std"].bumpless is None and spec_of(OBS(BCStdGains())).bumpless is None


# --- through the real agents -------------------------------------------------------------------


def test_distributed_lockstep_run_of_the_new_laws_equals_simulate(tmp_path):
    """`twotank run` of the three-rig comparison deploy with the rigs' laws set to bc-std, stsmc
    and lqi with h2 from the observer: each rig's trace equals the in-process simulation, bit for bit."""
    from agents.loop.scenario import load_scenario
    from agents.loop.simulate import load_trace, simulate

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-comparison.toml", "--out", str(tmp_path),
                        "--set", "duration_s=30", "--no-progress",
                        "--set", 'rigs.0.agents.controller.law="bc-std"',
                        "--set", 'rigs.1.agents.controller.law="stsmc"',
                        "--set", 'rigs.2.agents.controller.law="lqi"',
                        "--set", 'rigs.2.agents.controller.gains.h2_from="observer"'],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    scen = load_scenario("paper-nominal", ["duration_s=30"])
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert [r["controller"] for r in runs] == ["bc-std", "stsmc", "lqi"]
    for run in runs:
        g = scen.gains(run["controller"])
        if run["controller"] == "lqi":
            g = OBS(g)
        ref = simulate(scen, g)
        tr = load_trace(tmp_path / f"{run['rig']}.npz")
        for name in ref.keys():
            if name not in ("h1_true_cm", "h2_true_cm"):  # the bus carries the readings only
                assert np.array_equal(tr[name], ref[name]), (run["rig"], name)
    assert "internal.h2_hat" in load_trace(tmp_path / "ibc.npz")


# --- sweeps (the batch loop) and the CLI -------------------------------------------------------


@pytest.mark.parametrize("gains, field, values", [
    (STSMCGains(), "k2", [2e-5, 5e-5, 1e-4]),
    (LQIGains(), "q_h1_per_cm2", [1.0, 4.0, 16.0]),
    (BCStdGains(), "lambda_per_s2", [5e-4, 1e-3, 2e-3]),
    (OBS(IBCGains()), "obs_q2_cm2_s", [1e-4, 2e-3, 1e-2]),
], ids=["stsmc", "lqi", "bc-std", "ibc-observer"])
def test_batch_over_a_gain_equals_the_single_runs(gains, field, values):
    """The sweeps' path: the batch engine with one gain varying (the law re-prepared per variant and
    stacked) gives each variant's single run, bit for bit."""
    from agents.loop import batch
    from agents.loop import simulate as S
    from agents.loop.scenario import load_scenario

    scen = load_scenario("experiment-external", ["duration_s=200"])
    res = batch.run(scen, gains, gains={field: values}, trace=True, metrics=False)
    for i, v in enumerate(values):
        one = S.simulate(scen, msgspec.structs.replace(gains, **{field: v}), metrics=False)
        assert np.array_equal(res.h1_cm[:, i], one.h1_cm) and np.array_equal(res.u_cmd_v[:, i], one.u_cmd_v), (field, v)


def test_simulate_help_lists_the_new_laws_and_their_gains():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "simulate", "--help"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    for line in ("  bc-std: ", "  stsmc: ", "  lqi: "):
        assert line in p.stdout
    assert "lambda_per_s2=0.001" in p.stdout and "ramp_feedforward=False" in p.stdout and "h2_from='sensor'" in p.stdout
