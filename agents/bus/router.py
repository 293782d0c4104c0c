"""``twotank router``: a Zenoh router in a Python process (for a lab host, or the launcher).

Listens on the given endpoints (default tcp/127.0.0.1:7447), multicast scouting and gossip off,
optionally from a JSON5 config file (``deploy/zenoh/``: authentication, access control). Runs
until SIGINT/SIGTERM, then closes and exits 0. Prints ``router listening on ...`` once open.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from agents.bus.deploy import ZenohConfig
from agents.bus.session import open_session, rate_limits


def cli(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="twotank router", description="Run a Zenoh router alone.")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    p.add_argument("--config", default="", metavar="FILE.json5",
                   help="Zenoh JSON5 router config (e.g. deploy/zenoh/router-lab.json5); --listen still applies")
    p.add_argument("--cpu-placement", action="store_true",
                   help="pin the router to the core of the lock-step critical path (what twotank run does "
                        "on one host; see zenoh.cpu_placement)")
    p.add_argument("--rate-limit", action="append", default=[], metavar="STREAM=HZ",
                   help="drop each client's puts on STREAM (of every rig) above HZ a second, at the router "
                        "(repeatable; what twotank run sets for pump in realtime runs: a flood from one "
                        "broken client does not reach the plant)")
    p.add_argument("--acl", default="", metavar="FILE.json",
                   help="a Zenoh access_control object (JSON) for the router: what twotank run writes for "
                        "its own router, so that only the run's agents put on the run's keys (agents.bus.runacl)")
    args = p.parse_args(argv)
    acl = None
    if args.acl:
        try:
            acl = json.loads(open(args.acl, encoding="utf-8").read())
        except (OSError, ValueError) as e:
            p.error(f"--acl {args.acl}: {e}")
        if not isinstance(acl, dict):
            p.error(f"--acl {args.acl}: not a JSON object")
    try:
        limits = {k: float(v) for k, _, v in (x.partition("=") for x in args.rate_limit)}
        rate_limits(limits)
    except ValueError as e:
        p.error(f"--rate-limit: {e} (expected STREAM=HZ, e.g. pump=1000)")
    listen = args.listen or (None if args.config else ["tcp/127.0.0.1:7447"])
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        session = open_session(ZenohConfig(cpu_placement=args.cpu_placement), mode="router", listen=listen, config_file=args.config,
                               rate_limit_hz=limits, access_control=acl)
    except Exception as e:
        print(f"twotank router: cannot start: {e}", file=sys.stderr)
        return 1
    rates = "".join(f"; {k} at most {hz:g} Hz per client" for k, hz in limits.items())
    if acl is not None:
        rates += "; access control: each agent of the run puts on its own keys, everyone else reads"
    print(f"router listening on {', '.join(listen or ['(config file)'])} (zid {session.zid()}{rates})",
          file=sys.stderr, flush=True)
    while not stop.wait(0.5):
        pass
    session.close()
    return 0
