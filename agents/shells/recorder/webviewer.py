"""The Rerun viewer's processes: the web viewer as a child process bound to one address (``rerun
--serve-web --bind HOST``; ``rr.serve_web_viewer`` would bind every interface), what the recorder's
``web`` option and ``twotank view --web`` both run, and the native viewer of ``twotank view``. Every
``rerun`` child is started by :func:`spawn` (it dies with the process that started it, whatever
kills that one) and stopped by :func:`stop` (by pid)."""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import time
import urllib.parse
from pathlib import Path

import rerun_cli


def rerun_binary() -> Path:
    """The ``rerun`` executable of the installed rerun-sdk (the viewer and its servers)."""
    return Path(rerun_cli.__file__).parent / "rerun"


#: prctl(2) option: the signal the calling process gets when its parent dies (Linux).
PR_SET_PDEATHSIG = 1
#: libc's prctl, looked up in the parent: between fork and exec the child only calls it (no dlopen
#: there, which a thread of the parent's, e.g. Zenoh's, could hold the loader's lock of at fork).
_prctl = ctypes.CDLL(None, use_errno=True).prctl


def _die_with(parent: int) -> None:
    """In the child, before exec: SIGTERM when ``parent`` dies (a kill -9 of it too: no handler of
    the parent's can forward that one); already gone: exit at once."""
    _prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
    if os.getppid() != parent:
        os._exit(1)


def spawn(argv: list[str], **popen) -> subprocess.Popen:
    """``argv`` (a ``rerun`` command) as a child process that dies with this one (Linux
    PR_SET_PDEATHSIG): a viewer or server is never left running, reparented to PID 1, when its
    parent is killed. ``popen``: Popen's other arguments."""
    parent = os.getpid()
    return subprocess.Popen(argv, preexec_fn=lambda: _die_with(parent), **popen)


def stop(proc: subprocess.Popen, timeout_s: float = 5.0) -> int:
    """Stop ``proc`` by pid (SIGTERM, then SIGKILL after ``timeout_s``); its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


def host_port(spec: str, what: str) -> tuple[str, int]:
    """``"HOST:PORT"`` → (host, port); ValueError naming ``what`` and the bad part."""
    host, sep, port = spec.strip().rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{what} {spec!r}: expected HOST:PORT with a port in 1..65535, e.g. 127.0.0.1:9090")
    return host.strip("[]"), int(port)


def check_bindable(host: str, port: int, what: str) -> None:
    """OSError naming ``what`` and ``host:port`` if a TCP server cannot listen there now."""
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        with socket.socket(fam, socket.SOCK_STREAM) as s:
            # as the servers themselves bind (tokio sets it): the connections of the previous run's
            # server, still in TIME_WAIT, do not keep the next run's from listening on its port
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
    except OSError as e:
        raise OSError(f"{what}: cannot listen on {host}:{port}: {e.strerror or e}") from None


def browser_host(bind_host: str) -> str:
    """The host a browser elsewhere uses for a server bound to ``bind_host`` (every interface: this
    machine's name)."""
    return socket.gethostname() if bind_host in ("0.0.0.0", "::", "") else bind_host


def page_url(host: str, web_port: int, grpc_host: str, grpc_port: int) -> str:
    """The address to open: the web viewer at host:web_port, told where the gRPC stream is."""
    stream = f"rerun+http://{browser_host(grpc_host)}:{grpc_port}/proxy"
    return f"http://{browser_host(host)}:{web_port}/?url={urllib.parse.quote(stream, safe='')}"


def wait_listening(host: str, port: int, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """Until something accepts TCP connections at host:port; RuntimeError if ``proc`` ends first."""
    deadline = time.monotonic() + timeout_s
    target = "127.0.0.1" if host in ("0.0.0.0", "") else ("::1" if host == "::" else host)
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the Rerun server exited with code {proc.returncode} before listening on {host}:{port}")
        try:
            with socket.create_connection((target, port), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the Rerun server is not listening on {host}:{port} after {timeout_s:g} s") from None
            time.sleep(0.1)


class WebViewer:
    """The Rerun web viewer served by a ``rerun --serve-web --bind HOST`` child process (stopped by
    pid on :meth:`stop`). ``sources``: .rrd files to serve on gRPC at ``grpc_port`` (also bound to
    HOST), or one ``rerun+http://.../proxy`` URL of a gRPC server elsewhere (then only the web page
    is served: the recorder's live stream). ``log``: the child's output (a file), or None."""

    def __init__(self, host: str, web_port: int, sources: list[str], *, grpc_port: int | None = None,
                 log=None, memory_limit: str = "1GiB"):
        self.host, self.web_port, self.grpc_port = host, web_port, grpc_port
        argv = [str(rerun_binary()), "--serve-web", "--bind", host, "--web-viewer-port", str(web_port),
                "--server-memory-limit", memory_limit]
        if grpc_port is not None:
            argv += ["--port", str(grpc_port)]
        argv += sources
        self.argv = argv
        self.proc = spawn(argv, stdin=subprocess.DEVNULL, stdout=log or subprocess.DEVNULL,
                          stderr=subprocess.STDOUT if log else subprocess.DEVNULL)

    def wait_up(self, timeout_s: float = 30.0) -> None:
        wait_listening(self.host, self.web_port, self.proc, timeout_s)
        if self.grpc_port is not None:
            wait_listening(self.host, self.grpc_port, self.proc, timeout_s)

    def stop(self) -> None:
        stop(self.proc)
