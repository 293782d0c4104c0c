"""``twotank param get|set --connect ENDPOINT --rig R --agent A [--credentials FILE] [--ca FILE]
[--cert FILE --key FILE] [KEY=VALUE]...``: read or change an agent's run-time parameters through its
``twotank/<rig>/params/<agent>`` queryable. On the secure lab router it runs as the ``operator`` role
(the only one whose queries on params/* the router lets through), with the monitor's session code
(:mod:`agents.bus.toolsession`).

``get`` prints the parameters as JSON. ``set`` sends the changes (each VALUE a TOML literal: 6,
0.5, true, "text") as a JSON object; the agent validates them all (an error names the bad key or
value and nothing changes), applies them from its next sample and publishes a ``param.set`` event.
Exit 0 on success, 1 on an error reply or no reply.
"""

from __future__ import annotations

import argparse
import getpass
import json
import os
import sys

from agents.core.config import ConfigError, parse_value
from agents.bus.toolsession import add_session_args, open_tool_session, tool_zenoh
from twotank_msgs import keys

from agents.kernels.plant.safety import SafetyRules

PUMP_MAX_V = SafetyRules().u_max_v  #: the plant side's clamp by default (the pump's 12 V)


def query(session, rig: str, agent: str, changes: dict | None, timeout_s: float = 5.0) -> tuple[bool, str]:
    """(ok, text): the agent's reply to a get (changes None) or a set; text is JSON or the error."""
    key = keys.params(rig, agent)
    payload = json.dumps(changes) if changes else None
    replies = session.get(key, payload=payload, timeout=timeout_s)
    for reply in replies:
        if reply.ok is not None:
            return True, reply.ok.payload.to_string()
        return False, reply.err.payload.to_string()
    return False, f"no reply from {key} within {timeout_s} s (is the agent up? is --connect right?)"


def parse_changes(items: list[str]) -> dict:
    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k.strip():
            raise ConfigError(f"{item!r}: expected KEY=VALUE")
        out[k.strip()] = parse_value(v.strip())
    return out


def read_password(user: str, env: dict | None = None) -> str:
    """The router password of ``user``: ``$TWOTANK_PASSWORD``, else a prompt on the terminal (never an
    argument, which every user of the host sees in ``ps``). ConfigError when neither is there."""
    env = os.environ if env is None else env
    pw = env.get("TWOTANK_PASSWORD", "")
    if pw:
        return pw
    if sys.stdin.isatty():
        return getpass.getpass(f"router password for {user}: ")
    raise ConfigError(f"--user {user}: no password: set TWOTANK_PASSWORD, run on a terminal to be asked, "
                      f"or use --credentials FILE (twotank secrets init writes one)")


def clamp_warnings(changes: dict) -> list[str]:
    """What a change asks that the plant side will not do: pump limits outside its 0..12 V clamp."""
    out = []
    for k, v in changes.items():
        name = k.rsplit(".", 1)[-1]
        if name in ("u_max_v", "u_min_v", "u_v") and isinstance(v, (int, float)) and not 0.0 <= v <= PUMP_MAX_V:
            out.append(f"{k}={v}: the plant side clamps the pump at 0..{PUMP_MAX_V:g} V (its safety limits) "
                       f"whatever the controller asks: above that the law saturates at the clamp")
    return out


def cli(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="twotank param", description="Read or change an agent's parameters at run time.")
    p.add_argument("action", choices=("get", "set"))
    p.add_argument("changes", nargs="*", metavar="KEY=VALUE", help="(set) the parameters to change")
    p.add_argument("--rig", required=True)
    p.add_argument("--agent", required=True)
    p.add_argument("--user", default="", help="router user name, with the password from $TWOTANK_PASSWORD or "
                   "a prompt (better: --credentials FILE; a password is never taken on the command line, "
                   "where `ps` shows it)")
    add_session_args(p, "operator", timeout_s=None,
                     connect_help="the router (or peer) to reach the lab through, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--timeout-s", type=float, default=5.0)
    args = p.parse_intermixed_args(argv)  # KEY=VALUE may come after the options, as users type it
    try:
        changes = parse_changes(args.changes) if args.action == "set" else None
        if args.action == "set" and not changes:
            raise ConfigError("set needs at least one KEY=VALUE")
        for w in clamp_warnings(changes or {}):
            print(f"twotank param: warning: {w}", file=sys.stderr)
        password = read_password(args.user) if args.user else ""
        zc = tool_zenoh(args, args.timeout_s, user=args.user, password=password)
        keys.params(args.rig, args.agent)  # names checked before connecting
        session = open_tool_session(zc, "operator")
    except (ConfigError, ValueError) as e:
        print(f"twotank param: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # refused by the router (auth, TLS) or unreachable
        print(f"twotank param: cannot connect to {', '.join(args.connect)}: {e}", file=sys.stderr)
        return 1
    try:
        ok, text = query(session, args.rig, args.agent, changes, args.timeout_s)
    finally:
        session.close()
    print(text if ok else f"twotank param: {args.rig}/{args.agent}: {text}", file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1
