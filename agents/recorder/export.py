"""``twotank export SOURCE --rrd OUT | --csv DIR | --foxglove OUT``: rebuild the Rerun recording from
the MCAP archive alone, or export the archive's traces as CSV or as an MCAP that Foxglove opens
(JSON channels with JSON schemas: :mod:`.traces`). SOURCE is the archive or its run directory.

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


def source_archive(source: Path) -> Path:
    """The MCAP archive of SOURCE: the file itself, or the one .mcap of a run directory (the first
    by name when a restarted recorder left several). ValueError naming SOURCE otherwise."""
    if source.is_dir():
        found = sorted(source.glob("*.mcap"))
        if not found:
            raise ValueError(f"{source}: no .mcap archive in this directory")
        return found[0]
    if not source.is_file():
        raise ValueError(f"{source}: no such file or directory")
    return source


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank export", description=describe(__doc__))
    ap.add_argument("mcap", type=Path, metavar="SOURCE", help="the archive (DIR/<run>.mcap) or its run directory")
    ap.add_argument("--rrd", type=Path, help="rebuild the Rerun recording into this .rrd (overwritten)")
    ap.add_argument("--csv", type=Path, metavar="DIR", help="write the traces as CSV: DIR/<rig>.<stream>.csv")
    ap.add_argument("--foxglove", type=Path, metavar="OUT",
                    help="write an MCAP for Foxglove: JSON-encoded channels with JSON schemas")
    ap.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                    help="chunk compression of the --foxglove MCAP (default zstd)")
    ap.add_argument("--recording-id", default=None, help="recording id (default: the archive's)")
    args = ap.parse_args(argv)
    if not (args.rrd or args.csv or args.foxglove):
        ap.error("nothing to write: give --rrd OUT, --csv DIR and/or --foxglove OUT")
    try:
        args.mcap = source_archive(args.mcap)
        archive.check(args.mcap)
    except ValueError as e:
        print(f"twotank export: {e}", file=sys.stderr)
        return 2
    try:
        if args.rrd:
            r = export(args.mcap, args.rrd, recording_id=args.recording_id)
            cut = "" if r["complete"] else " (archive cut short: exported up to its last flush)"
            print(f"{args.rrd}: {r['records']} records, {r['rows']} rows, {r['bad']} undecodable, "
                  f"rigs {','.join(r['rigs'])}{cut}")
        if args.csv:
            from .traces import to_csv

            r = to_csv(args.mcap, args.csv)
            print(f"{args.csv}: {len(r['files'])} CSV files, {r['rows']} rows, {r['bad']} undecodable")
        if args.foxglove:
            from .traces import to_foxglove

            r = to_foxglove(args.mcap, args.foxglove, compression=args.compression)
            print(f"{args.foxglove}: {r['messages']} JSON messages for Foxglove, {r['bad']} undecodable")
    except ValueError as e:  # not an MCAP archive
        print(f"twotank export: {e}", file=sys.stderr)
        return 2
    return 0
