"""Unit tests of the runtime's in-process pieces (no Zenoh session): ParamStore, Agent.get."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.runtime.agent import ParamStore
from agents.runtime.config import ConfigError
from agents.runtime.deploy import SafetyLimits, load_deploy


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
