"""Encoding and decoding of bus messages (msgpack), with errors that say what was wrong."""

from __future__ import annotations

import msgspec

from .keys import SAMPLED, Stream
from .messages import (
    AnyMessage,
    Batch,
    Controller,
    Disturbance,
    Event,
    Levels,
    Message,
    Metrics,
    Pump,
    Reference,
)

#: Version of the wire contract. Bumped on any change a receiver must know of; new optional
#: fields do not bump it (old receivers ignore them).
SCHEMA_VERSION = 1

STREAM_TYPES: dict[Stream, type[Message]] = {
    Stream.LEVELS: Levels,
    Stream.PUMP: Pump,
    Stream.REFERENCE: Reference,
    Stream.DISTURBANCE: Disturbance,
    Stream.CONTROLLER: Controller,
    Stream.METRICS: Metrics,
    Stream.EVENTS: Event,
    Stream.OPERATOR: Event,
}

#: Largest payload a decoder accepts on each stream, bytes, checked before any decoding. The
#: messages are far smaller (Levels ~80 B, a final Metrics with ten plateaus ~2 KB); the bound leaves
#: room for fields a newer sender adds, and keeps a flood of large payloads cheap to reject. The lab
#: routers (deploy/zenoh/*.json5) drop anything above MAX_BYTES on twotank/** before it reaches an agent.
MAX_BYTES_OF: dict[Stream, int] = {
    Stream.LEVELS: 4096,
    Stream.PUMP: 4096,
    Stream.REFERENCE: 4096,
    Stream.DISTURBANCE: 4096,
    Stream.CONTROLLER: 16384,
    Stream.METRICS: 65536,
    Stream.EVENTS: 16384,
    Stream.OPERATOR: 16384,  # Event messages, as on events
}
#: The largest of them: the any-message decoder's bound (recorder, replay) and the routers' limit.
MAX_BYTES = max(MAX_BYTES_OF.values())

#: A Batch (``twotank/<rig>/batch/<stream>``) is at most MAX_BYTES, as any message (the routers'
#: size filter applies to it too), and holds at most MAX_BATCH_ITEMS messages. A sender starts a new
#: one before either bound (agents.bus.feed).
MAX_BATCH_ITEMS = 4096

_encoder = msgspec.msgpack.Encoder()


class BadMessage(ValueError):
    """Bytes on a stream that are not a valid message of that stream."""

    def __init__(self, stream: str, reason: str, size: int):
        self.stream, self.reason, self.size = stream, reason, size
        super().__init__(f"bad message on '{stream}' ({size} bytes): {reason}")


def encode(msg: Message) -> bytes:
    """msgpack bytes of a message."""
    return _encoder.encode(msg)


class Decoder:
    """Decoder of one stream (one per subscriber: decoders are not shared across threads).

    ``decode`` returns the message or raises :class:`BadMessage` naming the stream and the reason
    (larger than ``max_bytes``, malformed msgpack, nested too deep, wrong type, missing field, NaN or
    out-of-bounds value, wrong message type). Whatever the bytes, BadMessage is the only exception it
    raises, so one ``except BadMessage`` in a receiver covers every way a payload can be bad.
    ``max_bytes``: the size bound, bytes (default: :data:`MAX_BYTES_OF` the stream, :data:`MAX_BYTES`
    for the any-message decoder).
    """

    def __init__(self, stream: Stream | str | None = None, max_bytes: int | None = None):
        self.stream = Stream(stream) if stream is not None else None
        typ = STREAM_TYPES[self.stream] if self.stream is not None else AnyMessage
        self._dec = msgspec.msgpack.Decoder(typ)
        self._name = self.stream.value if self.stream is not None else "any"
        if max_bytes is None:
            max_bytes = MAX_BYTES_OF[self.stream] if self.stream is not None else MAX_BYTES
        if not isinstance(max_bytes, int) or max_bytes < 1:
            raise ValueError(f"max_bytes must be a positive number of bytes, got {max_bytes!r}")
        self.max_bytes = max_bytes

    def decode(self, data: bytes | bytearray | memoryview):
        try:
            size = len(data)
        except TypeError:
            raise BadMessage(self._name, f"payload is a {type(data).__name__}, not bytes", 0) from None
        if size > self.max_bytes:
            raise BadMessage(self._name, f"larger than the stream's bound of {self.max_bytes} bytes", size)
        try:
            return self._dec.decode(data)
        except (msgspec.DecodeError, msgspec.ValidationError) as e:
            raise BadMessage(self._name, str(e), size) from None
        except RecursionError:  # msgspec recurses per nesting level: ~1000 nested arrays exhaust the stack
            raise BadMessage(self._name, "nested too deep to be a message", size) from None
        except Exception as e:  # anything else the bytes can provoke (MemoryError, TypeError, ...)
            raise BadMessage(self._name, f"{type(e).__name__}: {e}", size) from None


def encode_batch(stream: Stream | str, items: list[bytes]) -> bytes:
    """msgpack bytes of a :class:`~twotank_msgs.messages.Batch` of ``stream`` holding ``items``
    (each the bytes of one message of that stream, as :func:`encode` gave them)."""
    return _encoder.encode(Batch(stream=Stream(stream).value, items=[msgspec.Raw(b) for b in items]))


class BatchDecoder:
    """Decoder of a per-sample stream's batch key: ``decode(data)`` gives the items' bytes (each one
    a message for that stream's :class:`Decoder`), or raises :class:`BadMessage` naming
    ``batch/<stream>`` and the reason (too large, not a Batch, a Batch of another stream, too many
    items)."""

    def __init__(self, stream: Stream | str):
        self.stream = Stream(stream)
        if self.stream not in SAMPLED:
            raise ValueError(f"stream {self.stream.value!r} has no batches")
        self._dec = msgspec.msgpack.Decoder(Batch)
        self._name = f"batch/{self.stream.value}"

    def decode(self, data: bytes | bytearray | memoryview) -> list[msgspec.Raw]:
        size = len(data)
        if size > MAX_BYTES:
            raise BadMessage(self._name, f"larger than a batch's bound of {MAX_BYTES} bytes", size)
        try:
            b = self._dec.decode(data)
        except (msgspec.DecodeError, msgspec.ValidationError) as e:
            raise BadMessage(self._name, str(e), size) from None
        except RecursionError:
            raise BadMessage(self._name, "nested too deep to be a batch", size) from None
        except Exception as e:
            raise BadMessage(self._name, f"{type(e).__name__}: {e}", size) from None
        if b.stream != self.stream.value:
            raise BadMessage(self._name, f"a batch of {b.stream!r}, not of {self.stream.value!r}", size)
        if len(b.items) > MAX_BATCH_ITEMS:
            raise BadMessage(self._name, f"{len(b.items)} items, more than {MAX_BATCH_ITEMS}", size)
        return b.items


def decoder(stream: Stream | str | None = None) -> Decoder:
    """A new decoder for ``stream`` (None: any message type, for the recorder and replay)."""
    return Decoder(stream)
