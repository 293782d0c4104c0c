"""Unit tests of the runtime's in-process pieces (no Zenoh session): ParamStore, Agent.get."""

from __future__ import annotations

import pytest

from agents.runtime.agent import ParamStore
from agents.runtime.deploy import SafetyLimits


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
