"""Gains for the rig that exists: tune with the rig's sensor noise, and hold the result to plants the
tuner never saw. Prints figures, asserts nothing (the claims it checks are printed as PASS/FAIL).

    python bench/bench_tune_rig.py [--write] [--variants 2000] [--workers 2] [--laws bc,ibc,ntsmc,stsmc]

1. ``twotank tune LAW --out deploy/gains/LAW-rig.toml`` for each law, with the default options (the
   paper-external scenario, 24 tuning plants with the pump and both outlets ±15 %, read through a
   10-bit ADC's sensors: quantum 0.0457 cm, noise 0.023 cm; budget 120) — the command written in each
   file's header; stsmc with ``--range 30 --budget 240``, its k1 having ended at the default range's
   bound — and, for bc and ibc, the same with noise-free sensors (``--noise-std 0 --quantum 0``: how
   `twotank tune` tuned before). Wall time of each.
2. ``twotank sweep deploy/sweeps/rig-gains.toml``: the paper's gains, the noise-aware ones and the
   noise-free ones on ``--variants`` other plants of paper-external (pump and outlets ±15 %, seed 99:
   plants the tuner never saw) with sensor noise uniform in 0–0.1 cm: median and p95 IAE and TV(u).
3. The issue's claim for bc and ibc: tuned median IAE below the paper gains', tuned median TV(u) at
   most 2× the paper gains' (for ntsmc and stsmc the trade is printed).

Without ``--write`` the gains go to a temporary folder (the sweep then reads them there); with it,
to deploy/gains/, as shipped. The machine is shared: the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "deploy" / "sweeps" / "rig-gains.toml"


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def twotank(args: list[str], tmp: str) -> tuple[subprocess.CompletedProcess, float]:
    env = dict(os.environ, XDG_CONFIG_HOME=f"{tmp}/c", XDG_DATA_HOME=f"{tmp}/d", XDG_CACHE_HOME=f"{tmp}/k")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], capture_output=True, text=True, cwd=ROOT,
                       env=env)
    if p.returncode != 0:
        sys.exit(f"twotank {' '.join(args)} failed:\n{p.stderr[-3000:]}")
    return p, time.perf_counter() - t0


#: Options beyond the defaults, per law: stsmc's k1 ended at its lower bound with the default range
#: (the tuner's warning), and with --range 30 the search needs a larger budget.
EXTRA = {"stsmc": ["--range", "30", "--budget", "240"]}


def tune_all(laws: list[str], gains_dir: Path, workers: int, tmp: str) -> None:
    for law in laws:
        runs = [("rig", EXTRA.get(law, []))]
        if law in ("bc", "ibc"):
            runs.append(("noisefree", ["--noise-std", "0", "--quantum", "0"]))
        for tag, extra in runs:
            out = gains_dir / f"{law}-{tag}.toml"
            rel = out.relative_to(ROOT) if out.is_relative_to(ROOT) else out
            p, wall = twotank(["tune", law, *extra, "--workers", str(workers), "--out", str(rel)], tmp)
            warn = [ln.strip() for ln in p.stdout.splitlines() if "warning:" in ln]
            print(f"  twotank tune {law} {' '.join(extra)} --out {rel}: {wall:.0f} s"
                  + "".join(f"\n      {w}" for w in warn))


def sweep(gains_dir: Path, variants: int, workers: int, tmp: str) -> dict[str, dict[str, np.ndarray]]:
    spec = SPEC
    if gains_dir != ROOT / "deploy" / "gains":  # the same spec, reading the gains just tuned
        spec = Path(tmp) / "rig-gains.toml"
        spec.write_text(SPEC.read_text().replace('"../gains/', f'"{gains_dir}/'))
    out = Path(tmp) / "sweep"
    _, wall = twotank(["sweep", str(spec), "--out", str(out), "--workers", str(workers), "--no-figures", "--quiet",
                       "--set", f"variants={variants}"], tmp)
    print(f"  twotank sweep deploy/sweeps/rig-gains.toml --set variants={variants}: {wall:.0f} s")
    rows = list(csv.DictReader(open(out / "runs.csv", encoding="utf-8")))
    by: dict[str, dict[str, list[float]]] = {}
    for r in rows:
        d = by.setdefault(r["law"], {"iae_cm_s": [], "tv_u_v": [], "steady_error_max_pct": []})
        for k in d:
            d[k].append(float(r[k]))
    return {law: {k: np.array(v) for k, v in d.items()} for law, d in by.items()}


def report(table: dict[str, dict[str, np.ndarray]], laws: list[str]) -> None:
    q = lambda x, p: float(np.percentile(x, p, method="inverted_cdf"))  # noqa: E731
    print(f"\n  {'gains':<18}{'IAE median':>12}{'IAE p95':>10}{'TV(u) median':>14}{'TV(u) p95':>11}{'steady max p95':>16}")
    for name, d in table.items():
        print(f"  {name:<18}{q(d['iae_cm_s'], 50):>12.1f}{q(d['iae_cm_s'], 95):>10.1f}{q(d['tv_u_v'], 50):>14,.0f}"
              f"{q(d['tv_u_v'], 95):>11,.0f}{q(d['steady_error_max_pct'], 95):>16.2f}")
    print()
    for law in laws:
        paper, tuned = table.get(law), table.get(f"{law}-rig")
        if paper is None or tuned is None:
            continue
        iae = q(tuned["iae_cm_s"], 50) < q(paper["iae_cm_s"], 50)
        tv = q(tuned["tv_u_v"], 50) / q(paper["tv_u_v"], 50)
        claim = ""
        if law in ("bc", "ibc"):  # the claim holds for these two
            claim = ": " + ("PASS" if iae and tv <= 2.0 else "FAIL") + " (lower median IAE, median TV(u) at most 2x)"
        print(f"  {law}: tuned median IAE {q(tuned['iae_cm_s'], 50):.1f} vs paper {q(paper['iae_cm_s'], 50):.1f} "
              f"cm·s ({'lower' if iae else 'higher'}), median TV(u) {tv:.2f}× the paper's{claim}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help="write the gains to deploy/gains/ (as shipped)")
    ap.add_argument("--variants", type=int, default=2000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--laws", default="bc,ibc,ntsmc,stsmc")
    a = ap.parse_args()
    laws = [x.strip() for x in a.laws.split(",") if x.strip()]
    print(load())
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        gains_dir = ROOT / "deploy" / "gains" if a.write else Path(tmp) / "gains"
        gains_dir.mkdir(parents=True, exist_ok=True)
        print("1. tuning")
        tune_all(laws, gains_dir, a.workers, tmp)
        print("2. held-out plants, sensor noise 0–0.1 cm")
        report(sweep(gains_dir, a.variants, a.workers, tmp), laws)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s; {load()}")


if __name__ == "__main__":
    main()
