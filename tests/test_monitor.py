"""``twotank monitor``: against a live realtime run through the secure lab router (launcher, TLS,
per-role credentials, ACL — deploy/lab-secure.toml), in --once mode; the dashboard's counting on
synthetic input; the flicker-free frame; and read-only by construction (no write call in the source)."""

from __future__ import annotations

import ast
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agents.apps import monitor
from agents.bus.deploy import load_deploy
from agents.kernels.reference import reference, table
from agents.bus import secrets
from labnet import REPO, ROUTER_LAB, make_certs, wait_for
from twotank_msgs import keys
from twotank_msgs.codec import encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Event, Levels, Pump
from procs import stop


def secure_lab_files(tmp: Path) -> tuple[Path, Path, Path]:
    """(secrets dir, certs dir, router config): router-lab.json5 with its paths pointed at ``tmp``."""
    sdir, certs = tmp / "secrets", tmp / "certs"
    secrets.init(sdir)
    make_certs(certs, "router")
    text = ROUTER_LAB.read_text()
    assert "secrets/zenoh/certs/" in text and "secrets/zenoh/router-users.txt" in text
    text = text.replace("secrets/zenoh/certs/", f"{certs}/").replace("secrets/zenoh/", f"{sdir}/")
    cfg = tmp / "router.json5"
    cfg.write_text(text)
    return sdir, certs, cfg


def run_monitor(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", "monitor", *args], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=REPO)


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """`twotank run deploy/lab-secure.toml` (realtime, 40 s) through a TLS router with ACL."""
    tmp = tmp_path_factory.mktemp("monitor")
    sdir, certs, cfg = secure_lab_files(tmp)
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    log = open(tmp / "run.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "agents.apps.cli", "run", str(REPO / "deploy" / "lab-secure.toml"), "--out", str(tmp / "run"),
         "--set", "duration_s=40", "--set", f"router.config={cfg}",
         "--set", f"zenoh.credentials={sdir}/{{kind}}.toml", "--set", f"zenoh.tls_ca={certs}/ca.pem"],
        stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    try:
        up = wait_for(lambda: re.search(r"agents up .*via (tls/127\.0\.0\.1:\d+)", (tmp / "run.log").read_text())
                      or proc.poll() is not None, timeout_s=60)
        m = re.search(r"via (tls/127\.0\.0\.1:\d+)", (tmp / "run.log").read_text())
        assert up and m and proc.poll() is None, (tmp / "run.log").read_text()
        yield m.group(1), sdir, certs
    finally:
        stop([proc], signal.SIGINT, timeout_s=30)
        log.close()


def test_monitor_once_shows_agents_levels_and_pump(live_run):
    endpoint, sdir, certs = live_run
    r = run_monitor("--connect", endpoint, "--rig", "bench1", "--credentials", str(sdir / "monitor.toml"),
                    "--ca", str(certs / "ca.pem"), "--once", "--wait-s", "2")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for agent in ("plant", "controller", "scheduler", "metrics"):  # up before the monitor: liveliness history
        assert re.search(rf"^\s+{agent}\s+up\b", out, re.M), out
    m = re.search(r"levels\s+h1\s+([\d.]+) cm\s+h2\s+([\d.]+) cm", out)
    assert m and 0.0 <= float(m.group(1)) <= 30.0, out
    p = re.search(r"pump\s+([\d.]+) V", out)
    assert p and 0.0 <= float(p.group(1)) <= 12.0, out
    assert re.search(r"^\s+levels\s+(\d+)\s+(\d+)", out, re.M)  # a count and a seq
    assert "lost 0" in out and "\x1b[" not in out  # --once is plain text
    # Joined after the scheduler's first window: r is shown at the levels' time all the same (the
    # controller's message carries it), not "r -" for the 10-20 s until the next refill.
    t_lv = float(re.search(r"^\s+levels\s+\d+\s+\d+\s+([\d.]+)", out, re.M).group(1))
    rm = re.search(r"r\s+([\d.]+) cm \(t ([\d.]+) s\)", out)
    assert rm, out
    scen = load_deploy(REPO / "deploy" / "lab-secure.toml", ["duration_s=40"]).scenarios["bench1"]
    assert abs(float(rm.group(2)) - t_lv) <= 0.25, out
    assert float(rm.group(1)) == pytest.approx(reference(float(rm.group(2)), table(scen.reference)).r, abs=0.006)


def test_monitor_with_wrong_credentials_is_refused(live_run, tmp_path):
    endpoint, sdir, certs = live_run
    secrets.init(tmp_path, ["monitor"])  # another password for the same user
    r = run_monitor("--connect", endpoint, "--credentials", str(tmp_path / "monitor.toml"), "--ca",
                    str(certs / "ca.pem"), "--once", "--connect-timeout-s", "1")
    assert r.returncode == 1 and "cannot connect" in r.stderr and "bench1" not in r.stdout


def test_dashboard_counts_gaps_bad_messages_and_events():
    d = monitor.Dashboard("tcp/x", "r1")
    now = time.time()
    lv = keys.stream("r1", Stream.LEVELS)
    d.ingest(("alive", keys.alive("r1", "plant"), True, now))
    d.ingest(("alive", keys.alive("r1", "controller"), True, now))
    for seq in (0, 1, 2, 5, 6, 4):  # 3 and 4 missing, then a stale 4
        d.ingest(("data", lv, encode(Levels(t=seq * 0.1, seq=seq, h1=10.0, h2=12.0, u_applied=7.0)), now))
    d.ingest(("data", keys.stream("r1", Stream.PUMP), b"\xc1garbage", now))
    d.ingest(("data", keys.stream("r1", Stream.PUMP), encode(Pump(t=0.6, seq=6, u=7.5, source="controller")), now))
    d.ingest(("data", keys.stream("r1", Stream.EVENTS),
              encode(Event(t=0.6, seq=6, source="plant", kind="watchdog.stale", severity="warning", message="m")), now))
    d.ingest(("alive", keys.alive("r1", "controller"), False, now))
    r = d.rigs["r1"]
    assert (r.lost, r.stale, r.bad, r.warnings, r.safety) == (2, 1, 1, 1, 1)
    text = "\n".join(d.frame(now + 1.0, dropped=3))
    assert re.search(r"controller\s+GONE", text) and re.search(r"plant\s+up", text)
    assert "pump  7.50 V (controller)" in text and "h1  10.00 cm" in text
    assert "lost 2  stale 1  bad 1  warnings 1  errors 0  safety 1  dashboard drops 3" in text
    assert "watchdog.stale" in text


def test_frame_is_redrawn_in_place_without_clearing_the_screen():
    lines = ["x" * 300, "short", *[f"line {i}" for i in range(100)]]
    s = monitor.render_ansi(lines, width=80, height=24)
    assert s.startswith(monitor.HOME) and s.endswith(monitor.EOS)
    assert "\x1b[2J" not in s  # a full clear between frames is what flickers
    rows = s[len(monitor.HOME):].split("\n")[:-1]
    assert len(rows) == 23 and all(row.endswith(monitor.EOL) for row in rows)
    assert all(len(row) - len(monitor.EOL) <= 80 for row in rows)


def test_monitor_is_read_only_by_construction():
    """No call in agents/apps/monitor.py can write to the bus: no put/delete/get, publisher, queryable,
    querier or liveliness token."""
    tree = ast.parse(Path(monitor.__file__).read_text())
    forbidden = {"put", "delete", "declare_publisher", "declare_queryable", "declare_querier", "declare_token",
                 "reply", "reply_err"}
    calls = {n.func.attr for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}
    # queue.put_nowait / get_nowait are the hand-off to the UI thread, not the bus.
    assert calls & forbidden == set(), calls & forbidden
    gets = [ast.unparse(n.func.value) for n in ast.walk(tree)
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "get"]
    assert not [g for g in gets if "session" in g or "liveliness" in g], gets  # dict.get only
    assert {"declare_subscriber", "liveliness"} <= calls
