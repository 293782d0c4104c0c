"""The serial protocol and calibration kernels: round trips, the parser's drops and counters, the fit."""

import math
import random
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

from agents.hardware import calibration as cal
from agents.hardware import protocol as p

FRAMES = [
    p.Hello(0, 1, 10000, 100, 500, 1023, 5000, 12000),
    p.Sample(7, 1023, 0, 12000, 41, 3, p.WATCHDOG | p.ADC1_RAIL),
    p.PumpCmd(2**32 - 1, 7100),
    p.SetWatchdog(3, 500),
    p.SetPeriod(4, 10),
    p.VersionReq(5),
]


def test_crc_check_value():
    assert p.crc16(b"123456789") == 0x29B1


@pytest.mark.parametrize("frame", FRAMES, ids=lambda f: type(f).__name__)
def test_encode_decode_round_trip(frame):
    line = p.encode(frame)
    assert line.startswith(b"$") and line.endswith(b"\n") and len(line) <= p.MAX_FRAME
    assert p.decode(line[:-1]) == frame
    assert p.decode(line[:-1] + b"\r") == frame  # CRLF tolerated


def test_encode_rejects_bad_fields():
    with pytest.raises(ValueError, match="PumpCmd.mv"):
        p.encode(p.PumpCmd(1, -5))
    with pytest.raises(ValueError, match="Sample.seq"):
        p.encode(p.Sample(2**32, 0, 0, 0, 0, 0, 0))


@pytest.mark.parametrize("line,why", [
    (b"S,1,2*0000", "start with"),
    (b"$S,1,2", "CRC"),
    (b"$P,1,7100*93E4", "CRC mismatch"),
    (b"$P,1,7100*ZZZZ", "not 4 upper-case hex"),
])
def test_decode_errors_say_why(line, why):
    with pytest.raises(p.ProtocolError, match=why):
        p.decode(line)


def test_crc_must_be_exactly_4_upper_case_hex_digits():
    """PROTOCOL.md: the CRC is 4 upper-case hex digits. The right value spelt otherwise (lower case;
    for a CRC < 0x100, "0x..", "+0..", " 0.." that int(x, 16) takes) is refused, and the parser
    counts such a line as corrupted."""
    line = p.encode(FRAMES[1])  # b"$...*XXXX\n"
    assert any(c in b"ABCDEF" for c in line[-5:-1])
    lower = line[:-5] + line[-5:-1].lower() + b"\n"
    with pytest.raises(p.ProtocolError, match="upper-case"):
        p.decode(lower[:-1])
    seq = next(i for i in range(1 << 16) if p.crc16(b"V,%d" % i) < 0x100)  # a CRC 00XX
    body = b"V,%d" % seq
    crc = p.crc16(body)
    assert p.decode(b"$%s*%04X" % (body, crc)) == p.VersionReq(seq)
    for spelt in (b"0x%02X" % crc, b"+0%02X" % crc, b" 0%02X" % crc):
        assert int(spelt, 16) == crc and len(spelt) == 4
        with pytest.raises(p.ProtocolError, match="upper-case"):
            p.decode(b"$%s*%s" % (body, spelt))
    par = p.Parser()
    assert par.feed(lower + line) == [FRAMES[1]]
    assert par.counters().corrupted == 1 and par.counters().frames == 1


def _line(body: bytes) -> bytes:
    return b"$%s*%04X" % (body, p.crc16(body))


@pytest.mark.parametrize("body,why", [
    (b"X,1,2", "unknown frame type"),
    (b"P,1", "needs 2 fields"),
    (b"P,1,-3", "not an unsigned"),
    (b"P,1,99999999999", "not an unsigned"),
    (b"W,1,5", "watchdog"),
    (b"T,1,5000", "period"),
    (b"O,1,4", "bits outside 3"),                                        # v2: outputs
    (b"O,1", "OutputsCmd needs 2 fields"),
    (b"H,0,2,10100,100,500,1023,5000", r"Hello needs 8 \(v1\) or 9 fields, got 7"),
    (b"S,0,1,2,3,4,5,6,7,8", r"Sample needs 7 \(v1\) or 8 fields, got 9"),
])
def test_decode_rejects_valid_crc_bad_content(body, why):
    with pytest.raises(p.ProtocolError, match=why):
        p.decode(_line(body))


def test_parser_byte_by_byte_and_in_chunks():
    frames = [p.Sample(i, i, 2 * i, 0, 0, 0, 0) for i in range(50)]
    data = b"".join(p.encode(f) for f in frames)
    par = p.Parser()
    got = [f for b in data for f in par.feed(bytes([b]))]
    assert got == frames
    rnd = random.Random(1)
    par2, got2, i = p.Parser(), [], 0
    while i < len(data):
        n = rnd.randint(1, 40)
        got2 += par2.feed(data[i:i + n])
        i += n
    assert got2 == frames and par2.counters().frames == 50


def test_parser_drops_and_counts_garbage_corruption_truncation_order():
    s = [p.encode(p.Sample(i, 100, 200, 0, 0, 0, 0)) for i in range(10)]
    corrupt = s[3].replace(b",100,", b",101,")          # payload changed, CRC left
    data = (b"\x00\xffnoise" + s[0] + s[1][:12] + s[2] + corrupt + s[4] + s[4] + s[2] + s[6]
            + b"$" + b"9" * 100 + b"\n" + s[7])
    par = p.Parser()
    got = par.feed(data)
    assert [f.seq for f in got] == [0, 2, 4, 6, 7]
    c = par.counters()
    assert c.corrupted == 1
    assert c.truncated == 2            # s[1] cut by s[2]'s '$', and the over-long line
    assert c.out_of_order == 2         # the duplicate s[4] and the late s[2]
    assert c.lost == 1 + 1 + 1         # seq 1, 3, 5 never accepted
    assert c.garbage_bytes >= 7


def test_parser_never_raises_on_random_bytes():
    rnd = random.Random(7)
    par = p.Parser(p.HOST_FRAMES)
    for _ in range(200):
        par.feed(bytes(rnd.getrandbits(8) for _ in range(rnd.randint(0, 64))))
    good = p.encode(p.PumpCmd(10, 5000))
    assert par.feed(b"\n" + good) == [p.PumpCmd(10, 5000)]


def test_parser_direction_and_reset_frames():
    host = p.Parser(p.BOARD_FRAMES)
    assert host.feed(p.encode(p.PumpCmd(1, 2))) == []
    assert host.counters().corrupted == 1
    # a hello re-anchors the sequence (board rebooted: samples start again at 0)
    data = p.encode(p.Sample(500, 0, 0, 0, 0, 0, 0)) + p.encode(p.Hello(0, 1, 1, 100, 500, 1023, 5000, 12000)) \
        + p.encode(p.Sample(0, 0, 0, 0, 0, 0, 0))
    assert [type(f).__name__ for f in host.feed(data)] == ["Sample", "Hello", "Sample"]
    assert host.counters().out_of_order == 0
    board = p.Parser(p.HOST_FRAMES)
    got = board.feed(p.encode(p.PumpCmd(9, 1)) + p.encode(p.VersionReq(3)) + p.encode(p.PumpCmd(3, 1))
                     + p.encode(p.PumpCmd(4, 1)))
    assert got == [p.PumpCmd(9, 1), p.VersionReq(3), p.PumpCmd(4, 1)]  # V consumes its number
    assert board.counters().out_of_order == 1


def test_sequence_wraps_modulo_2_32():
    par = p.Parser()
    got = par.feed(p.encode(p.Sample(2**32 - 1, 0, 0, 0, 0, 0, 0)) + p.encode(p.Sample(0, 0, 0, 0, 0, 0, 0)))
    assert len(got) == 2 and par.counters().out_of_order == 0 and par.counters().lost == 0


def test_volts_to_mv_clamps():
    assert p.volts_to_mv(7.1, 12000) == 7100
    assert p.volts_to_mv(-1.0, 12000) == 0
    assert p.volts_to_mv(13.0, 12000) == 12000


def test_calibration_defaults_and_inverse():
    c = cal.Calibration()
    assert c.h1.gain_cm_per_v == 9.3458 and c.h2.gain_cm_per_v == 8.5106
    assert cal.level_cm(1023, c.h1) == pytest.approx(5 * 9.3458)
    for h in (4.0, 10.0, 29.5):
        assert cal.level_cm(cal.adc_of_level(h, c.h2), c.h2) == pytest.approx(h)


def test_calibration_fit_recovers_line():
    true = cal.SensorCal(gain_cm_per_v=9.0, offset_cm=-0.8)
    pts = [(cal.adc_of_level(h, true), h) for h in (4.0, 10.0, 16.0, 25.0)]
    f = cal.fit(pts)
    assert f.cal.gain_cm_per_v == pytest.approx(9.0) and f.cal.offset_cm == pytest.approx(-0.8)
    assert f.rms_cm < 1e-9 and f.n == 4
    one = cal.fit([(cal.adc_of_level(10.0, cal.SensorCal(9.3458)), 10.0)])
    assert one.cal.gain_cm_per_v == pytest.approx(9.3458) and one.cal.offset_cm == 0.0


@pytest.mark.parametrize("pts,why", [
    ([], "at least one"),
    ([(100, math.nan)], "not finite"),
    ([(100, 20.0), (200, 10.0)], "not > 0"),
])
def test_calibration_fit_errors(pts, why):
    with pytest.raises(ValueError, match=why):
        cal.fit(pts)



@pytest.mark.parametrize("gain,offset,why", [
    (9.0, 150.0, r"h2: fitted offset \+150 cm is beyond ±100 cm"),
    (9.0, -120.0, r"h2: fitted offset -120 cm is beyond ±100 cm"),
    (5000.0, 0.0, r"h2: fitted gain 5000 cm/V is above 1000 cm/V"),
])
def test_calibration_fit_outside_the_sensorcal_bounds_names_sensor_and_value(gain, offset, why):
    """A line SensorCal's Meta bounds would refuse is refused by fit() itself, naming the sensor."""
    pts = [(v * cal.ADC_MAX / cal.VREF_V, gain * v + offset) for v in (0.5, 1.0, 2.0)]
    with pytest.raises(ValueError, match=why):
        cal.fit(pts, sensor="h2")
    ok = cal.fit([(v * cal.ADC_MAX / cal.VREF_V, 9.0 * v + 99.0) for v in (0.5, 1.0, 2.0)], sensor="h2")
    assert msgspec.convert(msgspec.to_builtins(ok.cal), cal.SensorCal) == ok.cal  # within the bounds

def test_frame_length_limit_is_80_bytes_from_dollar_to_newline():
    """PROTOCOL.md: a frame is at most 80 bytes from '$' to '\\n' (the firmware's limit too)."""
    from agents.hardware import protocol as P

    def line(total: int) -> bytes:  # a CRC-valid line of exactly `total` bytes
        body = "S,1," + "0" * (total - 7 - 4)
        return f"${body}*{P.crc16(body.encode()):04X}\n".encode()

    for total, truncated in ((80, 0), (81, 1)):
        p = P.Parser()
        p.feed(line(total))
        assert len(line(total)) == total and p.counters().truncated == truncated, total


# --- protocol v2: digital outputs, and v1 boards ---------------------------------------------------

def test_v2_frames_round_trip_and_v1_frames_still_decode():
    h2 = p.Hello(3, 2, 10100, 100, 500, 1023, 5000, 12000, p.OUTPUTS_ALL)
    s2 = p.Sample(9, 87, 95, 7100, 4, 0, 0, p.OUTLET1_VALVE)
    o = p.OutputsCmd(5, p.OUTLET1_VALVE | p.INFLOW2)
    for fr in (h2, s2, o):
        assert p.decode(p.encode(fr)[:-1]) == fr
    # a v1 board's hello and sample: one field fewer, read with outputs = 0
    h1 = p.encode(p.Hello(0, 1, 10000, 100, 500, 1023, 5000, 12000), version=1)
    assert h1 == b"$H,0,1,10000,100,500,1023,5000,12000*ABCC\n"  # PROTOCOL.md's v1 example, unchanged
    assert p.decode(h1[:-1]) == p.Hello(0, 1, 10000, 100, 500, 1023, 5000, 12000, 0)
    s1 = p.encode(p.Sample(0, 87, 95, 0, 0, 0, p.WATCHDOG), version=1)
    assert s1.count(b",") == 7 and p.decode(s1[:-1]).outputs == 0
    par = p.Parser(p.BOARD_FRAMES)
    assert par.feed(h1 + s1 + p.encode(p.Sample(1, 87, 95, 0, 0, 0, 0, p.INFLOW2))) == [
        p.Hello(0, 1, 10000, 100, 500, 1023, 5000, 12000), p.Sample(0, 87, 95, 0, 0, 0, p.WATCHDOG),
        p.Sample(1, 87, 95, 0, 0, 0, 0, p.INFLOW2)]
    with pytest.raises(ValueError, match="protocol-2 frame"):
        p.encode(o, version=1)


def test_protocol_md_examples_are_the_encoder_s():
    """The examples of PROTOCOL.md are what `python -m agents.hardware.protocol` prints (real CRCs)."""
    doc = (Path(__file__).resolve().parent.parent / "deploy" / "arduino" / "PROTOCOL.md").read_text()
    out = subprocess.run([sys.executable, "-m", "agents.hardware.protocol"], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parent.parent, check=True).stdout.split()
    assert len(out) == 6 and all(f"    {line}\n" in doc for line in out), out
    assert "# twotank rig serial protocol, version 2" in doc


def test_outputs_kernel_says_which_disturbance_an_output_applies():
    from agents.hardware import outputs as o
    from agents.loop.scenario import Inflow, Outlet

    close = Outlet(t_start_s=1.0, t_end_s=2.0, scale=0.0)
    half = Outlet(t_start_s=1.0, t_end_s=2.0, scale=0.5)
    pour = Inflow(t_start_s=1.0, t_end_s=2.0, q_cm3_s=50.0)
    leak = Inflow(t_start_s=1.0, t_end_s=2.0, q_cm3_s=-5.0)
    both = ["outlet1_valve", "inflow2"]
    assert [o.output_for(ev, both) for ev in (close, half, pour, leak)] == ["outlet1_valve", None, "inflow2", None]
    assert o.output_for(close, ["inflow2"]) is None and o.output_for(pour, []) is None
    assert o.manual([close, half, pour, leak], ["inflow2"]) == [close, half, leak]
    assert o.wanted_bits(50.0, 0.0, both) == p.OUTLET1_VALVE | p.INFLOW2
    assert o.wanted_bits(50.0, 0.5, ["outlet1_valve"]) == 0 and o.wanted_bits(0.0, 0.0, ["inflow2"]) == 0
    assert o.pour_rate_cm3_s([half, leak, pour]) == 50.0 and o.pour_rate_cm3_s([close]) == 0.0
    assert o.names_of(3) == both and o.bits_of(["inflow2"]) == p.INFLOW2


def test_calibration_fit_says_when_the_readings_did_not_change():
    """The emulated rig's readings without a level change (issue 14: 87.5 / 87.7 / 87.5 at 6, 14 and
    24 cm): not "levels in the wrong order" but what it is."""
    with pytest.raises(ValueError, match=r"h1: readings did not change between points: is the sensor connected\?"):
        cal.fit([(87.5, 6.0), (87.7, 14.0), (87.5, 24.0)], sensor="h1")
    # readings that do change, backwards, are still the wrong order; one point is still a gain
    with pytest.raises(ValueError, match="wrong order"):
        cal.fit([(300.0, 6.0), (100.0, 24.0)])
    assert cal.fit([(87.5, 4.0)]).cal.gain_cm_per_v == pytest.approx(4.0 / (87.5 * 5 / 1023))
