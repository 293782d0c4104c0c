"""Deploy files (``deploy/*.toml``): which agents run, on which rig, how they reach each other.

A deploy file names a scenario (``deploy/scenarios``), the time mode (``lockstep`` or
``realtime``), the Zenoh layout (client mode around a router by default), the safety limits of
the plant side, and one ``[[rigs]]`` entry per rig with its agents::

    scenario = "paper-nominal"
    mode = "lockstep"

    [[rigs]]
    name = "nominal"
    [rigs.agents.plant]
    kind = "plant"
    [rigs.agents.controller]
    kind = "controller"
    law = "ntsmc"

Every table is decoded by :mod:`agents.runtime.config` into Structs with
``forbid_unknown_fields``, so a misspelled field fails before anything starts, naming the file and
the field. Each agent table is decoded with the config type its ``kind`` registers in
:data:`AGENT_CONFIGS` (a new agent kind adds one line there and one Struct in its module).

``--set KEY=VALUE`` overrides (launcher and agents get the same list): a KEY whose first part is
a field of :class:`Deploy` changes the deploy file (``mode=realtime``,
``rigs.0.agents.controller.gains.L=2``); any other KEY changes the scenario
(``duration_s=20``), exactly as ``twotank simulate --set`` does.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
from msgspec import Meta

from agents.runtime.config import ConfigError, apply_overrides, decode, include_file, read_toml
from twotank_msgs.keys import check_name

_Cfg = dict(frozen=True, forbid_unknown_fields=True)

Endpoint = Annotated[str, Meta(pattern=r"^[a-z0-9]+/.+$", description="a Zenoh endpoint, e.g. tcp/127.0.0.1:7447")]


class ZenohConfig(msgspec.Struct, **_Cfg):
    """How every agent opens its Zenoh session.

    mode: ``client`` (every agent talks to the router; the default and what a lab uses) or ``peer``
      (direct links between the agents: the launcher gives each agent a listen port on 127.0.0.1
      and the list of the others; faster, for benchmarks on one host).
    connect: endpoints the agents connect to. Empty: the router the launcher starts.
    user, password: credentials for a router with usrpwd authentication (both or neither).
    connect_timeout_ms: how long a client waits for its router at start (-1: forever, so an agent
      started before the router waits for it; the systemd units rely on this).
    credentials: a credentials file written by ``twotank secrets init`` (``user``/``password``,
      mode 0600), so no password sits in the deploy file. ``{kind}`` and ``{name}`` are replaced by
      the agent's kind and name: ``"secrets/zenoh/{kind}.toml"`` gives each agent its role's file
      (the launcher and ``twotank param`` use kind ``operator``). Relative paths: the working
      directory. Exclusive with user/password.
    tls_ca: the lab CA (``root_ca_certificate``) to trust the router's certificate (tls/ endpoints).
    tls_cert, tls_key: this host's certificate and key for mutual TLS (``enable_mtls``); both or
      neither; ``{kind}``/``{name}`` replaced as above.
    cpu_placement: pin the processes of a step's critical path (router, plant or rig bridge,
      controller, emulator) to one core and the listeners to the others
      (:func:`agents.runtime.session.place_threads`): on a one-host lab a cross-core wake-up per hop
      costs more than the work. Turn it off when the machine is shared with other busy work.
    """

    mode: Literal["client", "peer"] = "client"
    connect: list[Endpoint] = []
    user: str = ""
    password: str = ""
    connect_timeout_ms: int = -1
    credentials: str = ""
    tls_ca: str = ""
    tls_cert: str = ""
    tls_key: str = ""
    cpu_placement: bool = True

    def __post_init__(self):
        if bool(self.user) != bool(self.password):
            raise ValueError("zenoh.user and zenoh.password go together: give both or neither")
        if self.credentials and self.user:
            raise ValueError("zenoh.credentials and zenoh.user/password exclude each other: give one")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("zenoh.tls_cert and zenoh.tls_key go together: give both or neither")


class RouterConfig(msgspec.Struct, **_Cfg):
    """The router the launcher starts (``start`` false: use the one at ``zenoh.connect``).

    listen: endpoints the router listens on; port 0 means a free port picked by the launcher.
    config: a Zenoh JSON5 config file for the router (relative to the deploy file), e.g. with
      usrpwd authentication and access control (``deploy/zenoh/``); ``listen`` still applies.
    """

    start: bool = True
    listen: list[Endpoint] = msgspec.field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    config: str = ""


class LockstepConfig(msgspec.Struct, **_Cfg):
    """Lock-step timing (simulation only).

    timeout_s: wall time an agent waits for the inputs of one sample before it acts without them
      (the plant: pump 0 + an event; never hangs).
    window: samples of reference and disturbance the scheduler publishes ahead of the plant.
    start_timeout_s: wall time the plant waits for the agents of its rig to be up before sample 0.
    """

    timeout_s: Annotated[float, Meta(gt=0.0, le=3600.0)] = 2.0
    window: Annotated[int, Meta(ge=2, le=100000)] = 200
    start_timeout_s: Annotated[float, Meta(gt=0.0, le=3600.0)] = 60.0


class SafetyLimits(msgspec.Struct, **_Cfg):
    """The plant side's safety rules (see :mod:`agents.plant.safety`).

    u_min_v, u_max_v: the pump's range, V (commands are clamped into it).
    overflow_cm: interlock level: above it (either tank) the pump is held at 0 ...
    overflow_release_cm: ... until both tanks are back below this level, cm.
    watchdog_periods: no fresh pump command for this many sample periods → pump 0.
    """

    # Bounds a safety rule may not leave: the pump is rated 12 V; the tanks are about 30 cm
    # tall (load_deploy also checks overflow_cm against each rig's h_max_cm, or the interlock
    # could never fire); a watchdog of more than 100 periods is no watchdog.
    u_min_v: Annotated[float, Meta(ge=0.0, le=12.0)] = 0.0
    u_max_v: Annotated[float, Meta(gt=0.0, le=12.0)] = 12.0
    overflow_cm: Annotated[float, Meta(gt=0.0, le=30.0)] = 29.0
    overflow_release_cm: Annotated[float, Meta(gt=0.0, le=30.0)] = 28.0
    watchdog_periods: Annotated[float, Meta(gt=0.0, le=100.0)] = 3.0

    def __post_init__(self):
        if not self.u_min_v < self.u_max_v:
            raise ValueError(f"safety: u_min_v ({self.u_min_v}) must be < u_max_v ({self.u_max_v})")
        if not self.overflow_release_cm <= self.overflow_cm:
            raise ValueError(f"safety: overflow_release_cm ({self.overflow_release_cm}) must be <= "
                             f"overflow_cm ({self.overflow_cm})")


# --- per-kind agent configs (the table under rigs.agents.<name>) ------------------------------


class PlantAgentConfig(msgspec.Struct, **_Cfg):
    """The sim plant. wait_for: agents of the rig to wait for (by liveliness) before sample 0
    (None: every other agent of the rig in the deploy file)."""

    kind: Literal["plant"] = "plant"
    wait_for: list[str] | None = None
    host: str = ""  #: informative: the host it runs on in a lab layout


class ControllerAgentConfig(msgspec.Struct, **_Cfg):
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
        from agents.controller import get, spec_of

        spec = get(self.law)
        base = msgspec.to_builtins(scenario.gains(self.law))
        try:
            gains = msgspec.convert({**base, **self.gains, "law": spec.name}, spec.gains)
        except msgspec.ValidationError as e:
            raise ValueError(f"gains: {e}") from None
        return spec_of(gains), gains  # h2_from = "observer": the law with the observer

    def check_deploy(self, scenario) -> None:
        """Fail at load time on a bad law or gains (the law's own prepare checks included)."""
        from agents.plant.model import coefficients

        spec, gains = self.law_gains(scenario)
        spec.prepare(gains, coefficients(scenario.model_params()), scenario.ts_s)


class SchedulerAgentConfig(msgspec.Struct, **_Cfg):
    """The scheduler (reference, disturbance, events of the scenario)."""

    kind: Literal["scheduler"] = "scheduler"
    host: str = ""


class MetricsAgentConfig(msgspec.Struct, **_Cfg):
    """The metrics agent: publishes running metrics every ``period_s`` of experiment time and the
    final ones at the end of the run."""

    kind: Literal["metrics"] = "metrics"
    period_s: Annotated[float, Meta(gt=0.0)] = 10.0
    host: str = ""


#: agent kind -> "module:Struct" of its deploy table. Imported on use (a kind whose module is not
#: in this build is an error naming it).
AGENT_CONFIGS: dict[str, str] = {
    "plant": "agents.runtime.deploy:PlantAgentConfig",
    "controller": "agents.runtime.deploy:ControllerAgentConfig",
    "scheduler": "agents.runtime.deploy:SchedulerAgentConfig",
    "metrics": "agents.runtime.deploy:MetricsAgentConfig",
    "recorder": "agents.recorder.agent:RecorderConfig",
    "rig": "agents.rig.agent:RigConfig",
    "emulator": "agents.rig.emulator:EmulatorAgentConfig",
    "boardsim": "agents.rig.boardsim:BoardSimAgentConfig",
}


class RigConfig(msgspec.Struct, **_Cfg):
    """One rig: its name (the ``<rig>`` of the keys) and its agents, by agent name.

    scenario: this rig's scenario if it differs from the deploy file's.
    agents: agent name -> its table (``kind`` = plant | controller | scheduler | metrics | ...).
    model: a model file (relative to the deploy file; ``twotank identify`` writes one) that
      replaces the scenario's ``[model]`` on this rig: the plant the laws assume. "" = the scenario's.
    """

    name: str
    agents: dict[str, dict[str, Any]]
    scenario: str = ""
    model: str = ""

    def __post_init__(self):
        check_name("rig", self.name)
        for n in self.agents:
            check_name("agent", n)


class Deploy(msgspec.Struct, **_Cfg):
    """A deploy file. ``scenario`` is a scenario name (deploy/scenarios) or a path relative to the
    deploy file. ``mode``: lockstep (simulation only, deterministic) or realtime (wall clock)."""

    scenario: str
    rigs: list[RigConfig]
    description: str = ""
    mode: Literal["lockstep", "realtime"] = "lockstep"
    zenoh: ZenohConfig = ZenohConfig()
    router: RouterConfig = RouterConfig()
    lockstep: LockstepConfig = LockstepConfig()
    safety: SafetyLimits = SafetyLimits()

    def __post_init__(self):
        if not self.rigs:
            raise ValueError("rigs: a deploy file needs at least one [[rigs]] entry")
        names = [r.name for r in self.rigs]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"rigs: rig names must be unique, {sorted(dup)} repeated")


#: ``restart`` in any agent table: what ``twotank run`` does when that agent's process dies.
RESTART_POLICIES = ("never", "on-failure")


class AgentEntry(msgspec.Struct, frozen=True):
    """One agent of a loaded deploy file: rig, name, kind, its decoded config, and its restart
    policy (``restart`` in its table, for every kind: "never" — the default, a death ends the
    run — or "on-failure": the launcher restarts it, a few times, with a backoff)."""

    rig: str
    name: str
    kind: str
    config: Any
    restart: str = "never"


class Loaded(msgspec.Struct, frozen=True):
    """A deploy file resolved: the Deploy, its source path, the scenario of each rig, every agent."""

    deploy: Deploy
    path: str
    scenario_overrides: tuple[str, ...]
    scenarios: dict[str, Any]  # rig -> agents.scenario.Scenario
    agents: tuple[AgentEntry, ...]

    def agent(self, rig: str, name: str) -> AgentEntry:
        for a in self.agents:
            if a.rig == rig and a.name == name:
                return a
        known = ", ".join(f"{a.rig}/{a.name}" for a in self.agents)
        raise ConfigError(f"{self.path}: no agent {name!r} on rig {rig!r} (the deploy file has: {known})")

    def rig_agents(self, rig: str) -> list[AgentEntry]:
        return [a for a in self.agents if a.rig == rig]

    def find_kind(self, rig: str, kind: str) -> AgentEntry | None:
        """The first agent of ``kind`` on ``rig`` (None if there is none)."""
        return next((a for a in self.agents if a.rig == rig and a.kind == kind), None)


def config_type(kind: str, where: str):
    """The config Struct registered for agent ``kind``; ConfigError naming ``where`` otherwise."""
    target = AGENT_CONFIGS.get(kind)
    if target is None:
        raise ConfigError(f"{where}: unknown agent kind {kind!r}; known: {', '.join(AGENT_CONFIGS)}")
    mod, _, cls = target.partition(":")
    try:
        return getattr(importlib.import_module(mod), cls)
    except (ModuleNotFoundError, AttributeError) as e:
        raise ConfigError(f"{where}: agent kind {kind!r} is not available in this build ({e})") from None


def split_overrides(overrides: list[str] | tuple[str, ...]) -> tuple[list[str], list[str]]:
    """(deploy overrides, scenario overrides): by whether the key's first part is a Deploy field."""
    dep, scen = [], []
    for item in overrides:
        head = item.partition("=")[0].strip().split(".")[0]
        (dep if head in Deploy.__struct_fields__ else scen).append(item)
    return dep, scen


def _resolve_scenario(name: str, base: Path) -> str:
    p = Path(name)
    if p.suffix == ".toml" and not p.is_absolute():
        cand = base / p
        if cand.exists():
            return str(cand)
    return name


def load_deploy(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Loaded:
    """Read, override and check a whole deploy file: every agent table and every scenario.

    Raises ConfigError naming the file and the field on the first problem (nothing is started
    before this returns).
    """
    from agents.scenario import load_scenario  # the scenario module imports the plant kernel

    path = Path(path)
    dep_over, scen_over = split_overrides(overrides)
    doc = read_toml(path)
    apply_overrides(doc, dep_over)
    deploy = decode(doc, Deploy, str(path))
    agents: list[AgentEntry] = []
    scenarios: dict[str, Any] = {}
    for i, rig in enumerate(deploy.rigs):
        scen_name = _resolve_scenario(rig.scenario or deploy.scenario, path.parent)
        rig_over = list(scen_over)
        if rig.model:  # the rig's model file replaces the scenario's [model] (before the command line's --set)
            rig_over.insert(0, f"model={{ file = {json.dumps(str((path.parent / rig.model).resolve()))} }}")
        try:
            scenarios[rig.name] = load_scenario(scen_name, rig_over)
        except ConfigError as e:
            raise ConfigError(f"{path}: rigs[{i}] ({rig.name}) scenario: {e}") from None
        h_max_cm = scenarios[rig.name].plant_params().h_max_cm
        if not deploy.safety.overflow_cm < h_max_cm:
            raise ConfigError(f"{path}: safety.overflow_cm = {deploy.safety.overflow_cm} cm must be below "
                              f"rig {rig.name!r}'s tank height h_max_cm = {h_max_cm} cm, or the overflow "
                              f"interlock can never fire")
        for name, table in rig.agents.items():
            where = f"{path}: rigs[{i}].agents.{name}"
            if not isinstance(table, dict) or "kind" not in table:
                raise ConfigError(f"{where}: needs a `kind` field (one of {', '.join(AGENT_CONFIGS)})")
            typ = config_type(str(table["kind"]), where)
            table = dict(table)
            restart = table.pop("restart", "never")  # the launcher's, not the agent's: any kind has it
            if isinstance(table.get("gains"), dict):  # gains = { file = "gains/ibc.toml" }, relative to this file
                table["gains"] = include_file(table["gains"], path.parent, f"{where}.gains",
                                              tag=("law", table.get("law", "ntsmc")))
            if restart not in RESTART_POLICIES:
                raise ConfigError(f"{where}.restart: {restart!r} is not one of {', '.join(RESTART_POLICIES)}")
            cfg = decode(table, typ, where)
            agents.append(AgentEntry(rig=rig.name, name=name, kind=cfg.kind, config=cfg, restart=restart))
            check = getattr(cfg, "check_deploy", None)
            if check is not None:  # cross-checks that need the scenario (e.g. the law's gains)
                try:
                    check(scenarios[rig.name])
                except (ValueError, TypeError) as e:
                    raise ConfigError(f"{where}: {e}") from None
        # wait_for names another agent of this rig (or the launcher's token); a typo would
        # otherwise only show as a start-up timeout
        known = set(rig.agents) | {"launcher"}
        for e in agents:
            for w in (getattr(e.config, "wait_for", None) or []) if e.rig == rig.name else []:
                if w not in known:
                    raise ConfigError(f"{path}: rigs[{i}].agents.{e.name}.wait_for: {w!r} is no agent of rig "
                                      f"{rig.name!r} (known: {', '.join(sorted(known))})")
    return Loaded(deploy=deploy, path=str(path), scenario_overrides=tuple(scen_over),
                  scenarios=scenarios, agents=tuple(agents))
