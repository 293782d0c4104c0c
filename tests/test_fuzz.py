"""Fuzzing the wire contract's decoders: whatever the bytes (nesting depth, size, type, NaN), decoding
fails only as BadMessage, and no pump value that decodes can make the plant side apply anything
outside 0..12 V. Seeded (tests/fuzz.py): the same payloads every run. The same generator is thrown
at a running plant and controller in tests/test_faults.py."""

from __future__ import annotations

import math

import pytest

from agents.kernels.plant.safety import Safety, SafetyRules
from fuzz import nested_arrays, payloads, report_cases, with_extra, good
from twotank_msgs import MAX_BYTES_OF, STREAM_TYPES, BadMessage, Decoder, Stream

N_PER_STREAM = 10_000


def test_the_field_report_payload_is_about_1kb_and_fails_as_badmessage():
    p = with_extra(good(Stream.PUMP), "extra", nested_arrays(1000))
    assert 1000 < len(p) < 1100
    for dec in (Decoder(Stream.PUMP), Decoder(Stream.LEVELS), Decoder()):
        with pytest.raises(BadMessage, match="nested too deep|Invalid value"):
            dec.decode(p)
    with pytest.raises(BadMessage, match="nested too deep"):
        Decoder(Stream.LEVELS).decode(with_extra(good(Stream.LEVELS), "extra", nested_arrays(1000)))


@pytest.mark.parametrize("stream", list(Stream), ids=lambda s: s.value)
def test_size_bound_is_checked_before_decoding(stream):
    bound = MAX_BYTES_OF[stream]
    dec = Decoder(stream)
    with pytest.raises(BadMessage, match=f"bound of {bound} bytes") as ei:
        dec.decode(b"\x00" * (bound + 1))  # not even msgpack: the size says no first
    assert ei.value.size == bound + 1 and ei.value.stream == stream.value
    assert Decoder(stream, max_bytes=10).max_bytes == 10
    with pytest.raises(ValueError, match="max_bytes"):
        Decoder(stream, max_bytes=0)
    with pytest.raises(BadMessage, match="not bytes"):
        dec.decode(12345)


@pytest.mark.parametrize("stream", list(Stream), ids=lambda s: s.value)
def test_fuzz_10000_payloads_per_stream_only_badmessage_and_no_unsafe_pump(stream):
    """10,000 seeded payloads at the stream's decoder and at the any-message decoder (recorder):
    0 crashes; every decoded message is of the stream's type; every decoded pump command goes
    through the safety kernel to a voltage in 0..12 V."""
    dec, anydec = Decoder(stream), Decoder()
    typ = STREAM_TYPES[stream]
    crashes: list[tuple[bytes, BaseException]] = []
    tried = decoded = rejected = unsafe = 0
    safety = Safety(SafetyRules(watchdog_s=1e9))
    for i, p in enumerate(payloads(stream, N_PER_STREAM, seed=10)):
        tried += 1
        for d in (dec, anydec):
            try:
                msg = d.decode(p)
            except BadMessage as e:
                assert e.reason and e.size == len(p)
                rejected += d is dec
                continue
            except BaseException as e:  # noqa: BLE001 - a crash is what is counted here
                crashes.append((p[:40], e))
                continue
            if d is dec:
                decoded += 1
                assert type(msg) is typ
                if stream is Stream.PUMP:
                    assert math.isfinite(msg.u) and -100.0 <= msg.u <= 100.0
                    safety.command(msg.u, float(i))
                    u, _ = safety.output(float(i), 10.0, 10.0)
                    unsafe += not (math.isfinite(u) and 0.0 <= u <= 12.0)
    print(f"{stream.value}: {tried} payloads tried, {rejected} BadMessage, {decoded} decoded, "
          f"{len(crashes)} crashes, {unsafe} unsafe pump values")
    assert tried == N_PER_STREAM
    assert crashes == [], crashes[:3]
    assert unsafe == 0
    assert rejected > 0.8 * tried and decoded > 0  # the generator reaches both outcomes


def test_report_cases_are_in_every_stream_run():
    for stream in Stream:
        first = list(payloads(stream, 3, seed=1))
        assert first == report_cases(stream)[:3]
