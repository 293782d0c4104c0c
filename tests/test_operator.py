"""The operator console (``twotank operator``): the plan and its countdown, marks as events on the
rig's own ``operator`` key, a scripted console against a real realtime run, the marks in the
recording."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from mcap.reader import make_reader

from agents.apps.operator import Console, instruction, parse_script, plan_of
from agents.loop.scenario import load_scenario
from nominal_realtime import OPERATOR, nominal_run
from twotank_msgs.codec import Decoder, encode
from twotank_msgs.messages import Event, Levels

ROOT = Path(__file__).resolve().parents[1]


def test_plan_instructions_come_from_the_scenario():
    plan = plan_of(load_scenario("experiment-external", []))
    assert [(p.index, p.kind, p.start_s, p.end_s) for p in plan] == [
        (0, "inflow", 150.0, 155.0), (1, "inflow", 500.0, 505.0), (2, "inflow", 800.0, 805.0)]
    assert plan[0].what == "pour 250 cm³ into tank 2 over 5 s"
    par = plan_of(load_scenario("experiment-parametric", []))
    assert par[0].kind == "outlet" and par[0].what == "close tank 1's outlet for 20 s"


def test_console_marks_the_next_disturbance_and_shows_the_countdown():
    con = Console("r1", "ana", plan_of(load_scenario("experiment-external", [])))
    assert con.mark("start", 1.0) is None  # no sample seen yet: nothing to stamp a mark with
    con.on_levels(Levels(t=140.0, seq=1400, h1=10.0, h2=12.0))
    assert any("10.0 s" in ln and "pour 250" in ln for ln in con.frame())  # 150 - 140 s to go
    assert con.mark("end", 2.0) is None  # nothing started: no end to mark
    ev = con.mark("start", 1700000000.5)
    assert ev.kind == "operator.start" and ev.source == "ana" and (ev.t, ev.seq) == (140.0, 1400)
    assert ev.data == {"index": 0, "kind": "inflow", "scheduled_s": 150.0, "wall_time": 1700000000.5,
                       "operator": "ana"}
    assert "(-10.0 s)" in ev.message  # 10 s early, and it says so
    # The mark survives the wire (the rig's operator key carries Event messages).
    back = Decoder("operator").decode(encode(ev))
    assert back == ev
    con.on_levels(Levels(t=156.0, seq=1560, h1=10.1, h2=12.5))
    end = con.mark("end", 1700000016.0)
    assert end.kind == "operator.end" and end.data["index"] == 0 and end.data["scheduled_s"] == 155.0
    assert con.next_to("start").index == 1 and con.next_to("end") is None
    # Another console's mark seen on the bus is shown too.
    con.on_mark(Event(t=501.0, seq=5010, source="ben", kind="operator.start", data={"index": 1}))
    assert con.plan[1].marked_start == 501.0
    con.on_mark(Event(t=1.0, seq=10, source="x", kind="operator.start", data={"index": 99}))  # ignored


def test_script_parsing_names_the_bad_item():
    assert parse_script("end@155, start@150") == [(150.0, "start"), (155.0, "end")]
    for bad in ("stop@1", "start@", "start@-3", "start@nan"):
        with pytest.raises(ValueError, match=re.escape(repr(bad.strip()))):
            parse_script(bad)


def test_instruction_of_other_disturbances():
    from agents.loop.scenario import Inflow, Outlet

    assert instruction(Outlet(t_start_s=1.0, t_end_s=3.0, scale=0.5)) == "set tank 1's outlet to 50 % of its area for 2 s"
    assert instruction(Inflow(t_start_s=0.0, t_end_s=4.0, q_cm3_s=-10.0)) == "draw 40 cm³ out of tank 2 over 4 s"


def test_scripted_console_marks_a_realtime_run_and_the_recording_has_the_marks(tmp_path_factory):
    """The console of tests/nominal_realtime.py's realtime run: ``--script start@3.5,end@5.0``
    against the scenario's one disturbance (scheduled 2.0-3.0 s)."""
    r = nominal_run(tmp_path_factory)
    assert r.con_rc == 0, r.con_err
    assert r.rc == 0, r.log
    out = r.con_out
    last = out[out.rindex("twotank operator   rig"):]  # the last frame
    assert "(run ended)" in last and "nothing left to mark" in last
    row = next(ln for ln in last.splitlines() if ln.strip().startswith("0 "))
    got = [float(x) for x in re.findall(r"(\d+\.\d) s", row)[-2:]]
    assert 3.5 <= got[0] < 3.9 and 5.0 <= got[1] < 5.4, row  # marked when the script said, to a sample or so
    # In the recorder's archive, on the operator key, with experiment and wall time.
    dec, marks = Decoder("operator"), []
    with open(next(r.out.glob("*.mcap")), "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages():
            if ch.topic == "twotank/nominal/operator":
                marks.append(dec.decode(m.data))
    assert [m.kind for m in marks] == ["operator.start", "operator.end"]
    assert all(m.source == OPERATOR and m.data["index"] == 0 and r.started < m.data["wall_time"] < r.ended for m in marks)


def test_disturbances_the_rig_applies_are_shown_as_such_and_need_no_marks():
    """The bridge's serial.connected names the outputs it applies: an outlet closure becomes the
    rig's (its valve), the pours stay the operator's when the rig has no inflow output; a board
    without outputs (protocol 1) gives them all back to the operator."""
    from agents.loop.scenario import Inflow, Outlet, load_scenario as load

    scen = load("experiment-parametric", [])
    scen = type(scen)(**{**{f: getattr(scen, f) for f in scen.__struct_fields__},
                         "disturbances": [Outlet(t_start_s=150.0, t_end_s=170.0, scale=0.0),
                                          Inflow(t_start_s=500.0, t_end_s=505.0, q_cm3_s=50.0)]})
    con = Console("r1", "ana", plan_of(scen))
    con.on_levels(Levels(t=140.0, seq=1400, h1=10.0, h2=12.0))
    con.on_rig(Event(t=0.0, seq=0, source="plant", kind="serial.connected", data={"outputs": "outlet1_valve"}))
    assert [p.by for p in con.plan] == ["outlet1_valve", None]
    assert any("by the rig (outlet1_valve): close tank 1's outlet" in ln for ln in con.frame())
    ev = con.mark("start", 1.0)
    assert ev.data["index"] == 1  # the key marks the pour, the valve is the rig's
    con.on_rig(Event(t=0.0, seq=0, source="plant", kind="serial.connected", data={"outputs": ""}))
    assert [p.by for p in con.plan] == [None, None] and con.next_to("start").index == 0
    con.on_output(Event(t=150.1, seq=1501, source="plant", kind="output.on",
                        data={"output": "outlet1_valve", "on": True, "index": 0}))
    assert con.plan[0].marked_start == 150.1 and con.plan[0].marked_end is None  # when the rig really did it
