"""One real realtime run of deploy/paper-nominal.toml (`twotank run`, recorder included), shared by
the tests that each look at a different side of it, started once per test process (the first test
that asks for it pays its ~10 s of agent start-up and wall clock; pytest-xdist's ``loadgroup`` puts
every realtime test on one worker, so that holds there too):

- the recorder serves its live gRPC stream and Rerun's web viewer on 127.0.0.1 ports of ours
  (tests/test_view_web.py: the page and the sockets, looked at while the run runs);
- a remote viewer (``rerun URL --save``) connects to that stream mid-run and saves what it gets
  (tests/test_recorder_live.py: every sample, those before it connected too);
- a scripted operator console marks the scenario's one disturbance 1.5 s late and ends it 2 s
  later than scheduled, and the run names its operator and notes (tests/test_operator.py: the
  console's frames and the marks in the archive; tests/test_manifest.py: the marked metric
  windows, the manifest in summary.json, .rrd, .mcap and `twotank report`).

Every process of it has ended (or been stopped by pid) when :func:`nominal_run` returns.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from labnet import free_port
from procs import stop

ROOT = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).parent / "rerun"

#: The scenario's overrides, given to the run last (so they close its manifest's ``overrides``) and
#: to the console (its plan): the disturbance at 2.0-3.0 s, marked at 3.5 and 5.0 s.
SETS = ["mode=realtime", "duration_s=8",
        'disturbances=[{kind="inflow", t_start_s=2.0, t_end_s=3.0, q_cm3_s=50.0}]']
SCRIPT = "start@3.5,end@5.0"
OPERATOR = "ana"
NOTES = ["rehearsal, bucket B", "pump warm"]


@dataclass
class NominalRun:
    out: Path                 #: the run's directory (--out)
    env: dict                 #: the environment its processes had (XDG dirs under the run's temp dir)
    port: int                 #: the router's
    grpc: int                 #: the recorder's live stream
    web: int                  #: the recorder's web viewer
    rc: int = -1              #: `twotank run`'s exit code
    log: str = ""             #: its stdout and stderr
    con_rc: int = -1          #: the console's exit code
    con_out: str = ""         #: its frames (--plain)
    con_err: str = ""
    live: Path | None = None  #: what the remote viewer saved
    page: str = ""            #: the web viewer's page, fetched mid-run
    socks: set = field(default_factory=set)  #: the run's listening sockets on grpc/web, mid-run
    started: float = 0.0      #: Unix time before the run started
    ended: float = 0.0        #: and after it ended
    error: str = ""           #: what went wrong while it ran (the tests that use it fail with this)


_RUN: NominalRun | None = None


def nominal_run(tmp_path_factory) -> NominalRun:
    """The run (started on the first call of this process)."""
    global _RUN
    if _RUN is None:
        _RUN = _run(tmp_path_factory.mktemp("nominal-realtime"))
    assert not _RUN.error, _RUN.error
    return _RUN


def _wait_port(port: int, proc: subprocess.Popen, what: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        assert proc.poll() is None, f"twotank run ended before {what} came up"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        assert time.monotonic() < deadline, f"nothing listening on 127.0.0.1:{port} ({what}) after {timeout_s} s"
        time.sleep(0.05)


def fetch_http(url: str, proc: subprocess.Popen, timeout_s: float = 60.0, what: str = "twotank run") -> str:
    """The text served at ``url``, polled until it answers (``proc``, the server, must stay up;
    at most ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert proc.poll() is None, f"{what} ended before it served {url}"
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                return r.read().decode("utf-8", "replace")
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def _run(tmp: Path) -> NominalRun:
    from test_view_web import _tree, listening

    env = dict(os.environ, PYTHONPATH=str(ROOT), XDG_CONFIG_HOME=str(tmp / "xdg_config"),
               XDG_DATA_HOME=str(tmp / "xdg_data"))
    r = NominalRun(out=tmp / "run", env=env, port=free_port(), grpc=free_port(), web=free_port(),
                   live=tmp / "live.rrd")
    over = [x for s in SETS for x in ("--set", s)]
    r.started = time.time()
    run = subprocess.Popen(
        [sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out", str(r.out), "--no-progress",
         "--set", f'router.listen=["tcp/127.0.0.1:{r.port}"]',
         "--set", f'rigs.0.agents.recorder.grpc="127.0.0.1:{r.grpc}"',
         "--set", f'rigs.0.agents.recorder.web="127.0.0.1:{r.web}"', *over,
         "--operator", OPERATOR, *[x for n in NOTES for x in ("--note", n)]],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    con = viewer = None
    try:
        con = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "operator", "--connect", f"tcp/127.0.0.1:{r.port}",
                                "--rig", "nominal", "--config", "deploy/paper-nominal.toml", *over, "--name", OPERATOR,
                                "--script", SCRIPT, "--plain", "--rate-hz", "1", "--connect-timeout-s", "30"],
                               cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _wait_port(r.grpc, run, "the recorder's live stream")
        # --bind/--port: the client's own local server on 127.0.0.1 (its default is every interface)
        # and a free port, not 9876 (a viewer open on this machine holds that one: "address in use").
        viewer = subprocess.Popen([str(RERUN), f"rerun+http://127.0.0.1:{r.grpc}/proxy", "--save", str(r.live),
                                   "--bind", "127.0.0.1", "--port", str(free_port())],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        r.page = fetch_http(f"http://127.0.0.1:{r.web}/", run)
        r.socks = {s for s in listening(_tree(run.pid)) if s[1] in (r.web, r.grpc)}
        r.con_out, r.con_err = con.communicate(timeout=90)
        r.con_rc = con.returncode
        r.log, _ = run.communicate(timeout=90)
        r.rc = run.returncode
        r.ended = time.time()
    except (AssertionError, OSError, subprocess.TimeoutExpired) as e:
        r.error = f"{type(e).__name__}: {e}"
    finally:
        stop([con, run, viewer], signal.SIGINT)  # the viewer's SIGINT: it finishes the file it saves
    if r.error and run.stdout is not None and not run.stdout.closed:
        try:
            r.log = run.stdout.read()
        except (OSError, ValueError):
            pass
    if r.error:
        r.error += f"\n--- twotank run ---\n{r.log[-3000:]}"
    return r
