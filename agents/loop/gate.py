"""The safety gate's simulation: a law on many plants around the rig's model, on the batch engine,
and the verdict — what stands between a law that has never met the rig and the real pump.

:func:`run_gate` runs the law of a gains struct on ``plants`` (:class:`Plants`: the batch
engine's per-variant columns of the true plant and of the sensors) under the scenario's profile and
disturbances, through the plant side's safety (clamp, non-finite commands held at 0 V, the
overflow interlock of the deploy file's ``[safety]``: :func:`agents.loop.batch.run_block`), and
holds every plant against the criteria of :class:`agents.core.limits.GateLimits` (the deploy
file's ``[gate]``). The run is refused when, on any plant,

- the overflow interlock trips (a reading at or above ``safety.overflow_cm``);
- a tank's true level is below :data:`agents.loop.batch.DRY_CM` for more than ``dry_share_max``
  of the run;
- the pump command sits at a pump limit for more than ``saturated_share_max`` of the run;
- TV(u) = Σ|u[k+1] − u[k]| exceeds ``tv_max_v_per_s`` per second of run;
- or the law raises.

Shares and rates are of max(duration, ``min_run_s``) (a short run's first climb is no verdict on
the law). Each failed criterion is one reason (a sentence with its figures and an example plant); the
figures (counts and worst values, units in the names) are in :class:`Verdict` either way.

Plants (:func:`spread_plants`): without an identified uncertainty, the model ``centre`` with its
pump constant and both outlet areas scaled by 1 + spread·N(0, 1) each (truncated at ±3 spread;
plant 0 is the centre itself), drawn from one generator seeded by ``seed`` (numpy's PCG64), so the
same deploy gives the same plants and the same verdict anywhere.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import time
from typing import Mapping, NamedTuple

import msgspec
import numpy as np

from agents.core.limits import GateLimits, SafetyLimits
from agents.kernels.laws.base import error_line
from agents.kernels.plant.model import PlantParams
from agents.loop.batch import DRY_CM, run_block

#: The plant fields the default spread varies (the pump constant, tank 1's and tank 2's outlet).
SPREAD_FIELDS = ("Kp_scale", "s1_scale", "s2_scale")


class Verdict(msgspec.Struct):
    """The gate's verdict: ``passed``; ``reasons``, one sentence per failed criterion (with its
    figures); ``figures``, name → value (units in the names: ``overflow_plants``,
    ``dry2_share_max``, ``tv_v_per_s_max`` …); ``gate``, what was run (plants, their source, the
    sensors, the scenario, the law)."""

    passed: bool
    reasons: list[str]
    figures: dict[str, float]
    gate: str


class Plants(NamedTuple):
    """``n`` plants for the batch engine: ``cols`` (``plant``: PlantParams field → (n,) values of
    the true plant; ``sensors``: ``noise_std_cm`` / ``quantum_cm`` → (n,)), and how they were
    drawn (``source``, for the verdict)."""

    n: int
    cols: dict[str, dict[str, np.ndarray]]
    source: str


def spread_plants(centre: PlantParams, n: int, spread: float, seed: int, *, name: str = "the model") -> Plants:
    """``n`` plants around ``centre``: Kp, s1, s2 each × (1 + spread·z), z ~ N(0, 1) truncated at
    ±3 (plant 0: the centre). ``name``: how the centre reads in the verdict."""
    if n < 1 or not (0.0 <= spread < 1.0 / 3.0):
        raise ValueError(f"gate: plants must be >= 1 and spread in [0, 1/3), got {n}, {spread!r}")
    rng = np.random.default_rng([int(seed), 0x6A7E])
    z = np.clip(rng.standard_normal((n, len(SPREAD_FIELDS))), -3.0, 3.0)
    z[0] = 0.0
    plant = {f: np.full(n, float(getattr(centre, f))) for f in PlantParams.__struct_fields__}
    for j, f in enumerate(SPREAD_FIELDS):
        plant[f] = plant[f] * (1.0 + spread * z[:, j])
    return Plants(n, {"plant": plant}, f"{name} with Kp, s1, s2 × (1 + {spread:g}·N(0, 1))")


def with_sensors(plants: Plants, noise_std_cm: float, quantum_cm: float) -> Plants:
    """``plants`` read through sensors of noise ``noise_std_cm`` (cm, std) rounded to ``quantum_cm`` (cm)."""
    sens = {"noise_std_cm": np.full(plants.n, float(noise_std_cm)), "quantum_cm": np.full(plants.n, float(quantum_cm))}
    return plants._replace(cols={**plants.cols, "sensors": sens})


def run_gate(scenario, law_cfg, plants: Plants, cfg: GateLimits, limits: SafetyLimits = SafetyLimits(),
             *, label: str = "") -> Verdict:
    """The law of gains ``law_cfg`` on ``plants`` under ``scenario`` (profile, disturbances, Ts,
    duration) and the plant side's ``limits``, held against ``cfg`` (the module docstring).
    ``label``: what the verdict says was gated (the rig, the law)."""
    sens = plants.cols.get("sensors", {})
    what = (f"{label + ': ' if label else ''}{plants.n} plants ({plants.source}), sensors "
            f"{_first(sens, 'noise_std_cm'):.3g} cm noise, {_first(sens, 'quantum_cm'):.3g} cm quantum; scenario "
            f"{scenario.name} ({scenario.duration_s:g} s at Ts = {scenario.ts_s:g} s)")
    t0 = time.perf_counter()
    try:
        out = simulate_plants(scenario, law_cfg, plants, cfg, limits)
    except Exception as e:  # noqa: BLE001 (the law's code runs here: whatever it raises refuses it)
        return Verdict(False, [f"the law raised in the gate's simulation (its step on arrays of {plants.n} plants): "
                               f"{error_line(e)}"], {"plants": float(plants.n)}, what)
    reasons, figures = judge(out, plants, scenario.duration_s, cfg, limits)
    figures["wall_s"] = time.perf_counter() - t0
    return Verdict(not reasons, reasons, figures, what)


def _block(args) -> dict[str, np.ndarray]:
    """Plants lo..hi of a gate (a worker's share): the batch engine's columns."""
    scenario, law_cfg, cols, lo, hi, seed, limits = args
    part = {g: {f: v[lo:hi] for f, v in c.items()} for g, c in cols.items()}
    return run_block(scenario, law_cfg, part, hi - lo, variant_ids=np.arange(lo, hi), seed=seed, limits=limits).columns


def simulate_plants(scenario, law_cfg, plants: Plants, cfg: GateLimits, limits: SafetyLimits) -> dict[str, np.ndarray]:
    """The batch engine's columns (one value per plant) of the law on ``plants``: in this process,
    or shared between ``cfg.workers`` spawned ones (each plant its own noise stream, keyed by its
    index: the same columns either way)."""
    w = max(1, min(cfg.workers, plants.n // 2))
    bounds = np.linspace(0, plants.n, w + 1).astype(int)
    jobs = [(scenario, law_cfg, plants.cols, int(lo), int(hi), cfg.seed, limits) for lo, hi in zip(bounds[:-1], bounds[1:])]
    if w == 1:
        return _block(jobs[0])
    with cf.ProcessPoolExecutor(w, mp_context=mp.get_context("spawn")) as ex:
        parts = list(ex.map(_block, jobs))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _first(cols: Mapping[str, np.ndarray], f: str) -> float:
    v = cols.get(f)
    return float(v[0]) if v is not None and len(v) else 0.0


def _plant(plants: Plants, i: int) -> str:
    """Plant i as its factors on plant 0 (the centre) where the plants differ."""
    cols = plants.cols["plant"]
    parts = [f"{f} ×{v[i] / v[0]:.3f}" for f, v in cols.items() if v[0] != 0 and v[i] != v[0]]
    return f"plant {i} ({', '.join(parts) or 'the centre'})"


def judge(out: Mapping[str, np.ndarray], plants: Plants, duration_s: float, cfg: GateLimits,
          limits: SafetyLimits) -> tuple[list[str], dict[str, float]]:
    """(reasons, figures) of the batch engine's columns ``out`` (one value per plant) against ``cfg``."""
    n, dur = plants.n, max(float(duration_s), cfg.min_run_s)  # s: what shares and rates are of
    trips, lock_s = out["interlock_trips"], out["interlock_s"]
    dry = {j: out[f"dry{j}_s"] / dur for j in (1, 2)}
    sat, tv = out["sat_s"] / dur, out["tv_u_v"] / dur
    fig = {"plants": float(n), "overflow_plants": float(np.count_nonzero(trips > 0)),
           "interlock_s_max": float(lock_s.max()), "dry1_share_max": float(dry[1].max()),
           "dry2_share_max": float(dry[2].max()), "saturated_share_max": float(sat.max()),
           "saturated_share_median": float(np.median(sat)), "tv_v_per_s_max": float(np.nanmax(tv)),
           "tv_v_per_s_median": float(np.nanmedian(tv))}
    reasons = []
    if fig["overflow_plants"]:
        i = int(np.argmax(lock_s))
        reasons.append(f"overflow: {fig['overflow_plants']:.0f} of {n} plants ({fig['overflow_plants'] / n:.1%}) trip "
                       f"the overflow interlock at {limits.overflow_cm:g} cm; on {_plant(plants, i)} it holds the "
                       f"pump at 0 V for {lock_s[i]:.0f} s ({trips[i]:.0f} trips)")
    for j in (1, 2):
        bad = dry[j] > cfg.dry_share_max
        if bad.any():
            i = int(np.argmax(dry[j]))
            reasons.append(f"tank {j} runs dry: below {DRY_CM:g} cm for up to {dry[j][i]:.0%} of the run "
                           f"({dry[j][i] * dur:.0f} s, on {_plant(plants, i)}) on {np.count_nonzero(bad)} of {n} "
                           f"plants (at most {cfg.dry_share_max:.0%} allowed)")
    bad = sat > cfg.saturated_share_max
    if bad.any():
        i = int(np.argmax(sat))
        reasons.append(f"pump at a limit ({limits.u_min_v:g} or {limits.u_max_v:g} V) for up to {sat[i]:.0%} of the "
                       f"run (on {_plant(plants, i)}) on {np.count_nonzero(bad)} of {n} plants (at most "
                       f"{cfg.saturated_share_max:.0%} allowed)")
    bad = ~(tv <= cfg.tv_max_v_per_s)
    if bad.any():
        i = int(np.nanargmax(tv)) if np.isfinite(tv).any() else int(np.argmax(bad))
        reasons.append(f"TV(u) up to {tv[i]:.3g} V/s ({tv[i] * dur:,.0f} V in {duration_s:g} s, on {_plant(plants, i)}) on "
                       f"{np.count_nonzero(bad)} of {n} plants (at most {cfg.tv_max_v_per_s:g} V/s allowed): the "
                       f"command chatters")
    return reasons, fig


__all__ = ["SPREAD_FIELDS", "Plants", "Verdict", "judge", "run_gate", "simulate_plants", "spread_plants", "with_sensors"]
