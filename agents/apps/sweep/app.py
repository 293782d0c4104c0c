"""``twotank sweep SPEC.toml --out DIR [--workers N] [--scheduler tcp://HOST:PORT]``: Monte-Carlo
and grid sweeps of a scenario over uncertain plants, models, sensors, disturbances, Ts and a
controller delay, for several laws, on the batch kernel (:mod:`agents.loop.batch`).

The work is cut into blocks (one law, one batch of at most ``block`` variants sharing the
scenario's structure); blocks run in this process, in ``--workers`` spawned processes, or on a
Dask distributed cluster (``--scheduler``, the ``dask`` extra). A variant's row does not depend
on where or in which block it ran, so the same spec gives the same rows, table and ranking bit
for bit on one core, several, or a cluster.

Outputs in DIR: ``runs.parquet`` (pyarrow, the ``sweep`` extra) and ``runs.csv``: one row per
(variant, law) with the sampled values and every metric; ``table.txt`` (what is printed: per
law median / p95 / worst of the report metrics, failure counts, the ranking); ``summary.json``
(the same figures, the spec, timings); ``figures/`` (ECDF and box plots per metric, the worst
variant's trace per law; matplotlib, the ``report`` extra).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import json
import math
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import msgspec
import numpy as np

from agents.core.config import ConfigError
from agents.loop.plants import PlantSample, plants_from_model
from agents.loop.scenario import load_scenario
from agents.kernels.reference import plateaus
from agents.apps.sweep import spec as S
from agents.core.result import Result
from agents.loop.batch import FAILURE_COLUMNS, run_block
from agents.kernels.batchmetrics import columns

#: Derived columns: the worst over a scenario's plateaus / disturbances (NaN → inf for times a
#: response never settled or a disturbance was never rejected).
DERIVED = {
    "steady_error_max_pct": ("p", "steady_error_pct", False),
    "overshoot_max_pct": ("p", "overshoot_pct", False),
    "settling_max_s": ("p", "settling_time_s", True),
    "rejection_max_s": ("d", "rejection_time_s", True),
    "peak_dev_max_cm": ("d", "peak_dev_cm", False),
}


@dataclass
class Plan:
    """Everything a sweep runs: the spec, the design, the laws, the structural groups of variants
    (scenario, indices) and the blocks."""

    spec: S.SweepSpec
    spec_path: Path
    design: S.Design
    laws: list[tuple[str, Any]]
    groups: list[tuple[Any, np.ndarray]]
    keys: dict[str, S.Key]
    blocks: list[tuple[int, int, np.ndarray]]  # (group index, law index, variant indices)
    duration_s: float
    #: the spec's model file's plants, one per random draw (None: no ``uncertainty``)
    plants: PlantSample | None = None

    @property
    def n_runs(self) -> int:
        return self.design.n * len(self.laws)


def _lit(v: float) -> str:
    """A TOML literal of a sampled value (integers without a fraction: int fields accept them)."""
    v = float(v)
    return str(int(v)) if v.is_integer() and abs(v) < 2**53 else repr(v)


def plan(spec: S.SweepSpec, spec_path: str | Path, *, workers: int = 1, scenario_overrides=()) -> Plan:
    """Check the spec against its scenario and cut the sweep into blocks (ConfigError naming the
    file and field of anything wrong: a key, a law, a sampled value out of its range)."""
    spec_path = Path(spec_path)
    ref = S.scenario_ref(spec, spec_path)
    model = S.uncertainty_path(spec, spec_path)
    fixed = [*([f"model.file={json.dumps(str(model))}"] if model else []), *spec.set, *scenario_overrides]
    try:
        plants = plants_from_model(model, spec.variants, spec.seed) if model else None
    except (ConfigError, ValueError) as e:
        raise ConfigError(f"{spec_path}: uncertainty: {e}") from None
    files = [lspec for _, lspec in S.spec_laws(spec, spec_path)]  # law files: their gains are typed too
    base = load_scenario(ref, fixed, laws=files)
    keys = {k: S.classify(k, base, files) for k in spec.vary}
    des = S.design(spec)
    laws = S.law_configs(spec, base, spec_path)
    has_sensors = "sensors" in getattr(type(base), "__struct_fields__", ())
    # every value a variant can take is checked where the scenario would check it, at its extremes
    for k, key in keys.items():
        vals = des.values[k]
        lo, hi = float(vals.min()), float(vals.max())
        if key.group in ("delay", "sensors") and not (key.group == "sensors" and has_sensors):
            if not (math.isfinite(lo) and lo >= 0.0):
                raise ConfigError(f"{spec_path}: vary.{k}: values must be >= 0, the design has {lo!r}")
            continue
        for v in (lo, hi):
            try:
                sc = load_scenario(ref, [*fixed, f"{k}={_lit(v)}"], laws=files)
                if key.group == "gains":
                    S.law_configs(spec, sc, spec_path)
            except ConfigError as e:
                raise ConfigError(f"{spec_path}: vary.{k} = {v!r}: {e}") from None
    for name in (spec.rank_by, *spec.report):
        _check_metric(name, base, spec_path)
    # structural groups: variants that share every scenario-level value
    skeys = [k for k, key in keys.items() if key.group == "scenario"]
    groups: list[tuple[Any, np.ndarray]] = []
    if skeys:
        combo = np.stack([des.values[k] for k in skeys], axis=1)
        uniq, inv = np.unique(combo, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        for gi, row in enumerate(uniq):
            sc = load_scenario(ref, [*fixed, *(f"{k}={_lit(v)}" for k, v in zip(skeys, row))], laws=files)
            groups.append((sc, np.nonzero(inv == gi)[0]))
    else:
        groups.append((base, np.arange(des.n)))
    blocks = []
    for gi, (sc, idx) in enumerate(groups):
        per = max(1, min(spec.block, math.ceil(len(idx) / max(workers, 1))))
        for lo in range(0, len(idx), per):
            for li in range(len(laws)):
                blocks.append((gi, li, idx[lo:lo + per]))
    return Plan(spec, spec_path, des, laws, groups, keys, blocks, float(base.duration_s), plants)


def _check_metric(name: str, scenario, spec_path) -> None:
    cols = columns(len(plateaus(scenario.reference, scenario.duration_s)), len(scenario.disturbances))
    known = [*cols, *FAILURE_COLUMNS, *DERIVED]
    if name not in known:
        raise ConfigError(f"{spec_path}: no metric column {name!r} (columns: {', '.join(known)})")


def block_payload(p: Plan, gi: int, li: int, idx: np.ndarray) -> tuple:
    """The arguments of one block for :func:`run_payload` (picklable: it goes to a worker)."""
    sc = p.groups[gi][0]
    label, cfg = p.laws[li]
    law = type(cfg).__struct_config__.tag
    cols: dict[str, dict] = {}
    if p.plants is not None:  # draw d's plant and sensors from the model file; vary keys on top
        d = p.design.draw[idx]
        cols = {g: {f: v[d] for f, v in group.items()} for g, group in p.plants.cols.items()}
    for k, key in p.keys.items():
        v = p.design.values[k][idx]
        if key.group == "scenario":
            continue
        if key.group == "gains":
            if key.field[0] != law:
                continue
            cols.setdefault("gains", {})[key.field[1]] = v
        elif key.group == "delay":
            cols.setdefault("delay", {})["samples"] = v.astype(np.int64)
        else:
            cols.setdefault(key.group, {})[key.field] = v
    return (sc, cfg, cols, len(idx), p.design.draw[idx], p.spec.seed, p.spec.safety)


def run_payload(payload: tuple) -> Result:
    """Run one block (what a worker process or a Dask worker executes): its batch Result (the
    figures of its variants in ``columns``, no trace)."""
    sc, cfg, cols, b, ids, seed, limits = payload
    return run_block(sc, cfg, cols, b, variant_ids=ids, seed=seed, limits=limits)


# ---------------------------------------------------------------------------------------------
# Execution: in process, worker processes, or a Dask cluster; results in plan order.


class Progress:
    """Runs done, rate and ETA on stderr, at most every ``every_s`` and at the end."""

    def __init__(self, total: int, stream=sys.stderr, every_s: float = 1.0, enabled: bool = True):
        self.total, self.done, self.stream, self.every, self.enabled = total, 0, stream, every_s, enabled
        self.t0 = time.perf_counter()
        self._last = -math.inf

    def add(self, n: int) -> None:
        self.done += n
        now = time.perf_counter()
        if not self.enabled or (now - self._last < self.every and self.done < self.total):
            return
        self._last = now
        el = now - self.t0
        rate = self.done / el if el > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else math.inf
        print(f"sweep: {self.done:,} / {self.total:,} runs, {rate:,.0f} runs/s, elapsed {el:.1f} s, "
              f"ETA {eta:.0f} s", file=self.stream, flush=True)


def execute(p: Plan, *, workers: int = 1, scheduler: str | None = None,
            progress: Progress | None = None) -> list[Result]:
    """Every block's result, in the order of ``p.blocks``."""
    payloads = [block_payload(p, gi, li, idx) for gi, li, idx in p.blocks]
    out: list[Any] = [None] * len(payloads)
    tick = progress.add if progress else (lambda n: None)
    if scheduler:
        try:  # lazy: Dask is the optional extra [dask] (and ~0.3 s of import), for --scheduler only
            from distributed import Client, as_completed
        except ImportError:
            raise ConfigError("--scheduler needs Dask distributed: pip install 'twotank-lab[dask]'") from None
        with Client(scheduler, timeout="30s") as client:
            futs = [client.submit(run_payload, pl, pure=False) for pl in payloads]
            where = {f.key: i for i, f in enumerate(futs)}
            for fut in as_completed(futs):
                i = where[fut.key]
                out[i] = fut.result()
                tick(payloads[i][3])
    elif workers > 1:
        with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            futs = {ex.submit(run_payload, pl): i for i, pl in enumerate(payloads)}
            for fut in cf.as_completed(futs):
                i = futs[fut]
                out[i] = fut.result()
                tick(payloads[i][3])
    else:
        for i, pl in enumerate(payloads):
            out[i] = run_payload(pl)
            tick(pl[3])
    return out


def assemble(p: Plan, results: list[Result]) -> dict[str, np.ndarray]:
    """One table: a row per (variant, law), sorted by variant then the spec's law order.
    Columns: variant, point, draw, law (its label), the varied keys, the metrics, the derived
    columns (DERIVED), the failure columns."""
    nl = len(p.laws)
    n = p.design.n * nl
    first = results[0].columns
    metric_cols = [c for c in first if c not in FAILURE_COLUMNS]
    cols: dict[str, np.ndarray] = {}
    var = np.empty(n, dtype=np.int64)
    lawi = np.empty(n, dtype=np.int64)
    data = {c: np.full(n, np.nan) for c in [*metric_cols, *FAILURE_COLUMNS]}
    for (gi, li, idx), res in zip(p.blocks, results):
        rows = idx * nl + li
        var[rows], lawi[rows] = idx, li
        for c in data:
            data[c][rows] = res.columns[c]
    cols["variant"] = var
    cols["point"] = p.design.point[var]
    cols["draw"] = p.design.draw[var]
    cols["law"] = np.array([p.laws[i][0] for i in lawi], dtype=object)
    for k in p.design.keys:
        cols[k] = p.design.values[k][var]
    if p.plants is not None:  # the drawn quantities of the model file's uncertainty
        for q, v in p.plants.quantities.items():
            cols[f"uncertainty.{q}"] = v[p.design.draw[var]]
    cols.update({c: data[c] for c in metric_cols})
    for name, (kind, fld, nan_inf) in DERIVED.items():
        parts = [data[c] for c in metric_cols if c.startswith(kind) and c.endswith("." + fld)]
        if not parts:
            continue
        a = np.stack(parts)
        if nan_inf:
            a = np.where(np.isnan(a), np.inf, a)
        with np.errstate(all="ignore"):
            cols[name] = np.fmax.reduce(a, axis=0)
    cols.update({c: data[c] for c in FAILURE_COLUMNS})
    return cols


# ---------------------------------------------------------------------------------------------
# Figures over the variants of each law.


def _sample_stat(x: np.ndarray, stat: str) -> float:
    """A statistic of the finite-or-infinite values of x (NaN dropped): median and p95 are sample
    values (inverted CDF, no interpolation), worst the largest, mean the mean."""
    x = x[~np.isnan(x)]
    if x.size == 0:
        return math.nan
    if stat == "median":
        return float(np.percentile(x, 50, method="inverted_cdf"))
    if stat == "p95":
        return float(np.percentile(x, 95, method="inverted_cdf"))
    if stat == "worst":
        return float(x.max())
    if stat == "mean":
        return float(np.mean(x))
    raise ValueError(stat)


def point_labels(p: Plan) -> list[str]:
    """A short label per design point: ``key=value, ...`` of its axes ("" with no axes)."""
    axes = [k for k in p.design.keys if type(p.spec.vary[k]) in (S.Grid, S.ListOf)]
    labels = []
    for pt in range(int(p.design.point.max()) + 1):
        i = int(np.argmax(p.design.point == pt))
        labels.append(", ".join(f"{k.split('.')[-1]}={p.design.values[k][i]:.4g}" for k in axes))
    return labels


def summarise(p: Plan, table: dict[str, np.ndarray]) -> dict[str, Any]:
    """Per (law, design point): n, median / p95 / worst / mean of each report metric and of
    rank_by, failure counts; and the ranking by rank_stat of rank_by (lowest first)."""
    labels = point_labels(p)
    groups = []
    metrics = list(dict.fromkeys([*[m for m in p.spec.report if m in table], p.spec.rank_by]))
    half = 0.5 * p.duration_s
    for pt, plabel in enumerate(labels):
        for name, _ in p.laws:
            sel = (table["law"] == name) & (table["point"] == pt)
            g = {"law": name, "point": pt, "point_label": plabel, "n": int(sel.sum()), "stats": {},
                 "failures": {
                     "interlock": int((table["interlock_trips"][sel] > 0).sum()),
                     "tank1_dry": int((table["dry1_s"][sel] > 0).sum()),
                     "tank2_dry": int((table["dry2_s"][sel] > 0).sum()),
                     "saturated_half_run": int((table["sat_s"][sel] > half).sum()),
                 }}
            for m in metrics:
                x = table[m][sel]
                g["stats"][m] = {s: _sample_stat(x, s) for s in ("median", "p95", "worst", "mean")}
                g["stats"][m]["n_nan"] = int(np.isnan(x).sum())
            groups.append(g)
    order = sorted(range(len(groups)), key=lambda i: (_key(groups[i]["stats"][p.spec.rank_by][p.spec.rank_stat]),
                                                       _key(groups[i]["stats"][p.spec.rank_by]["median"]), i))
    ranking = [{"rank": r + 1, "law": groups[i]["law"], "point_label": groups[i]["point_label"],
                "value": groups[i]["stats"][p.spec.rank_by][p.spec.rank_stat]} for r, i in enumerate(order)]
    return {"groups": groups, "ranking": ranking, "rank_by": p.spec.rank_by, "rank_stat": p.spec.rank_stat,
            "report": metrics}


def _key(v: float) -> float:
    return math.inf if math.isnan(v) else v


def _fmt(v: float) -> str:
    if math.isnan(v):
        return "n/a"
    if math.isinf(v):
        return "never" if v > 0 else "-inf"
    a = abs(v)
    return f"{v:,.0f}" if a >= 1000 else (f"{v:.1f}" if a >= 100 else (f"{v:.3g}" if a >= 0.01 or a == 0 else f"{v:.2e}"))


def format_table(p: Plan, summary: dict[str, Any]) -> str:
    """The printed table: per law (and design point) median / p95 / worst of each report metric,
    failure counts, then the ranking."""
    lines = [f"sweep {p.spec_path.name}: {p.design.n:,} variants x {len(p.laws)} law(s) = {p.n_runs:,} runs "
             f"of {p.groups[0][0].name} ({p.duration_s:g} s), seed {p.spec.seed}"]
    w = max(len(m) for m in summary["report"]) + 2
    for g in summary["groups"]:
        head = g["law"] + (f" @ {g['point_label']}" if g["point_label"] else "")
        lines += ["", f"{head} ({g['n']:,} variants)", f"  {'metric':<{w}}{'median':>12}{'p95':>12}{'worst':>12}"]
        for m in summary["report"]:
            st = g["stats"][m]
            note = f"   ({st['n_nan']} n/a)" if st["n_nan"] else ""
            lines.append(f"  {m:<{w}}{_fmt(st['median']):>12}{_fmt(st['p95']):>12}{_fmt(st['worst']):>12}{note}")
        f = g["failures"]
        lines.append(f"  failures (variants): overflow interlock {f['interlock']}, tank 1 dry {f['tank1_dry']}, "
                     f"tank 2 dry {f['tank2_dry']}, pump saturated > half the run {f['saturated_half_run']}")
    lines += ["", f"ranking by {summary['rank_stat']} of {summary['rank_by']} (lowest first):"]
    for r in summary["ranking"]:
        head = r["law"] + (f" @ {r['point_label']}" if r["point_label"] else "")
        lines.append(f"  {r['rank']:>3}. {head:<40} {_fmt(r['value'])}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Files.


def write_tables(table: dict[str, np.ndarray], out: Path, *, parquet: bool = True) -> list[Path]:
    """runs.csv (always) and runs.parquet (pyarrow) of the assembled table."""
    paths = []
    names = list(table)
    n = len(table["variant"])
    with open(out / "runs.csv", "w", newline="", encoding="utf-8") as fh:
        wr = csv.writer(fh)
        wr.writerow(names)
        cols = [table[c].tolist() for c in names]
        for i in range(n):
            wr.writerow([repr(c[i]) if isinstance(c[i], float) else c[i] for c in cols])
    paths.append(out / "runs.csv")
    if parquet:  # lazy: pyarrow is the optional extra [sweep]; --csv-only runs without it
        import pyarrow as pa
        import pyarrow.parquet as pq

        arrays = {c: (pa.array(table[c].tolist(), type=pa.string()) if table[c].dtype == object else pa.array(table[c]))
                  for c in names}
        pq.write_table(pa.table(arrays), out / "runs.parquet")
        paths.append(out / "runs.parquet")
    return paths


def read_table(path: str | Path) -> dict[str, np.ndarray]:
    """runs.parquet back as column → numpy array (law as str objects)."""
    import pyarrow.parquet as pq  # lazy: the optional extra [sweep] (a runs.parquet needs it anyway)

    t = pq.read_table(path)
    return {c: (np.array(t[c].to_pylist(), dtype=object) if str(t.schema.field(c).type) == "string"
                else t[c].to_numpy()) for c in t.column_names}


def worst_traces(p: Plan, table: dict[str, np.ndarray]) -> list[tuple[str, int, Result]]:
    """Per law, its worst variant by rank_by (largest; NaN counts as worst) re-run with a trace:
    (law label, variant, its Result: a batch of one)."""
    out = []
    for li, (name, _) in enumerate(p.laws):
        sel = np.nonzero(table["law"] == name)[0]
        x = table[p.spec.rank_by][sel]
        x = np.where(np.isnan(x), np.inf, x)
        v = int(table["variant"][sel[int(np.argmax(x))]])
        gi = next(i for i, (_, idx) in enumerate(p.groups) if v in set(idx.tolist()))
        sc, cfg, cols, b, ids, seed, limits = block_payload(p, gi, li, np.array([v]))
        out.append((name, v, run_block(sc, cfg, cols, b, variant_ids=ids, seed=seed, limits=limits, trace=True)))
    return out


def figures(p: Plan, table: dict[str, np.ndarray], summary: dict[str, Any], out: Path) -> list[Path]:
    """ECDF and box plots of each report metric per law (and design point), and each law's worst
    variant's trace: PNG files in out/ (matplotlib, Agg). ECDFs count a "never" (+inf) in their
    denominator, so the curve of a law that sometimes never settles ends below 1; box plots show
    the finite values, whiskers at 5 / 95 %."""
    # lazy: matplotlib is the optional extra [report] (~0.1 s of import); the sweep's tables need none
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (after use("Agg"): the same optional extra)

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    labels = point_labels(p)
    metrics = summary["report"]
    series = []
    for g in summary["groups"]:
        sel = (table["law"] == g["law"]) & (table["point"] == g["point"])
        series.append((g["law"] + (f" @ {g['point_label']}" if g["point_label"] else ""), sel))
    ncol = 3
    nrow = math.ceil(len(metrics) / ncol)
    for kind in ("ecdf", "box"):
        fig, axs = plt.subplots(nrow, ncol, figsize=(5 * ncol, 3.6 * nrow), squeeze=False)
        for ax, m in zip(axs.flat, metrics):
            data = []
            for lab, sel in series:
                x = table[m][sel]
                total = int(np.count_nonzero(~np.isnan(x)))  # "never" (+inf) counts: the curve ends below 1
                x = x[np.isfinite(x)]
                data.append(x)
                if kind == "ecdf" and x.size:
                    xs = np.sort(x)
                    ax.step(xs, np.arange(1, xs.size + 1) / total, where="post", label=lab)
            if kind == "box":
                ax.boxplot(data, whis=(5, 95), showfliers=False)
                ax.set_xticks(range(1, len(series) + 1), [lab for lab, _ in series], rotation=30, ha="right",
                              fontsize=7)
            else:
                ax.set_ylabel("fraction of variants")
            ax.set_title(m, fontsize=9)
            ax.grid(alpha=0.3)
        for ax in list(axs.flat)[len(metrics):]:
            ax.axis("off")
        if kind == "ecdf" and len(series) <= 16:
            axs.flat[0].legend(fontsize=6)
        fig.suptitle(f"{p.spec_path.name}: {p.design.n:,} variants" + ("" if labels == [""] else f", {len(labels)} points"))
        fig.tight_layout()
        path = out / f"{kind}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    tr = worst_traces(p, table)
    fig, axs = plt.subplots(len(tr), 2, figsize=(12, 2.8 * len(tr)), squeeze=False)
    for (name, v, t), (a1, a2) in zip(tr, axs):
        a1.plot(t.t_s, t.r_cm, "k--", lw=0.8, label="r")
        a1.plot(t.t_s, t.h1_cm[:, 0], lw=1, label="h1 (read)")
        a1.plot(t.t_s, t.h2_cm[:, 0], lw=0.8, alpha=0.6, label="h2 (read)")
        a1.set_ylabel("cm")
        vals = ", ".join(f"{k}={table[k][table['variant'] == v][0]:.4g}" for k in p.design.keys)
        a1.set_title(f"{name}: worst variant by {p.spec.rank_by} (variant {v})\n{vals}", fontsize=8, loc="left")
        a1.legend(fontsize=7)
        a2.plot(t.t_s[:-1], t.u_applied_v[:, 0], lw=0.6)
        a2.set_ylabel("u applied (V)")
        for a in (a1, a2):
            a.grid(alpha=0.3)
            a.set_xlabel("t (s)")
    fig.tight_layout()
    path = out / "worst_trace.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    paths.append(path)
    return paths


# ---------------------------------------------------------------------------------------------
# The whole sweep and the CLI.


def split_overrides(items) -> tuple[list[str], list[str]]:
    """``--set`` items: those whose first key part is a SweepSpec field change the spec, the others
    the scenario (as in deploy files)."""
    mine, scen = [], []
    for it in items:
        (mine if it.split("=", 1)[0].split(".", 1)[0].strip() in S.SweepSpec.__struct_fields__ else scen).append(it)
    return mine, scen


def run_sweep(spec_path: str | Path, out: str | Path, *, overrides=(), workers: int = 1,
              scheduler: str | None = None, parquet: bool = True, figs: bool = True,
              log: Callable[[str], None] = print, progress: bool = True) -> dict[str, Any]:
    """Run the sweep of ``spec_path`` and write its outputs in ``out``; returns the summary."""
    mine, scen = split_overrides(overrides)
    spec = S.load_spec(spec_path, mine)
    if parquet:
        try:
            import pyarrow  # probe: is the optional extra [sweep] installed?  # noqa: F401
        except ImportError:
            raise ConfigError("Parquet output needs pyarrow: pip install 'twotank-lab[sweep]' (or give --csv-only)") from None
    p = plan(spec, spec_path, workers=max(workers, 2 if scheduler else 1), scenario_overrides=scen)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = execute(p, workers=workers, scheduler=scheduler, progress=Progress(p.n_runs, enabled=progress))
    wall = time.perf_counter() - t0
    table = assemble(p, results)
    summary = summarise(p, table)
    text = format_table(p, summary)
    files = write_tables(table, out, parquet=parquet)
    (out / "table.txt").write_text(text + "\n", encoding="utf-8")
    doc = {"spec": str(p.spec_path), "spec_content": msgspec.to_builtins(spec), "runs": p.n_runs,
           "variants": p.design.n, "laws": [n for n, _ in p.laws], "blocks": len(p.blocks),
           "wall_s": wall, "runs_per_s": p.n_runs / wall if wall > 0 else None,
           "workers": workers, "scheduler": scheduler, **summary}
    (out / "summary.json").write_text(json.dumps(doc, indent=1, default=_json), encoding="utf-8")
    log(text)
    log("")
    log(f"{p.n_runs:,} runs in {wall:.1f} s ({p.n_runs / wall:,.0f} runs/s, {len(p.blocks)} blocks"
        + (f", Dask at {scheduler}" if scheduler else f", {workers} worker(s)") + ")")
    if figs:
        try:
            fpaths = figures(p, table, summary, out / "figures")
            files += fpaths
        except ImportError:
            log("figures skipped: matplotlib is not installed (pip install 'twotank-lab[report]')")
    log(f"wrote {', '.join(str(f.relative_to(out)) for f in files)}, table.txt, summary.json in {out}")
    return doc


def _json(o):
    if isinstance(o, float) and not math.isfinite(o):
        return str(o)
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))


def cli(argv: list[str]) -> int:
    """``twotank sweep``: see ``twotank sweep --help``."""
    ap = argparse.ArgumentParser(
        prog="twotank sweep", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run a scenario over sampled plants, models, sensors, disturbances, Ts and delays for "
                    "several laws on the batch kernel; write one row per (variant, law) with every metric "
                    "(runs.parquet, runs.csv), print median / p95 / worst per law, failures and a ranking.",
        epilog=__doc__.split("\n\n", 1)[1] + "\nSpec format: see agents/apps/sweep/spec.py and deploy/sweeps/*.toml.")
    ap.add_argument("spec", metavar="SPEC.toml")
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--workers", type=int, default=1, metavar="N", help="worker processes on this machine (default 1)")
    ap.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run the blocks on this Dask distributed scheduler")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                    help="override a spec field (variants=100, seed=3) or, for any other key, the scenario (duration_s=200)")
    ap.add_argument("--csv-only", action="store_true", help="no Parquet file (no pyarrow needed)")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    a = ap.parse_args(argv)
    if a.workers < 1:
        print("twotank sweep: error: --workers must be >= 1", file=sys.stderr)
        return 2
    try:
        run_sweep(a.spec, a.out, overrides=a.overrides, workers=a.workers, scheduler=a.scheduler,
                  parquet=not a.csv_only, figs=not a.no_figures, progress=not a.quiet)
    except (ConfigError, ValueError) as e:
        print(f"twotank sweep: error: {e}", file=sys.stderr)
        return 2
    return 0
