"""The agent runtime with real processes on 127.0.0.1: liveliness of every agent, the params
queryable (get, validated set, a change of behaviour mid-run, published as an event), `twotank param`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from agents.apps.param import query
from agents.loop.simulate import load_trace
from test_agents_safety import Lab

ROOT = Path(__file__).resolve().parent.parent
CONSTANT = ('rigs.0.agents.controller.law="constant"', "rigs.0.agents.controller.gains.u_v=6.0")


def test_agents_up_params_get_set_and_mid_run_change(tmp_path):
    # 1000 s lock-step: the good set below lands some 2,000-4,000 samples in (two command-line
    # starts of ~1 s each after sample 100, at 1,300-2,000 samples/s), the run ends at 10,000.
    lab = Lab(tmp_path, *CONSTANT, "duration_s=1000")
    try:
        lab.wait_seq(100)
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        cli_args = ["--connect", f"tcp/127.0.0.1:{lab.port}", "--rig", "nominal", "--agent", "controller"]
        param = [sys.executable, "-m", "agents.apps.cli", "param"]
        # The command line tool, against the same queryable: a get, and a set as a user types it
        # (KEY=VALUE after the options) with a misspelled key. Both started now, side by side (each
        # process's start-up is most of its time), and read below.
        cli_get = subprocess.Popen(param + ["get", *cli_args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
        cli_bad = subprocess.Popen(param + ["set", *cli_args, "uv=2.5"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
        try:
            # every agent (and the launcher) is found by liveliness
            names = set()
            for reply in lab.session.liveliness().get("twotank/nominal/alive/*", timeout=5.0):
                names.add(str(reply.ok.key_expr).rsplit("/", 1)[1])
            assert {"plant", "controller", "scheduler", "metrics", "launcher"} <= names
            # get: the law's gains as JSON
            ok, text = query(lab.session, "nominal", "controller", None)
            assert ok and json.loads(text)["u_v"] == 6.0 and json.loads(text)["law"] == "constant"
            # a bad set is refused, naming the key or value, and changes nothing
            ok, text = query(lab.session, "nominal", "controller", {"u_vv": 1.0})
            assert not ok and "u_vv" in text
            ok, text = query(lab.session, "nominal", "controller", {"u_v": "high"})
            assert not ok and "u_v" in text
            ok, text = query(lab.session, "nominal", "controller", {"law": "bc"})
            assert not ok and "law" in text
            get_out, get_err = cli_get.communicate(timeout=30)
            _, bad_err = cli_bad.communicate(timeout=30)
        finally:
            for p in (cli_get, cli_bad):
                if p.poll() is None:
                    p.kill()
                    p.communicate()
        assert cli_get.returncode == 0, get_err
        assert json.loads(get_out)["u_v"] == 6.0
        assert cli_bad.returncode != 0 and "'uv'" in bad_err, bad_err
        # a good set through the command line changes the behaviour from the next sample on
        seq_before = lab.levels[-1].seq
        good = subprocess.run(param + ["set", *cli_args, "u_v=2.5"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
        assert good.returncode == 0, good.stderr
        assert json.loads(good.stdout)["u_v"] == 2.5
        assert lab.levels[-1].seq < 10000, "the run ended before the change: make it longer"
        rc, err = lab.finish()
    finally:
        lab.close()
    assert rc == 0, err
    u = load_trace(lab.out / "nominal.npz")["u_applied_v"]
    sets = [e for e in lab.events if e.kind == "param.set"]
    assert len(sets) == 1 and sets[0].source == "controller" and sets[0].data == {"u_v": 2.5}
    k0 = sets[0].seq
    print(f"the set applied from sample {k0} (sample {seq_before} before it was sent) of 10000")
    assert seq_before <= k0 < 10000
    assert np.all(u[:k0] == 6.0) and np.all(u[k0:] == 2.5)
    events = [json.loads(x) for x in (lab.out / "events.jsonl").read_text().splitlines()]
    assert any(e["kind"] == "param.set" for e in events)


def test_agent_with_bad_config_reports_and_exits_2(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "agent", "controller", "--config", "deploy/paper-nominal.toml",
                        "--set", "rigs.0.agents.controller.gains.k_wrong=1"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "k_wrong" in p.stderr
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "agent", "plant", "--config", "deploy/paper-nominal.toml",
                        "--name", "controller"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "not a 'plant'" in p.stderr


def test_agent_with_bad_credentials_file_is_a_clean_error_naming_it(tmp_path):
    """The session opens before the body: a missing, public or malformed credentials file is exit 2
    with one line naming the file, not a traceback."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    public = tmp_path / "public.toml"
    public.write_text('user = "controller"\npassword = "x"\n')
    public.chmod(0o644)
    broken = tmp_path / "broken.toml"
    broken.write_text("user = \n")
    broken.chmod(0o600)
    for path, why in ((tmp_path / "missing.toml", "no such credentials file"), (public, "make it private"),
                      (broken, "")):
        p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "agent", "controller", "--config",
                            "deploy/paper-nominal.toml", "--connect", "tcp/127.0.0.1:9", "--set",
                            f"zenoh.credentials={path}"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
        assert p.returncode == 2, p.stderr
        assert str(path) in p.stderr and why in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_router_alone_starts_and_stops_cleanly(tmp_path):
    from agents.apps.launcher import free_port

    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                         cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stderr.readline()
        assert f"tcp/127.0.0.1:{port}" in line
        p.terminate()
        assert p.wait(timeout=15) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    time.sleep(0)
