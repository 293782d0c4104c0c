"""``twotank tune LAW [--scenario S] [--uncertainty SPEC|MODEL.toml] [--budget N] [--out gains.toml]``:
gains that minimise a robust objective over a sample of plants, with CMA-ES (``cma``, the
``sweep`` extra; a grid for one gain), every generation evaluated as one batch of the batch engine
(agents.loop.batch: population × plants). The scenario defaults to ``paper-external``.

Objective (lower is better), the mean over the sample of plants of

    J_i = IAE_i + w_tv·TV(u)_i + w_os·max(0, overshoot_max_i − os_free) + w_ovf·(interlock_s_i + time_above_29_i)

IAE in cm·s (tracking error, eq. 47's |h1 − r| integrated), TV(u) in V (the chattering figure,
of the voltage applied, measured with the plants' sensor noise: what the pump gets on a rig),
overshoot_max the largest eq. 48 overshoot over the plateaus (%), interlock_s / time_above_29
in s; the weights and os_free are options (defaults: w_tv = 0.05 cm·s/V, w_os = 20 cm·s per %,
os_free = 2 %, w_ovf = 1000 cm·s per s).

Search space: bc k1, k2; ibc k1, k2, ki; ntsmc L, μ, β, φ (+ ε for ntsmc-smooth); any other
law every float gain whose default is > 0 (pump limits, level floor and an unused observer's
gains aside); ``--fix FIELD`` keeps one at its value. Searched on a log scale within ``[default/10,
default·10]`` (``--range``). For ``ibc`` the integral gain is searched as a fraction f of the
Routh–Hurwitz bound at the highest set point of the scenario, ki = f·(α + k1)(α + k2) with
α = c2/(2√r_max) of the controller's model, 0.01 ≤ f ≤ 0.9: every candidate is inside the
linearised loop's stability region (agents/kernels/laws/backstepping.py).

Plants: ``--plants`` draws for tuning and ``--holdout`` others (a different seed) on which the
defaults and the tuned gains are compared at the end (with the same sensors); the draws come from
a model file (``--uncertainty MODEL.toml``, ``twotank identify``'s: its plant ± its
``[uncertainty]``, read through its ``[sensors]``, :func:`agents.loop.plants.plants_from_model`;
the model file is then the controller's model too), the uncertainty spec's ``vary`` tables (a
sweep spec, random distributions only) or, by default, the pump constant and both outlet areas
uniform within ±15 % of the model. They read through noisy sensors: the model file's, the
spec's ``sensors.*`` keys, the scenario's ``[sensors]``, else a 10-bit ADC's (quantum 0.0457 cm,
noise 0.023 cm: :data:`agents.loop.plants.ADC10_SENSORS`); ``--noise-std`` / ``--quantum``
replace them. A searched gain that ends within 5 % of a search bound is named in a warning (the
optimum may lie beyond it). The result is a gains file
(``law = "…"`` + the law's fields) that a scenario (``[controllers.ibc] file = "…"``), a deploy
file (``gains = { file = "…" }``) or a sweep spec (``{name = "…", law = "…", file = "…"}``) takes.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import math
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from agents.kernels.laws import LawSpec, parse_ref, resolve as resolve_law
from agents.core.config import ConfigError, read_toml
from agents.kernels.plant import sensors as sensor_kernel
from agents.kernels.plant.model import coefficients
from agents.loop.plants import ADC10_SENSORS, SENSOR_COLUMNS, plants_from_model
from agents.loop.scenario import load_scenario, read_model_file
from agents.apps.sweep import spec as S
from agents.loop.batch import concat, run_block

#: Gains that are limits or guards, never tuned.
NOT_TUNED = {"u_min_v", "u_max_v", "h_floor_cm", "int_band_cm"}

#: The searched gains of the paper's laws (others: every float gain > 0 but NOT_TUNED, and the
#: observer's ``obs_*`` only when the law uses its observer).
TUNED = {"bc": ("k1_per_s", "k2_per_s"), "ibc": ("k1_per_s", "k2_per_s", "ki_per_s2"),
         "ntsmc": ("L", "mu", "beta", "phi_boundary"), "ntsmc-smooth": ("L", "mu", "beta", "phi_boundary", "eps_e2")}


@dataclass(frozen=True)
class Weights:
    """The objective's weights (see the module docstring)."""

    tv: float = 0.05
    overshoot: float = 20.0
    overshoot_free_pct: float = 2.0
    overflow: float = 1000.0


def objective(res: dict[str, np.ndarray], w: Weights) -> np.ndarray:
    """J per variant (cm·s) from a block's columns."""
    os_cols = [v for k, v in res.items() if k.startswith("p") and k.endswith(".overshoot_pct")]
    os_max = np.fmax.reduce(np.stack(os_cols), axis=0) if os_cols else np.zeros_like(res["iae_cm_s"])
    os_max = np.nan_to_num(os_max, nan=0.0)
    j = (res["iae_cm_s"] + w.tv * res["tv_u_v"] + w.overshoot * np.maximum(0.0, os_max - w.overshoot_free_pct)
         + w.overflow * (res["interlock_s"] + res["time_above_29_s"]))
    return np.where(np.isfinite(j), j, 1e12)


@dataclass
class Space:
    """The search space of a law: names, log-bounds, and the ibc ki-fraction rule."""

    law: str
    base: Any            # the gains struct the search starts from
    names: list[str]     # searched fields (for ibc, "ki_per_s2" stands for the fraction f)
    lo: np.ndarray       # bounds of the searched coordinates (log10 of the value; f for ibc's ki)
    hi: np.ndarray
    x0: np.ndarray
    ki_alpha: float | None = None  # ibc: α at the highest set point of the scenario

    def gains(self, x: np.ndarray) -> dict[str, float]:
        """The gain values of one point x of the search space."""
        out = {}
        for n, v in zip(self.names, x):
            if self.ki_alpha is not None and n == "ki_per_s2":
                continue
            out[n] = float(10.0 ** v)
        if self.ki_alpha is not None:
            f = float(x[self.names.index("ki_per_s2")])
            k1 = out.get("k1_per_s", self.base.k1_per_s)
            k2 = out.get("k2_per_s", self.base.k2_per_s)
            out["ki_per_s2"] = f * (self.ki_alpha + k1) * (self.ki_alpha + k2)
        return out


def space(law: str, base, scenario, *, fix=(), span: float = 10.0) -> Space:
    """The search space of ``law`` around the gains ``base`` (see the module docstring)."""
    observer = getattr(base, "h2_from", "sensor") != "sensor"
    names = [f for f in type(base).__struct_fields__
             if f not in NOT_TUNED and f not in fix and type(getattr(base, f)) is float and getattr(base, f) > 0.0
             and (f in TUNED[law] if law in TUNED else (observer or not f.startswith("obs_")))]
    alpha = None
    if law == "ibc" and "ki_per_s2" not in fix:
        if "ki_per_s2" not in names:
            names.append("ki_per_s2")
        r_max = max(p[1] for p in scenario.reference.points)
        alpha = coefficients(scenario.model_params()).c2 / (2.0 * math.sqrt(r_max))
    if not names:
        raise ConfigError(f"tune: law {law!r} has no gain to tune (fields: {', '.join(type(base).__struct_fields__)})")
    lo, hi, x0 = [], [], []
    for n in names:
        if alpha is not None and n == "ki_per_s2":
            bound = (alpha + base.k1_per_s) * (alpha + base.k2_per_s)
            f0 = min(max(base.ki_per_s2 / bound, 0.01), 0.9)
            lo.append(0.01), hi.append(0.9), x0.append(f0)
        else:
            v = math.log10(getattr(base, n))
            lo.append(v - math.log10(span)), hi.append(v + math.log10(span)), x0.append(v)
    return Space(law, base, names, np.array(lo), np.array(hi), np.array(x0), alpha)


#: The tuning plants without an uncertainty spec or model file: pump constant and both outlet areas
#: uniform within ±15 % of the model.
DEFAULT_VARY = {f"plant.{f}": S.Uniform(0.85, 1.15) for f in ("Kp_scale", "s1_scale", "s2_scale")}


def sensors_of(scenario, noise_std_cm: float | None = None, quantum_cm: float | None = None):
    """The sensors the tuning plants read through when the uncertainty gives none: the scenario's
    ``[sensors]`` when it has noise or quantisation, else :data:`agents.loop.plants.ADC10_SENSORS`
    (a 10-bit ADC); ``noise_std_cm`` / ``quantum_cm`` replace either (cm)."""
    sens = scenario.sensors if sensor_kernel.active(scenario.sensors) else ADC10_SENSORS
    over = {k: v for k, v in (("noise_std_cm", noise_std_cm), ("quantum_cm", quantum_cm)) if v is not None}
    return msgspec.structs.replace(sens, **over) if over else sens


def plant_sample(spec: S.SweepSpec | None, scenario, n: int, seed: int, sensors=None) -> dict[str, dict[str, np.ndarray]]:
    """``n`` plants as batch-engine columns: the uncertainty spec's random vary keys (plant,
    model, sensors, initial, disturbances, delay), or Kp, s1, s2 uniform ±15 % by default; read
    through ``sensors`` (default :func:`sensors_of`) unless the spec varies the sensors itself."""
    if spec is None:
        spec = S.SweepSpec(scenario="-", laws=["bc"], vary=dict(DEFAULT_VARY))
    axes = [k for k, d in spec.vary.items() if type(d) in (S.Grid, S.ListOf)]
    if axes:
        raise ConfigError(f"tune --uncertainty: grid / list variables are design axes, not uncertainty: {', '.join(axes)}")
    des = S.design(msgspec.structs.replace(spec, variants=n, seed=seed))
    cols: dict[str, dict] = {}
    for k, v in des.values.items():
        key = S.classify(k, scenario)
        if key.group in ("scenario", "gains"):
            raise ConfigError(f"tune --uncertainty: {k!r} cannot vary in a tuning sample (plant, model, sensors, "
                              "initial, disturbance amplitudes and delay_samples can)")
        if key.group == "delay":
            cols.setdefault("delay", {})["samples"] = v.astype(np.int64)
        else:
            cols.setdefault(key.group, {})[key.field] = v
    if "sensors" not in cols:
        sens = sensors or sensors_of(scenario)
        cols["sensors"] = {f: np.full(n, float(getattr(sens, f))) for f in SENSOR_COLUMNS}
    return cols


def model_sample(model_file: str, n: int, seed: int, sensors=None) -> dict[str, dict[str, np.ndarray]]:
    """``n`` plants of a model file (:func:`agents.loop.plants.plants_from_model`) as batch columns:
    its plant ± its uncertainty, read through its sensors (or ``sensors``, when given)."""
    return plants_from_model(model_file, n, seed, sensors=sensors).cols


def is_model_file(path: str | Path) -> bool:
    """True when ``path`` is a model file (plant fields, ``[uncertainty]``), False for a sweep spec
    (it names a scenario and laws)."""
    doc = read_toml(path)
    return "laws" not in doc and "scenario" not in doc


def evaluate(scenario, base, gains_list: list[dict[str, float]], plants, n: int, w: Weights, seed: int,
             *, pool=None) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    """Mean J of each candidate (one batch: candidates × plants, split over ``pool``), and each
    candidate's per-plant columns."""
    m = len(gains_list)
    cols: dict[str, dict] = {g: {f: np.tile(v, m) for f, v in d.items()} for g, d in plants.items()}
    names = sorted({k for g in gains_list for k in g})
    cols["gains"] = {f: np.repeat([g.get(f, getattr(base, f)) for g in gains_list], n) for f in names}
    ids = np.tile(np.arange(n), m)
    b = m * n
    if pool is None:
        res = run_block(scenario, base, cols, b, variant_ids=ids, seed=seed).columns
    else:
        k = pool._max_workers
        cuts = np.linspace(0, b, k + 1).astype(int)
        parts = [pool.submit(run_block, scenario, base, _slice(cols, lo, hi), int(hi - lo), variant_ids=ids[lo:hi],
                             seed=seed) for lo, hi in zip(cuts[:-1], cuts[1:]) if hi > lo]
        res = concat([p.result() for p in parts]).columns
    j = objective(res, w).reshape(m, n)
    per = [{c: v.reshape(m, n)[i] for c, v in res.items() if np.ndim(v) == 1 and v.shape[0] == b} for i in range(m)]
    return j.mean(axis=1), per


def _slice(cols, lo, hi):
    return {g: {f: v[lo:hi] for f, v in d.items()} for g, d in cols.items()}


def bound_warnings(sp: Space, gains: dict[str, float], near: float = 0.95) -> list[str]:
    """A line per searched gain that ended within ``near`` of a search bound (value/upper ≥ near or
    lower/value ≥ near; for ibc's ki its fraction of the Routh–Hurwitz bound): the optimum may lie
    beyond it — widen ``--range`` (or the law's defaults) and tune again."""
    out = []
    for j, n in enumerate(sp.names):
        if sp.ki_alpha is not None and n == "ki_per_s2":
            k1 = gains.get("k1_per_s", sp.base.k1_per_s)
            k2 = gains.get("k2_per_s", sp.base.k2_per_s)
            v, lo, hi, what = gains[n] / ((sp.ki_alpha + k1) * (sp.ki_alpha + k2)), sp.lo[j], sp.hi[j], "fraction of the stability bound"
        else:
            v, lo, hi, what = gains[n], 10.0 ** sp.lo[j], 10.0 ** sp.hi[j], "value"
        if v / hi >= near:
            out.append(f"{n} ended at {100 * v / hi:.0f} % of its upper search bound ({what} {v:.4g}, bound {hi:.4g}): "
                       "the optimum may lie beyond it (widen --range, or --fix it)")
        elif lo / v >= near:
            out.append(f"{n} ended at {100 * lo / v:.0f} % of its lower search bound ({what} {v:.4g}, bound {lo:.4g}): "
                       "the optimum may lie below it (widen --range, or --fix it)")
    return out


def samples(scenario, uncertainty, model_file, sensors, plants: int, holdout: int, seed: int):
    """(the tuning plants, the held-out plants) as batch columns: from ``model_file`` (a model
    file's plant ± its uncertainty), else ``uncertainty`` (a sweep spec) or the default ±15 %; read
    through ``sensors`` (None: the model file's, the spec's or :func:`sensors_of`)."""
    if model_file is not None:
        return (model_sample(model_file, plants, seed * 2 + 1, sensors),
                model_sample(model_file, holdout, seed * 2 + 2, sensors))
    sens = sensors or sensors_of(scenario)
    return (plant_sample(uncertainty, scenario, plants, seed * 2 + 1, sens),
            plant_sample(uncertainty, scenario, holdout, seed * 2 + 2, sens))


def tune(law: str | LawSpec, scenario, *, uncertainty: S.SweepSpec | None = None, model_file: str | None = None,
         sensors=None, budget: int = 120, plants: int = 24, holdout: int = 200, seed: int = 0,
         weights: Weights = Weights(), fix=(), span: float = 10.0, popsize: int | None = None, workers: int = 1,
         log=print) -> dict[str, Any]:
    """Tune ``law`` (a registered name, or a LawSpec: a law file's) on ``scenario`` (see the module
    docstring); returns the tuned gains struct, the search history, the gains that ended at a search
    bound and the held-out comparison."""
    spec = law if isinstance(law, LawSpec) else resolve_law(law)
    law = spec.name
    base = scenario.gains(spec)
    sp = space(law, base, scenario, fix=fix, span=span)
    train, test = samples(scenario, uncertainty, model_file, sensors, plants, holdout, seed)
    pool = None
    if workers > 1:
        pool = cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
    t0 = time.perf_counter()
    try:
        j0, _ = evaluate(scenario, base, [sp.gains(sp.x0)], train, plants, weights, seed, pool=pool)
        noise = train["sensors"]
        log(f"tune {law}: {len(sp.names)} gains ({', '.join(sp.names)}), {plants} plants, sensor noise "
            f"{_span(noise.get('noise_std_cm'))} cm, quantum {_span(noise.get('quantum_cm'))} cm, budget {budget} "
            f"evaluations; start J = {j0[0]:.1f}")
        best, hist = _search(sp, scenario, base, train, plants, weights, seed, budget, popsize, pool, log, t0)
        if best[1] is None or best[0] >= j0[0]:
            best = (float(j0[0]), sp.gains(sp.x0))
        tuned = msgspec.structs.replace(base, **best[1])
        spec.prepare(tuned, coefficients(scenario.model_params()), scenario.ts_s)  # the law's own checks
        jd, pd = evaluate(scenario, base, [{}], test, holdout, weights, seed + 7919, pool=pool)
        jt, pt = evaluate(scenario, base, [best[1]], test, holdout, weights, seed + 7919, pool=pool)
    finally:
        if pool is not None:
            pool.shutdown()
    warn = bound_warnings(sp, best[1])
    for w in warn:
        log(f"tune {law}: warning: {w}")
    return {"law": law, "base": base, "tuned": tuned, "names": sp.names, "train_J": best[0], "start_J": float(j0[0]),
            "history": hist, "holdout": {"default": (float(jd[0]), pd[0]), "tuned": (float(jt[0]), pt[0])},
            "weights": weights, "plants": plants, "n_holdout": holdout, "wall_s": time.perf_counter() - t0,
            "ki_alpha": sp.ki_alpha, "at_bounds": warn, "noise": _noise_of(test)}


def _grid(sp: Space, scenario, base, train, plants, weights, seed, budget, popsize, pool, log):
    """One searched gain: ``budget`` points evenly over its (log) range, ``popsize`` (default 8)
    per batch: ((best J, its gains), the history)."""
    zs = np.linspace(0.0, 1.0, max(budget, 2))
    per = popsize or 8
    best, hist = (math.inf, None), []
    for gen, lo in enumerate(range(0, len(zs), per), 1):
        cands = [sp.gains(sp.lo + z * (sp.hi - sp.lo)) for z in zs[lo:lo + per]]
        js, _ = evaluate(scenario, base, cands, train, plants, weights, seed, pool=pool)
        i = int(np.argmin(js))
        if js[i] < best[0]:
            best = (float(js[i]), cands[i])
        hist.append({"generation": gen, "evaluations": min(lo + per, len(zs)), "best_J": best[0],
                     "gen_best_J": float(js[i])})
        log(f"  grid {gen}: {hist[-1]['evaluations']}/{len(zs)} points, best J {best[0]:.1f}")
    return best, hist


def _span(x) -> str:
    """'a' or 'a–b' for the values of a column (cm)."""
    if x is None or not len(x):
        return "0"
    lo, hi = float(np.min(x)), float(np.max(x))
    return f"{lo:.3g}" if lo == hi else f"{lo:.3g}–{hi:.3g}"


def _noise_of(cols) -> str:
    """The sensors of a sample, for the comparison's header."""
    s = cols.get("sensors", {})
    return f"sensor noise {_span(s.get('noise_std_cm'))} cm, quantum {_span(s.get('quantum_cm'))} cm"


def _search(sp: Space, scenario, base, train, plants, weights, seed, budget, popsize, pool, log, t0):
    """CMA-ES over the search space's unit cube: ((best J, its gains), the history)."""
    import cma  # lazy: cma is the optional extra [sweep], and ~1.3 s of import: only a tuning run pays

    width = sp.hi - sp.lo
    z0 = (sp.x0 - sp.lo) / width  # CMA searches [0, 1]^d
    if len(z0) == 1:  # CMA-ES needs two dimensions at least: one gain is a grid over its range
        return _grid(sp, scenario, base, train, plants, weights, seed, budget, popsize, pool, log)
    opts = {"bounds": [[0.0] * len(z0), [1.0] * len(z0)], "seed": seed + 1, "maxfevals": budget, "verbose": -9}
    if popsize:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(list(z0), 0.2, opts)
    best, hist, gen = (math.inf, None), [], 0
    while not es.stop():
        zs = es.ask()
        cands = [sp.gains(sp.lo + np.clip(z, 0, 1) * width) for z in zs]
        js, _ = evaluate(scenario, base, cands, train, plants, weights, seed, pool=pool)
        es.tell(zs, js.tolist())
        gen += 1
        i = int(np.argmin(js))
        if js[i] < best[0]:
            best = (float(js[i]), cands[i])
        hist.append({"generation": gen, "evaluations": es.countevals, "best_J": best[0], "gen_best_J": float(js[i])})
        el = time.perf_counter() - t0
        eta = el / es.countevals * max(budget - es.countevals, 0)
        log(f"  generation {gen}: {es.countevals}/{budget} evaluations, best J {best[0]:.1f}, "
            f"{el:.0f} s, ETA {eta:.0f} s")
    return best, hist


def compare_table(r: dict[str, Any]) -> str:
    """Defaults vs tuned on the held-out plants: J and its parts (mean, p95), failures."""
    rows = [("J (objective)", None), ("iae_cm_s", "median"), ("iae_cm_s", "mean"), ("tv_u_v", "median"),
            ("tv_u_v", "mean"), ("steady_error_max_pct", "p95"), ("overshoot_max_pct", "p95"), ("interlock_s", "mean"),
            ("sat_s", "mean")]
    d, t = r["holdout"]["default"], r["holdout"]["tuned"]
    lines = [f"held-out plants ({r['n_holdout']}, not used for tuning; {r.get('noise', 'no sensor noise')}): "
             f"defaults vs tuned {r['law']}",
             f"  {'':<26}{'default':>14}{'tuned':>14}"]
    for name, stat in rows:
        if name.startswith("J"):
            a, b = d[0], t[0]
            label = name
        else:
            a, b = _stat(d[1], name, stat), _stat(t[1], name, stat)
            label = f"{name} ({stat})"
        lines.append(f"  {label:<26}{a:>14.4g}{b:>14.4g}")
    lines.append("  gains:")
    for n in r["names"]:
        lines.append(f"    {n:<22}{getattr(r['base'], n):>14.5g}{getattr(r['tuned'], n):>14.5g}")
    lines += [f"  warning: {w}" for w in r.get("at_bounds", [])]
    return "\n".join(lines)


def _stat(cols: dict[str, np.ndarray], name: str, stat: str) -> float:
    if name in cols:
        x = cols[name]
    else:  # the derived worst-over-plateaus columns
        fld = {"steady_error_max_pct": ".steady_error_pct", "overshoot_max_pct": ".overshoot_pct"}[name]
        x = np.fmax.reduce(np.stack([v for k, v in cols.items() if k.startswith("p") and k.endswith(fld)]), axis=0)
    x = x[~np.isnan(x)]
    if not x.size:
        return math.nan
    if stat == "mean":
        return float(np.mean(x))
    return float(np.percentile(x, 50 if stat == "median" else 95, method="inverted_cdf"))


def write_gains(path: str | Path, r: dict[str, Any], command: str) -> Path:
    """The gains file: a comment header (command, objective, tuning plants and their noise,
    held-out figures, gains at a search bound), ``law = "…"`` and every field of the tuned gains
    struct (TOML)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    (d, dc), (t, tc) = r["holdout"]["default"], r["holdout"]["tuned"]
    w = r["weights"]
    med = lambda c, n: _stat(c, n, "median")  # noqa: E731
    lines = [f"# Gains of {r['law']} tuned by: {command}",
             f"# objective: mean over {r['plants']} plants of IAE + {w.tv}*TV(u) + {w.overshoot}*max(0, overshoot_max - "
             f"{w.overshoot_free_pct} %) + {w.overflow}*(interlock_s + time_above_29_s), {r.get('noise', '')}",
             f"# held-out ({r['n_holdout']} other plants, the same sensors): J {d:.1f} with the defaults, {t:.1f} tuned; "
             f"median IAE {med(dc, 'iae_cm_s'):.1f} -> {med(tc, 'iae_cm_s'):.1f} cm·s, "
             f"median TV(u) {med(dc, 'tv_u_v'):.0f} -> {med(tc, 'tv_u_v'):.0f} V",
             *[f"# warning: {x}" for x in r.get("at_bounds", [])],
             "# Use: a scenario's [controllers.<law>] file = \"...\", a deploy file's gains = { file = \"...\" },",
             "# or a sweep spec's laws entry {name = \"...\", law = \"...\", file = \"...\"} (paths relative to that file).",
             f'law = "{r["law"]}"']
    for f in type(r["tuned"]).__struct_fields__:
        v = getattr(r["tuned"], f)
        lines.append(f"{f} = {v!r}" if not isinstance(v, str) else f'{f} = "{v}"')
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


#: The scenario ``twotank tune`` tunes on when none is given: the paper's profile with its inflows.
DEFAULT_SCENARIO = "paper-external"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="twotank tune", formatter_class=argparse.RawDescriptionHelpFormatter,
                                 description="Tune a law's gains for a robust objective over a sample of plants "
                                             "(CMA-ES over the batch kernel).", epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("law", metavar="LAW", help="a registered law's name, or a law file (path/to/my_pi.py[:attr], "
                    "relative to the working directory)")
    ap.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="S",
                    help=f"a scenario name or path (default {DEFAULT_SCENARIO})")
    ap.add_argument("--uncertainty", metavar="SPEC|MODEL.toml",
                    help="the plants: a sweep spec whose random vary tables give them, or a model file "
                         "(`twotank identify`'s: its plant ± its [uncertainty], through its [sensors]; it is "
                         "the controller's model too)")
    ap.add_argument("--noise-std", type=float, metavar="CM", dest="noise_std",
                    help="the tuning plants' sensor noise, cm (default: the model file's, the scenario's, "
                         "else a 10-bit ADC's: 0.023 cm)")
    ap.add_argument("--quantum", type=float, metavar="CM",
                    help="the tuning plants' sensor quantum, cm (default: as --noise-std; a 10-bit ADC: 0.0457 cm)")
    ap.add_argument("--budget", type=int, default=120, metavar="N", help="objective evaluations (candidates)")
    ap.add_argument("--plants", type=int, default=24, help="plants the objective averages over")
    ap.add_argument("--holdout", type=int, default=200, help="other plants for the final comparison")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", metavar="gains.toml", help="write the tuned gains there")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                    help="scenario override (as twotank simulate --set)")
    ap.add_argument("--fix", action="append", default=[], metavar="FIELD", help="keep this gain at its value")
    ap.add_argument("--range", type=float, default=10.0, dest="span", help="search within default/R .. default*R")
    ap.add_argument("--popsize", type=int)
    ap.add_argument("--workers", type=int, default=1)
    for f, d in (("tv", Weights.tv), ("overshoot", Weights.overshoot), ("overshoot-free", Weights.overshoot_free_pct),
                 ("overflow", Weights.overflow)):
        ap.add_argument(f"--w-{f}", type=float, default=d, dest=f"w_{f.replace('-', '_')}")
    return ap


def cli(argv: list[str]) -> int:
    """``twotank tune``: see ``twotank tune --help``."""
    a = _parser().parse_args(argv)
    try:
        spec = resolve_law(parse_ref(a.law))
        if a.budget < 1 or a.plants < 1 or a.holdout < 1:
            raise ConfigError("--budget, --plants and --holdout must be >= 1")
        for name, v in (("--noise-std", a.noise_std), ("--quantum", a.quantum)):
            if v is not None and not (math.isfinite(v) and 0.0 <= v <= 10.0):
                raise ConfigError(f"{name} must be a number of cm in 0..10, got {v!r}")
        model, unc = None, None
        if a.uncertainty and is_model_file(a.uncertainty):
            model = str(Path(a.uncertainty).resolve())
            read_model_file(model)  # a bad model file is named before anything runs
        elif a.uncertainty:
            unc = S.load_spec(a.uncertainty)
        sc = load_scenario(a.scenario, ([f"model.file={json.dumps(model)}"] if model else []) + a.overrides,
                           laws=[spec])
        try:
            import cma  # probe: is the optional extra [sweep] installed?  # noqa: F401
        except ImportError:
            raise ConfigError("tune needs cma: pip install 'twotank-lab[sweep]'") from None
        sens = None
        if a.noise_std is not None or a.quantum is not None:
            sens = sensors_of(sc, a.noise_std, a.quantum) if model is None else msgspec.structs.replace(
                read_model_file(model).sensors or ADC10_SENSORS,
                **{k: v for k, v in (("noise_std_cm", a.noise_std), ("quantum_cm", a.quantum)) if v is not None})
        w = Weights(a.w_tv, a.w_overshoot, a.w_overshoot_free, a.w_overflow)
        r = tune(spec, sc, uncertainty=unc, model_file=model, sensors=sens, budget=a.budget, plants=a.plants,
                 holdout=a.holdout, seed=a.seed, weights=w, fix=a.fix, span=a.span, popsize=a.popsize,
                 workers=a.workers)
    except (ConfigError, ValueError) as e:
        print(f"twotank tune: error: {e}", file=sys.stderr)
        return 2
    print()
    print(compare_table(r))
    print(f"\n{r['wall_s']:.1f} s")
    if a.out:
        p = write_gains(a.out, r, "twotank tune " + " ".join(argv))
        print(f"wrote {p}")
    return 0
