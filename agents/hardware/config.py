"""The rig's configuration: the rig file (``deploy/rig/*.toml``: port, link, calibration, and the
emulated rig behind it) and the rig bridge's table in a deploy file. Pure data and loading: the
bridge (:mod:`agents.hardware.bridge`), the emulator (:mod:`agents.hardware.emulator`) and
``twotank calibrate`` read it; it imports neither of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import msgspec
from msgspec import Meta

from agents.core.config import ConfigError, FileRef, decode, read_toml_ref
from agents.core.limits import PUMP_MAX_V
from agents.kernels.plant.model import PlantParams
from agents.hardware import protocol as proto
from agents.hardware.calibration import A1_CM_PER_V, A2_CM_PER_V, Calibration

_Cfg = dict(frozen=True, forbid_unknown_fields=True)


def check_plant_overrides(plant: dict[str, float]) -> None:
    """ValueError naming an unknown PlantParams field or a bad value among an emulated rig's
    ``plant`` overrides."""
    unknown = set(plant) - set(PlantParams.__struct_fields__)
    if unknown:
        raise ValueError(f"plant: unknown field(s) {sorted(unknown)}; known: {', '.join(PlantParams.__struct_fields__)}")
    if plant:
        msgspec.structs.replace(PlantParams(), **plant)  # a bad value fails here, named


class SensorSim(msgspec.Struct, **_Cfg):
    """One emulated sensor: V = h / gain_cm_per_v + offset_v + N(0, noise_v²), then the ADC."""

    gain_cm_per_v: Annotated[float, Meta(gt=0.0, le=1000.0)]
    offset_v: Annotated[float, Meta(ge=-5.0, le=5.0)] = 0.0
    noise_v: Annotated[float, Meta(ge=0.0, le=5.0)] = 0.002


class EmulatorConfig(msgspec.Struct, **_Cfg):
    """The emulated rig.

    period_ms, watchdog_ms: the board's settings at boot (the host may change them by frames).
    adc_bits: ADC resolution (10 on a Mega; 24 makes quantisation negligible); vref_v its reference.
    h1, h2: the two sensors (true gain, offset, noise). seed: of the noise.
    pump_dead_zone_v: below this voltage the pump does not move water.
    pump_max_v: the pump voltage at 100 % duty.
    plant: PlantParams fields overriding the scenario's plant (model mismatch: the real rig is not
      its model), e.g. ``{Kp_scale = 0.9, s1_scale = 1.05}``.
    reset_on_replug: the board reboots when plugged back (a Mega with auto-reset: seq restarts at 0).
    fw: firmware version reported in the hello (major*10000 + minor*100 + patch).
    proto: the protocol version the board speaks: 2 (digital outputs: tank 1's outlet valve, the
      inflow into tank 2) or 1 (an older board without them).
    inflow2_cm3_s: the rate of the auxiliary inflow into tank 2 when its output is on, cm³/s (None:
      the scenario's pour rate, its first inflow's).
    control: a FIFO the emulator creates at this path and reads commands from (``level 1 12.5``:
      tank 1 at 12.5 cm; see :mod:`agents.hardware.emulator`); "" = none.
    """

    period_ms: Annotated[int, Meta(ge=proto.PERIOD_MS[0], le=proto.PERIOD_MS[1])] = 100
    watchdog_ms: Annotated[int, Meta(ge=proto.WATCHDOG_MS[0], le=proto.WATCHDOG_MS[1])] = 500
    adc_bits: Annotated[int, Meta(ge=8, le=24)] = 10
    vref_v: Annotated[float, Meta(gt=0.0, le=10.0)] = 5.0
    h1: SensorSim = SensorSim(A1_CM_PER_V)
    h2: SensorSim = SensorSim(A2_CM_PER_V)
    seed: int = 0
    pump_dead_zone_v: Annotated[float, Meta(ge=0.0, le=PUMP_MAX_V)] = 0.5
    pump_max_v: Annotated[float, Meta(gt=0.0, le=48.0)] = PUMP_MAX_V
    plant: dict[str, float] = {}
    reset_on_replug: bool = False
    fw: Annotated[int, Meta(ge=0, le=999999)] = 10100
    proto: Literal[1, 2] = 2
    inflow2_cm3_s: Annotated[float, Meta(ge=0.0, le=1000.0)] | None = None
    control: str = ""

    def __post_init__(self):
        check_plant_overrides(self.plant)


class BoardSimConfig(msgspec.Struct, **_Cfg):
    """The simulated board (the ``[boardsim]`` table of a rig file).

    firmware: the firmware's .elf ("" = build deploy/arduino/build.sh into the build cache, again
      whenever the sketch is newer). harness: the simulator binary ("" = build
      deploy/arduino/build-boardsim.sh likewise). mcu, freq_hz, avcc_v: the MCU, its clock and its
      analog supply (the ADC reference of the Mega: 5 V). pump_max_v: the pump voltage at 100 %
      duty (the motor driver's supply). pump_dead_zone_v: below it the pump moves no water.
      noise_v: rms noise on each sensor voltage (seeded by ``seed``). plant: PlantParams fields
      overriding the scenario's plant (model mismatch). tick_ms: how often (board time) the plant
      is advanced and the ADC inputs updated. speed: simulated seconds per wall second (1 =
      realtime, as a rig is; 0 = as fast as the host allows). reset_on_replug: the MCU reboots when
      the cable is plugged back (a USB-powered Mega). inflow2_cm3_s: the auxiliary inflow into
      tank 2 when the firmware's pin 23 is high, cm³/s (None: the scenario's pour rate).
    """

    firmware: str = ""
    harness: str = ""
    mcu: str = "atmega2560"
    freq_hz: Annotated[int, Meta(ge=1_000_000, le=32_000_000, multiple_of=1_000_000)] = 16_000_000
    avcc_v: Annotated[float, Meta(ge=1.0, le=6.0)] = 5.0
    pump_max_v: Annotated[float, Meta(gt=0.0, le=48.0)] = 12.0
    pump_dead_zone_v: Annotated[float, Meta(ge=0.0, le=12.0)] = 0.0
    noise_v: Annotated[float, Meta(ge=0.0, le=5.0)] = 0.0
    seed: int = 0
    plant: dict[str, float] = {}
    tick_ms: Annotated[float, Meta(ge=0.1, le=100.0)] = 10.0
    speed: Annotated[float, Meta(ge=0.0, le=100.0)] = 1.0
    reset_on_replug: bool = True
    inflow2_cm3_s: Annotated[float, Meta(ge=0.0, le=1000.0)] | None = None

    def __post_init__(self):
        check_plant_overrides(self.plant)


class RigFile(msgspec.Struct, **_Cfg):
    """A rig file (deploy/rig/*.toml): one physical rig's port, link and calibration.

    port, baud: the board's serial port. calibration: gain/offset per sensor (``twotank calibrate``
    writes it). board_watchdog_ms: the board's pump watchdog, set at each connection.
    hello_timeout_s: wait for the board's hello after opening (a Mega with auto-reset boots in
    ~1.5 s). reconnect_s: retry period while the port is away. stats_period_s: how often the
    protocol counters are published (event ``serial.stats``).
    outputs: the digital outputs wired on this rig (protocol v2), whose disturbances the bridge
      applies: "outlet1_valve" (tank 1's outlet closed by a valve), "inflow2" (water into tank 2 by
      an auxiliary pump or valve); the rest are the operator's (:mod:`agents.hardware.outputs`).
    emulator: the emulated rig behind this file (``twotank emulate-rig --config``); ignored here.
    boardsim: the simulated board behind this file (``twotank emulate-rig --firmware``); ignored here.
    """

    port: str = "/dev/ttyACM0"
    baud: Annotated[int, Meta(ge=1200, le=4_000_000)] = 115200
    description: str = ""
    calibration: Calibration = Calibration()
    board_watchdog_ms: Annotated[int, Meta(ge=proto.WATCHDOG_MS[0], le=proto.WATCHDOG_MS[1])] = 500
    hello_timeout_s: Annotated[float, Meta(gt=0.0, le=60.0)] = 3.0
    reconnect_s: Annotated[float, Meta(gt=0.0, le=60.0)] = 0.5
    stats_period_s: Annotated[float, Meta(gt=0.0)] = 30.0
    outputs: list[Literal["outlet1_valve", "inflow2"]] = []
    emulator: EmulatorConfig | None = None
    boardsim: BoardSimConfig | None = None

    def __post_init__(self):
        if len(set(self.outputs)) != len(self.outputs):
            raise ValueError(f"outputs {self.outputs}: each output at most once")


class RigConfig(msgspec.Struct, **_Cfg):
    """The rig bridge's table in a deploy file (``kind = "rig"``).

    config: the rig file, relative to the deploy file ("" = defaults: /dev/ttyACM0, the paper's
      calibration). port: overrides the rig file's port. wait_for: agents of the rig whose
      liveliness the bridge waits for before sample 0 (None: every other agent of the rig).
    """

    kind: Literal["rig"] = "rig"
    config: str = ""
    port: str = ""
    wait_for: list[str] | None = None
    host: str = ""

    def referenced_files(self, deploy_path: str) -> tuple[FileRef, ...]:
        """The rig file this table names, as read and checked (its calibration in ``facts``: the
        manifest's), for the deploy loader; () without one."""
        path = rig_file_path(self.config, deploy_path)
        if path is None:
            return ()
        rf, ref = _read_rig_file(path)
        return (msgspec.structs.replace(ref, facts={"calibration": msgspec.to_builtins(rf.calibration)}),)


def _read_rig_file(path: str) -> tuple[RigFile, FileRef]:
    doc, ref = read_toml_ref(path, "rig file (calibration)")
    return decode(doc, RigFile, path), ref


def load_rig_file(cfg: RigConfig, deploy_path: str) -> RigFile:
    """The RigFile a bridge entry names (resolved relative to the deploy file), port override applied."""
    rf = RigFile()
    path = rig_file_path(cfg.config, deploy_path)
    if path is not None:
        rf = _read_rig_file(path)[0]
    if cfg.port:
        rf = msgspec.structs.replace(rf, port=cfg.port)
    return rf


def split_overrides(overrides: list[str], table: type[msgspec.Struct]) -> tuple[list[str], list[str]]:
    """(overrides of the ``table`` struct, scenario overrides): by whether the key's head is one of
    the struct's fields (``--set adc_bits=24`` vs ``--set initial.h1_cm=10``)."""
    mine, scen = [], []
    for item in overrides:
        head = item.partition("=")[0].strip().split(".")[0]
        (mine if head in table.__struct_fields__ else scen).append(item)
    return mine, scen


def rig_file_path(config: str, deploy_path: str) -> str | None:
    """The rig file a deploy entry's ``config`` names, relative to the deploy file (None: none)."""
    if not config:
        return None
    p = Path(config)
    return str(p if p.is_absolute() else Path(deploy_path).parent / p)


def board_link(link: str, port: str | None, who: str) -> str:
    """The path an emulated board links its pty at: the entry's ``link``, else the rig file's
    ``port``; ConfigError naming ``who`` when there is neither."""
    if not (link or port):
        raise ConfigError(f"{who}: no link path (give `link` or a rig file with a port)")
    return link or port


def rig_outputs(raw: dict, path: str) -> list[str]:
    """The ``outputs`` of a rig file's TOML document (validated as the bridge validates them)."""
    return decode({"outputs": raw.get("outputs", [])}, RigFile, path).outputs
