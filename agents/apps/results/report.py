"""``twotank report DIR... [--out FILE.md]``: run directories → Markdown reports with the paper-style
comparison tables and figures.

Reads ``DIR/summary.json`` (:mod:`agents.core.summary`: the runs, their law and final metrics) and the
traces ``DIR/<rig>.npz`` (:class:`agents.core.result.Result`: t_s, h1_cm, r_cm, … and u_applied_v,
the pump voltage the plant side applied, which the figures show).
Writes ``DIR/report.md`` and, if matplotlib is installed (the ``report`` extra), the figures, each
as PNG (200 dpi), PDF and SVG, with the laws overlaid on one axes per quantity as the paper does:
``fig_levels`` (h1 of every law over the dashed reference r, like Figures 3–5), ``fig_pump`` (the pump
voltage applied, u_applied_v), ``fig_error`` (tracking error %, eq. 47, like Figure 16), and ``fig_disturbance_<i>``
(h1 − r, u and error zoomed around disturbance i: a 0.03 cm response is invisible at full scale);
disturbances shaded, legends outside the data, every law on the same scales. The figures' data is
``fig_data.csv`` (one row per sample). ``--out`` also writes one report with the tables of every
DIR. Numbers, not adjectives: every cell is a figure with its unit in the column header, 4
significant digits in fixed point ("—": not defined, e.g. no rise time for a plateau never reached).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from agents.apps.cli import describe
from agents.apps.predict import compare
from agents.core.result import Result, load_trace
from agents.core.config import ConfigError
from agents.core.numeric import fmt_figure
from agents.core.paths import output_dir, output_file
from agents.bus.manifest import format_lines

RUN_COLS = (("iae_cm_s", "IAE (cm·s)"), ("ise_cm2_s", "ISE (cm²·s)"), ("u_max_v", "Umax (V)"),
            ("u_min_v", "Umin (V)"), ("u_mean_v", "Umean (V)"), ("energy_v2_s", "energy (V²·s)"),
            ("tv_u_v", "TV(u) (V)"), ("time_above_29_s", "t > 29 cm (s)"), ("error_pct", "final error (%)"))
PLATEAU_COLS = (("r_cm", "r (cm)"), ("rise_time_s", "rise (s)"), ("overshoot_pct", "overshoot (%)"),
                ("settling_time_s", "settling (s)"), ("steady_error_pct", "steady error (%)"),
                ("ramp_end_error_pct", "ramp-end error (%)"), ("u_steady_v", "u steady (V)"))
DIST_COLS = (("kind", "disturbance"), ("t_start_s", "start (s)"), ("t_end_s", "end (s)"),
             ("peak_dev_cm", "peak deviation from the pre-disturbance error (cm)"),
             ("peak_error_cm", "peak error of h1 from r (cm)"), ("rejection_time_s", "rejection (s)"),
             ("time_source", "times used"), ("scheduled_t_start_s", "scheduled start (s)"))


def fmt(x) -> str:
    """A table cell: 4 significant digits in fixed point, thousands grouped, '—' for a figure that
    is not defined (:func:`agents.core.numeric.fmt_figure`: the same format as the recorder's tables)."""
    return fmt_figure(x)


def _table(header: list[str], rows: list[list]) -> list[str]:
    return (["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
            + ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows])


def tables(summary: dict, label: str = "", level: int = 2) -> list[str]:
    """The comparison tables of one summary.json, as Markdown lines (``label``: a run-set column),
    each under a heading of ``level`` (2: ``##``, in a run's report; 3 under a run set's ``##``)."""
    lead = [label] if label else []
    lead_h = ["runs"] if label else []
    runs = summary.get("runs", [])
    h = "#" * level
    lines = [f"{h} Whole run", ""]
    lines += _table(lead_h + ["rig", "law", "h1 end (cm)"] + [h for _, h in RUN_COLS],
                    [lead + [r["rig"], r["controller"], r.get("final", {}).get("h1_cm")]
                     + [r["metrics"].get(k) for k, _ in RUN_COLS] for r in runs])
    prow = [lead + [r["rig"], r["controller"]] + [p.get(k) for k, _ in PLATEAU_COLS]
            for r in runs for p in r["metrics"].get("plateaus", [])]
    if prow:
        lines += ["", f"{h} Per plateau of the reference (overshoot eq. 48, errors eq. 47)", ""]
        lines += _table(lead_h + ["rig", "law"] + [h for _, h in PLATEAU_COLS], prow)
    drow = [lead + [r["rig"], r["controller"]] + [_dist_cell(d, k) for k, _ in DIST_COLS]
            for r in runs for d in r["metrics"].get("disturbances", [])]
    if drow:
        lines += ["", f"{h} Disturbances", ""]
        lines += _table(lead_h + ["rig", "law"] + [h for _, h in DIST_COLS], drow)
        lines += ["", "Times used: \"marked\" = when the operator marked the disturbance's start (and end; "
                  "without an end mark, its scheduled duration), \"scheduled\" = the scenario's times."]
    return lines


def _dist_cell(d: dict, key: str):
    """A disturbance table cell: a summary without ``time_source`` (before marks existed, or
    ``twotank simulate``) used the scheduled times."""
    if key == "time_source":
        src = d.get(key) or "scheduled"
        return src if src != "marked" or d.get("end_marked", True) else "marked (start)"
    if key == "scheduled_t_start_s":
        return d.get(key, d.get("t_start_s"))
    return d.get(key)


#: A held figure's name in the measured-vs-predicted table.
HELD_LABELS = {"tv_u_v": "TV(u) (V)", "iae_cm_s": "IAE (cm·s)", "steady_error_pct": "steady error (%)",
               "overshoot_pct": "overshoot (%)", "rejection_time_s": "rejection (s)",
               "peak_dev_cm": "peak deviation (cm)"}


def _held_label(col: str, summary_run: dict | None = None) -> str:
    """``p1.steady_error_pct`` → "plateau 2 (16 cm): steady error (%)"."""
    head, _, field = col.rpartition(".")
    name = HELD_LABELS.get(field, field)
    if not head:
        return name
    i = int(head[1:])
    if head[0] == "p":
        r = (summary_run or {}).get("metrics", {}).get("plateaus", [{}] * (i + 1))[i].get("r_cm")
        return f"plateau {i + 1}{f' ({r:g} cm)' if isinstance(r, (int, float)) else ''}: {name}"
    return f"disturbance {i + 1}: {name}"


def prediction_lines(prediction: dict, summary: dict, level: int = 2) -> list[str]:
    """The measured figures next to their predicted bands (``twotank predict``'s, DIR/prediction.json),
    those outside the band marked, as Markdown lines; [] when no run of the summary was predicted."""
    rows = compare(prediction, summary)
    if not rows:
        return []
    runs = {r["rig"]: r for r in summary.get("runs", [])}
    first = next(iter(prediction["rigs"].values()))
    out = [f"{'#' * level} Measured vs predicted", "",
           f"The band is p5–p95 over {first['variants']} plants drawn from the rig's model file and its uncertainty "
           f"(`{first['model']}`, sensor noise {first['sensors']['noise_std_cm']:.3g} cm), run by `twotank predict` "
           "before the run; **outside** marks a measured figure outside its band.", ""]
    body = [[r["rig"], _held_label(r["metric"], runs.get(r["rig"])), r["measured"], r["p5"], r["p50"], r["p95"],
             "—" if r["inside"] is None else ("inside" if r["inside"] else "**outside**")] for r in rows]
    out += _table(["rig", "figure", "measured", "p5", "p50", "p95", ""], body)
    known = [r for r in rows if r["inside"] is not None]
    out += ["", f"{sum(r['inside'] for r in known)} of {len(known)} measured figures inside their predicted band."]
    return out


def manifest_lines(summary: dict) -> list[str]:
    """The run manifest of a summary (:mod:`agents.bus.manifest`) as Markdown lines: the facts,
    then the files with their SHA-256; [] when the summary has none (an older run)."""
    man = summary.get("manifest")
    if not isinstance(man, dict):
        return []
    lines = ["## Run manifest", ""] + [f"{'  ' if ln.startswith('  ') else ''}- {ln.strip()}" for ln in format_lines(man)] + [""]
    lines += _table(["file", "role", "sha256", "bytes"],
                    [[f"`{f.get('path')}`", f.get("role"), f"`{f.get('sha256')}`", f.get("bytes")]
                     for f in man.get("files", [])])
    return lines + ["", "The files themselves are embedded in summary.json (manifest.files[].content)."]


def gate_lines(summary: dict) -> list[str]:
    """The safety gate's section (:mod:`agents.apps.launcher.gate`): its state, what it ran, one
    line per failed criterion, its figures; [] when the run's manifest has no gate (a simulated
    deploy, an older run)."""
    man = summary.get("manifest")
    g = man.get("gate") if isinstance(man, dict) else None
    if not isinstance(g, dict) or g.get("state") == "not needed":
        return []
    v = g.get("verdict") or {}
    lines = ["## Safety gate", "", f"**{g.get('state')}**" + (f": {v['gate']}" if v.get("gate") else "")]
    if g.get("mode") == "off":
        lines[-1] += " (`--gate off`: the law went to the hardware unchecked)"
    lines += [""] + [f"- {r}" for r in v.get("reasons", [])] + ([""] if v.get("reasons") else [])
    figs = v.get("figures") or {}
    if figs:
        lines += _table(["figure", "value"], [[k, x] for k, x in figs.items()])
    crit = g.get("criteria") or {}
    if crit:
        lines += ["", "Criteria ([gate] of the deploy file): " + ", ".join(f"{k} = {x}" for k, x in crit.items())]
    return lines


def load_traces(d: Path, summary: dict) -> dict[str, Result]:
    """rig → its trace (runs whose DIR/<rig>.npz is missing are left out)."""
    return {r["rig"]: load_trace(d / f"{r['rig']}.npz") for r in summary.get("runs", [])
            if (d / f"{r['rig']}.npz").is_file()}


def error_pct(h1: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Eq. 47, |h1 − r| / r · 100 (%), NaN where r = 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r > 0, np.abs(h1 - r) / r * 100.0, np.nan)


def label_of(run: dict) -> str:
    """A run's name in a legend: its law, and its rig when the rig is not named after the law."""
    rig, law = run["rig"], run.get("controller") or ""
    return law if rig == law or not law else f"{rig} ({law})"


def write_csv(path: Path, runs: list[dict], traces: dict) -> Path:
    """The figures' data, one row per sample k: t_s, r_cm, then per run h1_cm, h2_cm (the levels
    as read), u_applied_v (the voltage applied, held over [t_k, t_k+1): empty on the last sample)
    and error_pct (eq. 47), each suffixed ``.<rig>``."""
    first = traces[runs[0]["rig"]]
    t = first.t_s
    cols = {"t_s": t, "r_cm": first.r_cm}
    for r in runs:
        tr, n = traces[r["rig"]], len(t)
        rig = r["rig"]
        cols[f"h1_cm.{rig}"] = tr.h1_cm[:n]
        cols[f"h2_cm.{rig}"] = tr.h2_cm[:n]
        u = np.full(n, np.nan)
        u[: min(n, len(tr.u_applied_v))] = tr.u_applied_v[:n]
        cols[f"u_applied_v.{rig}"] = u
        cols[f"error_pct.{rig}"] = error_pct(tr.h1_cm[:n], tr.r_cm[:n])
    names = list(cols)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for i in range(len(t)):
            w.writerow(["" if not np.isfinite(v := float(cols[c][i])) else repr(v) for c in names])
    return path


FIG_FORMATS = ("png", "pdf", "svg")


def figures(d: Path, summary: dict, traces: dict, formats: tuple[str, ...] = FIG_FORMATS) -> list[Path]:
    """Write the figures of a run directory (each in ``formats``: PNG, PDF, SVG by default) and
    their data as CSV; returns the paths the report links (the PNGs, else the first format's).
    Raises ImportError without matplotlib."""
    # lazy: matplotlib is the optional extra [report] (~0.1 s of import): the tables need none of it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (after use("Agg"): the same optional extra)

    runs = [r for r in summary.get("runs", []) if r["rig"] in traces]
    if not runs:
        return []
    fig = _Figures(plt, d, summary, runs, traces, formats)
    write_csv(d / "fig_data.csv", runs, traces)
    _levels(fig)
    _pump(fig)
    _error(fig)
    for i, dist in enumerate(fig.dists):
        _disturbance(fig, i, dist)
    return fig.paths


class _Figures:
    """What the figures of one run directory share: pyplot, the runs and their colours, the
    reference, the disturbances, the scenario's name, and the PNGs written so far."""

    def __init__(self, plt, d: Path, summary: dict, runs: list[dict], traces: dict,
                 formats: tuple[str, ...] = FIG_FORMATS):
        self.plt, self.d, self.runs, self.traces, self.formats = plt, d, runs, traces, formats
        colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        self.color = {r["rig"]: colors[i % len(colors)] for i, r in enumerate(runs)}
        self.dists = runs[0]["metrics"].get("disturbances", [])
        self.ref = traces[runs[0]["rig"]]
        self.scen = summary.get("scenario", d.name)
        self.paths: list[Path] = []

    def save(self, fig, stem: str) -> None:
        for ext in self.formats:
            fig.savefig(self.d / f"{stem}.{ext}", dpi=200, bbox_inches="tight")
        self.plt.close(fig)
        self.paths.append(self.d / f"{stem}.{'png' if 'png' in self.formats else self.formats[0]}")

    def shade(self, ax, with_label: bool) -> None:
        for i, dist in enumerate(self.dists):
            ax.axvspan(dist["t_start_s"], dist["t_end_s"], color="0.6", alpha=0.25, lw=0,
                       label="disturbance" if with_label and i == 0 else None)

    def overlay(self, height_in: float, draw, title: str, ylabel: str, stem: str) -> None:
        """One axes over the whole run (``draw(ax)`` plots the laws), the disturbances shaded."""
        fig, ax = self.plt.subplots(figsize=(9, height_in))
        self.shade(ax, True)
        draw(ax)
        ax.set_xlabel("t (s)")
        ax.set_title(f"{self.scen}: {title}", fontsize=10, loc="left")
        _finish(ax, ylabel)
        self.save(fig, stem)

    def pump_line(self, ax, tr, run, lw=0.8):
        u = tr.u_applied_v
        ax.step(tr.t_s[: len(u)], u, where="post", lw=lw, color=self.color[run["rig"]], alpha=0.75,
                label=label_of(run))


def _finish(ax, ylabel: str, legend: bool = True) -> None:
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.margins(x=0)
    if legend:  # outside the data, right of the axes
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


# --- one axes per quantity, the laws overlaid -------------------------------------------------------


def _levels(f: _Figures) -> None:
    def draw(ax):
        ax.plot(f.ref.t_s, f.ref.r_cm, "k--", lw=1.2, label="reference r", zorder=5)  # on top of the h1s
        for run in f.runs:
            tr = f.traces[run["rig"]]
            ax.plot(tr.t_s, tr.h1_cm, lw=1.4, color=f.color[run["rig"]], label=f"h1, {label_of(run)}")

    f.overlay(3.6, draw, "level h1 of tank 1", "h1 (cm)", "fig_levels")


def _pump(f: _Figures) -> None:
    def draw(ax):
        for run in f.runs:
            f.pump_line(ax, f.traces[run["rig"]], run)
        ax.set_ylim(-0.5, 12.5)

    f.overlay(3.2, draw, "pump voltage applied u (0..12 V)", "u (V)", "fig_pump")


def _error(f: _Figures) -> None:
    def draw(ax):
        hi = 1.0
        for run in f.runs:
            tr = f.traces[run["rig"]]
            e = error_pct(tr.h1_cm, tr.r_cm)
            ax.plot(tr.t_s, e, lw=1.0, color=f.color[run["rig"]], label=label_of(run))
            if np.isfinite(e).any():
                hi = max(hi, float(np.nanpercentile(e, 99)))
        ax.set_ylim(0, 1.1 * hi)

    f.overlay(3.2, draw, "tracking error |h1 − r| / r · 100 (eq. 47)", "error (%)", "fig_error")


def _disturbance(f: _Figures, i: int, dist: dict) -> None:
    """Zoomed around disturbance ``i``: h1 − r, u, error on a shared time window."""
    t0, t1 = dist["t_start_s"], dist["t_end_s"]
    lo, hi_t = t0 - max(20.0, 0.5 * (t1 - t0)), t1 + max(60.0, 2.0 * (t1 - t0))
    fig, axes = f.plt.subplots(3, 1, figsize=(9, 6.4), sharex=True)
    for ax in axes:
        ax.axvspan(t0, t1, color="0.6", alpha=0.25, lw=0, label=f"{dist['kind']} ({t0:g}–{t1:g} s)")
    for run in f.runs:
        tr, c = f.traces[run["rig"]], f.color[run["rig"]]
        t, u = tr.t_s, tr.u_applied_v
        m = (t >= lo) & (t <= hi_t)
        axes[0].plot(t[m], (tr.h1_cm - tr.r_cm)[m], lw=1.3, color=c, label=label_of(run))
        mu = m[: len(u)]
        axes[1].step(t[: len(u)][mu], u[mu], where="post", lw=0.9, color=c, alpha=0.8, label=label_of(run))
        axes[2].plot(t[m], error_pct(tr.h1_cm, tr.r_cm)[m], lw=1.1, color=c, label=label_of(run))
    axes[0].axhline(0.0, color="k", lw=0.8, ls="--")
    axes[0].set_title(f"{f.scen}: disturbance {i + 1}, {dist['kind']} from {t0:g} to {t1:g} s (zoomed)",
                      fontsize=10, loc="left")
    _finish(axes[0], "h1 − r (cm)")
    _finish(axes[1], "u applied (V)", legend=False)
    _finish(axes[2], "error (%)", legend=False)
    axes[1].set_ylim(-0.5, 12.5)
    axes[2].set_xlabel("t (s)")
    axes[2].set_xlim(lo, hi_t)
    f.save(fig, f"fig_disturbance_{i + 1}")


def report_dir(d: Path, with_figures: bool = True, formats: tuple[str, ...] = FIG_FORMATS) -> tuple[Path, list[str]]:
    """Write ``d/report.md`` (and the figures, in ``formats``); returns its path and the table lines."""
    sp = d / "summary.json"
    if not sp.is_file():
        raise FileNotFoundError(f"{d}: no summary.json (is it the --out DIR of twotank run / simulate?)")
    summary = json.loads(sp.read_text())
    tab = tables(summary, level=2)
    lines = [f"# {summary.get('scenario', d.name)} — {d.name}", ""]
    meta = {k: summary[k] for k in ("status", "duration_s", "ts_s", "mode", "source", "deploy") if k in summary}
    if meta:
        lines += [", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}" for k, v in meta.items()), ""]
    lines += tab if summary.get("runs") else [f"No run: {summary.get('status', 'nothing was run')}."]
    gl = gate_lines(summary)
    if gl:
        lines += [""] + gl
    pred = d / "prediction.json"
    if pred.is_file():
        lines += [""] + prediction_lines(json.loads(pred.read_text()), summary)
    man = manifest_lines(summary)
    if man:
        lines += [""] + man
    figs: list[Path] = []
    note = ""
    if with_figures:
        try:
            figs = figures(d, summary, load_traces(d, summary), formats)
        except ImportError:
            note = ("Figures need matplotlib, the `report` extra: `pip install 'twotank-lab[report]'` "
                    "(the tables above do not).")
    if figs:
        lines += ["", "## Figures", "",
                  f"Each as {', '.join(f.upper() for f in formats)}; the data behind them in "
                  f"[fig_data.csv](fig_data.csv).", ""]
        lines += [f"![{p.stem}]({p.name})" for p in figs]
    if note:
        lines += ["", note]
    out = d / "report.md"
    out.write_text("\n".join(lines) + "\n")
    return out, tab


def _print_manifest(d: Path) -> None:
    """The run's manifest and the disturbance times its metrics used, on stdout."""
    summary = json.loads((d / "summary.json").read_text())
    man = summary.get("manifest")
    print(f"  manifest of {d}:" if isinstance(man, dict) else f"  {d}: no manifest (a run before manifests, or simulate)")
    for ln in format_lines(man) if isinstance(man, dict) else []:
        print(f"    {ln}")
    for r in summary.get("runs", []):
        for dist in r["metrics"].get("disturbances", []):
            src = _dist_cell(dist, "time_source")
            print(f"  {r['rig']}: disturbance {dist.get('kind', '')} {_s(dist.get('t_start_s'))}-{_s(dist.get('t_end_s'))} s "
                  f"({src}; scheduled {_s(_dist_cell(dist, 'scheduled_t_start_s'))} s)")


def _print_prediction(d: Path) -> None:
    """How many measured figures fell inside their predicted bands, and which did not, on stdout."""
    if not (d / "prediction.json").is_file():
        return
    rows = compare(json.loads((d / "prediction.json").read_text()), json.loads((d / "summary.json").read_text()))
    known = [r for r in rows if r["inside"] is not None]
    print(f"  measured vs predicted (DIR/prediction.json): {sum(r['inside'] for r in known)} of {len(known)} inside")
    for r in known:
        if not r["inside"]:
            print(f"    outside: {r['rig']} {r['metric']} = {r['measured']:.4g}, band {r['p5']:.4g} … {r['p95']:.4g}")


def _s(x) -> str:
    return f"{x:g}" if isinstance(x, (int, float)) else "—"


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank report", description=describe(__doc__))
    ap.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="run directories (with summary.json)")
    ap.add_argument("--out", type=Path, default=None, help="also write one report with every DIR's tables")
    ap.add_argument("--no-figures", action="store_true", help="tables only")
    ap.add_argument("--formats", default=",".join(FIG_FORMATS), metavar="LIST",
                    help=f"the figures' formats, comma-separated (default {','.join(FIG_FORMATS)}; the lab "
                         f"service's pages need svg only)")
    args = ap.parse_args(argv)
    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    if not formats or set(formats) - set(FIG_FORMATS):
        ap.error(f"--formats {args.formats!r}: a comma-separated list of {', '.join(FIG_FORMATS)}")
    try:  # every place this writes, before it writes any: DIR/report.md (and figures), --out
        for d in args.dirs:
            if d.is_dir():
                output_dir(d, "run directory")
        if args.out is not None:
            output_file(args.out, "--out")
    except ConfigError as e:
        print(f"twotank report: {e}", file=sys.stderr)
        return 2
    combined = ["# Comparison", ""]
    try:
        import matplotlib  # probe: is the optional extra [report] installed?  # noqa: F401
    except ImportError:
        if not args.no_figures:
            print("twotank report: matplotlib is not installed (the `report` extra): writing tables only",
                  file=sys.stderr)
    for d in args.dirs:
        try:
            path, tab = report_dir(d, with_figures=not args.no_figures, formats=formats)
        except (OSError, KeyError, ValueError) as e:  # no summary.json, not a run's; the disk full
            print(f"twotank report: {e}", file=sys.stderr)
            return 2
        print(f"twotank report: wrote {path}")
        _print_manifest(d)
        _print_prediction(d)
        combined += [f"## {d}", ""] + tables(json.loads((d / "summary.json").read_text()), level=3) + [""]
    if args.out is not None:
        args.out.write_text("\n".join(combined))
        print(f"twotank report: wrote {args.out}")
    return 0
