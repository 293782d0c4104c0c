"""``twotank predict DEPLOY.toml [--rig NAME] [--variants N] [--seed S] [--out FILE.json]``: what a
rig run will measure, before it runs: the band (p5–p95) of each figure the report prints.

Each rig of the deploy file names its model file (``[[rigs]] model = "…"``, ``twotank identify``'s,
with its ``[uncertainty]`` and ``[sensors]``). Its plants — the identified plant ± its uncertainty,
read through its sensors (:func:`agents.loop.plants.plants_from_model`) — run the rig's scenario
under the rig's controller (its law and gains), with the model file as the controller's model (as
on the rig) and the deploy's ``[safety]``, on the batch engine (:func:`agents.loop.batch.run_block`:
every variant its own sensor-noise stream). Each metric column (:func:`agents.kernels.batchmetrics.columns`:
run figures, ``p<i>.<field>`` per plateau, ``d<j>.<field>`` per disturbance) gets its percentiles
p5, p50, p95 over the variants (NaN — a figure not defined for a variant, e.g. a plateau never
reached — left out and counted).

``twotank run DEPLOY.toml --predict`` writes the same as ``DIR/prediction.json`` before the run, and
``twotank report DIR`` shows each measured figure next to its band and marks those outside
(:func:`compare`). Figures the report holds against bands: :data:`HELD`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.bus.deploy import load_deploy
from agents.core.config import ConfigError
from agents.core.doc import describe
from agents.kernels.batchmetrics import DIST_FIELDS, PLATEAU_FIELDS, RUN_FIELDS
from agents.loop.batch import run_block
from agents.loop.plants import plants_from_model
from agents.loop.scenario import absolute_file_overrides

#: What the report holds against the prediction: run figures, and per plateau / disturbance fields.
HELD = {"run": ("tv_u_v", "iae_cm_s"), "plateau": ("steady_error_pct", "overshoot_pct"),
        "disturbance": ("rejection_time_s", "peak_dev_cm")}
#: The prediction file's format version.
FORMAT = 1


def band(x: np.ndarray) -> dict[str, float]:
    """p5, p50, p95 of the defined values of ``x`` (NaN left out; ±inf kept), and how many were
    defined out of how many (``n``, ``n_defined``)."""
    d = x[~np.isnan(x)]
    out = {"n": int(x.size), "n_defined": int(d.size)}
    for p in (5, 50, 95):
        out[f"p{p}"] = float(np.percentile(d, p, method="inverted_cdf")) if d.size else math.nan
    return out


def predict_rig(loaded, rig: str, n: int, seed: int, inflate: float = 1.0) -> dict[str, Any]:
    """The prediction of one rig of a loaded deploy file (the module docstring), its plants drawn
    with the model's standard deviations × ``inflate`` (1: as identified; more where the model is
    known to be off by more than its fit says); ConfigError naming the rig when it has no model
    file, no controller, or a model file without uncertainty."""
    scen = loaded.scenarios[rig]
    model = scen.model.file if scen.model is not None else ""
    if not model:
        raise ConfigError(f"{loaded.path}: rig {rig!r} names no model file (`model = \"…\"` in its [[rigs]] "
                          "entry): a prediction needs the rig's identified model and its uncertainty")
    ctl = loaded.find_kind(rig, "controller")
    if ctl is None:
        raise ConfigError(f"{loaded.path}: rig {rig!r} has no controller agent to predict")
    spec, gains = ctl.config.law_gains(scen)
    try:
        sample = plants_from_model(model, n, seed, inflate=inflate)
    except (ConfigError, ValueError) as e:
        raise ConfigError(f"{loaded.path}: rig {rig!r}: {e}") from None
    t0 = time.perf_counter()
    res = run_block(scen, gains, sample.cols, n, seed=seed, limits=loaded.deploy.safety)
    return {"rig": rig, "scenario": scen.name, "law": spec.name, "model": str(model), "variants": n, "seed": seed,
            "inflate": inflate,
            "sensors": {"noise_std_cm": sample.sensors.noise_std_cm, "quantum_cm": sample.sensors.quantum_cm},
            "wall_s": time.perf_counter() - t0,
            "bands": {c: band(v) for c, v in res.columns.items() if "." in c or c in RUN_FIELDS}}


def predict(deploy: str | Path, *, overrides=(), rigs=None, n: int = 200, seed: int = 0,
            inflate: float = 1.0) -> dict[str, Any]:
    """The prediction of every rig of ``deploy`` (or of ``rigs``) that has a controller
    (``inflate``: :func:`predict_rig`'s)."""
    loaded = load_deploy(deploy, list(overrides))
    names = list(rigs) if rigs else [r for r in loaded.scenarios if loaded.find_kind(r, "controller") is not None]
    unknown = [r for r in names if r not in loaded.scenarios]
    if unknown:
        raise ConfigError(f"{deploy}: no rig {unknown[0]!r} (it has: {', '.join(loaded.scenarios)})")
    return {"format": FORMAT, "deploy": str(deploy),
            "rigs": {r: predict_rig(loaded, r, n, seed, inflate) for r in names}}


def measured(metrics: dict) -> dict[str, float]:
    """A run's metrics (summary.json's ``runs[].metrics``) as the prediction's flat columns (None → NaN)."""
    nanf = lambda v: math.nan if v is None else float(v)  # noqa: E731
    out = {f: nanf(metrics.get(f)) for f in RUN_FIELDS}
    for i, p in enumerate(metrics.get("plateaus", [])):
        out.update({f"p{i}.{f}": nanf(p.get(f)) for f in PLATEAU_FIELDS})
    for j, d in enumerate(metrics.get("disturbances", [])):
        out.update({f"d{j}.{f}": nanf(d.get(f)) for f in DIST_FIELDS})
    return out


def held_columns(metrics: dict) -> list[str]:
    """The columns of :data:`HELD` a run's metrics have, in the report's order."""
    cols = list(HELD["run"])
    cols += [f"p{i}.{f}" for i in range(len(metrics.get("plateaus", []))) for f in HELD["plateau"]]
    cols += [f"d{j}.{f}" for j in range(len(metrics.get("disturbances", []))) for f in HELD["disturbance"]]
    return cols


def compare(prediction: dict, summary: dict) -> list[dict[str, Any]]:
    """Per run of ``summary`` that ``prediction`` has a rig for, per held column: the measured
    value, the band, and ``inside`` (p5 ≤ measured ≤ p95; None when either is not defined)."""
    rows = []
    for run in summary.get("runs", []):
        pr = prediction.get("rigs", {}).get(run["rig"])
        if pr is None:
            continue
        got = measured(run["metrics"])
        for col in held_columns(run["metrics"]):
            b = pr["bands"].get(col)
            if b is None:
                continue
            v = got.get(col, math.nan)
            ok = None if math.isnan(v) or math.isnan(b["p5"]) else bool(b["p5"] <= v <= b["p95"])
            rows.append({"rig": run["rig"], "metric": col, "measured": v, "p5": b["p5"], "p50": b["p50"],
                         "p95": b["p95"], "inside": ok})
    return rows


def table(prediction: dict) -> list[str]:
    """The printed prediction: per rig, the held columns' bands."""
    out = []
    for rig, pr in prediction["rigs"].items():
        s = pr["sensors"]
        out.append(f"rig {rig}: {pr['law']} on {pr['scenario']}, {pr['variants']} plants of {pr['model']} "
                   f"(sensor noise {s['noise_std_cm']:.3g} cm, quantum {s['quantum_cm']:.3g} cm), {pr['wall_s']:.1f} s")
        out.append(f"  {'metric':<28}{'p5':>12}{'p50':>12}{'p95':>12}")
        for col, b in pr["bands"].items():
            name = col.split(".")[-1]
            if name in HELD["run"] + HELD["plateau"] + HELD["disturbance"]:
                out.append(f"  {col:<28}{b['p5']:>12.4g}{b['p50']:>12.4g}{b['p95']:>12.4g}"
                           + (f"   ({b['n_defined']}/{b['n']} defined)" if b["n_defined"] < b["n"] else ""))
    return out


def write(prediction: dict, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(prediction, indent=1, allow_nan=True) + "\n", encoding="utf-8")
    return p


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="twotank predict", description=describe(__doc__))
    ap.add_argument("deploy", metavar="DEPLOY.toml")
    ap.add_argument("--rig", action="append", default=[], metavar="NAME", help="only this rig (repeatable)")
    ap.add_argument("--variants", type=int, default=200, metavar="N", help="plants drawn from the model (default 200)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--inflate", type=float, default=1.0, metavar="F",
                    help="draw the plants with the model's standard deviations times F (default 1: as identified; "
                         "more where the rig is known to be off by more than its fit says)")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                    help="a deploy or scenario override, as twotank run --set")
    ap.add_argument("--out", metavar="FILE.json", help="write the prediction there (twotank report reads DIR/prediction.json)")
    return ap


def cli(argv: list[str]) -> int:
    """``twotank predict``: see ``twotank predict --help``."""
    a = parser().parse_args(argv)
    try:
        if a.variants < 2:
            raise ConfigError(f"--variants must be >= 2, got {a.variants}")
        if not (math.isfinite(a.inflate) and 0.0 <= a.inflate <= 100.0):
            raise ConfigError(f"--inflate must be a number in 0..100, got {a.inflate!r}")
        pred = predict(a.deploy, overrides=absolute_file_overrides(a.overrides), rigs=a.rig, n=a.variants, seed=a.seed,
                       inflate=a.inflate)
    except (ConfigError, ValueError) as e:
        print(f"twotank predict: error: {e}", file=sys.stderr)
        return 2
    print("\n".join(table(pred)))
    if a.out:
        print(f"wrote {write(pred, a.out)}")
    return 0


__all__ = ["HELD", "band", "cli", "compare", "measured", "predict", "predict_rig", "table", "write"]
