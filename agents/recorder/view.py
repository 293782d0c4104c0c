"""``twotank view SOURCE [--web HOST:PORT] [--grpc-port PORT]``: open a recording in the Rerun viewer,
or serve it to browsers.

SOURCE is a ``.rrd`` file or a run directory (every ``.rrd`` in it: a recorder restarted mid-run
leaves ``<run>.1.rrd`` beside ``<run>.rrd``, one recording). Without ``--web`` the native viewer
opens it (its own local server bound to 127.0.0.1). With ``--web HOST:PORT`` the Rerun web viewer
is served on HTTP at HOST:PORT and the recording on gRPC at HOST:(PORT+1) (``--grpc-port``), both
bound to HOST only (``rerun --serve-web --bind HOST``; ``rr.serve_web_viewer`` would bind every
interface); it prints the address to open and serves until Ctrl-C. A colleague on another machine
opens ``http://HOST:PORT/?url=...`` in a browser, with nothing installed; over SSH, forward both
ports (deploy/zenoh/SECURITY.md).
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path

from agents.core.doc import describe


def rerun_binary() -> Path:
    """The ``rerun`` executable of the installed rerun-sdk (the viewer and its servers)."""
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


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
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log or subprocess.DEVNULL,
                                     stderr=subprocess.STDOUT if log else subprocess.DEVNULL)

    def wait_up(self, timeout_s: float = 30.0) -> None:
        wait_listening(self.host, self.web_port, self.proc, timeout_s)
        if self.grpc_port is not None:
            wait_listening(self.host, self.grpc_port, self.proc, timeout_s)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def recordings(source: Path) -> list[Path]:
    """The .rrd files of SOURCE (a file, or a run directory's *.rrd in name order); ValueError if none."""
    if source.is_dir():
        found = sorted(source.glob("*.rrd"))
        if not found:
            raise ValueError(f"{source}: no .rrd in this directory (is it the --out DIR of a run with a recorder?)")
        return found
    if not source.is_file():
        raise ValueError(f"{source}: no such file or directory")
    if source.suffix != ".rrd":
        raise ValueError(f"{source}: not a Rerun recording (.rrd); for an MCAP archive: "
                         f"twotank export {source} --rrd OUT.rrd")
    return [source]


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank view", description=describe(__doc__))
    ap.add_argument("source", type=Path, metavar="SOURCE", help="a .rrd, or a run directory (its .rrd files)")
    ap.add_argument("--web", metavar="HOST:PORT", help="serve the web viewer on HTTP at HOST:PORT (and the "
                    "recording on gRPC at HOST:PORT+1), bound to HOST only; Ctrl-C stops")
    ap.add_argument("--grpc-port", type=int, default=None, metavar="PORT", help="the gRPC port (default PORT+1)")
    args = ap.parse_args(argv)
    try:
        files = recordings(args.source)
        if args.web is None:
            # The native viewer; its own local server on 127.0.0.1 (Rerun's default is every interface).
            return subprocess.call([str(rerun_binary()), *map(str, files), "--bind", "127.0.0.1", "--port", "auto"])
        host, web_port = host_port(args.web, "--web")
        grpc_port = args.grpc_port if args.grpc_port is not None else web_port + 1
        if not 0 < grpc_port < 65536 or grpc_port == web_port:
            raise ValueError(f"--grpc-port {grpc_port}: must be in 1..65535 and differ from the web port {web_port}")
        check_bindable(host, web_port, "twotank view --web")
        check_bindable(host, grpc_port, "twotank view (gRPC)")
    except (ValueError, OSError) as e:
        print(f"twotank view: {e}", file=sys.stderr)
        return 2
    stop = []
    old = {s: signal.signal(s, lambda *_: stop.append(1)) for s in (signal.SIGINT, signal.SIGTERM)}
    web = WebViewer(host, web_port, [str(f) for f in files], grpc_port=grpc_port)
    try:
        web.wait_up()
        print(f"twotank view: serving {', '.join(f.name for f in files)}\n"
              f"  open  {page_url(host, web_port, host, grpc_port)}\n"
              f"  (web viewer on {host}:{web_port}, recording on gRPC {host}:{grpc_port}; Ctrl-C stops)",
              flush=True)
        while not stop and web.proc.poll() is None:
            time.sleep(0.2)
        return 0 if stop else 1
    except RuntimeError as e:
        print(f"twotank view: {e}", file=sys.stderr)
        return 1
    finally:
        web.stop()
        for s, h in old.items():
            signal.signal(s, h)
