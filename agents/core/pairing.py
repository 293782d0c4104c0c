"""Messages of several streams paired by sample index (seq): "on levels k with reference k".

An agent on the bus gets each stream's samples in order but not in step with the others (the
scheduler publishes references a window ahead; levels come one by one). :class:`SeqJoin` keeps
what arrived per stream by seq until the agent takes a complete set. Pure: no I/O, no clock.
"""

from __future__ import annotations

from typing import Any, Iterable


class SeqJoin:
    """Per-stream buffers keyed by seq.

    ``add(stream, seq, value)`` keeps ``value`` (a seq below :attr:`floor` is dropped: its sample
    is done); ``ready(seq, *streams)`` says whether each of ``streams`` has ``seq``;
    ``take(seq, stream)`` removes and returns it; ``done(seq)`` moves the floor past ``seq`` and
    forgets everything older. ``limit``: values kept per stream at most — past it, the oldest half
    is forgotten (samples that will never pair, e.g. references of a window the plant never
    reaches after a restart).
    """

    def __init__(self, streams: Iterable[str], limit: int = 100_000):
        self.buffers: dict[str, dict[int, Any]] = {s: {} for s in streams}
        self.floor = 0
        self.limit = limit

    def add(self, stream: str, seq: int, value: Any) -> bool:
        """Keep ``value`` as ``stream``'s sample ``seq``; False (dropped) if ``seq`` is below the floor."""
        if seq < self.floor:
            return False
        buf = self.buffers[stream]
        buf[seq] = value
        if len(buf) > self.limit:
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

    def first_common(self, *streams: str) -> int | None:
        """The smallest seq every one of ``streams`` (default: all) has, or None."""
        bufs = [self.buffers[s] for s in (streams or self.buffers)]
        common = set(bufs[0]).intersection(*bufs[1:])
        return min(common) if common else None

    def done(self, seq: int) -> None:
        """Samples up to ``seq`` are handled: forget them (and drop any that still arrive)."""
        old, self.floor = self.floor, max(self.floor, seq + 1)
        if self.floor - old > 64:  # a jump (a start mid-run): sweep the buffers once
            for buf in self.buffers.values():
                for s in [s for s in buf if s < self.floor]:
                    del buf[s]
            return
        for buf in self.buffers.values():  # the usual case: one sample done, O(1)
            for s in range(old, self.floor):
                buf.pop(s, None)

    def __len__(self) -> int:
        return sum(len(b) for b in self.buffers.values())
