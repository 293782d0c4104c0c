"""The control-law kernels against the plant model: derivations, closed-loop behaviour, batches,
the paper's claims (BC static error, NTSMC units and chattering) and the gains' validation.

Each closed loop here is the plant kernel's ``step`` and a law at Ts = 0.1 s (zero-order hold),
written out in the test so it depends on nothing but the two kernels."""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path
from typing import NamedTuple

import msgspec
import numpy as np
import pytest

from agents.core import plugins
from agents.kernels.laws import LAWS, LawConfig, get, names, spec_of
from agents.kernels.laws.backstepping import BCGains, IBCGains, char_poly, ki_bound
from agents.kernels.laws.constant import ConstantGains
from agents.kernels.laws.ntsmc import NTSMCGains, NTSMCSmoothGains, approach_rate_cap, f_g
from agents.kernels.laws.pid import PIDGains
from agents.kernels.plant import model as pm
from agents.core.config import ConfigError, decode

ROOT = Path(__file__).resolve().parents[1]
TS = 0.1
PAPER_FIT = pm.preset("paper-fit")
K = pm.coefficients(PAPER_FIT)
#: The experiments' mismatch (paper 6.2): the rig's pump 10 % weaker, tank 1's outlet 10 % larger.
MISMATCHED = msgspec.structs.replace(PAPER_FIT, Kp_scale=0.9, s1_scale=1.1)


class Lv(NamedTuple):
    h1: object
    h2: object
    t: object = 0.0  # the sample's time (s), as twotank_msgs.Levels has: what an open-loop law reads


class Rf(NamedTuple):
    r: object
    r_dot: object = 0.0
    r_ddot: object = 0.0


def ramp_profile(points):
    """r(t) -> Rf of a piecewise-linear profile [(t_s, r_cm), ...]."""
    def ref(t):
        if t <= points[0][0]:
            return Rf(points[0][1])
        for (t0, r0), (t1, r1) in zip(points, points[1:]):
            if t0 <= t < t1:
                s = (r1 - r0) / (t1 - t0)
                return Rf(r0 + s * (t - t0), s)
        return Rf(points[-1][1])
    return ref


def closed_loop(law, gains=None, *, plant=PAPER_FIT, model=PAPER_FIT, h0=(4.0, 4.0), ref=None,
                duration_s=600.0):
    """Run plant + law; returns t, h1, h2, r, u arrays (sample k: levels before u[k] is applied)."""
    spec = get(law)
    kp, km = pm.coefficients(plant), pm.coefficients(model)
    P = spec.prepare(gains if gains is not None else spec.gains(), km, TS)
    ref = ref or (lambda t: Rf(10.0))
    h1, h2 = h0
    state = spec.init(P, Lv(h1, h2))
    n = int(round(duration_s / TS))
    out = np.empty((n, 5))
    for k in range(n):
        t = k * TS
        rf = ref(t)
        u, state, _ = spec.step(Lv(h1, h2, t), rf, state, P)
        out[k] = (t, h1, h2, rf.r, u)
        h1, h2 = pm.step(h1, h2, u, 0.0, 1.0, kp, TS, 2)
    return out.T


def rest(h1_cm, plant=PAPER_FIT):
    """Levels (h1, h2) at rest at h1_cm for the given plant."""
    return h1_cm, pm.steady_state(h1_cm, pm.coefficients(plant))[0]


def window(t, x, t0, t1):
    return x[(t >= t0) & (t < t1)]


def switches(u):
    """Number of jumps between the pump limits (0 V <-> 12 V) from one sample to the next."""
    lo, hi = u[:-1], u[1:]
    return int(np.sum(((lo <= 0.01) & (hi >= 11.99)) | ((lo >= 11.99) & (hi <= 0.01))))


# --- registry and config -------------------------------------------------------------------------


def test_the_projects_laws_come_from_its_entry_points_as_installed():
    """The project's laws are registered as another package's would be: each entry point its
    pyproject.toml declares is found in the installed metadata, naming the same object (a stale
    install, missing one, fails here: pip install -e . again)."""
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["twotank.laws"]
    found = plugins.entry_points(plugins.LAWS_GROUP)
    assert {n: found[n].value for n in declared if n in found} == declared
    assert set(names()) == set(found) and set(LAWS) == set(found)


@pytest.mark.parametrize("law", names())
def test_every_registered_law_keeps_the_contract(law):
    """Whatever is registered: its gains are tagged with its name and decode through LawConfig,
    spec_of finds it from its gains, a step on floats gives floats and exactly its internals."""
    spec = get(law)
    assert spec.name == law and get(law) is spec
    g = spec.gains()
    assert type(g).__struct_config__.tag == law and spec_of(g) is spec
    assert msgspec.convert(msgspec.to_builtins(g), LawConfig) == g
    P = spec.prepare(g, K, TS)
    u, state, internals = spec.step(Lv(*rest(10.0)), Rf(10.0), spec.init(P, Lv(*rest(10.0))), P)
    assert tuple(internals) == spec.internals
    assert isinstance(u, float) and all(isinstance(v, float) for v in internals.values())
    assert isinstance(state, tuple) and (spec.bumpless is None or callable(spec.bumpless))


def test_an_unknown_law_is_named_with_every_registered_one():
    with pytest.raises(ValueError, match="unknown control law 'smc'; known: ") as e:
        get("smc")
    assert all(n in str(e.value) for n in names())
    with pytest.raises(ValueError, match=r"law = \{ file = \"my_pi.py\" \}.*-c my_pi.py"):
        get("my_pi.py")  # a file given where a name is: the error says how to name a file


#: The grid every law is stepped over: levels from empty to the brim, references and their slopes.
GRID_H = (0.0, 0.05, 2.0, 4.0, 10.0, 16.0, 29.0, 30.0)
GRID_R = ((4.0, 0.0), (10.0, 0.12), (16.0, -0.12), (28.0, 0.0))


@pytest.mark.parametrize("law", names())
def test_every_law_over_a_grid_is_finite_inside_its_range_and_arrays_equal_floats(law):
    """Every registered law, over a grid of levels (empty tanks and the brim included) and
    references, for 21 steps from its initial state (the levels held): u finite and inside
    [u_min_v, u_max_v], internals finite, and the whole grid as one numpy batch gives what each
    point gives on floats, step by step."""
    spec = get(law)
    g = spec.gains()
    P = spec.prepare(g, K, TS)
    pts = [(h1, h2, r, rd) for h1, h2 in itertools.product(GRID_H, GRID_H) for r, rd in GRID_R]
    H1, H2, R, RD = (np.array(c) for c in zip(*pts))
    S = spec.init(P, Lv(H1, H2))
    singles = [spec.init(P, Lv(h1, h2)) for h1, h2, _, _ in pts]
    for k in range(21):
        t = k * TS
        U, S, I = spec.step(Lv(H1, H2, t), Rf(R, RD, 0.0 * RD), S, P)
        assert U.shape == H1.shape and np.all(np.isfinite(U)), law
        assert np.all((U >= g.u_min_v) & (U <= g.u_max_v)), law
        assert all(np.all(np.isfinite(v)) for v in I.values()), law
        outs = [spec.step(Lv(h1, h2, t), Rf(r, rd, 0.0), s, P) for (h1, h2, r, rd), s in zip(pts, singles)]
        singles = [o[1] for o in outs]
        assert np.allclose(U, [o[0] for o in outs], rtol=1e-12, atol=1e-12), (law, k)
        for name in spec.internals:
            assert np.allclose(np.broadcast_to(I[name], H1.shape), [o[2][name] for o in outs], rtol=1e-12,
                               atol=1e-12), (law, k, name)


@pytest.mark.parametrize("law", [n for n in names() if get(n).bumpless is not None])
def test_every_law_that_declares_bumpless_starts_at_the_target(law):
    """Bumpless where declared: over random levels, references and unsaturated targets, the state
    ``bumpless`` gives makes the first step output the target (within 1e-9 V)."""
    spec = get(law)
    P = spec.prepare(spec.gains(), K, TS)
    rng = np.random.default_rng(11)
    for _ in range(200):
        smp = Lv(float(rng.uniform(0.5, 28.0)), float(rng.uniform(0.5, 28.0)))
        ref = Rf(float(rng.uniform(1.0, 20.0)), float(rng.uniform(-0.1, 0.1)))
        u_t = float(rng.uniform(0.01, 11.99))
        u, _, _ = spec.step(smp, ref, spec.bumpless(P, smp, ref, u_t), P)
        assert abs(u - u_t) <= 1e-9, (law, smp, ref, u_t, u)


def test_lawconfig_decodes_a_toml_table_and_rejects_misspelled_fields():
    doc = tomllib.loads('[controller]\nlaw = "bc"\nk1_per_s = 0.05\n')
    g = decode(doc["controller"], LawConfig, "deploy.toml")
    assert g == BCGains(k1_per_s=0.05) and g.k2_per_s == 0.11
    bad = tomllib.loads('[controller]\nlaw = "bc"\nk1 = 0.05\n')
    with pytest.raises(ConfigError, match="deploy.toml.*unknown field `k1`"):
        decode(bad["controller"], LawConfig, "deploy.toml")
    with pytest.raises(ConfigError, match="deploy.toml.*bogus"):
        decode({"law": "bogus"}, LawConfig, "deploy.toml")
    with pytest.raises(ConfigError, match="deploy.toml.*p must be a positive odd integer, got 4"):
        decode({"law": "ntsmc", "p": 4}, LawConfig, "deploy.toml")


@pytest.mark.parametrize("make, match", [
    (lambda: BCGains(k1_per_s=-0.1), r"bc gains: k1_per_s must be > 0, got -0.1"),
    (lambda: IBCGains(ki_per_s2=-1e-3), r"ibc gains: ki_per_s2 must be >= 0, got -0.001"),
    (lambda: NTSMCGains(p=5, q=5), r"ntsmc gains: need 1 < p/q < 2, got p=5, q=5"),
    (lambda: NTSMCGains(q=2), r"ntsmc gains: q must be a positive odd integer, got 2"),
    (lambda: NTSMCGains(phi_boundary=0.0), r"phi_boundary must be > 0, got 0.0"),
    (lambda: NTSMCSmoothGains(eps_e2=-1.0), r"ntsmc-smooth gains: eps_e2 must be >= 0, got -1.0"),
    (lambda: PIDGains(kp_v_per_cm=math.nan), r"pid gains: kp_v_per_cm must be a finite number, got nan"),
    (lambda: ConstantGains(u_min_v=5.0, u_max_v=3.0), r"u_min_v=5.0, u_max_v=3.0"),
    (lambda: BCGains(h_floor_cm=0.0), r"h_floor_cm must be > 0, got 0.0"),
])
def test_bad_gains_are_rejected_with_the_field_named(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_prepare_rejects_a_bad_context_and_replaced_gains_are_checked():
    with pytest.raises(ValueError, match=r"ts_s must be a finite sample period > 0 s, got 0.0"):
        get("bc").prepare(BCGains(), K, 0.0)
    with pytest.raises(ValueError, match=r"model coefficient c1 must be finite and > 0, got 0.0"):
        get("ntsmc").prepare(NTSMCGains(), K._replace(c1=0.0), TS)
    # a run-time change of one gain (msgspec.structs.replace) is checked as well
    with pytest.raises(ValueError, match="k2_per_s must be a finite number, got inf"):
        msgspec.structs.replace(BCGains(), k2_per_s=math.inf)


# --- derivations ---------------------------------------------------------------------------------


def test_f_and_g_match_the_plant_along_a_trajectory():
    """ẋ2 = f + g·u with x2 = ḣ1 = -c2√h1 + a√h2, checked by a central difference of x2 along
    the plant's own trajectory (RK4, tiny steps), at several levels and voltages. The printed eq. 15
    (x2/(2√x1) in f) is off by more than the tolerance."""
    def x2(h1, h2):
        return -K.c2 * math.sqrt(h1) + K.a * math.sqrt(h2)

    dt = 1e-3
    checked = 0
    for h1, h2, u in [(10.0, 4.0, 7.0), (4.0, 12.0, 0.0), (16.0, 6.3, 12.0), (8.0, 1.0, 3.0), (25.0, 20.0, 9.0)]:
        for _ in range(3):  # a few points along the trajectory from each start
            f, g = f_g(h1, h2, K)
            hp = pm.step(h1, h2, u, 0.0, 1.0, K, dt, 4)
            hm = pm.step(h1, h2, u, 0.0, 1.0, K, -dt, 4)
            dx2 = (x2(*hp) - x2(*hm)) / (2 * dt)
            assert dx2 == pytest.approx(f + g * u, rel=1e-6, abs=1e-9)
            f_printed = -(K.c2 / 2) * x2(h1, h2) / (2 * math.sqrt(h1)) - K.c**2 / 2
            assert abs(f_printed + g * u - dx2) > 100 * abs(f + g * u - dx2) + 1e-7
            h1, h2 = pm.step(h1, h2, u, 0.0, 1.0, K, 20.0, 200)
            checked += 1
    assert checked == 15


# --- closed loop ---------------------------------------------------------------------------------

# (law, gains, duration of the 4 -> 10 cm step, tolerance on |h1 - 10| at the end, cm)
HOLDERS = [
    ("ntsmc", NTSMCGains(), 600.0, 0.05),
    ("ntsmc", NTSMCGains(length_unit="cm"), 800.0, 0.05),   # creeps at 0.013 cm/s: 6 cm in ~460 s
    ("ntsmc-smooth", NTSMCSmoothGains(), 600.0, 0.01),
    ("bc", BCGains(), 600.0, 0.01),
    ("ibc", IBCGains(), 600.0, 0.02),
    ("pid", PIDGains(), 600.0, 0.05),
    ("constant", ConstantGains(u_v=pm.steady_state(10.0, K)[1]), 1500.0, 0.05),
]


@pytest.mark.parametrize("law, gains, duration_s, tol_cm", HOLDERS, ids=[f"{h[0]}-{i}" for i, h in enumerate(HOLDERS)])
def test_each_law_holds_a_constant_reference(law, gains, duration_s, tol_cm):
    # at rest at 10 cm, held at 10 cm
    t, h1, h2, r, u = closed_loop(law, gains, h0=rest(10.0), duration_s=300.0)
    assert np.all(np.isfinite(u)) and np.all((u >= 0.0) & (u <= 12.0))
    assert np.max(np.abs(h1 - 10.0)) < 0.05
    # from rest at 4 cm to a 10 cm reference
    t, h1, h2, r, u = closed_loop(law, gains, h0=rest(4.0), duration_s=duration_s)
    assert np.all(np.isfinite(u)) and np.all((u >= 0.0) & (u <= 12.0))
    assert np.all(np.isfinite(h1)) and np.all(np.isfinite(h2))
    assert abs(h1[-1] - 10.0) < tol_cm
    assert np.max(h1) < 12.0  # no wild overshoot


@pytest.mark.parametrize("law", names())
def test_empty_tanks_give_no_nan_and_the_pump_restarts(law):
    spec = get(law)
    P = spec.prepare(spec.gains(), K, TS)
    # both tanks empty, and the 16 -> 8 cm descent case: tank 2 empty with h1 at its reference
    for h1, h2, r in [(0.0, 0.0, 10.0), (8.0, 0.0, 8.0), (0.0, 20.0, 5.0)]:
        u, state, internals = spec.step(Lv(h1, h2), Rf(r), spec.init(P, Lv(h1, h2)), P)
        assert math.isfinite(u) and 0.0 <= u <= 12.0
        assert all(math.isfinite(v) for v in internals.values())
        if h2 == 0.0:
            assert u > 0.5, f"{law} leaves the pump off with tank 2 empty at h1={h1}, r={r}"
    t, h1, h2, r, u = closed_loop(law, h0=(0.0, 0.0), duration_s=600.0)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(h1))
    assert h1[-1] > 5.0


@pytest.mark.parametrize("law", names())
def test_arrays_give_elementwise_the_scalar_result(law):
    """A batch of 6 variants (different starts, references, model mismatch on the plant side) run
    as numpy arrays equals the 6 scalar runs, sample by sample, in u, state and internals."""
    spec = get(law)
    P = spec.prepare(spec.gains(), K, TS)
    kp = pm.coefficients(MISMATCHED)
    h1_0 = np.array([0.0, 4.0, 10.0, 16.0, 8.0, 29.0])
    h2_0 = np.array([0.0, 4.0, 3.9, 30.0, 0.0, 11.0])
    r_of = lambda t: np.array([10.0, 10.0, 16.0, 8.0, 8.0, 4.0]) + 0.01 * t
    rd = np.full(6, 0.01)

    H1, H2 = h1_0.copy(), h2_0.copy()
    S = spec.init(P, Lv(H1, H2))
    hs = [(float(a), float(b)) for a, b in zip(h1_0, h2_0)]
    ss = [spec.init(P, Lv(*h)) for h in hs]
    for k in range(300):
        t = k * TS
        rr = r_of(t)
        U, S, I = spec.step(Lv(H1, H2), Rf(rr, rd, 0.0 * rd), S, P)
        assert U.shape == (6,) and np.all(np.isfinite(U))
        for i in range(6):
            u, ss[i], inn = spec.step(Lv(*hs[i]), Rf(float(rr[i]), 0.01, 0.0), ss[i], P)
            assert U[i] == pytest.approx(u, rel=1e-12, abs=1e-12)
            for name in spec.internals:
                assert I[name][i] == pytest.approx(inn[name], rel=1e-12, abs=1e-12)
            for a, b in zip(S, ss[i]):
                assert a[i] == pytest.approx(b, rel=1e-12, abs=1e-12)
            hs[i] = pm.step(hs[i][0], hs[i][1], u, 0.0, 1.0, kp, TS, 2)
        H1, H2 = pm.step(H1, H2, U, 0.0, 1.0, kp, TS, 2)
    assert np.allclose(H1, [h[0] for h in hs], rtol=1e-12, atol=1e-12)


# --- the paper's claims --------------------------------------------------------------------------

PAPER_PROFILE = [(0.0, 4.0), (50.0, 10.0), (300.0, 10.0), (350.0, 16.0), (600.0, 16.0), (650.0, 8.0), (1000.0, 8.0)]


def plateau_errors(t, h1, r):
    """[(r_cm, steady error % on the last 20 s, error % at the end of the ramp)] per plateau."""
    out = []
    for (t0, r0), (t1, r1) in zip(PAPER_PROFILE, PAPER_PROFILE[1:]):
        if r0 == r1:
            steady = np.mean(np.abs(window(t, h1, t1 - 20.0, t1) - r0)) / r0 * 100
            ramp_end = abs(h1[int(round(t0 / TS))] - r0) / r0 * 100
            out.append((r0, steady, ramp_end))
    return out


def test_bc_with_an_exact_model_has_no_static_error_only_ramp_lag():
    t, h1, h2, r, u = closed_loop("bc", ref=ramp_profile(PAPER_PROFILE), duration_s=1000.0)
    errs = plateau_errors(t, h1, r)
    for r0, steady, ramp_end in errs:
        assert steady < 0.05, (r0, steady)   # the hold error vanishes
        assert ramp_end > 20.0, (r0, ramp_end)  # the paper's "27 / 20 / 45 %" is this lag
    # the linearised ramp lag -ṙ·(1 + α/k2)/(α + k1) on the first ramp (≈ 32 % vs 34 % simulated)
    alpha = K.c2 / (2 * math.sqrt(10.0))
    lag = 0.12 * (1.0 + alpha / 0.11) / (alpha + 0.032)
    assert errs[0][2] == pytest.approx(lag / 10.0 * 100, rel=0.1)


def test_ibc_removes_the_mismatch_static_error_that_bc_keeps():
    h0 = rest(10.0, MISMATCHED)
    errs = {}
    for law in ("bc", "ibc"):
        t, h1, h2, r, u = closed_loop(law, plant=MISMATCHED, model=PAPER_FIT, h0=h0, duration_s=600.0)
        errs[law] = np.mean(np.abs(window(t, h1, 580.0, 600.0) - 10.0)) / 10.0 * 100
    assert errs["bc"] > 3.0       # ≈ 4.6 %: k1·z1 has to balance the model error
    assert errs["ibc"] < 0.5


def test_ibc_gain_bound_matches_the_linearised_loop():
    k1, k2, r = 0.032, 0.11, 10.0
    bound = ki_bound(k1, k2, K.c2, r)
    # 1. the characteristic polynomial is the linearisation of plant + law (continuous, unclamped)
    spec = get("ibc")
    ki = 0.5 * bound
    P = spec.prepare(IBCGains(ki_per_s2=ki, int_band_cm=1e9), K, TS)
    h2r = pm.steady_state(r, K)[0]
    xi_r = 0.0

    def closed(x):
        h1, h2, xi = x
        u, _, _ = spec.step(Lv(h1, h2), Rf(r), (xi,), P._replace(u_min=-1e9, u_max=1e9))
        d1, d2 = pm.derivatives(0.0, (h1, h2), (u, 0.0, 1.0), K)
        return np.array([d1, d2, h1 - r])

    x0 = np.array([r, h2r, xi_r])
    assert np.allclose(closed(x0), 0.0, atol=1e-12)
    J = np.empty((3, 3))
    for j in range(3):
        dx = np.zeros(3)
        dx[j] = 1e-5
        J[:, j] = (closed(x0 + dx) - closed(x0 - dx)) / 2e-5
    assert np.allclose(np.sort_complex(np.linalg.eigvals(J)),
                       np.sort_complex(np.roots(char_poly(k1, k2, ki, K.c2, r))), atol=1e-6)
    # 2. Routh–Hurwitz: stable just inside the bound, unstable just outside, neutral on it
    assert np.max(np.roots(char_poly(k1, k2, 0.97 * bound, K.c2, r)).real) < 0
    assert np.max(np.roots(char_poly(k1, k2, 1.03 * bound, K.c2, r)).real) > 0
    assert abs(np.max(np.roots(char_poly(k1, k2, bound, K.c2, r)).real)) < 1e-9
    assert k1 * k2 < ki_bound(k1, k2, K.c2, 30.0) < bound  # k1·k2: a level-independent safe bound
    # 3. the sampled nonlinear loop: a 0.3 cm offset decays at 0.5·bound and grows at 3·bound
    for factor, decays in ((0.5, True), (3.0, False)):
        g = IBCGains(ki_per_s2=factor * bound, int_band_cm=1e9)
        t, h1, h2, rr, u = closed_loop("ibc", g, h0=(r + 0.3, h2r), duration_s=1500.0)
        late = np.max(np.abs(window(t, h1, 1200.0, 1500.0) - r))
        assert (late < 0.03) if decays else (late > 0.3), (factor, late)


def test_ntsmc_reaching_rate_is_0_013_per_second_in_the_laws_length_unit():
    """Off the boundary layer, e2 settles at ((L+μ)p/(βq))³ = 0.013 unit/s: in cm that caps the
    approach at 0.013 cm/s; in metres the cap is 1.3 cm/s and the pump is the limit."""
    assert approach_rate_cap(NTSMCGains()) == pytest.approx(0.0130, abs=5e-5)
    rates = {}
    for unit in ("cm", "m"):
        t, h1, h2, r, u = closed_loop("ntsmc", NTSMCGains(length_unit=unit), h0=rest(4.0), duration_s=600.0)
        rates[unit] = (h1[3000] - h1[1000]) / 200.0 if unit == "cm" else (h1[500] - h1[0]) / 50.0
        if unit == "cm":
            assert rates[unit] == pytest.approx(0.0130, rel=0.03)
            assert h1[3000] < 8.5  # after 300 s still far below 10 cm
        else:
            assert np.argmax(h1 >= 9.9) * TS < 120.0  # reaches the reference in about 100 s
    assert rates["m"] > 3 * rates["cm"]


@pytest.mark.parametrize("unit, phi", [("m", 0.001), ("m", 0.01), ("m", 0.1), ("cm", 0.01), ("cm", 1.0)])
def test_the_printed_ntsmc_chatters_whatever_the_boundary_layer(unit, phi):
    t, h1, h2, r, u = closed_loop("ntsmc", NTSMCGains(length_unit=unit, phi_boundary=phi),
                                  ref=ramp_profile(PAPER_PROFILE[:3]), duration_s=300.0)
    hold = window(t, u, 150.0, 300.0)
    assert switches(hold) > 300                      # of 1500 samples
    assert np.sum(np.abs(np.diff(hold))) > 3000.0    # total variation of u, V


def test_ntsmc_smooth_tracks_without_chattering():
    t, h1, h2, r, u = closed_loop("ntsmc-smooth", ref=ramp_profile(PAPER_PROFILE), duration_s=1000.0)
    for (t0, r0), (t1, r1) in zip(PAPER_PROFILE, PAPER_PROFILE[1:]):
        if r0 == r1:
            hold = window(t, u, t0 + 100.0, t1)
            assert switches(hold) == 0 and np.sum(np.abs(np.diff(hold))) < 2.0
            assert np.mean(np.abs(window(t, h1, t1 - 20.0, t1) - r0)) / r0 < 0.005
