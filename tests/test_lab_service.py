"""The lab service as a user meets it: ``twotank lab serve`` as a child process over real HTTP,
``twotank lab user`` / ``token`` / ``submit`` on the command line, experiments run by ``twotank
run`` (their .rrd read back with ``rerun rrd verify``), the store read with sqlite3. Short
lock-step simulations; the rig paths are in tests/test_lab_browser.py."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from labnet import free_port
from labweb import ROOT, Service, lab_env, rig_without_board, rrd_verify, twotank_lab, write_config

from agents.apps.lab.runner import recover_recordings
from agents.apps.lab.store import SCHEMA_VERSION, Store, StoreError

#: One worker runs them all, in order, with one service (the later tests read what the earlier left).
pytestmark = pytest.mark.xdist_group("lab-service")

NOMINAL = ROOT / "deploy" / "paper-nominal.toml"
#: A user's own law, in one file (the PI law of docs/laws.md and tests/test_registry.py).
from test_registry import MY_PI  # noqa: E402


def users(cfg: Path, *spec) -> None:
    for name, role, pw in spec:
        p = twotank_lab("user", "add", name, "--role", role, "--config", str(cfg), stdin=pw + "\n")
        assert p.returncode == 0, p.stderr


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """One simulation worker (so that the queue's order shows), a simulation target, a rig target
    (nothing behind it: only the gate's refusals go there); students al and bo, instructor ivy."""
    tmp = tmp_path_factory.mktemp("lab")
    deploy, _, _ = rig_without_board(tmp)
    port = free_port()
    cfg = write_config(tmp / "lab.toml", port, tmp / "data", f"""
[targets.sim]
kind = "simulation"
deploy = "{NOMINAL}"
[targets.rig1]
kind = "rig"
deploy = "{deploy}"
""", extra="sim_workers = 1\nscenarios = [\"paper-nominal\", \"step-10cm\"]\nlaws = [\"bc\", \"ibc\", \"pid\", \"ntsmc\"]\n[quota]\nexperiments_per_day = 12\n")
    users(cfg, ("al", "student", "al-password"), ("bo", "student", "bo-password"), ("ivy", "instructor", "ivy-password"))
    svc = Service(cfg, port, tmp / "service.log").start()
    yield {"svc": svc, "cfg": cfg, "data": tmp / "data", "tmp": tmp, "url": f"http://127.0.0.1:{port}"}
    svc.stop()


def web(lab, name: str):
    w = lab["svc"].web()
    assert w.login(name, f"{name}-password").status == 303
    return w


def test_the_store_is_sqlite_in_wal_mode_with_a_schema_version(tmp_path):
    s = Store(tmp_path / "lab.sqlite3")
    assert s.version() == SCHEMA_VERSION
    assert s.db().execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    c = sqlite3.connect(tmp_path / "lab.sqlite3")
    c.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION + 1,))
    c.commit()
    with pytest.raises(StoreError, match="newer than this service"):
        Store(tmp_path / "lab.sqlite3")


def test_accounts_keep_only_a_scrypt_hash_and_read_the_password_from_stdin(tmp_path):
    port = free_port()
    cfg = write_config(tmp_path / "lab.toml", port, tmp_path / "data", f'[targets.sim]\nkind = "simulation"\ndeploy = "{NOMINAL}"\n')
    p = twotank_lab("user", "add", "cleo", "--role", "instructor", "--config", str(cfg), stdin="a-long-secret-9\n")
    assert p.returncode == 0 and "a-long-secret-9" not in p.stdout + p.stderr
    db = (tmp_path / "data" / "lab.sqlite3")
    row = sqlite3.connect(db).execute("SELECT role, pw_hash FROM users WHERE name = 'cleo'").fetchone()
    assert row[0] == "instructor" and row[1].startswith("scrypt$16384$8$1$")
    assert b"a-long-secret-9" not in db.read_bytes() + (db.parent / "lab.sqlite3-wal").read_bytes()
    assert twotank_lab("user", "add", "cleo", "--config", str(cfg), stdin="another-one-1\n").returncode == 1
    short = twotank_lab("user", "add", "dan", "--config", str(cfg), stdin="short\n")
    assert short.returncode == 2 and "at least 8 characters" in short.stderr
    assert twotank_lab("user", "list", "--config", str(cfg)).stdout.split() == ["cleo", "instructor"]
    assert twotank_lab("user", "remove", "cleo", "--config", str(cfg)).returncode == 0
    assert twotank_lab("user", "list", "--config", str(cfg)).stdout == ""


def test_an_experiment_is_a_twotank_run_and_keeps_its_files(lab):
    al = web(lab, "al")
    eid = al.submit(scenario="paper-nominal", target="sim", law="bc", duration_s="20", gains="k1_per_s = 0.06")
    s = al.wait_state(eid, ("completed",), 50)
    assert [t["state"] for t in s["transitions"]] == ["queued", "running", "completed"]
    d = lab["data"] / "experiments" / f"{eid:06d}"
    argv = json.loads((d / "command.json").read_text())
    assert argv[1:5] == ["-m", "agents.apps.cli", "run", str(NOMINAL)]  # the launcher of `twotank run`
    assert 'rigs.0.agents.controller.gains.k1_per_s=0.06' in argv and "duration_s=20.0" in argv
    summary = json.loads((d / "run" / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["runs"][0]["controller"] == "bc"
    man = json.loads((d / "run" / "manifest.json").read_text())
    assert man["operator"]["name"] == "al" and any(f"experiment #{eid}" in n for n in man["operator"]["notes"])
    page = al.get(f"/experiments/{eid}").text
    for f in ("paper-nominal.rrd", "paper-nominal.mcap", "manifest.json", "summary.json"):
        assert f"/experiments/{eid}/files/{f}" in page
    rrd = al.get(f"/experiments/{eid}/files/paper-nominal.rrd")
    assert rrd.status == 200 and rrd.body == (d / "run" / "paper-nominal.rrd").read_bytes()
    v = rrd_verify(d / "run" / "paper-nominal.rrd")
    assert v.returncode == 0, v.stderr
    deadline = time.monotonic() + 45  # the report's figures, made when first asked for
    while al.status(eid).get("report") != "ready":
        assert time.monotonic() < deadline, al.status(eid)
        time.sleep(0.3)
    page = al.get(f"/experiments/{eid}").text
    assert f"/experiments/{eid}/files/fig_levels.svg" in page and "IAE (cm·s)" in page
    svg = al.get(f"/experiments/{eid}/files/fig_levels.svg")
    assert svg.status == 200 and svg.headers["content-type"].startswith("image/svg+xml") and b"<svg" in svg.body


def test_a_student_sees_and_cancels_only_their_own_and_an_instructor_reorders(lab):
    al, bo, ivy = web(lab, "al"), web(lab, "bo"), web(lab, "ivy")
    ids = [al.submit(scenario="step-10cm", target="sim", law="ibc", duration_s="15") for _ in range(4)]
    assert bo.get(f"/experiments/{ids[1]}").status == 404
    r = bo.post(f"/experiments/{ids[1]}/cancel", {})
    assert r.status == 404 and f"no experiment #{ids[1]} of yours" in r.msg
    assert bo.get(f"/experiments/{ids[1]}/status.json").status == 404
    assert all(f"/experiments/{i}\"" not in bo.get("/experiments").text for i in ids)  # no link to another's
    assert all(f"/experiments/{i}\"" in ivy.get("/experiments").text for i in ids)
    assert bo.post(f"/experiments/{ids[3]}/move?to=front", {}).status == 403
    assert ivy.post(f"/experiments/{ids[3]}/move?to=front", {}).status == 303  # ids[0] runs; ids[3] next
    assert al.post(f"/experiments/{ids[2]}/cancel", {}).status == 303
    assert al.status(ids[2])["state"] == "cancelled"
    assert al.post(f"/experiments/{ids[2]}/cancel", {}).status == 409  # only a queued one
    done = {i: al.wait_state(i, ("completed",), 50) for i in (ids[0], ids[3], ids[1])}
    started = {i: next(t["at"] for t in s["transitions"] if t["state"] == "running") for i, s in done.items()}
    assert started[ids[0]] < started[ids[3]] < started[ids[1]]  # the instructor moved ids[3] to the front


def test_the_gate_refuses_on_a_rig_with_its_reasons_and_costs_no_rig_time(lab):
    al = web(lab, "al")
    eid = al.submit(scenario="paper-nominal", target="rig1", law="ntsmc", duration_s="300")
    s = al.wait_state(eid, ("refused",), 30)
    assert [t["state"] for t in s["transitions"]] == ["queued", "gating", "refused"]
    assert not s["verdict"]["passed"] and any("TV(u)" in r for r in s["verdict"]["reasons"])
    assert s["verdict"]["figures"]["tv_v_per_s_max"] > 25 and s["verdict"]["figures"]["plants"] == 1000
    assert not (lab["data"] / "experiments" / f"{eid:06d}" / "run").exists()  # nothing was started
    page = al.get(f"/experiments/{eid}").text
    assert "Safety gate: refused" in page and "TV(u)" in page


def test_an_uploaded_law_is_gated_on_a_rig_in_its_own_limited_process_and_refused_with_its_reasons(lab, tmp_path):
    """The user's PI with its error's sign flipped passes the contract (it is a law) and drains the
    tanks: the gate, run in a limited child process (an upload is never imported by the service),
    refuses it on the rig target with its reasons; nothing is started."""
    wrong = MY_PI.replace("    e = reference.r - sample.h1\n", "    e = sample.h1 - reference.r\n", 1)
    wrong = wrong.replace("P.kp * (reference.r - sample.h1)", "P.kp * (sample.h1 - reference.r)", 1)  # bumpless too
    assert wrong.count("sample.h1 - reference.r") == 2
    seen = tmp_path / "imported-by.txt"
    al = web(lab, "al")
    eid = al.submit(scenario="paper-nominal", target="rig1", law="", duration_s="300",
                    files={"law_file": ("wrong_sign.py", marked(seen, wrong).encode())})
    s = al.wait_state(eid, ("refused",), 60)
    assert [t["state"] for t in s["transitions"]] == ["queued", "gating", "refused"]
    v = s["verdict"]
    assert not v["passed"] and any(r.startswith("tank 2 runs dry") for r in v["reasons"]), v
    assert "law my_pi" in v["gate"] and "1000 plants" in v["gate"]
    assert not (lab["data"] / "experiments" / f"{eid:06d}" / "run").exists()
    rows = [ln.split(" ", 3) for ln in seen.read_text().splitlines()]
    assert sorted(r[3] for r in rows) == ["law check", "law gate"], rows  # its two limited children only
    assert lab["svc"].proc.pid not in {int(r[0]) for r in rows} and all(0 < int(r[1]) <= 2048 << 20 for r in rows)


def test_an_instructor_sets_a_quota_and_the_next_submission_is_refused(lab):
    ivy, bo = web(lab, "ivy"), web(lab, "bo")
    n = sqlite3.connect(lab["data"] / "lab.sqlite3").execute(
        "SELECT COUNT(*) FROM experiments e JOIN users u ON u.id = e.user_id WHERE u.name = 'bo'").fetchone()[0]
    assert ivy.post("/admin/quota", {"user": "bo", "experiments_per_day": str(n), "rig_minutes_per_week": ""}).status == 303
    r = bo.post("/experiments", {"scenario": "paper-nominal", "target": "sim", "law": "bc", "duration_s": "5"},
                files={"law_file": ("", b"")})
    assert r.status == 429 and f"your quota is {n} a day" in r.msg
    assert ivy.post("/admin/quota", {"user": "bo", "experiments_per_day": "", "rig_minutes_per_week": "0.1"}).status == 303
    r = bo.post("/experiments", {"scenario": "paper-nominal", "target": "rig1", "law": "bc", "duration_s": "30"},
                files={"law_file": ("", b"")})
    assert r.status == 429 and "rig minutes this week" in r.msg


def test_lab_submit_with_an_api_token_waits_for_the_end(lab, tmp_path):
    tok = twotank_lab("token", "add", "bo", "--config", str(lab["cfg"]))
    assert tok.returncode == 0
    exp = tmp_path / "exp.toml"
    exp.write_text('scenario = "step-10cm"\ntarget = "sim"\nlaw = "pid"\nduration_s = 10.0\n'
                   'points = [[0.0, 4.0], [10.0, 6.0]]\n')
    env = {**lab_env(), "TWOTANK_LAB_TOKEN": tok.stdout.strip()}
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "lab", "submit", "--server", lab["url"], str(exp), "--wait"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=55)
    assert p.returncode == 0 and "completed" in p.stdout, p.stdout + p.stderr
    bad = subprocess.run([sys.executable, "-m", "agents.apps.cli", "lab", "submit", "--server", lab["url"], str(exp)],
                         cwd=ROOT, env={**lab_env(), "TWOTANK_LAB_TOKEN": "not-a-token"}, capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "401" in bad.stderr and "not known" in bad.stderr


def test_a_cut_recording_is_rebuilt_from_its_archive_with_twotank_export(lab, tmp_path):
    src = next(p for p in sorted((lab["data"] / "experiments").glob("*/run")) if (p / "paper-nominal.mcap").is_file())
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(src / "paper-nominal.mcap", run)
    whole = (src / "paper-nominal.rrd").read_bytes()
    (run / "paper-nominal.rrd").write_bytes(whole[: len(whole) // 2])  # as a kill -9 leaves it
    note = recover_recordings(run)
    assert "recovered from paper-nominal.mcap with twotank export" in note
    v = rrd_verify(run / "paper-nominal.rrd")
    assert v.returncode == 0, v.stderr
    assert (run / "paper-nominal.cut.rrd").is_file()  # the cut one is kept beside it


def marked(seen: Path, law: str = MY_PI) -> str:
    """``law`` behind a top level that appends a line per process that imports it to ``seen``: its
    pid, address-space and CPU limits, and the first two words of its twotank command line."""
    return ('import os, resource, sys\n'
            f'with open({str(seen)!r}, "a") as _f:\n'
            '    _f.write(f"{os.getpid()} {resource.getrlimit(resource.RLIMIT_AS)[0]} '
            '{resource.getrlimit(resource.RLIMIT_CPU)[0]} {\' \'.join(sys.argv[1:3])}\\n")\n') + law


def test_an_uploaded_law_runs_only_in_its_experiments_controller_and_check_under_limits(lab, tmp_path):
    """A user's law file (the contract of docs/laws.md) on the simulation target: checked, queued,
    run by the controller. The processes that import it are its check's limited child and its
    experiment's controller agent, each under its CPU and memory limits: never the service, the
    launcher or another agent of the run (they load the deploy file and only read the law file)."""
    seen = tmp_path / "imported-by.txt"
    law = marked(seen)
    al = web(lab, "al")
    eid = al.submit(scenario="step-10cm", target="sim", law="", duration_s="10", files={"law_file": ("my_pi.py", law.encode())})
    s = al.wait_state(eid, ("completed",), 50)
    d = lab["data"] / "experiments" / f"{eid:06d}"
    assert (d / "law.py").read_text() == law
    summary = json.loads((d / "run" / "summary.json").read_text())
    assert summary["runs"][0]["controller"] == "my_pi", s
    rows = [ln.split(" ", 3) for ln in seen.read_text().splitlines()]
    pids = {int(r[0]) for r in rows}
    assert lab["svc"].proc.pid not in pids  # never imported by the service itself
    assert sorted(r[3] for r in rows) == ["agent controller", "law check"], rows  # no other process imported it
    assert all(0 < int(r[1]) <= 2048 << 20 and int(r[2]) > 0 for r in rows), rows  # each under its limits


def _db(path: Path, q: str) -> list:
    c = sqlite3.connect(path)
    try:
        return c.execute(q).fetchall()
    finally:
        c.close()


@pytest.mark.realtime
def test_kill_9_mid_run_leaves_the_run_interrupted_with_its_recording_and_the_queue_as_it_was(tmp_path):
    port = free_port()
    cfg = write_config(tmp_path / "lab.toml", port, tmp_path / "data", f"""
[targets.rt]
kind = "simulation"
deploy = "{ROOT / 'deploy' / 'paper-realtime.toml'}"
""", extra="sim_workers = 1\n")
    users(cfg, ("al", "student", "al-password"))
    svc = Service(cfg, port, tmp_path / "service.log").start()
    try:
        al = svc.web()
        al.login("al", "al-password")
        ids = [al.submit(scenario="paper-nominal", target="rt", law="bc", duration_s=d) for d in ("60", "5", "5")]
        al.wait_state(ids[0], ("running",), 20)
        run = tmp_path / "data" / "experiments" / f"{ids[0]:06d}" / "run"
        deadline = time.monotonic() + 30
        while not list(run.glob("*.rrd")) or (run / "summary.json").exists():
            assert time.monotonic() < deadline
            time.sleep(0.2)
        time.sleep(2.0)  # a few seconds of samples recorded
        launcher = _db(tmp_path / "data" / "lab.sqlite3", f"SELECT pid FROM experiments WHERE id = {ids[0]}")[0][0]
        svc.stop(signal.SIGKILL)
        states = dict(_db(tmp_path / "data" / "lab.sqlite3", "SELECT id, state FROM experiments"))
        assert states == {ids[0]: "running", ids[1]: "queued", ids[2]: "queued"}  # what the dead service left
        svc.start()
        s = al.wait_state(ids[0], ("interrupted",), 60)
        assert "the service stopped while it ran" in s["message"]
        with pytest.raises(ProcessLookupError):
            os.kill(launcher, 0)  # the launcher was stopped (its SIGTERM when the service died)
        rrd = next(run.glob("*.rrd"))
        v = rrd_verify(rrd)
        assert v.returncode == 0, v.stderr
        hist = {i: [t["state"] for t in al.status(i)["transitions"]] for i in ids[1:]}
        assert all(h[0] == "queued" and "interrupted" not in h for h in hist.values()), hist  # queued ones kept
    finally:
        svc.stop()
