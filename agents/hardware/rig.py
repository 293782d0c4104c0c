"""The rig bridge (``twotank agent rig``): the real rig over serial, on the bus as the sim plant is —
the same plant-side shell (:mod:`agents.shells.plantside`: safety, watchdog, presence, the waits for
the launcher, the rig's agents and the other rigs' recorders, events with the counters, the
``[safety]`` parameters, ``run.end``) over the serial board (:class:`agents.hardware.bridge.SerialBoard`).

It opens the board's port (pyserial), speaks deploy/arduino/PROTOCOL.md, converts each board sample
to levels with the calibration (:mod:`agents.hardware.calibration`; a run-time parameter, ``h1`` /
``h2``, beside the safety limits) and publishes ``levels`` with the sim plant's messages and keys;
it writes the ``pump`` commands the safety kernel lets through.

The board is the clock: one ``levels`` per board sample, ``seq`` = board seq re-based so the run
starts at 0, ``t`` = seq·Ts. The cable may go: the bridge publishes ``serial.lost``, the pump is
off (the board's watchdog stops it; the bridge's safety holds 0 when the board comes back), it
retries every ``reconnect_s`` and resumes with ``serial.connected``; experiment time keeps running
(re-anchored on the wall clock if the board rebooted). Corrupted, truncated, out-of-order frames
are dropped and counted (``serial.stats`` events), never acted on.

Protocol v2 boards drive digital outputs (tank 1's outlet valve, the inflow into tank 2): the
bridge subscribes ``disturbance`` when the rig file lists ``outputs`` and applies the disturbances
those outputs can make (events ``output.on`` / ``output.off`` when the board confirms them); the
others, and all of them on a v1 board (event ``outputs.unavailable``), stay the operator's.
``serial.connected`` carries the board's hello: ``data.fw`` / ``data.fw_version`` (the firmware's
version), ``data.proto``, ``data.outputs`` (the outputs applied, comma-separated).

Modules: :mod:`agents.hardware.config` (rig file, deploy table), :mod:`agents.hardware.link` (the serial
link: a reader thread owns the port's lifecycle — open, handshake, read, reconnect — and hands
frames to the agent's inbox), :mod:`agents.hardware.bridge` (the backend: frames → samples, the
safety's voltage → frames, on the agent's thread), and this module (the kind: the shared shell
over that backend).
"""

from __future__ import annotations

from agents.bus.registry import AgentKind
from agents.hardware.bridge import SerialBoard
from agents.hardware.config import RigConfig, load_rig_file
from agents.shells.plantside import PlantSide


def body(agent) -> None:
    rf = load_rig_file(agent.config, agent.loaded.path)
    PlantSide(agent, SerialBoard(agent, rf)).serve()


AGENT = AgentKind("rig", RigConfig, body, clock=True, critical=True)
