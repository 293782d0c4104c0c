"""How an agent's process lives through the runs of a lab, and how its events survive a router
outage (pure: no I/O; the runtime, :mod:`agents.bus.agent`, passes the clock and the link state).

**The run's supervisor.** ``twotank run`` declares ``twotank/<rig>/alive/launcher`` while a run is
on. :class:`RunWatch` follows that token as one agent sees it, beside the session's link to its
router (Zenoh ``session.info.routers_zid()``: when the router goes, every token it carried goes with
it, and that is no sign of the launcher):

- the token goes while the agent reaches its router (no link loss within ``confirm_s`` of it): the
  launcher's session is gone (ended, or killed);
- the token went with the router: once the link is back, the launcher has ``rejoin_s`` to show its
  token again (its session reconnects by itself, as the agent's did);
- no router for ``outage_s``: an agent the launcher started (``held``) takes the lab as gone; an agent
  that serves successive runs waits for its router as long as it takes.

An agent the launcher started (``twotank agent ... --held-by launcher``, what the launcher passes) then
exits through its normal stop (the rig bridge sets its outputs safe, the recorder closes its files);
an agent of another host, started by hand or by systemd, ends its run the same way and takes part in
the next one (:func:`agents.bus.agent.run_agent`).

**Events through an outage.** A put while the router is down is lost without a word (Zenoh has no
one to hand it to). :class:`Outbox` keeps the events of the last ``window_s`` and every event put
while the link is down (at most ``capacity``, the oldest dropped and counted), and hands them back
for a resend once the link has been up for ``settle_s`` (every other client has reconnected by then:
they retry at least once a second). An event may so arrive twice (one that got through just before
the outage); the copies are byte for byte the same, and the launcher's trace keeps one.
"""

from __future__ import annotations

from collections import deque

LAUNCHER = "launcher"  #: the agent name of the launcher's token on each rig (the run's supervisor)
CONFIRM_S = 0.3  #: the launcher's token gone this long while the agent reaches its router: it is gone, s
REJOIN_S = 3.0  #: after the router came back, how long the launcher's token may take to come back, s
OUTAGE_S = 30.0  #: no router this long: an agent the launcher started takes the lab as gone, s
START_S = 60.0  #: an agent the launcher started whose token it never saw: gone after this, s

WINDOW_S = 1.0  #: events put this long before the link was seen down are sent again, s
SETTLE_S = 2.0  #: the link up this long before the resend (the other clients are back), s
CAPACITY = 1000  #: events kept for a resend (beyond: the oldest dropped, counted)


class RunWatch:
    """The launcher's token and the router link, as one agent sees them; :meth:`check` says when the
    run is over for this agent (``held``: it was started by the launcher, and exits then).

    Every change is stamped when Zenoh reports it (the token's liveliness callback, the session's
    transport events), not when the agent's thread gets to look: a busy or starved thread judges
    late, never wrongly. A token that went while the link held is this run's launcher gone, even if
    a token is back by the time it is judged (the next run's launcher: ``twotank run`` again at once).
    """

    def __init__(self, held: bool, now: float, *, confirm_s: float = CONFIRM_S, rejoin_s: float = REJOIN_S,
                 outage_s: float = OUTAGE_S, start_s: float = START_S):
        self.held, self.created = held, now
        self.confirm_s, self.rejoin_s, self.outage_s, self.start_s = confirm_s, rejoin_s, outage_s, start_s
        self.seen = False  #: the token was up at least once
        self.up = False
        self.gone_at: float | None = None  #: the first loss of the token not judged yet
        self.linked = True
        self.linked_since = now  #: when the link came up (or the watch began)
        self.unlinked_since: float | None = None
        self._downs: deque[float] = deque(maxlen=64)  #: when the link went down, the latest

    def token(self, up: bool, now: float) -> None:
        """The launcher's token appeared (``up``) or went away at ``now`` (s)."""
        if up:
            self.seen, self.up = True, True
        elif self.up:
            self.up = False
            if self.gone_at is None:
                self.gone_at = now

    def link(self, linked: bool, now: float) -> None:
        """The session's link to its router came up (``linked``) or went down at ``now`` (s)."""
        if linked and not self.linked:
            self.linked_since, self.unlinked_since = now, None
        elif not linked and self.linked:
            self.unlinked_since = now
            self._downs.append(now)
        self.linked = linked

    def check(self, now: float) -> str | None:
        """Why the run is over for this agent, or None while it goes on."""
        if not self.seen:
            if self.held and now - self.created >= self.start_s:
                return f"the launcher's token never came ({self.start_s:g} s)"
            return None
        g = self.gone_at
        if g is None or now - g < self.confirm_s:
            return None
        if not any(g - self.confirm_s <= d <= g + self.confirm_s for d in self._downs):
            return "launcher lost"  # the link held while the token went: the launcher's session is gone
        if self.up:  # it went with the router, and came back with it
            self.gone_at = None
            return None
        if not self.linked:
            if self.held and self.unlinked_since is not None and now - self.unlinked_since >= self.outage_s:
                return f"launcher lost (no router for {now - self.unlinked_since:.0f} s)"
            return None
        return "launcher lost (its token did not come back with the router)" \
            if now - self.linked_since >= self.rejoin_s else None


class Outbox:
    """Encoded events kept for a resend across an outage of the router link (see the module
    docstring). Not thread-safe (the caller holds a lock)."""

    def __init__(self, *, window_s: float = WINDOW_S, settle_s: float = SETTLE_S, capacity: int = CAPACITY):
        self.window_s, self.settle_s, self.capacity = window_s, settle_s, capacity
        self._recent: deque[tuple[float, bytes]] = deque()  # put while linked, the last window_s
        self._pending: deque[bytes] = deque()  # to send again once the link has settled
        self.linked = True
        self.up_since: float | None = None  #: the link came back then (None: no outage to settle)
        self.resent = 0  #: events sent again
        self.dropped = 0  #: events lost: more than ``capacity`` waited for the router

    def _keep(self, payload: bytes) -> None:
        if len(self._pending) >= self.capacity:
            self._pending.popleft()
            self.dropped += 1
        self._pending.append(payload)

    def sent(self, payload: bytes, now: float, linked: bool) -> None:
        """An event was put at ``now`` (s), the link up or not at that moment."""
        self.link(linked, now)
        if not self.linked or self.up_since is not None:  # down, or back but not settled: again later
            self._keep(payload)
            return
        self._recent.append((now, payload))
        while self._recent and self._recent[0][0] < now - self.window_s:
            self._recent.popleft()

    def link(self, linked: bool, now: float) -> None:
        """The link's state at ``now`` (s): going down keeps the last ``window_s`` of events."""
        if self.linked and not linked:
            for at, payload in self._recent:
                if at >= now - self.window_s:
                    self._keep(payload)
            self._recent.clear()
            self.up_since = None
        elif linked and not self.linked:
            self.up_since = now
        self.linked = linked

    def due(self, now: float) -> list[bytes]:
        """The events to send again now (the link has been up ``settle_s``), oldest first."""
        if not self.linked or self.up_since is None or now - self.up_since < self.settle_s:
            return []
        out = list(self._pending)
        self._pending.clear()
        self.up_since = None
        self.resent += len(out)
        return out

    def waiting(self) -> int:
        """How many events wait for the link."""
        return len(self._pending)


class SeenOnce:
    """Which payloads were already taken, among the last ``capacity`` (an event an agent sent again
    after an outage is the same bytes as the first copy): :meth:`first` is True once per payload."""

    def __init__(self, capacity: int = 100_000):
        self.capacity = capacity
        self._seen: dict[int, None] = {}  # insertion-ordered: the oldest go first
        self.copies = 0  #: payloads seen again (and not taken)

    def first(self, payload: bytes) -> bool:
        h = hash(payload)
        if h in self._seen:
            self.copies += 1
            return False
        self._seen[h] = None
        if len(self._seen) > self.capacity:
            del self._seen[next(iter(self._seen))]
        return True
