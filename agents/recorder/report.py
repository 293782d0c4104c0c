"""``twotank report DIR... [--out FILE.md]``: run directories → Markdown reports with the paper-style
comparison tables and PNG figures.

Reads ``DIR/summary.json`` (:mod:`agents.summary`: the runs, their law and final metrics) and the
traces ``DIR/<rig>.npz`` (:func:`agents.simulate.save_trace`: t, h1, h2, r in s / cm, u in V).
Writes ``DIR/report.md`` and, if matplotlib is installed (the ``report`` extra), the figures
``DIR/fig_levels.png`` (levels vs reference, like the paper's Figures 3–5), ``DIR/fig_pump.png``
(pump voltage) and ``DIR/fig_error.png`` (tracking error %, eq. 47, like Figure 16): one panel per
run, on a shared time axis. ``--out`` also writes one report with the tables of every DIR.
Numbers, not adjectives: every cell is a figure with its unit in the column header ("—": not
defined, e.g. no rise time for a plateau the response never reached).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from agents.cli import describe

import numpy as np

RUN_COLS = (("iae_cm_s", "IAE (cm·s)"), ("ise_cm2_s", "ISE (cm²·s)"), ("u_max_v", "Umax (V)"),
            ("u_min_v", "Umin (V)"), ("u_mean_v", "Umean (V)"), ("energy_v2_s", "energy (V²·s)"),
            ("tv_u_v", "TV(u) (V)"), ("time_above_29_s", "t > 29 cm (s)"), ("error_pct", "final error (%)"))
PLATEAU_COLS = (("r_cm", "r (cm)"), ("rise_time_s", "rise (s)"), ("overshoot_pct", "overshoot (%)"),
                ("settling_time_s", "settling (s)"), ("steady_error_pct", "steady error (%)"),
                ("ramp_end_error_pct", "ramp-end error (%)"), ("u_steady_v", "u steady (V)"))
DIST_COLS = (("kind", "disturbance"), ("t_start_s", "start (s)"), ("t_end_s", "end (s)"),
             ("peak_dev_cm", "peak deviation from the pre-disturbance error (cm)"),
             ("peak_error_cm", "peak error of h1 from r (cm)"), ("rejection_time_s", "rejection (s)"))


def fmt(x) -> str:
    """A table cell: 4 significant digits, '—' for a figure that is not defined."""
    if x is None:
        return "—"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, (int, float)):
        return f"{x:.4g}"
    return str(x)


def _table(header: list[str], rows: list[list]) -> list[str]:
    return (["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
            + ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows])


def tables(summary: dict, label: str = "") -> list[str]:
    """The comparison tables of one summary.json, as Markdown lines (``label``: a run-set column)."""
    lead = [label] if label else []
    lead_h = ["runs"] if label else []
    runs = summary.get("runs", [])
    lines = ["### Whole run", ""]
    lines += _table(lead_h + ["rig", "law", "h1 end (cm)"] + [h for _, h in RUN_COLS],
                    [lead + [r["rig"], r["controller"], r.get("final", {}).get("h1_cm")]
                     + [r["metrics"].get(k) for k, _ in RUN_COLS] for r in runs])
    prow = [lead + [r["rig"], r["controller"]] + [p.get(k) for k, _ in PLATEAU_COLS]
            for r in runs for p in r["metrics"].get("plateaus", [])]
    if prow:
        lines += ["", "### Per plateau of the reference (overshoot eq. 48, errors eq. 47)", ""]
        lines += _table(lead_h + ["rig", "law"] + [h for _, h in PLATEAU_COLS], prow)
    drow = [lead + [r["rig"], r["controller"]] + [d.get(k) for k, _ in DIST_COLS]
            for r in runs for d in r["metrics"].get("disturbances", [])]
    if drow:
        lines += ["", "### Disturbances", ""]
        lines += _table(lead_h + ["rig", "law"] + [h for _, h in DIST_COLS], drow)
    return lines


def load_traces(d: Path, summary: dict) -> dict[str, dict[str, np.ndarray]]:
    """rig → its trace arrays (runs whose DIR/<rig>.npz is missing are left out)."""
    out = {}
    for r in summary.get("runs", []):
        p = d / f"{r['rig']}.npz"
        if p.is_file():
            with np.load(p) as z:
                out[r["rig"]] = {k: z[k] for k in z.files}
    return out


def error_pct(h1: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Eq. 47, |h1 − r| / r · 100 (%), NaN where r = 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r > 0, np.abs(h1 - r) / r * 100.0, np.nan)


def figures(d: Path, summary: dict, traces: dict) -> list[Path]:
    """Write the PNG figures of a run directory; returns their paths. Raises ImportError without matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in summary.get("runs", []) if r["rig"] in traces]
    if not runs:
        return []
    law = {r["rig"]: r["controller"] for r in runs}
    paths = []

    def panels(name: str, ylabel: str, draw) -> None:
        fig, axes = plt.subplots(len(runs), 1, figsize=(9, 2.6 * len(runs) + 0.6), sharex=True, squeeze=False)
        for ax, r in zip(axes[:, 0], runs):
            for i, dist in enumerate(r["metrics"].get("disturbances", [])):  # shaded: when it acts
                ax.axvspan(dist["t_start_s"], dist["t_end_s"], color="tab:gray", alpha=0.15,
                           label="disturbance" if i == 0 else None)
            draw(ax, traces[r["rig"]])
            ax.set_title(f"{r['rig']} ({law[r['rig']]})", fontsize=10, loc="left")
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
            ax.legend(loc="upper right", fontsize=8, ncols=3)
        axes[-1, 0].set_xlabel("t (s)")
        fig.suptitle(f"{summary.get('scenario', '')}: {name}", fontsize=11)
        fig.tight_layout()
        p = d / f"fig_{name.split()[0]}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    def levels(ax, tr):
        ax.plot(tr["t"], tr["r"], "k--", lw=1.2, label="reference r")
        ax.plot(tr["t"], tr["h1"], lw=1.5, label="h1 (tank 1)")
        ax.plot(tr["t"], tr["h2"], lw=0.9, alpha=0.7, label="h2 (tank 2)")

    def pump(ax, tr):
        u = tr["u"]
        ax.step(tr["t"][: len(u)], u, where="post", lw=1.0, color="tab:orange", label="u")
        ax.set_ylim(-0.5, 12.5)

    def error(ax, tr):
        e = error_pct(tr["h1"], tr["r"])
        ax.plot(tr["t"], e, lw=1.0, color="tab:red", label="|h1 − r| / r · 100")
        hi = np.nanpercentile(e, 99) if np.isfinite(e).any() else 1.0
        ax.set_ylim(0, max(1.0, 1.1 * hi))

    panels("levels vs reference", "level (cm)", levels)
    panels("pump voltage", "u (V)", pump)
    panels("error (tracking, eq. 47)", "error (%)", error)
    return paths


def report_dir(d: Path, with_figures: bool = True) -> tuple[Path, list[str]]:
    """Write ``d/report.md`` (and the figures); returns its path and the table lines."""
    sp = d / "summary.json"
    if not sp.is_file():
        raise FileNotFoundError(f"{d}: no summary.json (is it the --out DIR of twotank run / simulate?)")
    summary = json.loads(sp.read_text())
    tab = tables(summary)
    lines = [f"# {summary.get('scenario', d.name)} — {d.name}", ""]
    meta = {k: summary[k] for k in ("duration_s", "ts_s", "mode", "source", "deploy") if k in summary}
    if meta:
        lines += [", ".join(f"{k} = {v}" for k, v in meta.items()), ""]
    lines += tab
    figs: list[Path] = []
    note = ""
    if with_figures:
        try:
            figs = figures(d, summary, load_traces(d, summary))
        except ImportError:
            note = ("Figures need matplotlib, the `report` extra: `pip install 'twotank-lab[report]'` "
                    "(the tables above do not).")
    if figs:
        lines += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figs]
    if note:
        lines += ["", note]
    out = d / "report.md"
    out.write_text("\n".join(lines) + "\n")
    return out, tab


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank report", description=describe(__doc__))
    ap.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="run directories (with summary.json)")
    ap.add_argument("--out", type=Path, default=None, help="also write one report with every DIR's tables")
    ap.add_argument("--no-figures", action="store_true", help="tables only")
    args = ap.parse_args(argv)
    combined = ["# Comparison", ""]
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        if not args.no_figures:
            print("twotank report: matplotlib is not installed (the `report` extra): writing tables only",
                  file=sys.stderr)
    for d in args.dirs:
        try:
            path, tab = report_dir(d, with_figures=not args.no_figures)
        except (FileNotFoundError, KeyError, ValueError) as e:
            print(f"twotank report: {e}", file=sys.stderr)
            return 2
        print(f"twotank report: wrote {path}")
        combined += [f"## {d}", ""] + tab + [""]
    if args.out is not None:
        args.out.write_text("\n".join(combined))
        print(f"twotank report: wrote {args.out}")
    return 0
