"""The rig's serial protocol (deploy/arduino/PROTOCOL.md): frame encoding, decoding and a stream parser.

Frames are ASCII lines ``$T,seq,f1,...*CRC\\n`` with a CRC-16/CCITT-FALSE over the bytes between
``$`` and ``*``. :class:`Parser` is fed raw bytes as they come off the wire and returns complete,
valid, in-sequence frames; everything else is dropped and counted, never raised.

Protocol version 2 adds the digital outputs (a solenoid valve on tank 1's outlet, an auxiliary
inflow into tank 2): an ``outputs`` field at the end of the hello and of the sample, and the host's
``O`` frame. A receiver takes the hello and the sample with or without it (a v1 board's frames:
``outputs`` = 0), so a v2 host talks to v1 boards unchanged; :func:`encode` writes either version.

Pure kernel: no I/O, standard library only.
"""

from __future__ import annotations

from typing import NamedTuple

PROTO_VERSION = 2  #: the version this host speaks (and the Python emulator's default)
PROTO_MIN = 1  #: the oldest board version a host accepts (v1: no digital outputs)
MAX_FRAME = 80  #: bytes from ``$`` to ``\n`` included
U32 = 1 << 32
HALF = 1 << 31

# Status bits of a sample frame.
WATCHDOG, PUMP_ON, ADC1_RAIL, ADC2_RAIL, RX_ERROR, LATE = 1, 2, 4, 8, 16, 32
STATUS_NAMES = {WATCHDOG: "watchdog", PUMP_ON: "pump_on", ADC1_RAIL: "adc1_rail",
                ADC2_RAIL: "adc2_rail", RX_ERROR: "rx_error", LATE: "late"}

# Digital outputs (v2), bits of the ``outputs`` fields and of the ``O`` frame. 0 is the safe state
# of each (what the pins give at reset, unpowered, and after the watchdog): valve open, inflow off.
OUTLET1_VALVE, INFLOW2 = 1, 2
OUTPUT_BITS = {"outlet1_valve": OUTLET1_VALVE, "inflow2": INFLOW2}  #: rig-file name -> bit
OUTPUTS_ALL = OUTLET1_VALVE | INFLOW2

# Limits of the host's settings frames (the board rejects values outside them).
WATCHDOG_MS = (20, 60000)
PERIOD_MS = (5, 1000)


# --- frames: board -> host -------------------------------------------------------------------

class Hello(NamedTuple):
    """Board identification. seq: seq of the next sample; proto: the board's protocol version;
    fw: major*10000+minor*100+patch; period_ms, watchdog_ms: current settings; adc_max: ADC
    full-scale count; vref_mv: ADC reference, mV; pump_max_mv: pump voltage at 100 % duty, mV;
    outputs (v2): the digital outputs the board drives (bits; 0 on a v1 board)."""

    seq: int
    proto: int
    fw: int
    period_ms: int
    watchdog_ms: int
    adc_max: int
    vref_mv: int
    pump_max_mv: int
    outputs: int = 0


class Sample(NamedTuple):
    """One board sample: raw ADC counts of the two sensors, pump voltage applied (mV), seq of the
    last accepted host command, count of rejected host frames, status bits, and (v2) the digital
    outputs in force (bits; 0 from a v1 board)."""

    seq: int
    adc1: int
    adc2: int
    pump_mv: int
    cmd_seq: int
    rx_bad: int
    status: int
    outputs: int = 0


# --- frames: host -> board -------------------------------------------------------------------

class PumpCmd(NamedTuple):
    """Set the pump voltage, mV (the board clamps to 0..pump_max_mv)."""

    seq: int
    mv: int


class SetWatchdog(NamedTuple):
    """Set the board's pump watchdog timeout, ms (20..60000)."""

    seq: int
    ms: int


class SetPeriod(NamedTuple):
    """Set the board's sample period, ms (5..1000)."""

    seq: int
    ms: int


class VersionReq(NamedTuple):
    """Ask for a hello; stops the pump (and, v2, sets the outputs safe) until the next commands."""

    seq: int


class OutputsCmd(NamedTuple):
    """(v2) Set the digital outputs: ``bits`` of OUTLET1_VALVE (tank 1's outlet valve closed) and
    INFLOW2 (the auxiliary inflow into tank 2 on); 0 = all safe."""

    seq: int
    bits: int


Frame = Hello | Sample | PumpCmd | SetWatchdog | SetPeriod | VersionReq | OutputsCmd

TYPE_CODE: dict[type, bytes] = {Hello: b"H", Sample: b"S", PumpCmd: b"P", SetWatchdog: b"W",
                                SetPeriod: b"T", VersionReq: b"V", OutputsCmd: b"O"}
CODE_TYPE: dict[bytes, type] = {v: k for k, v in TYPE_CODE.items()}
BOARD_FRAMES = frozenset((Hello, Sample))
HOST_FRAMES = frozenset((PumpCmd, SetWatchdog, SetPeriod, VersionReq, OutputsCmd))
#: Fields of the frames in protocol v1 where v2 has more (v2 appended ``outputs``); a receiver takes both.
V1_FIELDS: dict[type, int] = {Hello: 8, Sample: 7}
#: Frames a v1 board does not know.
V2_ONLY = frozenset((OutputsCmd,))
#: Frames that re-anchor the receiver's seq counter: value = how many numbers the frame consumes.
RESET_FRAMES = {Hello: 0, VersionReq: 1}


class ProtocolError(ValueError):
    """A line that is not a valid frame (what :func:`decode` raises; the parser counts it)."""


# --- CRC ---------------------------------------------------------------------------------------

def _crc_table() -> tuple[int, ...]:
    tab = []
    for b in range(256):
        c = b << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        tab.append(c & 0xFFFF)
    return tuple(tab)


_TAB = _crc_table()


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF): ``crc16(b"123456789") == 0x29B1``."""
    c = 0xFFFF
    for b in data:
        c = ((c << 8) & 0xFFFF) ^ _TAB[(c >> 8) ^ b]
    return c


# --- encode / decode ---------------------------------------------------------------------------

def encode(frame: Frame, version: int = PROTO_VERSION) -> bytes:
    """The wire bytes of a frame (``$...*CRC\\n``) in protocol ``version`` (1: the hello and the
    sample without ``outputs``); ValueError on a field that is not a u32, or a frame the version
    does not have."""
    for name, v in zip(frame._fields, frame):
        if not (isinstance(v, int) and 0 <= v < U32):
            raise ValueError(f"{type(frame).__name__}.{name} must be an integer in 0..2^32-1, got {v!r}")
    typ = type(frame)
    if version < 2 and typ in V2_ONLY:
        raise ValueError(f"{typ.__name__} is a protocol-2 frame (digital outputs); version {version} has none")
    fields = frame[:V1_FIELDS[typ]] if version < 2 and typ in V1_FIELDS else frame
    body = TYPE_CODE[typ] + b"," + b",".join(b"%d" % v for v in fields)
    return b"$%s*%04X\n" % (body, crc16(body))


def _check_range(frame: Frame) -> None:
    t = type(frame)
    if t is SetWatchdog and not WATCHDOG_MS[0] <= frame.ms <= WATCHDOG_MS[1]:
        raise ProtocolError(f"watchdog {frame.ms} ms outside {WATCHDOG_MS}")
    if t is SetPeriod and not PERIOD_MS[0] <= frame.ms <= PERIOD_MS[1]:
        raise ProtocolError(f"period {frame.ms} ms outside {PERIOD_MS}")
    if t is OutputsCmd and frame.bits & ~OUTPUTS_ALL:
        raise ProtocolError(f"outputs {frame.bits} has bits outside {OUTPUTS_ALL} (valve 1, inflow 2)")
    if t is Hello and (frame.adc_max == 0 or frame.vref_mv == 0 or frame.pump_max_mv == 0 or frame.period_ms == 0):
        raise ProtocolError("hello with a zero adc_max, vref_mv, pump_max_mv or period_ms")


def decode(line: bytes) -> Frame:
    """The frame of one line (from ``$`` to before ``\\n``, an optional trailing ``\\r`` allowed).

    Raises ProtocolError saying what is wrong (no ``$``, no CRC, CRC mismatch, unknown type,
    wrong field count, a field that is not an unsigned 32-bit decimal, a value out of range).
    """
    if line.endswith(b"\r"):
        line = line[:-1]
    if not line.startswith(b"$"):
        raise ProtocolError("frame does not start with '$'")
    star = line.rfind(b"*")
    if star < 0 or len(line) - star != 5:
        raise ProtocolError("no '*CRC' (4 hex digits) at the end")
    body, crc_txt = line[1:star], line[star + 1:]
    # PROTOCOL.md: exactly 4 upper-case hex digits (int(x, 16) would also take "1a2b", "0x1A", "+1A2")
    if not all(c in b"0123456789ABCDEF" for c in crc_txt):
        raise ProtocolError(f"CRC {crc_txt!r} is not 4 upper-case hex digits")
    crc = int(crc_txt, 16)
    if crc != crc16(body):
        raise ProtocolError(f"CRC mismatch: frame says {crc:04X}, body gives {crc16(body):04X}")
    parts = body.split(b",")
    typ = CODE_TYPE.get(parts[0])
    if typ is None:
        raise ProtocolError(f"unknown frame type {parts[0]!r}")
    n = len(parts) - 1
    if n != len(typ._fields) and n != V1_FIELDS.get(typ):
        need = f"{V1_FIELDS[typ]} (v1) or {len(typ._fields)}" if typ in V1_FIELDS else f"{len(typ._fields)}"
        raise ProtocolError(f"{typ.__name__} needs {need} fields, got {n}")
    vals = []
    for name, p in zip(typ._fields, parts[1:]):
        if not (p.isdigit() and len(p) <= 10) or int(p) >= U32:
            raise ProtocolError(f"{typ.__name__}.{name} = {p!r} is not an unsigned 32-bit decimal")
        vals.append(int(p))
    frame = typ(*vals)
    _check_range(frame)
    return frame


# --- the stream parser -------------------------------------------------------------------------

class Counters(NamedTuple):
    """What a parser has seen: accepted frames and the drops by cause (PROTOCOL.md)."""

    frames: int
    corrupted: int
    truncated: int
    out_of_order: int
    lost: int
    garbage_bytes: int


class Parser:
    """Incremental receiver of one direction of the link.

    ``feed(data)`` takes any bytes (partial frames, garbage, several frames at once) and returns
    the frames completed by them that are valid, of the accepted direction and in sequence.
    ``accept``: :data:`BOARD_FRAMES` on the host, :data:`HOST_FRAMES` on the board. Never raises on
    input; drops are counted (``counters()``) and the reason of the last one kept in ``last_error``.
    """

    def __init__(self, accept=BOARD_FRAMES):
        self.accept = frozenset(accept)
        self._buf = bytearray()
        self._in_frame = False
        self.expected: int | None = None  #: next in-sequence seq (None: any, until the first frame)
        self.frames = self.corrupted = self.truncated = self.out_of_order = self.lost = self.garbage_bytes = 0
        self.last_error = ""

    def counters(self) -> Counters:
        return Counters(self.frames, self.corrupted, self.truncated, self.out_of_order, self.lost,
                        self.garbage_bytes)

    def reset_sequence(self) -> None:
        """Forget the expected seq (after a reconnection: the next frame re-anchors)."""
        self.expected = None

    def feed(self, data: bytes) -> list[Frame]:
        out: list[Frame] = []
        buf = self._buf
        i, n = 0, len(data)
        while i < n:
            if not self._in_frame:
                j = data.find(b"$", i)
                if j < 0:
                    self.garbage_bytes += n - i
                    break
                self.garbage_bytes += j - i
                self._in_frame = True
                buf.clear()
                i = j
            # inside a frame: copy up to '\n', stopping at a new '$' (the frame was cut short)
            nl = data.find(b"\n", i)
            dollar = data.find(b"$", i + 1) if not buf else data.find(b"$", i)
            end = nl if nl >= 0 else n
            if 0 <= dollar < end:
                buf += data[i:dollar]
                self._drop_truncated("frame cut short by a new '$'")
                i = dollar
                continue
            buf += data[i:end]
            if len(buf) >= MAX_FRAME:  # buf holds no "\n" yet: with it the frame would exceed MAX_FRAME
                self._drop_truncated(f"no end of frame within {MAX_FRAME} bytes")
                i = end
                continue
            if nl < 0:
                break
            i = nl + 1
            self._in_frame = False
            f = self._accept_line(bytes(buf))
            if f is not None:
                out.append(f)
        return out

    def _drop_truncated(self, why: str) -> None:
        self.truncated += 1
        self.last_error = why
        self._in_frame = False
        self._buf.clear()

    def _accept_line(self, line: bytes) -> Frame | None:
        try:
            f = decode(line)
        except ProtocolError as e:
            self.corrupted += 1
            self.last_error = str(e)
            return None
        typ = type(f)
        if typ not in self.accept:
            self.corrupted += 1
            self.last_error = f"{typ.__name__} frame from the wrong direction"
            return None
        seq = f.seq
        if typ in RESET_FRAMES:
            self.expected = (seq + RESET_FRAMES[typ]) % U32
        elif self.expected is None:
            self.expected = (seq + 1) % U32
        else:
            gap = (seq - self.expected) % U32
            if gap >= HALF:
                self.out_of_order += 1
                self.last_error = f"{typ.__name__} seq {seq} not after {self.expected - 1}"
                return None
            self.lost += gap
            self.expected = (seq + 1) % U32
        self.frames += 1
        return f


def status_names(status: int) -> list[str]:
    """Names of the status bits set in ``status``."""
    return [name for bit, name in STATUS_NAMES.items() if status & bit]


def volts_to_mv(u_v: float, pump_max_mv: int) -> int:
    """The ``P`` frame value (mV, 0..pump_max_mv) of a pump voltage in V (already checked finite)."""
    mv = int(round(u_v * 1000.0))
    return 0 if mv < 0 else (pump_max_mv if mv > pump_max_mv else mv)


def pwm_duty(mv: int, pump_max_mv: int) -> int:
    """The board's 8-bit PWM duty (0..255) for a clamped pump command of ``mv`` mV (PROTOCOL.md:
    round(mv·255/pump_max_mv), halves up, in integers as the firmware computes it)."""
    return (mv * 255 + pump_max_mv // 2) // pump_max_mv


if __name__ == "__main__":  # the examples of PROTOCOL.md with their real checksums
    for fr, v in ((Hello(0, 1, 10000, 100, 500, 1023, 5000, 12000), 1), (Sample(0, 87, 95, 0, 0, 0, WATCHDOG), 1),
                  (PumpCmd(1, 7100), 1), (Hello(0, 2, 10100, 100, 500, 1023, 5000, 12000, OUTPUTS_ALL), 2),
                  (Sample(0, 87, 95, 0, 0, 0, WATCHDOG, 0), 2), (OutputsCmd(2, OUTLET1_VALVE), 2)):
        print(encode(fr, v).decode().rstrip())
