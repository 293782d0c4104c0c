"""``summary.json``: the figures of a set of runs of one scenario, and the comparison table.

The in-process simulator (``twotank simulate``) and the distributed launcher (``twotank run``)
write the same file through :func:`write_summary`::

    {"scenario": "paper-nominal",
     "runs": [{"rig": "bc", "controller": "bc",
               "final": {"h1_cm": 8.0, "h2_cm": 3.4},
               "metrics": {"iae_cm_s": ..., "u_max_v": ..., "u_min_v": ..., "tv_u_v": ...,
                           "plateaus": [{"r_cm": ..., "rise_time_s": ..., "overshoot_pct": ...,
                                         "steady_error_pct": ..., "ramp_end_error_pct": ...,
                                         "u_steady_v": ..., ...}],
                           "disturbances": [{"t_start_s": ..., "peak_dev_cm": ...,
                                             "rejection_time_s": ..., ...}],
                           ...},
               ...}],
     ...}

``metrics`` is every field of the run's final ``twotank_msgs.Metrics`` but the message envelope
(type, t, seq); a figure that could not be computed is ``null``. Extra keys (at the top level or
in a run) are allowed; readers ignore what they do not know. Units are in the key names.
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path
from typing import Any, Iterable, Mapping

import msgspec

#: Keys of the Metrics message that are its envelope, not figures.
_ENVELOPE = ("type", "t", "seq")


def metrics_dict(metrics) -> dict[str, Any]:
    """A ``twotank_msgs.Metrics`` (or an already plain mapping) as JSON-ready builtins, without
    the message envelope. Non-finite floats become None."""
    d = msgspec.to_builtins(metrics) if not isinstance(metrics, Mapping) else dict(metrics)
    for k in _ENVELOPE:
        d.pop(k, None)
    return _finite(d)


def _finite(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def build_run_entry(rig: str, controller: str, final_h1: float, final_h2: float, metrics,
                    **extra: Any) -> dict[str, Any]:
    """One element of ``runs``: the rig's name, its control law, the final levels (cm) and its
    final metrics (a ``twotank_msgs.Metrics``); ``extra`` keys are added as they are."""
    entry = {"rig": str(rig), "controller": str(controller),
             "final": {"h1_cm": float(final_h1), "h2_cm": float(final_h2)},
             "metrics": metrics_dict(metrics)}
    entry.update(_finite(dict(extra)))
    return entry


def write_summary(out_dir: str | Path, scenario_name: str, runs: Iterable[Mapping[str, Any]],
                  **extra: Any) -> Path:
    """Write ``out_dir/summary.json`` (directory created) and return its path."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    doc = {"scenario": str(scenario_name), "runs": [dict(r) for r in runs]}
    doc.update(_finite(dict(extra)))
    path = d / "summary.json"
    path.write_bytes(msgspec.json.format(msgspec.json.encode(doc), indent=2) + b"\n")
    return path


def read_summary(path: str | Path) -> dict[str, Any]:
    """A summary written by :func:`write_summary` (a directory or the file itself); ValueError
    naming the file if it is not one."""
    p = Path(path)
    if p.is_dir():
        p = p / "summary.json"
    try:
        doc = msgspec.json.decode(p.read_bytes())
    except (OSError, msgspec.DecodeError) as e:
        raise ValueError(f"{p}: not a readable summary.json ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("runs"), list) or "scenario" not in doc:
        raise ValueError(f"{p}: not a summary (needs 'scenario' and a list 'runs')")
    for i, run in enumerate(doc["runs"]):
        missing = [k for k in ("rig", "controller", "final", "metrics") if k not in run]
        if missing:
            raise ValueError(f"{p}: runs[{i}] lacks {', '.join(missing)}")
    return doc


# ---------------------------------------------------------------------------------------------
# The comparison table (the shape of the paper's Table 2, with numbers).


def _fmt(v, digits: int = 2) -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and not math.isfinite(v):
        return "—"
    return f"{v:.{digits}f}"


def _max(values):
    vals = [v for v in values if v is not None]
    return max(vals) if vals else None


def comparison_rows(runs: list[Mapping[str, Any]]) -> list[tuple[str, list[str]]]:
    """(criterion, one cell per run) rows of the comparison table, from summary run entries."""
    ms = [r["metrics"] for r in runs]
    rows: list[tuple[str, list[str]]] = []

    def row(label, fn, digits=2):
        rows.append((label, [_fmt(fn(m), digits) for m in ms]))

    row("tracking error % (eq. 47, worst plateau)", lambda m: _max(p.get("steady_error_pct") for p in m.get("plateaus", [])))
    row("overshoot % (eq. 48, worst plateau)", lambda m: _max(p.get("overshoot_pct") for p in m.get("plateaus", [])))
    n_plat = max((len(m.get("plateaus", [])) for m in ms), default=0)
    for i in range(n_plat):
        ref = next(m["plateaus"][i] for m in ms if len(m.get("plateaus", [])) > i)
        head = f"plateau {ref['r_cm']:g} cm [{ref.get('t_start_s', 0):g}, {ref.get('t_end_s', 0):g}) s:"
        rows.append((head, ["" for _ in ms]))

        def pl(key, i=i):
            return lambda m: m["plateaus"][i].get(key) if len(m.get("plateaus", [])) > i else None

        row("  rise time 10→90 % (s)", pl("rise_time_s"), 1)
        row("  overshoot (%)", pl("overshoot_pct"))
        row("  steady error, last 20 s (%)", pl("steady_error_pct"))
        row("  error at ramp end (%)", pl("ramp_end_error_pct"))
        row("  steady voltage (V)", pl("u_steady_v"))
        row("  settling time ±2 % (s)", pl("settling_time_s"), 1)
    row("u max (V)", lambda m: m.get("u_max_v"))
    row("u min (V)", lambda m: m.get("u_min_v"))
    row("u mean (V)", lambda m: m.get("u_mean_v"))
    row("TV(u), chattering (V)", lambda m: m.get("tv_u_v"), 1)
    row("IAE (cm·s)", lambda m: m.get("iae_cm_s"), 1)
    row("ISE (cm²·s)", lambda m: m.get("ise_cm2_s"), 1)
    row("energy Σu²·Ts (V²·s)", lambda m: m.get("energy_v2_s"), 0)
    row("time above 29 cm (s)", lambda m: m.get("time_above_29_s"), 1)
    n_dist = max((len(m.get("disturbances", [])) for m in ms), default=0)
    for i in range(n_dist):
        ref = next(m["disturbances"][i] for m in ms if len(m.get("disturbances", [])) > i)
        rows.append((f"disturbance {ref.get('kind', '')} at {ref['t_start_s']:g} s:", ["" for _ in ms]))

        def di(key, i=i):
            return lambda m: m["disturbances"][i].get(key) if len(m.get("disturbances", [])) > i else None

        row("  peak deviation (cm)", di("peak_dev_cm"), 3)
        row("  rejection time (s)", di("rejection_time_s"), 1)
    rows.append(("final h1 / h2 (cm)", [f"{r['final']['h1_cm']:.2f} / {r['final']['h2_cm']:.2f}" for r in runs]))
    return rows


def format_table(summary: Mapping[str, Any]) -> str:
    """The comparison table of a summary as aligned text: one column per run (its controller,
    or rig/controller when rigs and controllers differ), one row per criterion."""
    runs = list(summary["runs"])
    heads = [r["controller"] if r["rig"] == r["controller"] else f"{r['rig']}/{r['controller']}" for r in runs]
    rows = comparison_rows(runs)
    w0 = max([len("criterion")] + [len(label) for label, _ in rows])
    ws = [max([len(h)] + [len(cells[j]) for _, cells in rows]) for j, h in enumerate(heads)]
    lines = [f"scenario {summary['scenario']}",
             "  ".join([f"{'criterion':<{w0}}"] + [f"{h:>{w}}" for h, w in zip(heads, ws)])]
    lines.append("-" * len(lines[-1]))
    for label, cells in rows:
        lines.append("  ".join([f"{label:<{w0}}"] + [f"{c:>{w}}" for c, w in zip(cells, ws)]).rstrip())
    return "\n".join(lines)


__all__ = ["build_run_entry", "comparison_rows", "format_table", "metrics_dict", "read_summary", "write_summary"]


def default_out_dir(name: str) -> Path:
    """runs/<name>-<YYYYmmdd-HHMMSS>/ under the current directory (a -2, -3... suffix if taken):
    where `twotank simulate`, `run` and `demo` write by default."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{name}-{stamp}"
    out, i = base, 1
    while out.exists():
        i += 1
        out = base.with_name(f"{base.name}-{i}")
    return out
