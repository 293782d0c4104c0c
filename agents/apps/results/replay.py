"""``twotank replay FILE.mcap [--speed X | --lockstep] [--connect EP]... | [--listen EP]...``: republish an archive.

Every data record goes back on its own key with its archived bytes, in the archive's (arrival)
order — to re-render a run in a viewer, recompute metrics, or feed an agent:

- ``--speed X`` (default 1): X times *experiment* time, paced on the plant's clock (each ``levels``
  sample goes out at its time ``t`` / X; everything else in its archived order between them): a
  1000 s run at ``--speed 10`` takes 100 s, whether it was run in lock-step (16 s of wall time) or
  on the wall clock. An archive without ``levels`` is paced on its receive times instead;
- ``--lockstep``: as fast as possible, in order (publishers use BLOCK congestion control, so a
  slow subscriber slows the replay down instead of losing samples).

The per-sample streams (``levels``, ``pump``, ...) also go, 32 at a time, to their batch keys, as a
lock-step run's agents send them (:mod:`agents.bus.feed`): an agent of a lock-step deploy file
(a metrics agent recomputing the figures) reads those, a realtime one and a script the stream keys.
Before the first sample it waits (``--wait-s``, default 5 s) until a subscriber matches every
``levels`` key of the archive (alone or batched), so a monitor or viewer started after the replay
sees the run from its start. ``--liveliness`` also replays the agents' tokens (off by default: on a
live lab they would impersonate real agents).

Where it publishes: ``--connect EP`` (default tcp/127.0.0.1:7447) joins a running router as a client
(the lab's, or ``twotank router``); ``--listen EP`` makes the replay its own router on EP (a finished
run's router is gone with it): monitors and viewers connect there. Scouting is off either way.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable

import zenoh

from agents.apps.cli import describe
from agents.shells.recorder import archive
from agents.core.config import ConfigError
from agents.bus.deploy import LockstepConfig, ZenohConfig
from agents.bus.feed import Feed
from agents.bus.session import open_session
from agents.bus.toolsession import add_session_args, normalize_endpoint, open_tool_session, tool_zenoh
from twotank_msgs import keys
from twotank_msgs.keys import SAMPLED, Stream


def _sampled(key: str) -> tuple[str, Stream] | None:
    """(rig, stream) of a per-sample stream's key (which has a batch key), else None."""
    try:
        rig, kind, agent = keys.parse(key)
    except ValueError:
        return None
    if agent is not None:  # alive, params
        return None
    st = Stream(kind)
    return (rig, st) if st in SAMPLED else None


def experiment_clock(records) -> Callable[[archive.Record], int | None]:
    """When a record is due, in ns on the replay's timeline, or None for "right after the one
    before it": a ``levels`` record at its sample time (the plant's clock: the run's experiment
    time, the same in a lock-step and a realtime run); the others in their archived order. An
    archive without ``levels`` (none of the plant's samples) is paced on its receive times."""
    levels: dict[str, bool] = {}  # key -> whether it is a levels key (parsed once per key)

    def is_levels(r) -> bool:
        hit = levels.get(r.key)
        if hit is None:
            hit = levels[r.key] = not r.is_liveliness and (_sampled(r.key) or (None, None))[1] is Stream.LEVELS
        return hit

    if any(is_levels(r) for r in records):
        return lambda r: r.sample_ns if is_levels(r) else None
    return lambda r: r.receive_ns


def replay(path: str | Path, session: zenoh.Session, *, speed: float | None = 1.0, wait_s: float = 5.0,
           liveliness: bool = False, log=print) -> dict:
    """Republish the archive ``path`` on ``session``; ``speed`` None = lock-step (as fast as possible).
    Returns counts: published, liveliness, keys, complete, waited_s, wall_s."""
    if speed is not None and not speed > 0:
        raise ValueError(f"speed must be > 0 (times the original pace), got {speed!r}")
    recs = archive.read(path)
    block = zenoh.CongestionControl.BLOCK
    defaults = LockstepConfig()
    feed = Feed(defaults.observer_batch, defaults.observer_flush_s)
    pubs: dict[str, object] = {}
    clocks: list[tuple] = []  # per levels key: its publisher, and its batch key's
    for r in recs.records:
        if not r.is_liveliness and r.key not in pubs:
            alone = pubs[r.key] = session.declare_publisher(r.key, congestion_control=block)
            sampled = _sampled(r.key)
            if sampled is not None:
                bpub = session.declare_publisher(keys.batch(*sampled), congestion_control=block)
                pubs[r.key] = feed.publisher(sampled[1], alone, bpub)
                if sampled[1] is Stream.LEVELS:
                    clocks.append((alone, bpub))
    if not clocks:
        clocks = [(p,) for p in pubs.values()]

    def matched() -> bool:  # matching_status is an object (always true): its .matching says
        return all(any(p.matching_status.matching for p in c) for c in clocks)

    t0 = time.monotonic()
    while not matched() and time.monotonic() - t0 < wait_s:
        time.sleep(0.01)
    waited = time.monotonic() - t0
    if not matched():
        log(f"twotank replay: no subscriber on some levels key after {wait_s:g} s: publishing anyway")
    tokens: dict[str, object] = {}
    n = n_live = 0
    clock = experiment_clock(recs.records)
    start_wall, first_ns = time.monotonic(), None
    try:
        for r in recs.records:
            at_ns = clock(r) if speed is not None else None
            if at_ns is not None:
                first_ns = at_ns if first_ns is None else first_ns
                lag = start_wall + max(0, at_ns - first_ns) / 1e9 / speed - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
            if r.is_liveliness:
                if liveliness:
                    if r.alive and r.key not in tokens:
                        tokens[r.key] = session.liveliness().declare_token(r.key)
                    elif not r.alive and r.key in tokens:
                        tokens.pop(r.key).undeclare()
                    n_live += 1
                continue
            pubs[r.key].put(r.data)
            n += 1
    finally:
        feed.close()  # what waits for a batch goes out
        for tok in tokens.values():
            tok.undeclare()
        for p in pubs.values():
            p.undeclare()
    return {"published": n, "liveliness": n_live, "keys": len(pubs), "complete": recs.complete,
            "waited_s": waited, "wall_s": time.monotonic() - start_wall}


def open_replay_session(args: argparse.Namespace) -> zenoh.Session:
    """The replay's session: its own router on ``--listen`` (scouting off, nothing else of the
    lab's configuration), else a client of ``--connect`` (default tcp/127.0.0.1:7447) as a tool
    (credentials, TLS). ConfigError naming a bad endpoint."""
    if args.listen:
        listen = [normalize_endpoint(ep) for ep in args.listen]
        session = open_session(ZenohConfig(), mode="router", listen=listen)
        print(f"twotank replay: router listening on {', '.join(listen)}: connect monitors and viewers there "
              f"(twotank monitor --connect {listen[0]})", file=sys.stderr, flush=True)
        return session
    args.connect = args.connect or ["tcp/127.0.0.1:7447"]
    return open_tool_session(tool_zenoh(args, connect_timeout_s=args.connect_timeout_s), "operator")


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank replay", description=describe(__doc__))
    ap.add_argument("mcap", type=Path, help="the archive (DIR/<run>.mcap)")
    pace = ap.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0,
                      help="times experiment time (default 1: the run's own time; a 1000 s run at 10 takes 100 s)")
    pace.add_argument("--lockstep", action="store_true", help="as fast as possible, in order")
    add_session_args(ap, "operator", required=False,
                     connect_help="a running router's endpoint (repeatable; default tcp/127.0.0.1:7447)")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="be the router instead: listen on ENDPOINT (HOST:PORT or tcp/HOST:PORT, repeatable) for "
                         "monitors and viewers to connect to (a finished run's router is gone)")
    ap.add_argument("--wait-s", type=float, default=5.0,
                    help="wait this long for a subscriber of every rig's levels before the first sample "
                         "(s, default 5): start the monitor or viewer meanwhile")
    ap.add_argument("--liveliness", action="store_true", help="also replay the agents' liveliness tokens")
    args = ap.parse_args(argv)
    if not args.mcap.is_file():
        print(f"twotank replay: {args.mcap}: no such file", file=sys.stderr)
        return 2
    try:
        archive.check(args.mcap)  # before the Zenoh session: a wrong file is the user's error
    except ValueError as e:
        print(f"twotank replay: {e}", file=sys.stderr)
        return 2
    if not args.lockstep and not args.speed > 0:
        print(f"twotank replay: --speed must be > 0, got {args.speed}", file=sys.stderr)
        return 2
    if args.listen and args.connect:
        print("twotank replay: --listen (be the router) or --connect (join one), not both", file=sys.stderr)
        return 2
    try:
        session = open_replay_session(args)
    except ConfigError as e:
        print(f"twotank replay: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # zenoh refusing the router (unreachable, credentials, TLS), a port in use
        print(f"twotank replay: cannot open the Zenoh session: {str(e).splitlines()[0] if str(e) else e!r}",
              file=sys.stderr)
        return 1
    try:
        r = replay(args.mcap, session, speed=None if args.lockstep else args.speed, wait_s=args.wait_s,
                   liveliness=args.liveliness, log=lambda m: print(m, file=sys.stderr))
        time.sleep(0.2)  # let the last samples leave before the session closes
    except KeyboardInterrupt:
        print("twotank replay: interrupted", file=sys.stderr)
        return 130
    finally:
        session.close()
    cut = "" if r["complete"] else " (archive cut short: replayed up to its last flush)"
    print(f"twotank replay: {r['published']} samples on {r['keys']} keys in {r['wall_s']:.2f} s{cut}",
          file=sys.stderr)
    return 0
