"""The compiled firmware (deploy/arduino/build.sh's .elf) in the AVR simulator, closed over the
plant model (`twotank emulate-rig --firmware`), through a real pty: hello, sample period, pump
command -> PWM duty -> plant, clamp, watchdog, every malformed frame, the 80-byte limit.

Times asserted are the board's simulated time (the trace), which the firmware's own clock makes
deterministic; the wall clock only bounds how long a test waits.
"""

import math

import pytest

from agents.kernels.plant.model import coefficients, step
from agents.hardware import protocol as p
from agents.hardware.calibration import A1_CM_PER_V, A2_CM_PER_V
from agents.loop.scenario import load_scenario
from firmware import Board, Host

H0 = 4.0  # paper-nominal's initial levels, cm
#: The board simulator's pace, board seconds per wall second (the rig file's boardsim.speed): what
#: these tests assert is in board time, so they wait half as long at 2 (a loaded host that cannot
#: keep it slips, and the board is slower, as at 1). The host (the test) answers within a few ms of
#: wall time, well inside the watchdogs' 200 ms of board time (100 ms of wall time here).
SPEED = 2.0


@pytest.fixture
def board(tmp_path, firmware_binaries):
    boards = []

    def start(*sets, **kw):
        b = Board(tmp_path, firmware_binaries, f"speed={SPEED:g}", *sets, name=f"board{len(boards)}", **kw)
        boards.append(b)
        return b

    yield start
    for b in boards:
        assert b.stop() == 0, b.log_path.read_text()[-2000:]


def adc_count(h_cm: float, gain: float) -> int:
    """What the firmware reads for a level: the sensor's mV on the pin (the board simulator rounds
    to 1 mV), simavr's 10-bit conversion on the 5 V AVCC (truncating, x1023/5000), averaged x4."""
    mv = round(h_cm / gain * 1000.0)
    return mv * 1023 // 5000


def frame(body: bytes) -> bytes:
    """A frame with the right CRC around any body (to build frames wrong in one way only)."""
    return b"$%s*%04X\n" % (body, p.crc16(body))


def test_hello_and_samples_at_the_configured_period(board):
    b = board()
    h = Host(b.link)
    try:
        hello = h.hello()
        assert (hello.proto, hello.fw, hello.period_ms, hello.watchdog_ms, hello.adc_max, hello.vref_mv,
                hello.pump_max_mv, hello.outputs) == (2, 10100, 100, 500, 1023, 5000, 12000, p.OUTPUTS_ALL)
        s = h.next_sample()
        # the ADC path: the initial levels through the calibration, the 10-bit ADC, the firmware's average
        assert (s.adc1, s.adc2) == (adc_count(H0, A1_CM_PER_V), adc_count(H0, A2_CM_PER_V))
        assert s.status & p.WATCHDOG and s.pump_mv == 0          # no P since V: pump held off
        h.samples_n(4)                                           # a few samples at the boot period
        h.send(lambda q: p.SetPeriod(q, 20))
        h.samples_n(30)
        hello2 = h.hello()
        assert hello2.period_ms == 20
        h.samples_n(5)
    finally:
        h.close()
    tr = b.trace()
    t_set = next(r["t"] for r in tr if r["ev"] == "SetPeriod")
    starts = [r["t_start"] for r in tr if r["ev"] == "Sample"]
    before = [y - x for x, y in zip(starts, starts[1:]) if y < t_set]
    # up to the second hello's request: its reply on the wire can hold the next sample frame back by
    # a few ms, when the host (late on a loaded machine) asks just before a sample is due
    t_req = [r["t"] for r in tr if r["ev"] == "VersionReq"][-1]
    after = [y - x for x, y in zip(starts, starts[1:]) if x > t_set + 0.1 and y < t_req]
    assert before and all(abs(d - 0.100) < 0.0025 for d in before), before   # millis() ticks 1.024 ms
    assert len(after) >= 20 and all(abs(d - 0.020) < 0.0025 for d in after), after
    seqs = [r["seq"] for r in tr if r["ev"] == "Sample"]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # one number per sample, none skipped


def test_pump_command_sets_the_duty_and_the_tanks_follow(board):
    b = board()
    h = Host(b.link)
    try:
        h.hello()
        h.send(lambda q: p.SetPeriod(q, 20))
        got = h.samples_n(50, pump_mv=7100)
        last = got[-1]
        assert last.pump_mv == 7100 and last.status & p.PUMP_ON and not last.status & p.WATCHDOG
        assert last.rx_bad == 0
        # above the pump's supply: clamped to pump_max_mv, 100 % duty
        got2 = h.samples_n(125, pump_mv=15000)
        assert got2[-1].pump_mv == 12000 and got2[-1].status & p.PUMP_ON
        got3 = h.samples_n(15, pump_mv=0)
        assert got3[-1].pump_mv == 0 and not got3[-1].status & p.PUMP_ON
    finally:
        h.close()
    tr = b.trace()
    duties = [r["duty"] for r in tr if r["ev"] == "duty"]
    # PROTOCOL.md: duty = round(mv*255/pump_max_mv) (7100 mV -> 150.875 -> 151)
    assert duties[-3:] == [p.pwm_duty(7100, 12000), 255, 0] == [151, 255, 0], duties
    # The tanks followed the duty: replay the plant kernel over the trace's duty history (board
    # time, from the first pump command, when the experiment clock starts) and compare with the
    # levels the firmware reported at its last sample at 12 V.
    scen = load_scenario("paper-nominal")
    k = coefficients(scen.plant_params())
    t = next(r["t"] for r in tr if r["ev"] == "PumpCmd")
    s_last = [r for r in tr if r["ev"] == "Sample" and r["pump_mv"] == 12000][-1]
    h1, h2, u = H0, H0, 0.0
    for r in [r for r in tr if r["ev"] == "duty" and t < r["t"] < s_last["t_start"]] + [{"t": s_last["t_start"], "duty": 0}]:
        dt = r["t"] - t
        h1, h2 = step(h1, h2, u, 0.0, 1.0, k, dt, max(1, math.ceil(dt / 0.01)))
        t, u = r["t"], r["duty"] / 255 * 12.0
    assert h2 > H0 + 0.2, h2                                   # it filled (~0.1 cm/s net at 12 V)
    assert s_last["adc2"] > got[-1].adc2 + 3                  # and the firmware saw it
    assert abs(s_last["adc2"] - adc_count(h2, A2_CM_PER_V)) <= 1, (s_last, h2)
    assert abs(s_last["adc1"] - adc_count(h1, A1_CM_PER_V)) <= 1, (s_last, h1)


def test_watchdog_stops_the_pump_after_watchdog_ms_of_silence(board):
    b = board()
    h = Host(b.link)
    try:
        h.hello()
        h.send(lambda q: p.SetPeriod(q, 20))
        h.send(lambda q: p.SetWatchdog(q, 200))
        assert h.samples_n(25, pump_mv=8000)[-1].pump_mv == 8000
        after = h.samples_n(30)                                # the host goes silent (0.6 s)
        tripped = [s for s in after if s.status & p.WATCHDOG]
        assert tripped and all(s.pump_mv == 0 for s in tripped)
        assert after[-1].status & p.WATCHDOG and after[-1].pump_mv == 0
        assert h.samples_n(15, pump_mv=5000)[-1].pump_mv == 5000  # a valid P re-arms it
    finally:
        h.close()
    tr = b.trace()
    i_off = next(i for i, r in enumerate(tr) if r["ev"] == "duty" and r["duty"] == 0 and i > 0
                 and any(x["ev"] == "PumpCmd" for x in tr[:i]))
    t_last_p = [r["t"] for r in tr[:i_off] if r["ev"] == "PumpCmd"][-1]
    silence = tr[i_off]["t"] - t_last_p
    # 200 ms after the last command reached the board, to within millis()'s 1.024 ms steps
    assert 0.198 <= silence <= 0.203, silence


# Host frames wrong in exactly one way each (PROTOCOL.md's drop causes). The seq is filled in
# fresh (after the last accepted one), so each is rejected for its own defect only; each asks for
# 9 V, so one wrongly accepted shows on the pump.
def _bad_frames(s: int) -> list[tuple[str, bytes]]:
    good = p.encode(p.PumpCmd(s, 9000))
    mv = next(m for m in range(9000, 9100) if any(c in b"ABCDEF" for c in b"%04X" % p.crc16(b"P,%d,%d" % (s, m))))
    lower = b"$P,%d,%d*%s\n" % (s, mv, (b"%04X" % p.crc16(b"P,%d,%d" % (s, mv))).lower())
    return [
        ("CRC mismatch", good.replace(b"9000", b"9001")),
        ("CRC in lower case", lower),
        ("CRC of 3 digits", b"$P,%d,9000*%03X\n" % (s, p.crc16(b"P,%d,9000" % s) & 0xFFF)),
        ("no CRC", b"$P,%d,9000\n" % s),
        ("unknown type", frame(b"X,%d,9000" % s)),
        ("too few fields", frame(b"P,%d" % s)),
        ("too many fields", frame(b"P,%d,9000,1" % s)),
        ("empty field", frame(b"P,%d,,9000" % s)),
        ("a letter in a field", frame(b"P,%d,90a0" % s)),
        ("a sign", frame(b"P,%d,+9000" % s)),
        ("a space", frame(b"P, %d,9000" % s)),
        ("above 2^32 - 1", frame(b"P,%d,4294967296" % s)),
        ("more than 10 digits", frame(b"P,%d,00000000009000" % s)),
        ("watchdog below 20 ms", frame(b"W,%d,19" % s)),
        ("watchdog above 60000 ms", frame(b"W,%d,60001" % s)),
        ("period below 5 ms", frame(b"T,%d,4" % s)),
        ("period above 1000 ms", frame(b"T,%d,1001" % s)),
        ("an output bit the board does not have", frame(b"O,%d,4" % s)),
        ("outputs without their bits", frame(b"O,%d" % s)),
        ("a board frame (sample)", p.encode(p.Sample(s, 1, 2, 9000, 0, 0, 0))),
        ("a board frame (hello)", p.encode(p.Hello(s, 1, 10000, 100, 500, 1023, 5000, 12000))),
        ("cut short by a new '$'", b"$P,%d,90" % s),  # the next frame's '$' cuts it
        ("longer than 80 bytes", b"$P,%d," % s + b"1" * 100 + b"\n"),
        ("80 bytes, not a frame", b"$" + b"P,%d," % s + b"7" * (78 - len(b"P,%d," % s)) + b"\n"),
    ]


def test_every_malformed_frame_is_rejected_and_counted(board):
    """Each bad frame bumps the board's rx_bad by exactly one and sets RX_ERROR, changes nothing,
    and the host kernel (agents.hardware.protocol) drops the same frames: the two implementations agree."""
    b = board()
    h = Host(b.link)
    mirror = p.Parser(p.HOST_FRAMES)  # the Python receiver, fed the same bytes

    def fed():
        mirror.feed(h.take_sent())
        return mirror.counters()

    try:
        h.hello()
        h.send(lambda q: p.SetPeriod(q, 20))
        h.send(lambda q: p.SetWatchdog(q, 60000))
        last_seq = h.send(lambda q: p.PumpCmd(q, 3000))
        s = h.next_sample(after_seq=h.next_sample().seq)
        assert s.pump_mv == 3000 and s.rx_bad == 0 and s.cmd_seq == last_seq
        assert fed().frames == 4
        bad = 0
        for what, data in _bad_frames(h.seq + 1000):  # seq well after every valid frame below
            before = mirror.counters()
            h.write(data)
            if what.startswith("cut short"):       # needs the frame that cuts it: a valid one, same pump
                last_seq = h.send(lambda q: p.PumpCmd(q, 3000))
            after = fed()
            assert (after.corrupted + after.truncated) - (before.corrupted + before.truncated) == 1, what
            bad += 1
            s = h.next_sample(after_seq=h.next_sample().seq)  # one whole period after the frame
            assert s.rx_bad == bad, f"{what}: rx_bad {s.rx_bad}, expected {bad} ({data!r})"
            assert s.pump_mv == 3000 and s.cmd_seq == last_seq, f"{what} was acted on: {s}"
        # out of sequence: a duplicate and a late frame (the mirror and the board agree)
        for what, seq in (("duplicate", last_seq), ("late", last_seq - 2)):
            before = mirror.counters().out_of_order
            h.write(p.encode(p.PumpCmd(seq, 9000)))
            assert fed().out_of_order == before + 1, what
            bad += 1
            s = h.next_sample(after_seq=h.next_sample().seq)
            assert s.rx_bad == bad and s.pump_mv == 3000, f"{what}: {s}"
        # RX_ERROR flags the sample after a rejection, and only that one
        h.write(frame(b"X,1,1"))
        got = h.samples_n(10)
        assert [bool(x.status & p.RX_ERROR) for x in got].count(True) == 1
        bad += 1
        # tolerated: a '\r' before the '\n', garbage between frames
        h.seq += 1
        h.write(b"\x00\xffnoise" + p.encode(p.PumpCmd(h.seq, 4000))[:-1] + b"\r\n")
        s = h.next_sample(after_seq=h.next_sample().seq)
        assert s.pump_mv == 4000 and s.cmd_seq == h.seq and s.rx_bad == bad
        assert fed().frames == 4 + 2  # the cutter and this one
        assert not [r for r in b.trace() if r["ev"] == "reset"]  # no frame crashed the firmware
    finally:
        h.close()


def test_outputs_drive_pins_22_23_and_the_watchdog_returns_them_to_safe(board):
    """Protocol v2 in the firmware: O sets pins 22 (valve) and 23 (inflow) — the harness reads them
    back — and the sample reports them; the tanks follow (valve closed: tank 1 no longer drains);
    no P for watchdog_ms: pump and outputs safe, in board time; an O while tripped is undone."""
    b = board("plant.s2_scale=0", "initial.h1_cm=10", "initial.h2_cm=0", "inflow2_cm3_s=50")
    h = Host(b.link)
    try:
        h.hello()
        h.send(lambda q: p.SetPeriod(q, 20))
        h.send(lambda q: p.SetWatchdog(q, 5000))  # a loaded host answers late: no trip until we go silent
        h.samples_n(10, pump_mv=0)
        h.send(lambda q: p.OutputsCmd(q, p.OUTLET1_VALVE))
        closed = h.samples_n(40, pump_mv=0)[3:]
        assert all(s.outputs == p.OUTLET1_VALVE for s in closed) and closed[-1].rx_bad == 0
        h.send(lambda q: p.OutputsCmd(q, p.INFLOW2))
        poured = h.samples_n(100, pump_mv=0)[3:]
        assert all(s.outputs == p.INFLOW2 for s in poured)
        assert poured[-1].adc2 >= poured[0].adc2 + 4         # 50 cm³/s into tank 2: ~0.27 cm in 1.9 s
        h.send(lambda q: p.OutputsCmd(q, p.OUTPUTS_ALL))
        h.samples_n(10, pump_mv=3000)
        h.send(lambda q: p.SetWatchdog(q, 200))
        h.send(lambda q: p.PumpCmd(q, 3000))
        after = h.samples_n(30)                              # the host goes silent
        assert after[-1].outputs == 0 and after[-1].pump_mv == 0 and after[-1].status & p.WATCHDOG
        h.send(lambda q: p.OutputsCmd(q, p.INFLOW2))         # while tripped: undone at once
        assert all(s.outputs == 0 for s in h.samples_n(10)[2:])
    finally:
        h.close()
    tr = b.trace()
    # The harness reads the pins at the end of each 100 µs chunk of board time, and the firmware
    # sets them with one digitalWrite each, a few µs apart: when a chunk ends between the two, a
    # change of both pins (valve closed -> inflow on) shows for one chunk the state in between
    # (1 -> 0 -> 2). That is the harness's resolution, not a state the firmware was asked for (an
    # O frame takes > 1 ms on the wire): a state followed by the next within 150 µs is dropped.
    pins = [r for r in tr if r["ev"] == "outputs"]
    outs = [r for r, nxt in zip(pins, pins[1:] + [None]) if nxt is None or nxt["t"] - r["t"] > 150e-6]
    assert [r["outputs"] for r in outs][1:4] == [p.OUTLET1_VALVE, p.INFLOW2, p.OUTPUTS_ALL], outs
    # valve closed: tank 1 holds (no inflow from an empty tank 2, no outflow)
    t_close, t_pour = outs[1]["t"], outs[2]["t"]
    h1 = [r["h1"] for r in tr if r["ev"] == "tick" and t_close < r["t"] < t_pour]
    assert h1 and max(h1) - min(h1) < 1e-9
    # inflow on: tank 2 rises at 50 cm³/s over its section (its outlet shut by plant.s2_scale=0)
    ticks = [r for r in tr if r["ev"] == "tick" and t_pour < r["t"] < outs[3]["t"]]
    rate = (ticks[-1]["h2"] - ticks[0]["h2"]) / (ticks[-1]["t"] - ticks[0]["t"])
    assert rate == pytest.approx(50.0 / (math.pi * (15 * math.sqrt(2)) ** 2 / 4), rel=0.01), rate
    # the watchdog: outputs off 200 ms (board time) after the last pump command reached the board
    i_off = next(i for i, r in enumerate(tr) if r["ev"] == "outputs" and r["outputs"] == 0 and r["t"] > outs[3]["t"])
    t_last_p = [r["t"] for r in tr[:i_off] if r["ev"] == "PumpCmd"][-1]
    assert 0.198 <= tr[i_off]["t"] - t_last_p <= 0.203, tr[i_off]["t"] - t_last_p
