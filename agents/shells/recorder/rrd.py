"""The Rerun writer: rows of :mod:`.mapping` → a ``.rrd`` file and/or a live gRPC server.

Rows are buffered per entity and sent with ``send_columns`` (one Arrow chunk per entity per flush)
every ``batch_rows`` rows or ``batch_ms`` ms, whichever comes first: per-row ``rr.log`` costs ~20 µs
of Python per call, a column costs that once per batch. Timelines: ``t`` (duration, experiment time),
``seq`` (sequence, plant sample index), ``wall_time`` (timestamp, receive time). Series styling is
logged once per entity as static ``SeriesLines``; the blueprint of :func:`.mapping.blueprint` is the
recording's default and is re-sent when a rig or a controller internal appears that it did not
know, at the next flush (a burst of them is one send).

Not thread-safe: one writer thread (the recorder's worker) owns it.
"""

from __future__ import annotations

import math
import os
import time
import uuid
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from twotank_msgs import BadMessage, Decoder

from agents.shells.recorder import mapping
from agents.shells.recorder.mapping import Layout, Row, Style, View
from agents.shells.recorder.webviewer import check_bindable

APPLICATION_ID = "twotank-lab"


def _time_range(kind: str, lo: float, hi: float):
    if kind == "absolute":
        return rr.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=lo),
                            end=rrb.TimeRangeBoundary.absolute(seconds=hi))
    return rr.TimeRange(start=rrb.TimeRangeBoundary.cursor_relative(seconds=lo),
                        end=rrb.TimeRangeBoundary.cursor_relative(seconds=hi))


def to_blueprint(layout: Layout) -> rrb.Blueprint:
    """The ``rerun.blueprint`` of a :class:`.mapping.Layout`: the time panel on ``t``, every plot's
    x axis on the layout's range and linked (zoom one, all follow), y ranges and legend corners of
    the views, the side panels collapsed so the plots get the window."""
    x_axis = rrb.TimeAxis(view_range=_time_range(*layout.x_range))

    def conv(node):
        if isinstance(node, View):
            contents = list(node.contents)
            if node.kind == "timeseries":
                legend = (rrb.PlotLegend(visible=False) if node.legend is None
                          else rrb.PlotLegend(corner=node.legend, visible=True))
                axis_y = rrb.ScalarAxis(range=node.y_range) if node.y_range is not None else None
                return rrb.TimeSeriesView(name=node.name, origin="/", contents=contents, axis_x=x_axis,
                                          axis_y=axis_y, plot_legend=legend)
            if node.kind == "textlog":
                return rrb.TextLogView(name=node.name, origin="/", contents=contents)
            if node.kind == "state":
                return rrb.StateTimelineView(name=node.name, origin="/", contents=contents)
            if node.kind == "doc":
                return rrb.TextDocumentView(name=node.name, origin="/", contents=contents)
            raise ValueError(f"view kind {node.kind!r} is not one of timeseries, textlog, state, doc")
        kids = [conv(c) for c in node.children]
        shares = [c.share for c in node.children]
        name = node.name or None
        if node.kind == "vertical":
            return rrb.Vertical(*kids, name=name, row_shares=shares or None)
        if node.kind == "horizontal":
            return rrb.Horizontal(*kids, name=name, column_shares=shares or None)
        if node.kind == "grid":
            return rrb.Grid(*kids, name=name, grid_columns=max(1, math.ceil(len(kids) / 2)))  # two rows
        if node.kind == "tabs":
            return rrb.Tabs(*kids, name=name, active_tab=0 if kids else None)
        raise ValueError(f"container kind {node.kind!r} is not one of vertical, horizontal, grid, tabs")

    sel = layout.selection
    panel = rrb.TimePanel(timeline="t", state="collapsed", play_state=layout.play, playback_speed=1.0,
                          time_selection=(rr.encodings.AbsoluteTimeRange(round(sel[0] * 1e9), round(sel[1] * 1e9))
                                          if sel is not None else None))
    return rrb.Blueprint(conv(layout.root), panel, rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"))


#: The largest recording compacted when it is closed, bytes: compaction holds the whole recording in
#: memory (a larger one stays as written: valid, only slower to open in a web viewer).
COMPACT_MAX_BYTES = 1 << 30


def compact(path: str | Path, blueprint: rrb.Blueprint, *, application_id: str, recording_id: str) -> dict:
    """Rewrite the finished recording ``path`` with its chunks merged (Rerun's object-store
    optimisation: chunks up to 2 MiB) and ``blueprint`` as its one blueprint, in place: written
    beside it, then renamed over it (never left half-written). Written live, a recording holds one
    small chunk per entity per flush (~10,000 for a 3-rig 1000 s lock-step run, far more in
    realtime) and every layout the run went through; ``rerun rrd optimize`` would merge the chunks
    but keep every blueprint, in an order that loses which is the final one. Returns
    {"chunks" (after), "bytes_before", "bytes_after", "s"}. Raises what Rerun raises on a file it
    cannot read (the file untouched)."""
    from rerun.chunk import OptimizationProfile, RrdReader  # lazy: only a closing writer compacts (~7 ms)

    path = Path(path)
    tmp = path.with_name(path.name + ".compacting")
    t0, before = time.monotonic(), path.stat().st_size
    try:
        store = RrdReader(path).stream().collect(optimize=OptimizationProfile.OBJECT_STORE)
        rec = rr.RecordingStream(application_id, recording_id=recording_id, send_properties=False)  # its own are in the store
        rec.set_sinks(rr.FileSink(str(tmp)), default_blueprint=blueprint)
        rec.send_chunks(store)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return {"chunks": sum(1 for _ in store.stream().to_chunks()), "bytes_before": before,
            "bytes_after": path.stat().st_size, "s": time.monotonic() - t0}


class _Buf:
    __slots__ = ("kind", "t_ns", "seq", "wall_ns", "values", "levels")

    def __init__(self, kind: str):
        self.kind = kind
        self.t_ns: list[int] = []
        self.seq: list[int] = []
        self.wall_ns: list[int] = []
        self.values: list = []
        self.levels: list[str] = []


class RrdWriter:
    """Writes rows to Rerun sinks: a file ``path`` (None: none) and/or a gRPC server bound to
    ``grpc_bind`` = (ip, port) (None: none) that viewers connect to with
    ``rerun --connect rerun+http://HOST:PORT/proxy``.

    ``rigs``: the rigs known up front (the blueprint's layout). ``batch_rows``, ``batch_ms``: flush
    thresholds (rows buffered over all entities, ms since the last flush). ``grpc_memory_limit``: how
    much the gRPC server keeps for late viewers (Rerun's syntax: "1GiB", "25%"). ``compact``: on
    :meth:`close`, merge the file's chunks and keep only the final layout (:func:`compact`; what it
    did: ``self.compaction``).
    """

    def __init__(self, path: str | Path | None, *, rigs: list[str] | tuple[str, ...] = (),
                 grpc_bind: tuple[str, int] | None = None, application_id: str = APPLICATION_ID,
                 recording_id: str | None = None, batch_rows: int = 2048, batch_ms: float = 200.0,
                 grpc_memory_limit: str = "1GiB", mapper: mapping.Mapper | None = None, compact: bool = True):
        if path is None and grpc_bind is None:
            raise ValueError("RrdWriter needs a file path or a gRPC bind address (got neither)")
        if batch_rows < 1:
            raise ValueError(f"batch_rows must be >= 1, got {batch_rows!r}")
        if batch_ms <= 0:
            raise ValueError(f"batch_ms must be > 0 ms, got {batch_ms!r}")
        self.path = Path(path) if path is not None else None
        self.compact = compact
        #: what closing did to the file: :func:`compact`'s figures, or {"error": why} (None: not compacted)
        self.compaction: dict | None = None
        self.mapper = mapper if mapper is not None else mapping.Mapper(rigs)
        self.batch_rows, self.batch_s = int(batch_rows), batch_ms / 1e3
        self.application_id = application_id
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id or uuid.uuid4().hex)
        sinks: list = []
        if self.path is not None:
            sinks.append(rr.FileSink(str(self.path)))
        self.grpc_uri: str | None = None
        if grpc_bind is not None:
            ip, port = grpc_bind
            check_bindable(ip, int(port), "the live Rerun stream")  # Rerun only logs a failed bind: make it an error here
            server = rr.GrpcServerSink(ip, int(port), server_memory_limit=grpc_memory_limit)
            self.grpc_uri = server.uri
            sinks.append(server)
        self.mapper.take_new_rigs()
        self.mapper.take_layout_change()
        #: entity → (min, max) of the scalars written; the experiment-time span (s) of every row
        self.extents: dict[str, tuple[float, float]] = {}
        self.span: tuple[float, float] | None = None
        self.rec.set_sinks(*sinks, default_blueprint=to_blueprint(self.layout(final=False)))
        self._docs_logged: set[str] = set()
        self._log_docs(self.mapper.placeholders())
        self._bufs: dict[str, _Buf] = {}
        self._pending = 0
        self._last_flush = time.monotonic()
        self._layout_dirty = False  # the layout changed (a new rig, a new internal): re-sent at the next flush
        self.n_rows = 0
        self.n_chunks = 0  #: data chunks sent (one per entity per flush), before any compaction
        self._closed = False
        self._decoder = Decoder(None)
        self.n_bad = 0

    # --- input -------------------------------------------------------------------------------------

    def log_message(self, key: str, msg, wall_ns: int) -> None:
        """Map and buffer one decoded bus message received at ``wall_ns`` (ns since the epoch)."""
        self.add(self.mapper.map(key, msg), wall_ns)

    def ingest(self, key: str, data: bytes, wall_ns: int):
        """Decode (any message type), map and buffer raw bus bytes; returns the message, or None for
        bytes that do not decode, or not as the key's stream: those are counted (``n_bad``) and logged
        as a warning in the rig's events (the archive keeps the bytes)."""
        msg = None
        try:
            msg = self._decoder.decode(data)
            rows = self.mapper.map(key, msg)
        except (BadMessage, ValueError) as e:
            self.n_bad += 1
            msg = None
            try:
                rows = self.mapper.bad_message(key, str(e))
            except ValueError:  # not even a twotank key: nothing to show it on
                return None
        self.add(rows, wall_ns)
        return msg

    def log_liveliness(self, key: str, alive: bool, wall_ns: int) -> None:
        """Buffer a liveliness change of ``twotank/<rig>/alive/<agent>``."""
        self.add(self.mapper.liveliness(key, alive), wall_ns)

    def add(self, rows: list[Row], wall_ns: int) -> None:
        """Buffer rows (all received at ``wall_ns``); flush if a threshold is reached."""
        styles = self.mapper.take_new_styles()
        if styles:
            self._log_styles(styles)
        if self.mapper.take_layout_change():  # re-sent at the next flush: a burst of changes is one send
            self.mapper.take_new_rigs()
            self._layout_dirty = True
        bufs = self._bufs
        for row in rows:
            if row.kind == "doc":  # a document: static, shown whatever the cursor
                self._log_docs([row])
                continue
            b = bufs.get(row.entity)
            if b is None:
                b = bufs[row.entity] = _Buf(row.kind)
            b.t_ns.append(round(row.t_s * 1e9))
            b.seq.append(row.seq)
            b.wall_ns.append(wall_ns)
            b.values.append(row.value)
            if row.kind == "text":
                b.levels.append(row.level)
        self._pending += len(rows)
        self.n_rows += len(rows)
        if self._pending >= self.batch_rows or time.monotonic() - self._last_flush >= self.batch_s:
            self.flush()

    def tick(self) -> None:
        """Flush if the time threshold has passed (call when idle, so a quiet bus still shows up live)."""
        if (self._pending or self._layout_dirty) and time.monotonic() - self._last_flush >= self.batch_s:
            self.flush()

    def send_properties(self, name: str, values: dict[str, str]) -> None:
        """A recording property ``name`` (the viewer's recording panel; static data under
        ``/__properties/<name>``): str → str, empty values left out (Rerun drops them anyway)."""
        self.rec.send_property(name, rr.AnyValues(**{k: v for k, v in values.items() if v}))

    def send_run_info(self, name: str, started_ns: int | None = None) -> None:
        """The recording's name and start time (ns since the Unix epoch) as the viewer shows them."""
        self.rec.send_recording_name(name)
        if started_ns is not None:
            self.rec.send_recording_start_time_nanos(int(started_ns))

    # --- output ------------------------------------------------------------------------------------

    def _log_styles(self, styles: list[Style]) -> None:
        for s in styles:
            mode = rr.components.InterpolationMode.StepAfter if s.step else rr.components.InterpolationMode.Linear
            self.rec.log(s.entity, rr.SeriesLines(names=s.name, colors=[s.color], widths=s.width,
                                                  interpolation_mode=mode,
                                                  aggregation_policy="MinMax" if s.minmax else None), static=True)

    def _log_docs(self, rows: list[Row]) -> None:
        for row in rows:
            self._docs_logged.add(row.entity)
            self.rec.log(row.entity, rr.TextDocument(str(row.value), media_type="text/markdown"), static=True)

    def layout(self, final: bool) -> mapping.Layout:
        """The blueprint's layout now: live (a following window), or ``final`` (the whole run, with
        the y ranges of the data written)."""
        m = self.mapper
        if final and self.span is not None:
            return mapping.blueprint(m.rigs, internals=m.internals, span=self.span, extents=self.extents)
        return mapping.blueprint(m.rigs, internals=m.internals)

    def _update_blueprint(self) -> None:
        self.rec.send_blueprint(to_blueprint(self.layout(final=False)), make_active=True, make_default=True)
        self._log_docs([r for r in self.mapper.placeholders() if r.entity not in self._docs_logged])

    def flush(self) -> None:
        """Send every buffered row, one ``send_columns`` chunk per entity (and the blueprint first,
        if the layout changed since the last flush)."""
        if self._layout_dirty:
            self._layout_dirty = False
            self._update_blueprint()
        for ent, b in self._bufs.items():
            if not b.values:
                continue
            t_ns = np.asarray(b.t_ns, dtype=np.int64)
            idx = [
                rr.TimeColumn("t", duration=t_ns.astype("timedelta64[ns]")),
                rr.TimeColumn("seq", sequence=np.asarray(b.seq, dtype=np.int64)),
                rr.TimeColumn("wall_time", timestamp=np.asarray(b.wall_ns, dtype=np.int64).astype("datetime64[ns]")),
            ]
            t_lo, t_hi = float(t_ns.min()) / 1e9, float(t_ns.max()) / 1e9
            self.span = (t_lo, t_hi) if self.span is None else (min(self.span[0], t_lo), max(self.span[1], t_hi))
            if b.kind == "scalar":
                vals = np.asarray(b.values, dtype=np.float64)
                fin = vals[np.isfinite(vals)]
                if fin.size:
                    lo, hi = float(fin.min()), float(fin.max())
                    old = self.extents.get(ent)
                    self.extents[ent] = (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))
                cols = rr.Scalars.columns(scalars=vals)
            elif b.kind == "text":
                cols = rr.TextLog.columns(text=b.values, level=b.levels)
            elif b.kind == "state":
                cols = rr.StateChange.columns(state=b.values)
            elif b.kind == "doc":
                cols = rr.TextDocument.columns(text=b.values, media_type=["text/markdown"] * len(b.values))
            else:
                raise ValueError(f"row kind {b.kind!r} of {ent} is not scalar, text, state or doc")
            self.rec.send_columns(ent, indexes=idx, columns=cols)
            self.n_chunks += 1
            b.t_ns, b.seq, b.wall_ns, b.values, b.levels = [], [], [], [], []
        self._pending = 0
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Flush, then finalise the sinks (the file gets its footer; the gRPC server stops), then
        compact the file (``compact``; a failure leaves the file as written, valid, and says why
        in ``self.compaction``)."""
        if self._closed:
            return
        self._closed = True
        self.flush()
        if self.span is not None:  # the finished recording opens on the whole run
            self.rec.send_blueprint(to_blueprint(self.layout(final=True)), make_active=True, make_default=True)
        self.rec.flush()
        self.rec.disconnect()
        if self.compact and self.path is not None and self.span is not None and self.path.is_file():
            self.compaction = self._compact()

    def _compact(self) -> dict:
        """:func:`compact` of the closed file with the final layout; {"error": why} if it failed or
        the file is larger than COMPACT_MAX_BYTES (the file then stays as written)."""
        size = self.path.stat().st_size
        if size > COMPACT_MAX_BYTES:
            return {"error": f"{size / 1e6:.0f} MB is more than the {COMPACT_MAX_BYTES / 1e6:.0f} MB compacted in memory"}
        try:
            done = compact(self.path, to_blueprint(self.layout(final=True)), application_id=self.application_id,
                           recording_id=self.rec.get_recording_id())
            return {"chunks_written": self.n_chunks, **done}
        except Exception as e:  # whatever Rerun raises: the recording as written is valid, the run goes on
            return {"error": f"{type(e).__name__}: {e}"}


def read_series(path: str | Path, entity: str) -> dict[str, np.ndarray]:
    """Read one scalar entity back from a ``.rrd`` (``rerun.chunk.RrdReader``), sorted by ``seq``:
    arrays ``seq``, ``t_ns`` (duration, ns), ``wall_ns`` and ``value``, plus ``timelines`` (the set of
    timeline names its chunks carry). For tests, benchmarks and quick checks."""
    from rerun.chunk import RrdReader  # lazy: only tests and benches read back; ~7 ms of the recorder's start-up

    seq, t, wall, val = [], [], [], []
    timelines: set[str] = set()
    for c in RrdReader(path).stream().filter(content=entity, is_static=False).to_chunks():
        if c.entity_path != entity:
            continue
        rb = c.to_record_batch()
        names = rb.schema.names
        if "Scalars:scalars" not in names:
            continue
        timelines.update(n for n in c.timeline_names)
        seq.append(rb.column("seq").to_numpy())
        t.append(rb.column("t").cast("int64").to_numpy())
        wall.append(rb.column("wall_time").cast("int64").to_numpy())
        val.append(rb.column("Scalars:scalars").flatten().to_numpy())
    if not seq:
        return {"seq": np.zeros(0, np.int64), "t_ns": np.zeros(0, np.int64), "wall_ns": np.zeros(0, np.int64),
                "value": np.zeros(0), "timelines": timelines}
    s = np.concatenate(seq)
    order = np.argsort(s, kind="stable")
    return {"seq": s[order], "t_ns": np.concatenate(t)[order], "wall_ns": np.concatenate(wall)[order],
            "value": np.concatenate(val)[order], "timelines": timelines}
