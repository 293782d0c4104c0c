"""Scenario files (``deploy/scenarios/*.toml``): what an experiment is, as typed structs.

A scenario names the plant (a preset plus overrides), the controller's model of it (which may
differ: the real rig never matches its model), the sample period, duration, initial levels, the
reference profile and the disturbance events. Decoded by :mod:`agents.core.config`, so a
misspelled or missing field is an error naming the field and the file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import msgspec
import numpy as np
from msgspec import Meta

from agents.kernels.laws import LAWS
from agents.kernels.laws import get as law_of
from agents.core.config import ConfigError, apply_overrides, decode, include_file, load, parse_value, read_toml
from agents.core.paths import DEPLOY_DIR
from agents.kernels.reference import DisturbanceEvent, Inflow, Outlet, ReferenceProfile
from agents.kernels.plant.model import PlantParams, preset

_Cfg = dict(frozen=True, forbid_unknown_fields=True)


DEFAULT_PRESET = "paper-fit"


def _spec_fields():
    fields = [("preset", str | None, None), ("file", str, "")]
    for name in PlantParams.__struct_fields__:
        fields.append((name, float | None, None))
    return fields


#: A plant in a scenario: its base — ``preset`` ("table1" or "paper-fit", the default) or ``file``
#: (a model file, see :class:`ModelFile`; relative to the file naming it; when given it replaces
#: the preset, so ``--set model.file=...`` works on any scenario) — and any PlantParams field to
#: override on top of the base.
PlantSpec = msgspec.defstruct("PlantSpec", _spec_fields(), module=__name__, **_Cfg)


class Sensors(msgspec.Struct, **_Cfg):
    """The level sensors of a simulated plant (:mod:`agents.kernels.plant.sensors`): what ``levels``
    carries is gain·(true level) + offset plus seeded Gaussian noise of ``noise_std_cm`` (cm,
    standard deviation), rounded to ``quantum_cm`` (cm; 0: no quantisation), the noise and quantum
    the same for both tanks. ``gain1`` / ``gain2`` (reading per cm of level) and ``offset1_cm`` /
    ``offset2_cm`` (cm) are each sensor's calibration error (what ``twotank calibrate`` would find;
    the identification can fit the offsets). ``seed`` seeds the noise (the same seed gives the same
    readings, in process or distributed). The defaults are ideal sensors: the readings are the true
    levels, bit for bit."""

    noise_std_cm: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.0
    quantum_cm: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.0
    seed: Annotated[int, Meta(ge=0, le=2**63 - 1)] = 0
    offset1_cm: Annotated[float, Meta(ge=-10.0, le=10.0)] = 0.0
    offset2_cm: Annotated[float, Meta(ge=-10.0, le=10.0)] = 0.0
    gain1: Annotated[float, Meta(gt=0.5, lt=2.0)] = 1.0
    gain2: Annotated[float, Meta(gt=0.5, lt=2.0)] = 1.0


#: The quantities a model file's ``[uncertainty]`` may name (what ``twotank identify`` fits), with
#: their units in the names: pump constant cm³/(s·V), outlet areas cm², pump dead zone V, sensor
#: offsets cm.
UNCERTAIN = ("Kp_cm3_s_V", "s1_cm2", "s2_cm2", "pump_dead_zone_v", "offset1_cm", "offset2_cm")


class Uncertainty(msgspec.Struct, **_Cfg):
    """What a model file's plant is not sure of: the fitted ``quantities`` (names of
    :data:`UNCERTAIN`), their estimates ``mean`` (each in its unit) and ``covariance`` (the
    products of their units; symmetric, positive semi-definite), as ``twotank identify`` writes
    them. The plants a tuning run, a sweep, a prediction or the safety gate sample are drawn from
    N(mean, covariance) (:func:`agents.loop.plants.plants_from_model`). ``ci95``: the 95 %
    half-widths (1.96·σ), informational."""

    quantities: list[str]
    mean: list[float]
    covariance: list[list[float]]
    ci95: list[float] = []

    def __post_init__(self):
        n = len(self.quantities)
        bad = [q for q in self.quantities if q not in UNCERTAIN]
        if bad:
            raise ValueError(f"uncertainty.quantities: unknown {', '.join(map(repr, bad))}; known: {', '.join(UNCERTAIN)}")
        if len(set(self.quantities)) != n or n == 0:
            raise ValueError(f"uncertainty.quantities: each quantity once, at least one (got {self.quantities})")
        if len(self.mean) != n or len(self.covariance) != n or any(len(r) != n for r in self.covariance):
            raise ValueError(f"uncertainty: mean must have {n} values and covariance be {n}×{n} (one per quantity)")
        c = np.array(self.covariance, dtype=float)
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(self.mean))):
            raise ValueError("uncertainty: mean and covariance must be finite numbers")
        if not np.allclose(c, c.T, rtol=1e-6, atol=1e-300):
            raise ValueError("uncertainty.covariance must be symmetric")
        w = np.linalg.eigvalsh(c) if n else np.zeros(0)
        if w.size and w.min() < -1e-9 * max(w.max(), 1e-300):
            raise ValueError(f"uncertainty.covariance must be positive semi-definite (an eigenvalue is {w.min():.3g})")


def _model_file_fields():
    fields = [("preset", str | None, None), ("description", str, ""),
              ("identification", dict[str, Any], {}), ("uncertainty", Uncertainty | None, None),
              ("sensors", Sensors | None, None)]
    for name in PlantParams.__struct_fields__:
        fields.append((name, float | None, None))
    return fields


#: A model file: the TOML of one plant's parameters, usable wherever a preset is (``plant.file``,
#: ``model.file``, ``--set model.file=...``, ``[[rigs]] model = ...`` in a deploy file). Its base
#: is ``preset`` (default paper-fit) and every PlantParams field it gives replaces the preset's;
#: ``description`` and the ``[identification]`` table (what ``twotank identify`` found: recordings,
#: intervals, residuals) are informational. What the plant is not sure of is ``[uncertainty]``
#: (:class:`Uncertainty`: the fitted quantities' mean and covariance) and ``[sensors]`` (the
#: scenario's :class:`Sensors` fields: the noise std and quantum the fit saw, the sensor offsets it
#: fitted): the one uncertainty format, read by ``twotank tune --uncertainty``, ``twotank sweep``,
#: ``twotank predict`` and the safety gate (:func:`agents.loop.plants.plants_from_model`); a plant
#: that uses the file (``plant.file``, ``model.file``) takes only its PlantParams fields. Unknown
#: fields are an error naming the file and field.
ModelFile = msgspec.defstruct("ModelFile", _model_file_fields(), module=__name__, **_Cfg)

_model_cache: dict[tuple[str, int, int], PlantParams] = {}


def load_model_file(path: str | Path) -> PlantParams:
    """The PlantParams of a model file (validated); ConfigError naming the file and the field."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        raise ConfigError(f"model file {p}: no such file") from None
    key = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    hit = _model_cache.get(key)
    if hit is not None:
        return hit
    mf = load(p, ModelFile)
    try:
        base = preset(mf.preset or DEFAULT_PRESET)
    except ValueError as e:
        raise ConfigError(f"{p}: preset: {e}") from None
    changes = {f: getattr(mf, f) for f in PlantParams.__struct_fields__ if getattr(mf, f) is not None}
    try:
        params = msgspec.structs.replace(base, **changes)
    except ValueError as e:  # PlantParams' checks name the field
        raise ConfigError(f"{p}: {e}") from None
    _model_cache[key] = params
    return params


def read_model_file(path: str | Path):
    """The whole :data:`ModelFile` of ``path`` (its plant fields, ``[uncertainty]``, ``[sensors]``,
    ``[identification]``), validated; ConfigError naming the file and the field."""
    load_model_file(path)  # the plant's own checks, with their messages
    return load(Path(path), ModelFile)


def resolve_plant(spec) -> PlantParams:
    """The PlantParams of a PlantSpec: its base (the preset, or the model file) with the given
    fields replaced (validated)."""
    base = base_plant(spec)
    changes = {f: getattr(spec, f) for f in PlantParams.__struct_fields__ if getattr(spec, f) is not None}
    return msgspec.structs.replace(base, **changes)


def base_plant(spec) -> PlantParams:
    """The base of a PlantSpec without its field overrides: its model file, or its preset."""
    return load_model_file(spec.file) if spec.file else preset(spec.preset or DEFAULT_PRESET)


class Initial(msgspec.Struct, **_Cfg):
    """Initial levels, cm (the paper starts both tanks at 4 cm)."""

    h1_cm: Annotated[float, Meta(ge=0.0, le=30.0)] = 4.0
    h2_cm: Annotated[float, Meta(ge=0.0, le=30.0)] = 4.0




def _controllers_struct():
    """``[controllers.<law>]`` tables: one optional gains table per law of the registry, decoded
    into that law's gains struct (the ``law`` tag is implied by the table's name)."""
    ident = {name: name.replace("-", "_") for name in LAWS}
    fields = [(ident[name], spec.gains | None, None) for name, spec in LAWS.items()]
    return msgspec.defstruct("Controllers", fields, rename={v: k for k, v in ident.items()},
                             module=__name__, **_Cfg)


#: Per-law gains of a scenario, e.g. ``[controllers.ntsmc] phi_boundary = 0.05``; a law without a
#: table runs with its defaults (the paper's gains).
Controllers = _controllers_struct()


class Scenario(msgspec.Struct, **_Cfg):
    """One experiment. Times in s, levels in cm. ``model`` None: the controller's model is the
    plant's preset without the scenario's overrides (so plant overrides are model mismatch)."""

    name: str
    reference: ReferenceProfile
    description: str = ""
    duration_s: Annotated[float, Meta(gt=0.0, le=1e7)] = 1000.0
    ts_s: Annotated[float, Meta(gt=0.0, le=10.0)] = 0.1
    substeps: Annotated[int, Meta(ge=1, le=1000)] = 1
    initial: Initial = Initial()
    plant: PlantSpec = PlantSpec()  # type: ignore[valid-type]
    model: PlantSpec | None = None  # type: ignore[valid-type]
    disturbances: list[DisturbanceEvent] = []
    controllers: Controllers = Controllers()  # type: ignore[valid-type]
    sensors: Sensors = Sensors()
    #: the laws ``twotank simulate`` runs when no --controller is given (empty: ntsmc, bc, ibc)
    laws: list[str] = []

    def __post_init__(self):
        # fail at load time on a bad preset, model file or value, naming the section it is in
        for where, spec in (("plant", self.plant), ("model", self.model)):
            if spec is None:
                continue
            if spec.preset is not None:
                try:
                    preset(spec.preset)
                except ValueError as e:
                    raise ValueError(f"{where}.preset: {e}") from None
            try:
                resolve_plant(spec)
            except ValueError as e:
                raise ValueError(f"{where}: {e}") from None
        for law in self.laws:
            law_of(law)  # ValueError naming the law and the known ones

    @property
    def n_samples(self) -> int:
        """Number of control periods in the run (samples 0..n-1; the plant reports sample n last)."""
        return int(round(self.duration_s / self.ts_s))

    def plant_params(self) -> PlantParams:
        """The true plant."""
        return resolve_plant(self.plant)

    def gains(self, law: str):
        """The gains struct of control law ``law`` (a registry name): the scenario's
        ``[controllers.<law>]`` table, else the law's defaults. ValueError on an unknown law."""
        spec = law_of(law)
        table = getattr(self.controllers, law.replace("-", "_"))
        return table if table is not None else spec.gains()

    def model_params(self) -> PlantParams:
        """The controller's model of the plant: ``[model]``, else the plant's base (its preset or
        model file) without the plant's field overrides."""
        if self.model is not None:
            return resolve_plant(self.model)
        return base_plant(self.plant)


SCENARIO_DIR = DEPLOY_DIR / "scenarios"


def find(name_or_path: str | Path) -> Path:
    """A scenario file: a path, or the name of one under deploy/scenarios (``paper-nominal``)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    q = SCENARIO_DIR / f"{name_or_path}.toml"
    if q.exists():
        return q
    known = ", ".join(sorted(f.stem for f in SCENARIO_DIR.glob("*.toml")))
    raise ConfigError(f"no scenario {str(name_or_path)!r}: give a path or one of: {known}")


#: The keys whose value is a model file path (``file = "..."``).
FILE_KEYS = ("plant.file", "model.file")


def absolute_file_overrides(overrides, cwd: str | Path | None = None) -> list[str]:
    """``--set`` items with a model-file path (``plant.file=``, ``model.file=``) made absolute
    against ``cwd`` (default: the working directory), so that processes started elsewhere (the
    launcher's agents) read the file the user meant. Other items are kept as they are."""
    base = Path(cwd) if cwd is not None else Path.cwd()
    out = []
    for item in overrides:
        key, sep, value = item.partition("=")
        k = key.strip()
        if sep and (k in FILE_KEYS or (k.startswith("controllers.") and k.endswith(".file") and k.count(".") == 2)):
            v = parse_value(value.strip())
            if isinstance(v, str) and v and not Path(v).is_absolute():
                item = f"{key.strip()}={json.dumps(str((base / v).resolve()))}"
        out.append(item)
    return out


def load_scenario(name_or_path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Load a scenario by path or name, with ``--set`` overrides.

    ``plant.file`` / ``model.file`` in the scenario file are relative to the scenario file; in an
    override, relative to the working directory. Both are stored absolute. A
    ``[controllers.<law>]`` table may name a gains file the same way (``file = "gains/ibc.toml"``,
    as ``twotank tune`` writes them): its fields are read in, the table's own fields over them."""
    path = find(name_or_path)
    doc = read_toml(path)
    for section in ("plant", "model"):
        table = doc.get(section)
        if isinstance(table, dict) and isinstance(table.get("file"), str) and table["file"]:
            table["file"] = str((path.parent / table["file"]).resolve())
    ctl = doc.get("controllers")
    if isinstance(ctl, dict):
        for table in ctl.values():
            if isinstance(table, dict) and isinstance(table.get("file"), str) and table["file"]:
                table["file"] = str((path.parent / table["file"]).resolve())
    apply_overrides(doc, absolute_file_overrides(overrides))
    ctl = doc.get("controllers")
    if isinstance(ctl, dict):
        for law, table in list(ctl.items()):
            ctl[law] = include_file(table, path.parent, f"{path}: controllers.{law}", tag=("law", law))
    return decode(doc, Scenario, str(path))


__all__ = ["ConfigError", "Controllers", "DisturbanceEvent", "Inflow", "Initial", "ModelFile", "Outlet", "PlantSpec",
           "ReferenceProfile", "Scenario", "Sensors", "absolute_file_overrides", "base_plant", "decode", "find",
           "UNCERTAIN", "Uncertainty", "load_model_file", "load_scenario", "read_model_file", "resolve_plant"]
