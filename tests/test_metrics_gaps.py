"""The metrics agent (a real process) when realtime samples are lost on the way (a router restart,
a pulled cable): the samples that never come are skipped and reported, and the final figures
still come, over the samples it had."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from agents.apps.launcher import free_port
from procs import stop
from twotank_msgs import keys
from twotank_msgs.codec import Decoder, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Levels, Reference

ROOT = Path(__file__).resolve().parents[1]


def test_lost_samples_are_skipped_reported_and_the_final_metrics_still_come(tmp_path, env):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen", ep], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    metrics = None
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{ep}"]')
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    got, up, lock = [], threading.Event(), threading.Lock()
    dec_m, dec_e = Decoder(Stream.METRICS), Decoder(Stream.EVENTS)

    def on_metrics(s):
        with lock:
            got.append(dec_m.decode(s.payload.to_bytes()))

    def on_event(s):
        with lock:
            got.append(dec_e.decode(s.payload.to_bytes()))

    subs = [session.declare_subscriber(keys.stream("nominal", Stream.METRICS), on_metrics),
            session.declare_subscriber(keys.stream("nominal", Stream.EVENTS), on_event),
            session.liveliness().declare_subscriber(keys.alive("nominal", "metrics"), lambda s: up.set())]
    try:
        metrics = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "agent", "metrics", "--config",
                                    "deploy/paper-nominal.toml", "--rig", "nominal", "--name", "metrics",
                                    "--connect", ep, "--set", "mode=realtime", "--set", "duration_s=5"],
                                   cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        assert up.wait(60), "the metrics agent did not come up"
        lv_pub = session.declare_publisher(keys.stream("nominal", Stream.LEVELS))
        ref_pub = session.declare_publisher(keys.stream("nominal", Stream.REFERENCE))
        n = 50  # duration 5 s at Ts 0.1 s: samples 0..50
        for k in range(n + 1):
            ref_pub.put(encode(Reference(t=k * 0.1, seq=k, r=5.0)))
            if not 20 <= k <= 29:  # ten samples lost on the way
                lv_pub.put(encode(Levels(t=k * 0.1, seq=k, h1=4.0 + 0.01 * k, h2=5.0, u_applied=6.0)))
            time.sleep(0.002)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with lock:
                if any(getattr(m, "final", False) for m in got):
                    break
            time.sleep(0.05)
    finally:
        for s in subs:
            s.undeclare()
        session.close()
        stop([metrics, router], signal.SIGTERM)
    with lock:
        finals = [m for m in got if getattr(m, "final", False)]
        gaps = [m for m in got if getattr(m, "kind", "") == "metrics.gap"]
    assert finals, f"no final metrics: {metrics.stderr.read() if metrics.stderr else ''}"
    # Samples 19 (its applied u is in levels 20) to 29 are not in the figures; the other 39 are.
    assert finals[-1].from_seq == 0, [m for m in got if not getattr(m, "final", True)]
    assert finals[-1].n_samples == n - 11, gaps
    assert len(gaps) == 1 and gaps[0].data == {"from_seq": 19, "to_seq": 29}
    assert metrics.returncode == 0
