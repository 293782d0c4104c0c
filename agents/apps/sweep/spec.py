"""Sweep specs (``deploy/sweeps/*.toml``): which scenario, which laws, which quantities are
uncertain and how, as typed structs; and the design they make (the values of every variant).

A spec::

    scenario = "experiment-external"     # a name (deploy/scenarios) or a path, relative to the spec
    laws = ["ntsmc", "bc", "ibc",        # registered names (agents.kernels.laws.names()), or tables:
            {name = "ibc-tuned", law = "ibc", file = "../gains/ibc-tuned.toml"},
            {name = "ibc-fast", law = "ibc", gains = {ki_per_s2 = 0.003}},
            {law = { file = "my_pi.py" }}]    # a law file (relative to the spec; rows: its name)
    variants = 10000                     # random draws (per point of the grid/list design)
    seed = 1
    set = ["duration_s=1000"]            # fixed scenario overrides (--set syntax)
    uncertainty = "../rig/model.toml"    # optional: every draw's plant from a model file's uncertainty

    [vary."plant.Kp_scale"]              # any --set key (CONVENTIONS.md): the same dotted names
    dist = "uniform"                     # uniform | normal | log-uniform | grid | list
    low = 0.85
    high = 1.15

Keys a sweep varies per variant inside one numpy batch: ``plant.<PlantParams field>``,
``model.<field>``, ``controllers.<law>.<gain>``, ``initial.h1_cm`` / ``h2_cm``,
``sensors.noise_std_cm`` / ``quantum_cm`` / ``offset1_cm`` / ``offset2_cm`` (cm) / ``gain1`` /
``gain2``, ``disturbances.<i>.q_cm3_s`` / ``.scale``, and ``delay_samples`` (the controller sees
the levels that many samples late; values rounded to integers). Any other scenario key (``ts_s``, ``duration_s``,
``disturbances.<i>.t_start_s`` …) is applied as a scenario override, and the variants that share
its value run as one batch (a continuous distribution on such a key makes one batch per variant:
give it a list or a grid).

``grid`` and ``list`` variables are the design's axes: the sweep runs their Cartesian product
(in the spec's order), and at each point the same ``variants`` random draws of the random
variables (common random numbers: the comparison between points or laws is paired). Draws come
from one generator seeded by ``seed``, variable by variable in the spec's order, so the same
spec gives the same variants on any machine.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
from msgspec import Meta

from agents.kernels.laws import LawFile, LawSpec, get as law_of, label, names as law_names, resolve as resolve_law
from agents.core.config import ConfigError, load, read_toml
from agents.core.limits import SafetyLimits
from agents.kernels.plant.model import PlantParams

_Cfg = dict(frozen=True, forbid_unknown_fields=True)


class Uniform(msgspec.Struct, tag="uniform", tag_field="dist", **_Cfg):
    """Uniform on [low, high]."""

    low: float
    high: float

    def __post_init__(self):
        _finite(self, "low", "high")
        if not self.high >= self.low:
            raise ValueError(f"uniform: high ({self.high}) must be >= low ({self.low})")


class Normal(msgspec.Struct, tag="normal", tag_field="dist", **_Cfg):
    """Normal(mean, std), truncated to [low, high] when given (redrawn outside)."""

    mean: float
    std: Annotated[float, Meta(ge=0.0)]
    low: float | None = None
    high: float | None = None

    def __post_init__(self):
        _finite(self, "mean", "std")
        lo = -math.inf if self.low is None else self.low
        hi = math.inf if self.high is None else self.high
        if not lo < hi or hi < self.mean - 3.0 * self.std or lo > self.mean + 3.0 * self.std:
            raise ValueError(f"normal: [low, high] = [{self.low}, {self.high}] must be an interval "
                             f"that overlaps mean ± 3·std = {self.mean} ± {3.0 * self.std}")


class LogUniform(msgspec.Struct, tag="log-uniform", tag_field="dist", **_Cfg):
    """log(x) uniform on [log low, log high], 0 < low <= high."""

    low: Annotated[float, Meta(gt=0.0)]
    high: Annotated[float, Meta(gt=0.0)]

    def __post_init__(self):
        _finite(self, "low", "high")
        if not self.high >= self.low:
            raise ValueError(f"log-uniform: high ({self.high}) must be >= low ({self.low})")


class Grid(msgspec.Struct, tag="grid", tag_field="dist", **_Cfg):
    """n evenly spaced values from low to high (log-spaced with ``log = true``): a design axis."""

    low: float
    high: float
    n: Annotated[int, Meta(ge=1, le=100_000)]
    log: bool = False

    def __post_init__(self):
        _finite(self, "low", "high")
        if self.log and not (self.low > 0 and self.high > 0):
            raise ValueError(f"grid: log = true needs low, high > 0, got {self.low}, {self.high}")

    def values(self) -> np.ndarray:
        if self.log:
            return np.geomspace(self.low, self.high, self.n)
        return np.linspace(self.low, self.high, self.n)


class ListOf(msgspec.Struct, tag="list", tag_field="dist", **_Cfg):
    """These values: a design axis."""

    values_: list[float] = msgspec.field(name="values")

    def __post_init__(self):
        if not self.values_ or not all(math.isfinite(v) for v in self.values_):
            raise ValueError(f"list: values must be a non-empty list of finite numbers, got {self.values_}")

    def values(self) -> np.ndarray:
        return np.asarray(self.values_, dtype=np.float64)


Dist = Uniform | Normal | LogUniform | Grid | ListOf


def _finite(s, *names):
    for n in names:
        v = getattr(s, n)
        if not math.isfinite(v):
            raise ValueError(f"{n} must be finite, got {v!r}")


class LawEntry(msgspec.Struct, **_Cfg):
    """A law of the sweep: ``name`` labels its rows (default: the law's name); ``law`` a
    registered name (default: name) or a law file, ``{ file = "my_pi.py" }`` (relative to the
    spec); ``file`` a gains file (relative to the spec; ``law = "..."`` and gain fields, as
    ``twotank tune`` writes); ``gains`` fields over the file's and the scenario's."""

    name: str = ""
    law: str | LawFile | None = None
    file: str | None = None
    gains: dict[str, Any] = {}

    def __post_init__(self):
        if not (self.name or self.law):
            raise ValueError("laws: an entry needs a name or a law")


#: The metric columns a sweep's table shows unless its spec says otherwise.
DEFAULT_REPORT = ("iae_cm_s", "tv_u_v", "steady_error_max_pct", "overshoot_max_pct", "rejection_max_s", "sat_s")


class SweepSpec(msgspec.Struct, **_Cfg):
    """A sweep (see the module docstring). rank_by / rank_stat: the metric column and the
    statistic (over the variants) the ranking orders the laws by, lowest first; report: the
    metric columns of the printed table; block: variants per numpy batch (memory ∝ block);
    safety: the plant side's pump range and overflow interlock."""

    scenario: str
    laws: list[str | LawEntry]
    description: str = ""
    variants: Annotated[int, Meta(ge=1, le=10_000_000)] = 100
    seed: Annotated[int, Meta(ge=0)] = 0
    set: list[str] = []
    vary: dict[str, Dist] = {}
    block: Annotated[int, Meta(ge=1, le=1_000_000)] = 2048
    rank_by: str = "iae_cm_s"
    rank_stat: Literal["median", "mean", "p95", "worst"] = "p95"
    report: list[str] = msgspec.field(default_factory=lambda: list(DEFAULT_REPORT))
    safety: SafetyLimits = SafetyLimits()
    #: a model file (relative to the spec) whose plant ± its [uncertainty], read through its
    #: [sensors], is every draw's plant (:func:`agents.loop.plants.plants_from_model`); it is the
    #: controller's model too (``model.file``) unless ``set`` says otherwise; ``vary`` keys apply on top
    uncertainty: str = ""

    def __post_init__(self):
        if not self.laws:
            raise ValueError("laws: give at least one law")


# ---------------------------------------------------------------------------------------------
# Keys: what each dotted name does in the batch.

#: Sensor keys the batch engine applies per variant (cm; the gains per cm of level).
SENSOR_KEYS = ("noise_std_cm", "quantum_cm", "offset1_cm", "offset2_cm", "gain1", "gain2")
DELAY_KEY = "delay_samples"


class Key(msgspec.Struct, frozen=True):
    """How a dotted key is applied: group (plant, model, gains, initial, sensors, delay,
    disturbances, scenario) and field (for gains: (law, field); disturbances: (index, field))."""

    key: str
    group: str
    field: Any


def classify(key: str, scenario, laws: Any = ()) -> Key:
    """The Key of a dotted name on ``scenario`` (ConfigError naming the key when it cannot be);
    ``laws``: law files (LawSpecs) whose gains may vary too, beside the registered laws."""
    parts = key.split(".")
    if key == DELAY_KEY:
        return Key(key, "delay", "samples")
    if len(parts) == 2 and parts[0] in ("plant", "model"):
        if parts[1] not in PlantParams.__struct_fields__:
            raise ConfigError(f"vary.{key}: {parts[0]} has no field {parts[1]!r} "
                              f"(fields: {', '.join(PlantParams.__struct_fields__)})")
        return Key(key, parts[0], parts[1])
    if len(parts) == 3 and parts[0] == "controllers":
        files = {s.name: s for s in laws}
        if parts[1] not in files and parts[1] not in law_names():
            raise ConfigError(f"vary.{key}: no law {parts[1]!r} (known: {', '.join([*law_names(), *files])})")
        fields = (files.get(parts[1]) or law_of(parts[1])).gains.__struct_fields__
        if parts[2] not in fields:
            raise ConfigError(f"vary.{key}: law {parts[1]!r} has no gain {parts[2]!r} (fields: {', '.join(fields)})")
        return Key(key, "gains", (parts[1], parts[2]))
    if len(parts) == 2 and parts[0] == "initial" and parts[1] in ("h1_cm", "h2_cm"):
        return Key(key, "initial", parts[1])
    if len(parts) == 2 and parts[0] == "sensors":
        if parts[1] not in SENSOR_KEYS:
            raise ConfigError(f"vary.{key}: sensors has no field {parts[1]!r} (fields: {', '.join(SENSOR_KEYS)})")
        return Key(key, "sensors", parts[1])
    if len(parts) == 3 and parts[0] == "disturbances" and parts[1].isdigit() and parts[2] in ("q_cm3_s", "scale"):
        j = int(parts[1])
        evs = scenario.disturbances
        if j >= len(evs):
            raise ConfigError(f"vary.{key}: the scenario has {len(evs)} disturbance(s), no index {j}")
        if not hasattr(evs[j], parts[2]):
            raise ConfigError(f"vary.{key}: disturbance {j} is a {type(evs[j]).__name__.lower()}, it has no {parts[2]!r}")
        return Key(key, "disturbances", (j, parts[2]))
    return Key(key, "scenario", key)


# ---------------------------------------------------------------------------------------------
# Loading and the design.


def load_spec(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> SweepSpec:
    """A sweep spec from TOML, with ``--set`` overrides of its own fields (errors name the field)."""
    return load(path, SweepSpec, overrides)


def scenario_ref(spec: SweepSpec, spec_path: str | Path) -> str | Path:
    """The scenario: a name of deploy/scenarios, or a path relative to the spec's folder."""
    s = spec.scenario
    if s.endswith(".toml") or "/" in s:
        p = Path(s)
        return p if p.is_absolute() else Path(spec_path).resolve().parent / p
    return s


def spec_laws(spec: SweepSpec, spec_path: str | Path) -> list[tuple[LawEntry, LawSpec]]:
    """(entry, LawSpec) per law of the spec, in order: a registered law, or a law file (relative
    to the spec's folder), loaded; ConfigError naming the entry."""
    base_dir = Path(spec_path).resolve().parent
    out = []
    for i, entry in enumerate(spec.laws):
        if isinstance(entry, str):
            entry = LawEntry(name=entry)
        ref = entry.law if entry.law is not None else entry.name
        try:
            lspec = resolve_law(ref, base_dir)
        except ValueError as e:
            raise ConfigError(f"{spec_path}: laws[{i}] ({entry.name or label(ref)}): {e}") from None
        out.append((entry, lspec))
    return out


def uncertainty_path(spec: SweepSpec, spec_path: str | Path) -> Path | None:
    """The spec's model file (``uncertainty``), absolute (relative to the spec's folder), or None."""
    if not spec.uncertainty:
        return None
    p = Path(spec.uncertainty)
    return p if p.is_absolute() else Path(spec_path).resolve().parent / p


def law_configs(spec: SweepSpec, scenario, spec_path: str | Path) -> list[tuple[str, Any]]:
    """(label, gains struct) per law of the spec, in order: the scenario's gains of the law, then
    its gains file, then the entry's ``gains`` (ConfigError naming the law and field)."""
    base_dir = Path(spec_path).resolve().parent
    out, seen = [], set()
    for i, (entry, lspec) in enumerate(spec_laws(spec, spec_path)):
        name = entry.name or lspec.name
        where = f"laws[{i}] ({name})"
        if name in seen:
            raise ConfigError(f"{spec_path}: {where}: the name {name!r} is used twice")
        seen.add(name)
        doc = msgspec.to_builtins(scenario.gains(lspec))
        if entry.file:
            doc.update(read_gains_file(base_dir / entry.file, lspec.name))
        doc.update(entry.gains)
        doc["law"] = lspec.name
        try:
            cfg = msgspec.convert(doc, lspec.gains, strict=True)
        except (msgspec.ValidationError, ValueError) as e:
            raise ConfigError(f"{spec_path}: {where}: {e}") from None
        out.append((name, cfg))
    return out


def read_gains_file(path: str | Path, law: str | None = None) -> dict[str, Any]:
    """The gain fields of a gains file (``law = "ibc"`` and the law's fields; written by
    ``twotank tune``), without the ``law`` tag; ConfigError if it names another law than ``law``."""
    doc = read_toml(path)
    tag = doc.pop("law", None)
    if law is not None and tag is not None and tag != law:
        raise ConfigError(f"{path}: a gains file of law {tag!r}, used for law {law!r}")
    return doc


@dataclass
class Design:
    """The variants of a sweep: ``values[key]`` (n_total,) per varied key, ``draw`` (n_total,)
    the random-draw index of each variant (its noise key), ``point`` (n_total,) its design point."""

    keys: list[str]
    values: dict[str, np.ndarray]
    draw: np.ndarray
    point: np.ndarray

    @property
    def n(self) -> int:
        return int(self.draw.shape[0])


def _draw(d, rng: np.random.Generator, n: int) -> np.ndarray:
    if type(d) is Uniform:
        return rng.uniform(d.low, d.high, n)
    if type(d) is LogUniform:
        return np.exp(rng.uniform(math.log(d.low), math.log(d.high), n))
    if type(d) is Normal:
        x = rng.normal(d.mean, d.std, n)
        lo = -math.inf if d.low is None else d.low
        hi = math.inf if d.high is None else d.high
        bad = (x < lo) | (x > hi)
        while bad.any():
            x[bad] = rng.normal(d.mean, d.std, int(bad.sum()))
            bad = (x < lo) | (x > hi)
        return x
    raise TypeError(d)


def design(spec: SweepSpec) -> Design:
    """The variants of ``spec``: axes (grid, list) crossed, random draws repeated at each point."""
    rng = np.random.default_rng([spec.seed, 1])
    axes = [(k, d.values()) for k, d in spec.vary.items() if type(d) in (Grid, ListOf)]
    rand = {k: _draw(d, rng, spec.variants) for k, d in spec.vary.items() if type(d) not in (Grid, ListOf)}
    points = list(itertools.product(*[v for _, v in axes])) or [()]
    nv = spec.variants
    values: dict[str, np.ndarray] = {}
    for k in spec.vary:
        if k in rand:
            values[k] = np.tile(rand[k], len(points))
        else:
            i = [a for a, _ in axes].index(k)
            values[k] = np.repeat(np.array([p[i] for p in points], dtype=np.float64), nv)
    if DELAY_KEY in values:
        values[DELAY_KEY] = np.round(values[DELAY_KEY])
    draw = np.tile(np.arange(nv), len(points))
    point = np.repeat(np.arange(len(points)), nv)
    return Design(list(spec.vary), values, draw, point)


__all__ = ["Design", "Dist", "Grid", "Key", "LawEntry", "ListOf", "LogUniform", "Normal", "SweepSpec",
           "Uniform", "classify", "design", "law_configs", "load_spec", "read_gains_file", "scenario_ref", "spec_laws"]
