"""A lab of several hosts on one machine, made of Linux network namespaces.

Each "host" is a network namespace of its own (its own interfaces, its own 127.0.0.1, its own
ports) with one interface ``eth0`` plugged into a bridge that lives in a further "switch"
namespace::

    <tag>-router  198.18.0.1 ─┐
    <tag>-rig     198.18.0.2 ─┤ veth ── br0 in <tag>-sw
    <tag>-ctl     198.18.0.3 ─┤
    <tag>-mon     198.18.0.4 ─┘

The addresses are from 198.18.0.0/15 (RFC 2544, reserved for benchmarking interconnects) and
exist only on interfaces inside these namespaces: no namespace has a default route and none is
linked to the machine's own network stack, so no packet leaves them. Pulling a cable is
``ip -n <tag>-sw link set p-<host> down``. Everything is removed by :meth:`NetLab.down`, which runs
on exit from the ``with`` block (also on an exception), at interpreter exit and on SIGTERM;
:func:`remove_stale` removes namespaces left by a process that was killed with -9.

Needs root (or CAP_NET_ADMIN + CAP_SYS_ADMIN) and iproute2 (``ip``): :func:`available` says
whether this machine allows it, and why not.

Command line (root)::

    python bench/netlab.py up [--tag TAG]      # create the hosts, print them, wait for Ctrl-C, remove them
    python bench/netlab.py down [--tag TAG]    # remove the namespaces of TAG (default: every stale one)
    python bench/netlab.py run [--duration-s 60] [--out DIR]   # the multi-host lab run with faults
                                                               # (bench/netlab_run.py), figures printed
"""

from __future__ import annotations

import atexit
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

SUBNET = "198.18.0"  #: /24 inside the namespaces only (RFC 2544 benchmarking range)
PREFIX = "tt"  #: namespace names are <PREFIX><pid>-<host>
HOSTS = ("router", "rig", "ctl", "mon")  #: the default lab: router host, rig PC, controller PC, laptop


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], check=check, capture_output=True, text=True)


def available() -> tuple[bool, str]:
    """(True, "") if network namespaces can be made here, else (False, the reason)."""
    if shutil.which("ip") is None:
        return False, "iproute2's `ip` is not installed (apt-get install iproute2)"
    if os.geteuid() != 0:
        return False, "network namespaces need root (CAP_NET_ADMIN, CAP_SYS_ADMIN)"
    probe = f"{PREFIX}{os.getpid()}-probe"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return False, f"`ip netns add` failed: {r.stderr.strip()}"
    try:
        r = _ip("-n", probe, "link", "add", "br0", "type", "bridge", check=False)
        if r.returncode != 0:
            return False, f"cannot make a bridge in a namespace: {r.stderr.strip()}"
    finally:
        _ip("netns", "del", probe, check=False)
    return True, ""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale() -> list[str]:
    """Remove the namespaces of this module whose creating process is gone; returns their names."""
    r = _ip("netns", "list", check=False)
    gone = []
    for line in r.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = re.fullmatch(rf"{PREFIX}(\d+)-[a-z0-9]+", name)
        if m and not _pid_alive(int(m.group(1))):
            _ip("netns", "del", name, check=False)
            gone.append(name)
    return gone


class NetLab:
    """Hosts as network namespaces on one bridge; use as ``with NetLab() as lab:``.

    ``lab.addr[host]`` is the host's address, ``lab.popen(host, argv, ...)`` starts a process on
    it (a ``subprocess.Popen`` whose pid is the program itself: ``ip netns exec`` execs it),
    ``lab.cut(host)`` / ``lab.restore(host)`` pull and plug its cable.
    """

    def __init__(self, hosts: tuple[str, ...] = HOSTS, tag: str | None = None):
        for h in hosts:
            if not re.fullmatch(r"[a-z][a-z0-9]{0,9}", h):
                raise ValueError(f"host name {h!r}: 1-10 lower-case letters or digits, a letter first")
        if len(hosts) > 250:
            raise ValueError(f"hosts: at most 250, got {len(hosts)}")
        self.hosts = tuple(hosts)
        self.tag = tag or f"{PREFIX}{os.getpid()}"
        self.addr = {h: f"{SUBNET}.{i + 1}" for i, h in enumerate(self.hosts)}
        self.switch = f"{self.tag}-sw"
        self._made: list[str] = []
        self._old_term = None

    def ns(self, host: str) -> str:
        """The namespace name of ``host``."""
        if host not in self.addr:
            raise KeyError(f"no host {host!r} in this lab (hosts: {', '.join(self.hosts)})")
        return f"{self.tag}-{host}"

    # -- set-up and tear-down ---------------------------------------------------------------
    def up(self) -> "NetLab":
        """Create the switch and every host, linked and addressed; ready when it returns."""
        atexit.register(self.down)
        try:
            self._add_ns(self.switch)
            _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.switch, "link", "set", "br0", "up")
            for h in self.hosts:
                ns = self.ns(h)
                self._add_ns(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", f"p-{h}", "netns", self.switch)
                _ip("-n", self.switch, "link", "set", f"p-{h}", "master", "br0")
                _ip("-n", self.switch, "link", "set", f"p-{h}", "up")
                _ip("-n", ns, "addr", "add", f"{self.addr[h]}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
        except BaseException:
            self.down()
            raise
        return self

    def _add_ns(self, name: str) -> None:
        _ip("netns", "add", name)
        self._made.append(name)

    def down(self) -> None:
        """Remove every namespace this lab made (their links go with them); idempotent."""
        while self._made:
            _ip("netns", "del", self._made.pop(), check=False)

    def __enter__(self) -> "NetLab":
        if threading_main():
            self._old_term = signal.signal(signal.SIGTERM, self._on_term)
        return self.up()

    def __exit__(self, *exc) -> None:
        self.down()
        if self._old_term is not None:
            signal.signal(signal.SIGTERM, self._old_term)

    def _on_term(self, signum, frame) -> None:
        self.down()
        raise SystemExit(128 + signum)

    # -- using it ---------------------------------------------------------------------------
    def argv(self, host: str, argv: list[str]) -> list[str]:
        """``argv`` to run on ``host``."""
        return ["ip", "netns", "exec", self.ns(host), *argv]

    def popen(self, host: str, argv: list[str], **kw) -> subprocess.Popen:
        """Start ``argv`` on ``host`` (keyword arguments go to subprocess.Popen)."""
        return subprocess.Popen(self.argv(host, argv), **kw)

    def run(self, host: str, argv: list[str], **kw) -> subprocess.CompletedProcess:
        """Run ``argv`` on ``host`` to its end (keyword arguments go to subprocess.run)."""
        return subprocess.run(self.argv(host, argv), **kw)

    def cut(self, host: str) -> None:
        """Pull ``host``'s cable: its switch port goes down (the host keeps its address)."""
        _ip("-n", self.switch, "link", "set", f"p-{self.ns(host).split('-', 1)[1]}", "down")

    def restore(self, host: str) -> None:
        """Plug ``host``'s cable back in."""
        _ip("-n", self.switch, "link", "set", f"p-{self.ns(host).split('-', 1)[1]}", "up")

    def reachable(self, src: str, dst: str, port: int, timeout_s: float = 1.0) -> bool:
        """Whether a TCP connect from ``src`` to ``dst``:``port`` succeeds (a listener must be there)."""
        code = (f"import socket,sys\ns=socket.socket();s.settimeout({timeout_s})\n"
                f"sys.exit(0 if s.connect_ex(('{self.addr[dst]}',{int(port)}))==0 else 1)")
        return self.run(src, [sys.executable, "-c", code], capture_output=True).returncode == 0


def threading_main() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()


def _cli(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python bench/netlab.py", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    up = sub.add_parser("up", help="create the hosts and keep them until Ctrl-C")
    up.add_argument("--tag", default=None)
    down = sub.add_parser("down", help="remove namespaces (of --tag, or every stale one)")
    down.add_argument("--tag", default=None)
    sub.add_parser("run", help="the multi-host lab run with faults (see bench/netlab_run.py)", add_help=False)
    a, rest = p.parse_known_args(argv)
    ok, why = available()
    if not ok:
        print(f"netlab: network namespaces are not available here: {why}", file=sys.stderr)
        return 2
    if a.cmd == "down":
        if a.tag:
            names = [f"{a.tag}-{h}" for h in ("sw", *HOSTS)]
            for n in names:
                _ip("netns", "del", n, check=False)
            print(f"removed {', '.join(names)} (where present)")
        else:
            print("removed:", ", ".join(remove_stale()) or "nothing stale")
        return 0
    if a.cmd == "run":
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import netlab_run
        return netlab_run.main(rest)
    with NetLab(tag=a.tag) as lab:
        for h in lab.hosts:
            print(f"{h:8s} {lab.addr[h]:14s} ip netns exec {lab.ns(h)} CMD")
        print(f"cable: ip -n {lab.switch} link set p-HOST down|up.  Ctrl-C removes everything.", flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(_cli(sys.argv[1:]))
