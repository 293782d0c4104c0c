"""Issue 31, 1 and 20: the recorder keeps what belongs to the run, drops and counts the rest, and its
files stay bounded whatever arrives (agents/shells/recorder/intake.py).

- the kernel: the run's rigs only, messages that decode as their key's stream, from its owner as
  far as the message says, within the key's budget; each refusal counted by reason;
- the recorder agent (a real process, on a router that lets a stranger put: ``twotank router``
  alone): a stranger's flood of new rig names, of new controller internals, of garbage and of
  oversized events never reaches the layout nor the files (2 s of new rig names left it writing
  600 s later, 5.7 GB of .rrd without a footer); the .rrd verifies and holds the run's rig only.
"""

from __future__ import annotations

import functools
import random
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import zenoh
from mcap.reader import make_reader

from agents.bus.deploy import ZenohConfig
from agents.bus.session import open_session
from agents.shells.recorder import archive
from agents.shells.recorder.intake import OPERATOR_MAX, PER_SAMPLE, SLACK, Intake
from agents.shells.recorder.mapping import MAX_INTERNALS
from labnet import REPO, RigProcs, wait_for
from twotank_msgs import encode, keys
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Controller, Event, Levels, Pump

RIG = "nominal"
RERUN = Path(sys.executable).parent / "rerun"


def intake(n: int = 100) -> Intake:
    return Intake({RIG: (n, 0.1, {"plant", "controller", "scheduler", "recorder"}, "controller")})


def test_intake_keeps_the_runs_own_and_counts_the_rest_by_reason():
    it = intake()
    lv = keys.stream(RIG, Stream.LEVELS)
    assert it.admit(lv, encode(Levels(t=0.5, seq=5, h1=5.0, h2=5.0, u_applied=6.0))).seq == 5
    assert it.admit(keys.stream("stranger", Stream.LEVELS), encode(Levels(t=0.5, seq=5, h1=5.0, h2=5.0))) is None
    assert it.admit(lv, b"\xc1garbage") is None
    assert it.admit(lv, encode(Levels(t=0.5, seq=5, h1=5.0, h2=5.0, u_applied=-50.0))) is None  # no pump applies it
    assert it.admit(lv, encode(Levels(t=9.9, seq=5, h1=5.0, h2=5.0))) is None  # t is not seq x Ts
    pump = keys.stream(RIG, Stream.PUMP)
    assert it.admit(pump, encode(Pump(t=0.5, seq=5, u=6.0, source="controller"))) is not None
    assert it.admit(pump, encode(Pump(t=0.5, seq=5, u=12.0, source="stranger"))) is None
    ev = keys.stream(RIG, Stream.EVENTS)
    assert it.admit(ev, encode(Event(t=0.5, seq=5, source="plant", kind="x"))) is not None
    assert it.admit(ev, encode(Event(t=0.5, seq=5, source="launcher", kind="agent.restarted"))) is not None
    assert it.admit(ev, encode(Event(t=0.5, seq=5, source="ctlfake", kind="x"))) is None
    assert it.admit(ev, encode(Event(t=0.5, seq=5, source="plant", kind="x", message="x" * 20_000))) is None  # > bound
    assert it.admit(keys.alive(RIG, "plant"), b"") is None and it.admit("twotank/x", b"") is None
    assert it.admit_token(keys.alive(RIG, "plant")) and it.admit_token(keys.alive(RIG, "launcher"))
    assert not it.admit_token(keys.alive(RIG, "ctlfake")) and not it.admit_token(keys.alive("stranger", "plant"))
    assert it.rejected == {"unknown_rig": 1, "undecodable": 2, "not_the_owner": 4, "not_a_stream": 2,
                           "unknown_agent": 2}


def test_each_key_has_a_budget_that_bounds_the_files():
    it = intake(n=10)
    op = keys.stream(RIG, Stream.OPERATOR)
    mark = encode(Event(t=0.5, seq=5, source="ana", kind="operator.start", data={"index": 0}))
    assert sum(it.admit(op, mark) is not None for _ in range(OPERATOR_MAX + 50)) == OPERATOR_MAX
    ref = keys.stream(RIG, Stream.REFERENCE)
    m = msgspec.msgpack.encode({"type": "Reference", "t": 0.5, "seq": 5, "r": 5.0})
    assert sum(it.admit(ref, m) is not None for _ in range(PER_SAMPLE * 11 + SLACK + 5)) == PER_SAMPLE * 11 + SLACK
    assert it.rejected == {"over_budget": 55}


def test_a_strangers_flood_of_rig_names_internals_and_garbage_is_neither_laid_out_nor_recorded(tmp_path):
    lab = RigProcs(REPO / "deploy" / "paper-nominal.toml", RIG, {"recorder": "recorder"},
                   ["mode=realtime", "duration_s=100"], tmp_path)
    lab.extra = {"recorder": ["--out", str(tmp_path / "rec")]}
    lab.start_router()
    s = open_session(ZenohConfig(), connect=[lab.endpoint], connect_timeout_ms=30000)
    up = []
    tok = s.liveliness().declare_subscriber(keys.alive(RIG, "recorder"), lambda smp: up.append(1), history=True)
    rng = random.Random(20)
    try:
        lab.start("recorder")
        assert wait_for(lambda: up, timeout_s=90), lab.log("recorder")[-2000:]
        own = s.declare_publisher(keys.stream(RIG, Stream.LEVELS))
        for k in range(20):  # the run's own samples (as the plant puts them)
            own.put(encode(Levels(t=k * 0.1, seq=k, h1=5.0 + 0.1 * k, h2=5.0, u_applied=6.0)))
        put = functools.partial(s.put, congestion_control=zenoh.CongestionControl.BLOCK)  # every one delivered
        for i in range(300):  # new rig names, new internals, garbage, events past their bound
            put(keys.stream(f"r{i}x{rng.randrange(10**9)}", Stream.LEVELS), encode(Levels(t=0.1, seq=1, h1=5.0, h2=5.0)))
            put(keys.stream(RIG, Stream.CONTROLLER),
                encode(Controller(t=0.1, seq=1, law="bc", u=1.0, internals={f"n{i}_{j}": 1.0 for j in range(5)})))
            put(keys.stream(RIG, Stream.PUMP), rng.randbytes(rng.randint(1, 60)))
            put(keys.stream(RIG, Stream.EVENTS), encode(Event(t=0.1, seq=1, source="plant", kind="x", message="y" * 30_000)))
        time.sleep(2.0)
    finally:
        tok.undeclare()
        s.close()
        lab.stop_all()
    rrd, mcap = tmp_path / "rec" / "paper-nominal.rrd", tmp_path / "rec" / "paper-nominal.mcap"
    v = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stdout + v.stderr
    from rerun.chunk import RrdReader  # lazy: rerun's import is seconds; only this test reads an .rrd back

    reader = RrdReader(rrd)
    rigs = {c.entity_path.split("/")[1] for c in reader.stream().to_chunks() if not c.entity_path.startswith("/__")}
    assert rigs == {RIG}, sorted(rigs)[:10]
    # a run's recording holds 3 layouts (the first, one with its controller's internals, the final);
    # the layout is re-sent at a flush after a change only, and internals count MAX_INTERNALS at most
    n_blueprint = len(list(reader.blueprints()))
    assert n_blueprint <= 8, f"{n_blueprint} layouts sent: re-sent for the stranger's names"
    arch = archive.read(mcap)
    assert {r.key for r in arch.records if not r.is_liveliness} <= {keys.stream(RIG, st) for st in Stream}
    assert sum(r.key == keys.stream(RIG, Stream.LEVELS) for r in arch.records) == 20
    with open(mcap, "rb") as f:
        meta = next(m.metadata for m in make_reader(f).iter_metadata() if m.name == "twotank.recorder")
    assert int(meta["rejected.unknown_rig"]) == 300 and int(meta["rejected.undecodable"]) >= 590, meta
    assert rrd.stat().st_size < 2_000_000, rrd.stat().st_size
    log = lab.log("recorder")
    assert "Traceback" not in log
    print(f".rrd {rrd.stat().st_size} bytes, {n_blueprint} layouts; recorder: {meta}; "
          f"internals kept: at most {MAX_INTERNALS}")
