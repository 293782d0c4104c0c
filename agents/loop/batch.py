"""The closed loop of a sweep block: B variants of one scenario under one law, numpy along B,
with what a sweep varies beyond :func:`agents.loop.simulate.simulate_batch` — sensor noise and
quantisation, a controller input delay, per-variant disturbance amplitudes — the plant side's
pump safety (clamp, non-finite commands held at 0 V, overflow interlock) and every metric
streamed through :class:`agents.kernels.batchmetrics.BatchMetrics` in time chunks (memory bounded by
block × chunk, not by N or the run's length).

Step order (that of :mod:`agents.loop.simulate`, with the sweep's additions marked +; the last three
lines are :func:`agents.loop.step.step`, the one closed-loop step, with the plant side's
:class:`agents.kernels.plant.safety.SafetyBatch` under ``limits``)::

    for k in 0 .. N-1:
        y_k   = h_k + σ·n_k, then q·round(y_k/q) if q > 0          + sensors (n_k ~ N(0, 1))
        y'_k  = y_{max(k-d, 0)}                                    + the controller sees d samples late
        u_k   = law.step((t_k, y'_k), ref_k, state, P)
        u_app = 0 if u_k is not finite or the interlock is on, else clip(u_k, u_min, u_max)
        h_k+1 = plant.step(h_k, u_app, dist_k, ...)               (the TRUE plant)
    interlock: on when max(y1, y2) >= overflow_cm, off when both < overflow_release_cm
    (agents.kernels.plant.safety, rule 4, on the readings y_k of sample k, as the plant agent applies it)

The metrics see the readings y_k (what the plant side publishes, as in ``simulate`` and the
metrics agent) and u_k as commanded; ``dry1_s`` / ``dry2_s`` count the true levels. Sensor
noise: each variant has its own stream (keyed by the sweep's seed and the variant's draw index,
the same for every law: a paired comparison), not the scenario's one ``[sensors] seed`` stream
that ``simulate`` gives every variant of a batch; a scenario's ``[sensors]`` σ and quantum are
the defaults the sweep's ``sensors.*`` keys replace. With no noise, no delay and no interlock trip, a variant's
figures equal ``simulate``'s for bc/ibc/pid/constant bit for bit (see agents.loop.simulate about
ntsmc's fractional powers). Every operation is elementwise along B and each variant's noise
comes from its own generator keyed by (seed, variant index), so a variant's row does not depend
on the block it ran in, the block size or the worker: a sweep is reproducible bit for bit
however it is cut up.

Failure columns: ``interlock_trips`` (times the overflow interlock engaged), ``interlock_s``
(time it held the pump at 0, s), ``dry1_s`` / ``dry2_s`` (time tank 1 / tank 2 was below
DRY_CM, s; tank 2 empties on a descent while a law holds the pump at 0, tank 1 should not), ``sat_s``
(time the command sat at a pump limit, s), ``final_h1_cm``, ``final_h2_cm``.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from agents.core.limits import SafetyLimits
from agents.loop.step import step as closed_step
from agents.kernels.plant.safety import SafetyBatch, rules_of
from agents.loop.simulate import LevelsSample, ReferenceSample, command_range, law_spec, schedule, variant_params
from agents.kernels.batchmetrics import BatchMetrics

#: Below this level (cm) a tank counts as dry (``dry_s``).
DRY_CM = 0.1

#: Values (samples × variants) per buffered time chunk fed to the metrics.
CHUNK_VALUES = 500_000

FAILURE_COLUMNS = ("interlock_trips", "interlock_s", "dry1_s", "dry2_s", "sat_s", "final_h1_cm", "final_h2_cm")


def noise_rng(seed: int, variant: int) -> np.random.Generator:
    """The sensor-noise generator of variant ``variant`` of a sweep seeded ``seed``."""
    return np.random.default_rng([int(seed), 0x5E45, int(variant)])


class _Sensors:
    """The readings of B variants: true level + σ·n (each variant its own stream), quantised to q
    where q > 0 (cm); drawn a time chunk at a time (the stream does not depend on the chunk)."""

    def __init__(self, scenario, cs: Mapping[str, np.ndarray], b: int, seed: int, variant_ids, c: int):
        sens = getattr(scenario, "sensors", None)  # the scenario's [sensors] are the defaults
        per = lambda f: np.broadcast_to(np.asarray(cs.get(f, getattr(sens, f, 0.0)), dtype=np.float64), (b,))  # noqa: E731
        self.sigma, self.quant = per("noise_std_cm"), per("quantum_cm")
        self.noisy, self.quantised = bool((self.sigma > 0).any()), bool((self.quant > 0).any())
        self.active = self.noisy or self.quantised
        ids = np.arange(b) if variant_ids is None else variant_ids
        self.rngs = [noise_rng(seed, v) for v in ids] if self.noisy else None
        self.qsafe = np.where(self.quant > 0, self.quant, 1.0)
        self.NZ = np.empty((2, c, b)) if self.noisy else None  # σ·n per sensor, sample, variant

    def draw(self, m: int) -> None:
        """The noise of the next ``m`` samples."""
        if self.noisy:
            for i, g in enumerate(self.rngs):
                self.NZ[:, :m, i] = g.standard_normal((m, 2)).T  # (m, 2): the stream does not depend on m
            self.NZ[:, :m] *= self.sigma

    def read(self, j: int, h1, h2):
        """The readings (cm) of sample ``j`` of the chunk from the true levels ``h1``, ``h2`` (cm)."""
        y1, y2 = h1, h2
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


def run_block(scenario, law_cfg, cols: Mapping[str, Mapping[Any, np.ndarray]], b: int, *,
              variant_ids: np.ndarray | None = None, seed: int = 0,
              limits: SafetyLimits = SafetyLimits(), trace: bool = False,
              chunk_values: int = CHUNK_VALUES) -> dict[str, np.ndarray]:
    """B variants of ``scenario`` under the law of gains struct ``law_cfg``.

    cols (each optional, arrays of B values): ``plant`` / ``model``: PlantParams field → values
    of the true plant / the controller's model; ``gains``: a field of ``law_cfg``; ``initial``:
    ``h1_cm`` / ``h2_cm``; ``sensors``: ``noise_std_cm`` / ``quantum_cm`` (cm); ``delay``:
    ``samples`` (ints ≥ 0); ``disturbances``: (event index, field) → values, field ``q_cm3_s``
    (inflow) or ``scale`` (outlet). variant_ids: the variants' global indices (noise keys;
    default 0..B-1). limits: the plant side's ``[safety]`` (a deploy file's: pump range, V;
    overflow interlock, cm). Returns column → (B,) float64: every metric of
    :func:`agents.kernels.batchmetrics.columns` and FAILURE_COLUMNS; with ``trace=True`` also ``t``
    (N+1,), ``h1``, ``h2`` (N+1, B), ``u`` (N, B), ``r`` (N+1,) and ``y1``, ``y2`` (N, B): the
    levels the law saw (noisy, quantised, delayed).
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
    loop = _Loop(scenario, spec, P, k_true, b, c, guard, trace, sch,
                 _Sensors(scenario, get("sensors"), b, seed, variant_ids, c), _Delay(get("delay"), b),
                 _Disturbances(scenario, sch, get("disturbances"), b))
    h1, h2 = loop.run(h1, h2)
    return loop.result(h1, h2)


class _Loop:
    """The closed loop of one block in time chunks of ``c`` samples: readings → (delay) → the step
    of :mod:`agents.loop.step` (law → the plant side's SafetyBatch → plant), the chunk's metrics and
    failure counts after each chunk."""

    def __init__(self, scenario, spec, P, k_true, b: int, c: int, guard: SafetyBatch, trace: bool, sch,
                 sensors: _Sensors, delay: _Delay, dist: _Disturbances):
        self.spec, self.P, self.k_true, self.b, self.c, self.trace = spec, P, k_true, b, c, trace
        self.sens, self.delay, self.dist, self.sch = sensors, delay, dist, sch
        self.n, self.ts, self.sub = scenario.n_samples, float(scenario.ts_s), int(scenario.substeps)
        self.guard = guard
        self.lo, self.hi = guard.rules.u_min_v, guard.rules.u_max_v  # the pump limits (sat_s)
        self.mb = BatchMetrics.from_scenario(b, scenario, h_high_cm=29.0)
        self.n_lock, self.n_dry1, self.n_dry2, self.n_sat = (np.zeros(b, dtype=np.int64) for _ in range(4))
        self.C1, self.C2, self.CU = np.empty((c, b)), np.empty((c, b)), np.empty((c, b))  # true levels, u
        # the readings (what the plant side publishes, the metrics see and the interlock reads)
        self.M1, self.M2 = (np.empty((c, b)), np.empty((c, b))) if sensors.active else (self.C1, self.C2)
        if trace:
            n = self.n
            self.H1, self.H2, self.U = np.empty((n + 1, b)), np.empty((n + 1, b)), np.empty((n, b))
            self.Y1, self.Y2 = np.empty((n, b)), np.empty((n, b))

    def run(self, h1, h2):
        """The true levels at t_N (cm) from those at t_0 (cm)."""
        sch, n, c, trace = self.sch, self.n, self.c, self.trace
        sens, delay, dist, guard = self.sens, self.delay, self.dist, self.guard
        C1, C2, CU, M1, M2 = self.C1, self.C2, self.CU, self.M1, self.M2
        smp, ref = LevelsSample(0.0, 0, h1, h2), ReferenceSample()
        T, R, RD, RDD, _, _ = sch.lists()
        law_step, one_step, P, k_true, ts, sub = self.spec.step, closed_step, self.P, self.k_true, self.ts, self.sub
        if trace:
            self.H1[0], self.H2[0] = h1, h2
        state = self.spec.init(P, smp)
        for k0 in range(0, n, c):
            m = min(c, n - k0)
            sens.draw(m)
            for j in range(m):
                k = k0 + j
                C1[j], C2[j] = h1, h2
                y1, y2 = sens.read(j, h1, h2) if sens.active else (h1, h2)
                if sens.active:
                    M1[j], M2[j] = y1, y2
                smp.h1, smp.h2 = delay.seen(k, y1, y2) if delay.dmax else (y1, y2)
                smp.t = ref.t = T[k]
                smp.seq = ref.seq = k
                ref.r, ref.r_dot, ref.r_ddot = R[k], RD[k], RDD[k]
                q, o = dist.at(k)
                u, state, _, h1, h2, _ = one_step(law_step, P, state, smp, ref, guard, h1, h2, q, o, k_true, ts, sub,
                                                  y1, y2)
                CU[j] = u
                if guard.any_interlocked:
                    self.n_lock += guard.interlocked
                if trace:
                    self.Y1[k], self.Y2[k] = smp.h1, smp.h2
                    self.U[k], self.H1[k + 1], self.H2[k + 1] = u, h1, h2
            self._chunk(k0, m)
        return h1, h2

    def _chunk(self, k0: int, m: int) -> None:
        """Feed samples k0 .. k0+m-1 of the chunk buffers to the metrics and the failure counts."""
        sl = slice(k0, k0 + m)
        au = self.CU[:m]
        self.mb.update(self.sch.t[sl], self.M1[:m], self.M2[:m], self.sch.r[sl], au)
        self.n_dry1 += np.count_nonzero(self.C1[:m] < DRY_CM, axis=0)
        self.n_dry2 += np.count_nonzero(self.C2[:m] < DRY_CM, axis=0)
        self.n_sat += np.count_nonzero((au <= self.lo) | (au >= self.hi), axis=0)

    def result(self, h1, h2) -> dict[str, np.ndarray]:
        ts = self.ts
        out = self.mb.result()
        out.update(interlock_trips=self.guard.interlock_trips.astype(np.float64), interlock_s=self.n_lock * ts,
                   dry1_s=self.n_dry1 * ts, dry2_s=self.n_dry2 * ts, sat_s=self.n_sat * ts,
                   final_h1_cm=np.asarray(h1, dtype=np.float64).copy(),
                   final_h2_cm=np.asarray(h2, dtype=np.float64).copy())
        if self.trace:
            out.update(t=self.sch.t, r=self.sch.r, h1=self.H1, h2=self.H2, u=self.U, y1=self.Y1, y2=self.Y2)
        return out


__all__ = ["DRY_CM", "FAILURE_COLUMNS", "SafetyLimits", "noise_rng", "run_block"]
