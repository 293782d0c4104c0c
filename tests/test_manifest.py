"""The run manifest (agents.bus.manifest) and the operator-marked disturbance times
(agents.kernels.marks): the pure parts on real deploy files, then one real realtime run with a
scripted operator console whose marks are off the schedule — summary.json, the .rrd's recording
properties, the .mcap's metadata and `twotank report` all read back."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from agents.kernels.marks import annotate, metrics_with_windows, windows
from agents.bus.deploy import load_deploy
from agents.bus.manifest import build_manifest, firmware_of, flat, git_state, with_firmware
from agents.loop.scenario import Inflow, Outlet, load_scenario
from nominal_realtime import NOTES, OPERATOR, SETS, nominal_run
from twotank_msgs.codec import Decoder
from twotank_msgs.messages import Event

ROOT = Path(__file__).resolve().parents[1]


def mark(kind: str, t: float, index, who: str = "ana") -> Event:
    return Event(t=t, seq=int(round(t * 10)), source=who, kind=f"operator.{kind}",
                 data={"index": index, "operator": who, "wall_time": 1.0})


def test_windows_from_marks_follow_the_rules():
    dist = [Inflow(t_start_s=10.0, t_end_s=15.0, q_cm3_s=50.0), Outlet(t_start_s=40.0, t_end_s=60.0),
            Inflow(t_start_s=80.0, t_end_s=85.0, q_cm3_s=50.0)]
    got = windows(dist, [mark("end", 13.0, 0), mark("start", 12.0, 0), mark("start", 12.5, 0, "ben"),  # first start wins
                         mark("end", 16.4, 0),                       # an end after the start: the window's end
                         mark("start", 44.0, 1),                     # no end mark: the scheduled 20 s
                         mark("end", 86.0, 2),                       # an end alone places nothing
                         mark("start", 1.0, 7), mark("start", 1.0, True), mark("bogus", 1.0, 0)])  # ignored
    assert [(w.index, w.kind, w.time_source, w.t_start_s, w.t_end_s, w.end_marked) for w in got] == [
        (0, "inflow", "marked", 12.0, 13.0, True), (1, "outlet", "marked", 44.0, 64.0, False),
        (2, "inflow", "scheduled", 80.0, 85.0, False)]
    assert got[0].marked_by == "ana" and (got[1].scheduled_t_start_s, got[1].scheduled_t_end_s) == (40.0, 60.0)
    # No marks: every window is the schedule.
    assert all(w.time_source == "scheduled" and (w.t_start_s, w.t_end_s) == (d.t_start_s, d.t_end_s)
               for w, d in zip(windows(dist, []), dist))


def test_marked_windows_move_the_rejection_metrics_of_a_trace():
    """The same kernel over the same samples: a step in the error at 30 s is 'the disturbance' only
    when the window starts there."""
    scen = load_scenario("step-10cm", ["duration_s=60", 'disturbances=[{kind="inflow", t_start_s=20.0, t_end_s=21.0, q_cm3_s=50.0}]'])
    t = np.arange(600) * 0.1
    r = np.full(600, 10.0)
    h1 = np.where((t >= 30.0) & (t < 33.0), 10.8, 10.0)
    u = np.full(600, 5.0)
    sched = windows(scen.disturbances, [])
    marked = windows(scen.disturbances, [mark("start", 29.5, 0), mark("end", 31.0, 0)])
    ms, mm = (metrics_with_windows(scen, w, t, h1, h1, r, u) for w in (sched, marked))
    assert ms.disturbances[0].t_start_s == 20.0 and mm.disturbances[0].t_start_s == 29.5
    assert mm.disturbances[0].peak_dev_cm == pytest.approx(0.8) and mm.disturbances[0].t_peak_s == pytest.approx(30.0)
    assert mm.disturbances[0].rejection_time_s == pytest.approx(33.0 - 29.5)
    assert ms.iae_cm_s == mm.iae_cm_s  # the whole-run figures do not depend on the windows
    figs = annotate([{"t_start_s": 29.5, "peak_dev_cm": 0.8}], marked)
    assert figs[0]["time_source"] == "marked" and figs[0]["scheduled_t_start_s"] == 20.0 and figs[0]["end_marked"]
    # A sample lost on the way (NaN in the trace) is skipped, not the rest of the run: the figures
    # are those of the samples that came, the later plateau and disturbance included.
    h1_lost, keep = h1.copy(), np.ones(600, bool)
    h1_lost[100:103], keep[100:103] = np.nan, False
    lost = metrics_with_windows(scen, marked, t, h1_lost, h1_lost, r, u)
    came = metrics_with_windows(scen, marked, t[keep], h1[keep], h1[keep], r[keep], u[keep])
    assert lost.seq == 599 and lost.n_samples == 597  # the run's last sample; the samples in the figures
    assert msgspec.structs.replace(lost, seq=came.seq) == came
    assert lost.disturbances[0].peak_dev_cm == pytest.approx(0.8)


def test_manifest_of_a_rig_deploy_file():
    loaded = load_deploy(ROOT / "deploy" / "rig-emulated.toml", ["duration_s=20"])
    m = build_manifest(loaded, overrides=["duration_s=20"], operator="ana", notes=["n1"], started=1.8e9)
    assert m["started"]["utc"] == "2027-01-15T08:00:00.000Z" and m["operator"] == {"name": "ana", "notes": ["n1"]}
    roles = {f["role"]: f for f in m["files"]}
    assert set(roles) == {"deploy", "scenario", "rig file (calibration)"}
    rf = ROOT / "deploy" / "rig" / "emulated.toml"
    assert roles["rig file (calibration)"]["content"] == rf.read_text()
    assert roles["deploy"]["sha256"] == hashlib.sha256((ROOT / "deploy" / "rig-emulated.toml").read_bytes()).hexdigest()
    rig = m["rigs"][0]
    assert rig["plant_side"] == "rig" and rig["firmware"] is None  # not reported until the board's hello
    assert rig["calibration"]["path"] == str(rf) and rig["calibration"]["h1"] == {"gain_cm_per_v": 9.3458, "offset_cm": 0.0}
    assert rig["controllers"][0]["law"] == "ntsmc-smooth" and rig["controllers"][0]["gains"]["phi_boundary"] == 0.5
    hello = Event(t=0.0, seq=0, source="plant", kind="serial.connected", data={"fw": 10203, "proto": 1})
    assert with_firmware(m, firmware_of([("nominal", hello)]))["rigs"][0]["firmware"] == "1.2.3"
    newer = Event(t=9.0, seq=90, source="plant", kind="serial.connected", data={"fw": 10100, "fw_version": "1.1.0"})
    assert firmware_of([("nominal", hello), ("nominal", newer)]) == {"nominal": "1.1.0"}  # the latest hello
    assert flat(m)["calibration"].startswith(f"nominal: {rf} sha256:")
    # A gains file named by a deploy table is in the files too, and the gains it gave are the laws'.
    gains = build_manifest(load_deploy(ROOT / "deploy" / "paper-nominal.toml",
                                       ['rigs.0.agents.controller.law="ibc"',
                                        'rigs.0.agents.controller.gains={file="gains/ibc-robust.toml"}']),
                           overrides=['rigs.0.agents.controller.law="ibc"',
                                      'rigs.0.agents.controller.gains={file="gains/ibc-robust.toml"}'])
    assert [f["path"] for f in gains["files"] if f["role"] == "gains"] == [str(ROOT / "deploy" / "gains" / "ibc-robust.toml")]
    assert gains["operator"]["name"] == "unknown" and gains["rigs"][0]["firmware"] == "none"


def test_git_commit_is_unknown_outside_a_checkout(tmp_path):
    assert git_state(tmp_path) == {"git_commit": "unknown", "git_dirty": None}


def _properties(rrd: Path) -> dict[str, dict]:
    from rerun.chunk import RrdReader

    props: dict[str, dict] = {}
    for c in RrdReader(rrd).stream().to_chunks():
        if c.entity_path.startswith("/__properties"):
            for row in c.to_record_batch().to_pylist():
                props.setdefault(c.entity_path, {}).update({k: v for k, v in row.items() if k != "rerun.controls.RowId"})
    return props


def test_realtime_run_with_marks_off_the_schedule(tmp_path_factory):
    """A real realtime run of deploy/paper-nominal.toml (recorder included) and a scripted console
    marking the disturbance 1.5 s late and ending it 2 s later than scheduled (the run of
    tests/nominal_realtime.py, which its other tests look at from other sides)."""
    r = nominal_run(tmp_path_factory)
    sets, out, env = SETS, r.out, r.env
    assert r.con_rc == 0, r.con_err
    log = r.log
    assert r.rc == 0, log
    assert "disturbance metrics from the operator's marks" in log
    summary = json.loads((out / "summary.json").read_text())
    entry = summary["runs"][0]
    d = entry["metrics"]["disturbances"][0]
    assert entry["disturbance_times"] == "marked" and d["time_source"] == "marked" and d["end_marked"] is True
    assert 3.5 <= d["t_start_s"] < 3.9 and 5.0 <= d["t_end_s"] < 5.4, d  # marked when the script said
    assert (d["scheduled_t_start_s"], d["scheduled_t_end_s"]) == (2.0, 3.0) and d["marked_by"] == "ana"
    # The metric windows moved: the figures are the kernel's over the trace with the marked window,
    # not those of the scheduled one.
    scen = load_scenario("paper-nominal", sets[1:])
    with np.load(out / "nominal.npz") as z:
        tr = {k: z[k] for k in ("t_s", "h1_cm", "h2_cm", "r_cm", "u_applied_v")}
    n = scen.n_samples  # a sample lost on a loaded host is NaN here: skipped, by the launcher as here
    args = (tr["t_s"][:n], tr["h1_cm"][:n], tr["h2_cm"][:n], tr["r_cm"][:n], tr["u_applied_v"][:n])
    with open(out / "paper-nominal.mcap", "rb") as f:
        marks = [Decoder("operator").decode(m.data) for _s, ch, m in make_reader(f).iter_messages()
                 if ch.topic == "twotank/nominal/operator"]
    again = metrics_with_windows(scen, windows(scen.disturbances, marks), *args).disturbances[0]
    sched = metrics_with_windows(scen, windows(scen.disturbances, []), *args).disturbances[0]
    for key in ("t_start_s", "t_end_s", "peak_dev_cm", "t_peak_s", "pre_error_cm", "rejection_time_s"):
        assert d[key] == getattr(again, key), key
    assert sched.t_start_s == 2.0 and d["t_peak_s"] >= d["t_start_s"] and d["pre_error_cm"] != sched.pre_error_cm
    # The manifest: who, why, which code and files, in summary.json ...
    man = summary["manifest"]
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert man["project"]["git_commit"] == (head or "unknown")
    assert man["operator"] == {"name": "ana", "notes": ["rehearsal, bucket B", "pump warm"]} == \
        {"name": OPERATOR, "notes": NOTES}
    dep = next(f for f in man["files"] if f["role"] == "deploy")
    assert dep["content"] == (ROOT / "deploy" / "paper-nominal.toml").read_text()
    assert man["rigs"][0]["firmware"] == "none" and man["rigs"][0]["controllers"][0]["law"] == "ntsmc"
    assert man["overrides"][-3:] == sets and man["hosts"]["agents"]["nominal/controller"]
    # ... in the .rrd (recording properties) ...
    props = _properties(out / "paper-nominal.rrd")
    rp = props["/__properties/manifest"]
    assert rp["git_commit"] == [man["project"]["git_commit"]] and rp["operator"] == ["ana"]
    assert rp["notes"] == ["rehearsal, bucket B\npump warm"] and props["/__properties"]["RecordingInfo:name"] == ["paper-nominal"]
    assert json.loads(rp["manifest_json"][0]) == json.loads((out / "manifest.json").read_text())
    # ... and in the .mcap (metadata record).
    with open(out / "paper-nominal.mcap", "rb") as f:
        md = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert md["twotank.manifest"]["operator"] == "ana" and md["twotank.manifest"]["git_commit"] == man["project"]["git_commit"]
    assert json.loads(md["twotank.manifest"]["manifest_json"])["files"] == man["files"]
    # twotank report prints it, and which times the disturbance figures used.
    rep = subprocess.run([sys.executable, "-m", "agents.apps.cli", "report", str(out), "--no-figures"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=60)
    assert rep.returncode == 0, rep.stderr
    assert f"commit {man['project']['git_commit']}" in rep.stdout and "note: pump warm" in rep.stdout
    assert "(marked; scheduled 2 s)" in rep.stdout
    md_text = (out / "report.md").read_text()
    assert "## Run manifest" in md_text and dep["sha256"] in md_text and "| marked | 2.000 |" in md_text
