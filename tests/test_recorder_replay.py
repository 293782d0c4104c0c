"""Replay: an archive of a real run, republished on a real router by ``twotank replay``, recomputes
the recorded final metrics exactly (the metrics kernel fed as the metrics agent feeds it)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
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


@pytest.fixture(scope="module")
def archived_run(tmp_path_factory):
    """A 60 s lock-step run of deploy/paper-nominal.toml: its directory (archive, metrics)."""
    out = tmp_path_factory.mktemp("replay") / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out", str(out),
                        "--set", "duration_s=60", "--no-progress"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    return out


def test_replay_recomputes_the_recorded_metrics_exactly(archived_run, env):
    mcap = archived_run / "paper-nominal.mcap"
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
        for pace in (["--lockstep"], ["--speed", "30"]):  # 30x experiment time: 2 s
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


@pytest.mark.parametrize("router", ["--listen", "twotank router"])
def test_a_monitor_started_after_the_replay_sees_the_run_from_its_start(archived_run, env, router):
    """`twotank replay --wait-s` waits for a subscriber of the levels (it used to test the
    MatchingStatus object, always true, and publish into the void), on its own router
    (``--listen``: the run's router is gone) or a running one (``--connect``); ``--speed`` is
    relative to experiment time: 60 s at 20x take 3 s (the lock-step run took well under 1 s)."""
    mcap = archived_run / "paper-nominal.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    cli = [sys.executable, "-m", "agents.apps.cli"]
    procs = []
    try:
        if router == "--listen":
            where = ["--listen", ep]
        else:
            procs.append(subprocess.Popen([*cli, "router", "--listen", ep], cwd=ROOT, env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
            assert "router listening" in procs[-1].stderr.readline()
            where = ["--connect", ep]
        rp = subprocess.Popen([*cli, "replay", str(mcap), *where, "--wait-s", "30", "--speed", "20"], cwd=ROOT, env=env,
                              stderr=subprocess.PIPE, text=True)
        procs.insert(0, rp)
        if router == "--listen":
            assert "router listening on" in rp.stderr.readline()
        time.sleep(1.5)  # the replay has begun: it waits for a subscriber
        assert rp.poll() is None
        t0 = time.monotonic()
        mon = subprocess.run([*cli, "monitor", "--connect", ep, "--rig", RIG, "--once", "--wait-s", "6"], cwd=ROOT,
                             env=env, capture_output=True, text=True, timeout=60)
        assert mon.returncode == 0, mon.stderr
        rc, err = rp.wait(30), rp.stderr.read()
        assert rc == 0, err
        assert "no subscriber" not in err, err
        # every levels sample, from seq 0: the monitor saw the whole run, none lost
        n = load_scenario("paper-nominal", ["duration_s=60"]).n_samples
        assert re.search(rf"^\s+levels\s+{n + 1}\s+{n}\s", mon.stdout, re.M), mon.stdout
        assert "lost 0" in mon.stdout, mon.stdout
        wall = float(re.search(r"samples on \d+ keys in ([\d.]+) s", err).group(1))
        assert wall >= 0.95 * 60 / 20, err  # paced on experiment time, not on the lock-step run's 0.5 s
        assert time.monotonic() - t0 >= wall
    finally:
        stop(procs)
