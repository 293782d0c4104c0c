"""Pump safety: the pure kernel, and the real plant agent under garbage, NaN and a killed controller
(realtime, real processes on 127.0.0.1)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest

from agents.apps.launcher import free_port
from agents.kernels.plant.safety import Safety, SafetyRules
from agents.bus.deploy import ZenohConfig
from agents.bus.session import open_session
from twotank_msgs import keys
from twotank_msgs.codec import Decoder, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Pump

ROOT = Path(__file__).resolve().parent.parent


# -- the kernel -------------------------------------------------------------------------------


def test_clamps_and_counts():
    s = Safety(SafetyRules(watchdog_s=1.0))
    assert s.output(0.0, 10.0, 10.0)[0] == 0.0  # no command yet: pump off
    assert s.command(15.0, 0.0) == [] and s.output(0.0, 10.0, 10.0)[0] == 12.0
    s.command(-3.0, 0.1)
    assert s.output(0.1, 10.0, 10.0)[0] == 0.0 and s.clamped == 2
    s.command(6.5, 0.2)
    assert s.output(0.2, 10.0, 10.0) == (6.5, [])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_command_is_rejected_and_pump_held_at_zero(bad):
    s = Safety()
    s.command(5.0, 0.0)
    ev = s.command(bad, 0.05)
    assert [e.kind for e in ev] == ["safety.rejected"] and s.rejected == 1
    assert s.output(0.05, 10.0, 10.0)[0] == 0.0
    s.command(4.0, 0.1)  # the next valid command is applied again
    assert s.output(0.1, 10.0, 10.0)[0] == 4.0


def test_watchdog_stale_and_recovery():
    s = Safety(SafetyRules(watchdog_s=0.3))
    s.command(6.0, 0.0)
    assert s.output(0.29, 10.0, 10.0) == (6.0, [])
    u, ev = s.output(0.31, 10.0, 10.0)
    assert u == 0.0 and [e.kind for e in ev] == ["watchdog.stale"]
    assert s.output(0.5, 10.0, 10.0) == (0.0, [])  # the event once, the pump stays off
    assert [e.kind for e in s.command(5.0, 0.6)] == ["watchdog.recovered"]
    assert s.output(0.6, 10.0, 10.0)[0] == 5.0


def test_controller_token_lost_stops_the_pump_at_once():
    s = Safety()
    s.command(6.0, 0.0)
    ev = s.controller_alive(False, 0.01)
    assert [e.kind for e in ev] == ["watchdog.controller_lost"] and ev[0].severity == "error"
    assert s.output(0.01, 10.0, 10.0)[0] == 0.0
    s.command(6.0, 0.02)
    assert s.output(0.02, 10.0, 10.0)[0] == 0.0  # still lost
    s.controller_alive(True, 0.03)
    s.command(6.0, 0.04)
    assert s.output(0.04, 10.0, 10.0)[0] == 6.0


def test_command_sent_while_controller_lost_does_not_count_after_its_return():
    s = Safety()
    s.command(4.0, 0.0)
    s.controller_alive(False, 0.01)
    s.command(7.0, 0.02)  # accepted while the token is gone (e.g. a late packet)
    s.controller_alive(True, 0.03)
    assert s.output(0.03, 10.0, 10.0)[0] == 0.0  # back, but no fresh command yet: pump off
    assert s.u_last == 7.0  # still there for a bumpless start
    s.command(5.0, 0.04)
    assert s.output(0.04, 10.0, 10.0)[0] == 5.0


def test_overflow_interlock_with_hysteresis():
    s = Safety(SafetyRules(overflow_cm=29.0, overflow_release_cm=28.0, watchdog_s=100.0))
    s.command(12.0, 0.0)
    u, ev = s.output(0.0, 10.0, 29.2)
    assert u == 0.0 and [e.kind for e in ev] == ["interlock.overflow"]
    assert s.output(1.0, 10.0, 28.5)[0] == 0.0  # between release and trip: still held
    u, ev = s.output(2.0, 10.0, 27.9)
    assert u == 12.0 and [e.kind for e in ev] == ["interlock.released"]


def test_seq_rule_accepts_recent_answers_only_and_never_goes_back():
    s = Safety(SafetyRules(watchdog_s=100.0, seq_window=3))
    assert s.check_seq(10, 10, 0.0) == (True, [])
    assert s.check_seq(10, 11, 0.1)[0]  # a duplicate of the last accepted: not older
    ok, ev = s.check_seq(9, 11, 0.2)  # within the window but older than the last accepted
    assert not ok and [e.kind for e in ev] == ["safety.stale_seq"] and "older than the last" in ev[0].message
    assert s.check_seq(13, 13, 0.3)[0]
    assert not s.check_seq(9, 20, 0.4)[0]  # k - 11: a replay
    assert not s.check_seq(21, 20, 0.5)[0]  # a future seq answers no published sample
    assert not s.check_seq(2**53, 20, 0.6)[0]
    assert s.check_seq(17, 20, 0.7)[0]  # k - 3: still a recent answer
    assert s.stale_seq == 4 and s.counters()["stale_seq"] == 4
    assert s.rejected == 0  # ignored, not a rejection: the command in force stays


def test_ignored_seq_keeps_the_command_in_force_and_does_not_feed_the_watchdog():
    s = Safety(SafetyRules(watchdog_s=0.3, seq_window=3))
    assert s.check_seq(5, 5, 0.0)[0]
    s.command(6.0, 0.0)
    for i in range(5):  # stale commands while the loop goes on
        ok, _ = s.check_seq(0, 5 + i, 0.1 * i)
        assert not ok
    assert s.output(0.2, 10.0, 10.0)[0] == 6.0
    u, ev = s.output(0.5, 10.0, 10.0)  # nothing fresh came: the watchdog trips all the same
    assert u == 0.0 and "watchdog.stale" in [e.kind for e in ev]


def test_a_flood_of_stale_commands_gives_one_event_per_interval_with_the_count():
    s = Safety(SafetyRules(watchdog_s=100.0, seq_window=3, event_interval_s=1.0))
    events = []
    for i in range(3000):  # 3000 stale commands over 2.999 s
        now = i * 0.001
        events += s.check_seq(0, 100, now)[1]
        if i % 100 == 0:
            events += s.output(now, 10.0, 10.0)[1]
    events += s.output(3.5, 10.0, 10.0)[1]  # the rest is reported once the interval is over
    assert [e.kind for e in events] == ["safety.stale_seq"] * 4
    assert sum(e.data["ignored"] for e in events) == 3000 and events[-1].data["stale_seq"] == 3000
    assert s.output(10.0, 10.0, 10.0)[1] == []  # nothing pending: nothing more


def test_bad_rules_named():
    with pytest.raises(ValueError, match="overflow_release_cm"):
        Safety(SafetyRules(overflow_cm=20.0, overflow_release_cm=25.0))


# -- the plant agent, realtime, real processes ---------------------------------------------------


class Lab:
    """`twotank run` in the background, with a router port we know, and a session of our own."""

    def __init__(self, tmp: Path, *sets: str):
        self.port = free_port()
        self.out = tmp / "out"
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out", str(self.out),
             "--no-progress", "--set", f'router.listen=["tcp/127.0.0.1:{self.port}"]', *[a for s in sets for a in ("--set", s)]],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.session = open_session(ZenohConfig(), connect=[f"tcp/127.0.0.1:{self.port}"], connect_timeout_ms=20000)
        self.levels: list = []
        self.events: list = []
        dl, de = Decoder(Stream.LEVELS), Decoder(Stream.EVENTS)
        self.subs = [
            self.session.declare_subscriber(keys.stream("nominal", Stream.LEVELS),
                                            lambda s: self.levels.append(dl.decode(s.payload.to_bytes()))),
            self.session.declare_subscriber(keys.stream("nominal", Stream.EVENTS),
                                            lambda s: self.events.append(de.decode(s.payload.to_bytes()))),
        ]

    def wait_seq(self, seq: int, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not (self.levels and self.levels[-1].seq >= seq):
            assert self.proc.poll() is None, self.proc.communicate()[1]
            assert time.monotonic() < deadline, "the plant does not publish"
            time.sleep(0.01)

    def finish(self, timeout_s: float = 60.0):
        try:
            _, err = self.proc.communicate(timeout=timeout_s)
        finally:
            self.close()
        return self.proc.returncode, err

    def close(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.communicate(timeout=30)
        if not self.session.is_closed():
            self.session.close()  # undeclares the subscribers


REALTIME = ("mode=realtime", 'rigs.0.agents.controller.law="constant"', "rigs.0.agents.controller.gains.u_v=6.0")
#: The router open to any client's puts (router.own_keys = false): the tests that put as a stranger
#: through it check the agents' own defences, which hold where no router of the run's keeps
#: strangers off its keys (a router someone else runs, across hosts); tests/test_fuzz_lab.py has
#: the default router drop them.
OPEN = "router.own_keys=false"


def test_garbage_and_nan_on_pump_are_rejected_counted_and_survived(tmp_path):
    # four puts within a millisecond: the plant's own checks, with the router's rate limit off
    lab = Lab(tmp_path, *REALTIME, "duration_s=3", "router.pump_rate_limit_hz=0", OPEN)
    try:
        lab.wait_seq(5)
        key = keys.stream("nominal", Stream.PUMP)
        lab.session.put(key, b"\xc1garbage, not msgpack")
        lab.session.put(key, encode(Pump(t=0.5, seq=5, u=float("nan"))))
        lab.session.put(key, encode(Pump(t=0.5, seq=5, u=float("inf"))))
        lab.session.put(key, msgspec.msgpack.encode({"type": "Pump", "t": 0.5}))  # fields missing
        rc, err = lab.finish()
    finally:
        lab.close()
    assert rc == 0, err
    rejected = [e for e in lab.events if e.kind == "safety.rejected"]
    assert len(rejected) == 4 and rejected[-1].data["rejected"] == 4
    assert any("not a finite" in e.message or "nan" in e.message.lower() or "Expected" in e.message for e in rejected)
    end = [json.loads(x) for x in (lab.out / "events.jsonl").read_text().splitlines() if '"run.end"' in x]
    assert end and end[0]["data"]["rejected"] == 4
    assert lab.levels[-1].seq == 30  # the plant ran to the end
    assert max(lv.u_applied for lv in lab.levels) == 6.0  # and commands were applied around the garbage


def _pid_of(cmd_part: str, also: str) -> int:
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if cmd_part in cmd and also in cmd:
                return int(d.name)
    raise AssertionError(f"no process with {cmd_part!r} and {also!r}")


def test_kill_9_controller_stops_pump_within_3_periods_and_is_reported(tmp_path):
    lab = Lab(tmp_path, *REALTIME, "duration_s=30")
    try:
        lab.wait_seq(15)
        pid = _pid_of("agent controller", f"router.listen=[\"tcp/127.0.0.1:{lab.port}\"]")
        seq_at_kill = lab.levels[-1].seq
        os.kill(pid, signal.SIGKILL)
        time.sleep(1.0)
        rc, err = lab.finish()
    finally:
        lab.close()
    assert rc != 0
    assert "nominal/controller" in err and ("went away" in err or "died" in err)
    after = [lv for lv in lab.levels if lv.seq > seq_at_kill + 3]
    assert after, "no sample after the kill"
    assert all(lv.u_applied == 0.0 for lv in after)
    before = [lv for lv in lab.levels if 2 <= lv.seq <= seq_at_kill]
    assert before and all(lv.u_applied == 6.0 for lv in before)
    kinds = {e.kind for e in lab.events if e.source == "plant"}
    assert kinds & {"watchdog.controller_lost", "watchdog.stale"}
    # no orphan: every agent of this lab is gone
    time.sleep(0.5)
    with pytest.raises(AssertionError):
        _pid_of("agents.apps.cli agent", f"router.listen=[\"tcp/127.0.0.1:{lab.port}\"]")
