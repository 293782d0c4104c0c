"""How a lab's processes live and end (agents/bus/lifecycle.py, the launcher's supervisor and guard),
tried as the issue's reporter did: real processes killed with SIGKILL, a real router killed and
started again on its port, the launcher's own stderr and the run's directory read back.

- kill -9 of ``twotank run``: every agent it started stops (they follow its liveliness token), the
  recorder closes its files (``rerun rrd verify``), its router goes too, and the run's directory gets
  its summary, ``aborted: launcher lost at t = …`` (the guard; ``twotank export DIR --summary``);
- a router restarted mid-run: the events the agents published meanwhile reach events.jsonl and the
  archive, and the summary's watchdog trips are the trips in the events;
- the router ``twotank run`` started dies: the run is ended naming the router;
- an agent of another host (``twotank run --host``) that goes away and comes back: both said; those
  agents, started by hand, take part in the next run without anyone touching them.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agents.bus.lifecycle import Outbox, RunWatch, SeenOnce
from agents.shells.recorder import archive
from labnet import free_port, wait_for
from procs import stop
from test_agents_safety import REALTIME, ROOT, Lab, _pid_of
from twotank_msgs.codec import Decoder

WATCHDOG_KINDS = ("watchdog.controller_lost", "watchdog.stale")


def _events(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines() if x.strip()]


def _procs_with(text: str) -> list[int]:
    """Pids of the processes whose command line holds ``text``."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
                state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if text in cmd and state != "Z" and int(d.name) != os.getpid():
                pids.append(int(d.name))
    return pids


# --- the pure rules ------------------------------------------------------------------------------


def test_run_watch_tells_the_launchers_end_from_a_router_outage():
    w = RunWatch(held=True, now=0.0, confirm_s=0.3, rejoin_s=3.0, outage_s=30.0, start_s=60.0)
    assert w.check(59.0) is None and w.check(60.0) == "the launcher's token never came (60 s)"
    w.token(True, 1.0)
    w.token(False, 10.0)  # gone while the link holds: the launcher's session is gone
    assert w.check(10.2) is None and w.check(10.3) == "launcher lost"
    nxt = RunWatch(held=False, now=0.0)
    nxt.token(True, 1.0)
    nxt.token(False, 10.0)
    nxt.token(True, 10.1)  # the next run's launcher, at once: this run is over all the same
    assert nxt.check(12.0) == "launcher lost"
    w = RunWatch(held=True, now=0.0)
    w.token(True, 1.0)
    w.token(False, 10.0)  # the router went, every token with it (the DELETE may come first)
    w.link(False, 10.01)
    assert w.check(20.0) is None
    w.link(True, 21.0)  # the router is back: the launcher's session reconnects by itself
    assert w.check(23.9) is None
    w.token(True, 22.0)
    assert w.check(40.0) is None
    w.link(False, 49.9)
    w.token(False, 50.0)
    assert w.check(79.8) is None and w.check(80.0).startswith("launcher lost (no router for 30 s)")
    free = RunWatch(held=False, now=0.0)
    assert free.check(1000.0) is None  # an agent of another host waits for its first run
    free.token(True, 1.0)
    free.link(False, 2.0)
    free.token(False, 2.0)
    assert free.check(1000.0) is None  # and for its router, as long as it takes
    free.link(True, 1000.0)
    assert free.check(1002.9) is None
    assert free.check(1003.0) == "launcher lost (its token did not come back with the router)"


def test_outbox_resends_what_the_outage_swallowed_once_the_link_settles_and_counts_drops():
    box = Outbox(window_s=1.0, settle_s=2.0, capacity=3)
    box.sent(b"old", 0.0, True)
    box.sent(b"just before", 9.5, True)
    box.link(False, 10.0)  # seen down: the last second is sent again
    box.sent(b"during 1", 10.5, False)
    box.sent(b"during 2", 11.0, False)
    assert box.due(11.5) == [] and box.waiting() == 3
    box.link(True, 12.0)
    box.sent(b"back", 12.5, True)  # the others may not be back yet: again after the settle too
    assert box.due(13.9) == []
    assert box.due(14.0) == [b"during 1", b"during 2", b"back"] and box.dropped == 1 and box.resent == 3
    assert box.due(20.0) == []
    seen = SeenOnce(capacity=2)
    assert seen.first(b"a") and not seen.first(b"a") and seen.first(b"b") and seen.first(b"c")
    assert seen.first(b"a") and seen.copies == 1  # the oldest was forgotten


# --- kill -9 of the launcher --------------------------------------------------------------------


def test_kill_9_of_the_launcher_stops_its_lab_and_leaves_a_summary(tmp_path, env):
    lab = Lab(tmp_path, *REALTIME, "duration_s=40")
    port = f'router.listen=["tcp/127.0.0.1:{lab.port}"]'
    try:
        lab.wait_seq(30)
        started = _procs_with(port)
        assert len(started) >= 6, started  # the router and the five agents
        os.kill(lab.proc.pid, signal.SIGKILL)
        lab.proc.wait(10)
        k_kill = lab.levels[-1].seq
        gone = wait_for(lambda: not _procs_with(port), timeout_s=30)
        left = _procs_with(port)
        summary_in = wait_for(lambda: (lab.out / "summary.json").exists(), timeout_s=30)
    finally:
        for pid in _procs_with(port):  # never leave a lab behind, even when the test fails
            os.kill(pid, signal.SIGKILL)
        lab.close()
    assert gone, f"still running after the launcher's death: {left}"
    assert max(lv.seq for lv in lab.levels) < k_kill + 20  # the plant stopped, it did not run on to 400
    assert summary_in, "no summary.json"
    summary = json.loads((lab.out / "summary.json").read_text())
    assert summary["status"].startswith("aborted: launcher lost at t = "), summary["status"]
    t = float(summary["status"].rsplit("= ", 1)[1].split()[0])
    assert k_kill * 0.1 - 1.0 <= t <= k_kill * 0.1 + 2.0, (t, k_kill)
    assert summary["recording"]["complete"], summary["recording"]
    rrd = next(lab.out.glob("*.rrd"))
    v = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)],
                       capture_output=True, text=True, env=env)
    assert v.returncode == 0, v.stderr
    lost = {e["source"] for e in _events(lab.out) if e["kind"] == "launcher.lost"}
    assert {"plant", "controller", "scheduler", "metrics"} <= lost, lost
    plant_log = (lab.out / "logs" / "nominal.plant.log").read_text()
    assert "launcher lost: stopping" in plant_log and plant_log.rstrip().endswith("closed")
    assert "its agents stop by themselves" in (lab.out / "logs" / "guard.log").read_text()
    # after the fact, the same verb: it will not replace the summary, and with --force writes the same
    again = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", str(lab.out), "--summary"],
                           capture_output=True, text=True, env=env, cwd=ROOT)
    assert again.returncode == 2 and "exists" in again.stderr
    forced = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", str(lab.out), "--summary", "--force"],
                            capture_output=True, text=True, env=env, cwd=ROOT)
    assert forced.returncode == 0, forced.stderr
    assert json.loads((lab.out / "summary.json").read_text())["status"] == summary["status"]


def test_kill_9_of_the_launcher_of_a_rig_run_sets_the_rig_safe(tmp_path, env):
    """deploy/rig-emulated.toml (the rig bridge on the emulated board): the launcher killed mid-run,
    the bridge stops through its safe path (pump 0 V, outputs safe) and every process goes."""
    out = tmp_path / "out"
    run = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "run", "deploy/rig-emulated.toml", "--out", str(out),
                            "--no-progress", "--set", "duration_s=60"], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    children: list[int] = []
    try:
        rig_log = out / "logs" / "nominal.plant.log"
        assert wait_for(lambda: rig_log.exists() and b"serial.connected" in rig_log.read_bytes(), 60), \
            rig_log.read_text() if rig_log.exists() else "no rig log"
        time.sleep(2.0)
        children = [p for p in _procs_with("agents.apps.cli") if _parent(p) == run.pid]
        os.kill(run.pid, signal.SIGKILL)
        run.wait(10)
        gone = wait_for(lambda: not [p for p in children if _alive(p)], timeout_s=30)
        summary_in = wait_for(lambda: (out / "summary.json").exists(), timeout_s=30)
    finally:  # never leave a lab behind, even when the test fails
        for p in [c for c in children if _alive(c)] + _procs_with(str(out)):
            os.kill(p, signal.SIGKILL)
        if run.poll() is None:
            run.kill()
        run.stderr.close()
    assert len(children) >= 6, children  # the router and the five agents
    assert gone, [p for p in children if _alive(p)]
    text = rig_log.read_text()
    assert text.index("launcher lost: stopping") < text.index("pump 0 V and every output safe (launcher lost)")
    assert json.loads((out / "summary.json").read_text())["status"].startswith("aborted: launcher lost")


def _parent(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return -1


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# --- a router restarted mid-run -----------------------------------------------------------------


class Router:
    """``twotank router`` on a fixed port, started again on it at will."""

    def __init__(self, port: int, log: Path, env: dict):
        self.port, self.log, self.env, self.proc = port, log, env, None

    def start(self) -> None:
        n = self.log.read_bytes().count(b"router listening") if self.log.exists() else 0
        f = open(self.log, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen",
                                      f"tcp/127.0.0.1:{self.port}"], stdout=f, stderr=subprocess.STDOUT,
                                     env=self.env, cwd=ROOT)
        f.close()
        assert wait_for(lambda: self.log.read_bytes().count(b"router listening") > n, 20), self.log.read_text()

    def kill9(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)


def test_events_published_while_the_router_is_down_reach_the_record(tmp_path, env):
    """The reporter's case: the router killed mid-run, started again 1.5 s later. The plant sees the
    controller's token go (with the router) and says so, watchdog.controller_lost, into a link that
    is down; that event and the others of the outage are in events.jsonl and the archive, and the
    summary's watchdog trips are the trips in the events."""
    port = free_port()
    router = Router(port, tmp_path / "router.log", env)
    router.start()
    out = tmp_path / "out"
    run = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out",
                            str(out), "--no-progress", *[a for s in (*REALTIME, "duration_s=12", "router.start=false",
                                                                      f'zenoh.connect=["tcp/127.0.0.1:{port}"]')
                                                         for a in ("--set", s)]],
                           cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(lambda: (out / "logs" / "nominal.plant.log").exists() and
                        b"up: starting" in (out / "logs" / "nominal.plant.log").read_bytes(), 60)
        time.sleep(3.0)
        router.kill9()
        time.sleep(1.5)
        router.start()
        _, err = run.communicate(timeout=60)
    finally:
        stop([run, router.proc])
    assert run.returncode == 0, err
    assert "the router (tcp/127.0.0.1:" in err and "went away" in err and "the router is back" in err
    assert "lost at t" not in err  # no agent blamed for the router's outage
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed"
    events = _events(out)
    outage = [e for e in events if e["source"] == "plant" and e["kind"] in ("watchdog.controller_lost", "agent.lost")]
    assert {e["kind"] for e in outage} == {"watchdog.controller_lost", "agent.lost"}, [e["kind"] for e in events]
    end = next(e for e in events if e["kind"] == "run.end")
    trips = [e for e in events if e["kind"] in WATCHDOG_KINDS]
    assert end["data"]["watchdog_trips"] == len(trips) >= 1, (end["data"], [e["kind"] for e in trips])
    counted = sum(summary["events"].get(k, {}).get("published", 0) for k in WATCHDOG_KINDS)
    assert counted == len(trips)
    assert len({json.dumps(e, sort_keys=True) for e in events}) == len(events)  # each once
    dec = Decoder("events")
    archived = [dec.decode(r.data) for r in archive.iter_records(next(out.glob("*.mcap"))) if r.key.endswith("/events")]
    assert sum(e.kind == "watchdog.controller_lost" for e in archived) == 1
    assert sum(e.kind in WATCHDOG_KINDS for e in archived) == len(trips)
    logs = "".join(p.read_text() for p in (out / "logs").glob("*.log"))
    assert "router link back:" in logs and "sent again" in logs


def test_the_router_the_launcher_started_dies_the_run_names_the_router(tmp_path):
    lab = Lab(tmp_path, *REALTIME, "duration_s=30")
    try:
        lab.wait_seq(15)
        os.kill(_pid_of("agents.apps.cli router", f"tcp/127.0.0.1:{lab.port}"), signal.SIGKILL)
        rc, err = lab.finish(timeout_s=60)
    finally:
        lab.close()
    assert rc == 1, err
    summary = json.loads((lab.out / "summary.json").read_text())
    assert summary["status"].startswith("aborted: router lost at t = "), summary["status"]
    assert "the router died" in err and "went away" not in err, err


# --- a lab across hosts, on one host: agents started by hand, the launcher with --host ----------


def _remote(name: str, kind: str, port: int, log: Path, env: dict, sets: list[str]) -> subprocess.Popen:
    """An agent of another host, started by hand as docs/lab-network.md says (with --connect)."""
    f = open(log, "ab")
    p = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "agent", kind, "--config", "deploy/lab-example.toml",
                          "--name", name, "--connect", f"tcp/127.0.0.1:{port}",
                          *[a for s in sets for a in ("--set", s)]],
                         stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    f.close()
    return p


def test_an_agent_of_another_host_is_reported_lost_and_back_and_the_agents_serve_the_next_run(tmp_path, env):
    """deploy/lab-example.toml on one host, in the clear (no TLS): a router, the rig PC's and the
    control PC's agents started by hand, ``twotank run --host lab-host`` twice. In the first run the
    controller is killed and started again: the launcher says it went away and that it is back. The
    second run needs no one to touch the agents: it completes."""
    port = free_port()
    router = Router(port, tmp_path / "router.log", env)
    router.start()
    sets = ['zenoh.credentials=""', 'zenoh.tls_ca=""', f'zenoh.connect=["tcp/127.0.0.1:{port}"]',
            'rigs.0.agents.recorder.grpc=""', "duration_s=8", 'rigs.0.agents.controller.law="constant"',
            "rigs.0.agents.controller.gains.u_v=6.0"]
    agents = {n: _remote(n, n, port, tmp_path / f"{n}.log", env, sets) for n in ("plant", "controller", "scheduler",
                                                                               "metrics")}

    def launch(out: Path) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "run", "deploy/lab-example.toml", "--host",
                                 "lab-host", "--out", str(out), "--no-progress",
                                 *[a for s in sets for a in ("--set", s)]],
                                cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = launch(tmp_path / "run1")
        assert wait_for(lambda: b"up: starting" in (tmp_path / "plant.log").read_bytes(), 60)
        time.sleep(1.0)
        agents["controller"].send_signal(signal.SIGKILL)
        agents["controller"].wait(10)
        agents["controller"] = _remote("controller", "controller", port, tmp_path / "controller.2.log", env, sets)
        _, err1 = first.communicate(timeout=60)
        second = launch(tmp_path / "run2")
        _, err2 = second.communicate(timeout=60)
        alive = {n: p.poll() is None for n, p in agents.items()}
    finally:
        stop([*agents.values(), router.proc])
    assert first.returncode == 0, err1
    assert "agent rig1/controller (host 'control-pc') went away" in err1, err1
    assert "agent rig1/controller (host 'control-pc') is back after" in err1, err1
    assert second.returncode == 0, err2
    assert alive == dict.fromkeys(agents, True)  # the same processes served both runs
    for run in ("run1", "run2"):
        assert json.loads((tmp_path / run / "summary.json").read_text())["status"] == "completed"
    plant_log = (tmp_path / "plant.log").read_text()
    assert "ready for the next run" in plant_log
    assert all(p.returncode == 0 for p in agents.values()), {n: p.returncode for n, p in agents.items()}
