"""The rig bridge (``twotank agent rig``): the real rig over serial, on the bus as the sim plant is.

It opens the board's port (pyserial), speaks deploy/arduino/PROTOCOL.md, converts each board sample
to levels with the calibration (:mod:`agents.rig.calibration`) and publishes ``levels`` with the
sim plant's messages and keys; it writes the ``pump`` commands with the sim plant's safety
(:mod:`agents.plant.safety`: clamp, NaN, watchdog, controller token, overflow interlock).

The board is the clock: one ``levels`` per board sample, ``seq`` = board seq re-based so the run
starts at 0, ``t`` = seq·Ts. The cable may go: the bridge publishes ``serial.lost``, the pump is
off (the board's watchdog stops it; the bridge's safety holds 0 when the board comes back), it
retries every ``reconnect_s`` and resumes with ``serial.connected``; experiment time keeps running
(re-anchored on the wall clock if the board rebooted). Corrupted, truncated, out-of-order frames
are dropped and counted (``serial.stats`` events), never acted on.

Modules: :mod:`agents.rig.config` (rig file, deploy table), :mod:`agents.rig.link` (the serial
link: a reader thread owns the port's lifecycle — open, handshake, read, reconnect — and hands
frames to the agent's inbox), :mod:`agents.rig.bridge` (samples → levels, pump → safety → frames,
on the agent's thread), and this shell (declarations, the wait for the rig's agents, the loop).
"""

from __future__ import annotations

import time

from agents.core.config import ConfigError
from agents.plant.presence import Presence
from agents.rig import protocol as proto
from agents.rig.bridge import Bridge
from agents.rig.config import RigConfig, load_rig_file
from agents.rig.link import Link
from agents.runtime.registry import AgentKind
from twotank_msgs.keys import Stream


def _wait_for(agent, names: list[str], timeout_s: float) -> bool:
    """Wait until every named agent's token is up (tokens arrive as inbox items)."""
    missing = set(names)
    deadline = time.monotonic() + timeout_s
    held = []
    while missing and not agent.stopping and time.monotonic() < deadline:
        item = agent.inbox.get(timeout=0.1)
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


def body(agent) -> None:
    cfg: RigConfig = agent.config
    rf = load_rig_file(cfg, agent.loaded.path)
    bridge = Bridge(agent, rf)
    ctl = agent.loaded.find_kind(agent.rig, "controller")
    others = [a.name for a in agent.loaded.rig_agents(agent.rig) if a.name != agent.name]
    wait = cfg.wait_for if cfg.wait_for is not None else others
    wait = list(dict.fromkeys(wait + list(agent.args.wait_for)))
    agent.subscribe(Stream.PUMP)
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
    next_stats = time.monotonic() + rf.stats_period_s
    t_start, done = time.monotonic(), False  # done: the run's last sample is out; idle, pump 0
    try:
        while not agent.stopping:
            item = agent.inbox.get(timeout=0.05)
            now = time.monotonic()
            if item is not None:
                tag, a, b = item
                if tag == "serial":
                    if type(a) is proto.Sample:
                        if bridge.k >= 0 and not presence.started:
                            presence.start()
                        if not bridge.on_sample(a, b) and not done:
                            done = True
                            bridge.end(time.monotonic() - t_start)
                    elif type(a) is proto.Hello:
                        bridge.on_hello(a, b)
                elif tag == "serial_lost":
                    agent.event("serial.lost", f"serial link to {rf.port} lost ({a}): pump off, retrying",
                                severity="error", seq=max(bridge.k, 0), t=max(bridge.k, 0) * bridge.ts_s,
                                data={"port": rf.port})
                elif tag == Stream.PUMP.value:
                    bridge.on_pump(a, now)
                elif tag == "alive":
                    ev = presence.change(a, bool(b))
                    if ev is not None:
                        bridge._events([ev])
                    if ctl is not None and a == ctl.name:
                        bridge._events(bridge.safety.controller_alive(bool(b), now))
                        if not b:
                            bridge._write_pump(0.0)
            new = agent.take_params(max(bridge.k, 0), max(bridge.k, 0) * bridge.ts_s)
            if new is not None:
                bridge.cal = new
            if now >= next_stats:
                next_stats += rf.stats_period_s
                bridge.stats()
    finally:
        bridge._write_pump(0.0)
        bridge.stats(final=True)
        link.close()


AGENT = AgentKind("rig", RigConfig, body, clock=True, critical=True)
