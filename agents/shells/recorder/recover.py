"""Recovery of a run's files after a recorder was cut short (kill -9, power loss): what ``twotank
export SOURCE --mcap OUT`` and ``--rrd OUT`` use, and what the launcher checks at the end of a run.

- :func:`mcap_complete` / :func:`rrd_complete`: whether a file has its footer (a look at its last
  bytes: an MCAP ends with its magic, a Rerun 0.41 ``.rrd`` with its ``RRF2FOOT`` footer).
- :func:`rewrite_mcap`: a complete, indexed MCAP from an archive cut short: every record up to the
  archive's last flush, the same channels, schemas and ``twotank.run`` metadata, plus a
  ``twotank.export`` metadata record saying where it came from.
- :func:`repair_rrd`: a valid ``.rrd`` from one cut short, without its archive: the file is cut at
  its last whole frame and its chunks are written again with a footer.

Pure file I/O (mcap, rerun.chunk): no Zenoh.
"""

from __future__ import annotations

import re
import tempfile
import warnings
from pathlib import Path

from agents.shells.recorder import archive

RRD_FOOTER = b"RRF2FOOT"
#: Size of an .rrd frame header (kind u64 + length u64), bytes: a frame whose payload is cut short
#: starts that many bytes before the payload offset Rerun's reader names.
RRD_FRAME_HEADER = 16


def mcap_complete(path: str | Path) -> bool:
    """Whether the MCAP file ``path`` ends with the MCAP magic (its footer was written)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            if f.tell() < 2 * len(archive.MCAP_MAGIC):
                return False
            f.seek(-len(archive.MCAP_MAGIC), 2)
            return f.read() == archive.MCAP_MAGIC
    except OSError:
        return False


def rrd_complete(path: str | Path) -> bool:
    """Whether the ``.rrd`` file ``path`` has its footer (``RRF2FOOT`` in its last 16 bytes)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            if f.tell() < 16:
                return False
            f.seek(-16, 2)
            return RRD_FOOTER in f.read()
    except OSError:
        return False


def rewrite_mcap(source: str | Path, out: str | Path) -> dict:
    """Write ``out``, a complete MCAP holding every record of the archive ``source`` (complete or cut
    short) in its order; returns {"records", "complete" (of the source), "last_receive_ns"}."""
    status: dict = {}
    n, last = 0, 0
    recs = archive.iter_records(source, status)
    first = next(recs, None)  # reading the first record fills in the run's metadata
    md = {k: v for k, v in status["metadata"].items() if k != "schema_version"}
    w = archive.ArchiveWriter(out, metadata=md)
    try:
        for rec in _chain(first, recs):
            if rec.is_liveliness:
                w.write_liveliness(rec.key, rec.alive, rec.sample_ns, rec.receive_ns, rec.seq)
            else:
                w.write(rec.key, rec.data, rec.sample_ns, rec.receive_ns, rec.seq)
            n += 1
            last = max(last, rec.receive_ns)
        w.add_metadata("twotank.export", {"source": str(source), "source_complete": status["complete"],
                                          "records": n, "last_receive_ns": last})
    finally:
        w.close()
    return {"records": n, "complete": status["complete"], "last_receive_ns": last}


def _chain(first, rest):
    if first is not None:
        yield first
    yield from rest


def repair_rrd(source: str | Path, out: str | Path) -> dict:
    """Write ``out``, a valid ``.rrd`` with every whole chunk of ``source`` (a file cut short is cut
    at its last whole frame first); returns {"chunks", "complete" (of the source), "cut_bytes"}.
    ValueError naming ``source`` if nothing of it can be read."""
    # lazy: rerun costs ~0.4 s to import and only an .rrd repair needs it (the recorder's MCAP
    # recovery and `twotank export --mcap/--csv/--foxglove` do not)
    from rerun.chunk import LazyChunkStream, RrdReader

    source, out = Path(source), Path(out)
    data = source.read_bytes()
    complete = rrd_complete(source)
    cut = 0
    with tempfile.TemporaryDirectory() as d:
        path = source
        for _ in range(8):  # each try cuts at the frame the reader names
            try:
                with warnings.catch_warnings():  # "no footer: legacy format": what we are here for
                    warnings.simplefilter("ignore")
                    reader = RrdReader(path)
                chunks = list(reader.stream().to_chunks())
                stores = [s for s in reader.recordings() if s.kind == "recording"]
                break
            except RuntimeError as e:
                m = re.search(r"start (\d+)", str(e))
                if m is None or int(m.group(1)) <= RRD_FRAME_HEADER:
                    raise ValueError(f"{source}: not a readable .rrd ({e})") from None
                end = int(m.group(1)) - RRD_FRAME_HEADER
                cut = len(data) - end
                data = data[:end]
                path = Path(d) / "cut.rrd"
                path.write_bytes(data)
        else:
            raise ValueError(f"{source}: could not find the last whole frame of this .rrd")
    app = stores[0].application_id if stores else "twotank-lab"
    rid = stores[0].recording_id if stores else source.stem
    LazyChunkStream.from_iter(chunks).write_rrd(out, application_id=app, recording_id=rid)
    return {"chunks": len(chunks), "complete": complete, "cut_bytes": cut}
