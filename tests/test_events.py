"""Events are rate-limited per kind, with counts: the pure limiter, and a running plant under a flood
of 10,000 undecodable pump commands (real processes, `twotank run`, realtime)."""

from __future__ import annotations

import json
import time

import pytest

from agents.bus.events import EventLimiter
from test_agents_safety import OPEN, REALTIME, Lab
from twotank_msgs import keys
from twotank_msgs.keys import Stream


def test_limiter_burst_then_rate_and_counts():
    lim = EventLimiter(burst=3, per_s=1.0)
    out = [lim.offer("safety.rejected", i, now=i * 0.001) for i in range(1000)]  # 1000 in one second
    assert out[:3] == [0, 0, 0]  # the burst
    assert all(o is None for o in out[3:])  # the bucket refilled by < 1 token within the second
    assert lim.held["safety.rejected"] == 999  # the latest suppressed one is held
    assert lim.offer("other", "x", now=0.5) == 0  # kinds are independent
    assert lim.due(now=0.9) == []  # no token yet
    (kind, ev, n), = lim.due(now=1.1)
    assert (kind, ev, n) == ("safety.rejected", 999, 996)  # 997 suppressed, the latest goes out
    assert lim.counts()["safety.rejected"] == {"raised": 1000, "published": 4, "suppressed": 996}
    assert lim.due(now=5.0) == []
    assert lim.offer("safety.rejected", "next", now=5.0) == 0  # nothing pending any more
    lim.offer("k", 1, 0.0), lim.offer("k", 2, 0.0), lim.offer("k", 3, 0.0), lim.offer("k", 4, 0.0)
    assert lim.offer("k", 5, 0.0) is None and lim.due(0.0, force=True)[-1] == ("k", 5, 1)  # at the end
    c = lim.counts()["k"]
    assert c["raised"] == c["published"] + c["suppressed"] == 5


def test_limiter_refuses_bad_settings():
    with pytest.raises(ValueError, match="burst"):
        EventLimiter(burst=0)
    with pytest.raises(ValueError, match="per_s"):
        EventLimiter(per_s=0.0)


FLOOD = 10_000
DURATION_S = 3  #: the run's, s


def test_a_10000_message_flood_writes_a_few_events_and_counts_them_all(tmp_path):
    """10,000 garbage pump commands as fast as the fuzzer can put them: the plant rejects what
    reaches it (counted), publishes ~10 + 1/s safety.rejected events, each with the count of those
    suppressed before it; together they account for every rejection."""
    # the plant's own limiter: with the router's pump rate limit off (tests/test_flood.py has it on)
    # 3 s: the flood takes well under 1 s (0.2 s measured) after sample 5, the rest is the limiter's
    # refill and the run's end
    lab = Lab(tmp_path, *REALTIME, f"duration_s={DURATION_S}", "router.pump_rate_limit_hz=0", OPEN)
    try:
        lab.wait_seq(5)
        pub = lab.session.declare_publisher(keys.stream("nominal", Stream.PUMP))
        t0 = time.monotonic()
        for i in range(FLOOD):
            pub.put(b"\xc1flood %d" % i)
        flood_s = time.monotonic() - t0
        rc, err = lab.finish()
    finally:
        lab.close()
    assert rc == 0, err
    events = [json.loads(x) for x in (lab.out / "events.jsonl").read_text().splitlines()]
    rejected = [e for e in events if e["kind"] == "safety.rejected"]
    end = next(e for e in events if e["kind"] == "run.end")
    n_rejected = end["data"]["rejected"]
    print(f"flood of {FLOOD} undecodable pump commands in {flood_s:.2f} s: the plant rejected {n_rejected}, "
          f"wrote {len(rejected)} safety.rejected events ({len(events)} events in all)")
    assert n_rejected > 0.5 * FLOOD  # most of the flood reached the plant and was counted
    assert len(rejected) <= 10 + DURATION_S + 3  # burst + ~1 a second over the run + the last held one
    assert sum(1 + e["data"].get("suppressed", 0) for e in rejected) == n_rejected
    assert max(e["data"]["rejected"] for e in rejected) == n_rejected  # the last count got out
    counts = json.loads((lab.out / "summary.json").read_text())["events"]["safety.rejected"]
    assert counts["published"] == len(rejected) and counts["published"] + counts["suppressed"] == n_rejected
