"""The serial board, the rig's backend of the plant-side shell (:mod:`agents.shells.plantside`):
how a sample is read and a command applied on the real rig. No I/O of its own but the link
(:mod:`agents.hardware.link`) and the shell's publisher.

Read: each board sample frame (the link's reader thread hands it to the agent's inbox) → its
experiment index (the board seq re-based so the run starts at 0; re-anchored on the wall clock after
a reboot) → the calibrated levels (:mod:`agents.hardware.calibration`, the calibration in force: a
run-time parameter) → ``side.sample(k, reading, t_rx)``. The board is the clock (``paced``).
Applied: the safety's voltage as a ``P`` frame when a command comes (and 0 V at once whenever the
safety holds the pump off, which also keeps the board fed); the disturbance of each sample as the
board's digital outputs (protocol v2, ``O`` frames) for the kinds the rig file's ``outputs`` apply
(:mod:`agents.hardware.outputs`).

Outputs: after each sample the backend compares the outputs the board reports with those the
disturbance in force for that sample wants (all safe when none came, while the overflow
interlock holds, after the run's end) and sends an ``O`` when they differ (so outputs the board's
watchdog reset are set again). Each change the board confirms is an event ``output.on`` /
``output.off`` (``data.output``: its name; ``data.index`` / ``data.scheduled_s``: the scenario's
disturbance and its scheduled start or end) stamped with that sample: when the disturbance really
started and ended on the rig.
"""

from __future__ import annotations

import time

from agents.core.config import ConfigError
from agents.core.limits import PUMP_MAX_MV
from agents.core.numeric import percentiles
from agents.hardware import protocol as proto
from agents.hardware.calibration import Calibration, level_cm
from agents.hardware.config import RigFile
from agents.hardware.link import Link
from agents.hardware.outputs import DESCRIPTION, bits_of, names_of, output_for, wanted_bits
from agents.shells.plantside import Backend

LEVEL_MIN_CM, LEVEL_MAX_CM = -10.0, 200.0  # the wire bounds of twotank_msgs Level


class SerialBoard(Backend):
    """The rig's board over serial: frames → calibrated samples, the safety's voltage → P frames,
    disturbances → O frames. Its own run-time parameters: the calibration (``h1``, ``h2``)."""

    paced = True
    ran = "on the rig"

    def __init__(self, agent, rf: RigFile):
        self.agent, self.rf = agent, rf
        sc = agent.scenario
        self.ts_s = sc.ts_s
        self.period_ms = int(round(sc.ts_s * 1000))
        if abs(self.period_ms - sc.ts_s * 1000) > 1e-6 or not proto.PERIOD_MS[0] <= self.period_ms <= proto.PERIOD_MS[1]:
            raise ConfigError(f"ts_s = {sc.ts_s} s: the rig's board samples at whole milliseconds in "
                              f"{proto.PERIOD_MS} ms")
        self.h_max_cm = sc.plant_params().h_max_cm
        self.disturbances = bool(rf.outputs)  # the disturbances this rig can apply by its outputs (v2)
        self.params: Calibration = rf.calibration
        self.cal: Calibration = rf.calibration
        self.hello: proto.Hello | None = None
        self.k = -1  # experiment sample index of the last sample read
        self.seq_offset: int | None = None  # k = board seq + offset (None: anchor on the next sample)
        self.last_board_seq: int | None = None
        self.last_sample_wall = 0.0
        self.u_written: float | None = None
        self.last_status = 0
        self.lat: list[float] = []  # sample received -> pump frame written, s (bench figures)
        self.t_rx = 0.0
        self.applied: list[str] = []  #: outputs this bridge applies on the board connected (rig file ∩ board)
        self.frame: proto.Sample | None = None  #: the last sample frame (its outputs)
        self.out_board = 0  #: the outputs the board reported in its last sample
        self.link = Link(rf, self.period_ms, agent.inbox.put, agent.log)
        self.started = False
        agent.on_item("serial", self.on_frame)
        agent.on_item("serial_lost", self.on_lost)

    # -- the backend ---------------------------------------------------------------------------
    def set_params(self, own: Calibration) -> None:
        self.cal = own

    def start(self) -> None:
        self.started = True
        self.link.start()
        self.next_stats = time.monotonic() + self.rf.stats_period_s

    def apply(self, u_v: float, seq: int | None) -> None:
        """A command's voltage goes out at once (the latency measured when it answers the latest
        sample); the safety's decision at a sample only when it holds the pump off."""
        if seq is not None:
            self._write_pump(u_v, self.t_rx if seq == self.k else None)
        elif u_v == 0.0:  # the safety holds the pump off: say so at once (also keeps the board fed)
            self._write_pump(0.0)

    def disturb(self, k: int, d: tuple[float, float] | None) -> None:
        if self.applied and self.frame is not None:
            self._outputs(self.frame, k, d)

    def idle(self, now: float) -> None:
        """Every ``stats_period_s``: the ``serial.stats`` event."""
        if now >= self.next_stats:
            self.next_stats += self.rf.stats_period_s
            self.stats()

    def safe(self):
        """Pump at 0 V and every output in its safe state (the board's too, if the link is up)."""
        self._write_pump(0.0)
        self._write_outputs(0)

    def figures(self) -> dict:
        return {**self.link.parser.counters()._asdict(), **self.latency_ms()}

    def close(self) -> None:
        if self.started:
            self.stats(final=True)
            self.link.close()

    # -- writing -------------------------------------------------------------------------------
    def _write_pump(self, u_v: float, t_rx: float | None = None):
        mv = proto.volts_to_mv(u_v, self.hello.pump_max_mv if self.hello else PUMP_MAX_MV)
        t = self.link.send(lambda s: proto.PumpCmd(s, mv))
        if t is not None:
            self.u_written = mv / 1000.0
            if t_rx is not None:
                self.lat.append(t - t_rx)

    def _write_outputs(self, bits: int):
        if self.applied:
            self.link.send(lambda s: proto.OutputsCmd(s, bits))

    # -- the link's items ----------------------------------------------------------------------
    def on_frame(self, f, t_rx: float) -> None:
        """A frame from the board (the link's reader thread), received at ``t_rx`` (s, monotonic)."""
        if type(f) is proto.Sample:
            self.on_sample(f, t_rx)
        elif type(f) is proto.Hello:
            self.on_hello(f)

    def on_lost(self, reason: str, _t: float) -> None:
        self.side.event("serial.lost", f"serial link to {self.rf.port} lost ({reason}): pump off, retrying",
                        severity="error", data={"port": self.rf.port})

    def on_hello(self, h: proto.Hello):
        self.hello = h
        if self.last_board_seq is None or (h.seq - self.last_board_seq - 1) % proto.U32 >= proto.HALF:
            self.seq_offset = None  # first connection, or the board rebooted: re-anchor
        have = h.outputs if h.proto >= 2 else 0
        self.applied = [o for o in self.rf.outputs if have & bits_of([o])]
        fw = fw_version(h.fw)
        self.side.event("serial.connected",
                        f"board on {self.rf.port}: protocol {h.proto}, firmware {fw}, ADC 0..{h.adc_max} on "
                        f"{h.vref_mv} mV, pump {h.pump_max_mv} mV, outputs applied: {', '.join(self.applied) or 'none'}",
                        data={"port": self.rf.port, "fw": h.fw, "fw_version": fw, "proto": h.proto,
                              "adc_max": h.adc_max, "outputs": ",".join(self.applied)})  # data: scalars only
        missing = [o for o in self.rf.outputs if o not in self.applied]
        if missing:
            self.side.event("outputs.unavailable",
                            f"the rig file lists {', '.join(missing)} but the board (protocol {h.proto}, outputs "
                            f"{names_of(have) or 'none'}) does not drive them: the operator applies those disturbances",
                            severity="warning", data={"outputs": ",".join(missing), "proto": h.proto})
        self.u_written = None  # the board's pump is off after V; the safety decides what comes next

    def _outputs(self, s: proto.Sample, k: int, d: tuple[float, float] | None):
        """After sample k: events for the outputs the board changed, an ``O`` if they are not those
        wanted for sample k (``d``: its disturbance, None if none came)."""
        if s.outputs != self.out_board:
            for name in names_of(s.outputs ^ self.out_board):
                on = bool(s.outputs & bits_of([name]))
                data = {"output": name, "on": on, "bits": s.outputs}
                i = self._scheduled(name, on, k * self.ts_s)
                if i is not None:
                    data.update(index=i, scheduled_s=getattr(self.agent.scenario.disturbances[i],
                                                             "t_start_s" if on else "t_end_s"))
                self.agent.event(f"output.{'on' if on else 'off'}",
                                 f"{DESCRIPTION[name]} {'on' if on else 'off'} (board, sample {k})"
                                 + (f": disturbance {i}" if i is not None else ""),
                                 seq=k, t=k * self.ts_s, data=data)
            self.out_board = s.outputs
        want = 0
        if d is not None and not self.side.ended and not self.side.safety.interlocked:
            want = wanted_bits(d[0], d[1], self.applied)
        if want != s.outputs:
            self._write_outputs(want)

    def on_sample(self, s: proto.Sample, now: float) -> None:
        """A board sample: its experiment index and calibrated levels to the shell (nothing before
        the board's hello; nothing not newer than the last)."""
        h = self.hello
        if h is None:
            return
        if self.side.ended:  # the run is over: pump and outputs held safe (also keeps the board fed)
            self.safe()
            return
        if self.seq_offset is None:
            if self.k < 0:
                k = 0
            else:  # resume: experiment time ran on while the link was away
                k = self.k + max(1, round((now - self.last_sample_wall) / self.ts_s))
            self.seq_offset = k - s.seq
        k = s.seq + self.seq_offset
        if k <= self.k:
            return  # not newer than what was published (cannot happen with an in-order parser)
        self.k, self.last_board_seq, self.last_sample_wall = k, s.seq, now
        vref = h.vref_mv / 1000.0
        h1 = min(max(level_cm(s.adc1, self.cal.h1, h.adc_max, vref), LEVEL_MIN_CM), LEVEL_MAX_CM)
        h2 = min(max(level_cm(s.adc2, self.cal.h2, h.adc_max, vref), LEVEL_MIN_CM), LEVEL_MAX_CM)
        self._status(s, k)
        self.frame, self.t_rx = s, now
        self.side.sample(k, (h1, h2, s.pump_mv / 1000.0, max(h1, h2) >= self.h_max_cm), now)

    def _status(self, s: proto.Sample, k: int):
        changed = s.status ^ self.last_status
        self.last_status = s.status
        for bit, kind in ((proto.ADC1_RAIL, "sensor.rail"), (proto.ADC2_RAIL, "sensor.rail"),
                          (proto.WATCHDOG, "board.watchdog")):
            if changed & bit and s.status & bit and not (bit == proto.WATCHDOG and k == 0):
                self.agent.event(kind, f"board status: {', '.join(proto.status_names(s.status))}",
                                 severity="warning", seq=k, t=k * self.ts_s, data={"status": s.status})

    def _scheduled(self, name: str, on: bool, t: float) -> int | None:
        """The scenario disturbance (index) an output change at experiment time t (s) belongs to:
        the latest one that output applies starting (on) or ending (off) at or before t."""
        best, when = None, -1.0
        for i, ev in enumerate(self.agent.scenario.disturbances):
            at = ev.t_start_s if on else ev.t_end_s
            if output_for(ev, [name]) is not None and when < at <= t + 1e-9:
                best, when = i, at
        return best

    def latency_ms(self) -> dict[str, float]:
        """Sample frame received -> pump frame written, p50/p99 in ms (as the plant's latency_*)."""
        return {f"latency_{q}_ms": v * 1e3 for q, v in percentiles(self.lat).items()}

    def stats(self, final: bool = False):
        c = self.link.parser.counters()
        data = {**c._asdict(), **self.side.safety.counters(), "samples": self.k + 1}
        data.update(self.latency_ms())
        self.agent.event("serial.stats", f"serial link{' (final)' if final else ''}: {data}",
                         seq=max(self.k, 0), t=max(self.k, 0) * self.ts_s, data=data)


def fw_version(fw: int) -> str:
    """The hello's ``fw`` (major*10000 + minor*100 + patch) as "major.minor.patch"."""
    return f"{fw // 10000}.{fw // 100 % 100}.{fw % 100}"
