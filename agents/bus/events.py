"""Rate limit of an agent's events, per kind (pure: no I/O, the caller passes the clock).

Each kind has a bucket of ``burst`` tokens, refilled at ``per_s`` tokens a second: an event that
finds a token is published; one that finds none is suppressed and counted, and the latest
suppressed event of the kind is held. When a token is back, :meth:`EventLimiter.due` names the
kinds whose held event should now go out; a published event carries ``suppressed``, how many of
its kind were dropped since the previous one published. So a flood of 10,000 rejected commands
gives ``burst`` events at once, then about one a second, and the counters riding on the last one
(``rejected``, ``stale_seq``, ...) are still the latest. :meth:`counts` gives, per kind, how many
were raised, published and suppressed (the run's summary has them).
"""

from __future__ import annotations

from typing import Any


class EventLimiter:
    """Token buckets per event kind. ``burst``: events of a kind that may go out at once;
    ``per_s``: sustained events a second per kind. Not thread-safe (the caller holds a lock)."""

    def __init__(self, burst: int = 10, per_s: float = 1.0):
        if burst < 1:
            raise ValueError(f"event burst must be >= 1 event, got {burst!r}")
        if not per_s > 0:
            raise ValueError(f"event rate per_s must be > 0 events/s, got {per_s!r}")
        self.burst, self.per_s = int(burst), float(per_s)
        self._tokens: dict[str, float] = {}
        self._at: dict[str, float] = {}
        self._pending: dict[str, int] = {}  # suppressed since the last published one
        self.held: dict[str, Any] = {}  # kind -> latest suppressed event
        self.raised: dict[str, int] = {}
        self.published: dict[str, int] = {}
        self.suppressed: dict[str, int] = {}

    def _refill(self, kind: str, now: float) -> float:
        tok = self._tokens.get(kind)
        if tok is None:
            tok = float(self.burst)
        else:
            tok = min(float(self.burst), tok + max(0.0, now - self._at[kind]) * self.per_s)
        self._tokens[kind], self._at[kind] = tok, now
        return tok

    def offer(self, kind: str, event: Any, now: float) -> int | None:
        """An event of ``kind`` raised at ``now`` (s): the number of its kind suppressed since the
        previous one published (publish it, with that count) or None (suppressed: held, counted)."""
        self.raised[kind] = self.raised.get(kind, 0) + 1
        if self._refill(kind, now) >= 1.0:
            self._tokens[kind] -= 1.0
            self.published[kind] = self.published.get(kind, 0) + 1
            self.held.pop(kind, None)  # superseded: it stays counted as suppressed
            return self._pending.pop(kind, 0)
        self.suppressed[kind] = self.suppressed.get(kind, 0) + 1
        self._pending[kind] = self._pending.get(kind, 0) + 1
        self.held[kind] = event
        return None

    def due(self, now: float, force: bool = False) -> list[tuple[str, Any, int]]:
        """Held events to publish now (a token is back, or ``force``: at the end), as (kind, event,
        suppressed before it); each is then counted as published, not suppressed."""
        out = []
        for kind in list(self.held):
            if force or self._refill(kind, now) >= 1.0:
                if not force:
                    self._tokens[kind] -= 1.0
                ev = self.held.pop(kind)
                n = self._pending.pop(kind, 0)
                self.suppressed[kind] -= 1
                self.published[kind] = self.published.get(kind, 0) + 1
                out.append((kind, ev, n - 1))
        return out

    def counts(self) -> dict[str, dict[str, int]]:
        """Per kind: {"raised", "published", "suppressed"} so far (held ones count as suppressed)."""
        return {k: {"raised": n, "published": self.published.get(k, 0), "suppressed": self.suppressed.get(k, 0)}
                for k, n in sorted(self.raised.items())}
