"""The rig bridge's serial link: a reader thread that owns the board's port (open, handshake, read,
reconnect) and hands frames to the agent's inbox; ``send`` writes host frames from the agent's
thread. Speaks deploy/arduino/PROTOCOL.md through :mod:`agents.hardware.protocol`.
"""

from __future__ import annotations

import threading
import time

import serial

from agents.hardware import protocol as proto
from agents.hardware.config import RigFile


class Link:
    """The serial link, run by a reader thread: open → handshake (V, wait H of protocol 1 or 2, W, T)
    → read frames
    into ``put`` as ("serial", frame, t_wall) → on loss ("serial_lost", reason, t) → retry.

    ``send(make)`` writes a host frame (``make(seq)`` builds it with the next command seq) if the
    link is up; it returns the write time or None. Thread-safe.
    """

    def __init__(self, rf: RigFile, period_ms: int, put, log):
        self.rf, self.period_ms, self.put, self.log = rf, period_ms, put, log
        self.lock = threading.Lock()
        self.port: serial.Serial | None = None
        self.cmd_seq = 0
        self.parser = proto.Parser(proto.BOARD_FRAMES)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="serial", daemon=True)

    def start(self):
        self.thread.start()

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2.0)
        self._drop_port()

    def send(self, make) -> float | None:
        with self.lock:
            if self.port is None:
                return None
            self.cmd_seq = (self.cmd_seq + 1) % proto.U32
            try:
                self.port.write(proto.encode(make(self.cmd_seq)))
                return time.monotonic()
            except (serial.SerialException, OSError):
                return None  # the reader thread sees the loss and reports it

    def _drop_port(self):
        with self.lock:
            port, self.port = self.port, None
        if port is not None:
            try:
                port.close()
            except Exception:
                pass

    def _open(self) -> tuple[serial.Serial, proto.Hello] | str:
        """Open and handshake; the port and the board's hello, or the reason it failed."""
        try:
            port = serial.Serial(self.rf.port, self.rf.baud, timeout=0.05, write_timeout=0.5)
        except (serial.SerialException, OSError, ValueError) as e:
            return f"cannot open {self.rf.port}: {e}"
        try:
            port.reset_input_buffer()
            self.parser.reset_sequence()
            with self.lock:
                self.cmd_seq = (self.cmd_seq + 1) % proto.U32
                port.write(proto.encode(proto.VersionReq(self.cmd_seq)))
            deadline = time.monotonic() + self.rf.hello_timeout_s
            while time.monotonic() < deadline and not self.stop.is_set():
                for f in self.parser.feed(port.read(256)):
                    if type(f) is proto.Hello:
                        if not proto.PROTO_MIN <= f.proto <= proto.PROTO_VERSION:
                            port.close()
                            return (f"board speaks protocol {f.proto}, this bridge "
                                    f"{proto.PROTO_MIN}..{proto.PROTO_VERSION}")
                        self._settings(port)
                        return port, f
            port.close()
            return f"no hello from the board on {self.rf.port} within {self.rf.hello_timeout_s} s"
        except (serial.SerialException, OSError) as e:
            try:
                port.close()
            except Exception:
                pass
            return f"lost {self.rf.port} during the handshake: {e}"

    def _settings(self, port) -> None:
        """Send the session's W and T (after each hello: a board that rebooted is back at its boot
        settings)."""
        with self.lock:
            for make in (lambda s: proto.SetWatchdog(s, self.rf.board_watchdog_ms),
                         lambda s: proto.SetPeriod(s, self.period_ms)):
                self.cmd_seq = (self.cmd_seq + 1) % proto.U32
                port.write(proto.encode(make(self.cmd_seq)))

    def _run(self):
        last_reason = ""
        while not self.stop.is_set():
            got = self._open()
            if isinstance(got, str):
                if got != last_reason:  # one log line per distinct reason, not one per retry
                    self.log.warning("%s; retrying every %.1f s", got, self.rf.reconnect_s)
                    last_reason = got
                self.stop.wait(self.rf.reconnect_s)
                continue
            port, hello = got
            last_reason = ""
            with self.lock:
                self.port = port
            self.put(("serial", hello, time.monotonic()))
            try:
                while not self.stop.is_set():
                    data = port.read(port.in_waiting or 1)
                    if data:
                        now = time.monotonic()
                        for f in self.parser.feed(data):
                            if type(f) is proto.Hello:  # unasked: the board rebooted on the same port
                                self.log.warning("board on %s sent a hello unasked (it rebooted): "
                                                 "sending its settings again", self.rf.port)
                                self._settings(port)
                            self.put(("serial", f, now))
            except (serial.SerialException, OSError, TypeError) as e:
                # TypeError: pyserial on a closed fd during shutdown
                self._drop_port()
                if not self.stop.is_set():
                    self.put(("serial_lost", str(e), time.monotonic()))
                continue
            self._drop_port()
