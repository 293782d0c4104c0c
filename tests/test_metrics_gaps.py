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


def run_metrics_agent(env, sets: list[str], feed) -> tuple[list, int, str]:
    """A router and the metrics agent of deploy/paper-nominal.toml (realtime, ``sets``), real
    processes on 127.0.0.1; ``feed(levels_pub, reference_pub)`` publishes the rig's samples. Returns
    (the metrics and events it published, until its final metrics or 30 s; its exit code; its log)."""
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
                                    "--connect", ep, "--set", "mode=realtime", *[x for v in sets for x in ("--set", v)]],
                                   cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        assert up.wait(60), "the metrics agent did not come up"
        feed(session.declare_publisher(keys.stream("nominal", Stream.LEVELS)),
             session.declare_publisher(keys.stream("nominal", Stream.REFERENCE)))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and metrics.poll() is None:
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
        return list(got), metrics.returncode, metrics.stderr.read() if metrics.stderr else ""


def test_lost_samples_are_skipped_reported_and_the_final_metrics_still_come(env):
    n = 50  # duration 5 s at Ts 0.1 s: samples 0..50

    def feed(lv_pub, ref_pub):
        for k in range(n + 1):
            ref_pub.put(encode(Reference(t=k * 0.1, seq=k, r=5.0)))
            if not 20 <= k <= 29:  # ten samples lost on the way
                lv_pub.put(encode(Levels(t=k * 0.1, seq=k, h1=4.0 + 0.01 * k, h2=5.0, u_applied=6.0)))
            time.sleep(0.002)

    got, rc, log = run_metrics_agent(env, ["duration_s=5"], feed)
    finals = [m for m in got if getattr(m, "final", False)]
    gaps = [m for m in got if getattr(m, "kind", "") == "metrics.gap"]
    assert finals, f"no final metrics: {log}"
    # Samples 19 (its applied u is in levels 20) to 29 are not in the figures; the other 39 are.
    assert finals[-1].from_seq == 0, [m for m in got if not getattr(m, "final", True)]
    assert finals[-1].n_samples == n - 11, gaps
    assert len(gaps) == 1 and gaps[0].data == {"from_seq": 19, "to_seq": 29}
    assert rc == 0


def test_a_reference_of_r_0_in_a_plateau_tail_is_counted_not_a_crash(env):
    """Issue 31, 17: one Reference with r = 0 in the last 20 s of step-10cm's plateau killed the
    metrics agent (ZeroDivisionError in eq. 47). Now that sample's error is skipped, the figures of
    the others come, and a reference or a levels that is no sample of the run (past its end, t not
    seq·Ts, u outside 0..12 V) is rejected and counted."""
    n = 50

    def feed(lv_pub, ref_pub):
        for k in range(n + 1):
            ref_pub.put(encode(Reference(t=k * 0.1, seq=k, r=0.0 if k == 30 else 10.0)))
            if k == 10:
                ref_pub.put(encode(Reference(t=999.0, seq=10, r=50.0)))  # t is not seq·Ts
                lv_pub.put(encode(Levels(t=5.0, seq=50, h1=99.0, h2=1.0, u_applied=-50.0)))  # u no pump applies
            lv_pub.put(encode(Levels(t=k * 0.1, seq=k, h1=8.0 + 0.01 * k, h2=9.0, u_applied=7.0)))
            time.sleep(0.002)

    got, rc, log = run_metrics_agent(env, ["duration_s=5", 'scenario="step-10cm"'], feed)
    finals = [m for m in got if getattr(m, "final", False)]
    assert finals, f"no final metrics (rc {rc}): {log[-3000:]}"
    assert rc == 0, log[-3000:]
    (plateau,) = finals[-1].plateaus
    assert finals[-1].n_samples == n and plateau.r_cm == 10.0
    # eq. 47 over the tail's samples with r > 0 (sample 30's r = 0 is skipped), all at r = 10 cm
    e = [abs(8.0 + 0.01 * k - 10.0) / 10.0 * 100.0 for k in range(1, n) if k != 30]
    assert abs(plateau.steady_error_pct - sum(e) / len(e)) < 1e-9
    bad = [m.kind for m in got if getattr(m, "kind", "").startswith("metrics.bad")]
    assert bad.count("metrics.bad_message") == 2, bad
    assert "ZeroDivisionError" not in log
