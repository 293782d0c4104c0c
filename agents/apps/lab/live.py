"""The live view of a running experiment: the service's own, read-only Zenoh session to the router
of that experiment's ``twotank run`` (the monitor role's credentials when the deploy file has
credentials; they never leave the service host), turned into server-sent events for the page.

The session is opened when the first page watches an experiment and closed when it ends. Zenoh's
callbacks only hand the bytes to a queue (never decode or block there); the event loop decodes
them when it sends the next event (:meth:`Feed.drain`), 4 times a second.
"""

from __future__ import annotations

import collections
import queue
import threading

import zenoh

from agents.bus.session import zenoh_config
from twotank_msgs import keys
from twotank_msgs.codec import BadMessage, Decoder
from twotank_msgs.keys import Stream

#: The streams the page shows: the levels (h1, h2 and the voltage applied), r, the commands,
#: the controller's internals, the events.
STREAMS = (Stream.LEVELS, Stream.REFERENCE, Stream.PUMP, Stream.CONTROLLER, Stream.EVENTS)
QUEUE_MAX = 200000  #: messages waiting to be decoded at most (beyond: dropped and counted)
CONNECT_TIMEOUT_MS = 3000


class Feed:
    """What the page of one running experiment is sent: the samples so far (t, h1, h2, r, u
    applied; cm, s, V), the last internals of the law, the last events."""

    def __init__(self, session: zenoh.Session, rig: str):
        self.session, self.rig = session, rig
        self.q: queue.Queue = queue.Queue(maxsize=QUEUE_MAX)
        self.dropped = 0
        self.decoders = {s.value: Decoder(s) for s in STREAMS}
        self.t: list[float] = []
        self.h1: list[float] = []
        self.h2: list[float] = []
        self.r: list[float | None] = []
        self.u: list[float] = []
        self.refs: dict[int, float] = {}
        self.internals: dict[str, float] = {}
        self.law = ""
        self.events: collections.deque = collections.deque(maxlen=30)
        self.n_events = 0
        self.subs = [session.declare_subscriber(keys.stream(rig, s), self._hand_off(s.value)) for s in STREAMS]

    def _hand_off(self, stream: str):
        q = self.q

        def cb(sample: zenoh.Sample) -> None:  # never blocks: the bytes to the queue
            try:
                q.put_nowait((stream, sample.payload.to_bytes()))
            except queue.Full:
                self.dropped += 1
        return cb

    def drain(self) -> None:
        """Decode what came since the last call (in the event loop's thread only)."""
        while True:
            try:
                stream, b = self.q.get_nowait()
            except queue.Empty:
                return
            try:
                m = self.decoders[stream].decode(b)
            except BadMessage:
                continue
            self._take(stream, m)

    def _take(self, stream: str, m) -> None:
        if stream == "levels":
            self.t.append(m.t)
            self.h1.append(m.h1)
            self.h2.append(m.h2)
            self.u.append(m.u_applied)
            self.r.append(self.refs.pop(m.seq, self.r[-1] if self.r else None))
            for k in [k for k in self.refs if k < m.seq]:
                del self.refs[k]
        elif stream == "reference":
            self.refs[m.seq] = m.r
        elif stream == "controller":
            self.internals, self.law = dict(m.internals), m.law
        elif stream == "events":
            self.n_events += 1
            self.events.append({"t": m.t, "source": m.source, "kind": m.kind, "severity": m.severity,
                                "message": m.message})

    def since(self, i: int) -> dict:
        """The samples from index ``i`` on, and the current internals and events (JSON-ready)."""
        return {"i": i, "t": self.t[i:], "h1": self.h1[i:], "h2": self.h2[i:], "r": self.r[i:], "u": self.u[i:],
                "law": self.law, "internals": self.internals, "events": list(self.events), "dropped": self.dropped}

    def close(self) -> None:
        for s in self.subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 (a session already gone)
                pass
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass


class LiveHub:
    """One :class:`Feed` per running experiment that a page watches."""

    def __init__(self):
        self.feeds: dict[int, Feed] = {}
        self.lock = threading.Lock()

    def open(self, eid: int, endpoint: str, zc, rig: str) -> Feed:
        """The feed of experiment ``eid`` (opening its session: blocking, call it off the event loop)."""
        with self.lock:
            f = self.feeds.get(eid)
        if f is not None:
            return f
        conf = zenoh_config(zc, mode="client", connect=[endpoint], kind="monitor", name="lab-service",
                            connect_timeout_ms=CONNECT_TIMEOUT_MS)
        f = Feed(zenoh.open(conf), rig)
        with self.lock:
            if eid in self.feeds:  # another page opened it meanwhile
                f.close()
                return self.feeds[eid]
            self.feeds[eid] = f
        return f

    def get(self, eid: int) -> Feed | None:
        with self.lock:
            return self.feeds.get(eid)

    def close(self, eid: int) -> None:
        with self.lock:
            f = self.feeds.pop(eid, None)
        if f is not None:
            f.close()

    def close_all(self) -> None:
        for eid in list(self.feeds):
            self.close(eid)
