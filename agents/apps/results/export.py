"""``twotank export SOURCE --rrd OUT | --mcap OUT | --csv DIR | --foxglove OUT | --summary``: rebuild a
run's Rerun recording and archive, export the archive's traces as CSV or as an MCAP that Foxglove
opens (JSON channels with JSON schemas: :mod:`.traces`), or write the summary of a run whose launcher
did not (``--summary``: a run directory's summary.json, traces and events.jsonl from its manifest and
archive, :mod:`agents.apps.launcher.aftermath`; status ``aborted: launcher lost at t = …``).

SOURCE is a run directory (its ``.mcap``, else its ``.rrd``), an ``.mcap`` archive or an ``.rrd``,
complete or cut short by a killed recorder: ``--rrd`` writes a valid recording of everything up to
the source's last flush, ``--mcap`` a complete, indexed archive of it (:mod:`.recover`). An ``.rrd``
source gives an ``.rrd`` only (it does not keep the raw bus); the archive is preferred when both exist.

Every archived record goes through the same path as in the live recorder (decode with the
any-message decoder, map, batch), with the archived receive time as ``wall_time``; the recording id
and the rigs come from the archive's metadata, so the rebuilt file is the same recording as the one
the recorder wrote (``rerun rrd compare --unordered`` agrees, up to chunking).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.apps.cli import describe
from agents.apps.launcher.aftermath import recover_outputs
from agents.core.paths import output_dir, output_file

from agents.shells.recorder import archive
from agents.shells.recorder.recover import repair_rrd, rewrite_mcap
from agents.shells.recorder.rrd import RrdWriter
from agents.apps.results.traces import to_csv, to_foxglove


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
    """Write ``rrd_path`` from the archive ``mcap_path`` (compacted when closed, as the recorder's);
    returns counts (records, rows, bad, complete), the rigs and the writer's ``compaction``."""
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
    return {"records": n, "rows": w.n_rows, "bad": w.n_bad, "complete": complete, "rigs": rigs,
            "compaction": w.compaction}


def source_files(source: Path) -> tuple[Path | None, Path | None]:
    """(archive, recording) of SOURCE: a run directory's ``.mcap`` and ``.rrd`` (the first by name
    when a restarted recorder left several), or the file itself (an ``.rrd`` also finds the
    ``.mcap`` of the same stem beside it). ValueError naming SOURCE if it has neither."""
    if source.is_dir():
        mcaps, rrds = sorted(source.glob("*.mcap")), sorted(source.glob("*.rrd"))
        if not mcaps and not rrds:
            raise ValueError(f"{source}: no .mcap archive or .rrd recording in this directory")
        return (mcaps[0] if mcaps else None), (rrds[0] if rrds else None)
    if not source.is_file():
        raise ValueError(f"{source}: no such file or directory")
    if source.suffix == ".rrd":
        sib = source.with_suffix(".mcap")
        return (sib if sib.is_file() else None), source
    return source, None


def source_archive(source: Path) -> Path:
    """The MCAP archive of SOURCE: the file itself, or the one .mcap of a run directory (the first
    by name when a restarted recorder left several). ValueError naming SOURCE otherwise."""
    mcap, _ = source_files(source)
    if mcap is None:
        raise ValueError(f"{source}: no .mcap archive here")
    return mcap


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="twotank export", description=describe(__doc__))
    ap.add_argument("source", type=Path, metavar="SOURCE",
                    help="a run directory, an .mcap archive or an .rrd (also one cut short by a kill -9)")
    ap.add_argument("--rrd", type=Path, help="write the Rerun recording here (overwritten)")
    ap.add_argument("--mcap", type=Path, help="write a complete, indexed MCAP archive here (overwritten)")
    ap.add_argument("--csv", type=Path, metavar="DIR", help="write the traces as CSV: DIR/<rig>.<stream>.csv")
    ap.add_argument("--foxglove", type=Path, metavar="OUT",
                    help="write an MCAP for Foxglove: JSON-encoded channels with JSON schemas")
    ap.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                    help="chunk compression of the --foxglove MCAP (default zstd)")
    ap.add_argument("--recording-id", default=None, help="recording id (default: the archive's)")
    ap.add_argument("--summary", action="store_true",
                    help="(SOURCE a run directory whose launcher was lost) write its summary.json, <rig>.npz and "
                         "events.jsonl from its manifest.json and archive")
    ap.add_argument("--status", default=None, metavar="TEXT",
                    help="(--summary) the run's status (default: 'aborted: launcher lost' if an agent saw it go); "
                         "' at t = …' is added")
    ap.add_argument("--force", action="store_true", help="(--summary) replace a summary.json already there")
    args = ap.parse_args(argv)
    if not (args.rrd or args.mcap or args.csv or args.foxglove or args.summary):
        ap.error("nothing to write: give --rrd OUT, --mcap OUT, --csv DIR, --foxglove OUT and/or --summary")
    if args.summary:
        return _summary(args.source, args.status, args.force)
    try:
        mcap, rrd = source_files(args.source)
        if mcap is not None:
            archive.check(mcap)
        elif args.mcap or args.csv or args.foxglove:
            raise ValueError(f"{rrd}: an .rrd does not keep the raw bus: --mcap, --csv and --foxglove need the "
                             f"run's .mcap archive")
        for option, out in (("--rrd", args.rrd), ("--mcap", args.mcap), ("--foxglove", args.foxglove)):
            if out is not None and out.resolve() in {p.resolve() for p in (mcap, rrd) if p is not None}:
                raise ValueError(f"{out}: is the source itself; write elsewhere")
            if out is not None:
                output_file(out, option)
        if args.csv is not None:
            output_dir(args.csv, "--csv")
    except ValueError as e:
        print(f"twotank export: {e}", file=sys.stderr)
        return 2
    try:
        if args.mcap:
            r = rewrite_mcap(mcap, args.mcap)
            cut = "" if r["complete"] else f" (source {mcap.name} cut short: recovered up to its last flush)"
            print(f"{args.mcap}: {r['records']} records{cut}")
        if args.rrd and mcap is not None:
            r = export(mcap, args.rrd, recording_id=args.recording_id)
            cut = "" if r["complete"] else " (archive cut short: exported up to its last flush)"
            print(f"{args.rrd}: {r['records']} records, {r['rows']} rows, {r['bad']} undecodable, "
                  f"rigs {','.join(r['rigs'])}{cut}")
        elif args.rrd:
            r = repair_rrd(rrd, args.rrd)
            cut = "" if r["complete"] else f" (source cut short: {r['cut_bytes']} bytes of a torn frame left out)"
            print(f"{args.rrd}: {r['chunks']} chunks from {rrd.name}{cut}")
        if args.csv:
            r = to_csv(mcap, args.csv)
            print(f"{args.csv}: {len(r['files'])} CSV files, {r['rows']} rows, {r['bad']} undecodable")
        if args.foxglove:
            r = to_foxglove(mcap, args.foxglove, compression=args.compression)
            print(f"{args.foxglove}: {r['messages']} JSON messages for Foxglove, {r['bad']} undecodable")
    except (ValueError, OSError) as e:  # not an MCAP archive, an unreadable .rrd; the disk full
        print(f"twotank export: {e}", file=sys.stderr)
        return 2
    return 0


def _summary(run_dir: Path, status: str | None, force: bool) -> int:
    """``--summary``: the run directory's outputs from its manifest and archive (exit code)."""
    if not run_dir.is_dir():
        print(f"twotank export: --summary: {run_dir} is not a run directory", file=sys.stderr)
        return 2
    if (run_dir / "summary.json").exists() and not force:
        print(f"twotank export: {run_dir / 'summary.json'} exists (its launcher wrote it): not replaced "
              f"without --force", file=sys.stderr)
        return 2
    try:
        path, status = recover_outputs(run_dir, status)
    except ValueError as e:
        print(f"twotank export: {e}", file=sys.stderr)
        return 2
    print(f"{path}: status {status!r} (from {', '.join(p.name for p in sorted(run_dir.glob('*.mcap'))) or 'no archive'})")
    return 0
