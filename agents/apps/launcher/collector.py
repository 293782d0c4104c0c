"""The launcher's trace collection: every rig's streams as raw bytes (decoded only at the end), the
agents' liveliness tokens, each plant's progress and the metrics agents' final figures.

The samples wait in Zenoh FIFO channels (no Python work per sample: the launcher takes no CPU from
the agents on the critical path) and :meth:`Collector.drain` moves them into bounded lists every
50 ms. Bounds: MAX_TRACE_BYTES of raw payload for the trace (every rig, every stream),
MAX_EVENT_BYTES for the events; beyond, and for a payload larger than its stream's decoder accepts,
samples are dropped and counted per ``<rig>/<stream>``. In a lock-step run whose observers read
batches (:mod:`agents.bus.feed`), the per-sample streams come from their batch keys, each batch
unpacked into its messages as they went alone on the stream's key.

A rig's progress is the highest seq of a levels message of its plant side: every message that
came is looked at (a bad one among them hides none of the others), and one that cannot be the
plant's (:func:`agents.core.limits.not_a_plant_sample`: a seq past the run's last sample, a t that
is not seq·Ts, a voltage outside the pump's range) is not taken (the trace counts it: its
``not_the_plant``). The router of ``twotank run`` lets no one but the plant side put levels
(:mod:`agents.bus.runacl`).
"""

from __future__ import annotations

import threading
import time
from typing import Any, Iterable, Iterator

import zenoh

from agents.apps.launcher.topology import LAUNCHER, Key
from agents.bus.lifecycle import SeenOnce
from agents.core.limits import not_a_plant_sample
from twotank_msgs import keys
from twotank_msgs.codec import MAX_BYTES_OF, BadMessage, BatchDecoder, Decoder
from twotank_msgs.keys import SAMPLED, Stream

MAX_TRACE_BYTES = 512 << 20  #: raw payload bytes of the trace the launcher keeps (every rig, every stream)
MAX_EVENT_BYTES = 32 << 20  #: and of the events
CHANNEL_DEPTH = 1_000_000  #: samples a stream's FIFO channel holds between two drains
FINAL_METRICS_WAIT_S = 3.0  #: after the last sample, how long to wait for the metrics agents' final figures

#: The streams of each rig the launcher collects (the disturbance: the trace's q_in_cm3_s, outlet1_scale).
STREAMS = (Stream.LEVELS, Stream.REFERENCE, Stream.PUMP, Stream.DISTURBANCE, Stream.CONTROLLER, Stream.METRICS,
           Stream.EVENTS, Stream.OPERATOR)


def decode_all(raw: list[bytes], stream: str) -> list:
    """The messages of ``raw`` payloads of ``stream`` that decode (the others are skipped)."""
    dec, out = Decoder(stream), []
    for b in raw:
        try:
            out.append(dec.decode(b))
        except BadMessage:
            pass
    return out


class Collector:
    """Raw samples of every rig's streams (``raw[(rig, stream)]``, ``events``), kept as bytes;
    liveliness (``alive``: agents up now, ``gone``: tokens lost, in order); ``progress``: the
    highest levels seq per rig (-1: none yet); ``final_metrics``: each rig's final Metrics payload;
    ``event_rigs``: the rig of each of ``events``."""

    def __init__(self, rigs: list[str], clocks: dict[str, tuple[int, float]] | None = None):
        #: rig -> (N, Ts s): the plant's samples are seq 0..N at t = seq·Ts (progress takes no other)
        self.clocks = dict(clocks or {})
        self.raw: dict[tuple[str, str], list[bytes]] = {}
        self.events: list[bytes] = []
        self.event_rigs: list[str] = []  #: the rig (key) of each of ``events``
        self.alive: set[Key] = set()
        self.gone: list[Key] = []
        self.progress: dict[str, int] = {r: -1 for r in rigs}
        self.final_metrics: dict[str, bytes] = {}
        self.channels: list[tuple[str, str, Any]] = []
        self._batches: dict[str, BatchDecoder] = {}  #: stream -> its batch decoder, for the channels on batch keys
        self.lock = threading.Lock()
        self.bytes = {"trace": 0, "events": 0}  #: raw payload bytes kept
        self.limit = {"trace": MAX_TRACE_BYTES, "events": MAX_EVENT_BYTES}
        self.dropped: dict[str, int] = {}  #: "<rig>/<stream>" -> samples not kept (bound reached, oversized)
        self.finished: set[Key] = set()  #: recorders whose ``recorder.finished`` event is in, (rig, name)
        #: token changes in order, ``(key, up, when)``: losses and returns (see on_alive)
        self.changes: list[tuple[Key, bool, float]] = []
        self._lost: set[Key] = set()
        self.linked = lambda: True  #: whether the session reaches its router (set by listen)
        self.events_seen = SeenOnce()  #: an event sent again after a router outage is kept once
        self.law_errors: list[tuple[str, Any]] = []  #: (rig, Event) of each ``controller.law_error``, in order
        self._levels, self._metrics, self._events = Decoder("levels"), Decoder("metrics"), Decoder("events")

    def listen(self, session: zenoh.Session, rigs: list[str], batched: bool = False,
               via_router: bool = True) -> list[Any]:
        """Subscribe to every rig's :data:`STREAMS` (``batched``: the per-sample ones on their batch
        keys) and to every liveliness token, then declare the launcher's token on each rig (the
        plants wait for it: nothing is missed); the declarations. ``via_router``: the session is a
        client of a router (:attr:`linked` follows that link; peer links: always linked)."""
        decls: list[Any] = []
        if via_router:
            self.linked = lambda: bool(session.info.routers_zid())
        if batched:
            self._batches = {s.value: BatchDecoder(s) for s in STREAMS if s in SAMPLED}
        for rig in rigs:
            for s in STREAMS:
                key = (keys.batch if s.value in self._batches else keys.stream)(rig, s)
                sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(CHANNEL_DEPTH))
                decls.append(sub)
                self.channels.append((rig, s.value, sub))
        decls.append(session.liveliness().declare_subscriber(keys.alive_all("*"), self.on_alive, history=True))
        for rig in rigs:
            decls.append(session.liveliness().declare_token(keys.alive(rig, LAUNCHER)))
        return decls

    def drain(self) -> None:
        """Move what the channels hold into the raw lists (within the byte bounds); update the
        progress and the final metrics."""
        for rig, stream, sub in self.channels:
            self.ingest(rig, stream, self._payloads(rig, stream, sub))

    def ingest(self, rig: str, stream: str, payloads: Iterable[bytes]) -> None:
        """Keep ``payloads`` of ``rig``'s ``stream`` (what fits the bounds; an event already kept, sent
        again after a router outage, is kept once); update the progress and the final metrics. What
        :meth:`drain` does with the channels, and a recovery with an archive's records."""
        got = self._keep(rig, stream, payloads)
        if not got:
            return
        (self.events if stream == "events" else self.raw.setdefault((rig, stream), [])).extend(got)
        if stream == "events":
            self.event_rigs.extend([rig] * len(got))
        self._note(rig, stream, got)

    def _payloads(self, rig: str, stream: str, sub) -> Iterator[bytes]:
        """The payloads waiting in ``sub``'s channel (a batch unpacked; a bad batch counted as dropped)."""
        bdec = self._batches.get(stream)
        while (smp := sub.try_recv()) is not None:
            if bdec is None:
                yield smp.payload.to_bytes()
                continue
            try:
                yield from [bytes(item) for item in bdec.decode(smp.payload.to_bytes())]
            except BadMessage:
                self.dropped[f"{rig}/{stream}"] = self.dropped.get(f"{rig}/{stream}", 0) + 1

    def _keep(self, rig: str, stream: str, payloads: Iterable[bytes]) -> list[bytes]:
        """The ``payloads`` that fit the bounds (the others counted as dropped)."""
        pool = "events" if stream == "events" else "trace"
        cap, limit = MAX_BYTES_OF[stream], self.limit[pool]
        got, lost = [], 0
        for b in payloads:
            if len(b) > cap or self.bytes[pool] + len(b) > limit:
                lost += 1
                continue
            if pool == "events" and not self.events_seen.first(b):  # sent again after a router outage
                continue
            self.bytes[pool] += len(b)
            got.append(b)
        if lost:
            self.dropped[f"{rig}/{stream}"] = self.dropped.get(f"{rig}/{stream}", 0) + lost
        return got

    def _note(self, rig: str, stream: str, got: list[bytes]) -> None:
        if stream == "levels":
            self._progress(rig, got)
        elif stream == "metrics":
            for b in got:
                try:
                    if self._metrics.decode(b).final:
                        self.final_metrics[rig] = b
                except BadMessage:
                    continue
        elif stream == "events":
            for b in got:
                if b"recorder.finished" in b or b"controller.law_error" in b:
                    try:
                        ev = self._events.decode(b)
                    except BadMessage:
                        continue
                    if ev.kind == "recorder.finished":
                        self.finished.add((rig, ev.source))
                    elif ev.kind == "controller.law_error":
                        self.law_errors.append((rig, ev))

    def _progress(self, rig: str, got: list[bytes]) -> None:
        """The rig's progress: the highest seq among ``got`` that decodes and is one of its plant's."""
        best = self.progress[rig]
        n, ts = self.clocks.get(rig, (None, None))
        for b in got:
            try:
                lv = self._levels.decode(b)
            except BadMessage:
                continue
            if n is None or not_a_plant_sample(lv.seq, lv.t, lv.u_applied, n, ts) is None:
                best = max(best, lv.seq)
        self.progress[rig] = best

    def on_alive(self, sample) -> None:
        """The liveliness subscriber's callback: a token up or gone (``twotank/<rig>/alive/<name>``),
        each change noted with its time (a router that goes takes every token with it: whether the
        link held is asked a moment later, once Zenoh has dropped it, :attr:`linked`)."""
        try:
            rig, _, name = keys.parse(str(sample.key_expr))
        except ValueError:
            return
        up = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            if up:
                if (rig, name) in self._lost:
                    self._lost.discard((rig, name))
                    self.changes.append(((rig, name), True, time.monotonic()))
                self.alive.add((rig, name))
            else:
                self.alive.discard((rig, name))
                self._lost.add((rig, name))
                self.gone.append((rig, name))
                self.changes.append(((rig, name), False, time.monotonic()))

    def gone_since(self, n: int) -> tuple[list[Key], int]:
        """The tokens lost after the first ``n``, and how many are lost in all."""
        with self.lock:
            return self.gone[n:], len(self.gone)

    def changes_since(self, n: int) -> tuple[list[tuple[Key, bool, float]], int]:
        """The token changes after the first ``n`` — ``(key, up, when)``: a loss, or the return of a
        token lost before, at time.monotonic() ``when`` — and how many there are in all."""
        with self.lock:
            return self.changes[n:], len(self.changes)

    def raw_of(self, rig: str, stream: str) -> list[bytes]:
        return self.raw.get((rig, stream), [])
