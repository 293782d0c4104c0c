"""``twotank lab``: the shared remote lab.

    twotank lab serve [--config deploy/lab-service.toml] [--listen HOST:PORT] [--demo]
    twotank lab user add NAME --role student|instructor     (the password: a prompt, or stdin's first line)
    twotank lab user remove NAME | user list
    twotank lab token add NAME [--label TEXT]               (an API token for NAME's scripts, printed once)
    twotank lab submit --server URL exp.toml [--wait]       (the token: $TWOTANK_LAB_TOKEN or --token-file)

``serve`` binds only the address given (default the configuration's ``listen``, 127.0.0.1:8300).
``--demo`` makes the accounts ``demo`` (student) and ``instructor`` if they do not exist yet and
prints their passwords, once. Every verb but ``submit`` works on the store of the configuration's
data directory (default ``lab-data/``).
"""

from __future__ import annotations

import argparse
import getpass
import os
import sys
import time
from pathlib import Path

import msgspec

from agents.apps.lab import auth
from agents.apps.lab.client import ClientError, LabClient
from agents.apps.lab.config import DEFAULT_CONFIG, load_lab_config, parse_listen
from agents.apps.lab.experiment import read_exp_file
from agents.apps.lab.service import Lab
from agents.apps.lab.store import ROLES, Store, StoreError
from agents.core.config import ConfigError
from agents.core.paths import ROOT

DEMO_USERS = (("demo", "student"), ("instructor", "instructor"))


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="twotank lab", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="verb", required=True)
    cfg = argparse.ArgumentParser(add_help=False)
    cfg.add_argument("--config", default=None, metavar="FILE",
                     help=f"the lab's configuration (default {DEFAULT_CONFIG} of the install)")
    s = sub.add_parser("serve", parents=[cfg], help="run the service")
    s.add_argument("--listen", default=None, metavar="HOST:PORT", help="bind only this address (default: the config's)")
    s.add_argument("--demo", action="store_true", help="make the demo accounts if missing, print their passwords once")
    s.add_argument("--access-log", action="store_true", help="log every request (paths only, never a form's fields)")
    u = sub.add_parser("user", parents=[cfg], help="accounts: add NAME --role R | remove NAME | list")
    u.add_argument("action", choices=("add", "remove", "list"))
    u.add_argument("name", nargs="?")
    u.add_argument("--role", choices=ROLES, default="student")
    t = sub.add_parser("token", parents=[cfg], help="API tokens: add NAME [--label TEXT]")
    t.add_argument("action", choices=("add",))
    t.add_argument("name")
    t.add_argument("--label", default="script")
    m = sub.add_parser("submit", help="submit exp.toml to a running service")
    m.add_argument("--server", required=True, metavar="URL", help="the service, e.g. http://127.0.0.1:8300")
    m.add_argument("exp", metavar="exp.toml")
    m.add_argument("--token-file", default=None, metavar="FILE", help="a file holding the API token "
                   "(default: $TWOTANK_LAB_TOKEN)")
    m.add_argument("--wait", action="store_true", help="wait for the end, print the final state (exit 0 if completed)")
    return ap


def _config_path(arg: str | None) -> Path:
    return Path(arg) if arg else ROOT / DEFAULT_CONFIG


def open_store(config: str | None):
    cfg, targets = load_lab_config(_config_path(config))
    return cfg, targets, Store(Path(cfg.data_dir) / "lab.sqlite3")


def read_password(name: str) -> str:
    """A new password: asked twice on a terminal, else the first line of stdin (never argv)."""
    if sys.stdin.isatty():
        pw = getpass.getpass(f"password for {name}: ")
        if getpass.getpass("again: ") != pw:
            raise ValueError("the two passwords differ")
        return pw
    return sys.stdin.readline().rstrip("\r\n")


def user_cli(args) -> int:
    _, _, store = open_store(args.config)
    if args.action == "list":
        for u in store.users():
            print(f"{u['name']}\t{u['role']}")
        return 0
    if not args.name:
        print("twotank lab user: give the user's NAME", file=sys.stderr)
        return 2
    if args.action == "remove":
        if not store.remove_user(args.name):
            print(f"twotank lab user: no user {args.name!r}", file=sys.stderr)
            return 1
        print(f"removed {args.name} (their experiments stay)")
        return 0
    if store.user_by_name(args.name) is not None:
        print(f"twotank lab user: {args.name!r} exists already", file=sys.stderr)
        return 1
    store.add_user(args.name, args.role, auth.hash_password(read_password(args.name)))
    print(f"added {args.name} ({args.role})")
    return 0


def token_cli(args) -> int:
    _, _, store = open_store(args.config)
    u = store.user_by_name(args.name)
    if u is None:
        print(f"twotank lab token: no user {args.name!r}", file=sys.stderr)
        return 1
    tok = auth.new_secret()
    store.add_token(auth.digest(tok), u["id"], args.label)
    print(tok)
    return 0


def demo_accounts(store: Store) -> None:
    """The demo accounts, made now if missing, their passwords printed once (never stored in clear)."""
    for name, role in DEMO_USERS:
        if store.user_by_name(name) is None:
            pw = auth.new_secret()[:16]
            store.add_user(name, role, auth.hash_password(pw))
            print(f"twotank lab: demo account {name!r} ({role}), password {pw}  (shown once)", flush=True)


def serve_cli(args) -> int:
    import uvicorn  # lazy: the lab extra (uvicorn, starlette): `twotank lab user` works without it

    from agents.apps.lab.web import create_app  # lazy: the lab extra, as above

    cfg, targets = load_lab_config(_config_path(args.config))
    host, port = parse_listen(args.listen or cfg.listen)
    lab = Lab(cfg, targets, Path(cfg.data_dir))
    if args.demo:
        demo_accounts(lab.store)
    print(f"twotank lab: serving on http://{host}:{port}/ ({len(targets)} targets: {', '.join(targets)}; "
          f"data in {lab.data_dir})", flush=True)
    uvicorn.run(create_app(lab), host=host, port=port, log_level="warning", access_log=args.access_log,
                timeout_graceful_shutdown=3, lifespan="on")
    return 0


def submit_cli(args) -> int:
    token = (Path(args.token_file).read_text().strip() if args.token_file else os.environ.get("TWOTANK_LAB_TOKEN", ""))
    if not token:
        print("twotank lab submit: no API token: set $TWOTANK_LAB_TOKEN or give --token-file "
              "(make one on the service's tokens page, or `twotank lab token add NAME` on its host)", file=sys.stderr)
        return 2
    spec, law = read_exp_file(args.exp)
    body = {k: v for k, v in msgspec.to_builtins(spec).items() if v not in (None, "")}
    if law is not None:
        body["law_source"] = law.read_text(encoding="utf-8")
        body["law_file"] = law.name
    c = LabClient(args.server, token)
    got = c.post_json("/api/experiments", body)
    print(f"queued: {args.server.rstrip('/')}{got['url']}")
    if not args.wait:
        return 0
    while True:
        s = c.get_json(f"/api/experiments/{got['id']}")
        if s["state"] in ("refused", "completed", "aborted", "failed", "interrupted", "cancelled"):
            print(f"{s['state']}: {s['message']}")
            return 0 if s["state"] == "completed" else 1
        time.sleep(1.0)


def cli(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    fn = {"serve": serve_cli, "user": user_cli, "token": token_cli, "submit": submit_cli}[args.verb]
    try:
        return int(fn(args) or 0)
    except (ConfigError, StoreError, ValueError, ClientError) as e:
        print(f"twotank lab {args.verb}: {e}", file=sys.stderr)
        return 2
