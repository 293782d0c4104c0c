"""``twotank export SOURCE --csv DIR`` and ``--foxglove OUT``: the archive's traces for other tools.
The Foxglove MCAP is read back with the TypeScript MCAP reader (@mcap/core, what Foxglove uses; run
by node from tests/js/node_modules, which .ci/run installs with npm), not with the Python library
that wrote it: JSON channels, self-contained JSON schemas, every message, values as sent."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import msgspec
import pytest
from mcap.reader import make_reader

from agents.shells.recorder import archive
from test_recorder import record, synthetic_bus

ROOT = Path(__file__).resolve().parents[1]
JS = ROOT / "tests" / "js"


def export(*args, env) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", *map(str, args)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return p


def test_csv_traces_one_file_per_rig_and_stream_with_units(tmp_path, env):
    rigs = ("ntsmc", "bc")
    bus = synthetic_bus(rigs, 300)
    _, mcap = record(tmp_path, bus, rigs)
    out = tmp_path / "csv"
    p = export(tmp_path, "--csv", out, env=env)  # SOURCE: the run directory
    assert "0 undecodable" in p.stdout
    with open(out / "bc.levels.csv") as f:
        rows = list(csv.DictReader(f))
    levels = [m for k, m in bus if k == "twotank/bc/levels"]
    assert [int(r["seq"]) for r in rows] == [m.seq for m in levels]
    assert [float(r["h1_cm"]) for r in rows] == [m.h1 for m in levels]  # exact: repr of the float
    assert {"t_s", "receive_ns", "h2_cm", "u_applied_v", "overflow"} <= set(rows[0])
    with open(out / "ntsmc.controller.csv") as f:
        ctrl = list(csv.DictReader(f))
    assert {"law", "u_cmd_v", "internal.S", "internal.e1"} <= set(ctrl[0]) and ctrl[0]["law"] == "ntsmc"
    with open(out / "ntsmc.pump.csv") as f:
        assert "u_cmd_v" in next(csv.DictReader(f))  # a pump message's u is a command
    with open(out / "ntsmc.events.csv") as f:
        ev = list(csv.DictReader(f))
    assert ev[0]["kind"] == "disturbance.start" and json.loads(ev[0]["data"]) == {"q_in_cm3_s": 3.0}
    # each rig's trace: the archive read back as the one result type, a row per sample
    with open(out / "bc.trace.csv") as f:
        tr = list(csv.DictReader(f))
    by_seq = {m.seq: m for m in levels}
    assert [int(r["seq"]) for r in tr] == list(range(max(by_seq) + 1))
    assert all(float(r["h1_cm"]) == by_seq[int(r["seq"])].h1 for r in tr if int(r["seq"]) in by_seq)
    assert {"t_s", "h2_cm", "r_cm", "u_cmd_v", "u_applied_v", "q_in_cm3_s", "outlet1_scale"} <= set(tr[0])
    assert "h1_true_cm" not in tr[0] and tr[-1]["u_applied_v"] == ""  # no true level on the bus; no input after N
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"{r}.{s}.csv" for r in rigs for s in ("levels", "reference", "disturbance", "pump", "controller",
                                                  "events", "metrics", "alive", "trace")])


def _node_reader():
    node = shutil.which("node")
    ok = node and (JS / "node_modules" / "@mcap" / "core").is_dir() and (JS / "node_modules" / "@foxglove" / "wasm-zstd").is_dir()
    if not ok:
        if os.environ.get("CI") == "true":
            pytest.fail("CI must install node and tests/js's packages (npm ci in tests/js)")
        pytest.skip("node or tests/js/node_modules (@mcap/core, @foxglove/wasm-zstd) not installed")
    return node


def test_foxglove_mcap_reads_in_the_typescript_reader_as_json_with_schemas(tmp_path, env):
    node = _node_reader()
    rigs = ("ntsmc", "bc")
    bus = synthetic_bus(rigs, 300)
    _, mcap = record(tmp_path, bus, rigs)
    out = tmp_path / "fox.mcap"
    export(mcap, "--foxglove", out, env=env)
    p = subprocess.run([node, str(JS / "check_mcap.mjs"), str(out)], capture_output=True, text=True, timeout=60,
                       env=dict(env, NODE_PATH=str(JS / "node_modules")))
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)
    topics = {t["topic"]: t for t in got["topics"]}
    want = Counter(f"/{r.key}" for r in archive.read(mcap).records)
    for topic, n in want.items():  # every archived message, on its key's topic
        assert topics[topic]["count"] == n, topic
    for t in topics.values():  # Foxglove decodes json with a jsonschema; a self-contained one
        assert t["messageEncoding"] == "json" and t["schemaEncoding"] == "jsonschema"
        assert "$ref" not in json.dumps(t["schema"]) and t["schema"]["type"] == "object"
        assert set(t["first"]["value"]) <= set(t["schema"]["properties"]), t["topic"]
    lv = topics["/twotank/bc/levels"]
    first = next(m for k, m in bus if k == "twotank/bc/levels")
    last = [m for k, m in bus if k == "twotank/bc/levels"][-1]
    received = {r.seq: r.receive_ns for r in archive.read(mcap).records if r.key == "twotank/bc/levels"}
    sec, nsec = divmod(received[first.seq], 10**9)
    assert lv["first"]["value"] == {**json.loads(msgspec.json.encode(first)), "receive_time": {"sec": sec, "nsec": nsec}}
    # Foxglove's timeline is the experiment's: log time = t, publish time = when it was received
    assert lv["schemaName"] == "twotank_msgs.Levels" and int(lv["first"]["logTime"]) == round(first.t * 1e9)
    assert int(lv["first"]["publishTime"]) == received[first.seq]
    assert int(lv["last"]["logTime"]) == round(last.t * 1e9) and lv["last"]["value"]["seq"] == last.seq
    ctl = topics["/twotank/ntsmc/controller"]["first"]["value"]
    assert set(ctl["internals"]) == {"S", "e1"}
    log = topics["/twotank/ntsmc/log"]  # events in Foxglove's Log panel
    assert log["schemaName"] == "foxglove.Log" and log["count"] == 1
    assert "disturbance.start: water poured" in log["first"]["value"]["message"] and log["first"]["value"]["level"] == 2
    assert log["first"]["value"]["timestamp"] == {"sec": 20, "nsec": 0} and int(log["first"]["logTime"]) == 20 * 10**9


def test_foxglove_timeline_of_a_lock_step_run_is_its_experiment_time(tmp_path, env):
    """A 100 s lock-step run takes about a second: its Foxglove MCAP spans 100 s of log time
    (experiment time), with the receive time kept as publish time and as the field receive_time.
    Read back with the Python mcap reader."""
    run = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out", str(run),
                        "--set", "duration_s=100", "--no-progress", "--no-table"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    out = tmp_path / "fox.mcap"
    export(run, "--foxglove", out, env=env)
    seen: dict[str, list] = {}
    with open(out, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            seen.setdefault(channel.topic, []).append(message)
    levels = seen["/twotank/nominal/levels"]
    assert len(levels) == 1001
    for m in levels:
        value = json.loads(m.data)
        received = value["receive_time"]["sec"] * 10**9 + value["receive_time"]["nsec"]
        assert m.log_time == round(value["t"] * 1e9) and m.publish_time == received
    span = levels[-1].log_time - levels[0].log_time
    wall = levels[-1].publish_time - levels[0].publish_time
    assert span == 100 * 10**9 and wall < span / 5, (span, wall)  # the run's 100 s, not its wall time
    for topic, msgs in seen.items():  # every stream on the same timeline: within the run's 100 s
        if "/alive/" not in topic:
            assert all(m.log_time <= 100 * 10**9 for m in msgs), topic
