"""The controller agent: on ``levels`` k (and ``reference`` k) publishes ``pump`` k and its internals.

The law is any of :data:`agents.controller.LAWS`, named in the deploy file
(``[rigs.agents.controller] law = "ntsmc"``, optional ``gains`` table over the scenario's
``[controllers.<law>]`` table and the law's defaults). It is prepared with the controller's MODEL
of the plant (``scenario.model_params()``), which may differ from the true plant.

Sample-driven, in both time modes: levels k is answered as soon as reference k is known. The
scheduler publishes references a window ahead, so the answer is immediate (only sample 0 waits
for its reference). ``pump`` k goes out first (it is on the plant's critical path, sent
``express``), the ``controller`` internals after it.

Bumpless restart: a controller whose first sample is not 0 (restarted mid-run) initialises a law
with state (``LawSpec.bumpless``: ibc, pid) so that its first output is the plant's last valid
command (``Levels.u_cmd_last``), not the output of a zeroed integrator.

If reference k does not come within half of ``lockstep.timeout_s`` (realtime: half a sample period — the
scheduler publishes the first window when the agents are up and republishes its window when this
agent's token appears, so only a start-up race waits, briefly) the last known reference is held
and an event says so. Parameters (``twotank/<rig>/params/<agent>``): the law's
gains, validated by the law's own ``prepare``; a change applies from the next sample on and is
published as a ``param.set`` event stamped with that sample.
"""

from __future__ import annotations

import collections
import time
from typing import Any, Literal

import msgspec

from agents.controller import get as get_law, spec_of
from agents.plant.model import coefficients
from agents.runtime.agent import ALIVE, WAKE, Agent
from agents.runtime.registry import AgentKind
from twotank_msgs.codec import BadMessage, Decoder, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Controller, Pump


class ControllerAgentConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The controller: ``law`` by name (agents.controller.LAWS), ``gains`` overriding its defaults
    (the law's gains fields, checked by the law)."""

    kind: Literal["controller"] = "controller"
    law: str = "ntsmc"
    gains: dict[str, Any] = {}
    host: str = ""

    def law_gains(self, scenario):
        """(LawSpec, gains Struct): the scenario's gains of ``law`` (its ``[controllers.<law>]``
        table, else the law's defaults) with this table's ``gains`` applied; ValueError naming a
        bad law, field or value."""
        spec = get_law(self.law)
        base = msgspec.to_builtins(scenario.gains(self.law))
        try:
            gains = msgspec.convert({**base, **self.gains, "law": spec.name}, spec.gains)
        except msgspec.ValidationError as e:
            raise ValueError(f"gains: {e}") from None
        return spec_of(gains), gains  # h2_from = "observer": the law with the observer

    def check_deploy(self, scenario) -> None:
        """Fail at load time on a bad law or gains (the law's own prepare checks included)."""
        spec, gains = self.law_gains(scenario)
        spec.prepare(gains, coefficients(scenario.model_params()), scenario.ts_s)


def body(agent: Agent) -> None:
    cfg, scen = agent.config, agent.scenario
    spec, gains = cfg.law_gains(scen)
    model = coefficients(scen.model_params())
    ts = float(scen.ts_s)
    P = spec.prepare(gains, model, ts)
    agent.serve_params(gains, validate=lambda g: spec.prepare(g, model, ts))
    agent.subscribe(Stream.LEVELS)
    agent.subscribe(Stream.REFERENCE)
    pump_pub = agent.publisher(Stream.PUMP, express=True)
    ctrl_pub = agent.publisher(Stream.CONTROLLER)
    agent.ready()
    agent.log.info("law %s, gains %s", spec.name, gains)

    lockstep = agent.deploy.mode == "lockstep"
    # s: wait for reference k. Lockstep: half the plant's timeout, since the plant counts its own
    # from before levels k reached us; waiting the whole of it, the held-reference answer would
    # always come after the plant had given up on sample k and be discarded.
    timeout = 0.5 * agent.deploy.lockstep.timeout_s if lockstep else 0.5 * ts
    dec_lv, dec_ref = Decoder(Stream.LEVELS), Decoder(Stream.REFERENCE)
    refs: dict[int, object] = {}
    pending: collections.deque = collections.deque()  # (levels, arrival time)
    last_ref = None
    state = None
    bad = 0
    law_step, name, law = spec.step, agent.name, spec.name
    inbox_get = agent.inbox.get

    while not agent.stopping:
        wait = 0.5
        if pending:
            wait = max(0.0, pending[0][1] + timeout - time.monotonic())
        item = inbox_get(wait if wait > 0 else 0)
        if item is not None:
            tag, data = item[0], item[1]
            if tag == "levels":
                try:
                    pending.append((dec_lv.decode(data), time.monotonic()))
                except BadMessage as e:
                    bad += 1
                    agent.event("controller.bad_message", str(e), severity="warning")
            elif tag == "reference":
                try:
                    r = dec_ref.decode(data)
                    refs[r.seq] = r
                except BadMessage as e:
                    bad += 1
                    agent.event("controller.bad_message", str(e), severity="warning")
            elif tag in (ALIVE, WAKE):
                pass
        # Answer every pending sample whose reference is known (or whose wait is over).
        while pending:
            lv, arrived = pending[0]
            k = lv.seq
            ref = refs.pop(k, None)
            if ref is None:
                if time.monotonic() - arrived < timeout:
                    break  # wait for reference k
                if last_ref is None:
                    agent.event("controller.no_reference", f"no reference for sample {k}: sample skipped",
                                severity="warning", seq=k, t=lv.t)
                    pending.popleft()
                    continue
                agent.event("controller.no_reference", f"no reference for sample {k}: holding r = {last_ref.r} cm",
                            severity="warning", seq=k, t=lv.t)
                ref = last_ref
            pending.popleft()
            new = agent.take_params(k, lv.t)
            if new is not None:
                P = spec.prepare(new, model, ts)
            if state is None:
                state = spec.init(P, lv)
                if k > 0 and spec.bumpless is not None:  # started mid-run: take over where the pump was
                    state = spec.bumpless(P, lv, ref, lv.u_cmd_last)
                    agent.event("controller.bumpless", f"started at sample {k}: state set so that u = "
                                f"{lv.u_cmd_last:.3f} V (the plant's last valid command)", seq=k, t=lv.t,
                                data={"u_target_v": lv.u_cmd_last})
            u, state, internals = law_step(lv, ref, state, P)
            u = float(u)
            pump_pub.put(encode(Pump(t=lv.t, seq=k, u=u, source=name)))
            ctrl_pub.put(encode(Controller(t=lv.t, seq=k, law=law, u=u,
                                           internals={key: float(v) for key, v in internals.items()})))
            last_ref = ref
            if len(refs) > 100_000:  # references of samples the plant will never reach (a restart)
                for s in [s for s in refs if s < k]:
                    del refs[s]
    if bad:
        agent.log.warning("%d undecodable messages", bad)


AGENT = AgentKind("controller", ControllerAgentConfig, body, critical=True)
