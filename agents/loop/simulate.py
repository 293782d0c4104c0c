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
by default, else h + seeded noise row k, quantised. The plant integrates the true levels; the law,
the metrics and the trace see the readings.

The metrics kernel sees ``(t_k, h1_k, h2_k, r_k, u_applied_k)`` for k = 0..N-1 (the voltage the
pump got, as the metrics agent sees it in ``Levels.u_applied``) (fed once, after the loop, as
array chunks: the kernel is chunk-invariant, so this equals feeding it sample by sample).

Speed. :func:`simulate` runs one experiment on plain Python floats: r, ṙ, r̈, q_in and the outlet
scale are precomputed for every sample with numpy (the same IEEE operations as the scalar kernels,
hence the same bits, see tests/test_simulate.py), the loop binds everything to locals, hands the law
two small reusable objects (the law only reads their attributes) and writes the trace into
preallocated lists. :func:`simulate_batch` runs B variants (plant parameters, controller-model
parameters, gains, initial levels) at once on numpy arrays along the batch axis; laws and plant are
the same functions, so variant i of a batch equals the single run of that variant, bit for bit, for
every law built from + - * / and √ (IEEE-exact in both numpy and ``math``: bc, ibc, pid, constant).
ntsmc and ntsmc-smooth use fractional powers, and numpy's vectorised ``power`` differs from libm's
``pow`` (Python's ``**``) by up to 1 ulp on this build (AVX-512); the sliding mode amplifies that
through its switching (≈1e-4 cm on h1 after 300 s), so their batches match single runs closely,
not bitwise. The single run is the reference: the distributed agents work on floats too.

CLI: ``twotank simulate SCENARIO [-c NAME | -c path/to/law.py[:attr]]... [--set KEY=VALUE]... [--out DIR]``
(see :func:`cli` and ``twotank simulate --help``). Outputs: ``DIR/summary.json``
(:mod:`agents.core.summary`) and one trace per run, ``DIR/<rig>.npz`` (:func:`save_trace`).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import Any, Mapping, Sequence

import msgspec
import numpy as np

import agents.kernels.laws as registry
from agents.core.config import ConfigError, read_toml
from agents.core.limits import PUMP_MAX_V, PUMP_MIN_V, SafetyLimits
from agents.core.paths import output_dir
from agents.loop.step import step as closed_step
from agents.kernels.metrics import MetricsBatch, MetricsKernel
from agents.kernels.plant import model as plant_model
from agents.kernels.plant import sensors
from agents.kernels.plant.safety import Safety, SafetyBatch, rules_of
from agents.loop.scenario import SCENARIO_DIR, Inflow, Outlet, Scenario, find, load_scenario
from agents.kernels import reference as sched
from agents.core.summary import build_run_entry, default_out_dir, format_table, write_summary
from agents.core.trace import RunResult, load_trace, save_trace  # noqa: F401 (load_trace: this module's API too)

#: Pump limits the plant side enforces whatever the law commands, V (agents.core.limits).
U_MIN_V, U_MAX_V = PUMP_MIN_V, PUMP_MAX_V

#: Values (samples × variants) buffered per signal before a batch feeds its metrics kernels.
METRICS_CHUNK_VALUES = 2_000_000

#: The paper's comparison: what ``twotank simulate`` runs when no --controller is given.
DEFAULT_LAWS = ("ntsmc", "bc", "ibc")


# ---------------------------------------------------------------------------------------------
# What the law reads: small reusable objects with the attributes of the bus messages.


class LevelsSample:
    """A plant sample as the law sees it (the fields of ``twotank_msgs.Levels`` it may read):
    t (s), seq, h1, h2 (cm; floats, or arrays of shape (B,) in a batch)."""

    __slots__ = ("t", "seq", "h1", "h2")

    def __init__(self, t=0.0, seq=0, h1=0.0, h2=0.0):
        self.t, self.seq, self.h1, self.h2 = t, seq, h1, h2


class ReferenceSample:
    """The reference as the law sees it (fields of ``twotank_msgs.Reference``): t (s), seq,
    r (cm), r_dot (cm/s), r_ddot (cm/s²)."""

    __slots__ = ("t", "seq", "r", "r_dot", "r_ddot")

    def __init__(self, t=0.0, seq=0, r=0.0, r_dot=0.0, r_ddot=0.0):
        self.t, self.seq, self.r, self.r_dot, self.r_ddot = t, seq, r, r_dot, r_ddot


# ---------------------------------------------------------------------------------------------
# Schedules: the scheduler kernel evaluated at every sample time, vectorised.


@dataclass(frozen=True)
class Schedule:
    """Per-sample inputs of a run (arrays of N+1 samples, k = 0..N): t_k = k·Ts (s), r, ṙ, r̈
    (cm, cm/s, cm/s²), q_in (cm³/s into tank 2), outlet1 (factor on tank 1's outlet)."""

    t: np.ndarray
    r: np.ndarray
    r_dot: np.ndarray
    r_ddot: np.ndarray
    q_in: np.ndarray
    outlet1: np.ndarray

    def lists(self) -> tuple[list, list, list, list, list, list]:
        """t, r, ṙ, r̈, q_in, outlet1 as lists of Python floats (what a loop indexes sample by sample:
        a list item is the fastest to read, and the same value as the array's)."""
        return (self.t.tolist(), self.r.tolist(), self.r_dot.tolist(), self.r_ddot.tolist(),
                self.q_in.tolist(), self.outlet1.tolist())


def sample_times(n_samples: int, ts_s: float) -> np.ndarray:
    """t_k = k·Ts for k = 0..n (s): each a product k·Ts, exactly what the plant stamps (seq·Ts)."""
    return np.arange(n_samples + 1, dtype=np.float64) * ts_s


def reference_arrays(t: np.ndarray, tab: sched.ProfileTable):
    """(r, ṙ, r̈) of :func:`agents.kernels.reference.reference` at every time of ``t``, with the same
    floating-point operations (so the same bits): bisect_right ↔ searchsorted(side="right")."""
    ts = np.asarray(tab.ts, dtype=np.float64)
    rs = np.asarray(tab.rs, dtype=np.float64)
    i = np.searchsorted(ts, t, side="right")
    r = np.where(i == 0, rs[0], rs[-1])
    r_dot = np.zeros_like(t)
    mid = (i > 0) & (i < len(ts))
    if mid.any():
        j = i[mid]
        t0, t1, r0, r1 = ts[j - 1], ts[j], rs[j - 1], rs[j]
        slope = (r1 - r0) / (t1 - t0)
        r[mid] = r0 + slope * (t[mid] - t0)
        r_dot[mid] = slope
    return r, r_dot, np.zeros_like(t)


def disturbance_arrays(t: np.ndarray, events) -> tuple[np.ndarray, np.ndarray]:
    """(q_in, outlet1_scale) of :func:`agents.kernels.reference.disturbance` at every time of ``t``:
    inflows summed and outlet scales multiplied in event order, active over [start, end)."""
    q = np.zeros_like(t)
    scale = np.ones_like(t)
    for ev in events:
        active = (ev.t_start_s <= t) & (t < ev.t_end_s)
        if type(ev) is Inflow:
            q = np.where(active, q + ev.q_cm3_s, q)
        elif type(ev) is Outlet:
            scale = np.where(active, scale * ev.scale, scale)
    return q, scale


def schedule(scenario: Scenario) -> Schedule:
    """The scenario's per-sample inputs for k = 0..N."""
    t = sample_times(scenario.n_samples, scenario.ts_s)
    r, r_dot, r_ddot = reference_arrays(t, sched.table(scenario.reference))
    q, o = disturbance_arrays(t, scenario.disturbances)
    return Schedule(t, r, r_dot, r_ddot, q, o)


# ---------------------------------------------------------------------------------------------
# Laws and metrics: thin adapters over the registry and the metrics kernel.


def law_spec(law_cfg):
    """The registry's LawSpec of a gains struct (its ``law`` tag names the law)."""
    return registry.spec_of(law_cfg)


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


def _readings(scenario, n: int):
    """(noisy, E1, E2, quantum_cm, measure): whether ``[sensors]`` adds noise, and then the seeded
    noise of h1 and h2 for samples 0..n (cm, lists) and the measuring function
    (agents.kernels.plant.sensors); the same rows for the float and the batch loop."""
    if not sensors.active(scenario.sensors):
        return False, None, None, 0.0, None
    E = sensors.noise_table(scenario.sensors, n + 1)
    return True, E[:, 0].tolist(), E[:, 1].tolist(), float(scenario.sensors.quantum_cm), sensors.measure


def simulate(scenario: Scenario, law_cfg, *, metrics: bool = True, safety: SafetyLimits | None = None) -> RunResult:
    """Run ``scenario`` in closed loop with the law of gains struct ``law_cfg`` (one of the
    registry's LawConfig structs), on plain floats, in the documented step order, through the
    plant side's safety kernel with the limits ``safety`` (a deploy file's ``[safety]``; default
    its defaults): the step of :mod:`agents.loop.step`, which the lock-step plant agent runs too.
    Metrics are those of the voltage applied (as the metrics agent computes them)."""
    spec = law_spec(law_cfg)
    sch = schedule(scenario)
    n, ts, sub = scenario.n_samples, float(scenario.ts_s), int(scenario.substeps)
    P = spec.prepare(law_cfg, plant_model.coefficients(scenario.model_params()), ts)
    k_true = plant_model.coefficients(scenario.plant_params())

    h1, h2 = float(scenario.initial.h1_cm), float(scenario.initial.h2_cm)
    # the readings (what the plant side publishes, the law sees and the trace keeps): the true
    # levels, or with [sensors] the true levels + seeded noise, quantised (agents.kernels.plant.sensors)
    noisy, E1, E2, qc, measure = _readings(scenario, n)
    m1, m2 = (measure(h1, E1[0], qc), measure(h2, E2[0], qc)) if noisy else (h1, h2)
    smp, ref = LevelsSample(0.0, 0, m1, m2), ReferenceSample()
    T, R, RD, RDD, Q, O = sch.lists()
    H1, H2 = [m1] * (n + 1), [m2] * (n + 1)
    U: list[float] = [0.0] * n
    UA: list[float] = [0.0] * n
    I: list[Any] = [None] * n
    guard = Safety(rules_of(safety or SafetyLimits(), ts))

    # The loop: every name it uses is a local (no global or attribute lookups but the slots).
    law_step, one_step = spec.step, closed_step
    t0 = time.perf_counter()
    state = spec.init(P, smp)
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
            m1, m2 = measure(h1, E1[k + 1], qc), measure(h2, E2[k + 1], qc)
        else:
            m1, m2 = h1, h2
        H1[k + 1] = m1
        H2[k + 1] = m2
    wall = time.perf_counter() - t0

    res = RunResult(
        scenario=scenario.name, law=spec.name, t=sch.t, h1=np.array(H1), h2=np.array(H2),
        r=sch.r, u=np.array(U, dtype=np.float64), internals=_stack_internals(I), wall_s=wall,
        u_applied=np.array(UA, dtype=np.float64))
    if metrics:
        res.metrics = compute_metrics(scenario, res.t[:n], res.h1[:n], res.h2[:n], res.r[:n], res.u_applied)
    return res


def _stack_internals(records: list) -> dict[str, np.ndarray]:
    """Per-step internals mappings (each a fresh dict from the law) → one array per name."""
    if not records:
        return {}
    n = len(records)
    return {name: np.fromiter(map(itemgetter(name), records), dtype=np.float64, count=n) for name in records[0]}


# ---------------------------------------------------------------------------------------------
# A batch of variants on numpy arrays.


@dataclass
class BatchResult:
    """B variants of one run. final_h1, final_h2: levels at t_N (cm), shape (B,); t, r: (N+1,).
    With ``trace=True``: h1, h2 of shape (N+1, B), u and u_applied of shape (N, B) and internals
    (N, B) per name; :meth:`run` gives variant i as a :class:`agents.core.trace.RunResult`.
    wall_s: the whole call (worker start-up included)."""

    scenario: str
    law: str
    n_variants: int
    final_h1: np.ndarray
    final_h2: np.ndarray
    t: np.ndarray
    r: np.ndarray
    h1: np.ndarray | None = None
    h2: np.ndarray | None = None
    u: np.ndarray | None = None
    internals: dict[str, np.ndarray] = field(default_factory=dict)
    metrics: list | None = None  # one twotank_msgs.Metrics per variant (metrics=True)
    wall_s: float = 0.0
    u_applied: np.ndarray | None = None  #: (N, B) V after the plant side's safety (trace=True)

    def run(self, i: int) -> RunResult:
        """Variant i as the RunResult :func:`simulate` gives for it (needs trace=True; its metrics
        when the batch computed them; wall_s is the whole batch's)."""
        if self.h1 is None:
            raise ValueError("BatchResult.run needs a batch simulated with trace=True")
        return RunResult(self.scenario, self.law, self.t, self.h1[:, i].copy(), self.h2[:, i].copy(),
                         self.r, self.u[:, i].copy(), {k: v[:, i].copy() for k, v in self.internals.items()},
                         metrics=self.metrics[i] if self.metrics else None, wall_s=self.wall_s,
                         u_applied=self.u_applied[:, i].copy())


def _columns(b_hint: int | None, groups: Mapping[str, Mapping[str, Any] | None],
             singles: Mapping[str, Any]) -> tuple[int, dict[str, dict[str, np.ndarray]]]:
    """(B, {group: {field: float64 array (B,)}}) from the per-variant arguments of simulate_batch
    (scalars broadcast; every sequence must have the same length B)."""
    sizes = {}
    for gname, group in {**groups, "initial": singles}.items():
        for f, v in (group or {}).items():
            if v is not None and np.ndim(v) > 0:
                sizes[f"{gname}.{f}"] = len(v)
    if len(set(sizes.values())) > 1:
        raise ValueError(f"simulate_batch: per-variant sequences differ in length: {sizes}")
    b = next(iter(sizes.values())) if sizes else b_hint
    if b is None or b < 1:
        raise ValueError("simulate_batch: give n_variants or at least one per-variant sequence "
                         "(plant=, model=, gains=, h1_cm=, h2_cm=)")
    cols: dict[str, dict[str, np.ndarray]] = {}
    for gname, group in {**groups, "initial": singles}.items():
        cols[gname] = {f: np.array(np.broadcast_to(np.asarray(v, dtype=np.float64), (b,)))
                       for f, v in (group or {}).items() if v is not None}
    return b, cols


def _stack(items: list, what: str):
    """A list of NamedTuples (one per variant) → one NamedTuple whose fields that differ across the
    variants are float64 arrays along the batch axis; fields equal in every variant stay scalars."""
    first = items[0]
    if not hasattr(first, "_fields"):
        raise TypeError(f"simulate_batch: {what} must be a NamedTuple to stack per-variant values, got {type(first).__name__}")
    out = []
    for name in first._fields:
        vals = [getattr(it, name) for it in items]
        v0 = vals[0]
        if all(v == v0 and type(v) is type(v0) for v in vals):
            out.append(v0)  # the same for every variant: kept a scalar (broadcasts, and is cheaper)
        elif all(type(v) in (float, int) for v in vals):
            out.append(np.array(vals, dtype=np.float64))
        else:
            raise TypeError(f"simulate_batch: {what}.{name} varies across variants but is not a number")
    return type(first)(*out)


def _replaced(base, cols: Mapping[str, np.ndarray], i: int):
    """``base`` (a msgspec Struct) with each field of ``cols`` set to its i-th value (validated)."""
    return msgspec.structs.replace(base, **{f: float(c[i]) for f, c in cols.items()})


def _check_fields(struct_type, cols: Mapping[str, Any], what: str):
    for f in cols:
        if f not in struct_type.__struct_fields__:
            raise ValueError(f"simulate_batch: {what} has no field {f!r} (fields: {', '.join(struct_type.__struct_fields__)})")


def variant_params(scenario: Scenario, law_cfg, spec, plant: Mapping[str, np.ndarray],
                   model: Mapping[str, np.ndarray], gains: Mapping[str, np.ndarray], b: int):
    """(the true plant's coefficients, the law's prepared parameters) of B variants: ``plant`` /
    ``model`` / ``gains`` map a PlantParams field (of the true plant / the controller's model) or
    a field of ``law_cfg`` to B values. Each variant's are computed exactly as a single run
    computes them (scalar code), then stacked along B: the same bits as the single runs; with
    nothing varied, the single run's own."""
    ts = float(scenario.ts_s)
    base_plant, base_model = scenario.plant_params(), scenario.model_params()
    if plant:
        k_true = _stack([plant_model.coefficients(_replaced(base_plant, plant, i)) for i in range(b)], "Coeffs")
    else:
        k_true = plant_model.coefficients(base_plant)
    if model or gains:
        P = _stack([spec.prepare(_replaced(law_cfg, gains, i), plant_model.coefficients(_replaced(base_model, model, i)), ts)
                    for i in range(b)], "prepared law params")
    else:
        P = spec.prepare(law_cfg, plant_model.coefficients(base_model), ts)
    return k_true, P


def command_range(law_cfg, gains: Mapping[str, np.ndarray]) -> tuple[float, float]:
    """The range (V) every variant's law keeps its finite commands in: its gains' [u_min_v,
    u_max_v] (a registry law clamps to them: the step contract of :mod:`agents.kernels.laws`), the
    widest over the variants where ``gains`` varies them. For SafetyBatch's fast path."""
    lo = float(np.min(gains["u_min_v"])) if "u_min_v" in gains else float(law_cfg.u_min_v)
    hi = float(np.max(gains["u_max_v"])) if "u_max_v" in gains else float(law_cfg.u_max_v)
    return lo, hi


def _batch_block(scenario: Scenario, law_cfg, cols: dict[str, dict[str, np.ndarray]], b: int,
                 trace: bool, metrics: bool) -> dict[str, Any]:
    """The closed loop of B variants in the documented step order (one block, numpy along B)."""
    spec = law_spec(law_cfg)
    sch = schedule(scenario)
    n, ts, sub = scenario.n_samples, float(scenario.ts_s), int(scenario.substeps)
    k_true, P = variant_params(scenario, law_cfg, spec, cols["plant"], cols["model"], cols["gains"], b)
    init = cols["initial"]
    h1 = init["h1_cm"] if "h1_cm" in init else np.full(b, float(scenario.initial.h1_cm))
    h2 = init["h2_cm"] if "h2_cm" in init else np.full(b, float(scenario.initial.h2_cm))

    # readings as in simulate(): the same noise rows for every variant (common random numbers)
    noisy, E1, E2, qc, measure = _readings(scenario, n)
    m1, m2 = (measure(h1, E1[0], qc), measure(h2, E2[0], qc)) if noisy else (h1, h2)
    smp, ref = LevelsSample(0.0, 0, m1, m2), ReferenceSample()
    T, R, RD, RDD, Q, O = sch.lists()
    if trace:
        H1, H2, U, UA = np.empty((n + 1, b)), np.empty((n + 1, b)), np.empty((n, b)), np.empty((n, b))
        H1[0], H2[0] = m1, m2
        I: list[Any] = [None] * n
    if metrics:  # streamed to one kernel per variant in chunks of c samples (chunk-invariant figures)
        mb = MetricsBatch.from_scenario(b, scenario)
        c = max(1, min(n, METRICS_CHUNK_VALUES // b))
        C1, C2, CU = np.empty((c, b)), np.empty((c, b)), np.empty((c, b))
        j = k0 = 0
    law_step, one_step = spec.step, closed_step
    guard = SafetyBatch(rules_of(SafetyLimits(), ts), b, command_range(law_cfg, cols["gains"]))
    t0 = time.perf_counter()
    state = spec.init(P, smp)
    for k in range(n):
        smp.t = ref.t = T[k]
        smp.seq = ref.seq = k
        smp.h1, smp.h2 = m1, m2
        ref.r, ref.r_dot, ref.r_ddot = R[k], RD[k], RDD[k]
        u, state, internals, h1, h2, ua = one_step(law_step, P, state, smp, ref, guard, h1, h2, Q[k], O[k],
                                                   k_true, ts, sub)
        if metrics:
            C1[j], C2[j], CU[j] = m1, m2, ua
            j += 1
            if j == c:
                mb.update(sch.t[k0:k0 + j], C1[:j].T, C2[:j].T, sch.r[k0:k0 + j], CU[:j].T)
                k0, j = k0 + j, 0
        if noisy:
            m1, m2 = measure(h1, E1[k + 1], qc), measure(h2, E2[k + 1], qc)
        else:
            m1, m2 = h1, h2
        if trace:
            U[k], UA[k], H1[k + 1], H2[k + 1], I[k] = u, ua, m1, m2, internals
    if metrics and j:
        mb.update(sch.t[k0:k0 + j], C1[:j].T, C2[:j].T, sch.r[k0:k0 + j], CU[:j].T)
    out = {"final_h1": np.asarray(m1, dtype=np.float64), "final_h2": np.asarray(m2, dtype=np.float64),
           "wall_s": time.perf_counter() - t0, "law": spec.name}
    if trace:
        out.update(h1=H1, h2=H2, u=U, u_applied=UA, internals={
            name: np.stack([np.broadcast_to(d[name], (b,)) for d in I]) for name in (I[0] if I else ())})
    if metrics:
        out["metrics"] = mb.snapshot(**_final_stamp(sch.t[:n]))
    return out


def _slice_cols(cols, lo: int, hi: int):
    return {g: {f: c[lo:hi] for f, c in group.items()} for g, group in cols.items()}


def _run_blocks(scenario: Scenario, law_cfg, cols, b: int, trace: bool, metrics: bool,
                block: int) -> dict[str, Any]:
    """_batch_block over consecutive blocks of at most ``block`` variants, results concatenated."""
    parts = [_batch_block(scenario, law_cfg, _slice_cols(cols, lo, min(lo + block, b)), min(lo + block, b) - lo,
                          trace, metrics) for lo in range(0, b, block)]
    return _concat(parts)


def _concat(parts: list[dict[str, Any]]) -> dict[str, Any]:
    out = {"final_h1": np.concatenate([p["final_h1"] for p in parts]),
           "final_h2": np.concatenate([p["final_h2"] for p in parts]),
           "wall_s": sum(p["wall_s"] for p in parts), "law": parts[0]["law"]}
    if "metrics" in parts[0]:
        out["metrics"] = [m for p in parts for m in p["metrics"]]
    if "h1" in parts[0]:
        for key in ("h1", "h2", "u", "u_applied"):
            out[key] = np.concatenate([p[key] for p in parts], axis=1)
        out["internals"] = {name: np.concatenate([p["internals"][name] for p in parts], axis=1)
                            for name in parts[0]["internals"]}
    return out


def _worker(args):
    """One worker process of simulate_batch (spawned): its share of the variants, in blocks."""
    return _run_blocks(*args)


def simulate_batch(scenario: Scenario, law_cfg, *, plant: Mapping[str, Sequence[float]] | None = None,
                   model: Mapping[str, Sequence[float]] | None = None,
                   gains: Mapping[str, Sequence[float]] | None = None,
                   h1_cm: Sequence[float] | None = None, h2_cm: Sequence[float] | None = None,
                   n_variants: int | None = None, trace: bool = False, metrics: bool = False,
                   block: int = 2048, workers: int = 1) -> BatchResult:
    """Run B variants of ``scenario`` under one law, in the documented step order, numpy along B.

    plant / model: PlantParams field → B values for the true plant / the controller's model
    (replacing the scenario's, e.g. ``plant={"Kp_scale": np.linspace(0.8, 1.2, B)}``); gains: a
    field of ``law_cfg`` → B values; h1_cm, h2_cm: B initial levels (cm); scalars broadcast;
    ``n_variants``: B when nothing varies. Each variant's plant coefficients and law parameters are
    computed exactly as a single run computes them, then stacked, so variant i equals ``simulate``
    of that variant elementwise, bit for bit.

    block: variants per numpy pass (≈2k keeps the arrays in cache; the result does not depend on
    it). workers: processes (spawned) sharing the blocks; 1 runs in this process.
    trace=True keeps the full traces, (N+1, B) for h1, h2 and (N, B) for u, u_applied and each
    internal: 8·B·N·(4 + internals) bytes — 10,000 variants of a 1000 s run at 0.1 s need ~8 GB, so keep
    it for small batches; otherwise only the final levels are returned. metrics=True: one
    ``twotank_msgs.Metrics`` per variant (``BatchResult.metrics``), equal to the single run's, from
    the samples streamed in chunks (no full trace needed; costs ≈ 1 ms per variant per 1000 s run).
    """
    _check_fields(plant_model.PlantParams, plant or {}, "PlantParams (plant=)")
    _check_fields(plant_model.PlantParams, model or {}, "PlantParams (model=)")
    _check_fields(type(law_cfg), gains or {}, f"{type(law_cfg).__name__} (gains=)")
    b, cols = _columns(n_variants, {"plant": plant, "model": model, "gains": gains},
                       {"h1_cm": h1_cm, "h2_cm": h2_cm})
    if block < 1 or workers < 1:
        raise ValueError(f"simulate_batch: block and workers must be >= 1, got block={block}, workers={workers}")
    t0 = time.perf_counter()
    workers = min(workers, b)
    if workers == 1:
        out = _run_blocks(scenario, law_cfg, cols, b, trace, metrics, block)
    else:
        bounds = np.linspace(0, b, workers + 1).astype(int)
        jobs = [(scenario, law_cfg, _slice_cols(cols, lo, hi), int(hi - lo), trace, metrics, block)
                for lo, hi in zip(bounds[:-1], bounds[1:])]
        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            out = _concat(list(ex.map(_worker, jobs)))
    sch_t = sample_times(scenario.n_samples, scenario.ts_s)
    r = reference_arrays(sch_t, sched.table(scenario.reference))[0]
    res = BatchResult(scenario.name, out["law"], b, out["final_h1"], out["final_h2"], sch_t, r,
                      wall_s=time.perf_counter() - t0)
    if trace:
        res.h1, res.h2, res.u, res.internals = out["h1"], out["h2"], out["u"], out["internals"]
        res.u_applied = out["u_applied"]
    res.metrics = out.get("metrics")
    return res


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
        "  <rig>.npz      one trace per run (rig = the law's name): t, h1, h2, r (N+1 samples),",
        "                 u (N: u[k] held over [t_k, t_k+1)), internal.<name> (N) for each law internal",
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
                   *, log=print) -> tuple[Path | None, dict[str, Any], list[RunResult]]:
    """Simulate ``scenario`` under each law (a registered name or a LawSpec; its scenario gains),
    write DIR/summary.json and one DIR/<rig>.npz per run (when ``out_dir`` is not None); return
    (dir, summary document, results)."""
    results, entries = [], []
    for law in laws:
        name = law.name if isinstance(law, registry.LawSpec) else law
        t0 = time.perf_counter()
        res = simulate(scenario, scenario.gains(law))
        wall = time.perf_counter() - t0
        results.append(res)
        entries.append(build_run_entry(name, name, res.final_h1, res.final_h2, res.metrics,
                                       wall_s=wall, loop_real_time_factor=res.real_time_factor))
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
        print(f"{res.law}: {res.t[-1]:g} s simulated, loop {res.wall_s * 1e3:.1f} ms "
              f"({res.real_time_factor:,.0f}x real time)")
    print(f"wrote {out / 'summary.json'} and {', '.join(f'{r.law}.npz' for r in results)} in {out}")
    return 0
