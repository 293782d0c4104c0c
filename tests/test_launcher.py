"""`twotank run` with real processes on 127.0.0.1: lock-step == in-process simulation, bit for bit;
a bad deploy file fails before anything starts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.loop.scenario import load_scenario
from agents.loop.simulate import load_trace, simulate
from agents.core.summary import metrics_dict

ROOT = Path(__file__).resolve().parent.parent
DURATION = "60"  # s of experiment: 600 lock-step samples, well under a second of run


def twotank(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    outs = []
    for i in range(2):
        out = tmp_path_factory.mktemp(f"run{i}")
        p = twotank("run", "deploy/paper-nominal.toml", "--out", str(out), "--set", f"duration_s={DURATION}")
        assert p.returncode == 0, p.stderr
        outs.append(out)
    return outs


def same_fields(tr, ref, skip=()) -> list[str]:
    """The fields of the run over the bus ``tr`` (every one but the true levels, which the bus
    does not carry) compared with the in-process ``ref``: the names that differ."""
    assert tr.h1_true_cm is None and tr.h2_true_cm is None
    names = [k for k in ref.keys() if k not in ("h1_true_cm", "h2_true_cm", *skip)]
    assert set(names) <= set(tr.keys()), set(names) - set(tr.keys())
    return [k for k in names if not np.array_equal(tr[k], ref[k])]


def test_lockstep_run_equals_simulate_bit_for_bit(two_runs):
    """The one result type: the launcher's trace of a lock-step run has every field the
    in-process run has (but the true levels), each with the same values, bit for bit."""
    scen = load_scenario("paper-nominal", [f"duration_s={DURATION}"])
    ref = simulate(scen, scen.gains("ntsmc"))
    tr = load_trace(two_runs[0] / "nominal.npz")
    n = scen.n_samples
    assert tr.h1_cm.shape == (n + 1,) and tr.u_applied_v.shape == (n,)
    assert same_fields(tr, ref) == []
    assert tr.status == "completed" and tr.complete_span == n and tr.rig == "nominal" and tr.ts_s == scen.ts_s
    summary = json.loads((two_runs[0] / "summary.json").read_text())
    run = summary["runs"][0]
    assert summary["scenario"] == "paper-nominal" and run["controller"] == "ntsmc"
    assert run["metrics"] == json.loads(json.dumps(metrics_dict(ref.metrics)))
    assert run["final"] == {"h1_cm": ref.final_h1_cm, "h2_cm": ref.final_h2_cm}


def test_second_lockstep_run_gives_the_same_bits(two_runs):
    a, b = (load_trace(d / "nominal.npz") for d in two_runs)
    assert a.keys() == b.keys()
    for k in a.keys():
        assert np.array_equal(a[k], b[k]), k
    ma, mb = (json.loads((d / "summary.json").read_text())["runs"][0]["metrics"] for d in two_runs)
    assert ma == mb


def test_run_events_and_logs(two_runs):
    events = [json.loads(line) for line in (two_runs[0] / "events.jsonl").read_text().splitlines()]
    end = [e for e in events if e["kind"] == "run.end"]
    assert len(end) == 1 and end[0]["source"] == "plant" and end[0]["data"]["samples"] == 600
    assert end[0]["data"]["rejected"] == 0
    logs = {p.name for p in (two_runs[0] / "logs").iterdir()}
    assert {"nominal.controller.log", "nominal.metrics.log", "nominal.plant.log",
            "nominal.scheduler.log", "router.log"} <= logs  # (+ the recorder's, when the deploy has one)
    assert "nominal/plant" in (two_runs[0] / "logs" / "nominal.plant.log").read_text()


def test_misspelled_deploy_field_fails_before_anything_starts(tmp_path):
    text = (ROOT / "deploy" / "paper-nominal.toml").read_text().replace('law = "ntsmc"', 'lwa = "ntsmc"')
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    out = tmp_path / "out"
    p = twotank("run", str(bad), "--out", str(out))
    assert p.returncode == 2
    assert "lwa" in p.stderr and "rigs[0].agents.controller" in p.stderr
    assert not out.exists()  # nothing started, nothing written


def test_bad_override_names_the_field(tmp_path):
    p = twotank("run", "deploy/paper-nominal.toml", "--out", str(tmp_path / "o"), "--set", "duraton_s=5")
    assert p.returncode == 2 and "duraton_s" in p.stderr
    p = twotank("run", "deploy/paper-nominal.toml", "--out", str(tmp_path / "o"), "--set", "lockstep.timeout_s=-1")
    assert p.returncode == 2 and "timeout_s" in p.stderr


def test_comparison_three_rigs_each_equal_their_simulation(tmp_path):
    p = twotank("run", "deploy/paper-comparison.toml", "--out", str(tmp_path), "--set", "duration_s=30",
                "--no-progress")
    assert p.returncode == 0, p.stderr
    scen = load_scenario("paper-nominal", ["duration_s=30"])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [r["rig"] for r in summary["runs"]] == ["ntsmc", "bc", "ibc"]
    for run in summary["runs"]:
        ref = simulate(scen, scen.gains(run["controller"]))
        tr = load_trace(tmp_path / f"{run['rig']}.npz")
        assert same_fields(tr, ref) == [], run["rig"]
        assert run["metrics"] == json.loads(json.dumps(metrics_dict(ref.metrics)))


@pytest.mark.realtime
def test_realtime_run_loses_no_sample_at_start(tmp_path):
    """The first window of references goes out when the agents are up (not on levels 0), and the
    realtime controller waits half a period for a late reference: pump 0 is answered, every
    sample is in the trace (it used to lose pump 0 with "no reference for sample 0")."""
    p = twotank("run", "deploy/paper-realtime.toml", "--out", str(tmp_path), "--no-progress", "--set", "duration_s=3")
    assert p.returncode == 0, p.stderr
    assert "missing" not in p.stderr, p.stderr
    events = [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert not [e for e in events if e["kind"] == "controller.no_reference"]
    tr = load_trace(tmp_path / "nominal.npz")
    assert tr.u_applied_v.shape == (30,) and np.isfinite(tr.u_applied_v).all() and np.isfinite(tr.r_cm).all()
    assert np.isfinite(tr.u_cmd_v).all()
    # a realtime run's router cuts each client's pump puts at 1 kHz (tests/test_flood.py)
    assert "pump at most 1000 Hz per client" in (tmp_path / "logs" / "router.log").read_text()


def _lab_processes(marker: str) -> list[int]:
    """Pids of live processes whose command line contains ``marker`` (the run's unique out dir)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if marker in cmd:
                pids.append(int(d.name))
    return pids


def test_agent_that_dies_before_coming_up_is_named_and_everything_stops(tmp_path):
    # The recorder is told to serve its live stream on a port another process holds: it exits
    # before declaring its token. The launcher must name it, stop the others, exit non-zero.
    import socket

    out = tmp_path / "out"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        p = twotank("run", "deploy/paper-nominal.toml", "--out", str(out), "--no-progress",
                    "--set", f'rigs.0.agents.recorder.grpc="127.0.0.1:{port}"', "--set", "duration_s=5",
                    timeout=90)
    assert p.returncode != 0
    assert "nominal/recorder" in p.stderr and "before coming up" in p.stderr, p.stderr
    assert f"127.0.0.1:{port}" in p.stderr  # the recorder's log tail says what was wrong
    # Every end writes a summary (issue "Nothing crashes, nothing is lost"), saying how it ended.
    status = json.loads((out / "summary.json").read_text())["status"]
    assert status.startswith("aborted: agent nominal/recorder") and "before coming up" in status, status
    assert _lab_processes(str(out)) == []  # no orphan: router and agents are gone


@pytest.mark.parametrize("sets, limits, law", [
    # ntsmc chatters between 0 and 12 V: with u_max_v = 10 the plant side clamps every high command
    (["safety.u_max_v=10"], {"u_max_v": 10.0}, "ntsmc"),
    # 12 V held: tank 2 passes 6 cm within the run, the interlock holds the pump at 0 until both
    # levels are back below 5.5 cm, then lets it run again (it trips several times)
    (["safety.overflow_cm=6", "safety.overflow_release_cm=5.5", 'rigs.0.agents.controller.law="constant"',
      "controllers.constant.u_v=12"], {"overflow_cm": 6.0, "overflow_release_cm": 5.5}, "constant"),
], ids=["u_max_v=10", "overflow-trip"])
def test_lockstep_equals_simulate_with_safety_limits(tmp_path, sets, limits, law):
    """The closed-loop step exists once (agents.loop.step): the distributed plant and the in-process
    loop apply the same Safety kernel, so non-default limits and an interlock trip stay bit for bit."""
    from agents.core.limits import SafetyLimits

    args = ["run", "deploy/paper-nominal.toml", "--out", str(tmp_path), "--no-progress", "--set", f"duration_s={DURATION}"]
    for s in sets:
        args += ["--set", s]
    p = twotank(*args)
    assert p.returncode == 0, p.stderr
    scen = load_scenario("paper-nominal", [f"duration_s={DURATION}"] + [s for s in sets if s.startswith("controllers.")])
    ref = simulate(scen, scen.gains(law), safety=SafetyLimits(**limits))
    tr = load_trace(tmp_path / "nominal.npz")
    # every field the same: u_applied_v as the plant applied it, u_cmd_v as the controller commanded it
    assert same_fields(tr, ref) == []
    cut = ref.u_cmd_v != ref.u_applied_v  # the limits did act: the two differ exactly there
    assert cut.any() and np.array_equal(tr.u_cmd_v != tr.u_applied_v, cut)
    if "u_max_v" in limits:
        assert (ref.u_cmd_v[cut] > 10.0).all() and (ref.u_applied_v[cut] == 10.0).all()
    else:
        events = [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines()]
        trips = [e for e in events if e["kind"] == "interlock.overflow"]
        assert len(trips) >= 1 and (ref.u_applied_v[cut] == 0.0).all() and (ref.u_cmd_v == 12.0).all()
    run = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert run["metrics"] == json.loads(json.dumps(metrics_dict(ref.metrics)))
    assert run["final"] == {"h1_cm": ref.final_h1_cm, "h2_cm": ref.final_h2_cm}
