"""Issue 31, 18: the run's clock follows the plant's own samples. Real processes on 127.0.0.1, a
plain zenoh client as the stranger, on a router that lets it put (``twotank router`` alone, or
``twotank run`` with ``router.own_keys = false``; with the default router its puts never arrive,
tests/test_fuzz_lab.py):

- the scheduler keeps refilling the plant's window after one levels far ahead of the plant (it
  stopped for good: references missing in realtime, a lock-step run slowed to a sample per 2 s);
- the launcher's progress takes no levels that cannot be the plant's (a seq past the run's end, a
  t that is not seq·Ts, a voltage no pump applies) and a garbage flood on levels hides none of the
  plant's samples (at 100/s it stalled the progress while the plant ran on).
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
from agents.bus.deploy import ZenohConfig
from agents.bus.session import open_session
from labnet import REPO, RigProcs, wait_for
from test_agents_safety import OPEN, REALTIME, Lab
from twotank_msgs import encode, keys
from twotank_msgs.codec import Decoder
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Levels

RIG = "nominal"
WINDOW = 20


def test_one_levels_far_ahead_does_not_stop_the_scheduler_refilling(tmp_path):
    lab = RigProcs(REPO / "deploy" / "paper-nominal.toml", RIG, {"scheduler": "scheduler"},
                   ["mode=realtime", "duration_s=100", f"lockstep.window={WINDOW}", "rigs.0.agents.plant.wait_for=[]"],
                   tmp_path)
    lab.start_router()
    s = open_session(ZenohConfig(), connect=[lab.endpoint], connect_timeout_ms=30000)
    refs: set[int] = set()
    lock = threading.Lock()
    dec = Decoder(Stream.REFERENCE)

    def on_ref(smp):
        with lock:
            refs.add(dec.decode(smp.payload.to_bytes()).seq)

    sub = s.declare_subscriber(keys.stream(RIG, Stream.REFERENCE), on_ref)
    token = s.liveliness().declare_token(keys.alive(RIG, "plant"))  # the first window waits for the plant
    lv = s.declare_publisher(keys.stream(RIG, Stream.LEVELS))
    try:
        lab.start("scheduler")
        assert wait_for(lambda: len(refs) >= WINDOW + 1, timeout_s=60), lab.log("scheduler")[-2000:]
        for k in range(6):
            lv.put(encode(Levels(t=k * 0.1, seq=k, h1=5.0, h2=5.0)))
            time.sleep(0.01)
        lv.put(encode(Levels(t=99.0, seq=990, h1=5.0, h2=5.0)))  # a stranger's: far ahead, plausible
        for k in range(6, 61):
            lv.put(encode(Levels(t=k * 0.1, seq=k, h1=5.0, h2=5.0)))
            time.sleep(0.01)
        assert wait_for(lambda: set(range(61 + WINDOW // 2)) <= refs, timeout_s=10), \
            f"references stop at {max(r for r in refs if r < 900)}: {lab.log('scheduler')[-2000:]}"
        assert lab.alive("scheduler")
    finally:
        token.undeclare()
        sub.undeclare()
        s.close()
        lab.stop_all()


def test_garbage_and_impossible_levels_neither_stall_nor_end_the_run(tmp_path):
    """`twotank run` (realtime, router open to strangers): levels garbage at 100/s and levels that
    cannot be the plant's (seq past the end, t not seq·Ts, u = -50 V) for 3 s: the run reaches its
    last sample, completed, and its trace holds none of them."""
    lab = Lab(tmp_path, *REALTIME, "duration_s=8", OPEN)
    sent = 0
    try:
        lab.wait_seq(5)
        pub = lab.session.declare_publisher(keys.stream(RIG, Stream.LEVELS))
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:
            k = lab.levels[-1].seq
            pub.put(b"\xc1 not msgpack")
            pub.put(encode(Levels(t=8.0, seq=81, h1=99.0, h2=1.0)))  # past the run's last sample (80)
            pub.put(encode(Levels(t=0.0, seq=80, h1=99.0, h2=1.0)))  # t is not seq x Ts
            pub.put(encode(Levels(t=(k + 1) * 0.1, seq=k + 1, h1=99.0, h2=1.0, u_applied=-50.0)))  # no pump applies -50 V
            sent += 4
            time.sleep(0.01)
        rc, err = lab.finish(timeout_s=60)
    finally:
        lab.close()
    assert rc == 0, err
    summary = json.loads((lab.out / "summary.json").read_text())
    assert summary["status"] == "completed", summary["status"]
    cap = summary["captured"][RIG]
    assert cap["complete_span"] == 80 and cap["not_the_plant"] > 0, cap
    tr = np.load(lab.out / f"{RIG}.npz")
    assert len(tr["h1_cm"]) == 81 and np.isfinite(tr["h1_cm"]).all() and tr["h1_cm"].max() < 30.0
    assert tr["u_applied_v"].min() >= 0.0 and set(tr["u_applied_v"][2:]) == {6.0}
    assert np.allclose(tr["t_s"], np.arange(81) * 0.1)
    print(f"{sent} bad levels puts; the trace: {cap}")
