"""Unit tests of the runtime's pieces: ParamStore, safety limits at load time, draining batched
subscribers (one real Zenoh peer session on 127.0.0.1)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

from agents.apps.launcher import free_port
from agents.bus.agent import Inbox, ParamStore, drain_batched
from agents.core.config import ConfigError
from agents.bus.deploy import SafetyLimits, ZenohConfig, load_deploy
from agents.bus.session import open_session
from twotank_msgs import keys
from twotank_msgs.keys import Stream


def test_two_sets_before_take_both_hold():
    store = ParamStore(SafetyLimits())
    store.offer({"u_max_v": 10.0})
    store.offer({"watchdog_periods": 5.0})
    first, ch1 = store.take()
    assert ch1 == {"u_max_v": 10.0} and first.u_max_v == 10.0 and first.watchdog_periods == 3.0
    second, ch2 = store.take()
    assert ch2 == {"watchdog_periods": 5.0}
    assert store.current.u_max_v == 10.0 and store.current.watchdog_periods == 5.0
    assert store.take() is None


def test_refused_set_changes_nothing_queued():
    store = ParamStore(SafetyLimits())
    store.offer({"u_max_v": 10.0})
    with pytest.raises(ValueError, match="nope"):
        store.offer({"nope": 1})
    store.take()
    assert store.current.u_max_v == 10.0 and store.take() is None


ROOT = Path(__file__).resolve().parent.parent
NOMINAL = ROOT / "deploy" / "paper-nominal.toml"


@pytest.mark.parametrize("override, field", [
    ("safety.u_max_v=13", "u_max_v"),             # above the pump's 12 V rating
    ("safety.overflow_cm=31", "overflow_cm"),     # above any tank
    ("safety.watchdog_periods=101", "watchdog_periods"),
])
def test_safety_limit_out_of_range_is_a_config_error_naming_it(override, field):
    with pytest.raises(ConfigError, match=field):
        load_deploy(NOMINAL, [override])


def test_overflow_at_or_above_the_tank_brim_is_a_config_error():
    # h_max_cm of the scenario's plant lowered to 25 cm: overflow_cm = 29 could never trip
    with pytest.raises(ConfigError, match=r"overflow_cm.*h_max_cm"):
        load_deploy(NOMINAL, ["plant.h_max_cm=25"])
    assert load_deploy(NOMINAL).deploy.safety.overflow_cm == 29.0  # the shipped file is fine


def test_draining_batched_subscribers_leaves_what_does_not_fit_in_the_fifo():
    port = free_port()
    session = open_session(ZenohConfig(mode="peer"), listen=[f"tcp/127.0.0.1:{port}"], connect=[])
    try:
        key = keys.stream("unit", Stream.LEVELS)
        sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(100))
        pub = session.declare_publisher(key)
        for i in range(5):
            pub.put(bytes([i]))
        inbox = Inbox(capacity=3)
        got: list[bytes] = []
        deadline = time.monotonic() + 10.0  # local delivery is quick; this only bounds a failure
        while len(got) < 5 and time.monotonic() < deadline:
            drain_batched([("levels", sub)], inbox)
            assert inbox.pending() <= 3 and inbox.dropped == 0
            item = inbox.get_nowait()
            if item is None:
                time.sleep(0.01)
            else:
                got.append(item[1])
        assert got == [bytes([i]) for i in range(5)] and inbox.dropped == 0
        pub.undeclare()
        sub.undeclare()
    finally:
        session.close()


def test_unknown_wait_for_name_is_a_config_error_naming_it(tmp_path):
    text = NOMINAL.read_text()
    assert "[rigs.agents.plant]" in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[rigs.agents.plant]", '[rigs.agents.plant]\nwait_for = ["controler", "launcher"]', 1)
                   .replace('scenario = "paper-nominal"', f'scenario = "{ROOT}/deploy/scenarios/paper-nominal.toml"', 1))
    with pytest.raises(ConfigError, match=r"wait_for: 'controler'"):
        load_deploy(bad)
    bad.write_text(bad.read_text().replace('"controler", ', ""))
    assert load_deploy(bad).agents  # "launcher" is a known name
