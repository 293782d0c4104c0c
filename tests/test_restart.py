"""`twotank run` with ``restart = "on-failure"`` on the controller (realtime, constant 6 V law, real
processes): kill -9 of the controller mid-run → the plant holds the pump at 0 within 3 periods and
reports the loss (``agent.lost``), the launcher restarts it (event ``agent.restarted``), the plant
reports it back (``agent.up``), the pump is driven again, and the run completes with its summary.
A bad restart policy is an error naming the field."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from test_agents_safety import REALTIME, ROOT, Lab, _pid_of

WATCHDOG_PERIODS = 3


def test_on_failure_controller_is_restarted_and_the_run_completes(tmp_path):
    # 8 s realtime: the kill at ~1.5 s, the restart (0.5 s backoff, then the controller's start-up,
    # 1-3 s) driving the pump again well before the last sample (80).
    lab = Lab(tmp_path, *REALTIME, "duration_s=8", 'rigs.0.agents.controller.restart="on-failure"')
    try:
        lab.wait_seq(15)
        pid = _pid_of("agent controller", f"router.listen=[\"tcp/127.0.0.1:{lab.port}\"]")
        k_kill = lab.levels[-1].seq
        os.kill(pid, signal.SIGKILL)
        rc, err = lab.finish(timeout_s=90)
    finally:
        lab.close()
    assert rc == 0, err
    assert "restarting it" in err and "nominal/controller restarted" in err
    summary = json.loads((lab.out / "summary.json").read_text())
    assert summary["runs"][0]["controller"] == "constant"
    levels = {lv.seq: lv for lv in lab.levels}
    assert max(levels) == 80  # the run went to its end
    # u over [k, k+1] is reported by levels k+1: at 0 from k_kill + 1 + WATCHDOG_PERIODS on, until the restart.
    back = min(k for k in levels if k > k_kill + WATCHDOG_PERIODS and levels[k].u_applied > 0)
    gap = [levels[k].u_applied for k in range(k_kill + WATCHDOG_PERIODS + 1, back) if k in levels]
    assert gap and all(u == 0.0 for u in gap)
    assert levels[max(levels)].u_applied == 6.0  # driven again after the restart
    events = [json.loads(x) for x in (lab.out / "events.jsonl").read_text().splitlines()]
    restarted = [e for e in events if e["kind"] == "agent.restarted"]
    assert len(restarted) == 1 and restarted[0]["source"] == "launcher" and restarted[0]["data"]["agent"] == "controller"
    # (the run's end is excluded: the launcher stops every agent at once, and a plant still up then
    # may report a token it sees go, at sample 80, after run.end)
    lost = [e for e in events if e["kind"] == "agent.lost" and e["data"]["agent"] == "controller" and e["seq"] < 80]
    up = [e for e in events if e["kind"] == "agent.up" and e["data"]["agent"] == "controller"]
    assert len(lost) == 1 and lost[0]["source"] == "plant" and k_kill <= lost[0]["seq"] <= k_kill + WATCHDOG_PERIODS
    assert len(up) == 1 and up[0]["data"]["back"] and up[0]["seq"] > lost[0]["seq"]
    print(f"kill at sample {k_kill}, pump 0 over {len(gap)} samples, driven again from sample {back}; "
          f"lost at {lost[0]['seq']}, up at {up[0]['seq']}, restarted event at {restarted[0]['seq']}")
    assert (lab.out / "logs" / "nominal.controller.1.log").exists()
    time.sleep(0.5)  # no orphan
    try:
        _pid_of("agents.apps.cli agent", f"router.listen=[\"tcp/127.0.0.1:{lab.port}\"]")
        orphan = True
    except AssertionError:
        orphan = False
    assert not orphan


def test_bad_restart_policy_is_named_before_anything_starts(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out", str(tmp_path),
                        "--set", 'rigs.0.agents.metrics.restart="always"'], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "rigs[0].agents.metrics.restart" in p.stderr and "on-failure" in p.stderr, p.stderr
