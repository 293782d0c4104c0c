"""The messages on the bus: small tagged msgspec Structs, one per stream.

Units are those of the lab: cm, s, V, cm³/s. Every message carries ``t`` (experiment time, s) and
``seq`` (index of the plant sample it belongs to). Schema evolution follows msgspec's rules: a new
field gets a default and goes at the end, a field's type never changes, unknown fields are ignored
by receivers (wire messages do not forbid them, so an older agent reads a newer sender).
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from msgspec import Meta

#: Experiment time, s (sample time of the plant side: seq * Ts).
Time = Annotated[float, Meta(ge=0.0, le=1e9, description="experiment time, s")]
#: Index of the plant sample a message belongs to: 0..2**53 (an integer a float holds exactly;
#: at 1 kHz that is 285 000 years). Tightened after schema v1 (was ge=0 only): a seq beyond it can
#: only be garbage or an attack, and now fails to decode instead of reaching a plant's safety.
SEQ_MAX = 2**53
Seq = Annotated[int, Meta(ge=0, le=SEQ_MAX, description="plant sample index")]
#: A liquid level, cm. Physical: never negative; the tanks are ~30 cm high (bound is generous so a
#: miscalibrated sensor still decodes and is flagged by the receiver, not dropped).
Level = Annotated[float, Meta(ge=-10.0, le=200.0, description="liquid level, cm")]
#: A pump command, V. Finite and within ±100 V to decode at all (NaN and ±inf are rejected here);
#: the plant side then clamps it to the pump's 0..12 V.
Volts = Annotated[float, Meta(ge=-100.0, le=100.0, description="pump voltage, V")]
#: A finite number (rejects NaN and ±inf).
Finite = Annotated[float, Meta(ge=-1e12, le=1e12)]


class Message(msgspec.Struct, tag=True, kw_only=True, frozen=True):
    """Base of every bus message (tagged: the tag is the class name, field ``type``)."""

    t: Time
    seq: Seq


class Levels(Message):
    """A plant sample: tank levels measured at time ``t``.

    h1, h2: levels of tank 1 and tank 2, cm.
    u_applied: pump voltage the plant side actually applied over the interval that ended at this
      sample, V (after clamping and safety).
    overflow: a tank is at its brim (30 cm) and spilling.
    u_cmd_last: the last valid pump command the plant side accepted, V (clamped), kept through
      rejections and watchdog stops: what a restarted controller starts from (bumpless).
    """

    h1: Level
    h2: Level
    u_applied: Volts = 0.0
    overflow: bool = False
    # Added after schema v1 (optional, default: old receivers ignore it).
    u_cmd_last: Volts = 0.0


class Pump(Message):
    """A pump command answering plant sample ``seq``: voltage ``u`` (V) to hold until the next one."""

    u: Volts
    source: str = ""


class Reference(Message):
    """The reference for tank 1 at sample ``seq``: r (cm), r_dot (cm/s), r_ddot (cm/s²)."""

    r: Annotated[float, Meta(ge=0.0, le=100.0)]
    r_dot: Finite = 0.0
    r_ddot: Finite = 0.0


class Disturbance(Message):
    """Disturbances in force over the interval starting at sample ``seq``.

    q_in: external inflow into tank 2, cm³/s (water poured in; negative would be a leak).
    outlet1_scale: factor on tank 1's outlet area (1 nominal, 0 closed).
    """

    q_in: Annotated[float, Meta(ge=-1e4, le=1e4)] = 0.0
    outlet1_scale: Annotated[float, Meta(ge=0.0, le=100.0)] = 1.0


class Controller(Message):
    """The controller's internals at sample ``seq``: its law, command ``u`` (V) and named signals.

    r: the reference the command answers, cm (reference ``seq``): the one per-sample message that
      carries r at the plant's time. The scheduler publishes ``reference`` a window ahead, so a
      subscriber that joins mid-run (a monitor) holds only future references for up to that window.
    """

    law: str
    u: Volts
    internals: dict[str, float] = {}
    # Added after schema v1 (optional, default None: not sent by older controllers).
    r: Annotated[float, Meta(ge=0.0, le=100.0)] | None = None


class PlateauMetrics(msgspec.Struct, kw_only=True, frozen=True):
    """Figures of one plateau (constant segment) of the reference. Times in s, errors in %, V."""

    r_cm: float
    t_start_s: float
    t_end_s: float
    rise_time_s: float | None = None
    overshoot_pct: float | None = None
    steady_error_pct: float | None = None
    ramp_end_error_pct: float | None = None
    u_steady_v: float | None = None
    settling_time_s: float | None = None
    # Added after schema v1 (optional, defaults: old receivers ignore them).
    t_ramp_s: float | None = None  #: start of the ramp that leads to this plateau, s
    y_final_cm: float | None = None  #: y_∞ of eq. 48: mean h1 over the plateau's last 20 s, cm


class DisturbanceMetrics(msgspec.Struct, kw_only=True, frozen=True):
    """Figures of one disturbance: peak deviation of h1 from its pre-disturbance tracking (cm) and
    rejection time (s); see agents.kernels.metrics for the definitions."""

    kind: str
    t_start_s: float
    t_end_s: float
    peak_dev_cm: float | None = None
    rejection_time_s: float | None = None
    # Added after schema v1 (optional, defaults: old receivers ignore them).
    t_peak_s: float | None = None  #: time of the peak deviation, s
    band_cm: float | None = None  #: deviation band that counts as rejected, cm
    pre_error_cm: float | None = None  #: mean h1 - r over the 20 s before the start, cm
    peak_error_cm: float | None = None  #: max |h1 - r| from the start to the plateau's end, cm


class Metrics(Message):
    """Running (``final`` False) or final metrics of a run, in the units their names give."""

    final: bool = False
    iae_cm_s: float = 0.0
    ise_cm2_s: float = 0.0
    u_max_v: float | None = None
    u_min_v: float | None = None
    u_mean_v: float | None = None
    energy_v2_s: float = 0.0
    tv_u_v: float = 0.0
    time_above_29_s: float = 0.0
    error_pct: float | None = None
    plateaus: list[PlateauMetrics] = []
    disturbances: list[DisturbanceMetrics] = []
    # Added after schema v1 (optional, default: old receivers ignore it).
    n_samples: int = 0  #: samples the figures are computed over
    from_seq: int = 0  #: first sample the figures cover: 0 = the whole run, > 0 = partial (joined mid-run)


Severity = Literal["info", "warning", "error"]


class Event(Message):
    """Something that happened: a disturbance onset, a safety action, a parameter change, a fault.

    source: the agent that reports it; kind: a dotted name (``safety.nan``, ``watchdog.stale``,
    ``disturbance.start``, ``param.set``, ...); message: one human sentence; data: the figures.
    """

    source: str
    kind: str
    severity: Severity = "info"
    message: str = ""
    data: dict[str, float | int | str | bool] = {}


class Batch(msgspec.Struct, tag=True, kw_only=True, frozen=True):
    """Consecutive messages of one per-sample stream, in the order they were published: what a
    lock-step run puts on ``twotank/<rig>/batch/<stream>`` for the lab's observers (a few per
    hundred samples instead of one per sample). ``stream``: the stream's name (``levels``...);
    ``items``: each message exactly as it went alone on the stream's key (msgpack, decoded by the
    receiver with that stream's decoder, one by one, so a bad item costs only itself)."""

    stream: str
    items: list[msgspec.Raw] = []


#: Every message type, for decoders that accept any stream (recorder, replay).
AnyMessage = Levels | Pump | Reference | Disturbance | Controller | Metrics | Event
ALL_MESSAGES: tuple[type[Message], ...] = (Levels, Pump, Reference, Disturbance, Controller, Metrics, Event)
