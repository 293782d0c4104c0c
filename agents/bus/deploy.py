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

Every table is decoded by :mod:`agents.core.config` into Structs with
``forbid_unknown_fields``, so a misspelled field fails before anything starts, naming the file and
the field. Each agent table is decoded with the config Struct its ``kind``'s module declares
(:mod:`agents.bus.registry`: a new agent kind is one module and its entry point).

Parsed once: every file the deploy file leads to (the scenarios, gains files, model files, law
files, rig files) is read once, by this loader, and kept with its SHA-256 (:class:`Loaded`'s
``deploy_file``, ``scenario_files``, and each :class:`AgentEntry`'s ``files``): the manifest
reports them from there. An agent table with a ``law`` (the controller's: a registered name, or
``law = { file = "my_pi.py" }`` relative to this file, stored absolute) has its law found here and
its ``gains`` (optionally ``gains = { file = "gains/ibc.toml" }``) applied over the scenario's
``[controllers.<law>]`` table (``scenario.gains(law)``): a registered law's typed once into its
gains struct; a law file is *read, not run* (:mod:`agents.kernels.laws.source`: its bytes and
SHA-256, that it is Python, its law's name and gains' names from its source; its gains kept as
given, :class:`agents.loop.scenario.PendingGains`), since every process of a run loads this file
and a user's code runs only in the agent whose table names it (its config's ``check_law``, called
by the agent runtime: the controller imports it, types its gains and prepares the law).
An agent config may name files of its own (``referenced_files(deploy_path)``: the rig bridge's
rig file).

``--set KEY=VALUE`` overrides (launcher and agents get the same list): a KEY whose first part is
a field of :class:`Deploy` changes the deploy file (``mode=realtime``,
``rigs.0.agents.controller.gains.L=2``); any other KEY changes the scenario
(``duration_s=20``), exactly as ``twotank simulate --set`` does.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
from msgspec import Meta

from agents.core.config import ConfigError, FileRef, apply_overrides, decode, include_file, read_toml_ref
from agents.core.limits import GateLimits, SafetyLimits
from agents.bus.registry import AgentKind, kinds, lookup
from twotank_msgs.codec import MAX_BATCH_ITEMS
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
      (:func:`agents.bus.session.place_threads`): on a one-host lab a cross-core wake-up per hop
      costs more than the work. Lock-step runs only: a realtime loop waits on the clock, and pinned
      to one core its processes would lose half the machine when it is loaded. Turn it off when
      the machine is shared with other busy work.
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
    pump_rate_limit_hz: each client's pump puts closer than 1/this (s) to its previous one are
      dropped at the router (a broken client's flood never reaches the plant). Unset: 1000 Hz in
      realtime, none in lock-step (:func:`agents.bus.session.run_rate_limits`); 0: none.
    own_keys: only the run's own agents put on its keys (true, the default): they reach the router
      through a private Unix socket, each with a Zenoh id of its own, and its access control
      admits each agent's puts on its own rig's streams only (:mod:`agents.bus.runacl`); anyone
      else on ``listen`` reads, queries params and puts operator marks. false: anyone who reaches
      ``listen`` may put on any key (a controller of your own outside the deploy file). Applies to
      the router the launcher starts without a ``config`` file, when it starts every agent.
    """

    start: bool = True
    listen: list[Endpoint] = msgspec.field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    config: str = ""
    pump_rate_limit_hz: Annotated[float, Meta(ge=0.0, le=1e6)] | None = None
    own_keys: bool = True


class LockstepConfig(msgspec.Struct, **_Cfg):
    """Lock-step timing (simulation only).

    timeout_s: wall time an agent waits for the inputs of one sample before it acts without them
      (the plant: pump 0 + an event; never hangs).
    window: samples of reference and disturbance the scheduler publishes ahead of the plant.
    start_timeout_s: wall time the plant waits for the agents of its rig to be up before sample 0.
    observer_batch: messages per Batch on the batch keys (``twotank/<rig>/batch/<stream>``) that
      the lab's observers read (metrics, recorder, the launcher's trace, the scheduler): each
      per-sample message still goes alone to the loop's reader, and its observers get it with the
      next ones, instead of one write and one wake-up per sample each. At most a quarter of
      ``window`` is used (the scheduler must see the plant's progress before the window runs out).
      1: the observers read every sample on the stream keys, as in a realtime run.
    observer_flush_s: wall time a message waits at most for its batch to fill (a slow step, a
      stall, the end of a run), s.
    """

    timeout_s: Annotated[float, Meta(gt=0.0, le=3600.0)] = 2.0
    window: Annotated[int, Meta(ge=2, le=100000)] = 200
    start_timeout_s: Annotated[float, Meta(gt=0.0, le=3600.0)] = 60.0
    observer_batch: Annotated[int, Meta(ge=1, le=MAX_BATCH_ITEMS)] = 32
    observer_flush_s: Annotated[float, Meta(gt=0.0, le=10.0)] = 0.02

    def batch_size(self) -> int:
        """The messages per Batch in force: ``observer_batch``, at most ``window // 4`` (1: no batches)."""
        return max(1, min(self.observer_batch, self.window // 4))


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
    deploy file. ``mode``: lockstep (simulation only, deterministic) or realtime (wall clock).
    ``stall_s``: ``twotank run`` aborts a run whose clock has not moved for this long (s) while its
    agents still hold their tokens (a frozen plant or rig bridge); unset: 3 × lockstep.timeout_s +
    10 s in lock-step, max(10 s, 20 Ts) in realtime. ``gate``: the safety gate's plants and
    criteria (:class:`agents.core.limits.GateLimits`), for a rig whose plant side is hardware or
    the board simulator."""

    scenario: str
    rigs: list[RigConfig]
    description: str = ""
    mode: Literal["lockstep", "realtime"] = "lockstep"
    stall_s: Annotated[float, Meta(gt=0.0, le=86400.0)] | None = None
    zenoh: ZenohConfig = ZenohConfig()
    router: RouterConfig = RouterConfig()
    lockstep: LockstepConfig = LockstepConfig()
    safety: SafetyLimits = SafetyLimits()
    gate: GateLimits = GateLimits()

    def __post_init__(self):
        if not self.rigs:
            raise ValueError("rigs: a deploy file needs at least one [[rigs]] entry")
        names = [r.name for r in self.rigs]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"rigs: rig names must be unique, {sorted(dup)} repeated")

    def observer_batch(self) -> int:
        """Messages per Batch for the observers of the per-sample streams (agents.bus.feed):
        ``lockstep.batch_size()`` in a lock-step run, 1 (each sample alone) in realtime."""
        return self.lockstep.batch_size() if self.mode == "lockstep" else 1


#: ``restart`` in any agent table: what ``twotank run`` does when that agent's process dies.
RESTART_POLICIES = ("never", "on-failure")


class AgentLimits(msgspec.Struct, **_Cfg):
    """``limits`` in any agent table: what the agent's process may use, set with
    ``resource.setrlimit`` before its body runs (the lab service gives the controller of an
    uploaded law these). cpu_s: CPU time, s (the kernel sends SIGXCPU there, SIGKILL 5 s later);
    memory_mb: address space, MiB (an allocation beyond fails with MemoryError). None: no limit."""

    cpu_s: Annotated[float, Meta(gt=0.0, le=1e7)] | None = None
    memory_mb: Annotated[int, Meta(ge=64, le=1 << 20)] | None = None


class AgentEntry(msgspec.Struct, frozen=True):
    """One agent of a loaded deploy file: rig, name, kind, its decoded config, and its restart
    policy (``restart`` in its table, for every kind: "never" — the default, a death ends the
    run — or "on-failure": the launcher restarts it, a few times, with a backoff)."""

    rig: str
    name: str
    kind: str
    config: Any
    restart: str = "never"
    spec: AgentKind | None = None  #: the kind's descriptor (agents.bus.registry)
    files: tuple[FileRef, ...] = ()  #: the files its table names (gains, law, rig file), as read
    limits: AgentLimits = AgentLimits()  #: the process's CPU and memory limits (``limits`` in its table)


class Loaded(msgspec.Struct, frozen=True):
    """A deploy file resolved: the Deploy, its source path, the scenario of each rig, every agent."""

    deploy: Deploy
    path: str
    scenario_overrides: tuple[str, ...]
    scenarios: dict[str, Any]  # rig -> agents.loop.scenario.Scenario
    agents: tuple[AgentEntry, ...]
    deploy_file: FileRef | None = None  #: the deploy file, as read
    scenario_files: dict[str, tuple[FileRef, ...]] = {}  #: rig -> its scenario's files (scenario, gains, model, law)

    def files(self) -> list[FileRef]:
        """Every file of the run, once each (by path, the first role kept): the deploy file, each
        rig's scenario files, each agent's files."""
        out: dict[str, FileRef] = {}
        for f in [self.deploy_file, *(f for fs in self.scenario_files.values() for f in fs),
                  *(f for a in self.agents for f in a.files)]:
            if f is not None:
                out.setdefault(f.path, f)
        return list(out.values())

    def law_files(self, rigs: list[str] | None = None) -> list[FileRef]:
        """The law files the agents of ``rigs`` (default: every rig) name: a user's code, read here,
        run only by the agent whose table names it."""
        return [f for a in self.agents if rigs is None or a.rig in rigs for f in a.files if f.role == "law file"]

    def agent(self, rig: str, name: str) -> AgentEntry:
        for a in self.agents:
            if a.rig == rig and a.name == name:
                return a
        known = ", ".join(f"{a.rig}/{a.name}" for a in self.agents)
        raise ConfigError(f"{self.path}: no agent {name!r} on rig {rig!r} (the deploy file has: {known})")

    def rig_agents(self, rig: str) -> list[AgentEntry]:
        return [a for a in self.agents if a.rig == rig]

    def recorders_elsewhere(self, rig: str) -> list[tuple[str, str]]:
        """(rig, name) of the recorders on other rigs than ``rig``: they record every rig, so the
        plant and the scheduler of ``rig`` wait for their tokens too before sample 0."""
        return [(a.rig, a.name) for a in self.agents if a.kind == "recorder" and a.rig != rig]

    def find_kind(self, rig: str, kind: str) -> AgentEntry | None:
        """The first agent of ``kind`` on ``rig`` (None if there is none)."""
        return next((a for a in self.agents if a.rig == rig and a.kind == kind), None)

    def clock(self, rig: str) -> AgentEntry | None:
        """The plant side of ``rig`` (the agent whose kind is its rig's clock), or None."""
        return next((a for a in self.agents if a.rig == rig and a.spec is not None and a.spec.clock), None)


def config_type(kind: str, where: str):
    """The config Struct registered for agent ``kind``; ConfigError naming ``where`` otherwise."""
    return lookup(kind, where).config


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


class _Table(msgspec.Struct):
    """One agent table on its way through load_deploy: decoded, its law and gains found."""

    entry: AgentEntry
    where: str
    law: Any = None                 # its LawSpec (a registered law) or LawSource (a law file, read), if it names a law
    gains: dict[str, Any] = {}      # its gains fields (a gains file's first), raw: typed in the scenario


def _agent_table(name: str, table: Any, where: str, rig: str, path: Path) -> _Table:
    """An agent table decoded with its kind's Struct; its law (a file: made absolute against the
    deploy file's folder, read but not run) found and its gains file read in."""
    # lazy: the scenario module and the laws import the plant kernel (numpy), which the tools
    # that read a deploy file's Zenoh settings (param, monitor) do without
    from agents.loop.scenario import check_gain_names, law_file_ref
    from agents.kernels.laws import LawFile, absolute as law_absolute, read_ref

    base = path.parent

    if not isinstance(table, dict) or "kind" not in table:
        raise ConfigError(f"{where}: needs a `kind` field (one of {', '.join(kinds())})")
    spec = lookup(str(table["kind"]), where)
    table = dict(table)
    restart = table.pop("restart", "never")  # the launcher's, not the agent's: any kind has it
    if restart not in RESTART_POLICIES:
        raise ConfigError(f"{where}.restart: {restart!r} is not one of {', '.join(RESTART_POLICIES)}")
    limits = decode(table.pop("limits", {}), AgentLimits, f"{where}.limits")  # the runtime's, any kind
    if isinstance(table.get("law"), dict) and isinstance(table["law"].get("file"), str):
        table["law"] = {**table["law"], "file": law_absolute(decode(table["law"], LawFile, f"{where}.law"), base).file}
    cfg = decode(table, spec.config, where)
    files: list[FileRef] = [*getattr(cfg, "referenced_files", lambda _p: ())(str(path))]
    law, gains = None, {}
    if hasattr(cfg, "law"):
        try:  # a law file is read, not run: only the agent whose table this is runs it (resolve_law)
            law = read_ref(cfg.law)
        except ValueError as e:
            raise ConfigError(f"{where}.law: {e}") from None
        if isinstance(table.get("law"), dict):
            files.append(law_file_ref(law, table["law"]["file"]))
        gains, fref = include_file(dict(getattr(cfg, "gains", {}) or {}), base, f"{where}.gains", tag=("law", law.name))
        files += [fref] if fref is not None else []
        # named here, in the deploy file's table (the values are checked in the scenario's, or where the law runs)
        check_gain_names(law, gains, f"{where}.gains")
    entry = AgentEntry(rig=rig, name=name, kind=spec.kind, config=cfg, restart=restart, spec=spec, files=tuple(files),
                       limits=limits)
    return _Table(entry, where, law, gains)


def _rig_laws(tables: list[_Table], rig: str, path: Path) -> tuple[list[Any], dict[str, dict[str, Any]]]:
    """The laws a rig's agent tables name and their gains (one set of gains per law on a rig)."""
    laws, gains = [], {}
    for t in tables:
        if t.law is None:
            continue
        laws.append(t.law)
        if t.law.name in gains and gains[t.law.name] != t.gains:
            raise ConfigError(f"{path}: rig {rig!r}: two agents run law {t.law.name!r} with different gains: "
                              f"give them one gains table")
        gains[t.law.name] = t.gains
    return laws, gains


def load_deploy(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Loaded:
    """Read, override and check a whole deploy file: every agent table and every scenario.

    Raises ConfigError naming the file and the field on the first problem (nothing is started
    before this returns).
    """
    from agents.loop.scenario import read_scenario  # lazy: the scenario module imports the plant kernel (numpy)

    path = Path(path)
    dep_over, scen_over = split_overrides(overrides)
    doc, dep_file = read_toml_ref(path, "deploy")
    apply_overrides(doc, dep_over)
    deploy = decode(doc, Deploy, str(path))
    agents: list[AgentEntry] = []
    scenarios: dict[str, Any] = {}
    scen_files: dict[str, tuple[FileRef, ...]] = {}
    for i, rig in enumerate(deploy.rigs):
        tables = [_agent_table(name, table, f"{path}: rigs[{i}].agents.{name}", rig.name, path)
                  for name, table in rig.agents.items()]
        laws, gains = _rig_laws(tables, rig.name, path)
        scen_name = _resolve_scenario(rig.scenario or deploy.scenario, path.parent)
        model = (path.parent / rig.model).resolve() if rig.model else None  # replaces the scenario's [model]
        try:
            scenarios[rig.name], scen_files[rig.name] = read_scenario(scen_name, scen_over, laws=laws, gains=gains,
                                                                      model_file=model, run_law_files=False)
        except ConfigError as e:
            raise ConfigError(f"{path}: rigs[{i}] ({rig.name}) scenario: {e}") from None
        _check_rig(deploy, rig, scenarios[rig.name], tables, path, i)
        agents += [t.entry for t in tables]
    return Loaded(deploy=deploy, path=str(path), scenario_overrides=tuple(scen_over), scenarios=scenarios,
                  agents=tuple(agents), deploy_file=dep_file, scenario_files=scen_files)


def _check_rig(deploy: Deploy, rig: RigConfig, scenario, tables: list[_Table], path: Path, i: int) -> None:
    """The checks that need a rig's scenario: the overflow interlock below the tanks' top, each
    config's ``check_deploy`` (e.g. the law's own prepare on its gains), ``wait_for`` names."""
    h_max_cm = scenario.plant_params().h_max_cm
    if not deploy.safety.overflow_cm < h_max_cm:
        raise ConfigError(f"{path}: safety.overflow_cm = {deploy.safety.overflow_cm} cm must be below "
                          f"rig {rig.name!r}'s tank height h_max_cm = {h_max_cm} cm, or the overflow "
                          f"interlock can never fire")
    for t in tables:
        check = getattr(t.entry.config, "check_deploy", None)
        if check is not None:  # cross-checks that need the scenario (e.g. the law's gains)
            try:
                check(scenario)
            except (ValueError, TypeError) as e:
                raise ConfigError(f"{t.where}: {e}") from None
    # wait_for names another agent of this rig (or the launcher's token); a typo would
    # otherwise only show as a start-up timeout
    known = set(rig.agents) | {"launcher"}
    for t in tables:
        for w in getattr(t.entry.config, "wait_for", None) or []:
            if w not in known:
                raise ConfigError(f"{path}: rigs[{i}].agents.{t.entry.name}.wait_for: {w!r} is no agent of rig "
                                  f"{rig.name!r} (known: {', '.join(sorted(known))})")
