"""The lossless archive of the bus: an MCAP file (https://mcap.dev) with the message schemas embedded.

Rerun's file format is not promised stable across releases; this file is. One MCAP channel per Zenoh
key (topic = the key), holding the raw bytes as they came off the bus — decodable or not:

- data streams ``twotank/<rig>/<stream>``: message encoding ``msgpack``, schema = the JSON schema of
  the stream's twotank_msgs type (schema encoding ``jsonschema``, name ``twotank_msgs.<Type>``, from
  ``msgspec.json.schema``); channel metadata: ``rig``, ``stream``, ``schema_version``.
- liveliness ``twotank/<rig>/alive/<agent>``: message encoding ``json``, data ``{"alive": true|false}``.

Per message: ``log_time`` = receive time (ns since the Unix epoch, the recorder's clock),
``publish_time`` = sample time (the message's experiment time ``t`` in ns; for liveliness, the rig's
latest), ``sequence`` = the message's ``seq`` (MCAP's 32-bit field: runs of < 2³² samples).

The writer is chunked (zstd) and :meth:`ArchiveWriter.flush` closes the chunk in progress, so a
writer killed with SIGKILL leaves a file readable up to its last flush: :func:`read` walks the file
in order and stops cleanly at a truncated tail (``Archive.complete`` tells whether the footer was
there). Pure I/O module: no Zenoh, no Rerun.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Iterator, NamedTuple

import msgspec
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from twotank_msgs import SCHEMA_VERSION, STREAM_TYPES, Stream, keys

PROFILE = "twotank"
MESSAGE_ENCODING = "msgpack"
LIVELINESS_ENCODING = "json"
LIVELINESS_SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "Liveliness",
                     "type": "object", "properties": {"alive": {"type": "boolean"}}, "required": ["alive"]}
_ALIVE = {True: b'{"alive":true}', False: b'{"alive":false}'}


class Record(NamedTuple):
    """One archived bus sample: key, raw bytes, sample time and receive time (ns), sample index."""

    key: str
    data: bytes
    sample_ns: int
    receive_ns: int
    seq: int

    @property
    def is_liveliness(self) -> bool:
        return "/alive/" in self.key

    @property
    def alive(self) -> bool:
        """For a liveliness record: whether the token appeared (True) or went away (False)."""
        return bool(json.loads(self.data)["alive"])


def seconds_to_ns(t_s: float) -> int:
    """Experiment time (s) → integer ns (rounded, so k·Ts lands on the nearest ns)."""
    return int(round(t_s * 1e9))


class ArchiveWriter:
    """Writes the MCAP archive. Not thread-safe: one writer thread.

    ``metadata`` (str → str) is written as the file's ``twotank.run`` metadata record (run name,
    scenario, rigs, ...). ``chunk_size`` (bytes): a chunk is closed when it grows past it, or on flush.
    """

    def __init__(self, path: str | Path, *, metadata: dict[str, str] | None = None,
                 chunk_size: int = 512 * 1024):
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0 bytes, got {chunk_size!r}")
        self.path = Path(path)
        self._file = open(self.path, "wb")
        self._w = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library=f"twotank-recorder schema v{SCHEMA_VERSION}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.n_messages = 0
        self._closed = False
        md = {"schema_version": str(SCHEMA_VERSION)}
        md.update(metadata or {})
        self._w.add_metadata("twotank.run", {k: str(v) for k, v in md.items()})

    def _schema(self, name: str, doc: dict) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._w.register_schema(name, "jsonschema", json.dumps(doc, sort_keys=True).encode())
            self._schemas[name] = sid
        return sid

    def _channel(self, key: str) -> int:
        rig, kind, agent = keys.parse(key)  # raises on a key outside the lab's layout
        if kind == "alive":
            sid = self._schema("twotank.Liveliness", LIVELINESS_SCHEMA)
            md = {"rig": rig, "agent": agent or "", "schema_version": str(SCHEMA_VERSION)}
            enc = LIVELINESS_ENCODING
        elif kind == "params":
            raise ValueError(f"key {key!r}: parameter queries are not archived")
        else:
            typ = STREAM_TYPES[Stream(kind)]
            sid = self._schema(f"twotank_msgs.{typ.__name__}", msgspec.json.schema(typ))
            md = {"rig": rig, "stream": kind, "schema_version": str(SCHEMA_VERSION)}
            enc = MESSAGE_ENCODING
        cid = self._w.register_channel(key, enc, sid, md)
        self._channels[key] = cid
        return cid

    def write(self, key: str, data: bytes, sample_ns: int, receive_ns: int, seq: int = 0) -> None:
        """Archive one bus sample: ``key``, its raw ``data``, sample and receive times (ns), ``seq``."""
        cid = self._channels.get(key)
        if cid is None:
            cid = self._channel(key)
        self._w.add_message(cid, receive_ns, bytes(data), sample_ns, seq & 0xFFFFFFFF)
        self.n_messages += 1

    def write_liveliness(self, key: str, alive: bool, sample_ns: int, receive_ns: int, seq: int = 0) -> None:
        """Archive a liveliness change of ``twotank/<rig>/alive/<agent>``."""
        self.write(key, _ALIVE[bool(alive)], sample_ns, receive_ns, seq)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record ``name`` (str → str), e.g. the recorder's counts at the end."""
        self._w.add_metadata(name, {k: str(v) for k, v in data.items()})

    def flush(self) -> None:
        """Close the chunk in progress and push it to the OS: a later SIGKILL keeps everything so far."""
        if not self._closed:
            self._w.flush()

    def close(self) -> None:
        """Write the summary and footer, close the file."""
        if not self._closed:
            self._closed = True
            self._w.finish()
            self._file.close()


class Archive(NamedTuple):
    """An archive read whole: its records in file (arrival) order, run metadata, schemas by name,
    and whether the file was complete (False: cut short, e.g. a killed recorder; read to the cut)."""

    records: list[Record]
    metadata: dict[str, str]
    schemas: dict[str, bytes]
    complete: bool


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _check_magic(f, path) -> None:
    """ValueError naming ``path`` unless the open file ``f`` starts with the MCAP magic (a file cut
    short inside the magic counts as an empty archive); leaves ``f`` at its start."""
    head = f.read(len(MCAP_MAGIC))
    f.seek(0)
    if head != MCAP_MAGIC and not (len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head)):
        raise ValueError(f"{path}: not an MCAP archive (starts with {head!r})")


def check(path: str | Path) -> None:
    """ValueError naming ``path`` if it is not an MCAP archive (checks its magic bytes only)."""
    with open(path, "rb") as f:
        _check_magic(f, path)


def iter_records(path: str | Path, status: dict | None = None) -> Iterator[Record]:
    """The records of an archive in file order (= arrival order). Stops cleanly at a truncated tail;
    ValueError naming the file if it is not an MCAP archive. If given, ``status`` gets ``complete``
    (bool), ``metadata`` and ``schemas``."""
    status = status if status is not None else {}
    status.update(complete=False, metadata={}, schemas={})
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        _check_magic(f, path)
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Message):
                    topic = channels.get(rec.channel_id)
                    if topic is None:
                        raise McapError(f"{path}: message on unknown channel {rec.channel_id}")
                    yield Record(topic, rec.data, rec.publish_time, rec.log_time, rec.sequence)
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Schema):
                    status["schemas"][rec.name] = rec.data
                elif isinstance(rec, Metadata) and rec.name == "twotank.run":
                    status["metadata"].update(rec.metadata)
                elif isinstance(rec, Footer):
                    status["complete"] = True
        except (EndOfFile, struct.error, RecordLengthLimitExceeded):
            return  # a file cut short (writer killed): everything up to its last flush was yielded


def read(path: str | Path) -> Archive:
    """Read a whole archive (see :func:`iter_records`)."""
    status: dict = {}
    recs = list(iter_records(path, status))
    return Archive(recs, status["metadata"], status["schemas"], status["complete"])
