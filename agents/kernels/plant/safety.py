"""Safety of the pump, enforced on the plant side (sim plant and rig bridge alike).

Pure kernel: no I/O, no clock of its own — the caller passes ``now_s`` (experiment time in
lock-step, wall time in realtime) and the levels, and gets back the voltage to apply and the events
to publish. Rules (docs/agents.md, "Pump safety kernel"):

1. A command is clamped to [u_min_v, u_max_v] V (counted in ``clamped``).
2. A NaN / ±inf / undecodable command is rejected: the pump is held at 0 V until the next valid
   command (counted in ``rejected``, event ``safety.rejected``).
3. Watchdog: no fresh command for more than ``watchdog_s`` → 0 V (event ``watchdog.stale``, once,
   and ``watchdog.recovered`` when commands come back). The controller's liveliness token going
   away → 0 V at once (event ``watchdog.controller_lost``) until it is back and commands again.
4. Overflow interlock: either level at or above ``overflow_cm`` → 0 V (event ``interlock.overflow``)
   until both are below ``overflow_release_cm`` (event ``interlock.released``).
5. Sequence: a command answers plant sample ``seq``; at current sample ``k`` it is usable only if
   ``k - seq_window <= seq <= k`` (a future seq answers no sample yet published: absurd; an old one
   is a replay or a delayed message) and ``seq`` is not older than the last accepted command's.
   Otherwise it is ignored — the command in force stays, it refreshes nothing, so the watchdog
   runs on — and counted in ``stale_seq``; event ``safety.stale_seq`` at most once per
   ``event_interval_s`` with the count since the last one (a flood gives one event a second).

Usage (per sample, or per control period)::

    s = Safety(SafetyRules(watchdog_s=0.3))
    events = s.command(u_v, now_s)          # a pump command arrived (float, maybe NaN)
    events += s.reject("bad bytes", now_s)  # an undecodable message arrived
    events += s.controller_alive(False, now_s)
    ok, evs = s.check_seq(seq, k, now_s)   # before command(): only if ok
    u_apply, more = s.output(now_s, h1_cm, h2_cm)

Each event is a :class:`SafetyEvent` (kind, severity, message, data) that the agent turns into a
``twotank_msgs.Event``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from agents.core.limits import PUMP_MAX_V, PUMP_MIN_V, SafetyLimits


class SafetyRules(NamedTuple):
    """Limits: pump range (V), interlock levels (cm), watchdog time (s, of the caller's clock),
    how many samples old a command may be (``seq_window``, samples; the watchdog's periods), and
    the shortest interval between two ``safety.stale_seq`` events (s, of the caller's clock)."""

    u_min_v: float = PUMP_MIN_V
    u_max_v: float = PUMP_MAX_V
    overflow_cm: float = 29.0
    overflow_release_cm: float = 28.0
    watchdog_s: float = 0.3
    seq_window: int = 3
    event_interval_s: float = 1.0


def rules_of(limits: SafetyLimits, ts_s: float) -> SafetyRules:
    """The kernel's rules from the deploy file's ``[safety]`` limits and the sample period ``ts_s``
    (s): the watchdog in s is ``watchdog_periods`` × Ts, the seq window that many samples (rounded up)."""
    return SafetyRules(u_min_v=limits.u_min_v, u_max_v=limits.u_max_v, overflow_cm=limits.overflow_cm,
                       overflow_release_cm=limits.overflow_release_cm, watchdog_s=limits.watchdog_periods * ts_s,
                       seq_window=math.ceil(limits.watchdog_periods))


class SafetyEvent(NamedTuple):
    """What to publish: a dotted kind, a severity (info/warning/error), a sentence, figures."""

    kind: str
    severity: str
    message: str
    data: dict


class Safety:
    """The state machine of the rules above. Not thread-safe: call it from one thread."""

    def __init__(self, rules: SafetyRules = SafetyRules()):
        if not rules.u_min_v < rules.u_max_v:
            raise ValueError(f"u_min_v ({rules.u_min_v}) must be < u_max_v ({rules.u_max_v})")
        if not rules.overflow_release_cm <= rules.overflow_cm:
            raise ValueError(f"overflow_release_cm ({rules.overflow_release_cm}) must be <= overflow_cm ({rules.overflow_cm})")
        if not rules.watchdog_s > 0:
            raise ValueError(f"watchdog_s must be > 0 s, got {rules.watchdog_s!r}")
        if not rules.seq_window >= 0:
            raise ValueError(f"seq_window must be >= 0 samples, got {rules.seq_window!r}")
        self.rules = rules
        self.u_cmd = 0.0  #: last accepted command, clamped, V (0 after a rejection)
        #: last valid command, clamped, V: kept through rejections and watchdog stops (what the pump
        #: was commanded before it, for a restarted controller's bumpless start; Levels.u_cmd_last)
        self.u_last = 0.0
        self.last_seq: int | None = None  #: seq of the last command accepted by check_seq
        self.t_cmd: float | None = None  #: time of the last fresh command (None: none yet)
        self.alive = True  #: the controller's token is present (the caller reports changes)
        self.stale = False
        self.interlocked = False
        self.rejected = 0
        self.clamped = 0
        self.watchdog_trips = 0
        self.interlock_trips = 0
        self.stale_seq = 0
        self._seq_pending = 0  # ignored since the last safety.stale_seq event
        self._seq_why = ""
        self._seq_event_at: float | None = None

    def check_seq(self, seq: int, k: int, now_s: float) -> tuple[bool, list[SafetyEvent]]:
        """May a command answering sample ``seq`` be used at current sample ``k`` (rule 5)?
        (True, []) if so; else (False, events): the command is to be ignored (the one in force
        stays), counted, and reported at most once per ``event_interval_s``."""
        lo = k - self.rules.seq_window
        last = self.last_seq
        if lo <= seq <= k and (last is None or seq >= last):
            self.last_seq = seq
            return True, []
        self.stale_seq += 1
        self._seq_pending += 1
        why = ("from the future" if seq > k else "too old" if seq < lo else f"older than the last accepted ({last})")
        self._seq_why = f"seq {seq} at sample {k}: {why}"
        return False, self._flush_seq(now_s)

    def _flush_seq(self, now_s: float) -> list[SafetyEvent]:
        """The pending ``safety.stale_seq`` event, if any and if the last one is old enough."""
        if not self._seq_pending:
            return []
        at = self._seq_event_at
        if at is not None and 0.0 <= now_s - at < self.rules.event_interval_s:
            return []
        n, self._seq_pending, self._seq_event_at = self._seq_pending, 0, now_s
        return [SafetyEvent("safety.stale_seq", "warning",
                            f"{n} pump command(s) ignored: their seq answers no recent sample (window "
                            f"k-{self.rules.seq_window}..k, not older than the last accepted); last: {self._seq_why}",
                            {"ignored": n, "stale_seq": self.stale_seq, "t_s": now_s})]

    def command(self, u_v: float, now_s: float) -> list[SafetyEvent]:
        """A pump command arrived at ``now_s``: clamp it, or reject it if not finite."""
        if not isinstance(u_v, (int, float)) or isinstance(u_v, bool) or not math.isfinite(u_v):
            return self.reject(f"pump command {u_v!r} is not a finite voltage", now_s)
        r = self.rules
        u = float(u_v)
        if u < r.u_min_v or u > r.u_max_v:
            self.clamped += 1
            u = r.u_min_v if u < r.u_min_v else r.u_max_v
        self.u_cmd, self.t_cmd, self.u_last = u, now_s, u
        if self.stale:
            self.stale = False
            return [SafetyEvent("watchdog.recovered", "info", f"fresh pump commands again at {now_s:.3f} s", {"t_s": now_s})]
        return []

    def reject(self, reason: str, now_s: float) -> list[SafetyEvent]:
        """A command that cannot be used (undecodable, NaN, inf): hold the pump at 0 V."""
        self.rejected += 1
        self.u_cmd = 0.0
        return [SafetyEvent("safety.rejected", "warning", f"pump command rejected, pump held at 0 V: {reason}",
                            {"rejected": self.rejected, "t_s": now_s})]

    def controller_alive(self, alive: bool, now_s: float) -> list[SafetyEvent]:
        """The controller's liveliness token appeared (True) or went away (False)."""
        if alive == self.alive:
            return []
        self.alive = alive
        if not alive:
            self.watchdog_trips += 1
            self.u_cmd, self.t_cmd = 0.0, None  # nothing it sent before counts any more
            return [SafetyEvent("watchdog.controller_lost", "error",
                                f"controller's liveliness token gone at {now_s:.3f} s: pump held at 0 V", {"t_s": now_s})]
        # A command accepted while the token was gone is no command of the returned controller:
        # the pump stays at 0 until a fresh one arrives (u_last stays, for its bumpless start).
        self.u_cmd, self.t_cmd = 0.0, None
        return [SafetyEvent("watchdog.controller_back", "info", f"controller's token is back at {now_s:.3f} s", {"t_s": now_s})]

    def output(self, now_s: float, h1_cm: float, h2_cm: float) -> tuple[float, list[SafetyEvent]]:
        """The voltage to apply from ``now_s`` on (V), and the events this decision raises."""
        r = self.rules
        events: list[SafetyEvent] = self._flush_seq(now_s)  # a flood's count, once the interval is over
        hi = h1_cm if h1_cm > h2_cm else h2_cm
        if not self.interlocked and hi >= r.overflow_cm:
            self.interlocked = True
            self.interlock_trips += 1
            events.append(SafetyEvent("interlock.overflow", "error",
                                      f"level {hi:.2f} cm >= {r.overflow_cm} cm: pump held at 0 V",
                                      {"h1_cm": h1_cm, "h2_cm": h2_cm, "t_s": now_s}))
        elif self.interlocked and hi < r.overflow_release_cm:
            self.interlocked = False
            events.append(SafetyEvent("interlock.released", "info",
                                      f"levels back below {r.overflow_release_cm} cm", {"h1_cm": h1_cm, "h2_cm": h2_cm, "t_s": now_s}))
        if self.alive and self.t_cmd is not None and now_s - self.t_cmd > r.watchdog_s and not self.stale:
            self.stale = True
            self.watchdog_trips += 1
            events.append(SafetyEvent("watchdog.stale", "error",
                                      f"no fresh pump command for {now_s - self.t_cmd:.3f} s (> {r.watchdog_s:g} s): pump held at 0 V",
                                      {"age_s": now_s - self.t_cmd, "t_s": now_s}))
        if self.interlocked or self.stale or not self.alive or self.t_cmd is None:
            return 0.0, events
        return self.u_cmd, events

    def counters(self) -> dict[str, int]:
        """rejected, clamped, watchdog_trips, interlock_trips, stale_seq (for events and the run's summary)."""
        return {"rejected": self.rejected, "clamped": self.clamped, "watchdog_trips": self.watchdog_trips,
                "interlock_trips": self.interlock_trips, "stale_seq": self.stale_seq}


class SafetyBatch:
    """Rules 1, 2 and 4 of :class:`Safety` elementwise on arrays of B variants (the batch loop).

    In an in-process loop every sample has a fresh command answering it, so the watchdog and the
    seq check never act; what remains is exactly Safety's: a non-finite command → 0 V, a finite
    one clamped to [u_min_v, u_max_v], and the overflow interlock with its hysteresis (on when
    max(h1, h2) >= overflow_cm, off when both < overflow_release_cm). Variant i gives the bits of a
    Safety fed the same commands and levels. Counters are arrays of B counts.

    Speed: a sample whose commands are all finite and in range, with no interlock on and every
    level below ``overflow_cm``, costs a few passes over B (the range check: min and max of u, or
    with ``law_range`` inside the rules' range — the law's promise that its finite commands are
    within that range, V — one sum; max(h1, h2) and its max); any other sample takes the
    elementwise path (the same values either way)."""

    def __init__(self, rules: SafetyRules, b: int, law_range: tuple[float, float] | None = None):
        if not rules.u_min_v < rules.u_max_v:
            raise ValueError(f"u_min_v ({rules.u_min_v}) must be < u_max_v ({rules.u_max_v})")
        self.rules = rules
        self.b = b
        self._law_inside = law_range is not None and rules.u_min_v <= law_range[0] and law_range[1] <= rules.u_max_v
        self.u_cmd = np.zeros(b)
        self.interlocked = np.zeros(b, dtype=bool)
        self.any_interlocked = False  #: interlocked.any(), kept current by output
        self.rejected = np.zeros(b, dtype=np.int64)
        self.clamped = np.zeros(b, dtype=np.int64)
        self.interlock_trips = np.zeros(b, dtype=np.int64)

    def command(self, u_v, now_s: float) -> list[SafetyEvent]:
        """The commands of the B variants (V): clamped, or 0 V where not finite."""
        r = self.rules
        u = np.asarray(u_v, dtype=np.float64)
        if (math.isfinite(u.sum()) if self._law_inside  # finite, so inside the law's range
                else r.u_min_v <= u.min() and u.max() <= r.u_max_v):  # in range, so finite (NaN fails)
            self.u_cmd = u
            return []
        finite = np.isfinite(u)
        self.rejected += ~finite
        self.clamped += finite & ((u < r.u_min_v) | (u > r.u_max_v))
        self.u_cmd = np.where(finite, np.clip(u, r.u_min_v, r.u_max_v), 0.0)
        return []

    def output(self, now_s: float, h1_cm, h2_cm) -> tuple[np.ndarray, list[SafetyEvent]]:
        """The voltages to apply (V, shape (B,)) given the levels (cm)."""
        r = self.rules
        if not self.any_interlocked and np.maximum(h1_cm, h2_cm).max() < r.overflow_cm:
            u = self.u_cmd  # nothing trips (a NaN level fails the test above: the full path decides)
            return (u if u.ndim else np.full(self.b, u)), []
        hi = np.where(h1_cm > h2_cm, h1_cm, h2_cm)  # as Safety.output picks it (NaN included)
        on = np.where(self.interlocked, ~(hi < r.overflow_release_cm), hi >= r.overflow_cm)
        self.interlock_trips += on & ~self.interlocked
        self.interlocked = on
        self.any_interlocked = bool(on.any())
        return np.where(on, 0.0, self.u_cmd), []

    def counters(self) -> dict[str, np.ndarray]:
        return {"rejected": self.rejected, "clamped": self.clamped, "interlock_trips": self.interlock_trips}
