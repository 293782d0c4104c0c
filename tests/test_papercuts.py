"""The newcomer's papercuts (issue "What a person sees"), each as a user meets it: the CLI run as a
subprocess where the message is the point, the function directly where that is enough."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from agents.apps import monitor
from agents.core.config import ConfigError
from agents.apps.param import clamp_warnings, read_password
from agents.bus.toolsession import normalize_endpoint, wait_reachable
from agents.apps.launcher import free_port
from twotank_msgs import Controller, Levels, Reference, encode, keys
from twotank_msgs.keys import Stream

ROOT = Path(__file__).resolve().parents[1]


def twotank(*args: str, env=None, timeout: float = 60.0, input: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout, input=input)


def test_version(env):
    p = twotank("--version", env=env)
    assert p.returncode == 0 and p.stdout.startswith("twotank-lab ") and "wire schema v" in p.stdout


def test_an_enum_typo_lists_the_valid_values(env):
    p = twotank("run", "deploy/paper-nominal.toml", "--set", "mode=lockstp", env=env)
    assert p.returncode == 2
    assert "'lockstp'" in p.stderr and "valid values: 'lockstep', 'realtime'" in p.stderr
    p = twotank("simulate", "paper-nominal", "--set", "controllers.ntsmc.length_unit=mm", env=env)
    assert p.returncode == 2 and "valid values:" in p.stderr and "'m'" in p.stderr


def test_connect_takes_host_port_as_tcp_and_names_a_bad_endpoint():
    assert normalize_endpoint("127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    assert normalize_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    with pytest.raises(ConfigError, match="'localhost'.*PROTO/HOST:PORT"):
        normalize_endpoint("localhost")
    with pytest.raises(ConfigError, match="unknown protocol 'tpc'"):
        normalize_endpoint("tpc/127.0.0.1:7447")


def test_replay_without_a_router_says_so_in_one_line(env, tmp_path):
    from agents.shells.recorder import archive

    mcap = tmp_path / "a.mcap"
    w = archive.ArchiveWriter(mcap)
    w.write(keys.stream("a", Stream.LEVELS), encode(Levels(t=0.0, seq=0, h1=5.0, h2=2.0)), 0, 0, 0)
    w.close()
    port = free_port()  # nothing listens there
    t0 = time.monotonic()
    p = twotank("replay", str(mcap), "--speed", "10", "--connect", f"127.0.0.1:{port}", "--connect-timeout-s", "1",
                env=env)
    assert p.returncode == 2
    assert f"no Zenoh router is listening at tcp/127.0.0.1:{port}." in p.stderr and "twotank run" in p.stderr
    assert "orchestrator" not in p.stderr and "Json5" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert time.monotonic() - t0 < 30


def test_wait_reachable_sees_a_listener_that_comes_up_late():
    import socket
    import threading

    port = free_port()
    srv = socket.socket()

    def later():
        time.sleep(0.5)
        srv.bind(("127.0.0.1", port))
        srv.listen()

    th = threading.Thread(target=later)
    th.start()
    try:
        assert wait_reachable([f"tcp/127.0.0.1:{port}"], 5.0)
    finally:
        th.join()
        srv.close()
    assert not wait_reachable([f"tcp/127.0.0.1:{free_port()}"], 0.3)


def test_param_takes_no_password_argument_and_warns_of_the_clamp(env):
    p = twotank("param", "get", "--connect", "127.0.0.1:1", "--rig", "a", "--agent", "c", "--password", "x", env=env)
    assert p.returncode == 2 and "--password" in p.stderr  # argparse: unrecognized
    assert read_password("op", {"TWOTANK_PASSWORD": "s3cret"}) == "s3cret"
    if not sys.stdin.isatty():
        with pytest.raises(ConfigError, match="TWOTANK_PASSWORD"):
            read_password("op", {})
    w = clamp_warnings({"u_max_v": 50, "k1": 2.0})
    assert len(w) == 1 and "u_max_v=50" in w[0] and "0..12 V" in w[0]
    assert clamp_warnings({"u_max_v": 11.5}) == []
    p = twotank("param", "set", "u_max_v=50", "--connect", f"127.0.0.1:{free_port()}", "--rig", "a",
                "--agent", "controller", "--timeout-s", "0.2", env=env)
    assert "warning: u_max_v=50: the plant side clamps the pump at 0..12 V" in p.stderr


def test_monitor_shows_the_reference_at_the_levels_sample_not_the_look_ahead():
    d = monitor.Dashboard("tcp/x", "r1")
    now = time.time()
    for k in range(400):  # the scheduler is 100 samples ahead of the plant
        d.ingest(("data", keys.stream("r1", Stream.REFERENCE), encode(Reference(t=k * 0.1, seq=k, r=4.0 + 0.12 * k * 0.1)), now))
    for k in range(301):
        d.ingest(("data", keys.stream("r1", Stream.LEVELS), encode(Levels(t=k * 0.1, seq=k, h1=7.0, h2=3.0)), now))
    text = "\n".join(d.frame(now))
    assert "r   7.60 cm (t 30.0 s)" in text  # r(30 s) = 4 + 0.12·30, not r(39.9 s) = 8.79
    assert "error 7.89 % (eq. 47)" in text  # |7 − 7.6| / 7.6
    assert "metrics  none yet" in text


def test_a_monitor_that_joins_mid_run_shows_r_at_the_levels_time():
    """Joined after the scheduler published the window in force, the monitor holds only references
    10-20 s ahead (the next refill); the controller's message of each sample carries its reference."""
    d = monitor.Dashboard("tcp/x", "r1")
    now = time.time()
    for k in range(400, 500):  # the refill it saw: samples 400..499; the plant is at 300
        d.ingest(("data", keys.stream("r1", Stream.REFERENCE), encode(Reference(t=k * 0.1, seq=k, r=9.0)), now))
    for k in range(290, 301):
        d.ingest(("data", keys.stream("r1", Stream.LEVELS), encode(Levels(t=k * 0.1, seq=k, h1=7.0, h2=3.0)), now))
        d.ingest(("data", keys.stream("r1", Stream.CONTROLLER),
                  encode(Controller(t=k * 0.1, seq=k, law="bc", u=5.0, r=4.0 + 0.12 * k * 0.1)), now))
    text = "\n".join(d.frame(now))
    assert "r   7.60 cm (t 30.0 s)" in text, text  # r(30 s), not "r -" nor r(40 s) = 9
    assert "error 7.89 % (eq. 47)" in text


@pytest.mark.parametrize("verb", ["report", "export", "replay", "run", "view"])
def test_help_is_whole_sentences(env, verb):
    p = twotank(verb, "--help", env=env)
    assert p.returncode == 0, p.stderr
    desc = p.stdout.split("\n\n")[1].strip()  # argparse: usage, blank line, description
    assert desc.endswith((".", ")")) and "``" not in desc, desc


def test_run_given_a_scenario_says_so(env):
    p = twotank("run", "deploy/scenarios/paper-nominal.toml", env=env)
    assert p.returncode == 2
    assert "is a scenario file, not a deploy file" in p.stderr and "twotank simulate" in p.stderr
    assert "unknown field" not in p.stderr


def test_run_refuses_a_non_empty_out(env, tmp_path):
    out = tmp_path / "used"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    p = twotank("run", "deploy/paper-nominal.toml", "--out", str(out), env=env)
    assert p.returncode == 2 and "is not empty (it holds summary.json)" in p.stderr
    assert sorted(x.name for x in out.iterdir()) == ["summary.json"]  # nothing started, nothing written


@pytest.fixture(scope="module")
def outputs_bed(tmp_path_factory):
    """What the output-path cases below need: a file, a run directory of `twotank simulate` (not
    empty), and an archive to export."""
    from agents.shells.recorder import archive

    d = tmp_path_factory.mktemp("outputs")
    (d / "afile").write_text("not a directory")
    p = twotank("simulate", "paper-nominal", "--set", "duration_s=2", "--controller", "bc", "--out", str(d / "run"))
    assert p.returncode == 0, p.stderr
    w = archive.ArchiveWriter(d / "a.mcap")
    w.write(keys.stream("a", Stream.LEVELS), encode(Levels(t=0.0, seq=0, h1=5.0, h2=2.0)), 0, 0, 0)
    w.close()
    return d


@pytest.mark.parametrize("args, says", [
    ("simulate paper-nominal --set duration_s=2 --out {d}/afile", "--out {d}/afile: exists and is not a directory"),
    ("simulate paper-nominal --set duration_s=2 --out {d}/run", "--out {d}/run is not empty (it holds bc.npz, summary.json)"),
    ("simulate paper-nominal --set duration_s=2 --out {d}/afile/sub", "--out {d}/afile/sub: {d}/afile: is not a directory"),
    ("simulate paper-nominal --set duration_s=2 --out /proc/twotank-run", "--out /proc/twotank-run: cannot write in /proc"),
    ("export {d}/a.mcap --csv {d}/afile", "--csv {d}/afile: exists and is not a directory"),
    ("export {d}/a.mcap --foxglove {d}/run", "--foxglove {d}/run: is a directory, not a file"),
    ("export {d}/a.mcap --rrd /nonexistent-dir/x.rrd", "--rrd /nonexistent-dir/x.rrd: /nonexistent-dir: no such directory"),
    ("export {d}/a.mcap --mcap {d}/afile/x.mcap", "--mcap {d}/afile/x.mcap: {d}/afile: is not a directory"),
    ("export {d}/a.mcap --csv /proc/twotank-csv", "--csv /proc/twotank-csv: cannot write in /proc"),
    ("report {d}/run --out {d}/run", "--out {d}/run: is a directory, not a file"),
    ("report {d}/run --out /proc/report.md", "--out /proc/report.md: cannot write in /proc"),
])
def test_a_bad_output_path_is_one_line_before_anything_is_written(outputs_bed, args, says):
    """Every verb that writes checks where before it starts (agents.core.paths): one line naming
    the option and the path, exit 2, and nothing written (no traceback after the work is done)."""
    d = outputs_bed
    before = sorted(str(p.relative_to(d)) for p in d.rglob("*"))
    p = twotank(*args.format(d=d).split())
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert says.format(d=d) in p.stderr, p.stderr
    assert sorted(str(p.relative_to(d)) for p in d.rglob("*")) == before
    assert not Path("/nonexistent-dir").exists()


@pytest.mark.realtime  # its rig run: the emulated rig on the wall clock (and its pty link)
def test_run_prints_the_comparison_table_and_a_rig_run_is_not_simulated(env, tmp_path):
    # Run from another directory with a relative --out, as a user does: the recording goes there too
    # (the agents run in the repository's root: they get it absolute).
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", str(ROOT / "deploy" / "paper-nominal.toml"),
                        "--out", "sim", "--no-progress", "--set", "duration_s=20"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "IAE (cm·s)" in p.stdout and "nominal" in p.stdout  # the table, on stdout
    assert "20 s simulated in" in p.stderr
    assert list((tmp_path / "sim").glob("*.rrd")) and list((tmp_path / "sim").glob("*.mcap"))
    p = twotank("run", "deploy/rig-emulated.toml", "--out", str(tmp_path / "rig"), "--no-progress", "--no-table",
                "--set", "duration_s=3", env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "3 s run on the rig (nominal) in" in p.stderr and "simulated" not in p.stderr
    assert "IAE (cm·s)" not in p.stdout
