"""A flood on one key from a broken client (issue: nothing crashes, nothing is lost): the router
of a realtime run cuts each client's pump puts at a rate (Zenoh ``downsampling``, ingress, per
client), so a flat-out flood never reaches the plant while a well-behaved client's commands all
pass; the plant reads realtime commands from a ring (what a flood leaves over is dropped in
Zenoh's threads). The period the plant holds under such a flood is measured by
``python bench/soak.py --lockstep-s 0 --realtime-s 0 --flood-s 5``, not asserted here."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest
import zenoh

from labnet import REPO, client_config, free_port, wait_for
from agents.bus.session import PUMP_RATE_LIMIT_HZ, rate_limits, run_rate_limits
from twotank_msgs import keys
from twotank_msgs.keys import Stream

RIG = "nominal"


def test_rate_limits_are_per_stream_and_realtime_only():
    assert run_rate_limits("lockstep") == {}
    assert run_rate_limits("realtime") == {"pump": PUMP_RATE_LIMIT_HZ}
    assert run_rate_limits("realtime", 0.0) == {} and run_rate_limits("lockstep", 50.0) == {"pump": 50.0}
    (rule,) = rate_limits({"pump": 200.0})
    assert rule["flows"] == ["ingress"] and rule["rules"] == [{"key_expr": "twotank/*/pump", "freq": 200.0}]
    with pytest.raises(ValueError, match="'pmp' is not a valid Stream"):
        rate_limits({"pmp": 200.0})
    with pytest.raises(ValueError, match="rate limit of 'pump' must be > 0 Hz, got nan"):
        rate_limits({"pump": float("nan")})


def test_router_cli_rejects_a_bad_rate_limit():
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "router", "--rate-limit", "pump=fast"],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert p.returncode == 2 and "--rate-limit" in p.stderr and "STREAM=HZ" in p.stderr, p.stderr


def test_router_cuts_a_flooding_client_and_passes_the_others(tmp_path):
    """`twotank router --rate-limit pump=1000` (what a realtime `twotank run` starts): one client
    puts on pump flat out for 2 s, another at 10 Hz; the subscriber gets at most ~1,000 a second of
    the flood and every one of the well-behaved client's commands."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    log = open(tmp_path / "router.log", "wb")
    router = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen", ep, "--rate-limit", "pump=1000"],
                              stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    log.close()
    sessions = []
    try:
        assert wait_for(lambda: b"router listening" in (tmp_path / "router.log").read_bytes(), timeout_s=60)
        assert b"pump at most 1000 Hz per client" in (tmp_path / "router.log").read_bytes()
        sub_s, flood_s, good_s = (zenoh.open(client_config(ep)) for _ in range(3))
        sessions += [sub_s, flood_s, good_s]
        got = {"flood": 0, "good": 0}
        lock = threading.Lock()

        def on_sample(s, _g=got):
            with lock:
                _g["good" if s.payload.to_bytes().startswith(b"good") else "flood"] += 1

        key = keys.stream(RIG, Stream.PUMP)
        sub = sub_s.declare_subscriber(key, on_sample)
        flood = flood_s.declare_publisher(key)
        good = good_s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)
        stop = threading.Event()
        sent = {"flood": 0}

        def flooder():
            while not stop.is_set():
                flood.put(b"\xc1" * 6)
                sent["flood"] += 1

        th = threading.Thread(target=flooder, daemon=True)
        t0 = time.monotonic()
        th.start()
        for i in range(20):
            good.put(b"good %d" % i)
            time.sleep(0.1)
        stop.set()
        th.join()
        elapsed = time.monotonic() - t0
        assert wait_for(lambda: got["good"] >= 20, timeout_s=5), got
        time.sleep(0.3)
        print(f"flood: {sent['flood']} puts in {elapsed:.1f} s, {got['flood']} passed; good: {got['good']} of 20")
        assert sent["flood"] > 20 * 1000 * elapsed  # it did flood: far above the limit
        assert got["flood"] <= 1.5 * 1000 * elapsed + 10
        assert got["good"] == 20
        sub.undeclare()
    finally:
        for s in sessions:
            s.close()
        router.terminate()
        assert router.wait(timeout=30) == 0
