"""The session of an operator tool (``twotank param``, ``twotank monitor``): one code path for their
``--connect`` / ``--credentials`` / ``--ca`` / ``--cert`` / ``--key`` options, so a tool reaches the
secure lab router exactly as an agent does (:func:`agents.runtime.session.zenoh_config`: client mode,
explicit endpoints, scouting off, usrpwd from a private credentials file, TLS / mutual TLS).
"""

from __future__ import annotations

import argparse

from agents.runtime.deploy import ZenohConfig


def add_session_args(p: argparse.ArgumentParser, role: str) -> None:
    """The security options of a tool whose lab role is ``role`` (its credentials file's name)."""
    p.add_argument("--credentials", metavar="FILE", help=f"credentials file (secrets/zenoh/{role}.toml)")
    p.add_argument("--ca", metavar="FILE", help="lab CA certificate for tls/ endpoints")
    p.add_argument("--cert", metavar="FILE", help="this host's certificate (mutual TLS)")
    p.add_argument("--key", metavar="FILE", help="this host's private key (mutual TLS)")


def tool_zenoh(args: argparse.Namespace, connect_timeout_s: float, user: str = "", password: str = "") -> ZenohConfig:
    """The ZenohConfig of a tool from its parsed options (ValueError on an inconsistent set)."""
    return ZenohConfig(connect=list(args.connect), user=user, password=password,
                       credentials=args.credentials or "", tls_ca=args.ca or "", tls_cert=args.cert or "",
                       tls_key=args.key or "", connect_timeout_ms=int(connect_timeout_s * 1000))


def open_tool_session(zc: ZenohConfig, role: str):
    """A client session for ``zc`` as ``role``. Raises ConfigError (credentials file) or zenoh's
    error (refused, unreachable)."""
    import zenoh

    from agents.runtime.session import zenoh_config

    return zenoh.open(zenoh_config(zc, mode="client", kind=role, name=role))
