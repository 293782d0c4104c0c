"""The streaming metrics kernel on hand-made traces with known answers, and its chunk invariance."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from agents.kernels.batchmetrics import BatchMetrics
from agents.kernels.metrics import MetricsKernel
from agents.loop.scenario import Inflow, Outlet, load_scenario
from agents.kernels.reference import Plateau, plateaus, reference, table
from twotank_msgs import Decoder, Metrics, Stream, encode


def run(kernel: MetricsKernel, t, h1, h2, r, u) -> Metrics:
    kernel.update(np.asarray(t, float), np.asarray(h1, float), np.asarray(h2, float),
                  np.asarray(r, float), np.asarray(u, float))
    return kernel.snapshot(final=True)


def times(t_end: float, ts: float) -> np.ndarray:
    return np.arange(int(round(t_end / ts))) * ts


# -- per plateau ------------------------------------------------------------------------------------

def test_first_order_step_rise_settling_and_steady_figures():
    """h1 = 4 + 6(1 - e^(-t/τ)): 10→90 % rise time τ·ln 9 = 2.197 τ, ±2 % settling τ·ln 30."""
    tau, ts = 20.0, 0.01
    t = times(600.0, ts)
    h1 = 4.0 + 6.0 * (1.0 - np.exp(-t / tau))
    r = np.full_like(t, 10.0)
    u = np.full_like(t, 7.0)
    k = MetricsKernel([Plateau(10.0, 4.0, 0.0, 0.0, 600.0)], [], ts)
    m = run(k, t, h1, h1 * 0.0 + 5.0, r, u)
    (p,) = m.plateaus
    assert p.rise_time_s == pytest.approx(tau * math.log(9.0), rel=1e-5)
    assert p.rise_time_s == pytest.approx(2.197 * tau, rel=1e-3)
    # settled: first sample after the last one with |e| > 2 % of r = 0.2 cm
    assert p.settling_time_s == pytest.approx(tau * math.log(30.0), abs=ts)
    assert p.y_final_cm == pytest.approx(10.0, abs=1e-9)
    assert 0.0 <= p.overshoot_pct < 1e-9  # a first-order response does not overshoot
    assert p.steady_error_pct == pytest.approx(0.0, abs=1e-9)
    assert p.u_steady_v == pytest.approx(7.0)
    assert p.ramp_end_error_pct == pytest.approx(60.0)  # the hold starts at t = 0: |4 - 10| / 10
    assert m.n_samples == len(t)


def test_downward_first_order_step():
    """16 → 8 cm, first order: the same rise time; crossings are searched downwards."""
    tau, ts = 15.0, 0.01
    t = 600.0 + times(400.0, ts)
    h1 = 8.0 + 8.0 * np.exp(-(t - 600.0) / tau)
    k = MetricsKernel([Plateau(8.0, 16.0, 600.0, 650.0, 1000.0)], [], ts)
    m = run(k, t, h1, h1, np.full_like(t, 8.0), np.zeros_like(t))
    (p,) = m.plateaus
    assert p.rise_time_s == pytest.approx(tau * math.log(9.0), rel=1e-5)
    assert p.settling_time_s == pytest.approx(tau * math.log(8.0 / 0.16), abs=ts)
    # eq. 47 at the hold's first sample (t = 650 s)
    assert p.ramp_end_error_pct == pytest.approx(8.0 * math.exp(-50.0 / tau) / 8.0 * 100.0, rel=1e-9)
    assert p.overshoot_pct == pytest.approx(0.0, abs=1e-9)


def test_known_overshoot_up_and_undershoot_down():
    """A trace peaking at 11 cm over a 10 cm plateau: eq. 48 gives 10 %; 7.2 under 8 cm: 10 %."""
    ts = 0.1
    t = times(1000.0, ts)
    r = np.array([reference(x, table(load_scenario("paper-nominal").reference)).r for x in t])
    h1 = r.copy()
    h1[(t >= 60.0) & (t < 70.0)] = 11.0  # overshoot of the 10 cm plateau (y_inf = 10)
    h1[(t >= 400.0) & (t < 401.0)] = 16.8  # +5 % on the 16 cm plateau
    h1[(t >= 700.0) & (t < 710.0)] = 7.2  # undershoot below the 8 cm plateau (downward step)
    k = MetricsKernel.from_scenario(load_scenario("paper-nominal"))
    m = run(k, t, h1, h1, r, np.ones_like(t))
    p10, p16, p8 = m.plateaus
    assert p10.overshoot_pct == pytest.approx(10.0)
    assert p16.overshoot_pct == pytest.approx(5.0)
    assert p8.overshoot_pct == pytest.approx(10.0)
    assert [p.steady_error_pct for p in m.plateaus] == [0.0, 0.0, 0.0]
    # the ramp is tracked exactly: rise time = 80 % of the ramp's duration (50 s)
    assert p10.rise_time_s == pytest.approx(40.0)
    assert p8.rise_time_s == pytest.approx(40.0)
    # the 11 cm excursion leaves the ±2 % band until t = 70 s
    assert p10.settling_time_s == pytest.approx(70.0)


def test_overshoot_search_stops_at_a_disturbance():
    """A bump caused by a disturbance is not the step's overshoot (it is the disturbance's peak)."""
    ts = 0.1
    t = times(300.0, ts)
    r = np.full_like(t, 10.0)
    h1 = r.copy()
    h1[(t >= 160.0) & (t < 170.0)] = 12.0
    k = MetricsKernel([Plateau(10.0, 4.0, 0.0, 0.0, 300.0)], [Inflow(t_start_s=150.0, t_end_s=155.0, q_cm3_s=50.0)], ts)
    m = run(k, t, h1, h1, r, r)
    assert m.plateaus[0].overshoot_pct == pytest.approx(0.0)
    assert m.disturbances[0].peak_dev_cm == pytest.approx(2.0)
    assert m.disturbances[0].t_peak_s == pytest.approx(160.0)
    assert m.disturbances[0].kind == "inflow"


def test_constant_error():
    """h1 = r + 0.5 cm on a 10 cm reference: 5 % everywhere, IAE = 0.5·T, ISE = 0.25·T."""
    ts = 0.1
    t = times(300.0, ts)
    r = np.full_like(t, 10.0)
    k = MetricsKernel([Plateau(10.0, 10.0, 0.0, 0.0, 300.0)], [], ts)
    m = run(k, t, r + 0.5, r, r, np.full_like(t, 7.0))
    (p,) = m.plateaus
    assert p.steady_error_pct == pytest.approx(5.0)
    assert p.ramp_end_error_pct == pytest.approx(5.0)
    assert m.error_pct == pytest.approx(5.0)
    assert m.iae_cm_s == pytest.approx(0.5 * 300.0)
    assert m.ise_cm2_s == pytest.approx(0.25 * 300.0)
    # no ramp into this plateau: no rise time nor overshoot; it never enters the 2 % band (0.2 cm)
    assert p.rise_time_s is None and p.overshoot_pct is None and p.settling_time_s is None


def test_a_sample_with_r_0_in_a_plateau_tail_is_skipped_not_a_crash():
    """Issue 31, 17: eq. 47 divides by r; one sample with r = 0 in a plateau's tail raised
    ZeroDivisionError (sample by sample) or gave inf (a chunk). It is left out of the error, alike
    fed one by one or in a chunk, and the other samples' figures are those without it."""
    ts = 0.1
    t = times(300.0, ts)
    r = np.full_like(t, 10.0)
    r0 = r.copy()
    r0[2900] = 0.0  # in the last 20 s
    h1, u = r + 0.5, np.full_like(t, 7.0)
    chunk = run(MetricsKernel([Plateau(10.0, 10.0, 0.0, 0.0, 300.0)], [], ts), t, h1, r, r0, u)
    one = MetricsKernel([Plateau(10.0, 10.0, 0.0, 0.0, 300.0)], [], ts)
    for k in range(len(t)):
        one.update(float(t[k]), float(h1[k]), float(r[k]), float(r0[k]), float(u[k]))
    for m in (chunk, one.snapshot(final=True)):
        (p,) = m.plateaus
        assert p.steady_error_pct == pytest.approx(5.0) and math.isfinite(p.steady_error_pct)
    assert msgspec.to_builtins(chunk) == msgspec.to_builtins(one.snapshot(final=True))


def test_pump_figures_energy_tv_and_time_above_29():
    ts = 0.1
    n = 1000
    t = np.arange(n) * ts
    u = np.where(np.arange(n) % 2 == 0, 12.0, 0.0)  # bang-bang: the chattering extreme
    h2 = np.full(n, 20.0)
    h2[100:130] = 29.5  # 30 samples above 29 cm: 3 s
    h1 = np.full(n, 10.0)
    h1[500:510] = 29.2  # 10 more samples (h1)
    h2[505:510] = 29.9  # overlapping h2: counted once
    k = MetricsKernel([], [], ts)
    m = run(k, t, h1, h2, np.full(n, 10.0), u)
    assert m.u_max_v == 12.0 and m.u_min_v == 0.0
    assert m.u_mean_v == pytest.approx(6.0)
    assert m.tv_u_v == pytest.approx(12.0 * (n - 1))
    assert m.energy_v2_s == pytest.approx(144.0 * (n / 2) * ts)
    assert m.time_above_29_s == pytest.approx(4.0)
    k2 = MetricsKernel([], [], ts)
    m2 = run(k2, t, h1, h2, np.full(n, 10.0), np.full(n, 7.0))
    assert m2.tv_u_v == 0.0
    assert m2.energy_v2_s == pytest.approx(49.0 * n * ts)


# -- per disturbance --------------------------------------------------------------------------------

@pytest.mark.parametrize("e_pre", [0.0, 0.3, -0.8])
def test_disturbance_bump_peak_and_rejection(e_pre):
    """e = e_pre + A·e^(-(t - 100)/τ) after t = 100 s, e_pre a static error before it: the peak
    deviation from the pre-disturbance error is A, and it is back within 2 % of r (0.2 cm) of that
    error after τ·ln(A / 0.2)."""
    ts, tau, A = 0.1, 10.0, 1.5
    t = times(300.0, ts)
    r = np.full_like(t, 10.0)
    dev = np.where(t >= 100.0, A * np.exp(-(t - 100.0) / tau), 0.0)
    h1 = r + e_pre + dev
    ev = Outlet(t_start_s=100.0, t_end_s=120.0, scale=0.0)
    k = MetricsKernel([Plateau(10.0, 4.0, 0.0, 50.0, 300.0)], [ev], ts)
    m = run(k, t, h1, h1, r, r)
    (d,) = m.disturbances
    assert d.kind == "outlet" and d.t_start_s == 100.0 and d.t_end_s == 120.0
    assert d.band_cm == pytest.approx(0.2)
    assert d.pre_error_cm == pytest.approx(e_pre)
    assert d.peak_dev_cm == pytest.approx(A)
    assert d.t_peak_s == pytest.approx(100.0)
    assert d.peak_error_cm == pytest.approx(max(abs(e_pre), abs(e_pre + A)))
    # (for e_pre < 0, e crosses the reference on the way down, x ≈ 4..9 s, and leaves |e| ≤ 0.2
    # again: passing through the band is not a return, the last sample outside counts)
    assert d.rejection_time_s == pytest.approx(tau * math.log(A / 0.2), abs=ts)


def test_rejection_counts_a_return_onto_the_reference():
    """An integrator may remove the static error the disturbance found: back on r is rejected too."""
    ts = 0.1
    t = times(300.0, ts)
    r = np.full_like(t, 10.0)
    e = np.where(t < 100.0, -0.8, np.where(t < 130.0, 0.6, 0.0))  # before, bump, then on r
    k = MetricsKernel([Plateau(10.0, 4.0, 0.0, 50.0, 300.0)], [Inflow(t_start_s=100.0, t_end_s=105.0, q_cm3_s=50.0)], ts)
    m = run(k, t, r + e, r, r, r)
    (d,) = m.disturbances
    assert d.pre_error_cm == pytest.approx(-0.8)
    assert d.peak_dev_cm == pytest.approx(1.4) and d.peak_error_cm == pytest.approx(0.6)
    assert d.rejection_time_s == pytest.approx(30.0)


def test_disturbance_not_rejected_is_none_and_window_ends_with_plateau():
    ts = 0.1
    t = times(400.0, ts)
    r = np.where(t < 300.0, 10.0, 16.0)
    h1 = np.where(t >= 200.0, r + 1.0, r)  # never comes back before the plateau ends at 300 s
    h1 = np.where(t >= 300.0, r + 3.0, h1)  # the next plateau's error is outside the window
    k = MetricsKernel([Plateau(10.0, 4.0, 0.0, 50.0, 300.0), Plateau(16.0, 16.0, 300.0, 300.0, 400.0)],
                      [Inflow(t_start_s=200.0, t_end_s=210.0, q_cm3_s=10.0)], ts)
    m = run(k, t, h1, h1, r, r)
    (d,) = m.disturbances
    assert d.rejection_time_s is None
    assert d.peak_dev_cm == pytest.approx(1.0)


def test_disturbance_that_never_leaves_the_band_is_rejected_at_once():
    ts = 0.1
    t = times(300.0, ts)
    r = np.full_like(t, 10.0)
    k = MetricsKernel([Plateau(10.0, 4.0, 0.0, 50.0, 300.0)], [Inflow(t_start_s=100.0, t_end_s=110.0, q_cm3_s=1.0)], ts)
    m = run(k, t, r + 0.05, r, r, r)
    assert m.disturbances[0].rejection_time_s == pytest.approx(0.0, abs=1e-9)


# -- chunk invariance -------------------------------------------------------------------------------

def _realistic_trace(scenario_name: str, seed: int = 1):
    """A noisy first-order tracking of the scenario's reference, with chattering u and bumps."""
    sc = load_scenario(scenario_name)
    rng = np.random.default_rng(seed)
    n = sc.n_samples
    t = np.arange(n) * sc.ts_s
    tab = table(sc.reference)
    r = np.array([reference(x, tab).r for x in t])
    h1 = np.empty(n)
    y = sc.initial.h1_cm
    for i in range(n):
        y += sc.ts_s / 12.0 * (r[i] - y) + 0.02 * rng.standard_normal()
        h1[i] = y
    for ev in sc.disturbances:
        h1 += np.where(t >= ev.t_start_s, 0.8 * np.exp(-np.maximum(t - ev.t_start_s, 0.0) / 15.0), 0.0)
    h2 = h1 * 0.4 + rng.random(n)
    u = np.clip(7.0 + 3.0 * rng.standard_normal(n), 0.0, 12.0)
    return sc, t, h1, h2, r, u


def _feed(kernel, arrays, cuts, scalar_every: int = 0):
    """Feed the arrays cut at ``cuts``; every ``scalar_every``-th piece sample by sample as floats."""
    bounds = [0, *cuts, len(arrays[0])]
    for j, (a, b) in enumerate(zip(bounds, bounds[1:])):
        if scalar_every and j % scalar_every == 0:
            for i in range(a, b):
                kernel.update(*(float(x[i]) for x in arrays))
        else:
            kernel.update(*(x[a:b] for x in arrays))


@pytest.mark.parametrize("scenario_name", ["experiment-external", "paper-parametric"])
def test_chunk_invariance_bit_for_bit(scenario_name):
    sc, *arrays = _realistic_trace(scenario_name)
    n = len(arrays[0])
    whole = MetricsKernel.from_scenario(sc)
    whole.update(*arrays)
    ref = whole.snapshot(final=True)
    ref_bytes = encode(ref)
    assert ref.disturbances and all(p.rise_time_s is not None for p in ref.plateaus)

    one = MetricsKernel.from_scenario(sc)
    for i in range(n):  # what the metrics agent does: one bus sample at a time, Python floats
        one.update(*(float(x[i]) for x in arrays))
    got = one.snapshot(final=True)
    assert got == ref and encode(got) == ref_bytes

    rng = np.random.default_rng(7)
    for trial in range(6):
        cuts = sorted(set(rng.integers(1, n, size=int(rng.integers(1, 400))).tolist()))
        k = MetricsKernel.from_scenario(sc)
        _feed(k, arrays, cuts, scalar_every=3 if trial % 2 else 0)
        got = k.snapshot(final=True)
        assert got == ref, f"trial {trial}: {msgspec.structs.asdict(got)}"
        assert encode(got) == ref_bytes


def test_running_snapshots_match_at_the_same_sample():
    """A running snapshot after sample k is the same whichever way samples 0..k were fed."""
    sc, *arrays = _realistic_trace("experiment-parametric", seed=3)
    for k_cut in (1234, 5000, 8123):
        a = MetricsKernel.from_scenario(sc)
        a.update(*(x[:k_cut] for x in arrays))
        b = MetricsKernel.from_scenario(sc)
        _feed(b, [x[:k_cut] for x in arrays], [k_cut // 3, k_cut // 2], scalar_every=2)
        assert encode(a.snapshot()) == encode(b.snapshot())
        assert a.snapshot().seq == k_cut - 1 and a.snapshot().t == arrays[0][k_cut - 1]


def test_snapshot_is_a_valid_metrics_message():
    sc, *arrays = _realistic_trace("experiment-external")
    k = MetricsKernel.from_scenario(sc)
    assert k.snapshot().n_samples == 0 and k.snapshot().u_max_v is None  # before any sample
    k.update(*arrays)
    m = k.snapshot(t=1000.0, seq=10000, final=True)
    back = Decoder(Stream.METRICS).decode(encode(m))
    assert back == m and back.final and back.seq == 10000
    assert [d.t_start_s for d in m.disturbances] == [150.0, 500.0, 800.0]
    assert [p.r_cm for p in m.plateaus] == [10.0, 16.0, 8.0]


def test_batch_rows_equal_single_runs():
    """The one batch form of the kernel (agents.kernels.batchmetrics.BatchMetrics): its Metrics
    per variant are the scalar kernel's, byte for byte on the wire."""
    sc, t, h1, h2, r, u = _realistic_trace("experiment-external")
    rng = np.random.default_rng(11)
    H1 = (h1 + 0.05 * rng.standard_normal((4, len(t)))).T  # (samples, variants)
    U = np.clip(u + rng.standard_normal((4, len(t))), 0.0, 12.0).T
    H2 = np.broadcast_to(h2[:, None], H1.shape)  # shared by every variant, as r
    batch = BatchMetrics.from_scenario(4, sc)
    for a, b in ((0, 3000), (3000, 3001), (3001, len(t))):  # chunks
        batch.update(t[a:b], H1[a:b], H2[a:b], r[a:b], U[a:b])
    got = batch.snapshot(final=True)
    for i in range(4):
        single = MetricsKernel.from_scenario(sc)
        single.update(t, H1[:, i], h2, r, U[:, i])
        assert encode(got[i]) == encode(single.snapshot(final=True))
    assert got[0] != got[1]
    with pytest.raises(ValueError, match="shape"):
        batch.update(t[:2] + 2000.0, H1[:2, :3], H2[:2], r[:2], U[:2])


# -- errors -----------------------------------------------------------------------------------------

def test_bad_input_is_rejected_naming_it():
    k = MetricsKernel(plateaus(load_scenario("paper-nominal").reference, 1000.0), [], 0.1)
    with pytest.raises(ValueError, match="h1"):
        k.update(0.0, math.nan, 4.0, 4.0, 0.0)
    with pytest.raises(ValueError, match="u"):
        k.update(np.zeros(3) + [0, 0.1, 0.2], np.ones(3), np.ones(3), np.ones(3), np.array([1.0, np.inf, 1.0]))
    with pytest.raises(ValueError, match="same length"):
        k.update(np.arange(3) * 0.1, np.ones(2), np.ones(3), np.ones(3), np.ones(3))
    k.update(1.0, 4.0, 4.0, 4.0, 0.0)
    with pytest.raises(ValueError, match="does not follow"):
        k.update(1.0, 4.0, 4.0, 4.0, 0.0)
    with pytest.raises(ValueError, match="increase"):
        k.update(np.array([2.0, 1.5]), np.ones(2), np.ones(2), np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match="ts_s"):
        MetricsKernel([], [], 0.0)
