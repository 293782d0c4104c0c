"""The recorder's live gRPC stream, watched the way a remote machine would: ``rerun URL --save``
(the Rerun viewer's own client, without a window) connected while ``twotank run`` is running."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from agents.recorder.rrd import read_series
from agents.simulate import load_trace
from agents.launcher import free_port
from procs import stop

ROOT = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).parent / "rerun"


def wait_listening(port: int, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, "twotank run ended before the live stream came up"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise AssertionError(f"nothing listening on 127.0.0.1:{port} after {timeout_s} s")


def test_a_remote_viewer_connected_mid_run_receives_every_sample(tmp_path, env):
    port, out, live = free_port(), tmp_path / "run", tmp_path / "live.rrd"
    run = subprocess.Popen(
        [sys.executable, "-m", "agents.cli", "run", "deploy/paper-nominal.toml", "--out", str(out), "--no-progress",
         "--set", "mode=realtime", "--set", "duration_s=6",
         "--set", f'rigs.0.agents.recorder.grpc="127.0.0.1:{port}"'],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    viewer = None
    try:
        wait_listening(port, run)
        # --bind/--port: the client's own local server on 127.0.0.1 (its default is every interface)
        # and a free port, not 9876 (a viewer open on this machine holds that one: "address in use").
        viewer = subprocess.Popen([str(RERUN), f"rerun+http://127.0.0.1:{port}/proxy", "--save", str(live),
                                   "--bind", "127.0.0.1", "--port", str(free_port())],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        _, err = run.communicate(timeout=90)
        assert run.returncode == 0, err
    finally:
        stop([run, viewer], signal.SIGINT)
    got = read_series(live, "/nominal/levels/h1")
    trace = load_trace(out / "nominal.npz")
    n = len(trace["h1"])  # 61 samples: 0..60
    # Everything, including what was logged before the viewer connected (the server keeps it).
    assert list(got["seq"]) == list(range(n))
    assert np.array_equal(got["value"], np.asarray(trace["h1"]))
    assert {"t", "seq", "wall_time"} <= got["timelines"]
