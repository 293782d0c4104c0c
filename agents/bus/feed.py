"""The lock-step observers' feed: per-sample messages in batches for the lab's observers.

In a lock-step run every sample costs each subscriber of a stream a write by its publisher and a
wake-up of its own, and the publishers are the plant and the controller, on the step's critical
path. So there, each message of a per-sample stream (:data:`twotank_msgs.keys.SAMPLED`) goes alone
to the stream's key, for the loop (the controller reads ``levels``, the plant ``pump``) and for
anyone else subscribed there, and with the next ones to the stream's batch key
``twotank/<rig>/batch/<stream>`` as one :class:`~twotank_msgs.messages.Batch`, which the lab's
observers read instead (metrics, recorder, the launcher's trace, the scheduler).

A batch goes out once it holds ``size`` messages, before it would outgrow the bus's size bound
(:data:`twotank_msgs.MAX_BYTES`), ``flush_s`` after its oldest message (a thread checks twice per
``flush_s``: a slow step, a stall, the end of a run), and when the agent closes.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from twotank_msgs.codec import MAX_BATCH_ITEMS, MAX_BYTES, encode_batch
from twotank_msgs.keys import Stream

#: Room left in a batch for its envelope and the items' headers, bytes.
_ENVELOPE_BYTES = 64


class _Batch:
    """The messages of one stream waiting for its batch key."""

    __slots__ = ("stream", "pub", "items", "nbytes", "since")

    def __init__(self, stream: Stream, pub: Any):
        self.stream, self.pub = stream, pub
        self.items: list[bytes] = []
        self.nbytes = _ENVELOPE_BYTES
        self.since = 0.0  # monotonic time of the oldest item, s


class Feed:
    """The batches of one agent's per-sample publishers (see the module docstring).

    ``size``: messages per batch (2..MAX_BATCH_ITEMS); ``flush_s``: the longest a message waits, s.
    """

    def __init__(self, size: int, flush_s: float, log: logging.Logger | None = None):
        if not 2 <= size <= MAX_BATCH_ITEMS:
            raise ValueError(f"feed size must be 2..{MAX_BATCH_ITEMS} messages, got {size!r}")
        if not flush_s > 0:
            raise ValueError(f"feed flush_s must be > 0 s, got {flush_s!r}")
        self.size, self.flush_s, self.log = size, float(flush_s), log
        self.batches_sent = 0
        self._lock = threading.Lock()
        self._open: list[_Batch] = []
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None

    def publisher(self, stream: Stream, pub: Any, batch_pub: Any) -> "FeedPublisher":
        """A publisher whose ``put(data)`` sends ``data`` on ``pub`` (the stream's key) at once and
        adds it to the next batch on ``batch_pub`` (the stream's batch key)."""
        b = _Batch(stream, batch_pub)
        with self._lock:
            self._open.append(b)
        if self._thread is None:
            self._thread = threading.Thread(target=self._flusher, name="feed", daemon=True)
            self._thread.start()
        return FeedPublisher(self, pub, b)

    def add(self, b: _Batch, data: bytes) -> None:
        """Append one message to ``b``; send ``b`` if it is full."""
        with self._lock:
            if b.nbytes + len(data) + 5 > MAX_BYTES and b.items:
                self._send(b)
            if not b.items:
                b.since = time.monotonic()
            b.items.append(data)
            b.nbytes += len(data) + 5
            if len(b.items) >= self.size:
                self._send(b)

    def _send(self, b: _Batch) -> None:  # under the lock: batches of a stream leave in order
        items, b.items, b.nbytes = b.items, [], _ENVELOPE_BYTES
        try:
            b.pub.put(encode_batch(b.stream, items))
            self.batches_sent += 1
        except Exception as e:  # a closing session: the items are lost, the agent goes on closing
            if self.log is not None:
                self.log.warning("feed: could not send a batch of %d %s messages: %s", len(items), b.stream.value, e)

    def flush(self, older_than_s: float | None = None) -> None:
        """Send every batch that holds messages (``older_than_s``: only those whose oldest message
        waited at least that long, s)."""
        now = time.monotonic()
        with self._lock:
            for b in self._open:
                if b.items and (older_than_s is None or now - b.since >= older_than_s):
                    self._send(b)

    def _flusher(self) -> None:
        while not self._closing.wait(self.flush_s / 2):
            self.flush(self.flush_s)

    def close(self) -> None:
        """Send what waits and stop the flusher (the publishers stay declared: the agent undeclares
        them)."""
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self.flush()


class FeedPublisher:
    """A per-sample stream's publisher in a lock-step run: ``put(data)`` goes to the stream's key at
    once and, batched, to its batch key (:class:`Feed`)."""

    __slots__ = ("_feed", "_pub", "_batch")

    def __init__(self, feed: Feed, pub: Any, batch: _Batch):
        self._feed, self._pub, self._batch = feed, pub, batch

    def put(self, data: bytes) -> None:
        self._pub.put(data)
        self._feed.add(self._batch, data)

    def undeclare(self) -> None:
        for p in (self._pub, self._batch.pub):
            try:
                p.undeclare()
            except Exception:
                pass
