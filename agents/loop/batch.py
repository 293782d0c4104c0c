"""The batch engine: B variants of one scenario under one law, numpy along B — what ``twotank sweep``
and ``twotank tune`` run (:func:`run_block`, one block of a plan) and what a script runs for many
variants at once (:func:`run`: blocks, worker processes). The float run
(:func:`agents.loop.simulate.simulate`) is its B = 1 specialisation on plain floats: the same step
(:func:`agents.loop.step.step`), the same inputs (:mod:`agents.loop.inputs`), the same result type
(:class:`agents.core.result.Result`), so variant i of a batch equals ``simulate`` of that variant,
field for field (bit for bit for every law built from + - * / and √: bc, ibc, pid, constant, …;
ntsmc's fractional powers differ by an ulp between numpy and libm, see :mod:`agents.loop.simulate`).

What a variant may differ in (``cols``, each optional, arrays of B values): ``plant`` / ``model``
(PlantParams fields of the true plant / of the controller's model), ``gains`` (fields of the law's
gains), ``initial`` (``h1_cm``, ``h2_cm``), ``sensors`` (``noise_std_cm``, ``quantum_cm``,
``offset1_cm``, ``offset2_cm``, ``gain1``, ``gain2``), ``delay`` (``samples``: the controller
sees the readings d samples late) and ``disturbances`` ((event index, ``q_cm3_s`` | ``scale``): amplitudes).

Step order (simulate's; what only a batch varies marked +; the law → safety → plant lines are
:func:`agents.loop.step.step`, with :class:`agents.kernels.plant.safety.SafetyBatch` under the
plant side's ``[safety]`` limits)::

    for k in 0 .. N-1:
        y_k   = g·h_k + o + σ·n_k, then q·round(y_k/q) if q > 0   (the readings: h1_cm, h2_cm)
        y'_k  = y_{max(k-d, 0)}                               + the controller sees d samples late
        u_k   = law.step((t_k, y'_k), ref_k, state, P)        (u_cmd_v)
        u_app = 0 if u_k is not finite or the interlock is on, else clip(u_k, u_min, u_max)   (u_applied_v)
        h_k+1 = plant.step(h_k, u_app, dist_k, ...)           (the TRUE plant: h1_true_cm, h2_true_cm)
    interlock: on when max(y1, y2) >= overflow_cm, off when both < overflow_release_cm
    (agents.kernels.plant.safety, rule 4, on the readings of sample k, as the plant agent applies it)

Sensor noise n_k: with ``seed=None`` the scenario's ``[sensors]`` stream (one seeded table, the
same rows for every variant: common random numbers, and the rows ``simulate`` and the sim plant
draw); with an integer ``seed`` each variant its own stream keyed by (seed, variant id) (a sweep:
the same for every law, a paired comparison; a scenario's ``[sensors]`` σ and quantum are the
defaults the ``sensors`` columns replace). Every operation is elementwise along B and each variant's
noise depends only on its key, so a variant's figures do not depend on the block it ran in, the
block size, the chunking or the worker.

Figures (``Result.columns``, each (B,) float64): every metric of
:class:`agents.kernels.batchmetrics.BatchMetrics`, streamed in time chunks (memory bounded by
block × chunk, not by N) on the readings and ``u_applied_v`` — as ``simulate`` and the metrics agent
compute them — and :data:`FAILURE_COLUMNS`: ``interlock_trips`` (times the overflow interlock
engaged), ``interlock_s`` (time it held the pump at 0, s), ``dry1_s`` / ``dry2_s`` (time the TRUE
level of tank 1 / tank 2 was below DRY_CM, s), ``sat_s`` (time the COMMAND sat at a pump limit, s),
``final_h1_cm`` / ``final_h2_cm`` (the readings at t_N) and ``final_h1_true_cm`` /
``final_h2_true_cm`` (the true levels at t_N), cm.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import time
from typing import Any, Mapping, Sequence

import msgspec
import numpy as np

from agents.core.limits import SafetyLimits
from agents.core.result import FIELDS, Result
from agents.kernels.batchmetrics import BatchMetrics
from agents.kernels.plant import model as plant_model
from agents.kernels.plant import sensors as sensor_kernel
from agents.kernels.plant.safety import SafetyBatch, rules_of
from agents.loop.inputs import LevelsSample, ReferenceSample, law_spec, schedule
from agents.loop.step import step as closed_step

#: Below this level (cm) a tank counts as dry (``dry_s``).
DRY_CM = 0.1

#: Values (samples × variants) per buffered time chunk fed to the metrics.
CHUNK_VALUES = 500_000

FAILURE_COLUMNS = ("interlock_trips", "interlock_s", "dry1_s", "dry2_s", "sat_s", "final_h1_cm", "final_h2_cm",
                   "final_h1_true_cm", "final_h2_true_cm")


def noise_rng(seed: int, variant: int) -> np.random.Generator:
    """The sensor-noise generator of variant ``variant`` of a sweep seeded ``seed``."""
    return np.random.default_rng([int(seed), 0x5E45, int(variant)])


class _Sensors:
    """The readings of B variants (cm) from their true levels, sample by sample, drawing the noise
    a time chunk at a time (the streams do not depend on the chunk): the scenario's stream
    (``seed`` None) or one stream per variant (see the module docstring)."""

    def __init__(self, scenario, cs: Mapping[str, np.ndarray], b: int, seed, variant_ids, c: int):
        sens = getattr(scenario, "sensors", None)  # the scenario's [sensors] are the defaults
        self.table = None
        if seed is None:
            if cs:
                raise ValueError(f"batch: per-variant sensors ({', '.join(cs)}) need a seed (each variant its "
                                 "own noise stream); seed=None reads the scenario's [sensors]")
            self.noisy = self.active = sensor_kernel.active(sens)
            if self.active:  # rows 0..N of the scenario's table (a long run: N+1 rows of 2 floats)
                E = sensor_kernel.noise_table(sens, scenario.n_samples + 1)
                self.table = (E[:, 0].tolist(), E[:, 1].tolist(), sensor_kernel.readout(sens))
            return
        default = {"gain1": 1.0, "gain2": 1.0}
        per = lambda f: np.broadcast_to(np.asarray(cs.get(f, getattr(sens, f, default.get(f, 0.0))),  # noqa: E731
                                                   dtype=np.float64), (b,))
        self.sigma, self.quant = per("noise_std_cm"), per("quantum_cm")
        self.cal = tuple(per(f) for f in ("gain1", "offset1_cm", "gain2", "offset2_cm"))
        self.calibrated = bool((self.cal[0] == 1.0).all() and (self.cal[1] == 0.0).all()
                               and (self.cal[2] == 1.0).all() and (self.cal[3] == 0.0).all())
        self.noisy, self.quantised = bool((self.sigma > 0).any()), bool((self.quant > 0).any())
        self.active = self.noisy or self.quantised or not self.calibrated
        ids = np.arange(b) if variant_ids is None else variant_ids
        self.rngs = [noise_rng(seed, v) for v in ids] if self.noisy else None
        self.qsafe = np.where(self.quant > 0, self.quant, 1.0)
        self.NZ = np.empty((2, c, b)) if self.noisy else None  # σ·n per sensor, sample, variant

    def draw(self, m: int) -> None:
        """The noise of the next ``m`` samples."""
        if self.table is None and self.noisy:
            for i, g in enumerate(self.rngs):
                self.NZ[:, :m, i] = g.standard_normal((m, 2)).T  # (m, 2): the stream does not depend on m
            self.NZ[:, :m] *= self.sigma

    def read(self, k: int, j: int, h1, h2):
        """The readings (cm) of sample ``k`` (sample ``j`` of the chunk) from the true levels (cm)."""
        if self.table is not None:
            E1, E2, ro = self.table
            return sensor_kernel.read(ro, h1, h2, E1[k], E2[k])
        y1, y2 = h1, h2
        if not self.calibrated:  # gain·h + offset (as sensors.measure, elementwise)
            g1, o1, g2, o2 = self.cal
            y1, y2 = g1 * y1 + o1, g2 * y2 + o2
        if self.noisy:
            y1 = y1 + self.NZ[0, j]
            y2 = y2 + self.NZ[1, j]
        if self.quantised:
            q, qs = self.quant, self.qsafe
            y1 = np.where(q > 0, np.round(y1 / qs) * qs, y1)
            y2 = np.where(q > 0, np.round(y2 / qs) * qs, y2)
        return y1, y2


class _Delay:
    """What the controller sees: the readings of sample max(k − d, 0), d ≥ 0 samples per variant."""

    def __init__(self, cd: Mapping[str, np.ndarray], b: int):
        self.delay = np.broadcast_to(np.asarray(cd.get("samples", 0), dtype=np.int64), (b,))
        self.dmax = int(self.delay.max()) if b else 0
        if self.dmax:
            self.ring = self.dmax + 1
            self.B1, self.B2 = np.empty((self.ring, b)), np.empty((self.ring, b))
            self.arb = np.arange(b)

    def seen(self, k: int, y1, y2):
        """The readings the law gets at sample ``k`` once those of ``k`` (``y1``, ``y2``) are in."""
        slot = k % self.ring
        self.B1[slot], self.B2[slot] = y1, y2
        idx = np.maximum(k - self.delay, 0) % self.ring
        return self.B1[idx, self.arb], self.B2[idx, self.arb]


class _Disturbances:
    """(q_in cm³/s, outlet scale) at sample k: the scenario's per-sample values, or with per-variant
    amplitudes the active events' summed (inflow) and multiplied (outlet) in event order."""

    def __init__(self, scenario, sch, cdist: Mapping[Any, np.ndarray], b: int):
        _, _, _, _, self.Q, self.O = sch.lists()
        self.varied = bool(cdist)
        if self.varied:
            events = list(scenario.disturbances)
            self.amps = []
            for j, ev in enumerate(events):
                fld = "q_cm3_s" if hasattr(ev, "q_cm3_s") else "scale"
                self.amps.append((fld, np.broadcast_to(np.asarray(cdist.get((j, fld), getattr(ev, fld)),
                                                                  dtype=np.float64), (b,))))
            self.act_at: dict[int, list[int]] = {}
            for j, ev in enumerate(events):
                for k in np.nonzero((ev.t_start_s <= sch.t) & (sch.t < ev.t_end_s))[0].tolist():
                    self.act_at.setdefault(k, []).append(j)

    def at(self, k: int):
        if not self.varied:
            return self.Q[k], self.O[k]
        q, o = 0.0, 1.0
        for e in self.act_at.get(k, ()):
            fld, a = self.amps[e]
            if fld == "q_cm3_s":
                q = q + a
            else:
                o = o * a
        return q, o


# ---------------------------------------------------------------------------------------------
# Per-variant parameters: each computed as the single run computes it, then stacked along B.


def _stack(items: list, what: str):
    """A list of NamedTuples (one per variant) → one NamedTuple whose fields that differ across the
    variants are float64 arrays along the batch axis; fields equal in every variant stay scalars."""
    first = items[0]
    if not hasattr(first, "_fields"):
        raise TypeError(f"batch: {what} must be a NamedTuple to stack per-variant values, got {type(first).__name__}")
    out = []
    for name in first._fields:
        vals = [getattr(it, name) for it in items]
        v0 = vals[0]
        if all(v == v0 and type(v) is type(v0) for v in vals):
            out.append(v0)  # the same for every variant: kept a scalar (broadcasts, and is cheaper)
        elif all(type(v) in (float, int) for v in vals):
            out.append(np.array(vals, dtype=np.float64))
        else:
            raise TypeError(f"batch: {what}.{name} varies across variants but is not a number")
    return type(first)(*out)


def _replaced(base, cols: Mapping[str, np.ndarray], i: int):
    """``base`` (a msgspec Struct) with each field of ``cols`` set to its i-th value (validated)."""
    return msgspec.structs.replace(base, **{f: float(c[i]) for f, c in cols.items()})


def variant_params(scenario, law_cfg, spec, plant: Mapping[str, np.ndarray],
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


# ---------------------------------------------------------------------------------------------
# One block.


def run_block(scenario, law_cfg, cols: Mapping[str, Mapping[Any, np.ndarray]], b: int, *,
              variant_ids: np.ndarray | None = None, seed: int | None = None,
              limits: SafetyLimits = SafetyLimits(), trace: bool = False, metrics: bool = True,
              messages: bool = False, chunk_values: int = CHUNK_VALUES) -> Result:
    """B variants of ``scenario`` under the law of gains struct ``law_cfg``, as a batch Result.

    cols: what the variants differ in (the module docstring). variant_ids: the variants' global
    indices (noise keys with a ``seed``; default 0..B-1). seed: None for the scenario's sensor
    noise, an int for one stream per variant. limits: the plant side's ``[safety]`` (pump range, V;
    overflow interlock, cm). metrics: ``Result.columns`` (every metric and FAILURE_COLUMNS; False:
    none, the fastest loop); messages: also ``Result.metrics``, one ``twotank_msgs.Metrics`` per
    variant. trace: every field of the result type, (N+1, B) / (N, B) per variant —
    8·B·N·(8 + internals) bytes: keep it for small batches.
    """
    spec = law_spec(law_cfg)
    n = scenario.n_samples
    get = lambda g: dict(cols.get(g) or {})  # noqa: E731
    ci = get("initial")
    k_true, P = variant_params(scenario, law_cfg, spec, get("plant"), get("model"), get("gains"), b)
    h1 = np.array(np.broadcast_to(ci.get("h1_cm", float(scenario.initial.h1_cm)), (b,)), dtype=np.float64)
    h2 = np.array(np.broadcast_to(ci.get("h2_cm", float(scenario.initial.h2_cm)), (b,)), dtype=np.float64)
    c = max(1, min(n, chunk_values // max(b, 1)))
    sch = schedule(scenario)
    guard = SafetyBatch(rules_of(limits, float(scenario.ts_s)), b, command_range(law_cfg, get("gains")))
    loop = _Loop(scenario, spec, P, k_true, b, c, guard, sch,
                 _Sensors(scenario, get("sensors"), b, seed, variant_ids, c), _Delay(get("delay"), b),
                 _Disturbances(scenario, sch, get("disturbances"), b), trace=trace, metrics=metrics)
    t0 = time.perf_counter()
    h1, h2 = loop.run(h1, h2)
    res = loop.result(h1, h2, messages)
    res.scenario, res.law, res.ts_s, res.wall_s = scenario.name, spec.name, float(scenario.ts_s), time.perf_counter() - t0
    return res


class _Loop:
    """The closed loop of one block in time chunks of ``c`` samples: readings → (delay) → the step
    of :mod:`agents.loop.step` (law → the plant side's SafetyBatch → plant); after each chunk its
    metrics, failure counts and trace rows."""

    def __init__(self, scenario, spec, P, k_true, b: int, c: int, guard: SafetyBatch, sch,
                 sensors: _Sensors, delay: _Delay, dist: _Disturbances, *, trace: bool, metrics: bool):
        self.spec, self.P, self.k_true, self.b, self.c, self.trace = spec, P, k_true, b, c, trace
        self.sens, self.delay, self.dist, self.sch = sensors, delay, dist, sch
        self.n, self.ts, self.sub = scenario.n_samples, float(scenario.ts_s), int(scenario.substeps)
        self.guard, self.metrics, self.buffered = guard, metrics, metrics or trace
        self.lo, self.hi = guard.rules.u_min_v, guard.rules.u_max_v  # the pump limits (sat_s)
        self.mb = BatchMetrics.from_scenario(b, scenario, h_high_cm=29.0) if metrics else None
        self.n_lock, self.n_dry1, self.n_dry2, self.n_sat = (np.zeros(b, dtype=np.int64) for _ in range(4))
        # the chunk: true levels, commands, voltages applied; the readings (what the plant side
        # publishes, the metrics see and the interlock reads): the true levels without sensors
        self.C1, self.C2, self.CU, self.CA = (np.empty((c, b)) for _ in range(4))
        self.M1, self.M2 = (np.empty((c, b)), np.empty((c, b))) if sensors.active else (self.C1, self.C2)
        if trace:  # (without sensors the true levels are the readings: one array for both, at the end)
            n = self.n
            levels = ("h1_cm", "h2_cm", "h1_true_cm", "h2_true_cm") if sensors.active else ("h1_cm", "h2_cm")
            self.tr = {f: np.empty((n + 1, b)) for f in levels}
            self.tr.update(u_cmd_v=np.empty((n, b)), u_applied_v=np.empty((n, b)))
            self.I: list[Any] = [None] * n
            if dist.varied:
                self.tr["q_in_cm3_s"], self.tr["outlet1_scale"] = np.empty((n, b)), np.empty((n, b))

    def run(self, h1, h2):
        """The true levels at t_N (cm) from those at t_0 (cm)."""
        n, c, trace, buffered = self.n, self.c, self.trace, self.buffered
        sens, delay, dist, guard = self.sens, self.delay, self.dist, self.guard
        C1, C2, CU, CA, M1, M2 = self.C1, self.C2, self.CU, self.CA, self.M1, self.M2
        smp, ref = LevelsSample(0.0, 0, h1, h2), ReferenceSample()
        T, R, RD, RDD, _, _ = self.sch.lists()
        law_step, one_step, P, k_true, ts, sub = self.spec.step, closed_step, self.P, self.k_true, self.ts, self.sub
        state = None
        for k0 in range(0, n, c):
            m = min(c, n - k0)
            sens.draw(m)
            for j in range(m):
                k = k0 + j
                y1, y2 = sens.read(k, j, h1, h2) if sens.active else (h1, h2)
                if buffered:
                    C1[j], C2[j] = h1, h2
                    if sens.active:
                        M1[j], M2[j] = y1, y2
                smp.h1, smp.h2 = delay.seen(k, y1, y2) if delay.dmax else (y1, y2)
                smp.t = ref.t = T[k]
                smp.seq = ref.seq = k
                ref.r, ref.r_dot, ref.r_ddot = R[k], RD[k], RDD[k]
                if state is None:
                    state = self.spec.init(P, smp)
                q, o = dist.at(k)
                u, state, internals, h1, h2, ua = one_step(law_step, P, state, smp, ref, guard, h1, h2, q, o,
                                                           k_true, ts, sub, y1, y2)
                if guard.any_interlocked:
                    self.n_lock += guard.interlocked
                if buffered:
                    CU[j], CA[j] = u, ua
                if trace:
                    self._trace_step(k, internals, q, o)
            if buffered:
                self._chunk(k0, m)
        return h1, h2

    def _trace_step(self, k: int, internals, q, o) -> None:
        self.I[k] = internals
        if self.dist.varied:
            self.tr["q_in_cm3_s"][k], self.tr["outlet1_scale"][k] = q, o

    def _chunk(self, k0: int, m: int) -> None:
        """Feed samples k0 .. k0+m-1 of the chunk buffers to the metrics, the failure counts and
        the trace."""
        sl = slice(k0, k0 + m)
        if self.metrics:
            self.mb.update(self.sch.t[sl], self.M1[:m], self.M2[:m], self.sch.r[sl], self.CA[:m])
            self.n_dry1 += np.count_nonzero(self.C1[:m] < DRY_CM, axis=0)
            self.n_dry2 += np.count_nonzero(self.C2[:m] < DRY_CM, axis=0)
            self.n_sat += np.count_nonzero((self.CU[:m] <= self.lo) | (self.CU[:m] >= self.hi), axis=0)
        if self.trace:
            tr = self.tr
            tr["h1_cm"][sl], tr["h2_cm"][sl] = self.M1[:m], self.M2[:m]
            if self.sens.active:
                tr["h1_true_cm"][sl], tr["h2_true_cm"][sl] = self.C1[:m], self.C2[:m]
            tr["u_cmd_v"][sl], tr["u_applied_v"][sl] = self.CU[:m], self.CA[:m]

    def result(self, h1, h2, messages: bool) -> Result:
        """The block's Result from the true levels at t_N (cm)."""
        n, ts = self.n, self.ts
        self.sens.draw(1)  # the readings of the last sample N (the streams' next row)
        y1, y2 = self.sens.read(n, 0, h1, h2) if self.sens.active else (h1, h2)
        res = Result(n_variants=self.b)
        if self.metrics:
            cols = self.mb.result()
            cols.update(interlock_trips=self.guard.interlock_trips.astype(np.float64), interlock_s=self.n_lock * ts,
                        dry1_s=self.n_dry1 * ts, dry2_s=self.n_dry2 * ts, sat_s=self.n_sat * ts)
            res.columns = cols
            if messages:
                t = self.sch.t
                res.metrics = self.mb.snapshot(t=float(t[n - 1]) if n else 0.0, seq=max(n - 1, 0), final=True)
        finals = {"final_h1_cm": y1, "final_h2_cm": y2, "final_h1_true_cm": h1, "final_h2_true_cm": h2}
        res.columns = {**(res.columns or {}), **{k: np.array(np.broadcast_to(v, (self.b,)), dtype=np.float64)
                                                 for k, v in finals.items()}}
        if self.trace:
            self._fill_trace(res, (y1, y2, h1, h2))
        return res

    def _fill_trace(self, res: Result, last) -> None:
        tr, sch, n = self.tr, self.sch, self.n
        if not self.sens.active:  # the readings are the true levels: one array for both
            tr["h1_true_cm"], tr["h2_true_cm"] = tr["h1_cm"], tr["h2_cm"]
        for f, v in zip(("h1_cm", "h2_cm", "h1_true_cm", "h2_true_cm"), last):
            tr[f][n] = v
        for f, v in tr.items():
            setattr(res, f, v)
        res.t_s, res.seq = sch.t, np.arange(n + 1, dtype=np.int64)
        res.r_cm, res.r_dot_cm_s, res.r_ddot_cm_s2 = sch.r, sch.r_dot, sch.r_ddot
        if not self.dist.varied:
            res.q_in_cm3_s, res.outlet1_scale = sch.q_in[:n], sch.outlet1[:n]
        I, b = self.I, self.b
        res.internals = {name: np.stack([np.broadcast_to(d[name], (b,)) for d in I]) for name in (I[0] if I else ())}


# ---------------------------------------------------------------------------------------------
# Any number of variants: per-variant arguments, blocks, worker processes.


def _check_fields(struct_type, cols: Mapping[str, Any], what: str):
    for f in cols:
        if f not in struct_type.__struct_fields__:
            raise ValueError(f"batch: {what} has no field {f!r} (fields: {', '.join(struct_type.__struct_fields__)})")


def variant_columns(n_variants: int | None, groups: Mapping[str, Mapping[str, Any] | None]
                    ) -> tuple[int, dict[str, dict[str, np.ndarray]]]:
    """(B, {group: {field: float64 array (B,)}}) from per-variant arguments (scalars broadcast;
    every sequence must have the same length B; ``n_variants``: B when nothing is a sequence)."""
    sizes = {f"{g}.{f}": len(v) for g, group in groups.items() for f, v in (group or {}).items()
             if v is not None and np.ndim(v) > 0}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"batch: per-variant sequences differ in length: {sizes}")
    b = next(iter(sizes.values())) if sizes else n_variants
    if b is None or b < 1:
        raise ValueError("batch: give n_variants or at least one per-variant sequence "
                         "(plant=, model=, gains=, h1_cm=, h2_cm=)")
    return b, {g: {f: np.array(np.broadcast_to(np.asarray(v, dtype=np.float64), (b,)))
                   for f, v in (group or {}).items() if v is not None} for g, group in groups.items()}


def _slice_cols(cols, lo: int, hi: int):
    return {g: {f: c[lo:hi] for f, c in group.items()} for g, group in cols.items()}


def _blocks(args) -> list[Result]:
    """run_block over consecutive blocks of at most ``block`` variants: a worker's share, the
    variants ``first`` .. ``first + b - 1`` of the whole batch (their noise keys)."""
    scenario, law_cfg, cols, b, first, block, kw = args
    return [run_block(scenario, law_cfg, _slice_cols(cols, lo, min(lo + block, b)), min(lo + block, b) - lo,
                      variant_ids=first + np.arange(lo, min(lo + block, b)), **kw) for lo in range(0, b, block)]


def concat(parts: Sequence[Result]) -> Result:
    """One batch Result of consecutive blocks' Results (variants in order)."""
    first = parts[0]
    if len(parts) == 1:
        return first
    out = Result(first.scenario, first.law, n_variants=sum(p.n_variants for p in parts),
                 wall_s=sum(p.wall_s for p in parts), ts_s=first.ts_s)
    if first.columns is not None:
        out.columns = {c: np.concatenate([p.columns[c] for p in parts]) for c in first.columns}
    if first.metrics is not None:
        out.metrics = [m for p in parts for m in p.metrics]
    for f in FIELDS:
        a = getattr(first, f)
        if a is not None:
            setattr(out, f, np.concatenate([getattr(p, f) for p in parts], axis=1) if a.ndim == 2 else a)
    out.internals = {k: np.concatenate([p.internals[k] for p in parts], axis=1) for k in first.internals}
    return out


def run(scenario, law_cfg, *, plant: Mapping[str, Any] | None = None, model: Mapping[str, Any] | None = None,
        gains: Mapping[str, Any] | None = None, h1_cm=None, h2_cm=None, n_variants: int | None = None,
        seed: int | None = None, limits: SafetyLimits = SafetyLimits(), trace: bool = False,
        metrics: bool = True, messages: bool | None = None, block: int = 2048, workers: int = 1) -> Result:
    """B variants of ``scenario`` under one law (:func:`run_block` over blocks of ``block``
    variants, in this process or ``workers`` spawned ones): plant / model: PlantParams field → B
    values of the true plant / the controller's model (``plant={"Kp_scale": np.linspace(0.8,
    1.2, B)}``); gains: a field of ``law_cfg`` → B values; h1_cm, h2_cm: B initial levels (cm);
    scalars broadcast; ``n_variants``: B when nothing varies. messages (default: ``metrics``): one
    ``twotank_msgs.Metrics`` per variant in ``Result.metrics``, each equal to ``simulate``'s of
    that variant. The result does not depend on ``block`` or ``workers``; wall_s is the call's."""
    _check_fields(plant_model.PlantParams, plant or {}, "PlantParams (plant=)")
    _check_fields(plant_model.PlantParams, model or {}, "PlantParams (model=)")
    _check_fields(type(law_cfg), gains or {}, f"{type(law_cfg).__name__} (gains=)")
    b, cols = variant_columns(n_variants, {"plant": plant, "model": model, "gains": gains,
                                           "initial": {"h1_cm": h1_cm, "h2_cm": h2_cm}})
    if block < 1 or workers < 1:
        raise ValueError(f"batch: block and workers must be >= 1, got block={block}, workers={workers}")
    kw = dict(seed=seed, limits=limits, trace=trace, metrics=metrics, messages=metrics if messages is None else messages)
    t0 = time.perf_counter()
    workers = min(workers, b)
    if workers == 1:
        parts = _blocks((scenario, law_cfg, cols, b, 0, block, kw))
    else:
        bounds = np.linspace(0, b, workers + 1).astype(int)
        jobs = [(scenario, law_cfg, _slice_cols(cols, lo, hi), int(hi - lo), int(lo), block, kw)
                for lo, hi in zip(bounds[:-1], bounds[1:])]
        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            parts = [r for rs in ex.map(_blocks, jobs) for r in rs]
    res = concat(parts)
    res.wall_s = time.perf_counter() - t0
    return res


__all__ = ["CHUNK_VALUES", "DRY_CM", "FAILURE_COLUMNS", "command_range", "concat", "noise_rng", "run", "run_block",
           "variant_columns", "variant_params"]
