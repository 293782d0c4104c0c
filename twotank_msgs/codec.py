"""Encoding and decoding of bus messages (msgpack), with errors that say what was wrong."""

from __future__ import annotations

import msgspec

from .keys import Stream
from .messages import (
    AnyMessage,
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
    (malformed msgpack, wrong type, missing field, NaN or out-of-bounds value, wrong message type).
    """

    def __init__(self, stream: Stream | str | None = None):
        self.stream = Stream(stream) if stream is not None else None
        typ = STREAM_TYPES[self.stream] if self.stream is not None else AnyMessage
        self._dec = msgspec.msgpack.Decoder(typ)
        self._name = self.stream.value if self.stream is not None else "any"

    def decode(self, data: bytes | bytearray | memoryview):
        try:
            return self._dec.decode(data)
        except (msgspec.DecodeError, msgspec.ValidationError) as e:
            raise BadMessage(self._name, str(e), len(data)) from None


def decoder(stream: Stream | str | None = None) -> Decoder:
    """A new decoder for ``stream`` (None: any message type, for the recorder and replay)."""
    return Decoder(stream)
