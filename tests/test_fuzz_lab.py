"""Issue 31, items 1 and 19, shortened (the long version with its figures: bench/bench_fuzz_lab.py):
a plain zenoh client fuzzes, spoofs and floods a realtime `twotank run` of deploy/paper-nominal.toml
on its default, open, loopback router, and the run's record holds only what the plant side
published and applied.

The stranger (tests/stranger.py) puts, while the run runs: the seeded hostile payloads of
tests/fuzz.py on levels, pump, reference, disturbance, operator and the levels batch key; a Levels
with the run's last seq (it ended the run early, "completed") and one with a past t (it stalled it),
each with a pump command in the controller's name; levels on 300 new rig names; 1 MiB payloads.

Then: the run completes at its last sample; its trace is the plant's samples (every h1 the one
an independent observer got from the plant, u what the constant law asked, 6 V, never 0 V nor a
stranger's 12 V: item 19), summary.json has its status; the plant saw no command but the
controller's (no rejection, no watchdog); the recording verifies and holds the run's rig only.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from agents.shells.recorder.rrd import read_series
from stranger import Stranger
from test_agents_safety import REALTIME, Lab
from twotank_msgs import keys
from twotank_msgs.keys import Stream

RIG = "nominal"
N = 120  #: duration 12 s at Ts 0.1 s
RERUN = Path(sys.executable).parent / "rerun"


@pytest.mark.realtime
def test_a_strangers_fuzz_spoofs_and_floods_leave_the_run_and_its_record_the_plants(tmp_path):
    lab = Lab(tmp_path, *REALTIME, f"duration_s={N / 10:g}")
    stranger = None
    try:
        lab.wait_seq(10)
        stranger = Stranger(f"tcp/127.0.0.1:{lab.port}", RIG)
        k = lab.levels[-1].seq
        stranger.spoof(N, N * 0.1)  # the run's last sample: it ended the run here, "completed"
        stranger.spoof(k + 1, 0.0)  # a past t: the run stalled on it
        fuzz = threading.Thread(target=stranger.fuzz, args=(1500,), kwargs={"k": k, "pace_s": 0.002}, daemon=True)
        fuzz.start()
        stranger.new_rigs(300)
        stranger.flood(keys.stream(RIG, Stream.LEVELS), b"\x00" * (1 << 20), 1.0)
        for _ in range(20):
            stranger.spoof(lab.levels[-1].seq + 1, (lab.levels[-1].seq + 1) * 0.1, h1=29.0)  # plausible ones too
        fuzz.join(timeout=30)
        rc, err = lab.finish(timeout_s=60)
    finally:
        if stranger is not None:
            stranger.close()
        lab.close()
    sent = sum(stranger.sent.values())
    assert sent > 9000, stranger.sent
    assert rc == 0, err
    summary = json.loads((lab.out / "summary.json").read_text())
    assert summary["status"] == "completed"
    cap = summary["captured"][RIG]
    assert cap["complete_span"] == N and cap["not_the_plant"] == 0 and cap["unexpected_commands"] == 0, cap
    tr = np.load(lab.out / f"{RIG}.npz")
    plant = {lv.seq: lv for lv in lab.levels}  # what the plant published, as an independent session got it
    assert sorted(plant) == list(range(N + 1))
    assert np.array_equal(tr["h1_cm"], [plant[j].h1 for j in range(N + 1)])
    assert np.array_equal(tr["t_s"], np.arange(N + 1) * 0.1)
    assert np.array_equal(tr["u_applied_v"], [plant[j + 1].u_applied for j in range(N)])
    assert set(tr["u_applied_v"][2:]) == {6.0}, tr["u_applied_v"]  # the controller's 6 V throughout: no stranger stopped the pump
    assert 0.0 <= tr["h1_cm"].min() and tr["h1_cm"].max() < 30.0
    events = [json.loads(x) for x in (lab.out / "events.jsonl").read_text().splitlines()]
    kinds = {e["kind"] for e in events if e["source"] == "plant"}
    assert not kinds & {"safety.rejected", "safety.stale_seq", "watchdog.stale", "plant.bad_message"}, kinds
    end = next(e for e in events if e["kind"] == "run.end")
    assert end["data"]["rejected"] == 0 and end["data"]["stale_seq"] == 0
    rrd = lab.out / "paper-nominal.rrd"
    v = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stdout + v.stderr
    assert np.array_equal(read_series(rrd, f"/{RIG}/levels/h1")["value"], tr["h1_cm"])
    print(f"stranger sent {sent} puts ({len(stranger.sent)} keys); the run: {cap}; plant run.end: "
          f"latency p50/p99 {end['data'].get('latency_p50_ms', 0):.2f}/{end['data'].get('latency_p99_ms', 0):.2f} ms")
