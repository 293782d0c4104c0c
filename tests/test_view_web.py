"""The browser path: ``twotank view RUN.rrd --web 127.0.0.1:PORT`` and the recorder's ``web`` serve
Rerun's web viewer (HTTP) and the recording (gRPC) on exactly the address given — checked on the
sockets the processes really listen on (/proc), the page fetched over HTTP, the stream read back with
Rerun's own client."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from agents.apps.launcher import free_port
from agents.shells.recorder.rrd import read_series
from labnet import wait_for
from nominal_realtime import fetch_http, nominal_run
from procs import stop

ROOT = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).parent / "rerun"


def _tree(pid: int) -> list[int]:
    """pid and all its descendants (from /proc/<pid>/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                todo += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                pass
    return out


def listening(pids: list[int]) -> set[tuple[str, int]]:
    """(local address, port) of every TCP socket in LISTEN state held by ``pids``."""
    inodes = set()
    for p in pids:
        for fd in Path(f"/proc/{p}/fd").glob("*"):
            try:
                link = fd.readlink().as_posix()
            except OSError:
                continue
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    out = set()
    for table, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] != "0A" or f[9] not in inodes:
                continue
            hexip, hexport = f[1].split(":")
            if v6:
                ip = "::" if int(hexip, 16) == 0 else f"v6:{hexip}"
            else:
                ip = ".".join(str(int(hexip[i:i + 2], 16)) for i in (6, 4, 2, 0))
            out.add((ip, int(hexport, 16)))
    return out


def _wait_listen(port: int, proc, timeout_s: float = 40.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not any(p == port for _, p in listening(_tree(proc.pid))):
        assert proc.poll() is None, "the process exited"
        assert time.monotonic() < deadline, f"nothing listening on {port}"
        time.sleep(0.2)


def _n_samples(rrd: Path, entity: str) -> int:
    """Samples of ``entity`` in a .rrd still being written (0 while it has no whole recording yet)."""
    if not rrd.exists():
        return 0
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "RRD file has no footer": it is still being written
            return len(read_series(rrd, entity)["seq"])
    except Exception:  # "No recording store found", "Message payload ... exceeds file size": a frame
        return 0        # half written as we read (RuntimeError, ValueError); the next look sees it whole


def test_view_web_serves_page_and_recording_on_127_0_0_1_only(tmp_path, env):
    from test_recorder import record, synthetic_bus

    rrd, _ = record(tmp_path, synthetic_bus(("r1",), 300), ("r1",))
    web = free_port()
    grpc = free_port()
    view = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "view", str(rrd), "--web", f"127.0.0.1:{web}",
                             "--grpc-port", str(grpc)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    saver = None
    try:
        page = fetch_http(f"http://127.0.0.1:{web}/", view, 50.0, "twotank view --web")
        assert "<html" in page and "rerun" in page.lower()
        _wait_listen(grpc, view)
        socks = listening(_tree(view.pid))
        assert socks == {("127.0.0.1", web), ("127.0.0.1", grpc)}, socks  # nothing else, nothing on 0.0.0.0
        line = view.stdout.readline() + view.stdout.readline()
        assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in line
        # The stream: Rerun's own client reads the recording off the gRPC port.
        out = tmp_path / "got.rrd"
        saver = subprocess.Popen([str(RERUN), f"rerun+http://127.0.0.1:{grpc}/proxy", "--save", str(out),
                                  "--bind", "127.0.0.1", "--port", str(free_port())], env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # Until what it saved so far holds the recording's 300 samples (then it is stopped; the
        # file it finishes is compared below), not a fixed 6 s: it has them in well under 1 s.
        assert wait_for(lambda: _n_samples(out, "/r1/levels/h1") >= 300, timeout_s=60, period_s=0.1), \
            "the saver did not get the recording's 300 samples"
    finally:
        stop([saver, view], signal.SIGINT)
    assert view.returncode == 0
    a, b = read_series(rrd, "/r1/levels/h1"), read_series(out, "/r1/levels/h1")
    assert len(a["seq"]) == 300 and np.array_equal(a["seq"], b["seq"]) and np.array_equal(a["value"], b["value"])


def test_view_refuses_what_it_cannot_serve(tmp_path, env):
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "view", str(tmp_path), "--web", "127.0.0.1:1"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "no .rrd in this directory" in p.stderr
    (tmp_path / "x.rrd").write_bytes(b"")
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "view", str(tmp_path / "x.rrd"), "--web", "nohost"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and "--web 'nohost': expected HOST:PORT" in p.stderr


def test_recorder_web_serves_the_live_view_on_the_given_address(tmp_path_factory):
    """The recorder of a realtime run (tests/nominal_realtime.py) with ``grpc`` and ``web`` on
    127.0.0.1 ports: the page, fetched and the sockets looked at while the run ran."""
    r = nominal_run(tmp_path_factory)
    assert "<html" in r.page and "rerun" in r.page.lower()
    assert r.socks == {("127.0.0.1", r.web), ("127.0.0.1", r.grpc)}, r.socks
    assert r.rc == 0, r.log
    log = next(r.out.glob("logs/*recorder.log")).read_text()
    assert f"web viewer on 127.0.0.1:{r.web}: open http://127.0.0.1:{r.web}/?url=" in log
