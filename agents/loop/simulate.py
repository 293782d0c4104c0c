"""The in-process closed loop: plant, scheduler, one control law and the metrics kernel in one
process, with the exact step order the distributed agents reproduce bit for bit.

Step order (``N = scenario.n_samples``, ``Ts = scenario.ts_s``; the distributed agents of the lab
follow it exactly, so a lockstep run over Zenoh gives the same trace as this one, bit for bit)::

    h1, h2 = scenario.initial                       # cm
    P      = law.prepare(gains, coefficients(scenario.model_params()), Ts)   # the controller's MODEL
    state  = law.init(P, levels_0)
    for k in 0 .. N-1:
        t_k      = k * Ts                           # a product, never an accumulated sum
        levels_k = (t_k, m(h1), m(h2))              # what the plant publishes: the readings, see below
        ref_k    = reference(t_k, table)            # agents.kernels.reference
        dist_k   = disturbance(t_k, events)         # held over [t_k, t_k+1)
        u_k, state, internals_k = law.step(levels_k, ref_k, state, P)
        safety.command(u_k, t_k)                    # the plant side's Safety kernel ([safety] limits):
        u_applied, _ = safety.output(t_k, m1, m2)   # clamp, non-finite -> 0 V, overflow interlock
        h1, h2 = plant.step(h1, h2, u_applied, dist_k.q_in, dist_k.outlet1_scale,
                            coefficients(scenario.plant_params()), Ts, scenario.substeps)  # the TRUE plant
        # (the last three lines are agents.loop.step.step, which the lock-step plant agent runs too)
    # the plant publishes its last sample N at t_N = N * Ts

m(h) is the sensor reading (``[sensors]`` of the scenario, :mod:`agents.kernels.plant.sensors`): h itself
by default, else h + seeded noise row k, quantised. The plant integrates the true levels; the law
and the metrics see the readings. The result (:class:`agents.core.result.Result`) has both: the
readings as ``h1_cm``, ``h2_cm``, the true levels as ``h1_true_cm``, ``h2_true_cm``; the law's
command u_k as ``u_cmd_v`` and the voltage applied as ``u_applied_v``.

The metrics kernel sees ``(t_k, h1_k, h2_k, r_k, u_applied_k)`` for k = 0..N-1 (the readings and
the voltage the pump got, as the metrics agent sees them in ``Levels``) (fed once, after the loop,
as array chunks: the kernel is chunk-invariant, so this equals feeding it sample by sample).

Speed. :func:`simulate` runs one experiment on plain Python floats: r, ṙ, r̈, q_in and the outlet
scale are precomputed for every sample with numpy (the same IEEE operations as the scalar kernels,
hence the same bits, see tests/test_simulate.py), the loop binds everything to locals, hands the law
two small reusable objects (the law only reads their attributes) and writes the trace into
preallocated lists. It is the float specialisation of the batch engine (:mod:`agents.loop.batch`,
B variants at once on numpy arrays along the batch axis: plant and model parameters, gains,
initial levels, sensors, a controller delay, disturbance amplitudes): the same step
(:func:`agents.loop.step.step`), inputs (:mod:`agents.loop.inputs`) and result type, so variant i of
a batch equals the single run of that variant, bit for bit, for every law built from + - * / and √
(IEEE-exact in both numpy and ``math``: bc, ibc, pid, constant). ntsmc and ntsmc-smooth use
fractional powers, and numpy's vectorised ``power`` differs from libm's ``pow`` (Python's ``**``)
by up to 1 ulp on this build (AVX-512); the sliding mode amplifies that through its switching
(≈1e-4 cm on h1 after 300 s), so their batches match single runs closely, not bitwise. The single
run is the reference: the distributed agents work on floats too.

CLI: ``twotank simulate SCENARIO [-c NAME | -c path/to/law.py[:attr]]... [--set KEY=VALUE]... [--out DIR]``
(see :func:`cli` and ``twotank simulate --help``). Outputs: ``DIR/summary.json``
(:mod:`agents.core.summary`) and one trace per run, ``DIR/<rig>.npz`` (:func:`save_trace`).
"""

from __future__ import annotations

import argparse
import sys
import time
from operator import itemgetter
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import agents.kernels.laws as registry
from agents.core.config import ConfigError, read_toml
from agents.core.limits import PUMP_MAX_V, PUMP_MIN_V, SafetyLimits
from agents.core.paths import output_dir
from agents.core.result import Result, load_trace, save_trace  # noqa: F401 (load_trace: this module's API too)
from agents.core.summary import build_run_entry, default_out_dir, format_table, write_summary
from agents.kernels.laws.base import LawError, first_state, guarded
from agents.kernels.metrics import MetricsKernel
from agents.kernels.plant import model as plant_model
from agents.kernels.plant.safety import Safety, rules_of
from agents.loop.inputs import (LevelsSample, ReferenceSample, law_spec, readings,  # noqa: F401 (this module's API too)
                                schedule)
from agents.loop.scenario import SCENARIO_DIR, Scenario, find, load_scenario
from agents.loop.step import step as closed_step

#: Pump limits the plant side enforces whatever the law commands, V (agents.core.limits).
U_MIN_V, U_MAX_V = PUMP_MIN_V, PUMP_MAX_V

#: The paper's comparison: what ``twotank simulate`` runs when no --controller is given.
DEFAULT_LAWS = ("ntsmc", "bc", "ibc")


# ---------------------------------------------------------------------------------------------
# Metrics.


def compute_metrics(scenario: Scenario, t, h1, h2, r, u):
    """The run's ``twotank_msgs.Metrics`` from samples k = 0..N-1 (1-D arrays, lab units)."""
    kern = MetricsKernel.from_scenario(scenario)
    kern.update(t, h1, h2, r, u)
    return kern.snapshot(**_final_stamp(t))


def _final_stamp(t) -> dict[str, Any]:
    """The stamp of a run's final Metrics: the last sample fed (k = N-1), final."""
    return {"t": float(t[-1]) if len(t) else 0.0, "seq": max(len(t) - 1, 0), "final": True}


# ---------------------------------------------------------------------------------------------
# One run on plain floats.


def simulate(scenario: Scenario, law_cfg, *, metrics: bool = True, safety: SafetyLimits | None = None) -> Result:
    """Run ``scenario`` in closed loop with the law of gains struct ``law_cfg`` (one of the
    registry's LawConfig structs), on plain floats, in the documented step order, through the
    plant side's safety kernel with the limits ``safety`` (a deploy file's ``[safety]``; default
    its defaults): the step of :mod:`agents.loop.step`, which the lock-step plant agent runs too.
    Returns the :class:`agents.core.result.Result` with every field; its metrics are those of the
    readings and the voltage applied (as the metrics agent computes them). A law that raises:
    :class:`agents.kernels.laws.base.LawError` naming the law and the sample."""
    spec = law_spec(law_cfg)
    sch = schedule(scenario)
    n, ts, sub = scenario.n_samples, float(scenario.ts_s), int(scenario.substeps)
    P = spec.prepare(law_cfg, plant_model.coefficients(scenario.model_params()), ts)
    k_true = plant_model.coefficients(scenario.plant_params())

    h1, h2 = float(scenario.initial.h1_cm), float(scenario.initial.h2_cm)
    # the readings (what the plant side publishes, the law sees and the trace keeps): the true
    # levels, or with [sensors] gain·level + offset + seeded noise, quantised (agents.kernels.plant.sensors)
    noisy, E1, E2, ro, read = readings(scenario, n)
    m1, m2 = read(ro, h1, h2, E1[0], E2[0]) if noisy else (h1, h2)
    smp, ref = LevelsSample(0.0, 0, m1, m2), ReferenceSample()
    T, R, RD, RDD, Q, O = sch.lists()
    H1, H2 = [m1] * (n + 1), [m2] * (n + 1)
    HT1, HT2 = ([h1] * (n + 1), [h2] * (n + 1)) if noisy else (H1, H2)  # the true levels
    U: list[float] = [0.0] * n
    UA: list[float] = [0.0] * n
    I: list[Any] = [None] * n
    guard = Safety(rules_of(safety or SafetyLimits(), ts))

    # The loop: every name it uses is a local (no global or attribute lookups but the slots).
    # A law that raises: LawError naming it and the sample (guarded).
    law_step, one_step = guarded(spec.name, spec.step), closed_step
    t0 = time.perf_counter()
    state = first_state(spec, P, smp)
    for k in range(n):
        tk = T[k]
        smp.t = tk
        smp.seq = k
        smp.h1 = m1
        smp.h2 = m2
        ref.t = tk
        ref.seq = k
        ref.r = R[k]
        ref.r_dot = RD[k]
        ref.r_ddot = RDD[k]
        U[k], state, I[k], h1, h2, UA[k] = one_step(law_step, P, state, smp, ref, guard, h1, h2, Q[k], O[k],
                                                    k_true, ts, sub)
        if noisy:
            m1, m2 = read(ro, h1, h2, E1[k + 1], E2[k + 1])
            HT1[k + 1] = h1
            HT2[k + 1] = h2
        else:
            m1, m2 = h1, h2
        H1[k + 1] = m1
        H2[k + 1] = m2
    wall = time.perf_counter() - t0
    return _result(scenario, spec.name, sch, (H1, H2, HT1, HT2, U, UA), I, wall, metrics)


def _result(scenario: Scenario, law: str, sch, lists, I: list, wall: float, metrics: bool) -> Result:
    """The Result of a float run from its per-sample lists (readings, true levels, commands,
    voltages applied) and the schedule's inputs."""
    n = scenario.n_samples
    H1, H2, U, UA = (np.array(lists[i], dtype=np.float64) for i in (0, 1, 4, 5))
    # without [sensors] the readings are the true levels: one array for both
    HT1, HT2 = (H1, H2) if lists[2] is lists[0] else (np.array(lists[2]), np.array(lists[3]))
    res = Result(scenario=scenario.name, law=law, t_s=sch.t, seq=np.arange(n + 1, dtype=np.int64),
                 h1_cm=H1, h2_cm=H2, h1_true_cm=HT1, h2_true_cm=HT2, r_cm=sch.r, r_dot_cm_s=sch.r_dot,
                 r_ddot_cm_s2=sch.r_ddot, u_cmd_v=U, u_applied_v=UA, q_in_cm3_s=sch.q_in[:n],
                 outlet1_scale=sch.outlet1[:n], internals=_stack_internals(I), wall_s=wall,
                 ts_s=float(scenario.ts_s))
    if metrics:
        res.metrics = compute_metrics(scenario, res.t_s[:n], res.h1_cm[:n], res.h2_cm[:n], res.r_cm[:n],
                                      res.u_applied_v)
    return res


def _stack_internals(records: list) -> dict[str, np.ndarray]:
    """Per-step internals mappings (each a fresh dict from the law) → one array per name."""
    if not records:
        return {}
    n = len(records)
    return {name: np.fromiter(map(itemgetter(name), records), dtype=np.float64, count=n) for name in records[0]}


# ---------------------------------------------------------------------------------------------
# `twotank simulate`.

_SET_HELP = """\
--set KEY=VALUE (repeatable) overrides a field of the scenario file by its dotted name, before the
file is decoded, so a misspelled or badly typed field fails naming it:
  --set duration_s=5000             --set ts_s=0.05          --set initial.h1_cm=6
  --set plant.Kp_scale=0.9          --set model.s1_scale=1.1  --set disturbances.0.q_cm3_s=20
  --set controllers.bc.k1_per_s=0.05  (one law's gains: the scenario's [controllers.bc] table)
  --set controller.FIELD=VALUE      (shorthand: FIELD of every selected law that has it, e.g.
                                     --set controller.u_v=6 with --controller constant; an error
                                     if no selected law has FIELD)
VALUE is a TOML literal (5, 0.1, true, "text", [1, 2]); bare text is taken as a string."""


def _epilog() -> str:
    reg = registry
    scen = ", ".join(sorted(f.stem for f in SCENARIO_DIR.glob("*.toml"))) or "(none)"
    laws = []
    for name in reg.names():
        try:
            spec = reg.get(name)
            g = spec.gains()
        except ValueError as e:  # a registered law of another package that does not import: said, not fatal
            laws.append(f"  {name}: {e}")
            continue
        fields = ", ".join(f"{f}={getattr(g, f)!r}" for f in spec.gains.__struct_fields__)
        laws.append(f"  {name}: {fields}")
    return "\n".join([
        f"scenarios (deploy/scenarios/, or give a path to a .toml): {scen}",
        "",
        f"laws (--controller, repeatable; default: the scenario's `laws`, else {' '.join(DEFAULT_LAWS)}, the paper's comparison):",
        "a registered name, or a law in a file (-c path/to/my_pi.py, -c my_pi.py:MyPI: a value ending in .py or",
        "holding / is a file; docs/laws.md), the registered ones with their gains and defaults:",
        *laws,
        "",
        _SET_HELP,
        "",
        "outputs, in --out DIR (default runs/<scenario>-<YYYYmmdd-HHMMSS>/):",
        "  summary.json   the figures of every run (agents/core/summary.py documents the shape)",
        "  <rig>.npz      one trace per run (rig = the law's name; agents/core/result.py documents it):",
        "                 t_s, seq, h1_cm, h2_cm (the readings), h1_true_cm, h2_true_cm, r_cm, r_dot_cm_s,",
        "                 r_ddot_cm_s2 (N+1 samples); u_cmd_v (the law's command), u_applied_v (the voltage",
        "                 applied), q_in_cm3_s, outlet1_scale (N: held over [t_k, t_k+1)); internal.<name> (N)",
        "The comparison table (criteria x laws, the shape of the paper's Table 2) goes to stdout.",
    ])


def route_overrides(items: Sequence[str], laws: Sequence[Any]) -> list[str]:
    """Scenario overrides from ``--set`` items: ``controller.FIELD=V`` becomes
    ``controllers.<law>.FIELD=V`` for each selected law (a registered name or a LawSpec) whose gains
    have FIELD (ConfigError naming FIELD and the laws' fields if none has it); every other item is
    kept as it is."""
    specs = [law if isinstance(law, registry.LawSpec) else registry.get(law) for law in laws]
    out: list[str] = []
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not key.startswith("controller."):
            out.append(item)
            continue
        fld = key[len("controller."):]
        if not sep or not fld or "." in fld:
            raise ConfigError(f"--set {item!r}: expected controller.FIELD=VALUE")
        targets = [s.name for s in specs if fld in s.gains.__struct_fields__]
        if not targets:
            have = "; ".join(f"{s.name}: {', '.join(s.gains.__struct_fields__)}" for s in specs)
            raise ConfigError(f"--set {item!r}: no selected law has a field {fld!r} (fields: {have})")
        out.extend(f"controllers.{law}.{fld}={value}" for law in targets)
    return out


def run_comparison(scenario: Scenario, laws: Sequence[Any], out_dir: str | Path | None,
                   *, log=print) -> tuple[Path | None, dict[str, Any], list[Result]]:
    """Simulate ``scenario`` under each law (a registered name or a LawSpec; its scenario gains),
    write DIR/summary.json and one DIR/<rig>.npz per run (when ``out_dir`` is not None); return
    (dir, summary document, results). A law that raises (:class:`LawError`): its run's entry has
    ``status`` "law_error" and the ``error``, no trace, and the other laws still run."""
    results, entries = [], []
    for law in laws:
        name = law.name if isinstance(law, registry.LawSpec) else law
        t0 = time.perf_counter()
        try:
            res = simulate(scenario, scenario.gains(law))
        except LawError as e:
            entries.append(build_run_entry(name, name, e.h1_cm, e.h2_cm, {}, status="law_error", error=str(e),
                                           wall_s=time.perf_counter() - t0))
            continue
        res.rig = name
        wall = time.perf_counter() - t0
        results.append(res)
        entries.append(build_run_entry(name, name, res.final_h1_cm, res.final_h2_cm, res.metrics,
                                       wall_s=wall, loop_real_time_factor=res.real_time_factor, status="completed"))
    summary = {"scenario": scenario.name, "runs": entries}
    out = None
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for res in results:
            save_trace(out / f"{res.law}.npz", res)
        write_summary(out, scenario.name, entries, duration_s=scenario.duration_s, ts_s=scenario.ts_s,
                      substeps=scenario.substeps, source="twotank simulate")
    return out, summary, results


def selected_laws(scenario: str | Path, given: Sequence[str] | None) -> list[Any]:
    """The LawSpecs ``twotank simulate`` runs: the ``-c`` values (names, or law files relative to
    the working directory), else the scenario file's ``laws`` (files relative to it), else the
    paper's three. ConfigError naming a law given twice (by its name)."""
    if given:
        refs = [registry.parse_ref(c) for c in given]
        base = None
    else:  # the scenario's own laws (an open-loop experiment names its law), else the paper's three
        path = find(scenario)
        named = read_toml(path).get("laws")
        refs = list(named) if isinstance(named, list) and named else list(DEFAULT_LAWS)
        base = path.parent
    specs = [registry.resolve(r, base) for r in refs]
    names = [s.name for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"--controller {dup[0]!r} given more than once")
    return specs


def cli(argv: list[str]) -> int:
    """``twotank simulate``: see ``twotank simulate --help``."""
    ap = argparse.ArgumentParser(
        prog="twotank simulate", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run a scenario's closed loop in one process for each selected control law "
                    "(controller sampled every ts_s, zero-order hold, plant by RK4), print the "
                    "comparison table and write summary.json plus one .npz trace per law.",
        epilog=_epilog())
    ap.add_argument("scenario", metavar="SCENARIO", help="a scenario name (deploy/scenarios/NAME.toml) or a path to a .toml")
    ap.add_argument("--controller", "-c", action="append", metavar="NAME|FILE.py[:attr]", dest="laws",
                    help=f"a control law to run: a registered name or a law file (repeatable; default: the "
                         f"scenario's `laws`, else {' '.join(DEFAULT_LAWS)})")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                    help="override a scenario or controller field by its dotted name (repeatable; see below)")
    ap.add_argument("--out", metavar="DIR", help="output directory (default runs/<scenario>-<timestamp>/)")
    args = ap.parse_args(argv)

    try:
        specs = selected_laws(args.scenario, args.laws)
        scenario = load_scenario(args.scenario, route_overrides(args.overrides, specs), laws=specs)
        out = output_dir(args.out or default_out_dir(scenario.name), empty=True)  # as `twotank run`: before the work
        out, summary, results = run_comparison(scenario, specs, out)
    except (ConfigError, ValueError) as e:
        print(f"twotank simulate: error: {e}", file=sys.stderr)
        return 2
    print(format_table(summary))
    print()
    for res in results:
        print(f"{res.law}: {res.t_s[-1]:g} s simulated, loop {res.wall_s * 1e3:.1f} ms "
              f"({res.real_time_factor:,.0f}x real time)")
    failed = [r for r in summary["runs"] if r.get("status") == "law_error"]
    for r in failed:
        print(f"twotank simulate: error: {r['error']}: status law_error, no trace", file=sys.stderr)
    print(f"wrote {out / 'summary.json'}{''.join(f', {r.law}.npz' for r in results)} in {out}")
    return 1 if failed else 0
