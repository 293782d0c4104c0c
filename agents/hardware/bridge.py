"""The rig bridge's logic, on the agent's thread: board samples → calibrated ``levels``; ``pump``
commands → the plant side's safety kernel (:mod:`agents.kernels.plant.safety`) → ``P`` frames on the link
(:mod:`agents.hardware.link`); ``disturbance`` → the board's digital outputs (protocol v2, ``O`` frames)
for the kinds the rig file's ``outputs`` apply (:mod:`agents.hardware.outputs`). No I/O of its own but
the link and the agent's publisher.

Outputs: after each sample the bridge compares the outputs the board reports with those the
disturbance in force for that sample wants (all safe when none came, while the overflow
interlock holds, after the run's end) and sends an ``O`` when they differ (so outputs the board's
watchdog reset are set again). Each change the board confirms is an event ``output.on`` /
``output.off`` (``data.output``: its name; ``data.index`` / ``data.scheduled_s``: the scenario's
disturbance and its scheduled start or end) stamped with that sample: when the disturbance really
started and ended on the rig.
"""

from __future__ import annotations

from agents.core.config import ConfigError
from agents.core.limits import PUMP_MAX_MV
from agents.core.numeric import percentiles
from agents.kernels.plant.safety import Safety, rules_of
from agents.hardware import protocol as proto
from agents.hardware.calibration import Calibration, level_cm
from agents.hardware.config import RigFile
from agents.hardware.outputs import DESCRIPTION, bits_of, names_of, output_for, wanted_bits
from twotank_msgs.codec import BadMessage, Decoder, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Levels

LEVEL_MIN_CM, LEVEL_MAX_CM = -10.0, 200.0  # the wire bounds of twotank_msgs Level


class Bridge:
    """The bridge's logic on the agent's thread: samples → levels, pump → safety → P frames."""

    def __init__(self, agent, rf: RigFile):
        self.agent, self.rf = agent, rf
        sc = agent.scenario
        self.ts_s = sc.ts_s
        self.period_ms = int(round(sc.ts_s * 1000))
        if abs(self.period_ms - sc.ts_s * 1000) > 1e-6 or not proto.PERIOD_MS[0] <= self.period_ms <= proto.PERIOD_MS[1]:
            raise ConfigError(f"ts_s = {sc.ts_s} s: the rig's board samples at whole milliseconds in "
                              f"{proto.PERIOD_MS} ms")
        self.n_last = sc.n_samples
        self.h_max_cm = sc.plant_params().h_max_cm
        self.safety = Safety(rules_of(agent.deploy.safety, sc.ts_s))
        self.cal: Calibration = rf.calibration
        self.hello: proto.Hello | None = None
        self.k = -1  # experiment sample index of the last published sample
        self.seq_offset: int | None = None  # k = board seq + offset (None: anchor on the next sample)
        self.last_board_seq: int | None = None
        self.last_sample_wall = 0.0
        self.u_written: float | None = None
        self.last_status = 0
        self.started = False  # sample 0 published: the experiment runs
        self.ended = False  # end() ran: the last sample is out and the pump is off for good
        self.lat: list[float] = []  # sample received -> pump frame written, s (bench figures)
        self.t_rx = 0.0
        self.dec = Decoder(Stream.PUMP)
        self.pub = agent.publisher(Stream.LEVELS, express=True)
        self.applied: list[str] = []  #: outputs this bridge applies on the board connected (rig file ∩ board)
        self.dists: dict[int, tuple[float, float]] = {}  #: seq -> (q_in, outlet1_scale), a window ahead
        self.out_board = 0  #: the outputs the board reported in its last sample
        self.dec_dist = Decoder(Stream.DISTURBANCE)

    # -- safety events -----------------------------------------------------------------------
    def _events(self, evs):
        for e in evs:
            self.agent.event(e.kind, e.message, severity=e.severity, seq=max(self.k, 0),
                             t=max(self.k, 0) * self.ts_s, data=e.data)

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

    def safe(self):
        """Pump at 0 V and every output in its safe state (the board's too, if the link is up)."""
        self._write_pump(0.0)
        self._write_outputs(0)

    # -- inbox handlers ----------------------------------------------------------------------
    def on_hello(self, h: proto.Hello, now: float):
        self.hello = h
        if self.last_board_seq is None or (h.seq - self.last_board_seq - 1) % proto.U32 >= proto.HALF:
            self.seq_offset = None  # first connection, or the board rebooted: re-anchor
        have = h.outputs if h.proto >= 2 else 0
        self.applied = [o for o in self.rf.outputs if have & bits_of([o])]
        fw = fw_version(h.fw)
        self.agent.event("serial.connected",
                         f"board on {self.rf.port}: protocol {h.proto}, firmware {fw}, ADC 0..{h.adc_max} on "
                         f"{h.vref_mv} mV, pump {h.pump_max_mv} mV, outputs applied: {', '.join(self.applied) or 'none'}",
                         seq=max(self.k, 0), t=max(self.k, 0) * self.ts_s,
                         data={"port": self.rf.port, "fw": h.fw, "fw_version": fw, "proto": h.proto,
                               "adc_max": h.adc_max, "outputs": ",".join(self.applied)})  # data: scalars only
        missing = [o for o in self.rf.outputs if o not in self.applied]
        if missing:
            self.agent.event("outputs.unavailable",
                             f"the rig file lists {', '.join(missing)} but the board (protocol {h.proto}, outputs "
                             f"{names_of(have) or 'none'}) does not drive them: the operator applies those disturbances",
                             severity="warning", seq=max(self.k, 0), t=max(self.k, 0) * self.ts_s,
                             data={"outputs": ",".join(missing), "proto": h.proto})
        self.u_written = None  # the board's pump is off after V; the safety decides what comes next

    def on_disturbance(self, payload: bytes):
        """A ``disturbance`` message (published a window ahead): kept for its sample."""
        try:
            msg = self.dec_dist.decode(payload)
        except BadMessage as e:
            self.agent.event("disturbance.rejected", f"undecodable disturbance: {e}", severity="warning",
                             seq=max(self.k, 0), t=max(self.k, 0) * self.ts_s)
            return
        if msg.seq > self.k and len(self.dists) < 100_000:
            self.dists[msg.seq] = (msg.q_in, msg.outlet1_scale)

    def _outputs(self, s: proto.Sample, k: int):
        """After sample k: events for the outputs the board changed, an ``O`` if they are not those
        wanted for sample k."""
        d = self.dists.pop(k, None)
        for old in [j for j in self.dists if j < k]:
            del self.dists[old]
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
        if d is not None and not self.ended and not self.safety.interlocked:
            want = wanted_bits(d[0], d[1], self.applied)
        if want != s.outputs:
            self._write_outputs(want)

    def on_sample(self, s: proto.Sample, now: float) -> bool:
        """Publish the levels of a board sample; False once the run's last sample is out (then
        nothing more is published and the pump is held at 0)."""
        h = self.hello
        if h is None:
            return True
        if self.k >= self.n_last:
            self.safe()
            return False
        if self.seq_offset is None:
            if self.k < 0:
                k = 0
            else:  # resume: experiment time ran on while the link was away
                k = self.k + max(1, round((now - self.last_sample_wall) / self.ts_s))
            self.seq_offset = k - s.seq
        k = s.seq + self.seq_offset
        if k <= self.k:
            return True  # not newer than what was published (cannot happen with an in-order parser)
        self.k, self.last_board_seq, self.last_sample_wall = k, s.seq, now
        vref = h.vref_mv / 1000.0
        h1 = min(max(level_cm(s.adc1, self.cal.h1, h.adc_max, vref), LEVEL_MIN_CM), LEVEL_MAX_CM)
        h2 = min(max(level_cm(s.adc2, self.cal.h2, h.adc_max, vref), LEVEL_MIN_CM), LEVEL_MAX_CM)
        self._status(s, k)
        self.pub.put(encode(Levels(t=k * self.ts_s, seq=k, h1=h1, h2=h2, u_applied=s.pump_mv / 1000.0,
                                   overflow=max(h1, h2) >= self.h_max_cm, u_cmd_last=self.safety.u_last)))
        u, evs = self.safety.output(now, h1, h2)
        self._events(evs)
        if u == 0.0:  # the safety holds the pump off: say so at once (also keeps the board fed)
            self._write_pump(0.0)
        if self.applied:
            self._outputs(s, k)
        self.t_rx = now
        self.h = (h1, h2)
        return k < self.n_last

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

    def on_pump(self, payload: bytes, now: float):
        if self.ended:  # a late answer to the last levels must not restart the pump after the run
            self._write_pump(0.0)
            return
        try:
            msg = self.dec.decode(payload)
        except BadMessage as e:
            self._events(self.safety.reject(str(e), now))
            self._write_pump(0.0)
            return
        ok, evs = self.safety.check_seq(msg.seq, self.k, now)  # an old or future seq is no fresh command
        self._events(evs)
        if not ok:
            return
        self._events(self.safety.command(msg.u, now))
        u, evs = self.safety.output(now, *getattr(self, "h", (0.0, 0.0)))
        self._events(evs)
        self._write_pump(u, self.t_rx if msg.seq == self.k else None)

    def end(self, wall_s: float):
        """The ``run.end`` event (as the sim plant's): samples, wall time, serial round trip.
        From here on the pump stays at 0 V whatever pump commands still arrive."""
        self.ended = True
        self.safe()
        c = self.link.parser.counters()
        data = {"samples": self.n_last, "sim_s": self.n_last * self.ts_s, "wall_s": wall_s,
                **self.safety.counters(), **c._asdict(), **self.latency_ms()}
        self.agent.event("run.end", f"rig run finished at sample {self.k} ({wall_s:.1f} s wall)",
                         seq=self.k, t=self.k * self.ts_s, data=data)

    def latency_ms(self) -> dict[str, float]:
        """Sample frame received -> pump frame written, p50/p99 in ms (as the plant's latency_*)."""
        return {f"latency_{q}_ms": v * 1e3 for q, v in percentiles(self.lat).items()}

    def stats(self, final: bool = False):
        c = self.link.parser.counters()
        data = {**c._asdict(), **self.safety.counters(), "samples": self.k + 1}
        data.update(self.latency_ms())
        self.agent.event("serial.stats", f"serial link{' (final)' if final else ''}: {data}",
                         seq=max(self.k, 0), t=max(self.k, 0) * self.ts_s, data=data)


def fw_version(fw: int) -> str:
    """The hello's ``fw`` (major*10000 + minor*100 + patch) as "major.minor.patch"."""
    return f"{fw // 10000}.{fw // 100 % 100}.{fw % 100}"
