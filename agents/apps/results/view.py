"""``twotank view SOURCE [--web HOST:PORT] [--grpc-port PORT]``: open a recording in the Rerun viewer,
or serve it to browsers; ``twotank view rerun+http://HOST:PORT/proxy [--save FILE]``: a run's live
stream (a recorder's ``grpc``), in the native viewer or, on a machine without a display, saved to
FILE. It waits for the stream (started before the recorder, it does not give up), and ends with it.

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
import contextlib
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from agents.apps.cli import describe
from agents.shells.recorder.webviewer import WebViewer, check_bindable, host_port, page_url, rerun_binary, spawn, stop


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


LIVE = "rerun+http://"
STREAM_WAIT_SAY_S = 10.0  #: while waiting for a live stream, say so this often, s


def live(url: str, save: str | None) -> int:
    """Wait until the live stream ``url`` (``rerun+http://HOST:PORT/proxy``) accepts connections,
    then show it in the native viewer or, with ``save``, stream it to that .rrd until it ends."""
    hostport = url[len(LIVE):].split("/", 1)[0]
    host, port = host_port(hostport, "the stream's address")
    t0 = said = time.monotonic()
    print(f"twotank view: waiting for the live stream at {host}:{port} (the run's recorder)", file=sys.stderr, flush=True)
    while True:
        try:
            socket.create_connection((host, port), timeout=1.0).close()
            break
        except OSError:
            if time.monotonic() - said >= STREAM_WAIT_SAY_S:
                said = time.monotonic()
                print(f"twotank view: still waiting for {host}:{port} ({said - t0:.0f} s)", file=sys.stderr, flush=True)
            time.sleep(0.5)
    # rerun serves a viewer port of its own as well: on 127.0.0.1, a free port (its default is 9876 on
    # every interface)
    own = ["--bind", "127.0.0.1", "--port", "0" if save else "auto"]
    argv = [url, "--save", save, *own] if save else ["--connect", url, *own]
    print(f"twotank view: {'saving' if save else 'showing'} {url}{f' to {save}' if save else ''}", file=sys.stderr, flush=True)
    return subprocess.call([str(rerun_binary()), *argv])
@contextlib.contextmanager
def signalled():
    """A list that gets each SIGINT, SIGTERM or SIGHUP this process receives meanwhile (instead of
    dying at once: the viewer child is stopped first); the old handlers are back afterwards."""
    got: list[int] = []
    old = {s: signal.signal(s, lambda n, _f: got.append(n)) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        yield got
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def native(files: list[Path]) -> int:
    """The native viewer on ``files`` (its own local server on 127.0.0.1: Rerun's default is every
    interface) until it is closed, or this process gets SIGINT, SIGTERM or SIGHUP: then the viewer
    is stopped too (it used to be left running, reparented to PID 1). Its exit code; 0 when stopped."""
    with signalled() as stopped:
        viewer = spawn([str(rerun_binary()), *map(str, files), "--bind", "127.0.0.1", "--port", "auto"])
        try:
            while not stopped and viewer.poll() is None:
                time.sleep(0.1)
            return 0 if stopped else viewer.returncode
        finally:
            stop(viewer)


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank view", description=describe(__doc__))
    ap.add_argument("source", metavar="SOURCE",
                    help="a .rrd, a run directory (its .rrd files), or a live stream rerun+http://HOST:PORT/proxy")
    ap.add_argument("--save", metavar="FILE.rrd", help="(a live stream) save it to FILE.rrd instead of showing it: "
                    "for a machine without a display")
    ap.add_argument("--web", metavar="HOST:PORT", help="serve the web viewer on HTTP at HOST:PORT (and the "
                    "recording on gRPC at HOST:PORT+1), bound to HOST only; Ctrl-C stops")
    ap.add_argument("--grpc-port", type=int, default=None, metavar="PORT", help="the gRPC port (default PORT+1)")
    args = ap.parse_args(argv)
    if args.source.startswith(LIVE):
        try:
            return live(args.source, args.save)
        except ValueError as e:
            print(f"twotank view: {e}", file=sys.stderr)
            return 2
    if args.save:
        print("twotank view: --save is for a live stream (rerun+http://HOST:PORT/proxy)", file=sys.stderr)
        return 2
    args.source = Path(args.source)
    try:
        files = recordings(args.source)
        if args.web is None:
            return native(files)
        host, web_port = host_port(args.web, "--web")
        grpc_port = args.grpc_port if args.grpc_port is not None else web_port + 1
        if not 0 < grpc_port < 65536 or grpc_port == web_port:
            raise ValueError(f"--grpc-port {grpc_port}: must be in 1..65535 and differ from the web port {web_port}")
        check_bindable(host, web_port, "twotank view --web")
        check_bindable(host, grpc_port, "twotank view (gRPC)")
    except (ValueError, OSError) as e:
        print(f"twotank view: {e}", file=sys.stderr)
        return 2
    with signalled() as stopped:
        web = WebViewer(host, web_port, [str(f) for f in files], grpc_port=grpc_port)
        try:
            web.wait_up()
            print(f"twotank view: serving {', '.join(f.name for f in files)}\n"
                  f"  open  {page_url(host, web_port, host, grpc_port)}\n"
                  f"  (web viewer on {host}:{web_port}, recording on gRPC {host}:{grpc_port}; Ctrl-C stops)",
                  flush=True)
            while not stopped and web.proc.poll() is None:
                time.sleep(0.2)
            return 0 if stopped else 1
        except RuntimeError as e:
            print(f"twotank view: {e}", file=sys.stderr)
            return 1
        finally:
            web.stop()
