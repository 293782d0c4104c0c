"""The rig bridge (``twotank agent rig``): the real rig over serial, on the bus as the sim plant is.

It opens the board's port (pyserial), speaks deploy/arduino/PROTOCOL.md, converts each board sample
to levels with the calibration (:mod:`agents.hardware.calibration`) and publishes ``levels`` with the
sim plant's messages and keys; it writes the ``pump`` commands with the sim plant's safety
(:mod:`agents.kernels.plant.safety`: clamp, NaN, watchdog, controller token, overflow interlock).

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
frames to the agent's inbox), :mod:`agents.hardware.bridge` (samples → levels, pump → safety → frames,
on the agent's thread), and this shell (declarations, the wait for the rig's agents, the loop).
"""

from __future__ import annotations

import time

from agents.core.config import ConfigError
from agents.kernels.plant.presence import Presence
from agents.hardware import protocol as proto
from agents.hardware.bridge import Bridge
from agents.hardware.config import RigConfig, RigFile, load_rig_file
from agents.hardware.link import Link
from agents.bus.lifecycle import LAUNCHER
from agents.bus.registry import AgentKind
from twotank_msgs.keys import Stream


def _wait_for(agent, names: list[str], timeout_s: float) -> bool:
    """Wait until every named agent's token is up (tokens arrive as inbox items)."""
    missing = set(names)
    deadline = time.monotonic() + timeout_s
    held = []
    while missing and not agent.stopping and time.monotonic() < deadline:
        item = agent.inbox.get(timeout=0.1)
        if not agent.held and LAUNCHER in missing:  # a lab's next run: its launcher, whenever it comes
            deadline = time.monotonic() + timeout_s
        if item is None:
            continue
        if item[0] == "alive" and item[2]:
            missing.discard(item[1])
        elif item[0] == "alive":
            missing.add(item[1])
        held.append(item)
    for item in held:  # the body sees the liveliness items too (the controller's state)
        if item[0] == "alive":
            agent.inbox.put(item)
    return not missing


class _Shell:
    """What the bridge's loop does with each inbox item (serial frames, a lost link, pump and
    disturbance messages, liveliness); the run ends after the board's last sample (``done``)."""

    def __init__(self, agent, bridge: Bridge, rf: RigFile, presence: Presence, ctl_name: str | None):
        self.agent, self.bridge, self.rf, self.presence, self.ctl = agent, bridge, rf, presence, ctl_name
        self.t_start = time.monotonic()
        self.done = False  # the run's last sample is out; idle, pump 0

    def on_item(self, item, now: float) -> None:
        tag, a, b = item
        bridge = self.bridge
        if tag == "serial" and type(a) is proto.Sample:
            if bridge.k >= 0 and not self.presence.started:
                self.presence.start()
            if not bridge.on_sample(a, b) and not self.done:
                self.done = True
                bridge.end(time.monotonic() - self.t_start)
        elif tag == "serial" and type(a) is proto.Hello:
            bridge.on_hello(a, b)
        elif tag == "serial_lost":
            k = max(bridge.k, 0)
            self.agent.event("serial.lost", f"serial link to {self.rf.port} lost ({a}): pump off, retrying",
                             severity="error", seq=k, t=k * bridge.ts_s, data={"port": self.rf.port})
        elif tag == Stream.PUMP.value:
            bridge.on_pump(a, now)
        elif tag == Stream.DISTURBANCE.value:
            bridge.on_disturbance(a)
        elif tag == "alive":
            self.on_alive(a, bool(b), now)

    def on_alive(self, name: str, up: bool, now: float) -> None:
        ev = self.presence.change(name, up)
        if ev is not None:
            self.bridge._events([ev])
        if name == self.ctl:
            self.bridge._events(self.bridge.safety.controller_alive(up, now))
            if not up:
                self.bridge._write_pump(0.0)


def body(agent) -> None:
    cfg: RigConfig = agent.config
    rf = load_rig_file(cfg, agent.loaded.path)
    bridge = Bridge(agent, rf)
    ctl = agent.loaded.find_kind(agent.rig, "controller")
    others = [a.name for a in agent.loaded.rig_agents(agent.rig) if a.name != agent.name]
    wait = cfg.wait_for if cfg.wait_for is not None else others
    wait = list(dict.fromkeys(wait + list(agent.args.wait_for)))
    agent.subscribe(Stream.PUMP)
    if rf.outputs:  # the disturbances this rig can apply by its outputs (protocol v2)
        agent.subscribe(Stream.DISTURBANCE)
    presence = Presence(others)  # every agent of the rig: agent.lost / agent.up
    for n in set(wait) | set(others):
        agent.watch(n)
    agent.serve_params(rf.calibration)
    agent.ready()
    agent.log.info("waiting for %s", ", ".join(wait) or "nobody")
    if not _wait_for(agent, wait, agent.deploy.lockstep.start_timeout_s):
        if agent.stopping:
            return
        raise ConfigError(f"agents {wait} not all up within {agent.deploy.lockstep.start_timeout_s} s")
    link = Link(rf, bridge.period_ms, agent.inbox.put, agent.log)
    bridge.link = link
    link.start()
    shell = _Shell(agent, bridge, rf, presence, ctl.name if ctl is not None else None)
    next_stats = time.monotonic() + rf.stats_period_s
    try:
        while not agent.stopping:
            item = agent.inbox.get(timeout=0.05)
            now = time.monotonic()
            if item is not None:
                shell.on_item(item, now)
            new = agent.take_params(max(bridge.k, 0), max(bridge.k, 0) * bridge.ts_s)
            if new is not None:
                bridge.cal = new
            if now >= next_stats:
                next_stats += rf.stats_period_s
                bridge.stats()
    finally:
        bridge.safe()
        agent.log.info("pump 0 V and every output safe%s", f" ({agent.ended})" if agent.ended else "")
        bridge.stats(final=True)
        link.close()


AGENT = AgentKind("rig", RigConfig, body, clock=True, critical=True)
