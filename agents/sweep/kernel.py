"""The closed loop of a sweep block: B variants of one scenario under one law, numpy along B,
with what a sweep varies beyond :func:`agents.simulate.simulate_batch` — sensor noise and
quantisation, a controller input delay, per-variant disturbance amplitudes — the plant side's
pump safety (clamp, non-finite commands held at 0 V, overflow interlock) and every metric
streamed through :class:`agents.sweep.metrics.BatchMetrics` in time chunks (memory bounded by
block × chunk, not by N or the run's length).

Step order (that of :mod:`agents.simulate`, with the sweep's additions marked +)::

    for k in 0 .. N-1:
        y_k   = h_k + σ·n_k, then q·round(y_k/q) if q > 0          + sensors (n_k ~ N(0, 1))
        y'_k  = y_{max(k-d, 0)}                                    + the controller sees d samples late
        u_k   = law.step((t_k, y'_k), ref_k, state, P)
        u_app = 0 if u_k is not finite or the interlock is on, else clip(u_k, u_min, u_max)
        h_k+1 = plant.step(h_k, u_app, dist_k, ...)               (the TRUE plant)
    interlock: on when max(y1, y2) >= overflow_cm, off when both < overflow_release_cm
    (agents.plant.safety, rule 4, on the readings of sample k, as the plant agent applies it)

The metrics see the readings y_k (what the plant side publishes, as in ``simulate`` and the
metrics agent) and u_k as commanded; ``dry1_s`` / ``dry2_s`` count the true levels. Sensor
noise: each variant has its own stream (keyed by the sweep's seed and the variant's draw index,
the same for every law: a paired comparison), not the scenario's one ``[sensors] seed`` stream
that ``simulate`` gives every variant of a batch; a scenario's ``[sensors]`` σ and quantum are
the defaults the sweep's ``sensors.*`` keys replace. With no noise, no delay and no interlock trip, a variant's
figures equal ``simulate``'s for bc/ibc/pid/constant bit for bit (see agents.simulate about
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

import msgspec
import numpy as np

from agents.plant import model as plant_model
from agents.simulate import LevelsSample, ReferenceSample, _replaced, _stack, law_spec, schedule
from agents.sweep.metrics import BatchMetrics

#: Below this level (cm) a tank counts as dry (``dry_s``).
DRY_CM = 0.1

#: Values (samples × variants) per buffered time chunk fed to the metrics.
CHUNK_VALUES = 500_000

FAILURE_COLUMNS = ("interlock_trips", "interlock_s", "dry1_s", "dry2_s", "sat_s", "final_h1_cm", "final_h2_cm")


class SafetyLimits(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The plant side's limits a sweep enforces: pump range (V), overflow interlock (cm)."""

    u_min_v: float = 0.0
    u_max_v: float = 12.0
    overflow_cm: float = 29.0
    overflow_release_cm: float = 28.0


def noise_rng(seed: int, variant: int) -> np.random.Generator:
    """The sensor-noise generator of variant ``variant`` of a sweep seeded ``seed``."""
    return np.random.default_rng([int(seed), 0x5E45, int(variant)])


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
    default 0..B-1). Returns column → (B,) float64: every metric of
    :func:`agents.sweep.metrics.columns` and FAILURE_COLUMNS; with ``trace=True`` also ``t``
    (N+1,), ``h1``, ``h2`` (N+1, B), ``u`` (N, B), ``r`` (N+1,) and ``y1``, ``y2`` (N, B): the
    levels the law saw (noisy, quantised, delayed).
    """
    spec = law_spec(law_cfg)
    sch = schedule(scenario)
    n, ts, sub = scenario.n_samples, float(scenario.ts_s), int(scenario.substeps)
    get = lambda g: dict(cols.get(g) or {})  # noqa: E731
    cp, cm, cg, ci, cs, cd, cdist = (get(g) for g in ("plant", "model", "gains", "initial", "sensors",
                                                       "delay", "disturbances"))
    base_plant, base_model = scenario.plant_params(), scenario.model_params()
    if cp:
        k_true = _stack([plant_model.coefficients(_replaced(base_plant, cp, i)) for i in range(b)], "Coeffs")
    else:
        k_true = plant_model.coefficients(base_plant)
    if cm or cg:
        P = _stack([spec.prepare(_replaced(law_cfg, cg, i), plant_model.coefficients(_replaced(base_model, cm, i)), ts)
                    for i in range(b)], "prepared law params")
    else:
        P = spec.prepare(law_cfg, plant_model.coefficients(base_model), ts)
    h1 = np.array(np.broadcast_to(ci.get("h1_cm", float(scenario.initial.h1_cm)), (b,)), dtype=np.float64)
    h2 = np.array(np.broadcast_to(ci.get("h2_cm", float(scenario.initial.h2_cm)), (b,)), dtype=np.float64)

    # sensors: scenario defaults (a [sensors] table, where the scenario has one), then the sweep's
    sens = getattr(scenario, "sensors", None)
    sigma = np.broadcast_to(np.asarray(cs.get("noise_std_cm", getattr(sens, "noise_std_cm", 0.0)), dtype=np.float64), (b,))
    quant = np.broadcast_to(np.asarray(cs.get("quantum_cm", getattr(sens, "quantum_cm", 0.0)), dtype=np.float64), (b,))
    noisy, quantised = bool((sigma > 0).any()), bool((quant > 0).any())
    if variant_ids is None:
        variant_ids = np.arange(b)
    rngs = [noise_rng(seed, v) for v in variant_ids] if noisy else None
    qsafe = np.where(quant > 0, quant, 1.0)
    delay = np.asarray(cd.get("samples", 0), dtype=np.int64)
    delay = np.broadcast_to(delay, (b,))
    dmax = int(delay.max()) if b else 0
    if dmax:
        ring = dmax + 1
        B1, B2 = np.empty((ring, b)), np.empty((ring, b))
        arb = np.arange(b)

    # disturbances: shared per-sample values, or per-variant amplitudes summed in event order
    events = list(scenario.disturbances)
    Q, O = sch.q_in.tolist(), sch.outlet1.tolist()
    if cdist:
        amps = []
        for j, ev in enumerate(events):
            fld = "q_cm3_s" if hasattr(ev, "q_cm3_s") else "scale"
            amps.append((fld, np.broadcast_to(np.asarray(cdist.get((j, fld), getattr(ev, fld)), dtype=np.float64), (b,))))
        t_all = sch.t
        active = [np.nonzero((ev.t_start_s <= t_all) & (t_all < ev.t_end_s))[0] for ev in events]
        act_at: dict[int, list[int]] = {}
        for j, ks in enumerate(active):
            for k in ks.tolist():
                act_at.setdefault(k, []).append(j)

    lo, hi = float(limits.u_min_v), float(limits.u_max_v)
    # the law clamps to its own pump range: the plant side's clamp is a no-op when that is inside
    must_clip = not (float(law_cfg.u_min_v) >= lo and float(law_cfg.u_max_v) <= hi
                     and "u_min_v" not in cg and "u_max_v" not in cg)
    ovf, rel = float(limits.overflow_cm), float(limits.overflow_release_cm)
    latch = np.zeros(b, dtype=bool)
    latch_on = False
    trips = np.zeros(b, dtype=np.int64)
    n_lock = np.zeros(b, dtype=np.int64)
    n_dry1 = np.zeros(b, dtype=np.int64)
    n_dry2 = np.zeros(b, dtype=np.int64)
    n_sat = np.zeros(b, dtype=np.int64)

    mb = BatchMetrics.from_scenario(b, scenario, h_high_cm=29.0)
    c = max(1, min(n, chunk_values // max(b, 1)))
    C1, C2, CU = np.empty((c, b)), np.empty((c, b)), np.empty((c, b))  # true levels, u
    sensed = noisy or quantised
    M1, M2 = (np.empty((c, b)), np.empty((c, b))) if sensed else (C1, C2)  # the readings
    if noisy:
        NZ = np.empty((2, c, b))  # σ·n per sensor, sample, variant
    if trace:
        H1, H2, U = np.empty((n + 1, b)), np.empty((n + 1, b)), np.empty((n, b))
        Y1, Y2 = np.empty((n, b)), np.empty((n, b))
        H1[0], H2[0] = h1, h2

    smp, ref = LevelsSample(0.0, 0, h1, h2), ReferenceSample()
    T, R, RD, RDD = sch.t.tolist(), sch.r.tolist(), sch.r_dot.tolist(), sch.r_ddot.tolist()
    law_step, plant_step = spec.step, plant_model.step
    clip, maximum, where, isfinite = np.clip, np.maximum, np.where, np.isfinite
    state = spec.init(P, smp)
    for k0 in range(0, n, c):
        m = min(c, n - k0)
        if noisy:
            for i, g in enumerate(rngs):
                NZ[:, :m, i] = g.standard_normal((m, 2)).T  # (m, 2): the stream does not depend on m
            NZ[:, :m] *= sigma
        for j in range(m):
            k = k0 + j
            C1[j], C2[j] = h1, h2
            y1, y2 = h1, h2
            if noisy:
                y1 = y1 + NZ[0, j]
                y2 = y2 + NZ[1, j]
            if quantised:
                y1 = where(quant > 0, np.round(y1 / qsafe) * qsafe, y1)
                y2 = where(quant > 0, np.round(y2 / qsafe) * qsafe, y2)
            if sensed:
                M1[j], M2[j] = y1, y2
            top = maximum(y1, y2)  # what the plant side publishes and its interlock reads
            if dmax:
                slot = k % ring
                B1[slot], B2[slot] = y1, y2
                idx = np.maximum(k - delay, 0) % ring
                y1, y2 = B1[idx, arb], B2[idx, arb]
            smp.t = ref.t = T[k]
            smp.seq = ref.seq = k
            smp.h1, smp.h2 = y1, y2
            if trace:
                Y1[k], Y2[k] = y1, y2
            ref.r, ref.r_dot, ref.r_ddot = R[k], RD[k], RDD[k]
            u, state, _ = law_step(smp, ref, state, P)
            CU[j] = u
            # the plant side: non-finite → 0 V, clamp, overflow interlock on the readings
            if latch_on or top.max() >= ovf:
                new = where(top >= ovf, True, where(top < rel, False, latch))
                trips += new & ~latch
                latch = new
                latch_on = bool(latch.any())
                n_lock += latch
            ua = clip(u, lo, hi) if must_clip else u
            if latch_on:
                ua = where(latch, 0.0, ua)
            if not isfinite(np.sum(ua)):  # a NaN or ±inf somewhere (or a sum that overflows: exact either way)
                ua = where(isfinite(ua), ua, 0.0)
            if cdist:
                q, o = 0.0, 1.0
                for e in act_at.get(k, ()):
                    fld, a = amps[e]
                    if fld == "q_cm3_s":
                        q = q + a
                    else:
                        o = o * a
            else:
                q, o = Q[k], O[k]
            h1, h2 = plant_step(h1, h2, ua, q, o, k_true, ts, sub)
            if trace:
                U[k], H1[k + 1], H2[k + 1] = u, h1, h2
        a1, a2, au = C1[:m], C2[:m], CU[:m]
        mb.update(sch.t[k0:k0 + m], M1[:m], M2[:m], sch.r[k0:k0 + m], au)
        n_dry1 += np.count_nonzero(a1 < DRY_CM, axis=0)
        n_dry2 += np.count_nonzero(a2 < DRY_CM, axis=0)
        n_sat += np.count_nonzero((au <= lo) | (au >= hi), axis=0)
    out = mb.result()
    out.update(interlock_trips=trips.astype(np.float64), interlock_s=n_lock * ts, dry1_s=n_dry1 * ts, dry2_s=n_dry2 * ts,
               sat_s=n_sat * ts, final_h1_cm=np.asarray(h1, dtype=np.float64).copy(),
               final_h2_cm=np.asarray(h2, dtype=np.float64).copy())
    if trace:
        out.update(t=sch.t, r=sch.r, h1=H1, h2=H2, u=U, y1=Y1, y2=Y2)
    return out


__all__ = ["DRY_CM", "FAILURE_COLUMNS", "SafetyLimits", "noise_rng", "run_block"]
