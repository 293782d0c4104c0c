"""A Zenoh session from the deploy file's ``[zenoh]`` table (and the launcher's resolved endpoints).

Defaults are the lab's rules: client mode around a router, every endpoint explicit, multicast
scouting and gossip off (nothing is discovered, everything is named), a client waits for a router
that is still starting (``connect/timeout_ms`` -1), optional usrpwd credentials.
"""

from __future__ import annotations

import json

import zenoh

from agents.runtime.deploy import ZenohConfig


def zenoh_config(
    zc: ZenohConfig,
    *,
    mode: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    connect_timeout_ms: int | None = None,
    config_file: str = "",
    kind: str = "operator",
    name: str = "",
) -> zenoh.Config:
    """A zenoh.Config: ``zc`` with the given overrides (None: keep the deploy file's value).

    mode: "client", "peer" or "router"; connect/listen: endpoint lists; config_file: a JSON5 Zenoh
    config to start from (router configs with authentication / access control); kind, name: the
    agent's, for the ``{kind}``/``{name}`` of ``zc.credentials``/``zc.tls_cert``/``zc.tls_key``
    (tools that are not agents are ``operator``). Raises ConfigError on an unreadable or
    non-private credentials file.
    """
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    mode = mode or zc.mode
    conf.insert_json5("mode", json.dumps(mode))
    endpoints = list(connect if connect is not None else zc.connect)
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif mode != "router":
        conf.insert_json5("listen/endpoints", "[]")  # clients and peers listen only when told to
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if mode != "router":
        t = zc.connect_timeout_ms if connect_timeout_ms is None else connect_timeout_ms
        conf.insert_json5("connect/timeout_ms", json.dumps(t))
        if mode == "client":
            # A client whose router restarts keeps retrying instead of exiting.
            conf.insert_json5("connect/exit_on_failure", "false")
    if zc.user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(zc.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(zc.password))
    if mode != "router":  # a router's own TLS and auth come from its config file
        _secure(conf, zc, kind, name or kind)
    return conf


def _secure(conf: zenoh.Config, zc: ZenohConfig, kind: str, name: str) -> None:
    """Credentials file and TLS files of ``zc`` (``{kind}``/``{name}`` filled in) into ``conf``."""
    fill = lambda s: s.replace("{kind}", kind).replace("{name}", name)  # noqa: E731
    if zc.credentials:
        from agents.runtime.secrets import load_credentials, zenoh_auth_json

        conf.insert_json5("transport/auth/usrpwd", zenoh_auth_json(load_credentials(fill(zc.credentials))))
    if zc.tls_ca:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(fill(zc.tls_ca)))
    if zc.tls_cert:
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(fill(zc.tls_cert)))
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(fill(zc.tls_key)))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")


def open_session(zc: ZenohConfig, **overrides) -> zenoh.Session:
    """zenoh.open(zenoh_config(zc, **overrides))."""
    return zenoh.open(zenoh_config(zc, **overrides))
