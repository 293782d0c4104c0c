"""``twotank replay FILE.mcap [--speed X | --lockstep] [--connect ENDPOINT]...``: republish an archive.

Every data record goes back on its own key with its archived bytes, in the archive's (arrival)
order — to re-render a run in a viewer, recompute metrics, or feed an agent:

- ``--speed X`` (default 1): paced on the archived *receive* times, X times faster (the original
  timing: a lock-step run replays at its lock-step pace, a realtime run at Ts per sample);
- ``--lockstep``: as fast as possible, in order (publishers use BLOCK congestion control, so a
  slow subscriber slows the replay down instead of losing samples).

The per-sample streams (``levels``, ``pump``, ...) also go, 32 at a time, to their batch keys, as a
lock-step run's agents send them (:mod:`agents.bus.feed`): an agent of a lock-step deploy file
(a metrics agent recomputing the figures) reads those, a realtime one and a script the stream keys.
Before the first sample it waits (``--wait-s``, default 5 s) until a subscriber matches every
``levels`` key of the archive (alone or batched), so nothing is published into the void. ``--liveliness`` also
replays the agents' tokens (off by default: on a live lab they would impersonate real agents).
Client mode, connecting to ``--connect`` (default tcp/127.0.0.1:7447), scouting off.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import zenoh

from agents.apps.cli import describe
from agents.shells.recorder import archive
from agents.core.config import ConfigError
from agents.bus.deploy import LockstepConfig
from agents.bus.feed import Feed
from agents.bus.toolsession import add_session_args, open_tool_session, tool_zenoh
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

    def matched() -> bool:
        return all(any(p.matching_status for p in c) for c in clocks)

    t0 = time.monotonic()
    while not matched() and time.monotonic() - t0 < wait_s:
        time.sleep(0.01)
    waited = time.monotonic() - t0
    if not matched():
        log(f"twotank replay: no subscriber on some levels key after {wait_s:g} s: publishing anyway")
    tokens: dict[str, object] = {}
    n = n_live = 0
    start_wall, first_ns = time.monotonic(), None
    try:
        for r in recs.records:
            if speed is not None:
                first_ns = r.receive_ns if first_ns is None else first_ns
                due = start_wall + max(0, r.receive_ns - first_ns) / 1e9 / speed
                lag = due - time.monotonic()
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


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank replay", description=describe(__doc__))
    ap.add_argument("mcap", type=Path, help="the archive (DIR/<run>.mcap)")
    pace = ap.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="times the original pace (default 1)")
    pace.add_argument("--lockstep", action="store_true", help="as fast as possible, in order")
    add_session_args(ap, "operator", required=False,
                     connect_help="router endpoint (repeatable; default tcp/127.0.0.1:7447)")
    ap.add_argument("--wait-s", type=float, default=5.0, help="wait this long for subscribers (s, default 5)")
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
    args.connect = args.connect or ["tcp/127.0.0.1:7447"]
    try:
        session = open_tool_session(tool_zenoh(args, connect_timeout_s=args.connect_timeout_s), "operator")
    except ConfigError as e:
        print(f"twotank replay: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # zenoh refusing the router (unreachable, credentials, TLS)
        print(f"twotank replay: cannot open the Zenoh session: {e}", file=sys.stderr)
        return 1
    try:
        r = replay(args.mcap, session, speed=None if args.lockstep else args.speed, wait_s=args.wait_s,
                   liveliness=args.liveliness, log=lambda m: print(m, file=sys.stderr))
        time.sleep(0.2)  # let the last samples leave before the session closes
    finally:
        session.close()
    cut = "" if r["complete"] else " (archive cut short: replayed up to its last flush)"
    print(f"twotank replay: {r['published']} samples on {r['keys']} keys in {r['wall_s']:.2f} s{cut}",
          file=sys.stderr)
    return 0
