"""Recorder kernel and files: mapping, MCAP archive, .rrd writer, export — with real files and the
real ``rerun`` CLI. (The recorder agent on the bus: tests/test_recorder_agent.py.)"""

from __future__ import annotations

import collections
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from twotank_msgs import (Controller, Disturbance, Event, Levels, Metrics, PlateauMetrics, Pump, Reference,
                          Stream, encode, keys)
from agents.shells.recorder import archive, mapping
from agents.apps.results.export import export
from agents.shells.recorder.rrd import RrdWriter, compact, read_series, to_blueprint

ROOT = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).parent / "rerun"
TS = 0.1


@pytest.fixture(autouse=True)
def _rerun_home(tmp_path, monkeypatch):
    # Rerun writes config/analytics state under XDG dirs: keep it in the test's temp dir.
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg_config"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg_data"))


def synthetic_bus(rigs=("r1",), n=600):
    """A plausible bus of n samples per rig, in arrival order: (key, message), with reference k
    arriving before levels k on odd samples (the join must not care), events and a final metrics."""
    out = []
    for k in range(n):
        t = k * TS
        for i, rig in enumerate(rigs):
            r = 4.0 + min(t, 50.0) * 0.12
            h1 = 4.0 + 6.0 * (1.0 - math.exp(-t / 20.0)) + 0.1 * i
            lv = (keys.stream(rig, Stream.LEVELS), Levels(t=t, seq=k, h1=h1, h2=h1 * 1.2, u_applied=5.0 + i))
            ref = (keys.stream(rig, Stream.REFERENCE), Reference(t=t, seq=k, r=r, r_dot=0.12))
            out += [ref, lv] if k % 2 else [lv, ref]
            out.append((keys.stream(rig, Stream.DISTURBANCE), Disturbance(t=t, seq=k, q_in=3.0 if 20 <= t < 30 else 0.0)))
            out.append((keys.stream(rig, Stream.PUMP), Pump(t=t, seq=k, u=5.0 + i, source="controller")))
            out.append((keys.stream(rig, Stream.CONTROLLER),
                        Controller(t=t, seq=k, law="ntsmc", u=5.0 + i, internals={"S": 0.01 * k, "e1": r - h1})))
            if k == 200:
                out.append((keys.stream(rig, Stream.EVENTS),
                            Event(t=t, seq=k, source="scheduler", kind="disturbance.start", message="water poured",
                                  data={"q_in_cm3_s": 3.0})))
            if k % 100 == 99:
                out.append((keys.stream(rig, Stream.METRICS),
                            Metrics(t=t, seq=k, iae_cm_s=0.5 * k, error_pct=abs(r - h1) / r * 100,
                                    final=(k == n - 1),
                                    plateaus=[PlateauMetrics(r_cm=10.0, t_start_s=50.0, t_end_s=300.0, rise_time_s=41.5)])))
    return out


def record(tmp_path, bus, rigs, name="run", compact=True):
    """Write bus (with liveliness at both ends) to name.rrd + name.mcap, as the recorder's worker does."""
    rrd_path, mcap_path = tmp_path / f"{name}.rrd", tmp_path / f"{name}.mcap"
    w = RrdWriter(rrd_path, rigs=list(rigs), batch_rows=500, compact=compact)
    a = archive.ArchiveWriter(mcap_path, metadata={"run": name, "rigs": ",".join(rigs),
                                                   "recording_id": w.rec.get_recording_id()})
    wall = time.time_ns()
    for rig in rigs:
        key = keys.alive(rig, "plant")
        a.write_liveliness(key, True, 0, wall)
        w.log_liveliness(key, True, wall)
    for i, (key, msg) in enumerate(bus):
        data, wall = encode(msg), wall + 1000
        a.write(key, data, archive.seconds_to_ns(msg.t), wall, msg.seq)
        w.ingest(key, data, wall)
    for rig in rigs:
        key = keys.alive(rig, "plant")
        a.write_liveliness(key, False, 0, wall + 1000)
        w.log_liveliness(key, False, wall + 1000)
    w.close()
    a.close()
    return rrd_path, mcap_path


def rrd_rows(path, shown: bool = False) -> collections.Counter:
    """Every row of every recording chunk as (entity, static, timelines+components), row ids left out,
    and the recording's own properties (its start time is when the file was written) too.
    ``shown``: of each static entity only its last row (by row id) — what a viewer shows: a static
    value logged again replaces the one before, and a compacted file may or may not keep those."""
    from rerun.chunk import RrdReader

    rows: collections.Counter = collections.Counter()
    last: dict[str, tuple] = {}  # static entity -> (row id, row)
    for c in RrdReader(path).stream().to_chunks():
        if c.entity_path.startswith("/__properties"):
            continue
        rb = c.to_record_batch()
        d = {n: (col.cast("int64") if pa.types.is_temporal(col.type) else col).to_pylist()
             for n, col in zip(rb.schema.names, rb.columns)}
        ids = d.pop("rerun.controls.RowId", None)
        names = sorted(d)
        for i in range(c.num_rows):
            row = (c.entity_path, c.is_static, tuple((n, repr(d[n][i])) for n in names))
            if shown and c.is_static:
                rid = ids[i] if ids is not None else b""  # a TUID: big-endian, time first
                if c.entity_path not in last or rid > last[c.entity_path][0]:
                    last[c.entity_path] = (rid, row)
            else:
                rows[row] += 1
    for _, row in last.values():
        rows[row] += 1
    return rows


def verify(path) -> subprocess.CompletedProcess:
    return subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)


# --- mapping (pure) --------------------------------------------------------------------------------

def test_mapping_mirrors_keys_with_units_and_joins_error_pct():
    m = mapping.Mapper()
    rows = m.map(keys.stream("a", Stream.LEVELS), Levels(t=0.2, seq=2, h1=9.0, h2=11.0, u_applied=6.5))
    assert [r.entity for r in rows] == ["/a/levels/h1", "/a/levels/h2", "/a/levels/u_applied", "/a/levels/overflow"]
    assert all((r.t_s, r.seq, r.kind) == (0.2, 2, "scalar") for r in rows)
    rows = m.map(keys.stream("a", Stream.REFERENCE), Reference(t=0.2, seq=2, r=10.0))
    err = [r for r in rows if r.entity == "/a/tracking/error_pct"]
    assert len(err) == 1 and err[0].value == pytest.approx(10.0)  # eq. 47: |9 − 10| / 10 · 100
    styles = {s.entity: s for s in m.take_new_styles()}
    assert styles["/a/levels/h1"].unit == "cm" and styles["/a/levels/h1"].name == "a h1 [cm]"
    assert styles["/a/reference/r_ddot"].unit == "cm/s²"
    assert styles["/a/tracking/error_pct"].unit == "%"
    assert m.take_new_styles() == []  # styling is emitted once per entity
    rows = m.map(keys.stream("a", Stream.METRICS), Metrics(t=1.0, seq=10, iae_cm_s=2.0, final=True))
    assert {r.entity for r in rows} >= {"/a/metrics/iae_cm_s", "/a/metrics/final"}
    assert [s.unit for s in m.take_new_styles() if s.entity == "/a/metrics/iae_cm_s"] == ["cm·s"]
    doc = next(r for r in rows if r.kind == "doc")
    assert "| IAE (cm·s) | 2.000 |" in doc.value  # labels with units, 4 significant digits


def test_mapping_events_liveliness_laws_and_bad_keys():
    m = mapping.Mapper(["a"])
    rows = m.map(keys.stream("a", Stream.CONTROLLER), Controller(t=3.0, seq=30, law="bc", u=4.0, internals={"z1": 0.5}))
    assert ("/a/events", "text") in {(r.entity, r.kind) for r in rows}  # the law is announced once
    assert {r.entity for r in rows} >= {"/a/controller/u", "/a/controller/z1"}
    rows = m.map(keys.stream("a", Stream.CONTROLLER), Controller(t=3.1, seq=31, law="bc", u=4.0))
    assert "/a/events" not in {r.entity for r in rows}
    ev = m.map(keys.stream("a", Stream.EVENTS), Event(t=3.1, seq=31, source="plant", kind="safety.nan",
                                                       severity="error", message="NaN on pump"))
    assert ev[0].level == "ERROR" and "safety.nan" in ev[0].value
    live = m.liveliness(keys.alive("a", "controller"), False)
    assert live[0] == mapping.Row("/a/alive/controller", "state", 3.1, 31, "down")  # at the rig's latest time
    with pytest.raises(ValueError, match="does not belong"):
        m.map(keys.stream("a", Stream.PUMP), Reference(t=0.0, seq=0, r=1.0))
    with pytest.raises(ValueError, match="not a twotank key"):
        m.map("elsewhere/a/levels", Levels(t=0.0, seq=0, h1=1.0, h2=1.0))


def test_blueprint_single_rig_and_overlaid_rigs():
    one = mapping.blueprint(["a"]).root
    views = _views(one)
    assert {v.kind for v in views} == {"timeseries", "textlog", "state", "doc"}
    levels = next(v for v in views if "levels" in v.name)
    assert set(levels.contents) == {"/a/levels/h1", "/a/levels/h2", "/a/reference/r"}
    three = mapping.blueprint(["ntsmc", "bc", "ibc"]).root
    assert three.kind == "tabs" and [c.name for c in three.children] == ["compare", "ntsmc", "bc", "ibc"]
    cmp_views = _views(three.children[0])
    cmp_h1 = next(v for v in cmp_views if "h1" in v.name)
    assert {"/ntsmc/levels/h1", "/bc/levels/h1", "/ibc/levels/h1"} <= set(cmp_h1.contents)
    assert any(v.kind == "doc" and v.contents == (mapping.COMPARE_FINAL,) for v in cmp_views)
    # one pump plot per rig, on one scale: a chattering law's band does not cover the others
    pumps = [v for v in cmp_views if "pump" in v.name]
    assert sorted(v.contents for v in pumps) == sorted(((f"/{r}/pump/u",) for r in ("ntsmc", "bc", "ibc")))
    assert len({v.y_range for v in pumps}) == 1


def test_blueprint_live_follows_a_window_finished_shows_the_whole_run():
    live = mapping.blueprint(["a"])
    assert live.play == "following" and live.x_range == ("cursor", -mapping.LIVE_WINDOW_S, pytest.approx(6.0))
    ext = {"/a/levels/h1": (4.0, 16.2), "/a/levels/h2": (0.0, 9.8), "/a/reference/r": (4.0, 16.0),
           "/a/pump/u": (0.0, 12.0)}
    done = mapping.blueprint(["a"], span=(0.0, 999.9), extents=ext)
    assert done.x_range == ("absolute", 0.0, 999.9) and done.selection == (0.0, 999.9)
    views = {v.name: v for v in _views(done.root)}
    levels = next(v for n, v in views.items() if "levels" in n)
    lo, hi = levels.y_range
    assert lo == 0.0 and hi >= 16.2 * (1 + mapping.LEGEND_HEADROOM) - 1e-9  # the legend's band is above the data
    assert levels.legend is not None
    pump = next(v for n, v in views.items() if "pump" in n)
    assert pump.y_range[0] <= 0.0 and pump.y_range[1] > 12.0


def test_blueprint_plots_each_controller_internal_on_its_own_scale():
    m = mapping.Mapper(["a"])
    assert m.take_layout_change()  # a new rig
    m.map(keys.stream("a", Stream.CONTROLLER), Controller(t=0.0, seq=0, law="ntsmc", u=4.0,
                                                           internals={"S": 1e6, "e1": 0.1, "u_raw": 30.0}))
    assert m.take_layout_change() and not m.take_layout_change()
    root = mapping.blueprint(m.rigs, internals=m.internals).root
    ctrl = [v for v in _views(root) if "controller" in v.name]
    assert sorted(v.contents for v in ctrl) == sorted(((f"/a/controller/{n}",) for n in ("u", "S", "e1", "u_raw")))


def test_series_colours_tell_the_signals_apart():
    m = mapping.Mapper(["a", "b"])
    for rig in ("a", "b"):
        m.map(keys.stream(rig, Stream.LEVELS), Levels(t=0.0, seq=0, h1=5.0, h2=2.0))
        m.map(keys.stream(rig, Stream.REFERENCE), Reference(t=0.0, seq=0, r=5.0))
        m.map(keys.stream(rig, Stream.PUMP), Pump(t=0.0, seq=0, u=5.0))
    st = {s.entity: s for s in m.take_new_styles()}

    def dist(c1, c2):
        return sum((x - y) ** 2 for x, y in zip(c1, c2)) ** 0.5

    for rig in ("a", "b"):
        h1, h2, r = (st[f"/{rig}/levels/h1"].color, st[f"/{rig}/levels/h2"].color, st[f"/{rig}/reference/r"].color)
        assert dist(h1, h2) > 150 and dist(h1, r) > 150 and dist(h2, r) > 100
        assert st[f"/{rig}/reference/r"].width > st[f"/{rig}/levels/h1"].width  # r shows where h1 is on it
        assert st[f"/{rig}/pump/u"].minmax and not st[f"/{rig}/levels/h1"].minmax  # chatter shows as a band
    assert dist(st["/a/levels/h1"].color, st["/b/levels/h1"].color) > 150


def _views(node):
    if isinstance(node, mapping.View):
        return [node]
    return [v for c in node.children for v in _views(c)]


# --- files -----------------------------------------------------------------------------------------

def test_rrd_holds_every_levels_sample_on_the_timelines_and_verifies(tmp_path):
    rigs, n = ("ntsmc", "bc"), 600
    rrd_path, _ = record(tmp_path, synthetic_bus(rigs, n), rigs)
    assert verify(rrd_path).returncode == 0, verify(rrd_path).stderr
    for rig in rigs:
        s = read_series(rrd_path, f"/{rig}/levels/h1")
        assert s["timelines"] == {"t", "seq", "wall_time"}
        assert np.array_equal(s["seq"], np.arange(n))  # every sample, no gap, no duplicate
        assert np.array_equal(s["t_ns"], np.round(np.arange(n) * TS * 1e9).astype(np.int64))
        err = read_series(rrd_path, f"/{rig}/tracking/error_pct")
        assert np.array_equal(err["seq"], np.arange(n))  # levels k and reference k always joined
    from rerun.chunk import RrdReader
    reader = RrdReader(rrd_path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) >= 1  # opens with the layout
    # The last layout sent (at close) shows the whole run 0..t_end on every plot's x axis.
    t_end_ns = round((n - 1) * TS * 1e9)
    assert {"start": 0, "end": t_end_ns} in blueprint_values(rrd_path, "TimeAxis:view_range")
    assert 3 in blueprint_values(rrd_path, "TimePanelBlueprint:play_state")  # following: parked at the end


def test_final_metrics_are_static_so_visible_at_any_cursor(tmp_path):
    rigs = ("ntsmc", "bc")
    rrd_path, _ = record(tmp_path, synthetic_bus(rigs, 300), rigs)
    from rerun.chunk import RrdReader

    docs = {}
    for c in RrdReader(rrd_path).stream().filter(is_static=True).to_chunks():
        rb = c.to_record_batch()
        if "TextDocument:text" in rb.schema.names:
            docs[c.entity_path] = rb.column("TextDocument:text").to_pylist()[-1][-1]  # the last one logged wins
    assert "IAE (cm·s)" in docs["/ntsmc/metrics/final"] and "in progress" not in docs["/ntsmc/metrics/final"]
    cmp = docs[mapping.COMPARE_FINAL]
    assert "| figure | ntsmc | bc |" in cmp and "r = 10.00 cm: rise (s) | 41.50 | 41.50 |" in cmp


def blueprint_values(path, column: str) -> list:
    """Every value of a blueprint component column over all blueprint stores of an .rrd."""
    from rerun.chunk import RrdReader

    r, out = RrdReader(path), []
    for b in r.blueprints():
        for c in r.stream(store=b).to_chunks():
            rb = c.to_record_batch()
            if column in rb.schema.names:
                out += [v for lst in rb.column(column).to_pylist() for v in (lst or [])]
    return out


def test_mcap_holds_every_message_of_every_key_with_schemas(tmp_path):
    rigs = ("ntsmc", "bc")
    bus = synthetic_bus(rigs, 300)
    _, mcap_path = record(tmp_path, bus, rigs)
    a = archive.read(mcap_path)
    assert a.complete and a.metadata["rigs"] == "ntsmc,bc" and a.metadata["schema_version"] == "1"
    data = [r for r in a.records if not r.is_liveliness]
    assert [(r.key, r.data) for r in data] == [(k, encode(m)) for k, m in bus]  # all, in order, byte-exact
    assert [r.seq for r in data] == [m.seq for _, m in bus]
    assert [r.sample_ns for r in data] == [archive.seconds_to_ns(m.t) for _, m in bus]
    live = [(r.key, r.alive) for r in a.records if r.is_liveliness]
    assert live == [(keys.alive(g, "plant"), True) for g in rigs] + [(keys.alive(g, "plant"), False) for g in rigs]
    schema = json.loads(a.schemas["twotank_msgs.Levels"])
    assert {"h1", "h2", "t", "seq"} <= set(schema["$defs"]["Levels"]["properties"])


def test_mcap_cut_short_reads_up_to_its_last_flush(tmp_path):
    path = tmp_path / "cut.mcap"
    w = archive.ArchiveWriter(path, chunk_size=1 << 30)  # chunks close only on flush
    key = keys.stream("a", Stream.LEVELS)
    for k in range(500):
        w.write(key, encode(Levels(t=k * TS, seq=k, h1=5.0, h2=6.0)), archive.seconds_to_ns(k * TS), k, k)
        if k == 299:
            w.flush()
    snapshot = path.read_bytes()  # what a SIGKILL now would leave on disk (k 300..499 unflushed)
    w.close()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(snapshot + snapshot[-7:])  # and a torn record after it
    a = archive.read(cut)
    assert not a.complete
    assert [r.seq for r in a.records] == list(range(300))


def test_export_rebuilds_an_equivalent_rrd(tmp_path):
    rigs = ("ntsmc", "bc", "ibc")
    rrd_path, mcap_path = record(tmp_path, synthetic_bus(rigs, 400), rigs)
    out = tmp_path / "rebuilt.rrd"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", str(mcap_path), "--rrd", str(out)],
                       capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert "0 undecodable" in p.stdout
    assert verify(out).returncode == 0
    # Same content row for row (chunking differs: `rerun rrd compare` compares chunks, so not used);
    # of a static entity, the value a viewer shows (both files are compacted, which may keep or drop
    # the static values a later one replaced)
    assert rrd_rows(rrd_path, shown=True) == rrd_rows(out, shown=True)
    for ent in ("/ibc/levels/h1", "/bc/pump/u", "/ntsmc/controller/S", "/ibc/tracking/error_pct"):
        a, b = read_series(rrd_path, ent), read_series(out, ent)
        assert np.array_equal(a["seq"], b["seq"]) and np.array_equal(a["value"], b["value"])
        assert np.array_equal(a["wall_ns"], b["wall_ns"])  # wall_time = the archived receive time


def test_a_closed_recording_is_compacted_same_rows_in_far_fewer_chunks(tmp_path):
    """Written live, a recording holds one small chunk per entity per flush, which a
    software-rendered web viewer takes minutes to open (bench/bench_webviewer.py); closed, the
    writer merges them (rerun rrd optimize): the same rows, a chunk or so per entity."""
    from rerun.chunk import RrdReader

    rigs = ("ntsmc", "bc", "ibc")
    bus = synthetic_bus(rigs, 2000)
    live, _ = record(tmp_path, bus, rigs, name="live", compact=False)
    done, _ = record(tmp_path, bus, rigs, name="done")
    chunks = {p: list(RrdReader(p).stream().to_chunks()) for p in (live, done)}
    entities = len({c.entity_path for c in chunks[live]})
    assert len(chunks[done]) <= 2 * entities < len(chunks[live]), (len(chunks[done]), entities, len(chunks[live]))
    assert verify(done).returncode == 0
    def rows(p):  # each record() call stamps its own receive times
        return collections.Counter({(e, st, tuple(c for c in cells if c[0] != "wall_time")): n
                                    for (e, st, cells), n in rrd_rows(p).items()})

    temporal = [{k: n for k, n in rows(p).items() if not k[1]} for p in (done, live)]
    assert temporal[0] == temporal[1] and sum(temporal[0].values()) > 50_000
    # static data: the last value of each entity is what a viewer shows; compacted, only it is kept
    # (the final metrics over the "run in progress" placeholder)
    static = [{k for k in rows(p) if k[1]} for p in (done, live)]
    assert static[0] <= static[1] and {k[0] for k in static[0]} == {k[0] for k in static[1]}
    assert all("in progress" not in repr(k) for k in static[0] if "final" in k[0])
    assert done.stat().st_size < live.stat().st_size
    # one layout, the final one (the live file holds each one the run went through)
    assert len(RrdReader(done).blueprints()) == 1 < len(RrdReader(live).blueprints())
    assert RrdReader(done).recordings() == [RrdReader(done).recordings()[0]] and not list(tmp_path.glob("*.compacting"))


def test_a_compaction_that_fails_leaves_the_recording_as_it_was(tmp_path):
    bad = tmp_path / "not.rrd"
    bad.write_bytes(b"not a recording")
    with pytest.raises(RuntimeError, match="Not an RRD file"):
        compact(bad, to_blueprint(mapping.blueprint(["a"])), application_id="twotank-lab", recording_id="x")
    assert bad.read_bytes() == b"not a recording" and not list(tmp_path.glob("*.compacting"))


def test_export_of_a_cut_archive_and_undecodable_bytes(tmp_path):
    path = tmp_path / "bad.mcap"
    w = archive.ArchiveWriter(path)
    key = keys.stream("a", Stream.PUMP)
    w.write(key, encode(Pump(t=0.0, seq=0, u=1.0)), 0, 1)
    w.write(key, b"\xc1garbage", 0, 2)  # archived as it came: the archive is lossless
    w.write(key, encode(Levels(t=0.1, seq=1, h1=1.0, h2=1.0)), 0, 3)  # right bytes, wrong stream
    w.flush()
    shutil.copy(path, tmp_path / "bad_cut.mcap")
    w.close()
    r = export(tmp_path / "bad_cut.mcap", tmp_path / "bad.rrd")
    assert (r["records"], r["bad"], r["complete"]) == (3, 2, False)
    assert verify(tmp_path / "bad.rrd").returncode == 0


def test_export_and_replay_of_a_file_that_is_not_an_mcap_exit_2_naming_it(tmp_path):
    bad = tmp_path / "notmcap.txt"
    bad.write_text("time,h1\n0,4.0\n")
    with pytest.raises(ValueError, match="not an MCAP archive"):
        archive.read(bad)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for verb in (["export", str(bad), "--rrd", str(tmp_path / "x.rrd")],
                 ["replay", str(bad), "--connect", "tcp/127.0.0.1:9"]):  # refused before any session
        p = subprocess.run([sys.executable, "-m", "agents.apps.cli", *verb], capture_output=True, text=True,
                           timeout=60, env=env, cwd=ROOT)
        assert p.returncode == 2, p.stderr
        assert str(bad) in p.stderr and "not an MCAP archive" in p.stderr
        assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.rrd").exists()
