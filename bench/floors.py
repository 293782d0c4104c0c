"""The floors the simulation benches divide by: the closed loop at its barest, from the kernels alone.

A floor is the law's step and the plant's RK4 step in a loop over precomputed inputs, nothing else:
no safety kernel, no sensors, no trace, no metrics, no result. What the product's loop costs beyond
it (``simulate``, the batch engine) is the product's own overhead, and its ratio to the floor,
measured in the same run under the same load, is the figure a change must not make worse.

Used by bench/bench_simulate.py and bench/bench_sweep.py; imports only the kernels (the law
registry, the plant model, the reference profile), so the floor is the same code in any tree.
"""

from __future__ import annotations

import time

import msgspec
import numpy as np

from agents.kernels import reference as ref_kernel
from agents.kernels.laws import LAWS
from agents.kernels.plant import model as plant_model


class _Sample:
    """What a law reads of a levels / reference sample (the attributes of the bus messages)."""

    __slots__ = ("t", "seq", "h1", "h2", "r", "r_dot", "r_ddot")


def _inputs(sc):
    """t, r, ṙ, r̈, q_in, outlet scale of every sample k = 0..N-1, as lists of floats."""
    tab = ref_kernel.table(sc.reference)
    t = [k * sc.ts_s for k in range(sc.n_samples)]
    refs = [ref_kernel.reference(x, tab) for x in t]
    dists = [ref_kernel.disturbance(x, sc.disturbances) for x in t]
    return (t, [r.r for r in refs], [r.r_dot for r in refs], [r.r_ddot for r in refs],
            [d.q_in for d in dists], [d.outlet1_scale for d in dists])


def _loop(spec, P, k_true, sc, h1, h2) -> tuple[float, object]:
    """The bare loop from levels (h1, h2) (floats or arrays of B); (wall s, final h1)."""
    T, R, RD, RDD, Q, O = _inputs(sc)
    smp, ref = _Sample(), _Sample()
    smp.t, smp.seq, smp.h1, smp.h2 = 0.0, 0, h1, h2
    law_step, plant_step, ts, sub = spec.step, plant_model.step, float(sc.ts_s), int(sc.substeps)
    t0 = time.perf_counter()
    state = spec.init(P, smp)
    for k in range(sc.n_samples):
        smp.t = ref.t = T[k]
        smp.seq = ref.seq = k
        smp.h1, smp.h2 = h1, h2
        ref.r, ref.r_dot, ref.r_ddot = R[k], RD[k], RDD[k]
        u, state, _ = law_step(smp, ref, state, P)
        h1, h2 = plant_step(h1, h2, u, Q[k], O[k], k_true, ts, sub)
    return time.perf_counter() - t0, h1


def single(sc, law: str) -> float:
    """Wall time (s) of the bare float loop of ``law`` on ``sc``."""
    spec, cfg = LAWS[law], sc.gains(law)
    P = spec.prepare(cfg, plant_model.coefficients(sc.model_params()), sc.ts_s)
    k_true = plant_model.coefficients(sc.plant_params())
    return _loop(spec, P, k_true, sc, float(sc.initial.h1_cm), float(sc.initial.h2_cm))[0]


def batch(sc, law: str, plant: dict[str, np.ndarray]) -> float:
    """Wall time (s) of the bare numpy loop of ``law`` over B plants (PlantParams field → B values)."""
    spec, cfg = LAWS[law], sc.gains(law)
    P = spec.prepare(cfg, plant_model.coefficients(sc.model_params()), sc.ts_s)
    b = len(next(iter(plant.values())))
    base = sc.plant_params()
    ks = [plant_model.coefficients(msgspec.structs.replace(base, **{f: float(v[i]) for f, v in plant.items()}))
          for i in range(b)]
    k_true = plant_model.Coeffs(*(np.array([getattr(k, f) for k in ks], dtype=np.float64)
                                  if len({getattr(k, f) for k in ks}) > 1 else getattr(ks[0], f)
                                  for f in plant_model.Coeffs._fields))
    return _loop(spec, P, k_true, sc, np.full(b, float(sc.initial.h1_cm)), np.full(b, float(sc.initial.h2_cm)))[0]
