"""Test helpers for the secure lab network: free ports, a real router subprocess started from a
committed Zenoh config (with paths and endpoints overridden), client session configs with
credentials and TLS. Used by tests/test_security*.py, test_monitor*.py, test_faults*.py."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import zenoh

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
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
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
