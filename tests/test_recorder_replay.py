"""Replay: an archive of a real run, republished on a real router by ``twotank replay``, recomputes
the recorded final metrics exactly (the metrics kernel fed as the metrics agent feeds it)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import zenoh

from twotank_msgs import Decoder, encode, keys
from agents.kernels.metrics import MetricsKernel
from agents.shells.recorder import archive
from agents.bus.deploy import ZenohConfig
from agents.bus.session import open_session
from agents.loop.scenario import load_scenario
from agents.apps.launcher import free_port
from procs import stop

ROOT = Path(__file__).resolve().parents[1]
RIG = "nominal"


def recompute(levels: dict, refs: dict, n: int, scen):
    """The metrics agent's feed: sample k = (t_k, h1_k, h2_k, r_k, u applied over [t_k, t_k+1))."""
    kern = MetricsKernel.from_scenario(scen)
    for k in range(n):
        lv = levels[k]
        kern.update(lv.t, lv.h1, lv.h2, refs[k].r, levels[k + 1].u_applied)
    return kern.snapshot(final=True)


def test_replay_recomputes_the_recorded_metrics_exactly(tmp_path, env):
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out", str(out),
                        "--set", "duration_s=60", "--no-progress"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    mcap = out / "paper-nominal.mcap"
    recorded = [r.data for r in archive.read(mcap).records if r.key == keys.stream(RIG, "metrics")][-1]
    assert Decoder("metrics").decode(recorded).final
    scen = load_scenario("paper-nominal", ["duration_s=60"])
    n = scen.n_samples

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen", ep], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    session = None
    try:
        time.sleep(0.5)
        session = open_session(ZenohConfig(), mode="client", connect=[ep], connect_timeout_ms=20000)
        subs = {s: session.declare_subscriber(keys.stream(RIG, s), zenoh.handlers.FifoChannel(100_000))
                for s in ("levels", "reference")}
        for pace in (["--lockstep"], ["--speed", "4"]):
            r = subprocess.run([sys.executable, "-m", "agents.apps.cli", "replay", str(mcap), "--connect", ep, *pace],
                               cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
            assert r.returncode == 0, r.stderr
            time.sleep(0.3)
            got = {}
            for s, sub in subs.items():
                dec, got[s] = Decoder(s), {}
                while (smp := sub.try_recv()) is not None:
                    m = dec.decode(smp.payload.to_bytes())
                    got[s][m.seq] = m
            assert sorted(got["levels"]) == list(range(n + 1)), pace
            # Same figures, bit for bit: the encoded Metrics message is the recorded one.
            assert encode(recompute(got["levels"], got["reference"], n, scen)) == recorded, pace
    finally:
        if session is not None:
            session.close()
        stop([router])
