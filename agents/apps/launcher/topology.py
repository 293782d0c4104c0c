"""Which agents run, where, and how they reach each other: the router's and the agents' endpoints
and command lines, planned before anything starts (free ports are picked here, nothing is spawned).

- Via a router (``zenoh.mode = "client"``, the default): ``twotank router`` on the deploy file's
  ``[router] listen`` (port 0: a free port on 127.0.0.1), every agent and the launcher connect to it;
  ``router.start = false`` uses the router at ``zenoh.connect`` instead.
- Peer links (``zenoh.mode = "peer"``): no router; each agent listens on its own free port and dials
  every other agent and the launcher, which listens too before any agent starts (an agent's first
  connect reaches it at once: dialing agents still starting would wait on connect retries, and
  samples published meanwhile would be missing from the trace).

Only the run's own agents put on its keys (``router.own_keys``, the default, when the launcher
starts the router without a config file and every agent itself): the router also listens on a
Unix socket in a private directory, the launcher and its agents connect there, each with a Zenoh
id drawn for this run, and the router's access control admits each one's puts on its own keys
only (:mod:`agents.bus.runacl`); ``router.listen`` stays the door for everyone else, who reads.
"""

from __future__ import annotations

import json
import os
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path

from agents.core.config import ConfigError
from agents.core.paths import ROOT
from agents.bus import runacl
from agents.bus.deploy import AgentEntry, Loaded
from agents.bus.session import run_rate_limits

LAUNCHER = "launcher"  #: the launcher's name on the bus (its liveliness token, its events' source)

Key = tuple[str, str]  #: (rig, agent name)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (bind to 0, read it, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def resolve_endpoint(ep: str) -> str:
    """``tcp/HOST:0`` → ``tcp/HOST:<free port>``; other endpoints unchanged."""
    proto, _, addr = ep.partition("/")
    host, _, port = addr.rpartition(":")
    if port == "0":
        return f"{proto}/{host}:{free_port()}"
    return ep


def connectable(ep: str) -> str:
    """The endpoint a local client connects to for a listen endpoint (0.0.0.0 / [::] → 127.0.0.1)."""
    proto, _, addr = ep.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::"):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def host_of(entry: AgentEntry) -> str:
    """The deploy file's ``host`` of an agent entry ("" if its table names none)."""
    return getattr(entry.config, "host", "")


@dataclass
class Topology:
    """The endpoints of one run. connect_of / listen_of: per agent (rig, name), what it dials and
    where it listens; own_connect / own_listen: the launcher's; router_argv: the router to start
    (None: peer links, or a router someone else runs). With the run's own keys
    (:mod:`agents.bus.runacl`): zid_of / own_zid the Zenoh ids of the agents and the launcher,
    public the router's endpoints for everyone else, private the directory of its socket (removed
    at the end of the run)."""

    peer: bool
    connect_of: dict[Key, list[str]]
    listen_of: dict[Key, list[str]] = field(default_factory=dict)
    own_connect: list[str] = field(default_factory=list)
    own_listen: list[str] = field(default_factory=list)
    router_argv: list[str] | None = None
    zid_of: dict[Key, str] = field(default_factory=dict)
    own_zid: str | None = None
    public: list[str] = field(default_factory=list)
    private: Path | None = None

    def endpoints(self) -> list[str]:
        """Every endpoint the launcher's session touches or its agents listen on (CPU placement)."""
        return self.own_connect + self.own_listen + [ep for eps in self.listen_of.values() for ep in eps]

    def describe(self) -> str:
        if self.peer:
            return "peer links"
        if self.private is not None:
            return f"via {', '.join(self.public)}; the run's agents alone put on its keys"
        return "via " + ", ".join(self.own_connect)


def own_keys(loaded: Loaded, host: str | None) -> bool:
    """Whether the run's keys take puts from its own agents only (:mod:`agents.bus.runacl`): the
    deploy says so (``router.own_keys``), the launcher starts the router without a config file of
    its own (which says its own access control) and starts every agent (``--host``: agents of other
    hosts reach the router over the network)."""
    dep = loaded.deploy
    return (dep.router.own_keys and dep.router.start and not dep.router.config and dep.zenoh.mode == "client"
            and host is None)


def plan(loaded: Loaded, host: str | None = None) -> Topology:
    """The run's :class:`Topology` from its deploy file (ConfigError when it names no way to a router)."""
    dep = loaded.deploy
    keys = [(a.rig, a.name) for a in loaded.agents]
    if dep.zenoh.mode == "peer":
        listen_of = {key: [f"tcp/127.0.0.1:{free_port()}"] for key in keys}
        everyone = [ep for eps in listen_of.values() for ep in eps]
        own_listen = [f"tcp/127.0.0.1:{free_port()}"]
        connect_of = {key: [ep for ep in everyone if ep not in listen_of[key]] + own_listen for key in keys}
        return Topology(True, connect_of, listen_of, own_listen=own_listen)
    if own_keys(loaded, host):
        return _own_keys_plan(loaded, keys)
    if dep.router.start:
        listen = [resolve_endpoint(ep) for ep in dep.router.listen]
        connect = [connectable(ep) for ep in listen]
        argv = router_argv(loaded, listen)
    else:
        connect, argv = list(dep.zenoh.connect), None
        if not connect:
            raise ConfigError(f"{loaded.path}: router.start is false but zenoh.connect is empty")
    return Topology(False, {key: connect for key in keys}, own_connect=connect, router_argv=argv)


def _own_keys_plan(loaded: Loaded, keys: list[Key]) -> Topology:
    """The router on ``router.listen`` and on a Unix socket in a new private directory, with the
    access control of :func:`agents.bus.runacl.acl` (written there), every agent and the launcher
    on the socket with a Zenoh id of its own."""
    listen = [resolve_endpoint(ep) for ep in loaded.deploy.router.listen]
    private = runacl.private_dir()
    sock = runacl.local_endpoint(private)
    zid_of = {key: runacl.new_zid() for key in keys}
    own = runacl.new_zid()
    doc = runacl.acl([r.name for r in loaded.deploy.rigs],
                     [(a.rig, a.name, zid_of[(a.rig, a.name)], a.spec.streams()) for a in loaded.agents], own)
    acl_path = private / "acl.json"
    runacl.write_private(acl_path, json.dumps(doc, indent=1))
    return Topology(False, {key: [sock] for key in keys}, own_connect=[sock],
                    router_argv=router_argv(loaded, listen + [sock], acl_path), zid_of=zid_of, own_zid=own,
                    public=[connectable(ep) for ep in listen], private=private)


def router_argv(loaded: Loaded, listen: list[str], acl: Path | None = None) -> list[str]:
    """The command line of ``twotank router`` listening on ``listen``, with the run's rate limits
    (:func:`agents.bus.session.run_rate_limits`; with ``acl``, the file of its access control,
    each client's operator marks too: :data:`agents.bus.runacl.OPERATOR_RATE_HZ`) and its config
    file, if the deploy file names one, relative to the deploy file."""
    dep = loaded.deploy
    argv = [sys.executable, "-m", "agents.apps.cli", "router"] + [x for ep in listen for x in ("--listen", ep)]
    if dep.zenoh.cpu_placement and dep.mode == "lockstep":
        argv.append("--cpu-placement")
    limits = run_rate_limits(dep.mode, dep.router.pump_rate_limit_hz)
    if acl is not None:
        argv += ["--acl", str(acl)]
        limits["operator"] = runacl.OPERATOR_RATE_HZ
    for name, hz in limits.items():
        argv += ["--rate-limit", f"{name}={hz:g}"]
    if dep.router.config:
        argv += ["--config", str((Path(loaded.path).parent / dep.router.config).resolve())]
    return argv


def agent_argv(loaded: Loaded, entry: AgentEntry, topo: Topology, overrides: list[str], out: Path,
               manifest: Path | None = None) -> list[str]:
    """``python -m agents.apps.cli agent KIND --config DEPLOY --rig RIG --name NAME`` with its endpoints,
    the run's ``--set`` overrides, ``--wait-for launcher`` for the plant side (the clock: it starts
    once the launcher's trace listens) and kinds that ask for it (the scheduler's first window), and
    ``--out`` (absolute) and the run's ``--manifest`` file for kinds that write files of the run
    (the recorder: what was run goes into the recording); ``--held-by launcher`` for every agent:
    it exits once the launcher is gone (:mod:`agents.bus.lifecycle`)."""
    key = (entry.rig, entry.name)
    argv = [sys.executable, "-m", "agents.apps.cli", "agent", entry.kind, "--config", str(Path(loaded.path).resolve()),
            "--rig", entry.rig, "--name", entry.name]
    for ep in topo.connect_of[key]:
        argv += ["--connect", ep]
    for ep in topo.listen_of.get(key, []):
        argv += ["--listen", ep]
    if topo.peer:
        argv += ["--mode", "peer"]
    if key in topo.zid_of:
        argv += ["--zid", topo.zid_of[key]]
    for s in overrides:
        argv += ["--set", s]
    if entry.spec.clock or entry.spec.wait_for_launcher:
        argv += ["--wait-for", LAUNCHER]
    argv += ["--held-by", LAUNCHER]  # the launcher gone (even by kill -9), the agent stops and exits
    if entry.spec.outputs:  # e.g. the recorder: its .rrd/.mcap go next to summary.json
        argv += ["--out", str(Path(out).resolve())]
        if manifest is not None:
            argv += ["--manifest", str(manifest)]
    return argv


def child_env() -> dict[str, str]:
    """The environment of every child process: this one's, with the install root first on
    PYTHONPATH and unbuffered output (their logs are read while they run)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def local_agents(loaded: Loaded, host: str | None) -> list[AgentEntry]:
    """The agents this launcher starts: all of them, or (a lab across hosts) those whose ``host``
    is ``host``; says on stderr which it starts and which it only supervises."""
    local = [a for a in loaded.agents if host is None or host_of(a) == host]
    if host is not None:
        remote = [f"{a.rig}/{a.name} ({host_of(a) or 'no host'})" for a in loaded.agents if a not in local]
        print(f"twotank run: host {host!r}: starting {', '.join(f'{a.rig}/{a.name}' for a in local) or 'no agent'}"
              f"; supervising {', '.join(remote) or 'no other agent'}", file=sys.stderr)
    return local
