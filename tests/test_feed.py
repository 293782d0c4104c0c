"""The lock-step observers' feed (agents.bus.feed): each message of a per-sample stream goes
alone to the stream's key (the loop's reader, anyone subscribed there) and, with the next ones, as
one Batch to ``twotank/<rig>/batch/<stream>``, which metrics, the recorder, the launcher's trace and
the scheduler read in a lock-step run. The kernel with stand-in publishers; the batch decoder on bad
bytes; the deploy fields; real lock-step runs of `twotank run` on 127.0.0.1: the stream key still
carries every sample, the batch key the same bytes in the same order, the outputs are those of a run
without batches, and garbage on a batch key is reported and survived; `twotank replay` feeds an
agent of a lock-step deploy file."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from agents.core.config import ConfigError
from agents.apps.launcher import free_port
from agents.shells.recorder import archive
from agents.bus.deploy import ZenohConfig, load_deploy
from agents.bus.feed import Feed
from agents.bus.session import open_session
from procs import stop
from test_agents_safety import OPEN, ROOT, Lab
from twotank_msgs import MAX_BYTES, BadMessage, BatchDecoder, Decoder, encode, encode_batch, keys
from twotank_msgs.keys import SAMPLED, Stream
from twotank_msgs.messages import Levels


class Pub:
    """A stand-in publisher: what was put, in order."""

    def __init__(self):
        self.got: list[bytes] = []
        self.lock = threading.Lock()

    def put(self, data: bytes) -> None:
        with self.lock:
            self.got.append(bytes(data))

    def undeclare(self) -> None:
        pass


def _levels(k: int) -> bytes:
    return encode(Levels(t=k * 0.1, seq=k, h1=5.0 + 1e-3 * k, h2=6.0, u_applied=3.0))


def _items(batches: list[bytes], stream: Stream = Stream.LEVELS) -> list[list[bytes]]:
    dec = BatchDecoder(stream)
    return [[bytes(i) for i in dec.decode(b)] for b in batches]


# -- the kernel ----------------------------------------------------------------------------------


def test_a_full_batch_goes_at_once_and_the_rest_at_close_in_order():
    feed = Feed(size=4, flush_s=60.0)
    one, batch = Pub(), Pub()
    pub = feed.publisher(Stream.LEVELS, one, batch)
    sent = [_levels(k) for k in range(10)]
    for b in sent:
        pub.put(b)
    assert one.got == sent  # each message alone, at once
    assert [len(x) for x in _items(batch.got)] == [4, 4]
    feed.close()
    got = _items(batch.got)
    assert [len(x) for x in got] == [4, 4, 2] and [b for x in got for b in x] == sent


def test_a_batch_that_does_not_fill_goes_after_flush_s():
    feed = Feed(size=1000, flush_s=0.05)
    one, batch = Pub(), Pub()
    pub = feed.publisher(Stream.PUMP, one, batch)
    for k in range(3):
        pub.put(_levels(k))
    deadline = time.monotonic() + 10.0
    while not batch.got and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        assert len(batch.got) == 1 and len(_items(batch.got, Stream.PUMP)[0]) == 3
    finally:
        feed.close()
    assert len(batch.got) == 1  # nothing was left to send


def test_no_batch_outgrows_the_bus_bound_and_streams_stay_apart():
    feed = Feed(size=1000, flush_s=60.0)
    lv_one, lv_batch, c_one, c_batch = Pub(), Pub(), Pub(), Pub()
    lv = feed.publisher(Stream.LEVELS, lv_one, lv_batch)
    ctrl = feed.publisher(Stream.CONTROLLER, c_one, c_batch)
    big = [msgspec.msgpack.encode({"pad": "x" * 9000, "k": k}) for k in range(20)]
    for k, b in enumerate(big):
        ctrl.put(b)
        lv.put(_levels(k))
    feed.close()
    assert all(len(b) <= MAX_BYTES for b in c_batch.got) and len(c_batch.got) >= 3
    assert [i for x in _items(c_batch.got, Stream.CONTROLLER) for i in x] == big
    assert [i for x in _items(lv_batch.got) for i in x] == [_levels(k) for k in range(20)]


@pytest.mark.parametrize("size, flush_s", [(1, 0.02), (5000, 0.02), (8, 0.0), (8, -1.0)])
def test_feed_rejects_bad_settings_by_name(size, flush_s):
    with pytest.raises(ValueError, match="size" if size in (1, 5000) else "flush_s"):
        Feed(size=size, flush_s=flush_s)


# -- the wire contract ---------------------------------------------------------------------------


def test_batch_keys_only_for_the_per_sample_streams():
    assert keys.batch("nominal", Stream.LEVELS) == "twotank/nominal/batch/levels"
    assert keys.unbatch("twotank/nominal/batch/pump") == "twotank/nominal/pump"
    assert keys.unbatch("twotank/nominal/pump") is None and keys.unbatch("twotank/nominal/batch/metrics") is None
    assert SAMPLED == {Stream.LEVELS, Stream.PUMP, Stream.REFERENCE, Stream.DISTURBANCE, Stream.CONTROLLER}
    with pytest.raises(ValueError, match="metrics"):
        keys.batch("nominal", Stream.METRICS)
    with pytest.raises(ValueError):
        keys.parse("twotank/nominal/batch/levels")  # not a stream key: the observers read it as a batch


@pytest.mark.parametrize("payload, why", [
    (b"\xc1 not msgpack", "batch/levels"),
    (b"\x91" * 5000 + b"\xc0", "batch/levels"),  # nested deep
    (encode_batch(Stream.PUMP, [b"\x01"]), "not of 'levels'"),
    (msgspec.msgpack.encode({"type": "Batch", "stream": "levels", "items": 3}), "batch/levels"),
    (encode_batch(Stream.LEVELS, [b"\xc0" * 70_000]), "bound"),
    (msgspec.msgpack.encode({"type": "Levels", "t": 0.0, "seq": 0, "h1": 1.0, "h2": 1.0}), "batch/levels"),
])
def test_a_bad_batch_is_one_badmessage_naming_the_batch_key(payload, why):
    with pytest.raises(BadMessage, match=why):
        BatchDecoder(Stream.LEVELS).decode(payload)


def test_a_bad_item_costs_only_itself():
    not_levels = msgspec.msgpack.encode({"type": "Levels", "t": "soon"})  # msgpack, not a Levels
    items = BatchDecoder(Stream.LEVELS).decode(encode_batch(Stream.LEVELS, [_levels(0), not_levels, _levels(2)]))
    dec, ok, bad = Decoder(Stream.LEVELS), [], 0
    for it in items:
        try:
            ok.append(dec.decode(it).seq)
        except BadMessage:
            bad += 1
    assert ok == [0, 2] and bad == 1


# -- the deploy fields ---------------------------------------------------------------------------


def _deploy(*sets: str):
    return load_deploy(str(ROOT / "deploy" / "paper-nominal.toml"), list(sets)).deploy


def test_batch_size_in_force():
    assert _deploy().observer_batch() == 32
    assert _deploy("lockstep.window=40").observer_batch() == 10  # a quarter of the window at most
    assert _deploy("lockstep.observer_batch=1").observer_batch() == 1
    assert _deploy("mode=realtime").observer_batch() == 1


@pytest.mark.parametrize("override, name", [("lockstep.observer_batch=0", "observer_batch"),
                                            ("lockstep.observer_flush_s=0", "observer_flush_s"),
                                            ("lockstep.observer_bach=8", "observer_bach")])
def test_bad_feed_fields_are_named(override, name):
    with pytest.raises(ConfigError, match=name):
        _deploy(override)


# -- real runs -----------------------------------------------------------------------------------


def test_a_lockstep_run_puts_every_sample_on_its_key_and_the_same_bytes_in_batches(tmp_path):
    """observer_flush_s long: every batch but the last is full, whatever the machine's pace."""
    lab = Lab(tmp_path, "duration_s=40", "lockstep.observer_flush_s=2")
    alone, batches = [], []
    lab.subs += [lab.session.declare_subscriber(keys.stream("nominal", Stream.LEVELS),
                                                lambda s: alone.append(s.payload.to_bytes())),
                 lab.session.declare_subscriber(keys.batch("nominal", Stream.LEVELS),
                                                lambda s: batches.append(s.payload.to_bytes()))]
    try:
        rc, err = lab.finish()
    finally:
        lab.close()
    assert rc == 0, err
    dec = Decoder(Stream.LEVELS)
    seqs = [dec.decode(b).seq for b in alone]
    assert seqs and seqs == list(range(seqs[0], 401)), seqs[:5]  # alone, in order, to the end
    got = _items(batches)
    assert got and all(len(x) == 32 for x in got[:-1]) and 1 <= len(got[-1]) <= 32, [len(x) for x in got]
    flat = [b for x in got for b in x]
    assert flat[-len(alone):] == alone  # the same bytes, in the same order
    tr = np.load(lab.out / "nominal.npz")  # the launcher's trace, from the batches: every sample
    assert len(tr["t_s"]) == 401 and np.array_equal(tr["h1_cm"][seqs[0]:], [dec.decode(b).h1 for b in alone])
    summary = json.loads((lab.out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["recording"]["complete"] is True
    assert summary["captured"]["nominal"]["complete_span"] == 400


def test_outputs_with_batches_are_those_without(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = {}
    for name, sets in (("batched", []), ("alone", ["--set", "lockstep.observer_batch=1"])):
        out[name] = tmp_path / name
        p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out",
                            str(out[name]), "--no-progress", "--set", "duration_s=60", *sets],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
    a, b = np.load(out["batched"] / "nominal.npz"), np.load(out["alone"] / "nominal.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        assert np.array_equal(a[k], b[k]), k
    sa, sb = (json.loads((out[n] / "summary.json").read_text()) for n in ("batched", "alone"))
    assert sa["captured"] == sb["captured"] and sa["status"] == sb["status"] == "completed"
    for ra, rb in zip(sa["runs"], sb["runs"], strict=True):  # the metrics agent's figures, the trace's
        assert ra["metrics"] == rb["metrics"] and ra["final"] == rb["final"]
    # The recorder's archive: every per-sample message, the same bytes in the same order either way
    # (the periodic metrics and the events may differ in number with the machine's pace).
    archived = {}
    for n in out:
        per_key: dict[str, list[bytes]] = {}
        with open(out[n] / "paper-nominal.mcap", "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
                per_key.setdefault(channel.topic, []).append(message.data)
        archived[n] = {k: v for k, v in per_key.items() if k in {keys.stream("nominal", st) for st in SAMPLED}}
    assert len(archived["batched"]) == 5 and archived["batched"] == archived["alone"]
    assert all(len(v) == 601 for v in archived["batched"].values())


def test_garbage_on_a_batch_key_is_reported_and_survived(tmp_path):
    lab = Lab(tmp_path, "duration_s=400", OPEN)
    try:
        lab.wait_seq(50)
        key = keys.batch("nominal", Stream.LEVELS)
        lab.session.put(key, b"\xc1garbage, not msgpack")
        lab.session.put(key, encode_batch(Stream.PUMP, [b"\x01"]))  # a batch of another stream
        lab.session.put(key, encode_batch(Stream.LEVELS, [msgspec.msgpack.encode({"type": "Levels", "t": "soon"})]))
        rc, err = lab.finish(timeout_s=120)
    finally:
        lab.close()
    assert rc == 0, err
    bad = [e for e in lab.events if e.kind in ("metrics.bad_message", "recorder.bad_message", "scheduler.bad_message")]
    by: dict[str, list[str]] = {}
    for e in bad:
        by.setdefault(e.kind, []).append(e.message)
    assert len(by.get("metrics.bad_message", [])) == 3, by
    assert len(by.get("scheduler.bad_message", [])) == 3, by
    assert len(by.get("recorder.bad_message", [])) == 2, by  # the third is recorded as an undecodable levels
    assert any("batch/levels" in m for m in by["metrics.bad_message"])
    summary = json.loads((lab.out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["recording"]["complete"] is True
    assert summary["captured"]["nominal"]["complete_span"] == 4000


def test_a_replay_feeds_an_agent_of_a_lockstep_deploy_its_batches(tmp_path, env):
    """`twotank replay` sends the per-sample streams alone and batched, as the run's agents did: a
    metrics agent of the lock-step deploy file (it reads the batch keys) recomputes the run's final
    figures, the same bytes as the recorded ones."""
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out", str(out),
                        "--set", "duration_s=60", "--no-progress"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen", ep], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics, session, got, up = None, None, [], threading.Event()
    try:
        session = open_session(ZenohConfig(), mode="client", connect=[ep], connect_timeout_ms=20000)
        decls = [session.declare_subscriber(keys.stream("nominal", Stream.METRICS),
                                            lambda s: got.append(s.payload.to_bytes())),
                 session.liveliness().declare_subscriber(keys.alive("nominal", "metrics"), lambda s: up.set())]
        metrics = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "agent", "metrics", "--config",
                                    "deploy/paper-nominal.toml", "--rig", "nominal", "--name", "metrics",
                                    "--connect", ep, "--set", "duration_s=60"],
                                   cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        assert up.wait(60), "the metrics agent did not come up"
        r = subprocess.run([sys.executable, "-m", "agents.apps.cli", "replay", str(out / "paper-nominal.mcap"),
                            "--connect", ep, "--lockstep"], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stderr
        dec = Decoder(Stream.METRICS)
        finals = lambda: [b for b in list(got) if dec.decode(b).final]  # noqa: E731
        deadline = time.monotonic() + 30
        while len(finals()) < 2 and time.monotonic() < deadline:  # the replayed one and the agent's own
            time.sleep(0.05)
        for d in decls:
            d.undeclare()
    finally:
        if session is not None:
            session.close()
        stop([metrics, router])
    recorded = [rec.data for rec in archive.read(out / "paper-nominal.mcap").records
                if rec.key == keys.stream("nominal", Stream.METRICS)][-1]
    assert finals() == [recorded, recorded], (len(finals()), metrics.stderr.read() if metrics.stderr else "")


def test_ctrl_c_mid_lockstep_run_the_last_batches_reach_the_trace_and_the_recording(tmp_path):
    """Ctrl-C: the launcher stops the agents, each sends what waits for a batch as it closes, so the
    trace and the archive hold every sample the plant published, up to the last one."""
    lab = Lab(tmp_path, "duration_s=5000", "lockstep.observer_flush_s=5")  # no batch goes out on age
    try:
        lab.wait_seq(2000, timeout_s=90)
        lab.proc.send_signal(signal.SIGINT)
        rc, err = lab.finish(timeout_s=120)
    finally:
        lab.close()
    assert rc == 130, err
    last = lab.levels[-1].seq  # what the plant published alone on the stream key
    summary = json.loads((lab.out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["recording"]["complete"] is True
    cap = summary["captured"]["nominal"]
    assert cap["samples"] == last + 1 and cap["complete_span"] >= last - 1, (cap, last)
    seqs = [Decoder(Stream.LEVELS).decode(r.data).seq for r in archive.read(lab.out / "paper-nominal.mcap").records
            if r.key == keys.stream("nominal", Stream.LEVELS)]
    assert seqs == list(range(last + 1))
