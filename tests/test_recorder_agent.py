"""The recorder agent on the bus: real router, real agents (subprocesses), real .rrd/.mcap files.

- ``twotank run deploy/paper-nominal.toml`` (with its recorder): the .rrd holds every levels sample
  on the right timelines and verifies; the MCAP holds every message of every key.
- kill -9 of the recorder mid-run: the control loop goes on (every sample, no lock-step timeout),
  the archive is readable up to its last flush, a restarted recorder resumes in ``<run>.1.*``.
"""

from __future__ import annotations

import collections
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from twotank_msgs import Decoder, keys
from agents.shells.recorder import archive
from agents.shells.recorder.rrd import read_series
from agents.bus.deploy import ZenohConfig
from agents.bus.session import open_session
from agents.apps.launcher import free_port
from labnet import wait_for
from procs import stop

ROOT = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).parent / "rerun"
RIG = "nominal"


def verify(path, env) -> subprocess.CompletedProcess:
    return subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60, env=env)


def seqs_by_key(records) -> dict[str, list[int]]:
    out = collections.defaultdict(list)
    for r in records:
        if not r.is_liveliness:
            out[r.key].append(r.seq)
    return out


def test_run_with_recorder_records_every_sample(tmp_path, env):
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out", str(out),
                        "--set", "duration_s=60", "--no-progress"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    n = 601  # samples 0..600 of 60 s at Ts = 0.1 s
    rrd, mcap = out / "paper-nominal.rrd", out / "paper-nominal.mcap"
    v = verify(rrd, env)
    assert v.returncode == 0, v.stdout + v.stderr
    s = read_series(rrd, f"/{RIG}/levels/h1")
    assert np.array_equal(s["seq"], np.arange(n)) and s["timelines"] == {"t", "seq", "wall_time"}
    assert np.array_equal(s["t_ns"], np.round(np.arange(n) * 0.1 * 1e9).astype(np.int64))
    trace = np.load(out / f"{RIG}.npz")
    assert np.array_equal(s["value"], trace["h1_cm"])  # the values of the run's own trace, bit for bit

    a = archive.read(mcap)
    assert a.complete
    seqs = seqs_by_key(a.records)
    for stream in ("levels", "reference", "disturbance", "pump", "controller"):
        assert seqs[keys.stream(RIG, stream)] == list(range(n)), stream  # every message, in order
    # The events and metrics the launcher collected are all in the archive too.
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    # (but recorder.finished, which the recorder publishes once its files are closed)
    assert len(seqs[keys.stream(RIG, "events")]) == sum(e.get("source") != "launcher" and e["kind"] != "recorder.finished"
                                                         for e in events) >= 1
    assert [e["data"]["rrd_complete"] and e["data"]["mcap_complete"] for e in events
            if e["kind"] == "recorder.finished"] == [True]
    dec = Decoder("metrics")
    final = [dec.decode(r.data) for r in a.records if r.key == keys.stream(RIG, "metrics")][-1]
    summary = json.loads((out / "summary.json").read_text())["runs"][0]["metrics"]
    assert final.final and final.iae_cm_s == summary["iae_cm_s"] and final.error_pct == summary["error_pct"]
    assert a.metadata["rigs"] == RIG and a.metadata["mode"] == "lockstep"
    # Every agent's token came up and went away, and the recorder saw it.
    live = [(r.key.rsplit("/", 1)[1], r.alive) for r in a.records if r.is_liveliness]
    for agent in ("plant", "controller", "scheduler", "metrics"):
        assert (agent, True) in live and (agent, False) in live, agent


def _deploy(tmp_path) -> Path:
    text = (ROOT / "deploy" / "paper-nominal.toml").read_text()
    if "kind = \"recorder\"" not in text:
        text += '\n[rigs.agents.recorder]\nkind = "recorder"\n'
    text += 'flush_s = 0.5\n'  # the recorder's table is the last one of the file
    path = tmp_path / "deploy.toml"
    path.write_text(text)
    return path


def test_kill9_recorder_loop_goes_on_archive_readable_restart_resumes(tmp_path, env):
    dep, out, port = _deploy(tmp_path), tmp_path / "out", free_port()
    ep = f"tcp/127.0.0.1:{port}"
    n = 6001  # 600 s at Ts = 0.1 s, lock-step: ~4 s of wall time
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, *extra: str) -> subprocess.Popen:
        log = open(tmp_path / f"{name}.log", "ab")
        if name == "router":
            argv = [sys.executable, "-m", "agents.apps.cli", "router", "--listen", ep]
        else:
            kind = name.split("#")[0]
            argv = [sys.executable, "-m", "agents.apps.cli", "agent", kind, "--config", str(dep), "--rig", RIG,
                    "--name", kind, "--connect", ep, "--set", "duration_s=600", *extra]
        procs[name] = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=log, stderr=log, stdin=subprocess.DEVNULL)
        return procs[name]

    session = None
    try:
        start("router")
        t_router = time.monotonic() + 20
        while b"router listening on" not in (tmp_path / "router.log").read_bytes():  # it listens: no connect retry
            assert procs["router"].poll() is None and time.monotonic() < t_router, (tmp_path / "router.log").read_text()
            time.sleep(0.01)
        session = open_session(ZenohConfig(), mode="client", connect=[ep], connect_timeout_ms=20000)
        levels = session.declare_subscriber(keys.stream(RIG, "levels"), zenoh.handlers.FifoChannel(100_000))
        events = session.declare_subscriber(keys.stream(RIG, "events"), zenoh.handlers.FifoChannel(10_000))
        for kind in ("recorder", "metrics", "scheduler", "controller", "plant"):
            start(kind, *(["--out", str(out)] if kind == "recorder" else []))
        seen: list[int] = []
        evs = []
        dec_l, dec_e = Decoder("levels"), Decoder("events")

        def drain():
            while (smp := levels.try_recv()) is not None:
                seen.append(dec_l.decode(smp.payload.to_bytes()).seq)
            while (smp := events.try_recv()) is not None:
                evs.append(dec_e.decode(smp.payload.to_bytes()))

        deadline = time.monotonic() + 120
        # the kill at sample ~1000: the restarted recorder (its start-up: 400-1,500 samples of this
        # run) has 5,000 more to come up in
        while (not seen or seen[-1] < 1000) and time.monotonic() < deadline:
            drain()
            time.sleep(0.01)
        first_mcap = out / "deploy.mcap"
        assert first_mcap.exists() and seen, "the run did not start"
        # at least one archive flush with levels in it (flush_s = 0.5; later on a loaded machine)
        def flushed_levels() -> bool:
            try:
                return bool(seqs_by_key(archive.read(first_mcap).records).get(keys.stream(RIG, "levels")))
            except (OSError, ValueError):  # the file being written: not readable yet
                return False

        assert wait_for(flushed_levels, timeout_s=30), "the recorder flushed no levels into its archive"
        procs["recorder"].send_signal(signal.SIGKILL)
        procs["recorder"].wait(10)
        killed_at = seen[-1]
        start("recorder#2", "--out", str(out))  # the restarted recorder
        while not any(e.kind == "run.end" for e in evs) and time.monotonic() < deadline:
            drain()
            time.sleep(0.02)
        assert any(e.kind == "run.end" for e in evs), "the run did not end"
        time.sleep(0.3)
        drain()
        # The control loop did not notice: every sample, in order, and no lock-step timeout.
        assert seen == list(range(n))
        assert not [e for e in evs if e.kind.startswith(("lockstep", "watchdog"))]
        assert killed_at < n - 1  # the kill really was mid-run
        procs["recorder#2"].send_signal(signal.SIGTERM)
        assert procs["recorder#2"].wait(30) == 0
    finally:
        stop(reversed(list(procs.values())))
        if session is not None:
            session.close()

    # The killed recorder's archive: cut short, readable, every levels sample up to its last flush.
    a = archive.read(first_mcap)
    assert not a.complete
    lv = seqs_by_key(a.records)[keys.stream(RIG, "levels")]
    assert len(lv) > 0 and lv == list(range(len(lv)))
    # The restarted recorder resumed in the next file pair, to the end of the run, and closed cleanly.
    b = archive.read(out / "deploy.1.mcap")
    assert b.complete
    lv2 = seqs_by_key(b.records)[keys.stream(RIG, "levels")]
    assert lv2 == list(range(lv2[0], n)) and lv2[0] > killed_at
    print(f"recorder killed at sample {killed_at}, the restarted one from sample {lv2[0]}, of {n}")
    assert verify(out / "deploy.1.rrd", env).returncode == 0
    s = read_series(out / "deploy.1.rrd", f"/{RIG}/levels/h1")
    assert np.array_equal(s["seq"], np.arange(lv2[0], n))
