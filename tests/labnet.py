"""Test helpers for the secure lab network: free ports, a real router subprocess started from a
committed Zenoh config (with paths and endpoints overridden), client session configs with
credentials and TLS. Used by tests/test_security*.py, test_monitor*.py, test_faults*.py."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import threading
import sys
import time
from pathlib import Path

import zenoh
from procs import stop

REPO = Path(__file__).resolve().parents[1]
ROUTER_LAB = REPO / "deploy" / "zenoh" / "router-lab.json5"
MAKE_CERTS = REPO / "deploy" / "zenoh" / "make-certs.sh"

#: A router: open the config file, apply JSON overrides {"a/b": value}, serve until SIGTERM.
ROUTER_SCRIPT = r"""
import json, signal, sys, threading, zenoh
zenoh.init_log_from_env_or("error")
cfg = zenoh.Config.from_file(sys.argv[1])
for k, v in json.loads(sys.argv[2]).items():
    cfg.insert_json5(k, json.dumps(v))
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
signal.signal(signal.SIGINT, lambda *a: stop.set())
s = zenoh.open(cfg)
print("router up", flush=True)
stop.wait()
s.close()
"""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_certs(out: Path, *names: str) -> Path:
    """Run deploy/zenoh/make-certs.sh into ``out``; returns ``out``."""
    subprocess.run(["bash", str(MAKE_CERTS), "-o", str(out), *names], check=True, capture_output=True, text=True)
    return out


def lab_router_overrides(port: int, secrets_dir: Path, certs: Path, mtls: bool = False) -> dict:
    """Overrides that point deploy/zenoh/router-lab.json5 at a test port, dictionary and certificates."""
    return {
        "listen/endpoints": [f"tls/127.0.0.1:{port}"],
        "transport/auth/usrpwd/dictionary_file": str(secrets_dir / "router-users.txt"),
        "transport/link/tls/root_ca_certificate": str(certs / "ca.pem"),
        "transport/link/tls/listen_certificate": str(certs / "router.pem"),
        "transport/link/tls/listen_private_key": str(certs / "router-key.pem"),
        "transport/link/tls/enable_mtls": mtls,
    }


class Router:
    """A router subprocess (``python -c ROUTER_SCRIPT``) from a config file plus overrides."""

    def __init__(self, config: Path, overrides: dict, log: Path):
        self.config, self.overrides, self.log = config, overrides, log
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Router":
        self._logf = open(self.log, "ab")
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen(
            [sys.executable, "-c", ROUTER_SCRIPT, str(self.config), json.dumps(self.overrides)],
            stdout=self._logf, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + 20
        while b"router up" not in self.log.read_bytes():
            if self.proc.poll() is not None:
                raise RuntimeError(f"router exited {self.proc.returncode}: {self.log.read_text(errors='replace')}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"router did not come up: {self.log.read_text(errors='replace')}")
            time.sleep(0.05)
        return self

    def kill9(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc:
            stop([self.proc])
        if getattr(self, "_logf", None):
            self._logf.close()


def client_config(endpoint: str, user: str | None = None, password: str | None = None,
                  ca: Path | None = None, cert: Path | None = None, key: Path | None = None) -> zenoh.Config:
    """A client-mode config for ``endpoint``: explicit endpoint, scouting off, optional auth and TLS."""
    c: dict = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    transport: dict = {}
    if user is not None:
        transport["auth"] = {"usrpwd": {"user": user, "password": password}}
    tls: dict = {}
    if ca is not None:
        tls["root_ca_certificate"] = str(ca)
    if cert is not None:
        tls.update(enable_mtls=True, connect_certificate=str(cert), connect_private_key=str(key))
    if tls:
        transport["link"] = {"tls": tls}
    if transport:
        c["transport"] = transport
    return zenoh.Config.from_json5(json.dumps(c))


def wait_for(pred, timeout_s: float = 10.0, period_s: float = 0.02) -> bool:
    """Poll ``pred()`` until true or ``timeout_s`` elapsed; returns the last value (no timing asserted)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if pred():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(period_s)


# --- a whole rig as separate processes (no launcher: an agent's death must not stop the others) ---


def rss_kb(pid: int) -> int:
    """Resident set size of a process, kB (0 if it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


class RigProcs:
    """A plain router (``twotank router``) and every agent of a deploy file's rig, each started
    as ``python -m agents.apps.cli agent KIND ...`` (the launcher's command line), so that a test can
    kill -9 and restart any of them. Logs in ``logdir``."""

    def __init__(self, deploy: Path, rig: str, agents: dict[str, str], overrides: list[str], logdir: Path,
                 port: int | None = None, router_args: list[str] | None = None):
        self.deploy, self.rig, self.agents, self.overrides = deploy, rig, agents, overrides
        self.router_args = list(router_args or [])
        self.logdir = logdir
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs: dict[str, subprocess.Popen] = {}
        self.starts: dict[str, int] = {}
        self.env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")

    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        self.starts[name] = self.starts.get(name, 0) + 1
        log = open(self.logdir / f"{name}.{self.starts[name]}.log", "wb")
        p = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", *argv], stdout=log, stderr=subprocess.STDOUT,
                             env=self.env, cwd=REPO)
        log.close()
        self.procs[name] = p
        return p

    def start_router(self) -> None:
        self._spawn("router", ["router", "--listen", self.endpoint, *self.router_args])

    def start(self, name: str) -> None:
        kind = self.agents[name]
        argv = ["agent", kind, "--config", str(self.deploy), "--rig", self.rig, "--name", name,
                "--connect", self.endpoint, "--log-level", "INFO"]
        for s in self.overrides:
            argv += ["--set", s]
        self._spawn(name, argv + getattr(self, "extra", {}).get(name, []))

    def start_all(self, observer: bool = False) -> "Observer | None":
        """Router, then (``observer``) an Observer whose token the plant waits for before sample 0,
        so that it sees every sample from 0; then every agent. Returns the Observer (or None)."""
        self.start_router()
        obs = None
        if observer:
            obs = Observer(self.endpoint, self.rig, token=True)
            self.extra = {"plant": ["--wait-for", Observer.NAME]}
        for name in self.agents:
            self.start(name)
        return obs

    def log(self, name: str) -> str:
        return (self.logdir / f"{name}.{self.starts[name]}.log").read_text(errors="replace")

    def alive(self, name: str) -> bool:
        p = self.procs.get(name)
        return p is not None and p.poll() is None

    def kill9(self, name: str) -> None:
        p = self.procs[name]
        p.send_signal(signal.SIGKILL)
        p.wait(10)

    def stop_all(self) -> None:
        stop(reversed(list(self.procs.values())))


class Observer:
    """An independent session that records a rig's levels, pump, events and liveliness.

    Callbacks only append (key, bytes, wall time) under a lock; decoding is done on demand.
    It reconnects by itself if the router restarts (client, connect retries, no exit on failure).
    """

    NAME = "observer"  #: its liveliness token's agent name, when it declares one

    def __init__(self, endpoint: str, rig: str, token: bool = False):
        from agents.bus.deploy import ZenohConfig
        from agents.bus.session import zenoh_config

        self.rig = rig
        self.lock = threading.Lock()
        self.items: list[tuple[str, bytes, float]] = []
        self.alive_log: list[tuple[str, bool, float]] = []
        self.session = zenoh.open(zenoh_config(ZenohConfig(connect=[endpoint]), mode="client"))
        from twotank_msgs import keys as k

        def on_sample(s):
            with self.lock:
                self.items.append((str(s.key_expr), s.payload.to_bytes(), time.time()))

        def on_alive(s):
            with self.lock:
                self.alive_log.append((str(s.key_expr).rsplit("/", 1)[-1], s.kind == zenoh.SampleKind.PUT, time.time()))

        self._decls = [self.session.declare_subscriber(k.everything(rig), on_sample),
                       self.session.liveliness().declare_subscriber(k.alive_all(rig), on_alive, history=True)]
        if token:  # declared after the subscribers: whoever sees it can rely on them
            self._decls.append(self.session.liveliness().declare_token(k.alive(rig, self.NAME)))

    def decoded(self, stream):
        """[(msg, wall)] of ``stream`` received so far (undecodable ones skipped)."""
        from twotank_msgs import keys as k
        from twotank_msgs.codec import BadMessage, Decoder

        key, dec, out = k.stream(self.rig, stream), Decoder(stream), []
        with self.lock:
            items = [(b, w) for kk, b, w in self.items if kk == key]
        for b, w in items:
            try:
                out.append((dec.decode(b), w))
            except BadMessage:
                pass
        return out

    def close(self) -> None:
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:
                pass
        self.session.close()
