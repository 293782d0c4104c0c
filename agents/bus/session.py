"""A Zenoh session from the deploy file's ``[zenoh]`` table (and the launcher's resolved endpoints).

Defaults are the lab's rules: client mode around a router, every endpoint explicit, multicast
scouting and gossip off (nothing is discovered, everything is named), a client waits for a router
that is still starting (``connect/timeout_ms`` -1) and retries every 0.1-1 s (:data:`CONNECT_RETRY`,
not Zenoh's 1-4 s backoff), optional usrpwd credentials.

CPU placement (:func:`place_threads`, applied by :func:`open_session` before Zenoh starts its
threads, which inherit it): the processes on a lock-step step's critical path (the router and the
agent kinds whose descriptor says ``critical``: the plant or rig bridge, the controller, the board
emulator) share ONE core, the listeners (recorder, metrics, scheduler) get the others. Why: a message between threads on two different cores costs
a cross-core wake-up, expensive here (2-core VM: the bare router round trip is ~290 us spread over
both cores, ~80 us with the three processes on one), and a listener woken by every sample must not
take the core the next hop needs. The core is picked from the session's endpoints, so every process
of one run (same router, or same peer endpoints) lands on the same core and concurrent runs spread.
Lock-step runs only (a realtime loop waits on the clock: pinned to one core, its processes would
lose half the machine when it is loaded). ``cpu_placement = false`` in the deploy file's ``[zenoh]`` table turns it off (the router the launcher
starts follows it through ``twotank router --cpu-placement``).
"""

from __future__ import annotations

import json
import math
import os
import zlib
from pathlib import Path

import zenoh

from agents.bus.deploy import ZenohConfig
from twotank_msgs import MAX_BYTES, keys
from twotank_msgs.keys import Stream

#: What a router without a config file (the one ``twotank run`` starts) gets, as deploy/zenoh/*.json5
#: have it: payloads above twotank_msgs.MAX_BYTES on the lab's keys are dropped at the router, and no
#: transport message above RX_MAX_MESSAGE_BYTES is read.
SIZE_FILTER = [{"id": "message-size", "flows": ["ingress", "egress"], "messages": ["put", "delete", "query", "reply"],
                "key_exprs": ["twotank/**"], "size_limit": MAX_BYTES}]
RX_MAX_MESSAGE_BYTES = 1 << 20
#: With the run's own keys (agents.bus.runacl), the one stream anyone may put on, operator marks
#: (the console's are ~300 bytes), is cut at OPERATOR_PUT_MAX_BYTES at the router. Measured (bench
#: diagnostics, zenoh 1.10): 50 messages of 4 KB or more make each session they reach allocate ~20 MB
#: (the router ~35 MB) that it keeps; of 2 KB, nothing. A stranger's large marks reach no one.
OPERATOR_PUT_MAX_BYTES = 2048
OPEN_SIZE_FILTER = [{"id": "operator-size", "flows": ["ingress"], "messages": ["put"],
                     "key_exprs": [keys.stream_all(Stream.OPERATOR)], "size_limit": OPERATOR_PUT_MAX_BYTES}]


def rate_limits(per_client_hz: dict[str, float]) -> list[dict]:
    """A router's Zenoh ``downsampling`` for ``{stream: Hz}``: each client's puts on that stream of
    any rig, at most Hz a second, the excess dropped in the router (ingress: per client, so one
    broken client's flood is cut at the router and does not crowd out the others' commands).
    For realtime runs only: the transport batches messages sent close together, so a lock-step
    stream even at a tenth of the limit loses samples (measured: 300 us apart, 10 kHz, 11 % lost)."""
    for name, hz in per_client_hz.items():
        Stream(name)
        if not (isinstance(hz, (int, float)) and math.isfinite(hz) and hz > 0):
            raise ValueError(f"rate limit of {name!r} must be > 0 Hz, got {hz!r}")
    return [{"id": "rate-limit", "flows": ["ingress"], "messages": ["put"],
             "rules": [{"key_expr": keys.stream_all(name), "freq": float(hz)} for name, hz in per_client_hz.items()]}]


#: Realtime runs: a client's pump puts closer than 1/PUMP_RATE_LIMIT_HZ to its previous one are
#: dropped at the router. Zenoh's downsampling keeps a minimum spacing (not a token bucket), so
#: the limit is far above a law's one command per sample (Ts >= 10 ms here): two commands of one
#: client within 1 ms (a catch-up after a stall) lose the second, which the plant's watchdog
#: covers; a flat-out flood (~10^6 puts/s) reaches the plant as at most 1,000/s.
PUMP_RATE_LIMIT_HZ = 1000.0


def run_rate_limits(mode: str, pump_hz: float | None = None) -> dict[str, float]:
    """The router rate limits (:func:`rate_limits`) of a run in ``mode``: pump at ``pump_hz`` per
    client (the deploy file's ``router.pump_rate_limit_hz``; 0: none); unset, PUMP_RATE_LIMIT_HZ in
    realtime and none in lock-step (its pace is the loop's own, thousands of steps a second, and
    the transport batches)."""
    if pump_hz is None:
        pump_hz = PUMP_RATE_LIMIT_HZ if mode == "realtime" else 0.0
    return {Stream.PUMP.value: pump_hz} if pump_hz > 0 else {}


#: connect/retry of clients and peers (ms; see zenoh_config).
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}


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
    rate_limit_hz: dict[str, float] | None = None,
    zid: str | None = None,
    access_control: dict | None = None,
) -> zenoh.Config:
    """A zenoh.Config: ``zc`` with the given overrides (None: keep the deploy file's value).

    mode: "client", "peer" or "router"; connect/listen: endpoint lists; config_file: a JSON5 Zenoh
    config to start from (router configs with authentication / access control); kind, name: the
    agent's, for the ``{kind}``/``{name}`` of ``zc.credentials``/``zc.tls_cert``/``zc.tls_key``
    (tools that are not agents are ``operator``); rate_limit_hz: a router's per-client rate limits
    (:func:`rate_limits`); zid: this session's Zenoh id (hex; ``twotank run`` draws one per agent,
    :mod:`agents.bus.runacl`); access_control: a router's ``access_control`` object
    (:func:`agents.bus.runacl.acl`). Raises ConfigError on an unreadable or non-private credentials file.
    """
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    mode = mode or zc.mode
    if mode == "router" and not config_file:  # a config file says its own limits (deploy/zenoh/*.json5 do)
        conf.insert_json5("low_pass_filter", json.dumps(SIZE_FILTER))
        conf.insert_json5("transport/link/rx/max_message_size", json.dumps(RX_MAX_MESSAGE_BYTES))
    if mode == "router" and rate_limit_hz:
        conf.insert_json5("downsampling", json.dumps(rate_limits(rate_limit_hz)))
    if mode == "router" and access_control is not None:
        conf.insert_json5("access_control", json.dumps(access_control))
        if not config_file:  # what anyone may put (operator marks): no larger than their decoder takes
            conf.insert_json5("low_pass_filter", json.dumps(SIZE_FILTER + OPEN_SIZE_FILTER))
    if zid:
        conf.insert_json5("id", json.dumps(zid))
    conf.insert_json5("mode", json.dumps(mode))
    endpoints = list(connect if connect is not None else zc.connect)
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif mode != "router":
        conf.insert_json5("listen/endpoints", "[]")  # clients and peers listen only when told to
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    # With scouting off there is nothing to wait for: a router's zenoh.open would otherwise sleep
    # scouting/delay (500 ms by default, measured) before returning, though it already listens.
    conf.insert_json5("scouting/delay", "0")
    if mode != "router":
        t = zc.connect_timeout_ms if connect_timeout_ms is None else connect_timeout_ms
        conf.insert_json5("connect/timeout_ms", json.dumps(t))
        if mode == "client":
            # A client whose router restarts keeps retrying instead of exiting.
            conf.insert_json5("connect/exit_on_failure", "false")
        # Zenoh's default retry backs off 1 s, 2 s, 4 s: a client started a moment before its router
        # (or a peer before the peer it dials) would sit idle for seconds after it listens. Retry
        # fast instead (every 0.1 s at first, at most every 1 s: cheap, all on 127.0.0.1 or a LAN).
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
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
        # lazy: agents.bus.secrets (stdlib secrets, hmac, hashlib, random) is ~5 ms of every
        # agent's start-up (best of 5 runs), and only a deploy with credentials needs it
        from agents.bus.secrets import load_credentials, zenoh_auth_json

        conf.insert_json5("transport/auth/usrpwd", zenoh_auth_json(load_credentials(fill(zc.credentials))))
    if zc.tls_ca:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(fill(zc.tls_ca)))
    if zc.tls_cert:
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(fill(zc.tls_cert)))
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(fill(zc.tls_key)))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")


def _cpus() -> list[int]:
    """The CPUs this machine (or cgroup) offers, whatever mask the parent process left us."""
    try:
        spec = Path("/sys/fs/cgroup/cpuset.cpus.effective").read_text().strip()
        out = []
        for part in filter(None, spec.split(",")):
            a, _, b = part.partition("-")
            out += range(int(a), int(b or a) + 1)
        if out:
            return out
    except (OSError, ValueError):
        pass
    return list(range(os.cpu_count() or 1))


def place_threads(role: str, endpoints: list[str] | tuple[str, ...] = ()) -> set[int] | None:
    """Pin every thread of this process, and the threads it creates later, to the CPUs of ``role``:
    "critical" -> one core (picked from the ports of ``endpoints``: a router's listen endpoints are its
    clients' connect endpoints, and a peer's listen + connect endpoints are every peer's), "listener"
    -> the other cores. Returns the CPU set, or None when nothing was done (one CPU, an unknown role,
    or the OS refused). Where ``endpoints`` hold Unix sockets (the run's own link to the router
    ``twotank run`` starts, :mod:`agents.bus.runacl`), they alone pick the core: the router also
    listens on TCP for the others, its agents connect only to the socket."""
    cpus = _cpus()
    if len(cpus) < 2 or role not in ("critical", "listener"):
        return None
    local = [ep for ep in endpoints if ep.startswith("unixsock-stream/")]
    ports = sorted({ep.rsplit(":", 1)[-1] for ep in (local or endpoints)})
    crit = cpus[zlib.crc32(",".join(ports).encode()) % len(cpus)]
    mask = {crit} if role == "critical" else set(cpus) - {crit}
    done = False
    for tid in os.listdir("/proc/self/task"):  # sched_setaffinity(0) would move the calling thread only
        try:
            os.sched_setaffinity(int(tid), mask)
            done = True
        except OSError:
            pass
    return mask if done else None


def open_session(zc: ZenohConfig, role: str | None = None, **overrides) -> zenoh.Session:
    """zenoh.open(zenoh_config(zc, **overrides)), after :func:`place_threads` for the process's
    ``role``: "critical" or "listener" (an agent: its kind's descriptor says which,
    :attr:`agents.bus.registry.AgentKind.role`); a router is critical; None leaves other
    tools where they are."""
    mode = overrides.get("mode") or zc.mode
    if mode == "router":
        role = "critical"
    if role is not None and zc.cpu_placement:
        listen = list(overrides.get("listen") or [])
        place_threads(role, listen if mode == "router" else list(overrides.get("connect") or zc.connect) + listen)
    return zenoh.open(zenoh_config(zc, **overrides))
