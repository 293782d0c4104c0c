"""The shells' pairing by seq (agents/core/pairing.py): "on levels k with reference k", in the
lead's order, waiting a bounded time for the others (a fake clock: the kernel is pure)."""

from __future__ import annotations

from types import SimpleNamespace as M

from agents.core.pairing import LeadJoin, SeqJoin


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_leads_are_answered_in_order_once_their_others_are_in():
    clock, got = Clock(), []
    j = LeadJoin(["reference"], lambda lv, r: got.append((lv.seq, r.r)), wait_s=1.0, clock=clock)
    j.add("reference", M(seq=0, r=10.0))  # references come ahead
    j.lead(M(seq=0))
    j.lead(M(seq=1))
    j.lead(M(seq=2))
    j.add("reference", M(seq=2, r=12.0))
    j.flush()
    assert got == [(0, 10.0)]  # 2 has its reference, but 1 is answered first
    assert j.wait(5.0) == 1.0
    j.add("reference", M(seq=1, r=11.0))
    j.flush()
    assert got == [(0, 10.0), (1, 11.0), (2, 12.0)]
    assert j.wait(5.0) == 5.0 and len(j.join) == 0  # nothing queued, nothing kept


def test_a_lead_whose_wait_is_over_goes_to_on_missing():
    clock, got, missing = Clock(), [], []

    def on_missing(lv, found):
        missing.append((lv.seq, found))
        return (M(seq=-1, r=99.0),) if lv.seq == 1 else None  # hold a value for 1, skip 0

    j = LeadJoin(["reference"], lambda lv, r: got.append((lv.seq, r.r)), wait_s=0.5, on_missing=on_missing,
                 clock=clock)
    j.lead(M(seq=0))
    clock.t = 0.2
    j.lead(M(seq=1))
    j.flush()
    assert got == [] and missing == [] and abs(j.wait(9.0) - 0.3) < 1e-12
    clock.t = 0.6  # 0's wait is over, 1's not
    j.flush()
    assert missing == [(0, (None,))] and got == []
    clock.t = 0.8
    j.flush()
    assert missing == [(0, (None,)), (1, (None,))] and got == [(1, 99.0)]
    assert j.wait(9.0) == 9.0


def test_several_others_and_a_partial_set_is_consumed_when_dropped():
    clock, got = Clock(), []
    j = LeadJoin(["pump", "disturbance"], lambda lv, p, d: got.append((lv.seq, p.u, d.q)), wait_s=0.1, clock=clock)
    j.add("pump", M(seq=0, u=1.0))
    j.lead(M(seq=0))
    j.flush()
    assert got == []
    clock.t = 1.0
    j.flush()  # dropped (no on_missing): its pump is gone too
    assert got == [] and len(j.join) == 0
    j.add("pump", M(seq=1, u=2.0))
    j.add("disturbance", M(seq=1, q=3.0))
    j.lead(M(seq=1))
    j.flush()
    assert got == [(1, 2.0, 3.0)]


def test_seqjoin_floor_first_common_and_halving():
    j = SeqJoin(("levels", "reference"), limit=None)
    for s in range(5, 10):
        j.add("levels", s, s)
    for s in range(7, 12):
        j.add("reference", s, s)
    assert j.first_common() == 7
    j.done(7)
    assert not j.add("levels", 6, 6) and j.floor == 8
    assert sorted(j.buffers["levels"]) == [8, 9] and sorted(j.buffers["reference"]) == [8, 9, 10, 11]
    j.forget_oldest_half()
    assert sorted(j.buffers["levels"]) == [9] and sorted(j.buffers["reference"]) == [10, 11]
    capped = SeqJoin(("a",), limit=4)
    for s in range(5):
        capped.add("a", s, s)
    assert sorted(capped.buffers["a"]) == [2, 3, 4]
