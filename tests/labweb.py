"""A user of the lab service over real HTTP (http.client): cookies kept as a browser keeps them,
forms sent urlencoded or multipart with the page's CSRF token, redirects not followed (the tests
look at them). Used by the lab service's tests and bench/bench_lab_service.py."""

from __future__ import annotations

import html
import http.client
import json
import os
import re
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlencode

ROOT = Path(__file__).resolve().parents[1]
CSRF = re.compile(r'name="csrf" value="([^"]*)"')


class Reply:
    def __init__(self, status: int, headers: dict, body: bytes, cookies: list[str] | None = None):
        self.status, self.headers, self.body = status, headers, body
        self.set_cookies = cookies or []  #: every Set-Cookie header, as sent

    @property
    def text(self) -> str:
        """The body as sent (HTML escapes and all)."""
        return self.body.decode(errors="replace")

    @property
    def msg(self) -> str:
        """The body as a reader sees it (HTML entities unescaped)."""
        return html.unescape(self.text)

    def json(self):
        return json.loads(self.body)

    def __repr__(self):
        return f"<Reply {self.status} {self.text[:200]!r}>"


class Web:
    """One user's browser-like session with the service at http://HOST:PORT."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.cookies: dict[str, str] = {}

    def request(self, method: str, path: str, body: bytes | None = None, headers: dict | None = None) -> Reply:
        h = dict(headers or {})
        if self.cookies:
            h["Cookie"] = "; ".join(f"{k}={v}" for k, v in self.cookies.items())
        c = http.client.HTTPConnection(self.host, self.port, timeout=30)
        try:
            c.request(method, path, body=body, headers=h)
            r = c.getresponse()
            data = r.read()
            for k, v in r.getheaders():
                if k.lower() == "set-cookie":
                    name, _, rest = v.partition("=")
                    value = rest.split(";", 1)[0].strip('"')
                    if "max-age=0" in v.lower() or 'expires=thu, 01 jan 1970' in v.lower() or value == "":
                        self.cookies.pop(name, None)
                    else:
                        self.cookies[name] = value
            return Reply(r.status, {k.lower(): v for k, v in r.getheaders()}, data,
                         [v for k, v in r.getheaders() if k.lower() == "set-cookie"])
        finally:
            c.close()

    def get(self, path: str, **headers) -> Reply:
        return self.request("GET", path, headers=headers)

    def post(self, path: str, fields: dict, csrf: str | None | bool = True, files: dict | None = None,
             headers: dict | None = None) -> Reply:
        """POST a form (``csrf`` True: the token of the experiments page; a string: that one; None: none)."""
        fields = dict(fields)
        if csrf is True:
            csrf = self.csrf()
        if csrf is not None:
            fields["csrf"] = csrf
        if files:
            body, ctype = multipart(fields, files)
        else:
            body, ctype = urlencode(fields).encode(), "application/x-www-form-urlencoded"
        return self.request("POST", path, body, {"Content-Type": ctype, **(headers or {})})

    def csrf(self, path: str = "/experiments") -> str:
        m = CSRF.search(self.get(path).text)
        assert m, f"no CSRF token on {path}"
        return m.group(1)

    def login(self, name: str, password: str) -> Reply:
        token = CSRF.search(self.get("/login").text).group(1)
        return self.post("/login", {"name": name, "password": password}, csrf=token)

    def submit(self, **fields) -> int:
        """Submit an experiment by the form; its id (asserts it was queued)."""
        files = fields.pop("files", None)
        r = self.post("/experiments", fields, files=files or {"law_file": ("", b"")})
        assert r.status == 303 and "/experiments/" in r.headers.get("location", ""), r
        return int(r.headers["location"].rsplit("/", 1)[1])

    def status(self, eid: int) -> dict:
        r = self.get(f"/experiments/{eid}/status.json")
        assert r.status == 200, r
        return r.json()

    def wait_state(self, eid: int, states, timeout_s: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            s = self.status(eid)
            if s["state"] in states:
                return s
            assert s["state"] in ("queued", "gating", "running"), f"experiment {eid} ended {s['state']}: {s}"
            assert time.monotonic() < deadline, f"experiment {eid} still {s['state']} after {timeout_s} s: {s}"
            time.sleep(0.1)


def multipart(fields: dict, files: dict) -> tuple[bytes, str]:
    """(body, content type) of a multipart/form-data form; ``files``: name → (filename, bytes)."""
    b = "----lab" + secrets.token_hex(8)
    out = []
    for k, v in fields.items():
        out.append(f'--{b}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode())
    for k, (fn, data) in files.items():
        out.append(f'--{b}\r\nContent-Disposition: form-data; name="{k}"; filename="{fn}"\r\n'
                   f'Content-Type: text/x-python\r\n\r\n'.encode() + data + b"\r\n")
    out.append(f"--{b}--\r\n".encode())
    return b"".join(out), f"multipart/form-data; boundary={b}"


def lab_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def twotank_lab(*args: str, stdin: str | None = None, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", "lab", *args], cwd=cwd, env=lab_env(),
                          input=stdin, capture_output=True, text=True, timeout=60)


def write_config(path: Path, port: int, data: Path, targets: str, extra: str = "") -> Path:
    path.write_text(f'listen = "127.0.0.1:{port}"\ndata_dir = "{data}"\n{extra}\n{targets}\n')
    return path


class Service:
    """``twotank lab serve --config FILE`` as a child process (stop: SIGTERM by pid; kill: SIGKILL)."""

    def __init__(self, config: Path, port: int, log: Path):
        self.config, self.port, self.log_path = config, port, log
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 30.0) -> "Service":
        self.log = open(self.log_path, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "lab", "serve", "--config", str(self.config)],
                                     cwd=ROOT, env=lab_env(), stdin=subprocess.DEVNULL, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, f"the service exited: {self.log_path.read_text()[-2000:]}"
            try:
                if Web("127.0.0.1", self.port).get("/login").status == 200:
                    return self
            except OSError:
                pass
            time.sleep(0.1)
        raise AssertionError(f"the service did not answer within {timeout_s} s: {self.log_path.read_text()[-2000:]}")

    def web(self) -> Web:
        return Web("127.0.0.1", self.port)

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(90)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        if self.proc is not None:
            self.log.close()


RERUN = Path(sys.executable).parent / "rerun"


def rrd_verify(path: Path) -> subprocess.CompletedProcess:
    """``rerun rrd verify PATH`` (the Rerun CLI of this environment)."""
    return subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)


def rig_without_board(tmp: Path) -> tuple[Path, Path, Path]:
    """(deploy file, rig file, pty link): deploy/rig-emulated.toml as a real lab has it — the board entry
    gone (the board is its own process: :class:`Board`) — with the rig file's port at a private
    link under ``tmp`` (other runs of the emulated rig keep /tmp/twotank-rig-emulated)."""
    link = tmp / "rig-pty"
    rig = tmp / "rig.toml"
    rig.write_text((ROOT / "deploy" / "rig" / "emulated.toml").read_text()
                   .replace('port = "/tmp/twotank-rig-emulated"', f'port = "{link}"'))
    text = (ROOT / "deploy" / "rig-emulated.toml").read_text()
    text = text.split("\n[rigs.agents.board]")[0].replace('config = "rig/emulated.toml"', f'config = "{rig}"')
    deploy = tmp / "rig-lab.toml"
    deploy.write_text(text)
    return deploy, rig, link


class Board:
    """The emulated Arduino as its own process (``twotank emulate-rig``), as a real board outlives
    a run: its last log line says when the pump was last switched off, and by what."""

    OFF = re.compile(r"pump (\d+) mV(?:, last switched off by (.+) at ([0-9.]+))?")

    def __init__(self, rig_file: Path, link: Path, log: Path):
        self.log_path = log
        self.log = open(log, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "emulate-rig", "--config", str(rig_file),
                                      "--link", str(link)], cwd=ROOT, env=lab_env(), stdin=subprocess.DEVNULL,
                                     stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 20
        while not link.exists():
            assert self.proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)

    def stop(self) -> tuple[int, str | None, float | None]:
        """Stop it (SIGTERM by pid); (pump mV at the stop, what last switched it off, when: wall s)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(20)
        self.log.close()
        m = self.OFF.search(self.log_path.read_text().splitlines()[-1])
        assert m, self.log_path.read_text()[-1000:]
        return int(m.group(1)), m.group(2), float(m.group(3)) if m.group(3) else None
