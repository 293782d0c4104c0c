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
    /<rig>/metrics/final                          the final metrics as a Markdown document
    /<rig>/events                                 text log: events, agents up/down, law changes
    /<rig>/alive/<agent>                          state lane: "up" / "down" (liveliness)

Row kinds: ``scalar`` (float, Rerun Scalars), ``text`` (TextLog, ``level`` INFO/WARN/ERROR),
``state`` (StateChange), ``doc`` (TextDocument, Markdown).

Timelines (the writer builds them from each row's ``t_s`` and ``seq`` and the receive time):
``t`` — experiment time as a **duration** (s, stored as integer ns): Ts is 0.1 s or 0.01 s, which a
sequence of whole seconds cannot hold, and a duration timeline is shown and scrubbed in s/min by the
viewer; ``seq`` — the plant sample index (sequence), exact for joins and gap counting; ``wall_time``
— the receive time (timestamp), to line up with the lab's clock and other logs.

Series styling (name with rig and unit, colour, step or linear) is computed here, once per entity
(:meth:`Mapper.take_new_styles`); the writer logs it as static. The default blueprint is described
as plain data (:func:`blueprint`); :mod:`.rrd` turns it into ``rerun.blueprint`` objects.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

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
    color: tuple[int, int, int]
    unit: str
    step: bool = False  # drawn as steps (held values: pump command, disturbances, flags)


#: Base colour of rig i (overlaid rigs are told apart by colour); the Tableau 10 palette.
RIG_COLORS: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
REFERENCE_COLOR = (60, 60, 60)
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
#: At most this many unmatched levels/reference samples are kept per rig for the error-% join.
JOIN_WINDOW = 1024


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


def _fmt(x) -> str:
    if x is None:
        return "—"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def metrics_markdown(rig: str, m: Metrics) -> str:
    """The final metrics of a rig as Markdown: run figures, then one table row per plateau and disturbance."""
    lines = [f"# Final metrics — {rig} (t = {m.t:.1f} s, seq {m.seq})", "", "| figure | value |", "| --- | --- |"]
    for f in METRIC_FIELDS:
        lines.append(f"| {f} | {_fmt(getattr(m, f))} |")
    if m.plateaus:
        lines += ["", "| r (cm) | t_start (s) | t_end (s) | rise (s) | overshoot (%) | steady err (%) "
                  "| ramp-end err (%) | u steady (V) | settling (s) |", "|" + " --- |" * 9]
        for p in m.plateaus:
            lines.append("| " + " | ".join(_fmt(v) for v in (
                p.r_cm, p.t_start_s, p.t_end_s, p.rise_time_s, p.overshoot_pct, p.steady_error_pct,
                p.ramp_end_error_pct, p.u_steady_v, p.settling_time_s)) + " |")
    if m.disturbances:
        lines += ["", "| disturbance | t_start (s) | t_end (s) | peak dev (cm) | rejection (s) |",
                  "|" + " --- |" * 5]
        for d in m.disturbances:
            lines.append("| " + " | ".join(_fmt(v) for v in (
                d.kind, d.t_start_s, d.t_end_s, d.peak_dev_cm, d.rejection_time_s)) + " |")
    return "\n".join(lines) + "\n"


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
        return self.rigs.index(rig)

    def latest(self, rig: str) -> tuple[float, int]:
        """The latest (t s, seq) seen on ``rig`` ((0, 0) before any)."""
        return self._last.get(rig, (0.0, 0))

    def take_new_rigs(self) -> list[str]:
        """Rigs seen for the first time since the last call (the writer re-sends the blueprint)."""
        out, self._new_rigs = self._new_rigs, []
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
        if stream == "reference":
            color = REFERENCE_COLOR if field == "r" else _lighter(REFERENCE_COLOR, 0.5)
        elif (stream, field) in (("levels", "h1"), ("pump", "u"), ("tracking", "error_pct"), ("disturbance", "q_in")):
            color = base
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
        self._new_styles.append(Style(ent, name, color, unit, (stream, field) in STEP_FIELDS))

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
            for name, v in msg.internals.items():
                self._scalar(out, rig, stream, name, t, seq, v)
        elif stream == "metrics" and isinstance(msg, Metrics):
            for f in METRIC_FIELDS:
                v = getattr(msg, f)
                if v is not None:
                    self._scalar(out, rig, stream, f, t, seq, v)
            if msg.final:
                out.append(Row(entity(rig, "metrics", "final"), "doc", t, seq, metrics_markdown(rig, msg)))
        elif stream in ("events", "operator") and isinstance(msg, Event):  # operator marks: events too
            data = " ".join(f"{k}={_fmt(v)}" for k, v in msg.data.items())
            text = f"[{msg.source}] {msg.kind}: {msg.message}" + (f" ({data})" if data else "")
            out.append(Row(entity(rig, "events"), "text", t, seq, text, LEVELS.get(msg.severity, "INFO")))
        else:
            raise ValueError(f"message {type(msg).__name__} does not belong on key {key!r}")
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

class View(NamedTuple):
    """A view: ``kind`` (timeseries, textlog, state, doc), title (with units) and entity-path filters."""

    kind: str
    name: str
    contents: tuple[str, ...]


class Container(NamedTuple):
    """A container: ``kind`` (vertical, horizontal, grid, tabs), name, children (views or containers)."""

    kind: str
    name: str
    children: tuple


def rig_layout(rig: str) -> Container:
    """The views of one rig: levels with the reference, pump voltage, tracking error %, disturbances,
    controller internals, events, liveliness and the final metrics."""
    levels = View("timeseries", f"{rig}: levels h1, h2 and reference r (cm)",
                  (entity(rig, "levels", "h1"), entity(rig, "levels", "h2"), entity(rig, "reference", "r")))
    pump = View("timeseries", f"{rig}: pump voltage (V)",
                (entity(rig, "pump", "u"), entity(rig, "levels", "u_applied")))
    err = View("timeseries", f"{rig}: tracking error (%, eq. 47)", (entity(rig, "tracking") + "/**",))
    dist = View("timeseries", f"{rig}: disturbances (q_in cm³/s, outlet-1 factor)",
                (entity(rig, "disturbance") + "/**",))
    ctrl = View("timeseries", f"{rig}: controller internals", (entity(rig, "controller") + "/**",))
    events = View("textlog", f"{rig}: events", (entity(rig, "events"),))
    alive = View("state", f"{rig}: agents alive", (entity(rig, "alive") + "/**",))
    final = View("doc", f"{rig}: final metrics", (entity(rig, "metrics", "final"),))
    return Container("vertical", rig, (
        Container("horizontal", "", (levels, pump)),
        Container("horizontal", "", (err, dist, ctrl)),
        Container("horizontal", "", (events, alive, final)),
    ))


def compare_layout(rigs: list[str] | tuple[str, ...]) -> Container:
    """The rigs overlaid: h1 of every rig with the reference, pump voltages, error %, every event log."""
    first = rigs[0]
    return Container("grid", "compare", (
        View("timeseries", "compare: h1 of every rig and reference r (cm)",
             tuple(entity(r, "levels", "h1") for r in rigs) + (entity(first, "reference", "r"),)),
        View("timeseries", "compare: pump voltage u (V)", tuple(entity(r, "pump", "u") for r in rigs)),
        View("timeseries", "compare: tracking error (%, eq. 47)",
             tuple(entity(r, "tracking", "error_pct") for r in rigs)),
        View("textlog", "compare: events", tuple(entity(r, "events") for r in rigs)),
    ))


def blueprint(rigs: list[str] | tuple[str, ...]) -> Container:
    """The default layout: one rig's views; several rigs: a comparison tab, then one tab per rig."""
    if not rigs:
        return Container("vertical", "", ())
    if len(rigs) == 1:
        return rig_layout(rigs[0])
    return Container("tabs", "", (compare_layout(rigs),) + tuple(rig_layout(r) for r in rigs))
