"""The session of an operator tool (``twotank param``, ``monitor``, ``operator``, ``replay``): one
code path for their ``--connect`` / ``--connect-timeout-s`` / ``--credentials`` / ``--ca`` /
``--cert`` / ``--key`` options (declared once here, :func:`add_session_args`; an agent's
``--connect`` too, :func:`add_connect`), so a tool reaches the secure lab router exactly as an
agent does (:func:`agents.bus.session.zenoh_config`: client mode, explicit endpoints, scouting
off, usrpwd from a private credentials file, TLS / mutual TLS).
"""

from __future__ import annotations

import argparse
import socket
import time

import zenoh

from agents.core.config import ConfigError
from agents.bus.deploy import ZenohConfig
from agents.bus.session import zenoh_config

#: Zenoh's endpoint protocols (``PROTO/ADDRESS``).
PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws", "unixsock-stream", "unixpipe", "vsock", "serial")


def normalize_endpoint(ep: str) -> str:
    """A Zenoh endpoint from what a user types: ``HOST:PORT`` is taken as ``tcp/HOST:PORT``;
    ``PROTO/ADDRESS`` is kept. ConfigError naming the endpoint for anything else."""
    ep = ep.strip()
    if "/" not in ep:
        host, sep, port = ep.rpartition(":")
        if sep and host and port.isdigit() and 0 < int(port) < 65536:
            return f"tcp/{ep}"
        raise ConfigError(f"endpoint {ep!r}: expected PROTO/HOST:PORT such as tcp/127.0.0.1:7447 "
                          f"(or HOST:PORT, taken as tcp/)")
    proto = ep.split("/", 1)[0]
    if proto not in PROTOCOLS:
        raise ConfigError(f"endpoint {ep!r}: unknown protocol {proto!r}; Zenoh's are {', '.join(PROTOCOLS)}")
    return ep


def _tcp_address(ep: str) -> tuple[str, int] | None:
    proto, _, addr = ep.partition("/")
    if proto not in ("tcp", "tls"):
        return None
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    host, _, port = addr.rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def wait_reachable(endpoints: list[str], timeout_s: float) -> bool:
    """Whether something accepts TCP connections at one of the tcp/ or tls/ ``endpoints`` within
    ``timeout_s`` (polled: a router still starting counts). True when none is TCP (not checked)."""
    addrs = [a for a in (_tcp_address(ep) for ep in endpoints) if a is not None]
    if not addrs:
        return True
    deadline = time.monotonic() + max(0.0, timeout_s)
    while True:
        for host, port in addrs:
            try:
                with socket.create_connection((host, port), timeout=0.5):
                    return True
            except OSError:
                pass
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.2)


def add_connect(p: argparse.ArgumentParser, *, required: bool = True, help: str = "") -> None:
    """``--connect ENDPOINT`` (repeatable): where a tool or an agent reaches the lab."""
    p.add_argument("--connect", action="append", required=required, default=None if required else [],
                   metavar="ENDPOINT", help=help or "the lab router, e.g. tcp/127.0.0.1:7447 or tls/10.0.0.2:7447 "
                                                   "(repeatable; HOST:PORT is taken as tcp/)")


def add_session_args(p: argparse.ArgumentParser, role: str, *, required: bool = True, connect_help: str = "",
                     timeout_s: float | None = 10.0) -> None:
    """The session options of a tool whose lab role is ``role`` (its credentials file's name):
    ``--connect`` (:func:`add_connect`), ``--connect-timeout-s`` (default ``timeout_s``; None: the
    tool has its own timeout option) and the security options."""
    add_connect(p, required=required, help=connect_help)
    if timeout_s is not None:
        p.add_argument("--connect-timeout-s", type=float, default=timeout_s,
                       help=f"give up reaching the router after this (s, default {timeout_s:g})")
    p.add_argument("--credentials", metavar="FILE", help=f"credentials file (secrets/zenoh/{role}.toml)")
    p.add_argument("--ca", metavar="FILE", help="lab CA certificate for tls/ endpoints")
    p.add_argument("--cert", metavar="FILE", help="this host's certificate (mutual TLS)")
    p.add_argument("--key", metavar="FILE", help="this host's private key (mutual TLS)")


def tool_zenoh(args: argparse.Namespace, connect_timeout_s: float, user: str = "", password: str = "") -> ZenohConfig:
    """The ZenohConfig of a tool from its parsed options (ValueError on an inconsistent set)."""
    return ZenohConfig(connect=[normalize_endpoint(ep) for ep in args.connect], user=user, password=password,
                       credentials=args.credentials or "", tls_ca=args.ca or "", tls_cert=args.cert or "",
                       tls_key=args.key or "", connect_timeout_ms=int(connect_timeout_s * 1000))


def open_tool_session(zc: ZenohConfig, role: str):
    """A client session for ``zc`` as ``role``. Raises ConfigError (credentials file; nothing
    listening at any endpoint once Zenoh gave up, with what to do) or zenoh's error (refused)."""
    try:
        return zenoh.open(zenoh_config(zc, mode="client", kind=role, name=role))
    except Exception:
        # Zenoh's own error here is a raw Rust one ("Unable to connect to any of [...]! at
        # .../orchestrator.rs"): when nothing listens at all, say that, and what to do.
        if not wait_reachable(list(zc.connect), 0.0):
            raise ConfigError(f"no Zenoh router is listening at {', '.join(zc.connect)}. Start the lab first "
                              f"(`twotank run DEPLOY.toml` starts its router on 127.0.0.1), or run one alone "
                              f"(`twotank router --listen tcp/127.0.0.1:7447`), or give --connect the router's "
                              f"endpoint") from None
        raise
