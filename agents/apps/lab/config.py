"""The lab service's configuration file (``deploy/lab-service.toml``), typed and checked at start.

Relative paths: ``data_dir`` is relative to the working directory the service starts in (as
``twotank run``'s ``runs/``); a target's ``deploy`` file is relative to this file (as every file a
configuration file names). Every target's deploy file is loaded and checked when the service
starts (one rig, a controller, a plant side of the target's kind), so a wrong one fails there,
named, and not at the first experiment.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import msgspec
from msgspec import Meta

from agents.core.config import ConfigError, load
from agents.bus.deploy import Loaded, load_deploy

_Cfg = dict(frozen=True, forbid_unknown_fields=True)

#: Where ``twotank lab serve`` listens unless told otherwise (CONVENTIONS.md: the lab service).
DEFAULT_LISTEN = "127.0.0.1:8300"
DEFAULT_CONFIG = "deploy/lab-service.toml"

#: What a target is: the plant side of its deploy file (the safety gate runs for boardsim and rig).
TARGET_KINDS = ("simulation", "boardsim", "rig")


class Target(msgspec.Struct, **_Cfg):
    """One place an experiment can run: a deploy file of one rig.

    kind: ``simulation`` (a sim plant; runs beside the rig queues on the simulation pool),
      ``boardsim`` (the rig's firmware in the AVR simulator) or ``rig`` (a rig bridge: a real or
      emulated board). A boardsim or rig target is a rig: one experiment at a time, in a queue.
    deploy: the deploy file (relative to this file).
    label: what the pages call it.
    set: ``--set`` overrides always given for this target (e.g. a private pty link).
    """

    kind: Literal["simulation", "boardsim", "rig"]
    deploy: str
    label: str = ""
    set: list[str] = []


class Limits(msgspec.Struct, **_Cfg):
    """What an experiment may change, and the size of what it may bring.

    max_duration_s: the longest experiment (s); max_profile_points: reference points at most;
    level_min_cm / level_max_cm: the range of a reference point's level (cm);
    upload_max_bytes: the largest law file; controller_cpu_s / controller_memory_mb: the
    controller agent's CPU time (s) and address space (MiB) when it runs an uploaded law.
    """

    max_duration_s: Annotated[float, Meta(gt=0.0, le=86400.0)] = 1200.0
    max_profile_points: Annotated[int, Meta(ge=2, le=1000)] = 20
    level_min_cm: Annotated[float, Meta(ge=0.0, le=30.0)] = 2.0
    level_max_cm: Annotated[float, Meta(ge=0.0, le=30.0)] = 26.0
    upload_max_bytes: Annotated[int, Meta(ge=64, le=1 << 22)] = 64 * 1024
    controller_cpu_s: Annotated[float, Meta(gt=0.0, le=86400.0)] = 1800.0
    controller_memory_mb: Annotated[int, Meta(ge=64, le=1 << 16)] = 2048

    def __post_init__(self):
        if not self.level_min_cm < self.level_max_cm:
            raise ValueError(f"limits: level_min_cm {self.level_min_cm} must be below level_max_cm {self.level_max_cm}")


class Quota(msgspec.Struct, **_Cfg):
    """A user's default quota (an instructor sets one per user): experiments started per day
    (any target), and rig minutes per week (boardsim and rig targets; the scheduled duration)."""

    experiments_per_day: Annotated[int, Meta(ge=0, le=100000)] = 30
    rig_minutes_per_week: Annotated[float, Meta(ge=0.0, le=10080.0)] = 120.0


class Login(msgspec.Struct, **_Cfg):
    """Sessions and the login's rate limit: ``max_failures`` failed logins per user name (and per
    client address) within ``window_s`` lock it for the rest of the window; a session lasts
    ``session_ttl_s`` (s) from its login; ``cookie_secure``: the cookie only over HTTPS (behind a
    TLS proxy, docs/lab-service.md)."""

    max_failures: Annotated[int, Meta(ge=1, le=1000)] = 5
    window_s: Annotated[float, Meta(gt=0.0, le=86400.0)] = 300.0
    session_ttl_s: Annotated[float, Meta(gt=0.0, le=30 * 86400.0)] = 8 * 3600.0
    cookie_secure: bool = False


class LabConfig(msgspec.Struct, **_Cfg):
    """The service: where it listens and keeps its data, what experiments may be, where they run.

    scenarios: the scenario names a student may pick (deploy/scenarios); laws: the built-in laws
    offered (gains from their fields); sim_workers: simulations run at once beside the rig queues.
    """

    targets: dict[str, Target]
    listen: str = DEFAULT_LISTEN
    data_dir: str = "lab-data"
    scenarios: list[str] = msgspec.field(default_factory=lambda: ["paper-nominal", "paper-external", "step-10cm"])
    laws: list[str] = msgspec.field(default_factory=lambda: ["bc", "ibc", "ntsmc-smooth", "pid", "lqi", "stsmc"])
    sim_workers: Annotated[int, Meta(ge=1, le=64)] = 2
    limits: Limits = Limits()
    quota: Quota = Quota()
    login: Login = Login()

    def __post_init__(self):
        if not self.targets:
            raise ValueError("targets: the lab needs at least one [targets.NAME] table")
        for name in self.targets:
            if not name.replace("-", "").replace("_", "").isalnum():
                raise ValueError(f"targets: name {name!r}: use letters, digits, '-' or '_'")
        parse_listen(self.listen)


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` → (host, port); ValueError naming it otherwise."""
    host, sep, port = text.strip().rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"listen {text!r}: expected HOST:PORT, e.g. {DEFAULT_LISTEN}")
    return host.strip("[]"), int(port)


class Resolved(msgspec.Struct, frozen=True):
    """A target with its deploy file loaded: the names the service fills in at each experiment."""

    name: str
    target: Target
    deploy_path: Path
    loaded: Loaded
    rig: str
    controller: str
    has_recorder: bool

    @property
    def is_rig(self) -> bool:
        """A rig (boardsim or rig target): one experiment at a time, in its queue, gated."""
        return self.target.kind != "simulation"


def resolve_target(name: str, t: Target, base: Path) -> Resolved:
    """Load and check target ``name``'s deploy file (relative to ``base``): one rig, a controller,
    a plant side of the kind the target says; ConfigError naming the target otherwise."""
    path = (base / t.deploy).resolve()
    where = f"targets.{name}"
    try:
        loaded = load_deploy(path, t.set)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    if len(loaded.deploy.rigs) != 1:
        raise ConfigError(f"{where}: {path} has {len(loaded.deploy.rigs)} rigs; a lab target has one")
    if loaded.deploy.zenoh.mode != "client" or not loaded.deploy.router.start:
        raise ConfigError(f"{where}: {path}: a lab target runs through the router its launcher starts "
                          f"(zenoh.mode = \"client\", router.start = true), so the service can watch it")
    rig = loaded.deploy.rigs[0].name
    ctrl, clock = loaded.find_kind(rig, "controller"), loaded.clock(rig)
    if ctrl is None or clock is None:
        raise ConfigError(f"{where}: {path}: rig {rig!r} needs a controller and a plant side")
    board = {a.kind for a in loaded.rig_agents(rig)}
    kind = "boardsim" if "boardsim" in board else ("rig" if clock.kind == "rig" else "simulation")
    if kind != t.kind:
        raise ConfigError(f"{where}: kind = {t.kind!r}, but {path}'s plant side is a {kind} "
                          f"(plant kind {clock.kind!r}{', a boardsim board' if 'boardsim' in board else ''})")
    return Resolved(name=name, target=t, deploy_path=path, loaded=loaded, rig=rig, controller=ctrl.name,
                    has_recorder=loaded.find_kind(rig, "recorder") is not None)


def load_lab_config(path: str | Path) -> tuple[LabConfig, dict[str, Resolved]]:
    """The service's configuration and its targets resolved; ConfigError naming the file and field."""
    path = Path(path)
    cfg = load(path, LabConfig)
    return cfg, {n: resolve_target(n, t, path.parent) for n, t in cfg.targets.items()}
