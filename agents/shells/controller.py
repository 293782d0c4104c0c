"""The controller agent: on ``levels`` k (and ``reference`` k) publishes ``pump`` k and its internals.

The law is a registered one or a user's file, named in the deploy file
(``[rigs.agents.controller] law = "ntsmc"`` or ``law = { file = "my_pi.py" }``, relative to the
deploy file: absolute once loaded, so this process runs the file the deploy names), its optional
``gains`` table applied over the scenario's ``[controllers.<law>]`` table and the law's defaults.
A law file runs in this process only: every process of the run loads the deploy file, and its
loader reads a law file without running it (its SHA-256, its name, its gains' names); this agent
imports it — from the bytes its loader read — types its gains and prepares it
(:meth:`ControllerAgentConfig.check_law`) after its CPU and memory ``limits`` are set and before
its session opens, and exits 2 with one line naming the file, the field or the gain if that fails.
It is prepared with the controller's MODEL of the plant (``scenario.model_params()``), which may
differ from the true plant.

Sample-driven, in both time modes: levels k is answered as soon as reference k is known. The
scheduler publishes references a window ahead, so the answer is immediate (only sample 0 waits
for its reference). ``pump`` k goes out first (it is on the plant's critical path, sent
``express``), the ``controller`` internals after it.

A law that raises (its ``step``, ``init`` or ``bumpless``: a user's file as much as a built-in
law) is caught at the sample it raised at: the event ``controller.law_error`` (severity error,
the traceback's last line and where in the law, ``data``: law, seq, error) goes out, the full
traceback to the agent's log, and from then on no pump command is sent (the law's state is
undefined once it raised): the plant side's watchdog stops the pump within ``watchdog_periods``,
and ``twotank run`` ends the run with status ``law_error`` and its recordings.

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

from typing import Any, Literal

import msgspec

import traceback

from agents.kernels.laws import LawFile, label, resolve as resolve_law, spec_of
from agents.kernels.laws.base import error_line
from agents.kernels.plant.model import coefficients
from agents.bus.agent import Agent
from agents.core.limits import not_a_plant_sample
from agents.bus.registry import AgentKind
from twotank_msgs.codec import encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Controller, Levels, Pump, Reference


class ControllerAgentConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The controller: ``law``, a registered name or ``{ file = "...", attr = "..." }``
    (agents.kernels.laws); ``gains``: fields over the scenario's gains of that law (or
    ``{ file = "gains.toml" }``), typed into the law's gains struct when the deploy file loads."""

    kind: Literal["controller"] = "controller"
    law: str | LawFile = "ntsmc"
    gains: dict[str, Any] = {}
    host: str = ""

    @property
    def law_label(self) -> str:
        """The law as the deploy names it: its name, or its file's path."""
        return label(self.law)

    def law_gains(self, scenario):
        """(LawSpec, gains Struct) of this controller: its law and the rig's scenario's gains of it
        (this table's ``gains`` already applied there, at load). Runs a law file (imports it, types
        its gains): only where the law runs. ValueError (ConfigError) naming a bad law or gain."""
        gains = scenario.gains(resolve_law(self.law))
        return spec_of(gains), gains  # h2_from = "observer": the law with the observer

    def check_deploy(self, scenario) -> None:
        """Fail at load time, in every process that loads the deploy file, on a bad registered law
        or its gains (the law's own prepare checks included). A law file is read there, not run
        (its name, its gains' names: agents.bus.deploy): it is checked by :meth:`check_law` where
        it runs."""
        if not isinstance(self.law, LawFile):
            self.check_law(scenario)

    def check_law(self, scenario) -> None:
        """Where the law runs (this agent's process, before its session opens; the agent runtime
        calls it): the law imported (a law file: for the first time), its gains typed and prepared.
        ValueError (ConfigError) naming the file, the field or the gain."""
        spec, gains = self.law_gains(scenario)
        spec.prepare(gains, coefficients(scenario.model_params()), scenario.ts_s)


class LawShell:
    """The law on the bus: its prepared parameters, its state, its publishers."""

    def __init__(self, agent: Agent):
        cfg, scen = agent.config, agent.scenario
        self.agent = agent
        self.spec, gains = cfg.law_gains(scen)
        self.model, self.ts = coefficients(scen.model_params()), float(scen.ts_s)
        self.P = self.spec.prepare(gains, self.model, self.ts)
        agent.serve_params(gains, validate=lambda g: self.spec.prepare(g, self.model, self.ts), on_set=self.on_gains)
        self.gains = gains
        self.state = None
        self.last_ref = None
        self.failed = False  # the law raised: no command is sent any more
        self._step, self._name, self._law = self.spec.step, agent.name, self.spec.name
        self._pump = self._ctrl = None

    def on_gains(self, gains) -> None:
        """On a parameter set (the law's gains, validated by its prepare): the law prepared anew."""
        self.P = self.spec.prepare(gains, self.model, self.ts)

    def declare_publishers(self) -> None:
        self._pump = self.agent.publisher(Stream.PUMP, express=True)  # on the plant's critical path
        self._ctrl = self.agent.publisher(Stream.CONTROLLER)

    def answer(self, lv: Levels, ref: Reference) -> None:
        """Levels k with reference k: a parameter set queued applies from here, the law steps,
        ``pump`` k goes out (first), then the ``controller`` internals. A law that raises: no
        command, now or later (:meth:`law_error`)."""
        k = lv.seq
        self.agent.take_params(k, lv.t)  # a set queued applies from this sample on (on_gains)
        if self.failed:
            return
        try:
            if self.state is None:
                self.start(lv, ref)
            u, state, internals = self._step(lv, ref, self.state, self.P)
            u = float(u)
            internals = {key: float(v) for key, v in internals.items()}
        except Exception as e:  # noqa: BLE001 (the law's code, a user's file: whatever it raises)
            self.law_error(lv, e)
            return
        self.state = state
        self._pump.put(encode(Pump(t=lv.t, seq=k, u=u, source=self._name)))
        self._ctrl.put(encode(Controller(t=lv.t, seq=k, law=self._law, u=u, r=ref.r, internals=internals)))
        self.last_ref = ref

    def law_error(self, lv: Levels, e: Exception) -> None:
        """The law raised at sample ``lv``: the event, the traceback in the log; no command from now on."""
        self.failed = True
        line = error_line(e)
        self.agent.log.error("law %s raised at sample %d:\n%s", self._law, lv.seq, "".join(traceback.format_exception(e)))
        self.agent.event("controller.law_error", f"law {self._law} raised at sample {lv.seq} (t = {lv.t:g} s): {line}; "
                         f"no pump command from now on (the plant side's watchdog stops the pump)", severity="error",
                         seq=lv.seq, t=lv.t, data={"law": self._law, "seq": lv.seq, "error": line})

    def start(self, lv: Levels, ref: Reference) -> None:
        """The law's state at the first sample answered; started mid-run (k > 0), a law with
        ``bumpless`` takes over where the pump was (``Levels.u_cmd_last``)."""
        spec, k = self.spec, lv.seq
        self.state = spec.init(self.P, lv)
        if k > 0 and spec.bumpless is not None:
            self.state = spec.bumpless(self.P, lv, ref, lv.u_cmd_last)
            self.agent.event("controller.bumpless", f"started at sample {k}: state set so that u = "
                             f"{lv.u_cmd_last:.3f} V (the plant's last valid command)", seq=k, t=lv.t,
                             data={"u_target_v": lv.u_cmd_last})

    def no_reference(self, lv: Levels, _found: tuple) -> tuple | None:
        """Reference k did not come in time: hold the last one (or skip sample k if none yet)."""
        k = lv.seq
        if self.last_ref is None:
            self.agent.event("controller.no_reference", f"no reference for sample {k}: sample skipped",
                             severity="warning", seq=k, t=lv.t)
            return None
        self.agent.event("controller.no_reference", f"no reference for sample {k}: holding r = {self.last_ref.r} cm",
                         severity="warning", seq=k, t=lv.t)
        return (self.last_ref,)


def body(agent: Agent) -> None:
    law = LawShell(agent)
    # s: wait for reference k. Lockstep: half the plant's timeout, since the plant counts its own
    # from before levels k reached us; waiting the whole of it, the held-reference answer would
    # always come after the plant had given up on sample k and be discarded.
    wait_s = 0.5 * (agent.deploy.lockstep.timeout_s if agent.deploy.mode == "lockstep" else law.ts)
    n, ts = agent.scenario.n_samples, law.ts
    # a levels that cannot be the plant's is never answered nor waited for (a stranger's flood of them
    # held the answers to the plant's own samples back until its watchdog tripped)
    agent.on_pair(Stream.LEVELS, Stream.REFERENCE, law.answer, wait_s=wait_s, on_missing=law.no_reference,
                  check=lambda lv: not_a_plant_sample(lv.seq, lv.t, lv.u_applied, n, ts))
    law.declare_publishers()
    agent.ready()
    agent.log.info("law %s, gains %s", law.spec.name, law.gains)
    agent.serve()
    if agent.bad_messages:
        agent.log.warning("%d undecodable messages", agent.bad_messages)


AGENT = AgentKind("controller", ControllerAgentConfig, body, critical=True, publishes=("pump", "controller"))
