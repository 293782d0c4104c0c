"""Every way a `twotank run` ends writes summary.json and the traces, with a status, and says what
was captured (real processes on 127.0.0.1): an agent lost (kill -9 of the recorder in lock-step:
the recording is then incomplete, said loudly, and `twotank export` rebuilds it), Ctrl-C (SIGINT),
and a stall (the plant frozen by SIGSTOP in realtime), and
the trace's u is what the plant applied while a stranger sends pump commands (counted by
source, not stored as the law's output). ``--out`` is resolved against the caller's directory."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from agents.shells.recorder.recover import mcap_complete, rrd_complete
from test_agents_safety import OPEN, REALTIME, ROOT, Lab, _pid_of
from twotank_msgs import encode, keys
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Pump


def test_agent_lost_in_lockstep_writes_summary_trace_and_says_the_recording_is_incomplete(tmp_path, env):
    lab = Lab(tmp_path, "duration_s=5000")  # lock-step paper-nominal, with its recorder
    try:
        lab.wait_seq(300, timeout_s=90)
        os.kill(_pid_of("agent recorder", f"router.listen=[\"tcp/127.0.0.1:{lab.port}\"]"), signal.SIGKILL)
        rc, err = lab.finish(timeout_s=120)
    finally:
        lab.close()
    assert rc == 1, err
    assert (lab.out / "summary.json").exists(), err
    summary = json.loads((lab.out / "summary.json").read_text())
    assert re.fullmatch(r"aborted: recorder lost at t = \d+\.\d s", summary["status"]), summary["status"]
    t_lost = float(summary["status"].split("= ")[1].split()[0])
    run = summary["runs"][0]
    assert run["status"] == summary["status"] and run["controller"] == "ntsmc"
    cap = summary["captured"]["nominal"]
    assert cap["complete_span"] >= 300 and cap["samples"] >= cap["complete_span"]
    assert cap["t_s"] >= t_lost - 0.1  # the plant ran on until it was stopped: captured too
    tr = np.load(lab.out / "nominal.npz")
    assert str(tr["status"]) == summary["status"] and int(tr["complete_span"]) == cap["complete_span"]
    m = cap["complete_span"]
    assert np.isfinite(tr["h1_cm"][:m]).all() and np.isfinite(tr["u_applied_v"][:m]).all()
    assert summary["recording"]["complete"] is False and summary["recording"]["files"]
    assert "THE RECORDING IS INCOMPLETE" in err and f"twotank export {lab.out}" in err
    cmd = err.split("twotank export ", 1)[1].splitlines()[0].split()
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", *cmd], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert rrd_complete(cmd[2]) and mcap_complete(cmd[4])


@pytest.mark.realtime
def test_ctrl_c_and_a_stranger_on_pump_trace_is_what_the_plant_applied(tmp_path):
    lab = Lab(tmp_path, *REALTIME, "duration_s=60", OPEN)
    sent = 0
    try:
        lab.wait_seq(10)
        pub = lab.session.declare_publisher(keys.stream("nominal", Stream.PUMP))
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:  # plausible commands answering the current sample
            k = lab.levels[-1].seq
            for u in (-50.0, 90.0, 11.0):
                pub.put(encode(Pump(t=k * 0.1, seq=k, u=u, source="stranger")))
                sent += 1
            time.sleep(0.01)
        k_int = lab.levels[-1].seq + 5
        lab.wait_seq(k_int)
        lab.proc.send_signal(signal.SIGINT)
        rc, err = lab.finish(timeout_s=60)
    finally:
        lab.close()
    assert rc == 130, err
    summary = json.loads((lab.out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    cap = summary["captured"]["nominal"]
    assert cap["complete_span"] >= k_int - 1
    assert 0 < cap["unexpected_commands"] <= sent and cap["commands_by_source"]["stranger"] == cap["unexpected_commands"]
    assert summary["runs"][0]["unexpected_commands"] == cap["unexpected_commands"]
    tr = np.load(lab.out / "nominal.npz")
    applied = {lv.seq: lv.u_applied for lv in lab.levels}
    m = cap["complete_span"]
    assert all(tr["u_applied_v"][k] == applied[k + 1] for k in range(m) if k + 1 in applied)  # u_applied, not a command
    assert tr["u_applied_v"][:m].min() >= 0.0 and tr["u_applied_v"][:m].max() <= 12.0
    u_cmd = tr["u_cmd_v"][:m]
    assert set(u_cmd[np.isfinite(u_cmd)]) == {6.0}  # the law's output only: the controller's constant 6 V
    assert "from other sources" in err


def test_out_is_resolved_against_the_callers_directory(tmp_path):
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT), XDG_CONFIG_HOME=str(tmp_path / "xdg"), XDG_DATA_HOME=str(tmp_path / "xdg"))
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", str(ROOT / "deploy" / "paper-nominal.toml"),
                        "--out", "rel/run1", "--no-progress", "--set", "duration_s=20"], cwd=cwd, env=env,
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    out = cwd / "rel" / "run1"
    for f in ("summary.json", "nominal.npz", "events.jsonl", "paper-nominal.rrd", "paper-nominal.mcap"):
        assert (out / f).is_file(), f
    assert not (ROOT / "rel").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["recording"]["complete"] is True
    assert set(summary["recording"]["files"]) == {"paper-nominal.rrd", "paper-nominal.mcap"}


STALL_S = 2  #: 20 sample periods; well before Zenoh's 10 s lease would call a frozen agent lost


@pytest.mark.realtime
def test_a_frozen_plant_is_a_stall_with_summary_and_trace(tmp_path):
    """SIGSTOP of the plant in a realtime run: every token is still there, but the clock stops; the
    launcher aborts with "stalled at t = ..." (stall_s = STALL_S: before Zenoh's 10 s lease would
    call the plant lost), stops every agent (the frozen one with SIGKILL, at once) and writes summary.json
    and the trace."""
    lab = Lab(tmp_path, *REALTIME, "duration_s=120", f"stall_s={STALL_S}")
    pid = None
    try:
        lab.wait_seq(10)
        pid = _pid_of("agent plant", f"router.listen=[\"tcp/127.0.0.1:{lab.port}\"]")
        os.kill(pid, signal.SIGSTOP)
        k_frozen = lab.levels[-1].seq
        rc, err = lab.finish(timeout_s=90)
    finally:
        if pid is not None:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        lab.close()
    assert rc == 1, err
    summary = json.loads((lab.out / "summary.json").read_text())
    assert re.fullmatch(rf"aborted: stalled at t = \d+\.\d s \(no progress for {STALL_S} s\)", summary["status"]), \
        summary["status"]
    assert f"no progress for {STALL_S} s" in err
    cap = summary["captured"]["nominal"]
    assert k_frozen - 2 <= cap["complete_span"] <= k_frozen + 2, (cap, k_frozen)
    tr = np.load(lab.out / "nominal.npz")
    assert str(tr["status"]) == summary["status"]
    m = cap["complete_span"]
    assert np.isfinite(tr["h1_cm"][:m]).all() and tr["u_applied_v"][:m].min() >= 0.0 and tr["u_applied_v"][:m].max() <= 12.0
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # the frozen plant was stopped too
    # at once, not after the SIGTERM grace it could never act on
    assert f"(pid {pid}) is stopped (frozen): killing it" in err, err[-2000:]
    assert "ignored SIGTERM" not in err
