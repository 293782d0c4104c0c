"""``twotank export FILE.mcap --rrd OUT.rrd``: rebuild the Rerun recording from the MCAP archive alone.

Every archived record goes through the same path as in the live recorder (decode with the
any-message decoder, map, batch), with the archived receive time as ``wall_time``; the recording id
and the rigs come from the archive's metadata, so the rebuilt file is the same recording as the one
the recorder wrote (``rerun rrd compare --unordered`` agrees, up to chunking).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.cli import describe

from . import archive
from .rrd import RrdWriter


def rigs_of(path: str | Path) -> tuple[list[str], dict[str, str], bool]:
    """The rigs of an archive (metadata ``rigs``, then the keys in order of first appearance),
    its metadata, and whether it is complete."""
    status: dict = {}
    seen: list[str] = []
    for rec in archive.iter_records(path, status):
        rig = rec.key.split("/")[1]
        if rig not in seen:
            seen.append(rig)
    md = status["metadata"]
    rigs = [r for r in md.get("rigs", "").split(",") if r]
    return rigs + [r for r in seen if r not in rigs], md, status["complete"]


def export(mcap_path: str | Path, rrd_path: str | Path, *, recording_id: str | None = None) -> dict:
    """Write ``rrd_path`` from the archive ``mcap_path``; returns counts (records, rows, bad, complete)."""
    rigs, md, complete = rigs_of(mcap_path)
    w = RrdWriter(rrd_path, rigs=rigs, recording_id=recording_id or md.get("recording_id") or None)
    n = 0
    try:
        for rec in archive.iter_records(mcap_path):
            n += 1
            if rec.is_liveliness:
                w.log_liveliness(rec.key, rec.alive, rec.receive_ns)
            else:
                w.ingest(rec.key, rec.data, rec.receive_ns)
    finally:
        w.close()
    return {"records": n, "rows": w.n_rows, "bad": w.n_bad, "complete": complete, "rigs": rigs}


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank export", description=describe(__doc__))
    ap.add_argument("mcap", type=Path, help="the archive (DIR/<run>.mcap)")
    ap.add_argument("--rrd", type=Path, required=True, help="the .rrd to write (overwritten)")
    ap.add_argument("--recording-id", default=None, help="recording id (default: the archive's)")
    args = ap.parse_args(argv)
    if not args.mcap.is_file():
        print(f"twotank export: {args.mcap}: no such file", file=sys.stderr)
        return 2
    try:
        r = export(args.mcap, args.rrd, recording_id=args.recording_id)
    except ValueError as e:  # not an MCAP archive
        print(f"twotank export: {e}", file=sys.stderr)
        return 2
    cut = "" if r["complete"] else " (archive cut short: exported up to its last flush)"
    print(f"{args.rrd}: {r['records']} records, {r['rows']} rows, {r['bad']} undecodable, "
          f"rigs {','.join(r['rigs'])}{cut}")
    return 0
