"""The lab across hosts, on hosts made of network namespaces (bench/netlab.py): router host, rig PC,
control PC and a colleague's laptop, each its own network stack, joined by a bridge; the secure
configuration (TLS certificates naming the router host's address, per-role credentials, ACL);
faults between the hosts. Every process is started by the commands of docs/lab-network.md's "The lab
across hosts" (read by bench/netlab_run.documented_lab), run as written on its host with LAB set to
the router host's address, the runs shortened by
``--set duration_s``. Also the systemd units, checked with ``systemd-analyze verify``.

Namespaces need root and iproute2: where they are not available the tests say why and skip,
except under CI=true, where that is a failure (.ci/run runs as root and installs iproute2).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import netlab  # noqa: E402
from netlab import NetLab  # noqa: E402

OK, WHY = netlab.available()
if not OK and os.environ.get("CI") == "true":
    raise RuntimeError(f"CI=true but network namespaces are not available: {WHY}")
needs_netns = pytest.mark.skipif(not OK, reason=f"network namespaces not available here: {WHY}")


def namespaces() -> set[str]:
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True)
    return {line.split()[0] for line in r.stdout.splitlines() if line.strip()}


@needs_netns
def test_hosts_are_separate_stacks_linked_by_a_cable_that_can_be_pulled_and_nothing_is_left():
    with NetLab(hosts=("a", "b", "c")) as lab:
        made = {lab.ns(h) for h in lab.hosts} | {lab.switch}
        assert made <= namespaces()
        srv = lab.popen("a", [sys.executable, "-c",
                              "import socket,time\ns=socket.socket();s.bind(('0.0.0.0',7447));s.listen()\n"
                              "print('up',flush=True);time.sleep(30)"], stdout=subprocess.PIPE, text=True)
        try:
            assert srv.stdout.readline().strip() == "up"
            assert lab.reachable("b", "a", 7447) and lab.reachable("c", "a", 7447)
            # Each host has its own 127.0.0.1: the listener on a is not on b's loopback.
            code = "import socket,sys\ns=socket.socket();sys.exit(s.connect_ex(('127.0.0.1',7447)) == 0)"
            assert lab.run("b", [sys.executable, "-c", code]).returncode == 0
            # No route out of the lab: only the lab's own /24 on eth0, no default route.
            routes = lab.run("b", ["ip", "route"], capture_output=True, text=True).stdout
            assert "default" not in routes and f"{netlab.SUBNET}.0/24 dev eth0" in routes
            lab.cut("b")
            assert not lab.reachable("b", "a", 7447, timeout_s=0.5)
            assert lab.reachable("c", "a", 7447)  # the others keep their cables
            lab.restore("b")
            assert lab.reachable("b", "a", 7447, timeout_s=3.0)
        finally:
            srv.kill()
            srv.wait()
    assert not (made & namespaces()), "namespaces left behind"


@needs_netns
def test_namespaces_are_removed_when_the_block_fails_and_stale_ones_are_collected():
    lab = NetLab(hosts=("x",))
    with pytest.raises(RuntimeError):
        with lab:
            assert lab.ns("x") in namespaces()
            raise RuntimeError("a failing test")
    assert lab.ns("x") not in namespaces() and lab.switch not in namespaces()
    # A lab whose creator died (kill -9) is collected by remove_stale(); a live one is not.
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = f"{netlab.PREFIX}{int(dead.stdout)}-x"
    subprocess.run(["ip", "netns", "add", stale], check=True)
    with NetLab(hosts=("y",)) as live:
        removed = netlab.remove_stale()
        assert stale in removed and stale not in namespaces()
        assert live.ns("y") in namespaces()


def test_bad_host_names_are_refused_naming_them():
    with pytest.raises(ValueError, match="'Rig-PC'"):
        NetLab(hosts=("Rig-PC",))
    with pytest.raises(KeyError, match="no host 'nope'"):
        NetLab(hosts=("a",)).ns("nope")


SYSTEMD_VERIFY = shutil.which("systemd-analyze")


@pytest.mark.skipif(SYSTEMD_VERIFY is None and os.environ.get("CI") != "true", reason="no systemd-analyze here")
def test_systemd_units_verify_and_the_template_splits_kind_name_rig(tmp_path):
    """The units as shipped (router, agent template, lab service), with the install paths pointed at
    this checkout (what the install comments tell a lab to adapt), pass ``systemd-analyze verify``; the template's ExecStart runs
    ``twotank agent KIND --config DEPLOY --name NAME --rig RIG`` for instance KIND-NAME-RIG."""
    venv = Path(sys.executable).parent.parent
    units = {}
    for src in sorted((REPO / "deploy" / "systemd").glob("*.service")):
        text = src.read_text().replace("/opt/twotank-lab/.venv", str(venv)).replace("/opt/twotank-lab", str(REPO))
        text = text.replace("User=twotank", "User=root")
        dst = tmp_path / f"twotank-{src.name}"
        dst.write_text(text)
        units[src.name] = dst
    assert set(units) == {"agent@.service", "lab.service", "router.service"}
    r = subprocess.run([SYSTEMD_VERIFY or "systemd-analyze", "verify", *map(str, units.values())],
                       capture_output=True, text=True)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr
    # The template's command, as systemd runs it for instance controller-ctl1-rig1 (%i substituted,
    # C escapes such as \n unescaped), with twotank replaced by a program that prints its argv.
    line = next(x for x in units["agent@.service"].read_text().splitlines() if x.startswith("ExecStart="))
    cmd = re.fullmatch(r"ExecStart=/bin/sh -c '(.*)'", line).group(1)
    cmd = cmd.replace("%i", "controller-ctl1-rig1").replace("\\n", "\n")
    cmd = cmd.replace(f"{venv}/bin/twotank", f"{sys.executable} -c 'import sys; print(sys.argv[1:])'")
    out = subprocess.run(["/bin/sh", "-c", cmd], capture_output=True, text=True,
                         env={"DEPLOY": "deploy/lab-example.toml", "CONNECT": "tls/198.18.0.1:7447",
                              "PATH": os.environ["PATH"]})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(["agent", "controller", "--config", "deploy/lab-example.toml",
                                      "--name", "ctl1", "--rig", "rig1", "--connect", "tls/198.18.0.1:7447"])


#: The faults' experiment times (s) and the run's length for the test: bench/netlab_run.py's
#: schedule (6, 14, 22 s in 30 s) packed closer, each fault still starting once the one before has
#: settled, with margin on this 2-core machine under load (measured beside a CPU hog on both
#: cores): the control PC's cable is back at 4 s, control resumes ~1.3 s later and its last
#: stale-command event comes by ~6.5 s; the router is killed at 8 s, after the ctl cut's window of
#: watchdog events (to 9 s), is back at 9 s and everyone is back on it ~0.6-1.7 s later; the
#: laptop's flapping (13.5..16.5 s, its window to 18.5 s) sees neither; run_with_faults wants 8 s
#: after the last fault (the flapping, then `twotank monitor --once`) before the run ends.
FAULT_AT_S = {"ctl": 2.0, "router": 8.0, "mon": 13.5}
DURATION_S = 21.5


@needs_netns
def test_secure_realtime_lab_across_hosts_survives_faults_between_them(tmp_path, env):
    """deploy/lab-example.toml as a lab runs it (router, rig PC, control PC, laptop; TLS with the
    router's certificate naming its address; per-role credentials; `twotank run --host lab-host`
    supervising), 21.5 s realtime, with the control PC's cable pulled for 2 s, the router killed and
    restarted, and the laptop's cable flapping (at FAULT_AT_S)."""
    from netlab_run import LabRun, read_bus, run_with_faults

    with NetLab() as lab:
        run = LabRun(lab, tmp_path / "lab", duration_s=DURATION_S)
        fig = run_with_faults(run, ["ctl", "router", "mon"], fault_at_s=FAULT_AT_S)
    print(fig)
    out = run.out
    assert fig["exit_codes"] == "all 0", fig
    assert fig["summary_status"] == "completed", fig
    n = fig["samples"]
    assert n == 216  # DURATION_S / Ts + 1
    # Control PC cut: the plant side held the pump at 0 within the watchdog (3 periods, +1 for the
    # sample in flight), said so, and control came back by itself once the cable was back.
    # (Counted from the recorder's receive times, which lag the plant by a sample or two under load.)
    assert 0 <= fig["ctl_samples_to_zero"] <= 3 + 3, fig
    assert fig["ctl_watchdog_events"] >= 1, fig  # watchdog.stale (the plant said so)
    assert np.isfinite(fig["ctl_resume_after_s"]), "control did not resume after the cable came back"
    # Router restarted: the rig kept its clock (one run, seq 0..n-1 with no restart), the recorder
    # missed only what was published while it could not be reached, everyone reconnected.
    bus = read_bus(next(out.glob("*.mcap")))
    seqs = [m.seq for _, m in bus["levels"]]
    assert seqs == sorted(seqs) and seqs[-1] == n - 1
    # Realtime publishers drop rather than stall the clock: on a loaded machine a few samples are
    # lost anywhere (0 on a quiet one); what the outage costs is bounded by its length.
    assert fig["router_missed_outside_outage"] <= 0.05 * n, fig
    assert fig["lost_at_recorder"] - fig["router_missed_outside_outage"] <= 8.0 / 0.1, fig
    assert np.isfinite(fig["router_resume_after_s"])
    # The laptop's flapping cable: nothing on the other hosts noticed.
    assert fig["mon_flap_plant_events"] == 0, fig
    assert fig["monitor_after_faults"] == "ok"
    assert isinstance(fig["lost_at_live_viewer"], int)
    # Complete outputs: summary.json, the trace with every sample slot, a verified .rrd.
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"][0]["rig"] == "rig1"
    assert len(np.load(out / "rig1.npz")["t_s"]) == n
    rrd = next(out.glob("*.rrd"))
    v = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)],
                       capture_output=True, text=True, env=env)
    assert v.returncode == 0, v.stderr


@needs_netns
def test_the_documented_lab_across_hosts_runs_as_written_back_to_back(tmp_path, env):
    """The documented commands, host by host: the laptop's viewer first (it waits for the stream), the
    router and the other hosts' agents once, then the lab host's `twotank run` twice, back to back —
    the second run with the same agents, no one touching them. Both complete with their summary and a
    verified recording; the laptop's dashboard shows the rig; the live stream was saved."""
    from netlab_run import LabRun

    with NetLab() as lab:
        run = LabRun(lab, tmp_path / "lab", duration_s=6.0)
        assert run.doc.source == REPO / "docs" / "lab-network.md"
        run.prepare()
        try:
            viewer = run.start_viewer()
            run.start_router()
            run.start_agents()
            remote = {k: run.procs[k].popen.pid for k in ("plant", "controller", "scheduler", "metrics")}
            first = run.start_supervisor()
            assert first.popen.wait(90) == 0, first.text()
            out1 = run.out
            second = run.start_supervisor()
            run.wait_for_text(second, "agents up", 60)
            mon = run.monitor_once(2.0)
            assert second.popen.wait(90) == 0, second.text()
            out2 = run.out
            assert viewer.popen.wait(30) == 0, viewer.text()
            same = {k: run.procs[k].popen.pid for k in remote} == remote and \
                all(run.procs[k].popen.poll() is None for k in remote)
        finally:
            codes = run.stop_all()
    assert same, "the other hosts' agents did not serve both runs"
    assert all(c == 0 for c in codes.values()), codes
    assert out1 != out2
    for out in (out1, out2):
        summary = json.loads((out / "summary.json").read_text())
        assert summary["status"] == "completed", (out, summary["status"])
        assert summary["captured"]["rig1"]["samples"] == 61
        rrd = next(out.glob("*.rrd"))
        v = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)],
                           capture_output=True, text=True, env=env)
        assert v.returncode == 0, v.stderr
    assert mon.returncode in (0, 130) and "plant" in mon.stdout, mon.stdout[-500:]
    rec_log = next((out1 / "logs").glob("rig1.recorder.log")).read_text()
    assert f"{lab.addr['router']}:9876" in rec_log  # the live stream followed the router's address
    from agents.shells.recorder.rrd import read_series

    assert len(read_series(run.work / "live.rrd", "/rig1/levels/h1")["seq"]) > 0
    plant_log = (run.work / "logs" / "plant.log").read_text()
    assert "ready for the next run" in plant_log  # (after the second, the test stops it)
