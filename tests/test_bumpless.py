"""Bumpless restart of a controller with state: the laws' inversion (``LawSpec.bumpless``: the state
whose first output is a given voltage), and kill -9 of the IBC controller in a realtime run on a held
plateau with a mismatched model (its integral carries several volts): the restarted controller's first
command equals the one before the kill, where a zeroed integrator would jump by volts.
"""

from __future__ import annotations

import random
from types import SimpleNamespace as NS

import pytest

from agents.kernels.laws import get
from agents.kernels.laws.backstepping import IBCGains
from agents.kernels.laws.pid import PIDGains
from agents.kernels.plant.model import coefficients
from agents.loop.scenario import load_scenario
from labnet import REPO, RigProcs, wait_for
from twotank_msgs.keys import Stream

MODEL = coefficients(load_scenario("paper-nominal", []).model_params())


def _cases(rng: random.Random, n: int = 300):
    for _ in range(n):
        yield (NS(h1=rng.uniform(0.0, 28.0), h2=rng.uniform(0.0, 28.0)),
               NS(r=rng.uniform(1.0, 20.0), r_dot=rng.uniform(-0.2, 0.2), r_ddot=0.0))


@pytest.mark.parametrize("gains", [IBCGains(), IBCGains(ki_per_s2=0.003, int_band_cm=1e9), PIDGains(),
                                   PIDGains(feedforward=False, kd_v_s_per_cm=0.0)])
def test_bumpless_state_gives_the_target_as_first_output(gains):
    spec = get(gains.law_name())
    P = spec.prepare(gains, MODEL, 0.1)
    rng = random.Random(3)
    worst = 0.0
    for sample, ref in _cases(rng):
        u_t = rng.uniform(0.01, 11.99)  # unsaturated targets: met exactly
        u, _, internals = spec.step(sample, ref, spec.bumpless(P, sample, ref, u_t), P)
        worst = max(worst, abs(u - u_t))
        assert abs(u - u_t) <= 1e-9, (sample, ref, u_t, u, internals)
    print(f"{spec.name}: worst |u - u_target| = {worst:.2e} V over 300 random states")


@pytest.mark.parametrize("gains", [IBCGains(), PIDGains()])
def test_bumpless_target_beyond_the_pump_is_clamped_to_its_limit(gains):
    spec = get(gains.law_name())
    P = spec.prepare(gains, MODEL, 0.1)
    sample, ref = NS(h1=9.0, h2=11.0), NS(r=10.0, r_dot=0.0, r_ddot=0.0)
    for u_t, edge in ((50.0, gains.u_max_v), (-5.0, gains.u_min_v)):
        state = spec.bumpless(P, sample, ref, u_t)
        _, _, internals = spec.step(sample, ref, state, P)
        assert abs(internals["u_raw"] - edge) <= 1e-9  # the integrator sits at the limit, not beyond


def test_laws_without_state_or_integrator_need_no_bumpless_init():
    for gains in (IBCGains(ki_per_s2=0.0), PIDGains(ki_v_per_cm_s=0.0)):
        spec = get(gains.law_name())
        P = spec.prepare(gains, MODEL, 0.1)
        sample, ref = NS(h1=9.0, h2=11.0), NS(r=10.0, r_dot=0.0, r_ddot=0.0)
        assert spec.bumpless(P, sample, ref, 5.0) == spec.init(P, sample)


# -- kill -9 and restart of the IBC controller, realtime, real processes ---------------------------

RIG = "nominal"
AGENTS = {"plant": "plant", "controller": "controller", "scheduler": "scheduler", "metrics": "metrics"}
# A held 4 cm plateau, the controller's model the Table-1 plant (the true one is paper-fit), h1
# starting 0.5 cm low: from ~8 s on the integral carries 2.5-3.5 V of the command. In simulation,
# killed at sample 80 (u = 7.7 V) and restarted G samples later with the pump held at 0 meanwhile,
# a zero-state law would command 2.5 V less for G <= 20, 2.3 V less for G = 40, 1.4 V for G = 80
# (the restart here takes 10-20 samples); killed at sample 200, 3.3 V against 0 V.
OVERRIDES = ["mode=realtime", "duration_s=1000", 'rigs.0.agents.controller.law="ibc"', 'model.preset="table1"',
             "reference.points=[[0.0, 4.0], [1000.0, 4.0]]", "initial.h1_cm=3.5", "initial.h2_cm=1.57",
             'rigs.0.agents.plant.wait_for=["controller", "scheduler", "metrics"]']


def test_kill9_ibc_controller_restarts_bumpless(tmp_path):
    lab = RigProcs(REPO / "deploy" / "paper-nominal.toml", RIG, AGENTS, OVERRIDES, tmp_path)
    obs = lab.start_all(observer=True)
    try:
        assert wait_for(lambda: any(p.seq >= 80 for p, _ in obs.decoded(Stream.PUMP)), timeout_s=90), \
            {n: lab.log(n)[-2000:] for n in lab.procs}
        lab.kill9("controller")
        k0 = max(lv.seq for lv, _ in obs.decoded(Stream.LEVELS))
        assert wait_for(lambda: any(lv.seq >= k0 + 5 for lv, _ in obs.decoded(Stream.LEVELS)), timeout_s=20)
        before = max((p for p, _ in obs.decoded(Stream.PUMP)), key=lambda p: p.seq)  # the last one it sent
        k_kill = before.seq
        lab.start("controller")
        assert wait_for(lambda: any(p.seq > k_kill for p, _ in obs.decoded(Stream.PUMP)), timeout_s=60), \
            lab.log("controller")[-3000:]
        first = min((p for p, _ in obs.decoded(Stream.PUMP) if p.seq > k_kill), key=lambda p: p.seq)
        lv = next(lv for lv, _ in obs.decoded(Stream.LEVELS) if lv.seq == first.seq)
        ref = next(r for r, _ in obs.decoded(Stream.REFERENCE) if r.seq == first.seq)
    finally:
        obs.close()
        lab.stop_all()
    # What a controller restarted with a zeroed integral would have commanded on the same sample.
    scen = load_scenario("paper-nominal", ['model.preset="table1"'])
    spec = get("ibc")
    P = spec.prepare(IBCGains(), coefficients(scen.model_params()), 0.1)
    u_cold = float(spec.step(lv, ref, spec.init(P, lv), P)[0])
    print(f"kill at sample {k_kill}: u = {before.u:.3f} V; restart at sample {first.seq} "
          f"({first.seq - k_kill} samples later): bumpless u = {first.u:.3f} V, zero-state u would be {u_cold:.3f} V")
    assert lv.u_cmd_last == pytest.approx(before.u, abs=1e-12)  # the plant kept the last valid command
    assert abs(first.u - before.u) <= 0.2
    assert abs(u_cold - before.u) > 1.0  # the plateau does carry an integral: the test can tell
    assert any("controller.bumpless" in line for line in lab.log("controller").splitlines())
