"""A seeded generator of hostile payloads for the lab's streams (tests/test_fuzz.py, bench/soak.py).

``payloads(stream, n, seed, k)`` yields ``n`` byte strings for ``stream``, the same ones for the same
arguments. They start with the cases of the field report (a Pump / Levels map with one extra field
holding 1,000 nested one-element arrays, ~1 KB; the same as a whole payload; a payload past the
stream's size bound), then mix, at random:

- random bytes, and msgpack headers that announce far more than follows (array32 / map32 / str32 /
  bin32 / ext32 of 4 GiB), reserved bytes, every single byte value;
- a valid message of the stream (``seq`` near ``k``) mutated: bytes flipped, cut, inserted, repeated;
- the message's fields replaced by a value of another type, NaN, ±inf, huge or negative numbers,
  a long string, an absent field, an unknown tag, or an extra field holding arrays or maps nested
  10 … 100,000 deep;
- a valid message of another stream, and plain msgpack values that are no message at all;
- a valid message of the stream (the receiver must still only apply what is safe).

Pure Python (random, msgspec): no Zenoh.
"""

from __future__ import annotations

import math
import random
from typing import Iterator

import msgspec

from twotank_msgs import MAX_BYTES_OF, Stream, encode
from twotank_msgs.messages import Controller, Disturbance, Event, Levels, Metrics, Pump, Reference

pack = msgspec.msgpack.encode
Raw = msgspec.Raw


def nested_arrays(depth: int, leaf: bytes = b"\x00") -> bytes:
    """msgpack of ``depth`` nested one-element arrays around ``leaf`` ([[[...0...]]])."""
    return b"\x91" * depth + leaf


def nested_maps(depth: int) -> bytes:
    """msgpack of ``depth`` nested one-entry maps {"a": {"a": ... nil}}."""
    return b"\x81\xa1a" * depth + b"\xc0"


def good(stream: Stream, k: int = 10) -> msgspec.Struct:
    """A valid message of ``stream`` answering sample ``k``."""
    t = k * 0.1
    return {Stream.LEVELS: Levels(t=t, seq=k, h1=10.0, h2=12.0, u_applied=6.0),
            Stream.PUMP: Pump(t=t, seq=k, u=5.0, source="fuzz"),
            Stream.REFERENCE: Reference(t=t, seq=k, r=10.0),
            Stream.DISTURBANCE: Disturbance(t=t, seq=k),
            Stream.CONTROLLER: Controller(t=t, seq=k, law="bc", u=5.0, internals={"e1": 0.1}),
            Stream.METRICS: Metrics(t=t, seq=k),
            Stream.EVENTS: Event(t=t, seq=k, source="fuzz", kind="fuzz.test"),
            Stream.OPERATOR: Event(t=t, seq=k, source="fuzz", kind="operator.start", data={"index": 0})}[stream]


def with_extra(msg: msgspec.Struct, name: str, raw: bytes) -> bytes:
    """``msg`` as a msgpack map with one more field ``name`` whose value is the msgpack ``raw``."""
    return pack({**msgspec.to_builtins(msg), name: Raw(raw)})


def report_cases(stream: Stream, k: int = 10) -> list[bytes]:
    """The payloads of the field report, and the size bound's edge."""
    g = good(stream, k)
    bound = MAX_BYTES_OF[stream]
    big = with_extra(g, "pad", pack("x" * bound))
    return [with_extra(good(Stream.PUMP, k), "extra", nested_arrays(1000)),  # ~1 KB: killed the plant
            with_extra(good(Stream.LEVELS, k), "extra", nested_arrays(1000)),  # killed controller, metrics, scheduler
            with_extra(g, "extra", nested_arrays(1000)),
            with_extra(good(Stream.EVENTS, k), "data", nested_arrays(1000)),
            nested_arrays(1000), nested_arrays(100_000), nested_maps(5000),
            big, big[: bound + 1]]


_HUGE_HEADERS = [b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xdb\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
                 b"\xc9\xff\xff\xff\xff\x01", b"\xdc\xff\xff", b"\xde\xff\xff", b"\xc1", b"\xd4\x00\x00", b"\xc7\x05\x01"]


def _odd_value(rng: random.Random):
    """A value of some type or magnitude no field of a message has."""
    choice = rng.randrange(16)
    return [math.nan, math.inf, -math.inf, 1e300, -1e300, -1.0, 2**63, -(2**63), 2**64 - 1, "x" * rng.randint(0, 300),
            None, True, [1, 2, 3], {"a": 1}, b"\x00\x01", 0.0][choice]


def _structured(rng: random.Random, stream: Stream, k: int) -> bytes:
    doc = msgspec.to_builtins(good(stream, k))
    fields = [f for f in doc if f != "type"]
    op = rng.randrange(7)
    if op == 0:  # a field of the wrong type or magnitude
        doc[rng.choice(fields)] = _odd_value(rng)
    elif op == 1:  # a required field gone, or every field gone
        for f in rng.sample(fields, rng.randint(1, len(fields))):
            del doc[f]
    elif op == 2:  # another tag
        doc["type"] = rng.choice(["Nope", "", "Pump", "Levels", "Event", 3, None])
    elif op == 3:  # an extra field nested deep
        depth = rng.choice([10, 100, 500, 999, 1000, 1001, 2000, 10_000, 100_000])
        nest = nested_arrays(depth) if rng.random() < 0.7 else nested_maps(depth)
        doc[rng.choice(["extra", "x", fields[-1]])] = Raw(nest)
    elif op == 4:  # several odd values at once
        for f in rng.sample(fields, min(len(fields), rng.randint(2, 4))):
            doc[f] = _odd_value(rng)
    elif op == 5:  # a dict-valued field filled with garbage (internals, data) or a nested dict anywhere
        doc[rng.choice(fields + ["internals", "data"])] = {str(i): _odd_value(rng) for i in range(rng.randint(1, 20))}
    else:  # seq / t at their edges
        doc["seq"] = rng.choice([-1, 0, k + 1000, 2**53, 2**53 + 1, 2**64 - 1])
        doc["t"] = rng.choice([-0.0, -1e-9, 1e9, 1e9 + 1, math.nan])
    try:
        return pack(doc)
    except (OverflowError, TypeError, ValueError):
        return pack(repr(doc)[:200])


def _mutated(rng: random.Random, stream: Stream, k: int) -> bytes:
    b = bytearray(encode(good(stream, k)))
    for _ in range(rng.randint(1, 6)):
        op = rng.randrange(5)
        if not b:
            break
        i = rng.randrange(len(b))
        if op == 0:
            b[i] = rng.getrandbits(8)
        elif op == 1:
            del b[i:]
        elif op == 2:
            b[i:i] = rng.randbytes(rng.randint(1, 8))
        elif op == 3:
            b[i:i] = rng.choice(_HUGE_HEADERS)
        else:
            b[i:i] = b[i:i + rng.randint(1, 16)] * rng.randint(2, 50)
    return bytes(b)


def payloads(stream: Stream | str, n: int, seed: int = 0, k: int = 10) -> Iterator[bytes]:
    """``n`` hostile payloads for ``stream`` (the field report's cases first), seeded by ``seed``;
    valid-looking ones answer samples near ``k``."""
    stream = Stream(stream)
    rng = random.Random(f"{seed}/{stream.value}")
    first = report_cases(stream, k)
    for p in first[:n]:
        yield p
    others = [s for s in Stream if s is not stream]
    for _ in range(max(0, n - len(first))):
        c = rng.random()
        if c < 0.15:
            yield rng.randbytes(rng.randint(0, 100))
        elif c < 0.20:
            yield rng.choice(_HUGE_HEADERS) + rng.randbytes(rng.randint(0, 20))
        elif c < 0.45:
            yield _mutated(rng, stream, k)
        elif c < 0.85:
            yield _structured(rng, stream, k)
        elif c < 0.92:
            yield encode(good(rng.choice(others), k))
        elif c < 0.96:
            yield pack(rng.choice([[1, 2, 3], "pump", None, 1.5, {"u": 5.0}, [], {}, b"bytes"]))
        else:
            yield encode(good(stream, k))
