"""Disturbance times from the operator's marks (pure: numpy and ``twotank_msgs`` at most, no I/O).

On a rig the paper's disturbances are made by hand, and the person at the rig marks when each
really started and ended (``twotank operator``: :class:`twotank_msgs.messages.Event` messages of
kinds ``operator.start`` / ``operator.end`` on ``twotank/<rig>/operator``, ``data["index"]`` the
disturbance's index in the scenario, ``t`` the experiment time of the mark in s). The rejection
metrics of a rig run are measured from those times where they exist, the scheduled ones otherwise,
and say which. A disturbance the rig applies itself (a valve or an auxiliary inflow driven by the rig
bridge, :mod:`agents.hardware.outputs`) is marked by the bridge's ``output.on`` / ``output.off`` events
(``data["index"]`` likewise; marked by "<bridge> (<output>)"), when the board confirmed the change:

- a disturbance with a start mark runs from its first start mark to the first end mark after it
  (``end_marked`` true), or for its scheduled duration when no end was marked
  (``end_marked`` false); its ``time_source`` is ``"marked"``;
- a disturbance without a start mark keeps its scheduled window (``time_source`` ``"scheduled"``;
  an end mark alone is not enough to place it, and is ignored).

:func:`windows` turns marks into windows; :func:`metrics_with_windows` runs the metrics kernel
(:class:`agents.kernels.metrics.MetricsKernel`, the same one the metrics agent streams) over a trace
with them; :func:`annotate` adds each window's source and scheduled times to the summary's
per-disturbance figures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.kernels.metrics import MetricsKernel, event_kind

START, END = "operator.start", "operator.end"
RIG_START, RIG_END = "output.on", "output.off"  #: the rig bridge's confirmed output changes
MARKED, SCHEDULED = "marked", "scheduled"


@dataclass(frozen=True)
class Window:
    """One disturbance's window for the metrics: [t_start_s, t_end_s) in experiment time (s)."""

    index: int  #: the disturbance's index in the scenario's list
    kind: str  #: "inflow" / "outlet"
    t_start_s: float
    t_end_s: float
    time_source: str  #: "marked" (from the operator's start mark) or "scheduled"
    scheduled_t_start_s: float
    scheduled_t_end_s: float
    end_marked: bool = False  #: the end came from an end mark (else: the scheduled duration)
    marked_by: str = ""  #: the operator who marked the start


def windows(disturbances, marks) -> list[Window]:
    """The windows of the scenario's ``disturbances`` (objects with ``t_start_s``, ``t_end_s``),
    from the operator ``marks`` (Events; other kinds and marks of no disturbance are ignored), in
    the order of the scenario's list. See the module docstring for the rules."""
    starts: dict[int, tuple[float, str]] = {}
    ends: dict[int, list[float]] = {}
    n = len(disturbances)
    for m in sorted(marks, key=lambda ev: ev.t):
        i = m.data.get("index") if isinstance(m.data, dict) else None
        if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < n:
            continue
        if m.kind in (START, RIG_START) and i not in starts:
            who = m.data.get("operator", m.source) if m.kind == START else f"{m.source} ({m.data.get('output', '')})"
            starts[i] = (float(m.t), str(who))
        elif m.kind in (END, RIG_END):
            ends.setdefault(i, []).append(float(m.t))
    out = []
    for i, ev in enumerate(disturbances):
        s, e = float(ev.t_start_s), float(ev.t_end_s)
        if i not in starts:
            out.append(Window(i, event_kind(ev), s, e, SCHEDULED, s, e))
            continue
        t0, who = starts[i]
        after = [t for t in ends.get(i, []) if t > t0]
        t1 = after[0] if after else t0 + (e - s)
        out.append(Window(i, event_kind(ev), t0, t1, MARKED, s, e, end_marked=bool(after), marked_by=who))
    return out


def any_marked(wins: list[Window]) -> bool:
    return any(w.time_source == MARKED for w in wins)


def metrics_with_windows(scenario, wins: list[Window], t, h1, h2, r, u):
    """The run's final ``twotank_msgs.Metrics`` from samples k = 0..N-1 (1-D arrays: s, cm, cm, cm,
    V) with the disturbances placed at ``wins`` (the plateaus' response windows are cut at them
    too, as at scheduled ones). A sample with a non-finite value (lost on the way) is skipped, as
    the metrics agent skips a gap: the figures hold the samples that came."""
    t, h1, h2, r, u = (np.asarray(a, dtype=np.float64) for a in (t, h1, h2, r, u))
    ok = np.isfinite(t) & np.isfinite(h1) & np.isfinite(h2) & np.isfinite(r) & np.isfinite(u)
    kern = MetricsKernel.from_scenario(scenario, disturbances=sorted(wins, key=lambda w: (w.t_start_s, w.index)))
    kern.update(t[ok], h1[ok], h2[ok], r[ok], u[ok])
    k_last = int(np.flatnonzero(ok)[-1]) if ok.any() else 0
    return kern.snapshot(t=float(t[k_last]) if ok.any() else 0.0, seq=k_last, final=True)


def annotate(figures: list[dict], wins: list[Window]) -> list[dict]:
    """The summary's per-disturbance figures (dicts in the kernel's order: by start time) with each
    window's ``index``, ``time_source``, ``scheduled_t_start_s``/``scheduled_t_end_s``,
    ``end_marked`` and ``marked_by`` added (``t_start_s``/``t_end_s`` are the times used)."""
    order = sorted(wins, key=lambda w: (w.t_start_s, w.index))
    out = []
    for fig, w in zip(figures, order):
        extra = {"index": w.index, "time_source": w.time_source, "scheduled_t_start_s": w.scheduled_t_start_s,
                 "scheduled_t_end_s": w.scheduled_t_end_s}
        if w.time_source == MARKED:
            extra.update(end_marked=w.end_marked, marked_by=w.marked_by)
        out.append({**fig, **extra})
    return out + figures[len(out):]


__all__ = ["MARKED", "SCHEDULED", "Window", "annotate", "any_marked", "metrics_with_windows", "windows"]
