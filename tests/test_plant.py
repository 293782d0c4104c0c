"""The plant kernel (agents.kernels.plant.model): equilibrium, mass balance, accuracy against solve_ivp,
physical limits, disturbances, presets, scalar/array agreement."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from agents.kernels.plant.model import (PRESETS, PlantParams, coefficients, derivatives, overflowing, preset,
                                steady_state, step, time_constants)

FIT = coefficients(preset("paper-fit"))
T1 = coefficients(preset("table1"))


def simulate(k, h1, h2, u, q=None, o=None, ts=0.1, substeps=1):
    """Levels at every sample (n + 1 rows) under per-sample inputs u (V), q (cm³/s), o (scale)."""
    n = len(u)
    q = np.zeros(n) if q is None else q
    o = np.ones(n) if o is None else o
    out = np.empty((n + 1, 2))
    out[0] = h1, h2
    for i in range(n):
        h1, h2 = step(h1, h2, float(u[i]), float(q[i]), float(o[i]), k, ts, substeps)
        out[i + 1] = h1, h2
    return out


def reference_solution(k, h0, u, q, o, ts, hold):
    """solve_ivp (DOP853, rtol = atol = 1e-12) of the same model under the same piecewise-constant
    inputs (constant over ``hold`` s, a multiple of ts), at every sample."""
    per = int(round(hold / ts))
    x = np.array(h0, float)
    rows = [x]
    for j in range(len(u) // per):
        i = j * per

        def f(t, y, ui=float(u[i]), qi=float(q[i]), oi=float(o[i])):
            return list(derivatives(t, (y[0], y[1]), (ui, qi, oi), k))

        te = (i + np.arange(1, per + 1)) * ts
        sol = solve_ivp(f, (i * ts, (i + per) * ts), x, method="DOP853", rtol=1e-12, atol=1e-12, t_eval=te)
        assert sol.success
        rows.extend(sol.y.T)
        x = sol.y[:, -1]
    return np.array(rows)


# -- equilibrium ------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", list(PRESETS))
@pytest.mark.parametrize("h1", [4.0, 8.0, 10.0, 16.0])
def test_steady_state_holds_still(name, h1):
    k = coefficients(preset(name))
    h2, u = steady_state(h1, k)
    d1, d2 = derivatives(0.0, (h1, h2), (u, 0.0, 1.0), k)
    assert abs(d1) < 1e-15 and abs(d2) < 1e-15
    a, b = step(h1, h2, u, 0.0, 1.0, k, 0.1, 1)
    assert a == pytest.approx(h1, abs=1e-12) and b == pytest.approx(h2, abs=1e-12)


def test_long_run_at_steady_voltage_converges_to_the_steady_state():
    h2_ss, u_ss = steady_state(10.0, FIT)
    n = 20000  # 2000 s, ~15 tank-1 time constants (τ1 ≈ 129 s)
    out = simulate(FIT, 4.0, 4.0, np.full(n, u_ss))
    assert out[-1, 0] == pytest.approx(10.0, abs=1e-4)
    assert out[-1, 1] == pytest.approx(h2_ss, abs=1e-4)
    assert np.all(np.diff(out[:, 0]) >= -1e-12)  # h1 rises monotonically from below


# -- mass balance -----------------------------------------------------------------------------------

def test_mass_balance_per_tank_against_the_closed_form():
    """S2·Δh2 = ∫(Kp·u + q_d − s2√(2g·h2)) dt and S1·Δh1 = ∫(s2√(2g·h2) − s1·o·√(2g·h1)) dt,
    with the areas computed from the PlantParams here (not from Coeffs)."""
    p = preset("paper-fit")
    k = coefficients(p)
    S1, S2 = math.pi * p.D1_cm**2 / 4, math.pi * p.D2_cm**2 / 4
    s1 = math.pi * p.d1_cm**2 / 4 * p.orifice_area_scale * p.s1_scale
    s2 = math.pi * p.d2_cm**2 / 4 * p.orifice_area_scale * p.s2_scale
    r2g = math.sqrt(2 * p.g_cm_s2)
    dt = 0.01  # fine steps for the quadrature; the inputs change every second (100 steps)
    n = 60000  # 600 s
    rng = np.random.default_rng(3)
    u = rng.uniform(3.0, 11.0, n // 100).repeat(100)
    t = np.arange(n) * dt
    q = np.where((t >= 200) & (t < 230), 20.0, 0.0)
    o = np.where((t >= 400) & (t < 450), 0.0, 1.0)
    out = simulate(k, 4.0, 4.0, u, q, o, ts=dt)
    h1, h2 = out[:, 0], out[:, 1]
    assert h1.min() > 1.0 and h2.min() > 1.0 and max(h1.max(), h2.max()) < 30.0  # no clamping here
    # trapezoid rule per step on the outflows (inputs are constant over each step)
    q12 = s2 * r2g * np.sqrt(h2)
    q1o = s1 * r2g * np.sqrt(h1)
    trap = lambda y: 0.5 * dt * (y[:-1] + y[1:])  # noqa: E731
    in2 = np.cumsum(p.Kp_cm3_s_V * u * dt + q * dt - trap(q12))
    in1 = np.cumsum(trap(q12) - o * trap(q1o))
    assert S2 * (h2[-1] - h2[0]) == pytest.approx(in2[-1], rel=1e-6, abs=1e-3)
    assert S1 * (h1[-1] - h1[0]) == pytest.approx(in1[-1], rel=1e-6, abs=1e-3)
    # and all along the run, not only at its end (cm³)
    assert np.max(np.abs(S2 * (h2[1:] - h2[0]) - in2)) < 1e-3
    assert np.max(np.abs(S1 * (h1[1:] - h1[0]) - in1)) < 1e-3


# -- integration accuracy ---------------------------------------------------------------------------

@pytest.mark.parametrize("substeps", [1, 2, 4])
def test_step_matches_solve_ivp_to_1e_6_cm(substeps):
    """1000 s at Ts = 0.1 s, u random in 0..12 V changing every 0.5 s, an inflow and an outlet
    closure: RK4 within 1e-6 cm of solve_ivp(rtol = atol = 1e-12) at every sample."""
    ts, n = 0.1, 10000
    rng = np.random.default_rng(1)
    u = rng.uniform(0.0, 12.0, n // 5).repeat(5)
    t = np.arange(n) * ts
    q = np.where((t >= 460) & (t < 480), 7.687, 0.0)
    o = np.where((t >= 600) & (t < 700), 0.0, 1.0)
    ref = reference_solution(FIT, (4.0, 4.0), u, q, o, ts, 0.5)
    assert ref.max() < 30.0 and ref.min() > 0.5  # the comparison stays inside the physical range
    got = simulate(FIT, 4.0, 4.0, u, q, o, ts, substeps)
    assert np.max(np.abs(got - ref)) <= 1e-6


@pytest.mark.parametrize("substeps", [
    1, 4, 16])
def test_step_accuracy_when_a_tank_runs_dry(substeps):
    """u = 0 from 16 cm / 6.3 cm (the paper's 16 → 8 cm descent): tank 2 empties at ~64 s."""
    ts, n = 0.1, 3000
    u = np.zeros(n)
    ref = reference_solution(FIT, (16.0, 6.3), u, u, np.ones(n), ts, n * ts)
    got = simulate(FIT, 16.0, 6.3, u, ts=ts, substeps=substeps)
    assert got[-1, 1] == 0.0 and np.abs(ref[-1, 1]) < 1e-9  # both say: tank 2 is empty
    assert np.max(np.abs(got - np.maximum(ref, 0.0))) <= 1e-6


# -- physical limits --------------------------------------------------------------------------------

def test_levels_never_negative_and_empty_tanks_stay_empty():
    out = simulate(FIT, 0.0, 0.0, np.zeros(1000))
    assert np.all(out == 0.0)
    out = simulate(FIT, 3.0, 0.5, np.zeros(50000))  # both tanks drain dry, then stay at 0
    assert not np.isnan(out).any()
    assert out.min() >= 0.0
    assert out[-1, 0] == 0.0 and out[-1, 1] == 0.0
    # a negative level (a bad initial value) is not propagated
    h1, h2 = step(-1.0, -2.0, 0.0, 0.0, 1.0, FIT, 0.1, 1)
    assert h1 == 0.0 and h2 == 0.0
    # a pump restart from empty fills tank 2 first, then tank 1
    out = simulate(FIT, 0.0, 0.0, np.full(100, 12.0))
    assert out[1, 1] > 0.0 and out[-1, 0] > 0.0


def test_overflow_clamps_at_the_brim_and_is_reported():
    # table1 at 12 V would rest at h1 ≈ 340 cm: both tanks fill to the brim and spill
    out = simulate(T1, 4.0, 4.0, np.full(30000, 12.0))
    assert out.max() == 30.0
    assert out[-1, 1] == 30.0
    assert overflowing(float(out[-1, 0]), float(out[-1, 1]), T1)
    assert not overflowing(10.0, 20.0, T1)
    assert list(overflowing(np.array([10.0, 30.0]), np.array([29.9, 5.0]), T1)) == [False, True]


# -- disturbances -----------------------------------------------------------------------------------

def test_inflow_raises_h2_first_then_h1():
    h2_ss, u_ss = steady_state(16.0, FIT)
    n = 3000
    t = np.arange(n) * 0.1
    u = np.full(n, u_ss)
    q = np.where((t >= 100) & (t < 120), 7.687, 0.0)
    base = simulate(FIT, 16.0, h2_ss, u)
    dist = simulate(FIT, 16.0, h2_ss, u, q)
    d = dist - base
    i = 1001  # one sample after the inflow starts
    assert np.all(d[:1001] == 0.0)
    assert d[i, 1] > 0.0 and d[i, 1] > 100 * abs(d[i, 0])  # tank 2 rises first
    assert d[1200, 0] > 0.0 and d[1200, 1] > 0.0  # then tank 1 follows
    assert d[1200, 1] == pytest.approx(20 * 7.687 * FIT.inv_S2, rel=0.2)  # ≈ the volume poured / S2


def test_closed_outlet_raises_h1_and_leaves_h2_alone():
    h2_ss, u_ss = steady_state(16.0, FIT)
    n = 2000
    t = np.arange(n) * 0.1
    u = np.full(n, u_ss)
    o = np.where((t >= 50) & (t < 90), 0.0, 1.0)
    base = simulate(FIT, 16.0, h2_ss, u)
    dist = simulate(FIT, 16.0, h2_ss, u, o=o)
    d = dist - base
    assert np.all(d[:, 1] == 0.0)  # tank 2 does not see tank 1's outlet
    # closed: tank 1 only fills, at the inter-tank flow a·√h2 (cm/s), for 40 s (it stays below 30 cm)
    assert dist[900, 0] < 30.0
    assert d[900, 0] == pytest.approx(40.0 * (FIT.a * math.sqrt(h2_ss)), rel=1e-9)
    assert np.all(d[501:, 0] > 0.0)  # and tank 1 stays above the undisturbed run afterwards


# -- presets ----------------------------------------------------------------------------------------

def test_paper_fit_reproduces_the_papers_steady_voltages():
    volts = [steady_state(h, FIT)[1] for h in (10.0, 16.0, 8.0)]
    assert volts == pytest.approx([7.1, 9.0, 6.4], abs=0.05)
    assert steady_state(10.0, FIT)[1] / math.sqrt(10.0) == pytest.approx(2.25, abs=0.01)
    # 12 V holds tank 1 at ≈ 28 cm
    h = 28.0
    assert steady_state(h, FIT)[1] == pytest.approx(12.0, abs=0.25)


def test_table1_as_printed():
    assert steady_state(10.0, T1)[1] == pytest.approx(2.07, abs=0.01)
    tau1, tau2 = time_constants(10.0, T1)
    assert tau1 == pytest.approx(445.0, abs=1.0)
    assert tau2 < tau1


def test_unknown_preset_and_bad_parameters_are_named():
    with pytest.raises(ValueError, match="unknown plant preset 'tabel1'"):
        preset("tabel1")
    with pytest.raises(ValueError, match="Kp_scale"):
        PlantParams(Kp_scale=0.0)
    with pytest.raises(ValueError, match="s1_scale"):
        PlantParams(s1_scale=-1.0)


# -- scalar vs array --------------------------------------------------------------------------------

def test_scalar_and_array_paths_agree_elementwise():
    rng = np.random.default_rng(5)
    m = 64
    h1 = rng.uniform(0.0, 30.0, m)
    h2 = rng.uniform(0.0, 30.0, m)
    h1[:3] = 0.0  # the floor at 0 on both paths
    u = rng.uniform(0.0, 12.0, m)
    q = rng.uniform(0.0, 20.0, m)
    o = rng.choice([0.0, 0.5, 1.0], m)
    a1, a2 = step(h1, h2, u, q, o, FIT, 0.1, 3)
    d1, d2 = derivatives(0.0, (h1, h2), (u, q, o), FIT)
    s2, su = steady_state(h1, FIT)
    for i in range(m):
        b1, b2 = step(float(h1[i]), float(h2[i]), float(u[i]), float(q[i]), float(o[i]), FIT, 0.1, 3)
        assert (a1[i], a2[i]) == (b1, b2)
        e1, e2 = derivatives(0.0, (float(h1[i]), float(h2[i])), (float(u[i]), float(q[i]), float(o[i])), FIT)
        assert (d1[i], d2[i]) == (e1, e2)
        assert (s2[i], su[i]) == steady_state(float(h1[i]), FIT)
    assert isinstance(b1, float)  # the scalar path stays plain Python floats


@pytest.mark.parametrize("h1", [12.0, 2.0])  # 2 cm: below REFINE_BELOW_CM, the refined path
def test_step_with_numpy_scalars_equals_the_float_result(h1):
    """np.float64 levels and 0-d array inputs take the scalar path and give the float result."""
    want = step(h1, 9.0, 6.5, 0.0, 1.0, FIT, 0.1, 3)
    got = step(np.float64(h1), np.float64(9.0), np.asarray(6.5), np.float64(0.0), 1, FIT, 0.1, 3)
    assert got == want
    assert all(type(x) is float for x in got)


def test_safety_batch_is_safety_elementwise():
    """SafetyBatch (the batch loop's plant side) gives, variant by variant, the bits of a Safety fed
    the same commands and levels: clamp, non-finite -> 0 V, the interlock and its hysteresis."""
    import numpy as np

    from agents.kernels.plant.safety import Safety, SafetyBatch, SafetyRules

    rules = SafetyRules(u_min_v=0.5, u_max_v=10.0, overflow_cm=20.0, overflow_release_cm=18.0, watchdog_s=0.3)
    rng = np.random.default_rng(7)
    b, n = 16, 400
    u = rng.uniform(-3.0, 15.0, (n, b))
    u[rng.random((n, b)) < 0.05] = np.nan
    u[rng.random((n, b)) < 0.02] = np.inf
    h = np.cumsum(rng.normal(0.0, 0.8, (n, b, 2)), axis=0) + 15.0
    batch, singles = SafetyBatch(rules, b), [Safety(rules) for _ in range(b)]
    for k in range(n):
        t = k * 0.1
        batch.command(u[k], t)
        got, _ = batch.output(t, h[k, :, 0], h[k, :, 1])
        for i, s in enumerate(singles):
            s.command(float(u[k, i]), t)
            want, _ = s.output(t, float(h[k, i, 0]), float(h[k, i, 1]))
            assert got[i] == want, (k, i)
    assert [s.interlock_trips for s in singles] == batch.interlock_trips.tolist()
    assert sum(s.interlock_trips for s in singles) > 0 and [s.clamped for s in singles] == batch.clamped.tolist()
