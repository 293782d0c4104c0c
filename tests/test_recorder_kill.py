"""kill -9 of the recorder mid-run (realtime, real processes on 127.0.0.1), then `twotank export
RUN_DIR --rrd OUT --mcap OUT`: a valid .rrd (`rerun rrd verify`) and a complete, indexed .mcap
(what an indexed reader needs: summary, statistics) holding every sample up to the last flush.
The seconds and bytes lost are measured in bench/bench_recorder.py (--kill9)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest
from mcap.reader import make_reader

from agents.shells.recorder import archive
from agents.shells.recorder.recover import mcap_complete, rrd_complete
from labnet import REPO, Observer, RigProcs, wait_for
from twotank_msgs import Decoder, keys
from twotank_msgs.keys import Stream

RIG = "nominal"
#: Two recorders on the rig, both from sample 0 (the plant waits for both): ``recorder`` is killed
#: with SIGKILL (test_kill9...), ``recorder2`` then stopped with SIGTERM (test_sigterm...). One
#: rig for the two, not one each: its start-up was most of each test's wall clock.
AGENTS = {"plant": "plant", "controller": "controller", "scheduler": "scheduler", "recorder": "recorder",
          "recorder2": "recorder"}
OVERRIDES = ["mode=realtime", "duration_s=300", "lockstep.window=20", 'rigs.0.agents.recorder2={kind="recorder"}',
             'rigs.0.agents.plant.wait_for=["controller", "scheduler", "recorder", "recorder2"]']


class Recorders(NamedTuple):
    lab: RigProcs
    obs: Observer
    killed: Path   #: recorder's directory: killed.rrd, killed.mcap, cut short
    stopped: Path  #: recorder2's: stopped.rrd, stopped.mcap, finished
    k_kill: int    #: the last sample seen on the bus when recorder was killed


@pytest.fixture(scope="module")
def recorders(tmp_path_factory) -> Recorders:
    tmp = tmp_path_factory.mktemp("recorder-kill")
    killed, stopped = tmp / "killed-run", tmp / "stopped-run"
    lab = RigProcs(REPO / "deploy" / "paper-nominal.toml", RIG, AGENTS, OVERRIDES, tmp)
    lab.start_router()
    obs = Observer(lab.endpoint, RIG, token=True)
    lab.extra = {"plant": ["--wait-for", Observer.NAME], "recorder": ["--out", str(killed), "--run", "killed"],
                 "recorder2": ["--out", str(stopped), "--run", "stopped"]}
    try:
        for name in AGENTS:
            lab.start(name)
        assert wait_for(lambda: last_seq(obs) >= 20, timeout_s=90), {n: lab.log(n)[-1500:] for n in AGENTS}
        # Then until recorder's archive on disk (what its flushes wrote, read as the recovery reads
        # it) holds those samples too, two flushes or so, not a fixed 1 s of samples + 1.5 s more: it
        # is flushed every second (flush_s), so within 5 s even on a loaded machine.
        assert wait_for(lambda: flushed_levels(killed / "killed.mcap") >= 20, timeout_s=5, period_s=0.1), \
            (flushed_levels(killed / "killed.mcap"), lab.log("recorder")[-1500:])
        k_kill = last_seq(obs)
        lab.kill9("recorder")
        lab.procs["recorder2"].send_signal(signal.SIGTERM)
        assert lab.procs["recorder2"].wait(60) == 0, lab.log("recorder2")[-1500:]
        assert wait_for(lambda: any(ev.kind == "recorder.finished" for ev, _ in obs.decoded(Stream.EVENTS)),
                        timeout_s=10)
    finally:
        obs.close()
        lab.stop_all()
    return Recorders(lab, obs, killed, stopped, k_kill)


def last_seq(obs) -> int:
    lv = obs.decoded(Stream.LEVELS)
    return lv[-1][0].seq if lv else -1


def flushed_levels(mcap) -> int:
    """The last levels seq in an archive still being written, as far as its flushes go (-1: none)."""
    if not mcap.exists():
        return -1
    dec, key, last = Decoder(Stream.LEVELS), keys.stream(RIG, Stream.LEVELS), -1
    try:
        for r in archive.iter_records(mcap):
            if r.key == key:
                last = max(last, dec.decode(r.data).seq)
    except Exception:  # a chunk half written as we read: the next look sees it whole
        pass
    return last


def test_kill9_recorder_then_export_rebuilds_valid_rrd_and_mcap(recorders, tmp_path, env):
    out, k_kill = recorders.killed, recorders.k_kill
    assert not mcap_complete(out / "killed.mcap")  # cut short: what the recovery is for
    assert not rrd_complete(out / "killed.rrd")
    cut = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", str(out), "--rrd", str(tmp_path / "r.rrd"),
                          "--mcap", str(tmp_path / "r.mcap")], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=120)
    assert cut.returncode == 0, cut.stderr
    assert "cut short" in cut.stdout
    assert mcap_complete(tmp_path / "r.mcap") and rrd_complete(tmp_path / "r.rrd")
    verify = subprocess.run(["rerun", "rrd", "verify", str(tmp_path / "r.rrd")], capture_output=True, text=True,
                            timeout=120, env=env)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    with open(tmp_path / "r.mcap", "rb") as f:  # the indexed reader: summary, statistics, chunk indexes
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        n_indexed = sum(1 for _ in reader.iter_messages())
    recs = archive.read(tmp_path / "r.mcap")
    assert recs.complete and len(recs.records) == n_indexed == summary.statistics.message_count
    assert recs.metadata["run"] == "killed"
    # Every record of the cut archive, in order, and its levels a contiguous run of samples from 0.
    assert [r[:4] for r in recs.records] == [r[:4] for r in archive.read(out / "killed.mcap").records]
    dec, key = Decoder(Stream.LEVELS), keys.stream(RIG, Stream.LEVELS)
    seqs = [dec.decode(r.data).seq for r in recs.records if r.key == key]
    assert seqs and seqs == list(range(seqs[-1] + 1))
    print(f"kill -9 of the recorder at sample {k_kill}: recovered samples 0..{seqs[-1]} "
          f"({(k_kill - seqs[-1]) * 0.1:.1f} s of samples behind the kill)")
    # An .rrd alone (its archive gone) is repaired too, cut at its last whole frame.
    os.remove(out / "killed.mcap")
    alone = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", str(out / "killed.rrd"),
                            "--rrd", str(tmp_path / "alone.rrd")], cwd=REPO, env=env, capture_output=True,
                           text=True, timeout=120)
    assert alone.returncode == 0, alone.stderr
    assert subprocess.run(["rerun", "rrd", "verify", str(tmp_path / "alone.rrd")], capture_output=True,
                          timeout=120, env=env).returncode == 0
    no_mcap = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", str(out / "killed.rrd"),
                              "--mcap", str(tmp_path / "x.mcap")], cwd=REPO, env=env, capture_output=True,
                             text=True, timeout=60)
    assert no_mcap.returncode == 2 and "raw bus" in no_mcap.stderr


def test_sigterm_recorder_finishes_with_footers_and_says_so(recorders):
    """A stopped recorder has written everything as it came: closing costs the footers only, and it
    publishes recorder.finished naming both files complete (what the launcher waits for)."""
    lab, obs, out = recorders.lab, recorders.obs, recorders.stopped
    fin = next(ev for ev, _ in obs.decoded(Stream.EVENTS) if ev.kind == "recorder.finished")
    assert fin.severity == "info" and fin.data["rrd_complete"] and fin.data["mcap_complete"]
    assert fin.data["messages"] > 0 and fin.data["dropped"] == 0
    assert mcap_complete(out / "stopped.mcap") and rrd_complete(out / "stopped.rrd")
    assert fin.source == "recorder2" and "footers written in" in lab.log("recorder2")


def test_a_recorder_on_another_rig_gets_this_rigs_reference_from_t0(tmp_path, env):
    """The demo's layout: the recorder lives on rig ntsmc and records every rig. Rig bc's agents
    start first (realtime); the recorder a few seconds later. bc's plant and scheduler wait for that
    recorder too, so the recording has bc's levels and reference from sample 0."""
    from agents.shells.recorder.rrd import read_series

    deploy = REPO / "deploy" / "paper-demo.toml"
    sets = ["mode=realtime", "duration_s=300"]
    bc = {"plant": "plant", "controller": "controller", "scheduler": "scheduler", "metrics": "metrics"}
    lab = RigProcs(deploy, "bc", bc, sets, tmp_path)
    lab.start_router()
    obs = Observer(lab.endpoint, "bc")
    out = tmp_path / "run"
    try:
        for name in bc:
            lab.start(name)
        # bc's agents are up (their tokens); its plant waits for the recorder of rig ntsmc
        assert wait_for(lambda: set(bc) <= {a for a, up, _ in list(obs.alive_log) if up}, timeout_s=60), \
            {n: lab.log(n)[-1500:] for n in bc}
        lab.rig, lab.agents = "ntsmc", {"recorder": "recorder"}
        lab.extra = {"recorder": ["--out", str(out), "--run", "late"]}
        lab.start("recorder")
        assert wait_for(lambda: (out / "late.mcap").exists(), timeout_s=60), lab.log("recorder")[-2000:]
        k = last_seq(obs)
        assert wait_for(lambda: last_seq(obs) >= max(k, 0) + 20, timeout_s=60), lab.log("plant")[-2000:]
        lab.procs["recorder"].send_signal(signal.SIGTERM)
        assert lab.procs["recorder"].wait(60) == 0
    finally:
        obs.close()
        lab.stop_all()
    ref = read_series(out / "late.rrd", "/bc/reference/r")
    lv = read_series(out / "late.rrd", "/bc/levels/h1")
    assert len(lv["seq"]) > 10 and lv["seq"][0] == 0, lv["seq"][:5]
    assert len(ref["seq"]) and ref["seq"][0] == 0, ref["seq"][:5]
