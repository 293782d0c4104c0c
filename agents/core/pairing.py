"""Messages of several streams paired by sample index (seq): "on levels k with reference k".

An agent on the bus gets each stream's samples in order but not in step with the others (the
scheduler publishes references a window ahead; levels come one by one). :class:`SeqJoin` keeps
what arrived per stream by seq until the agent takes a complete set; :class:`LeadJoin` is the
shell's form of it: each sample of a lead stream, in order, handed to a handler together with the
samples of the same seq of the other streams (waiting a bounded time for them).
Pure: no I/O; the one clock (LeadJoin's waits) is a parameter.
"""

from __future__ import annotations

import collections
import time
from typing import Any, Callable, Iterable


class SeqJoin:
    """Per-stream buffers keyed by seq.

    ``add(stream, seq, value)`` keeps ``value`` (a seq below :attr:`floor` is dropped: its sample
    is done); ``ready(seq, *streams)`` says whether each of ``streams`` has ``seq``;
    ``take(seq, stream)`` removes and returns it; ``done(seq)`` moves the floor past ``seq`` and
    forgets everything older. ``limit``: values kept per stream at most — past it, the oldest half
    is forgotten (samples that will never pair, e.g. references of a window the plant never
    reaches after a restart); None: no limit.
    """

    def __init__(self, streams: Iterable[str], limit: int | None = 100_000):
        self.buffers: dict[str, dict[int, Any]] = {s: {} for s in streams}
        self.floor = 0
        self.limit = limit
        self._pops = tuple(b.pop for b in self.buffers.values())

    def add(self, stream: str, seq: int, value: Any) -> bool:
        """Keep ``value`` as ``stream``'s sample ``seq``; False (dropped) if ``seq`` is below the floor."""
        if seq < self.floor:
            return False
        buf = self.buffers[stream]
        buf[seq] = value
        if self.limit is not None and len(buf) > self.limit:
            for s in sorted(buf)[:len(buf) // 2]:
                del buf[s]
        return True

    def ready(self, seq: int, *streams: str) -> bool:
        """Does every one of ``streams`` (default: all) have sample ``seq``?"""
        return all(seq in self.buffers[s] for s in (streams or self.buffers))

    def get(self, stream: str, seq: int, default: Any = None) -> Any:
        return self.buffers[stream].get(seq, default)

    def take(self, stream: str, seq: int, default: Any = None) -> Any:
        """Remove and return ``stream``'s sample ``seq`` (``default`` if absent)."""
        return self.buffers[stream].pop(seq, default)

    def forget_oldest_half(self) -> None:
        """Forget the older half of every stream's samples (samples that never pair up)."""
        for buf in self.buffers.values():
            for s in sorted(buf)[:len(buf) // 2]:
                del buf[s]

    def first_common(self, *streams: str) -> int | None:
        """The smallest seq every one of ``streams`` (default: all) has, or None."""
        bufs = [self.buffers[s] for s in (streams or self.buffers)]
        common = set(bufs[0]).intersection(*bufs[1:])
        return min(common) if common else None

    def done(self, seq: int) -> None:
        """Samples up to ``seq`` are handled: forget them (and drop any that still arrive)."""
        old, new = self.floor, seq + 1
        if new <= old:
            return
        self.floor = new
        if new - old == 1:  # the usual case, once per sample: one seq out of each stream
            for pop in self._pops:
                pop(old, None)
            return
        if new - old > 64:  # a jump (a start mid-run): sweep the buffers once
            for buf in self.buffers.values():
                for s in [s for s in buf if s < new]:
                    del buf[s]
            return
        for buf in self.buffers.values():
            for s in range(old, new):
                buf.pop(s, None)

    def __len__(self) -> int:
        return sum(len(b) for b in self.buffers.values())


class LeadJoin:
    """Each sample of a lead stream, in arrival order, with the samples of the same seq of the
    other streams: "on levels k with reference k, do this".

    ``lead(msg)`` queues a lead sample (its ``msg.seq``, stamped with ``clock()``, s);
    ``add(stream, msg)`` keeps another stream's sample by its ``msg.seq`` (a :class:`SeqJoin`,
    ``limit`` samples per stream). ``flush()`` hands the queued leads, oldest first, to
    ``on_match(lead, *others)`` as soon as every other stream has the lead's seq. A lead that has
    waited ``wait_s`` (s) without them goes to ``on_missing(lead, found)`` (``found``: the other
    streams' samples of its seq, None where missing), which returns the samples to use instead
    (``on_match`` gets them) or None (the lead is dropped; default). Leads are answered in order:
    ``flush`` stops at the first one still within its wait. ``wait(idle)``: seconds until that
    wait is over (``idle`` if no lead is queued), for the loop's timeout.
    """

    def __init__(self, others: Iterable[str], on_match: Callable[..., Any], wait_s: float,
                 on_missing: Callable[[Any, tuple], tuple | None] | None = None,
                 clock: Callable[[], float] = time.monotonic, limit: int | None = 100_000):
        self.others = tuple(others)
        self.join = SeqJoin(self.others, limit)
        self.queue: collections.deque = collections.deque()  # (lead msg, arrival time)
        self.on_match, self.on_missing = on_match, on_missing
        self.wait_s, self.clock = float(wait_s), clock
        self._bufs = [self.join.buffers[s] for s in self.others]

    def lead(self, msg: Any) -> None:
        """Queue a lead sample (answered by the next :meth:`flush`)."""
        self.queue.append((msg, self.clock()))

    def add(self, stream: str, msg: Any) -> None:
        """Keep ``msg`` as ``stream``'s sample ``msg.seq``."""
        self.join.add(stream, msg.seq, msg)

    def adder(self, stream: str) -> Callable[[Any], None]:
        """``add`` bound to ``stream``, without the indirections (once per sample, on a lock-step
        step's critical path): ``adder("reference")(msg)`` is ``add("reference", msg)``."""
        buf, join, limit = self.join.buffers[stream], self.join, self.join.limit

        def add(msg: Any) -> None:
            seq = msg.seq
            if seq < join.floor:
                return
            buf[seq] = msg
            if limit is not None and len(buf) > limit:
                for s in sorted(buf)[:len(buf) // 2]:
                    del buf[s]

        return add

    def wait(self, idle: float) -> float:
        """Seconds until the oldest queued lead's wait is over (0: now), ``idle`` if none."""
        if not self.queue:
            return idle
        return max(0.0, self.queue[0][1] + self.wait_s - self.clock())

    def flush(self) -> None:
        """Answer every queued lead whose samples are in (or whose wait is over), in order."""
        q, bufs = self.queue, self._bufs
        one = bufs[0] if len(bufs) == 1 else None  # the usual case (levels with reference): no loop
        while q:
            msg, arrived = q[0]
            k = msg.seq
            if (k in one) if one is not None else all(k in b for b in bufs):
                q.popleft()
                if one is not None:
                    self.on_match(msg, one.pop(k))
                else:
                    self.on_match(msg, *[b.pop(k) for b in bufs])
                continue
            if self.clock() - arrived < self.wait_s:
                return  # wait for the others of sample k
            q.popleft()
            found = tuple(b.pop(k, None) for b in bufs)
            use = self.on_missing(msg, found) if self.on_missing is not None else None
            if use is not None:
                self.on_match(msg, *use)
