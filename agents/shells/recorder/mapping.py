"""Bus → Rerun mapping: the pure kernel of the recorder (twotank_msgs only: no Rerun, no I/O).

A bus sample (Zenoh key + decoded message) becomes rows ``(entity, kind, t_s, seq, value, level)``
on entity paths that mirror the keys::

    /<rig>/levels/{h1,h2,u_applied,overflow}      cm, cm, V, 0/1
    /<rig>/pump/u                                 V (the command as published)
    /<rig>/reference/{r,r_dot,r_ddot}             cm, cm/s, cm/s²
    /<rig>/disturbance/{q_in,outlet1_scale}       cm³/s, × (factor on tank 1's outlet)
    /<rig>/controller/{u,<internal>...}           V, the law's own signals (S, e1, e2, integral, ...)
    /<rig>/tracking/error_pct                     eq. 47 |h1 − r| / r · 100 (levels k joined with reference k)
    /<rig>/metrics/<field>                        the running metrics (field names carry the unit)
    /<rig>/metrics/final                          the final metrics as a Markdown table (static: visible
                                                  at any cursor; a placeholder until the run ends)
    /compare/final                                with several rigs: their final metrics side by side
    /<rig>/events                                 text log: events, agents up/down, law changes
    /<rig>/alive/<agent>                          state lane: "up" / "down" (liveliness)

Row kinds: ``scalar`` (float, Rerun Scalars), ``text`` (TextLog, ``level`` INFO/WARN/ERROR),
``state`` (StateChange), ``doc`` (TextDocument, Markdown, logged as **static**: a document the
viewer shows whatever the cursor, e.g. the final metrics, without scrubbing to the end).

Timelines (the writer builds them from each row's ``t_s`` and ``seq`` and the receive time):
``t`` — experiment time as a **duration** (s, stored as integer ns): Ts is 0.1 s or 0.01 s, which a
sequence of whole seconds cannot hold, and a duration timeline is shown and scrubbed in s/min by the
viewer; ``seq`` — the plant sample index (sequence), exact for joins and gap counting; ``wall_time``
— the receive time (timestamp), to line up with the lab's clock and other logs.

Series styling (name with rig and unit, colour, step or linear, min/max aggregation) is computed
here, once per entity (:meth:`Mapper.take_new_styles`); the writer logs it as static. The default
blueprint is described as plain data (:func:`blueprint`, a :class:`Layout`); :mod:`.rrd` turns it
into ``rerun.blueprint`` objects. Colours: each rig its Tableau-10 colour (h1, pump u, error), h2
its complementary hue (never two shades of one colour), the reference a gold that no rig uses and
that reads on Rerun's dark theme and on white, drawn wider than h1 so it shows where they overlap.
"""

from __future__ import annotations

import colorsys
from typing import Literal, NamedTuple

from agents.core.numeric import fmt_figure
from twotank_msgs import Controller, Disturbance, Event, Levels, Metrics, Pump, Reference, keys

Kind = Literal["scalar", "text", "state", "doc"]


class Row(NamedTuple):
    """One value on one entity at one instant: experiment time ``t_s`` (s) and sample index ``seq``."""

    entity: str
    kind: str
    t_s: float
    seq: int
    value: float | str
    level: str = ""


class Style(NamedTuple):
    """Static styling of one series: legend ``name`` (rig, field and unit), ``color`` (r, g, b), ``unit``."""

    entity: str
    name: str
    color: tuple[int, ...]  # (r, g, b) or (r, g, b, alpha)
    unit: str
    step: bool = False  # drawn as steps (held values: pump command, disturbances, flags)
    width: float = 1.5  # line width, ui points
    minmax: bool = False  # zoomed out, draw the min..max of the samples a pixel covers (a band)


#: Base colour of rig i (overlaid rigs are told apart by colour); the Tableau 10 palette.
RIG_COLORS: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
#: The reference r: gold, in no rig's palette, readable on dark and light backgrounds.
REFERENCE_COLOR = (255, 196, 0)
#: Colours of a controller's internals and of running metrics, cycled in order of first appearance.
SIGNAL_COLORS: tuple[tuple[int, int, int], ...] = (
    (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194), (23, 190, 207),
    (188, 189, 34), (127, 127, 127),
)

#: Units of the fixed fields, by (stream, field).
UNITS: dict[tuple[str, str], str] = {
    ("levels", "h1"): "cm", ("levels", "h2"): "cm", ("levels", "u_applied"): "V",
    ("levels", "overflow"): "0/1",
    ("pump", "u"): "V",
    ("reference", "r"): "cm", ("reference", "r_dot"): "cm/s", ("reference", "r_ddot"): "cm/s²",
    ("disturbance", "q_in"): "cm³/s", ("disturbance", "outlet1_scale"): "×",
    ("controller", "u"): "V",
    ("tracking", "error_pct"): "%",
}
#: Unit of a name by its suffix (config and metrics names carry their unit: iae_cm_s, u_max_v, ...).
SUFFIX_UNITS: tuple[tuple[str, str], ...] = (
    ("_cm2_s", "cm²·s"), ("_cm_s", "cm·s"), ("_v2_s", "V²·s"), ("_pct", "%"), ("_cm", "cm"),
    ("_v", "V"), ("_s", "s"),
)
#: Fields drawn as steps: values held over the sample interval.
STEP_FIELDS = {("pump", "u"), ("levels", "u_applied"), ("levels", "overflow"), ("controller", "u"),
               ("disturbance", "q_in"), ("disturbance", "outlet1_scale")}
#: Running-metrics fields that become series (the lists go into the final document).
METRIC_FIELDS = ("iae_cm_s", "ise_cm2_s", "u_max_v", "u_min_v", "u_mean_v", "energy_v2_s", "tv_u_v",
                 "time_above_29_s", "error_pct")
LEVELS = {"info": "INFO", "warning": "WARN", "error": "ERROR"}
#: Fields whose zoomed-out view is the min..max band of the samples under each pixel (a chattering
#: 0 ↔ 12 V command stays a band instead of being averaged into a flat 6 V line).
MINMAX_STREAMS = {"pump", "controller", "tracking"}
MINMAX_FIELDS = {("levels", "u_applied")}
#: Final-metrics rows: field, label with unit.
FINAL_FIELDS = (("iae_cm_s", "IAE (cm·s)"), ("ise_cm2_s", "ISE (cm²·s)"), ("u_max_v", "u max (V)"),
                ("u_min_v", "u min (V)"), ("u_mean_v", "u mean (V)"), ("energy_v2_s", "energy Σu²·Ts (V²·s)"),
                ("tv_u_v", "TV(u), chattering (V)"), ("time_above_29_s", "time above 29 cm (s)"),
                ("error_pct", "final error (%, eq. 47)"))
#: Opacity (0..255) of the pump command's line.
PUMP_ALPHA = 170
#: Entity of the comparison of the rigs' final metrics.
COMPARE_FINAL = "/compare/final"
#: At most this many unmatched levels/reference samples are kept per rig for the error-% join.
JOIN_WINDOW = 1024
#: A rig's controller internals the mapping gives a series (and the layout a plot) at most; the
#: values of names beyond are dropped and counted (``Mapper.dropped_internals``): every new name
#: re-sends the layout, so a stream of new names would re-send it without end.
MAX_INTERNALS = 16


def unit_of(stream: str, field: str) -> str:
    """The unit of ``field`` on ``stream``: from the table, else from the name's suffix, else ''."""
    u = UNITS.get((stream, field))
    if u is not None:
        return u
    for suffix, unit in SUFFIX_UNITS:
        if field.endswith(suffix):
            return unit
    return ""


def entity(rig: str, stream: str, field: str | None = None) -> str:
    """Entity path of a field of a rig's stream: ``/<rig>/<stream>/<field>`` (or ``/<rig>/<stream>``)."""
    return f"/{rig}/{stream}" if field is None else f"/{rig}/{stream}/{field}"


def _lighter(c: tuple[int, int, int], f: float = 0.5) -> tuple[int, int, int]:
    return tuple(int(round(x + (255 - x) * f)) for x in c)  # type: ignore[return-value]


def _complement(c: tuple[int, int, int]) -> tuple[int, int, int]:
    """The colour of opposite hue (same lightness and saturation): h2 beside h1."""
    h, l, s = colorsys.rgb_to_hls(*(x / 255 for x in c))
    return tuple(int(round(x * 255)) for x in colorsys.hls_to_rgb((h + 0.5) % 1.0, l, s))  # type: ignore[return-value]


_fmt = fmt_figure


def metrics_markdown(rig: str, m: Metrics) -> str:
    """The final metrics of a rig as Markdown: run figures, then one table row per plateau and
    disturbance. Figures have 4 significant digits in fixed point (:func:`agents.core.numeric.fmt_figure`)."""
    lines = [f"## Final metrics — {rig}", "", f"t = {m.t:.1f} s (sample {m.seq})", "",
             "| figure | value |", "| --- | ---: |"]
    for f, label in FINAL_FIELDS:
        lines.append(f"| {label} | {_fmt(getattr(m, f))} |")
    if m.plateaus:
        lines += ["", "| r (cm) | from (s) | to (s) | rise (s) | overshoot (%) | steady error (%) "
                  "| ramp-end error (%) | u steady (V) | settling (s) |", "|" + " ---: |" * 9]
        for p in m.plateaus:
            lines.append("| " + " | ".join(_fmt(v) for v in (
                p.r_cm, p.t_start_s, p.t_end_s, p.rise_time_s, p.overshoot_pct, p.steady_error_pct,
                p.ramp_end_error_pct, p.u_steady_v, p.settling_time_s)) + " |")
    if m.disturbances:
        lines += ["", "| disturbance | from (s) | to (s) | peak deviation (cm) | rejection (s) |",
                  "| --- |" + " ---: |" * 4]
        for d in m.disturbances:
            lines.append("| " + " | ".join(_fmt(v) for v in (
                d.kind, d.t_start_s, d.t_end_s, d.peak_dev_cm, d.rejection_time_s)) + " |")
    return "\n".join(lines) + "\n"


def compare_markdown(finals: dict[str, Metrics]) -> str:
    """The final metrics of several rigs side by side (one column per rig), as Markdown."""
    rigs = list(finals)
    lines = ["## Final metrics", "", "| figure | " + " | ".join(rigs) + " |", "| --- |" + " ---: |" * len(rigs)]
    for f, label in FINAL_FIELDS:
        lines.append(f"| {label} | " + " | ".join(_fmt(getattr(finals[r], f)) for r in rigs) + " |")
    n_pl = max(len(m.plateaus) for m in finals.values())
    for i in range(n_pl):
        pl = {r: (finals[r].plateaus[i] if i < len(finals[r].plateaus) else None) for r in rigs}
        ref = next(p for p in pl.values() if p is not None)
        for attr, label in (("steady_error_pct", "steady error (%)"), ("overshoot_pct", "overshoot (%)"),
                            ("rise_time_s", "rise (s)")):
            lines.append(f"| r = {_fmt(ref.r_cm)} cm: {label} | "
                         + " | ".join(_fmt(getattr(pl[r], attr) if pl[r] else None) for r in rigs) + " |")
    n_d = max(len(m.disturbances) for m in finals.values())
    for i in range(n_d):
        ds = {r: (finals[r].disturbances[i] if i < len(finals[r].disturbances) else None) for r in rigs}
        ref = next(d for d in ds.values() if d is not None)
        for attr, label in (("peak_dev_cm", "peak deviation (cm)"), ("rejection_time_s", "rejection (s)")):
            lines.append(f"| {ref.kind} at {_fmt(ref.t_start_s)} s: {label} | "
                         + " | ".join(_fmt(getattr(ds[r], attr) if ds[r] else None) for r in rigs) + " |")
    return "\n".join(lines) + "\n"


def pending_markdown(rig: str | None) -> str:
    """The placeholder of a final-metrics document while the run goes on."""
    who = f" — {rig}" if rig else ""
    return f"## Final metrics{who}\n\nThe run is in progress: the table appears here when it ends.\n"


class Mapper:
    """Maps bus samples to rows. Keeps the little state the mapping needs, per rig: the rig's colour
    index, the last (t, seq) seen (liveliness changes carry no time), the pending halves of the
    levels/reference join for error %, and the controller's law (a change is logged as an event).

    Not thread-safe: one mapper per writer thread.
    """

    def __init__(self, rigs: list[str] | tuple[str, ...] = ()):
        self.rigs: list[str] = []
        self._new_rigs: list[str] = []
        self._styled: set[str] = set()
        self._new_styles: list[Style] = []
        self._last: dict[str, tuple[float, int]] = {}
        self._h1: dict[str, dict[int, float]] = {}
        self._r: dict[str, dict[int, float]] = {}
        self._law: dict[str, str] = {}
        self._n_signal: dict[str, int] = {}
        #: rig → names of its controller's internals, in order of first appearance (one plot each)
        self.internals: dict[str, list[str]] = {}
        #: rig → its final metrics (once the metrics agent published them)
        self.finals: dict[str, Metrics] = {}
        self.dropped_internals = 0  #: internals' values of names beyond MAX_INTERNALS (not mapped)
        self._layout_changed = False
        for rig in rigs:
            self._rig(rig)

    # --- bookkeeping -------------------------------------------------------------------------------

    def _rig(self, rig: str) -> int:
        if rig not in self._last:
            keys.check_name("rig", rig)
            self.rigs.append(rig)
            self._new_rigs.append(rig)
            self._last[rig] = (0.0, 0)
            self._h1[rig], self._r[rig] = {}, {}
            self._n_signal[rig] = 0
            self.internals[rig] = []
            self._layout_changed = True
        return self.rigs.index(rig)

    def latest(self, rig: str) -> tuple[float, int]:
        """The latest (t s, seq) seen on ``rig`` ((0, 0) before any)."""
        return self._last.get(rig, (0.0, 0))

    def take_new_rigs(self) -> list[str]:
        """Rigs seen for the first time since the last call (the writer re-sends the blueprint)."""
        out, self._new_rigs = self._new_rigs, []
        return out

    def take_layout_change(self) -> bool:
        """Whether the layout's inputs changed since the last call (a new rig, a new controller
        internal): the writer then re-sends the blueprint."""
        out, self._layout_changed = self._layout_changed, False
        return out

    def take_new_styles(self) -> list[Style]:
        """Styles of the scalar entities first seen since the last call (to log once, as static)."""
        out, self._new_styles = self._new_styles, []
        return out

    def _style(self, rig: str, stream: str, field: str) -> None:
        ent = entity(rig, stream, field)
        if ent in self._styled:
            return
        self._styled.add(ent)
        base = RIG_COLORS[self.rigs.index(rig) % len(RIG_COLORS)]
        width = 1.5
        if stream == "reference":
            color = REFERENCE_COLOR if field == "r" else _lighter(REFERENCE_COLOR, 0.5)
            width = 2.5 if field == "r" else 1.5
        elif (stream, field) in (("levels", "h1"), ("pump", "u"), ("tracking", "error_pct"), ("disturbance", "q_in")):
            color = base
        elif (stream, field) == ("levels", "h2"):
            color = _complement(base)
        elif stream in ("levels", "disturbance"):
            color = _lighter(base, 0.45)
        elif (stream, field) == ("controller", "u"):
            color = _lighter(base, 0.3)
        else:  # controller internals, metrics: a palette, in order of first appearance
            i = self._n_signal[rig]
            self._n_signal[rig] = i + 1
            color = SIGNAL_COLORS[i % len(SIGNAL_COLORS)]
        unit = unit_of(stream, field)
        name = f"{rig} {field}" + (f" [{unit}]" if unit else "")
        minmax = stream in MINMAX_STREAMS or (stream, field) in MINMAX_FIELDS
        if (stream, field) == ("pump", "u"):  # see-through: a chattering law's band does not hide the others
            color = (*color, PUMP_ALPHA)
        self._new_styles.append(Style(ent, name, color, unit, (stream, field) in STEP_FIELDS, width, minmax))

    def _scalar(self, out: list[Row], rig: str, stream: str, field: str, t: float, seq: int, v: float) -> None:
        ent = f"/{rig}/{stream}/{field}"
        if ent not in self._styled:
            self._style(rig, stream, field)
        out.append(Row(ent, "scalar", t, seq, float(v)))

    def _join(self, out: list[Row], rig: str, seq: int, t: float, h1: float | None, r: float | None) -> None:
        """Emit error % for sample ``seq`` once both its level and its reference are known."""
        mine, other = (self._h1[rig], self._r[rig]) if h1 is not None else (self._r[rig], self._h1[rig])
        v = other.pop(seq, None)
        if v is None:
            mine[seq] = h1 if h1 is not None else r  # type: ignore[assignment]
            if len(mine) > JOIN_WINDOW:  # a stream without its partner: forget the oldest
                del mine[next(iter(mine))]
            return
        hh, rr = (h1, v) if h1 is not None else (v, r)
        if rr > 0.0:  # eq. 47 is undefined at r = 0
            self._scalar(out, rig, "tracking", "error_pct", t, seq, abs(hh - rr) / rr * 100.0)

    # --- the mapping -------------------------------------------------------------------------------

    def map(self, key: str, msg) -> list[Row]:
        """Rows of one bus sample: ``key`` (``twotank/<rig>/<stream>``) and its decoded message.

        Raises ValueError on a key outside the lab's layout or a message of the wrong stream.
        """
        rig, stream, _ = keys.parse(key)
        if stream in ("alive", "params"):
            raise ValueError(f"key {key!r} is not a data stream (use Mapper.liveliness for alive keys)")
        self._rig(rig)
        t, seq = msg.t, msg.seq
        if t >= self._last[rig][0]:
            self._last[rig] = (t, seq)
        out: list[Row] = []
        if stream == "levels" and isinstance(msg, Levels):
            self._scalar(out, rig, stream, "h1", t, seq, msg.h1)
            self._scalar(out, rig, stream, "h2", t, seq, msg.h2)
            self._scalar(out, rig, stream, "u_applied", t, seq, msg.u_applied)
            self._scalar(out, rig, stream, "overflow", t, seq, 1.0 if msg.overflow else 0.0)
            self._join(out, rig, seq, t, msg.h1, None)
        elif stream == "pump" and isinstance(msg, Pump):
            self._scalar(out, rig, stream, "u", t, seq, msg.u)
        elif stream == "reference" and isinstance(msg, Reference):
            self._scalar(out, rig, stream, "r", t, seq, msg.r)
            self._scalar(out, rig, stream, "r_dot", t, seq, msg.r_dot)
            self._scalar(out, rig, stream, "r_ddot", t, seq, msg.r_ddot)
            self._join(out, rig, seq, t, None, msg.r)
        elif stream == "disturbance" and isinstance(msg, Disturbance):
            self._scalar(out, rig, stream, "q_in", t, seq, msg.q_in)
            self._scalar(out, rig, stream, "outlet1_scale", t, seq, msg.outlet1_scale)
        elif stream == "controller" and isinstance(msg, Controller):
            if self._law.get(rig) != msg.law:
                self._law[rig] = msg.law
                out.append(Row(entity(rig, "events"), "text", t, seq, f"controller law: {msg.law}", "INFO"))
            self._scalar(out, rig, stream, "u", t, seq, msg.u)
            known = self.internals[rig]
            for name, v in msg.internals.items():
                if name not in known:
                    if len(known) >= MAX_INTERNALS:  # a law has a handful: more is no law's (counted)
                        self.dropped_internals += 1
                        continue
                    known.append(name)
                    self._layout_changed = True
                self._scalar(out, rig, stream, name, t, seq, v)
        elif stream == "metrics" and isinstance(msg, Metrics):
            for f in METRIC_FIELDS:
                v = getattr(msg, f)
                if v is not None:
                    self._scalar(out, rig, stream, f, t, seq, v)
            if msg.final:
                out.append(Row(entity(rig, "metrics", "final"), "doc", t, seq, metrics_markdown(rig, msg)))
                self.finals[rig] = msg
                if len(self.rigs) > 1:
                    done = {r: self.finals[r] for r in self.rigs if r in self.finals}
                    out.append(Row(COMPARE_FINAL, "doc", t, seq, compare_markdown(done)))
        elif stream in ("events", "operator") and isinstance(msg, Event):  # operator marks: events too
            data = " ".join(f"{k}={_fmt(v)}" for k, v in msg.data.items())
            text = f"[{msg.source}] {msg.kind}: {msg.message}" + (f" ({data})" if data else "")
            out.append(Row(entity(rig, "events"), "text", t, seq, text, LEVELS.get(msg.severity, "INFO")))
        else:
            raise ValueError(f"message {type(msg).__name__} does not belong on key {key!r}")
        return out

    def placeholders(self) -> list[Row]:
        """Placeholder final-metrics documents of every rig (and the comparison) not finished yet."""
        out = [Row(entity(r, "metrics", "final"), "doc", 0.0, 0, pending_markdown(r))
               for r in self.rigs if r not in self.finals]
        if len(self.rigs) > 1 and len(self.finals) < len(self.rigs):
            out.append(Row(COMPARE_FINAL, "doc", 0.0, 0, pending_markdown(None)))
        return out

    def bad_message(self, key: str, reason: str) -> list[Row]:
        """Rows for bytes on ``key`` that did not decode (or not as that stream's type): a warning
        in the rig's event log at its latest (t, seq). The bytes themselves are in the archive."""
        rig, _, _ = keys.parse(key)
        self._rig(rig)
        t, seq = self._last[rig]
        return [Row(entity(rig, "events"), "text", t, seq, f"[recorder] undecodable message on {key}: {reason}",
                    "WARN")]

    def liveliness(self, key: str, alive: bool) -> list[Row]:
        """Rows of a liveliness change of ``twotank/<rig>/alive/<agent>``, at the rig's latest (t, seq)."""
        rig, kind, agent = keys.parse(key)
        if kind != "alive":
            raise ValueError(f"key {key!r} is not a liveliness key")
        self._rig(rig)
        t, seq = self._last[rig]
        state = "up" if alive else "down"
        return [Row(entity(rig, "alive", agent), "state", t, seq, state),
                Row(entity(rig, "events"), "text", t, seq, f"agent {agent} {state}", "INFO" if alive else "WARN")]


# --- the default blueprint, as plain data ---------------------------------------------------------

#: A live recording shows this much history (s) left of the cursor, which follows the newest sample.
LIVE_WINDOW_S = 120.0
#: Fixed y ranges of a live view (physical limits, with headroom above for the legend).
LEVELS_RANGE_CM = (0.0, 34.0)     # the tanks overflow at 30 cm
PUMP_RANGE_V = (-0.5, 15.0)       # the pump takes 0..12 V
#: Headroom above the data (fraction of its span) where the legend sits, off the traces.
LEGEND_HEADROOM = 0.3


class View(NamedTuple):
    """A view: ``kind`` (timeseries, textlog, state, doc), title (with units) and entity-path filters.

    ``y_range``: fixed (lo, hi) of the y axis in the view's unit (None: Rerun's auto range);
    ``legend``: the legend's corner (``"RightTop"``...; None: no legend, e.g. a single series);
    ``share``: the view's share of its container's row/column (relative)."""

    kind: str
    name: str
    contents: tuple[str, ...]
    y_range: tuple[float, float] | None = None
    legend: str | None = "RightTop"
    share: float = 1.0


class Container(NamedTuple):
    """A container: ``kind`` (vertical, horizontal, grid, tabs), name, children (views or containers),
    and its share of its parent (relative)."""

    kind: str
    name: str
    children: tuple
    share: float = 1.0


class Layout(NamedTuple):
    """The whole default blueprint: the ``root`` container and the time settings.

    ``x_range``: the x axis of every plot, on timeline ``t`` in s: ``("absolute", 0, T)`` (a finished
    recording: the whole run) or ``("cursor", -W, w)`` (live: a window that follows the cursor).
    ``play``: ``"following"`` (live: the cursor stays on the newest sample) or ``"paused"``.
    ``selection``: a time selection (t0, t1) s on the time panel, or None."""

    root: Container
    x_range: tuple[str, float, float]
    play: str
    selection: tuple[float, float] | None = None


def _headroom(lo: float, hi: float) -> tuple[float, float]:
    span = hi - lo if hi > lo else max(abs(hi), 1.0)
    return lo, hi + LEGEND_HEADROOM * span


def _range(extents: dict[str, tuple[float, float]] | None, ents, floor: float | None = None,
           fallback: tuple[float, float] | None = None) -> tuple[float, float] | None:
    """The y range over the known extents of ``ents`` (with ``floor`` as its low end if given), plus
    headroom for the legend; ``fallback`` if none is known."""
    if not extents:
        return fallback
    known = [extents[e] for e in ents if e in extents]
    if not known:
        return fallback
    lo = min(k[0] for k in known)
    hi = max(k[1] for k in known)
    if floor is not None:
        lo = min(floor, lo)
    return _headroom(lo, hi)


def rig_layout(rig: str, internals: list[str] | tuple[str, ...] = (),
               extents: dict[str, tuple[float, float]] | None = None) -> Container:
    """The views of one rig: levels with the reference and the final metrics beside them, pump voltage
    and tracking error, disturbances and the controller's internals (one plot per signal: each on its
    own scale, S ~ 10⁶ does not flatten e1 ~ 0.1), events and liveliness.

    ``extents``: entity → (min, max) of a finished recording, for y ranges with room for the legend."""
    lv = (entity(rig, "levels", "h1"), entity(rig, "levels", "h2"), entity(rig, "reference", "r"))
    levels = View("timeseries", f"{rig}: levels h1, h2 and reference r (cm)", lv,
                  _range(extents, lv, 0.0, LEVELS_RANGE_CM if extents is None else None), share=2.0)
    final = View("doc", f"{rig}: final metrics", (entity(rig, "metrics", "final"),), legend=None)
    pu = (entity(rig, "pump", "u"), entity(rig, "levels", "u_applied"))
    pump = View("timeseries", f"{rig}: pump voltage (V; zoomed out: min..max band)", pu,
                _range(extents, pu, 0.0, PUMP_RANGE_V) or PUMP_RANGE_V)
    er = (entity(rig, "tracking", "error_pct"),)
    err = View("timeseries", f"{rig}: tracking error (%, eq. 47)", er, _range(extents, er, 0.0), legend=None)
    dist = View("timeseries", f"{rig}: disturbances (q_in cm³/s, outlet-1 factor)",
                (entity(rig, "disturbance") + "/**",))
    names = ["u", *[n for n in internals if n != "u"]]
    ctrl: tuple = tuple(
        View("timeseries", f"{rig}: controller {n}" + (f" ({unit})" if (unit := _internal_unit(n)) else ""),
             (entity(rig, "controller", n),), legend=None) for n in names)
    ctrl_box = (Container("grid", f"{rig}: controller internals", ctrl, share=1.2) if internals else
                View("timeseries", f"{rig}: controller internals", (entity(rig, "controller") + "/**",), share=1.2))
    events = View("textlog", f"{rig}: events", (entity(rig, "events"),), legend=None, share=2.0)
    alive = View("state", f"{rig}: agents alive", (entity(rig, "alive") + "/**",), legend=None)
    return Container("vertical", rig, (
        Container("horizontal", "", (levels, final), share=1.4),
        Container("horizontal", "", (pump, err)),
        ctrl_box,
        Container("horizontal", "", (dist, events, alive), share=0.8),
    ))


def _internal_unit(name: str) -> str:
    """The unit of a controller internal by its name (the laws' docstrings), '' where it depends."""
    return {"u": "V", "u_raw": "V", "u_ff": "V", "p": "V", "i": "V", "d": "V", "e1": "cm", "e2": "cm/s",
            "eta": "cm/s", "v": "cm/s²", "xi": "cm·s", "f": "cm/s²", "g": "cm/(s²·V)"}.get(name, unit_of("controller", name))


def compare_layout(rigs: list[str] | tuple[str, ...],
                   extents: dict[str, tuple[float, float]] | None = None) -> Container:
    """The rigs overlaid: h1 of every rig with the reference and their final metrics side by side;
    the pump voltage of each rig in a plot of its own, side by side on one scale (overlaid, a
    chattering law's 0..12 V min..max band hid the other rigs' commands under it), then error %;
    every event log."""
    first = rigs[0]
    h1 = tuple(entity(r, "levels", "h1") for r in rigs) + (entity(first, "reference", "r"),)
    pu = tuple(entity(r, "pump", "u") for r in rigs)
    er = tuple(entity(r, "tracking", "error_pct") for r in rigs)
    pu_range = _range(extents, pu, 0.0, PUMP_RANGE_V) or PUMP_RANGE_V  # one scale: the rigs compare
    pumps = tuple(View("timeseries", f"compare: {r} pump u (V)", (p,), pu_range, legend=None) for r, p in zip(rigs, pu))
    return Container("vertical", "compare", (
        Container("horizontal", "", (
            View("timeseries", "compare: h1 of every rig and reference r (cm)", h1,
                 _range(extents, h1, 0.0, LEVELS_RANGE_CM if extents is None else None), share=2.0),
            View("doc", "compare: final metrics", (COMPARE_FINAL,), legend=None),
        ), share=1.4),
        Container("horizontal", "", pumps + (
            View("timeseries", "compare: tracking error (%, eq. 47)", er, _range(extents, er, 0.0), share=1.5),
        )),
        View("textlog", "compare: events", tuple(entity(r, "events") for r in rigs), legend=None, share=0.6),
    ))


def blueprint(rigs: list[str] | tuple[str, ...], *, internals: dict[str, list[str]] | None = None,
              span: tuple[float, float] | None = None,
              extents: dict[str, tuple[float, float]] | None = None) -> Layout:
    """The default layout: one rig's views; several rigs: the comparison tab first, then one tab per rig.

    ``span``: (t first, t last) in s of a finished recording — it opens on the whole run, 0..t last,
    paused, the run selected on the time panel; None: a live recording, the plots a window of
    LIVE_WINDOW_S following the newest sample. ``internals``: rig → its controller's internals
    (one plot each). ``extents``: entity → (min, max) seen (finished recordings: y ranges)."""
    internals = internals or {}
    if not rigs:
        root = Container("vertical", "", ())
    elif len(rigs) == 1:
        root = rig_layout(rigs[0], internals.get(rigs[0], ()), extents)
    else:
        root = Container("tabs", "", (compare_layout(rigs, extents),)
                         + tuple(rig_layout(r, internals.get(r, ()), extents) for r in rigs))
    if span is None:
        return Layout(root, ("cursor", -LIVE_WINDOW_S, 0.05 * LIVE_WINDOW_S), "following")
    t0, t1 = min(0.0, span[0]), max(span[1], span[0] + 1e-3)
    return Layout(root, ("absolute", t0, t1), "following", (t0, t1))
