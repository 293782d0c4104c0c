"""Exports of the MCAP archive for other tools: CSV traces and a Foxglove-readable MCAP.

- :func:`to_csv`: one CSV per rig and stream, ``DIR/<rig>.<stream>.csv``, one row per message in
  arrival order: ``t_s``, ``seq``, ``receive_ns`` (the recorder's clock, ns since the epoch), then
  the message's fields named as the result type names them (:mod:`agents.core.result`: ``h1_cm``,
  ``u_applied_v``, ``r_dot_cm_s``, ``q_in_cm3_s``; a pump or controller message's ``u`` is
  ``u_cmd_v``, a command); dict fields flattened (``internal.S``), lists and event data as JSON
  text. Undecodable records are counted, not written. And one CSV per rig of its trace,
  ``DIR/<rig>.trace.csv``: the archive read back as a result
  (:func:`agents.apps.results.readback.read_results`), one row per sample k, a column per field
  (:meth:`agents.core.result.Result.table`).
- :func:`to_foxglove`: an MCAP whose channels are **JSON**-encoded (message encoding ``json``) with
  a self-contained JSON schema each (schema encoding ``jsonschema``, no ``$ref``), which Foxglove
  decodes and plots as is (the archive's msgpack it cannot). The messages keep the wire contract's
  field names (``twotank_msgs``, whose schemas give each field's unit: ``levels.u_applied`` is the
  voltage applied, ``pump.u`` a command), so the channels are the bus's own. Topics ``/twotank/<rig>/<stream>``;
  ``log_time`` (Foxglove's timeline) = the experiment time ``t`` (ns from the run's start: a
  1000 s lock-step run spans 1000 s, however fast it ran), ``publish_time`` = the receive time
  (the recorder's clock, ns since the epoch), also in each message as the field ``receive_time``
  (``{sec, nsec}``, Foxglove's time type).
  Events are also on ``/twotank/<rig>/log`` as ``foxglove.Log`` (Foxglove's Log panel, stamped
  with the experiment time), liveliness on ``/twotank/<rig>/alive/<agent>`` as ``{"alive": bool}``.

Both read the archive record by record (a file cut short by a kill -9 exports up to its last flush).
Pure I/O module: no Zenoh, no Rerun.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import msgspec
from mcap.writer import CompressionType, Writer

from twotank_msgs import STREAM_TYPES, BadMessage, Decoder, Stream, keys

from agents.apps.results.readback import read_results
from agents.core.result import Result
from agents.shells.recorder import archive

#: The unit suffix of a message field in a CSV header (messages name fields by quantity; the
#: docstrings of twotank_msgs give the units).
FIELD_UNITS = {
    "h1": "cm", "h2": "cm", "u_applied": "v", "u_cmd_last": "v", "u": "v", "r": "cm", "r_dot": "cm_s",
    "r_ddot": "cm_s2", "q_in": "cm3_s",
}

#: foxglove.Log levels by event severity.
LOG_LEVEL = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
FOXGLOVE_LOG_SCHEMA = {
    "title": "foxglove.Log", "description": "A log message (Foxglove's Log panel)", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                        "nsec": {"type": "integer", "minimum": 0}}},
        "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
}


#: CSV headers that say more than the field's unit: a pump or controller message's u is a command.
RESULT_NAMES = {("pump", "u"): "u_cmd_v", ("controller", "u"): "u_cmd_v"}


def _header(name: str, stream: str = "") -> str:
    if (stream, name) in RESULT_NAMES:
        return RESULT_NAMES[(stream, name)]
    unit = FIELD_UNITS.get(name)
    return f"{name}_{unit}" if unit and not name.endswith(f"_{unit}") else name


def _row(msg, stream: str) -> dict:
    """A message of ``stream`` as a flat dict of CSV cells (field name with unit → value)."""
    out: dict = {}
    for k, v in msgspec.structs.asdict(msg).items():
        if k in ("t", "seq"):
            continue
        if isinstance(v, dict) and k == "internals":
            out.update({f"internal.{n}": x for n, x in v.items()})
        elif isinstance(v, (dict, list, tuple)):
            out[k] = json.dumps(msgspec.to_builtins(v), sort_keys=True)
        else:
            out[_header(k, stream)] = v
    return out


def _records(mcap_path: str | Path, status: dict, bad: list[int]):
    """The archive's records as (record, rig, stream, agent, message): a liveliness record with
    stream and message None, a message record decoded. An undecodable message is left out and
    counted in ``bad[0]``; ``status`` gets the archive's ``complete``."""
    dec = Decoder(None)
    for rec in archive.iter_records(mcap_path, status):
        if rec.is_liveliness:
            rig, _, agent = keys.parse(rec.key)
            yield rec, rig, None, agent, None
            continue
        try:
            msg = dec.decode(rec.data)
        except BadMessage:
            bad[0] += 1
            continue
        rig, stream, agent = keys.parse(rec.key)
        yield rec, rig, stream, agent, msg


def to_csv(mcap_path: str | Path, out_dir: str | Path) -> dict:
    """Write ``out_dir/<rig>.<stream>.csv`` from the archive; returns {files, rows, bad, complete}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tables: dict[tuple[str, str], tuple[list[str], list[dict]]] = {}
    status: dict = {}
    bad = [0]
    for rec, rig, stream, agent, msg in _records(mcap_path, status, bad):
        if stream is None:
            cols, rows = tables.setdefault((rig, "alive"), (["agent", "alive"], []))
            rows.append({"t_s": rec.sample_ns / 1e9, "seq": rec.seq, "receive_ns": rec.receive_ns,
                         "agent": agent, "alive": rec.alive})
            continue
        cells = _row(msg, stream)
        cols, rows = tables.setdefault((rig, stream), ([], []))
        cols += [c for c in cells if c not in cols]
        cells.update(t_s=msg.t, seq=msg.seq, receive_ns=rec.receive_ns)
        rows.append(cells)
    files = []
    for (rig, stream), (cols, rows) in sorted(tables.items()):
        p = out / f"{rig}.{stream}.csv"
        with open(p, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["t_s", "seq", "receive_ns", *cols], restval="")
            w.writeheader()
            w.writerows(rows)
        files.append(p)
    if any(stream == "levels" for _, stream in tables):
        files += [_trace_csv(res, out / f"{res.rig}.trace.csv") for res in read_results(mcap_path)]
    return {"files": files, "rows": sum(len(r) for _, r in tables.values()), "bad": bad[0],
            "complete": status.get("complete", False)}


def _trace_csv(res: Result, path: Path) -> Path:
    """``path``: the result's table (:meth:`agents.core.result.Result.table`), floats as repr,
    NaN (a sample the archive lacks, an input at sample N) empty."""
    table = res.table()
    names = list(table)
    cols = [table[c].tolist() for c in names]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for row in zip(*cols):
            w.writerow(["" if isinstance(v, float) and v != v else repr(v) if isinstance(v, float) else v
                        for v in row])
    return path
#: The field each Foxglove message gets beside the message's own: when the recorder received it,
#: as Foxglove's time type (sec, nsec since the Unix epoch: ns since the epoch exceed the 2^53 a
#: JavaScript number holds exactly), the MCAP publish_time.
RECEIVE_FIELD = "receive_time"
RECEIVE_SCHEMA = {"type": "object", "description": "receive time: the recorder's clock since the Unix epoch "
                                                   "(the MCAP publish_time)",
                  "properties": {"sec": {"type": "integer", "minimum": 0},
                                 "nsec": {"type": "integer", "minimum": 0}}}


def with_receive_time(schema: dict) -> dict:
    """An object's JSON schema with the :data:`RECEIVE_FIELD` property added."""
    return {**schema, "properties": {**schema.get("properties", {}), RECEIVE_FIELD: RECEIVE_SCHEMA}}


def inline_schema(typ) -> dict:
    """The JSON schema of a twotank_msgs type with every ``$ref`` resolved in place (Foxglove's
    schema reader wants one self-contained object)."""
    doc = msgspec.json.schema(typ)
    defs = doc.get("$defs", {})

    def resolve(node):
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                return resolve(defs[ref.rsplit("/", 1)[-1]])
            return {k: resolve(v) for k, v in node.items() if k != "$defs"}
        if isinstance(node, list):
            return [resolve(x) for x in node]
        return node

    return resolve(doc)


def to_foxglove(mcap_path: str | Path, out_path: str | Path, *, compression: str = "zstd") -> dict:
    """Write the Foxglove MCAP ``out_path`` from the archive; returns {messages, bad, complete}."""
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    status: dict = {}
    n, bad = 0, [0]
    with open(out_path, "wb") as f:
        w = Writer(f, compression=comp)
        w.start(profile="", library="twotank-lab export --foxglove")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}

        def channel(topic: str, schema_name: str, schema: dict, md: dict) -> int:
            cid = channels.get(topic)
            if cid is None:
                sid = schemas.get(schema_name)
                if sid is None:
                    sid = schemas[schema_name] = w.register_schema(schema_name, "jsonschema",
                                                                   json.dumps(schema, sort_keys=True).encode())
                cid = channels[topic] = w.register_channel(topic, "json", sid, md)
            return cid

        def put(cid: int, rec: archive.Record, value: dict) -> None:
            # log time = experiment time (Foxglove's timeline), publish time = the recorder's clock
            sec, nsec = divmod(rec.receive_ns, 1_000_000_000)
            w.add_message(cid, rec.sample_ns, json.dumps({**value, RECEIVE_FIELD: {"sec": sec, "nsec": nsec}}).encode(),
                          rec.receive_ns, rec.seq & 0xFFFFFFFF)

        for rec, rig, stream, agent, msg in _records(mcap_path, status, bad):
            if stream is None:
                cid = channel(f"/{rec.key}", "twotank.Liveliness", with_receive_time(archive.LIVELINESS_SCHEMA),
                              {"rig": rig, "agent": agent or ""})
                put(cid, rec, {"alive": rec.alive})
                n += 1
                continue
            typ = STREAM_TYPES[Stream(stream)]
            cid = channel(f"/{rec.key}", f"twotank_msgs.{typ.__name__}", with_receive_time(inline_schema(typ)),
                          {"rig": rig, "stream": stream})
            put(cid, rec, msgspec.to_builtins(msg))
            n += 1
            if stream == "events":
                lid = channel(f"/twotank/{rig}/log", "foxglove.Log", with_receive_time(FOXGLOVE_LOG_SCHEMA), {"rig": rig})
                sec, nsec = divmod(rec.sample_ns, 1_000_000_000)  # experiment time, as the log time
                text = f"{msg.kind}: {msg.message}" + (f" {json.dumps(msg.data, sort_keys=True)}" if msg.data else "")
                put(lid, rec, {"timestamp": {"sec": sec, "nsec": nsec}, "level": LOG_LEVEL.get(msg.severity, 2),
                               "message": text, "name": msg.source, "file": "", "line": 0})
                n += 1
        w.finish()
    return {"messages": n, "bad": bad[0], "complete": status.get("complete", False)}
