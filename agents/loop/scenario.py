"""Scenario files (``deploy/scenarios/*.toml``): what an experiment is, as typed structs.

A scenario names the plant (a preset plus overrides), the controller's model of it (which may
differ: the real rig never matches its model), the sample period, duration, initial levels, the
reference profile and the disturbance events. Decoded by :mod:`agents.core.config`, so a
misspelled or missing field is an error naming the field and the file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Iterable, Mapping

import msgspec
import numpy as np
from msgspec import Meta

from agents.kernels.laws import LawFile, LawSource, LawSpec, absolute as law_absolute, file_source, get as law_of
from agents.kernels.laws import names as law_names, read_ref, resolve as resolve_law
from agents.core.config import (MAX_DISTURBANCES, ConfigError, FileRef, apply_overrides, decode, include_file, load,
                                parse_value, read_toml_ref)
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

_model_cache: dict[tuple[str, int, int], tuple[PlantParams, FileRef]] = {}


def load_model_file(path: str | Path) -> PlantParams:
    """The PlantParams of a model file (validated); ConfigError naming the file and the field."""
    return _model_file(path)[0]


def model_file_ref(path: str | Path, role: str = "model") -> FileRef:
    """The FileRef of a model file, as :func:`load_model_file` read it (read once per version of it)."""
    return msgspec.structs.replace(_model_file(path)[1], role=role)


def _model_file(path: str | Path) -> tuple[PlantParams, FileRef]:
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        raise ConfigError(f"model file {p}: no such file") from None
    key = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    hit = _model_cache.get(key)
    if hit is not None:
        return hit
    doc, ref = read_toml_ref(p, "model")
    mf = decode(doc, ModelFile, str(p))
    try:
        base = preset(mf.preset or DEFAULT_PRESET)
    except ValueError as e:
        raise ConfigError(f"{p}: preset: {e}") from None
    changes = {f: getattr(mf, f) for f in PlantParams.__struct_fields__ if getattr(mf, f) is not None}
    try:
        params = msgspec.structs.replace(base, **changes)
    except ValueError as e:  # PlantParams' checks name the field
        raise ConfigError(f"{p}: {e}") from None
    _model_cache[key] = (params, ref)
    return params, ref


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




class PendingGains(msgspec.Struct, frozen=True):
    """The gains of a law file that this process reads but does not run (a deploy file's, loaded by
    every process of a run: only its controller runs the law): ``fields`` as given (the scenario's
    ``[controllers.<law>]`` table, its gains file, the deploy file's ``gains`` over them; field
    names checked where the file's source says its fields), typed into the law's gains struct by
    :meth:`Scenario.gains` where the law is run; ``source``: the file they are named in (for the
    error that names a bad one)."""

    law: str
    fields: dict[str, Any]
    source: str

    def typed(self, spec: LawSpec):
        """The gains struct of law ``spec`` (run here) from these fields; ConfigError naming the
        file and the field on a bad one."""
        return decode({**self.fields, "law": spec.name}, spec.gains, self.source, at=f"controllers.{self.law}")


#: Samples one run may hold at most (duration_s / ts_s): what every part of the lab keeps per sample
#: (the trace, the recording, the metrics, the in-process loop's arrays) stays within memory. 10^7
#: is 11.6 days at Ts = 0.1 s, 27.8 h at Ts = 0.01 s.
MAX_SAMPLES = 10_000_000


class Scenario(msgspec.Struct, **_Cfg):
    """One experiment. Times in s, levels in cm. ``model`` None: the controller's model is the
    plant's preset without the scenario's overrides (so plant overrides are model mismatch).
    At most MAX_SAMPLES samples (duration_s / ts_s)."""

    name: str
    reference: ReferenceProfile
    description: str = ""
    duration_s: Annotated[float, Meta(gt=0.0, le=1e7)] = 1000.0
    ts_s: Annotated[float, Meta(gt=0.0, le=10.0)] = 0.1
    substeps: Annotated[int, Meta(ge=1, le=1000)] = 1
    initial: Initial = Initial()
    plant: PlantSpec = PlantSpec()  # type: ignore[valid-type]
    model: PlantSpec | None = None  # type: ignore[valid-type]
    disturbances: Annotated[list[DisturbanceEvent], Meta(max_length=MAX_DISTURBANCES)] = []
    #: per-law gains, ``[controllers.<law>]`` tables (e.g. ``[controllers.ntsmc] phi_boundary = 0.05``),
    #: typed at load into each law's gains struct (:func:`load_scenario`) — a law file read but not
    #: run here: :class:`PendingGains`, typed where it runs; a law without a table runs with its
    #: defaults (the paper's gains)
    controllers: dict[str, Any] = {}
    sensors: Sensors = Sensors()
    #: the laws ``twotank simulate`` runs when no --controller is given (empty: ntsmc, bc, ibc):
    #: registered names or law files (``{ file = "my_pi.py" }``, relative to the scenario file)
    laws: list[str | LawFile] = []

    def __post_init__(self):
        if self.n_samples > MAX_SAMPLES:
            raise ValueError(f"duration_s = {self.duration_s:g} s at ts_s = {self.ts_s:g} s is {self.n_samples:,} samples, "
                             f"more than the {MAX_SAMPLES:,} a run may hold: shorten the run or lengthen ts_s")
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
        for name, g in self.controllers.items():
            if not isinstance(g, msgspec.Struct):  # decoded without load_scenario, which types them
                raise ValueError(f"controllers.{name}: an untyped gains table (load scenarios with load_scenario)")

    @property
    def n_samples(self) -> int:
        """Number of control periods in the run (samples 0..n-1; the plant reports sample n last)."""
        return int(round(self.duration_s / self.ts_s))

    def plant_params(self) -> PlantParams:
        """The true plant."""
        return resolve_plant(self.plant)

    def gains(self, law: str | LawSpec):
        """The gains struct of control law ``law`` (a registered name, or a LawSpec: a law file's):
        the scenario's ``[controllers.<law>]`` table (typed at load, or now: a law file's
        :class:`PendingGains`), else the law's defaults. ValueError on an unknown law, ConfigError
        naming a bad gain."""
        spec = law if isinstance(law, LawSpec) else law_of(law)
        g = self.controllers.get(spec.name)
        if g is None:
            return spec.gains()
        if isinstance(g, PendingGains):
            return g.typed(spec)
        if type(g) is not spec.gains:
            raise ValueError(f"controllers.{spec.name}: typed for another law of that name ({type(g).__name__}, "
                             f"not {spec.gains.__name__})")
        return g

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


def absolute_file_overrides(overrides, cwd: str | Path | None = None) -> list[str]:
    """``--set`` items naming a file made absolute against ``cwd`` (default: the working
    directory: a file named on the command line is relative to it), so that processes started
    elsewhere (the launcher's agents) read the file the user meant: a key whose last part is
    ``file`` (``plant.file=``, ``controllers.ibc.file=``, ``rigs.0.agents.controller.gains.file=``)
    and an inline table with a ``file`` (``model={ file = "..." }``, ``rigs.0.agents.c.law={ file = "..." }``).
    Other items are kept as they are."""
    base = Path(cwd) if cwd is not None else Path.cwd()
    out = []
    for item in overrides:
        key, sep, value = item.partition("=")
        k = key.strip()
        v = parse_value(value.strip()) if sep else None
        if k.split(".")[-1] == "file" and isinstance(v, str) and v and not Path(v).is_absolute():
            item = f"{k}={json.dumps(str((base / v).resolve()))}"
        elif isinstance(v, dict) and isinstance(v.get("file"), str) and v["file"] and not Path(v["file"]).is_absolute():
            table = {**v, "file": str((base / v["file"]).resolve())}
            item = f"{k}={{ " + ", ".join(f"{f} = {json.dumps(x)}" for f, x in table.items()) + " }"
        out.append(item)
    return out


def _absolute_files(doc: dict[str, Any], base: Path) -> None:
    """The paths a scenario document names (model files, gains files, law files) made absolute
    against ``base``, the scenario file's folder (in place)."""
    for section in ("plant", "model"):
        table = doc.get(section)
        if isinstance(table, dict) and isinstance(table.get("file"), str) and table["file"]:
            table["file"] = str((base / table["file"]).resolve())
    ctl = doc.get("controllers")
    for table in ctl.values() if isinstance(ctl, dict) else ():
        if isinstance(table, dict) and isinstance(table.get("file"), str) and table["file"]:
            table["file"] = str((base / table["file"]).resolve())
    if isinstance(doc.get("laws"), list):
        doc["laws"] = [{**x, "file": law_absolute(LawFile(x["file"]), base).file}
                       if isinstance(x, dict) and isinstance(x.get("file"), str) else x for x in doc["laws"]]


def _named_laws(doc: dict[str, Any], path: Path, files: list[FileRef], run: bool) -> dict[str, LawSpec | LawSource]:
    """The law files of the scenario's ``laws`` list (name -> LawSpec; ``run`` False: read, not
    run, name -> LawSource), its names checked."""
    out: dict[str, LawSpec | LawSource] = {}
    named = doc.get("laws")
    for i, ref in enumerate(named if isinstance(named, list) else ()):
        try:
            if isinstance(ref, str):
                if ref not in law_names():
                    law_of(ref)  # ValueError naming it and the registered laws
            elif isinstance(ref, dict):
                law = resolve_law(ref, path.parent) if run else read_ref(ref, path.parent)
                out[law.name] = law
                files.append(law_file_ref(law, ref["file"]))
        except ValueError as e:
            raise ConfigError(f"{path}: laws[{i}]: {e}") from None
    return out


def law_file_ref(law: LawSpec | LawSource, file: str | Path) -> FileRef:
    """The FileRef of the law file ``file`` (absolute) as this process read it (role "law file")."""
    return FileRef.of(file, "law file", file_source(str(Path(file).resolve())), law=law.name)


def gain_fields(law: LawSpec | LawSource) -> tuple[str, ...] | None:
    """The names of a law's gains: its gains struct's fields, or what a law file's source says of
    them (None: it does not say them all, so they are checked where the law runs)."""
    return law.fields if isinstance(law, LawSource) else tuple(law.gains.__struct_fields__)


def check_gain_names(law: LawSpec | LawSource, given, where: str) -> None:
    """ConfigError at ``where`` naming a field of ``given`` that is no gain of ``law`` (where its fields are known)."""
    fields = gain_fields(law)
    unknown = sorted(set(given) - set(fields) - {"law"}) if fields is not None else []
    if unknown:
        raise ConfigError(f"{where}: law {law.name!r} has no gain {unknown[0]!r} (fields: {', '.join(fields)})")


def _typed_gains(ctl: Any, known: dict[str, LawSpec | LawSource], extra: Mapping[str, dict[str, Any]], path: Path,
                 files: list[FileRef]) -> dict[str, Any]:
    """``[controllers.<law>]`` tables typed into each law's gains struct: the scenario's table (a
    gains file it names first, its own fields over it), then ``extra[law]`` over that (a deploy
    file's gains for the law). A law is a registered one or one of ``known`` (law files; one read
    but not run here gets :class:`PendingGains`)."""
    if ctl is not None and not isinstance(ctl, dict):
        raise ConfigError(f"{path}: controllers: expected a table of [controllers.<law>] tables")
    out: dict[str, Any] = {}
    for name in [*(ctl or {}), *(n for n in extra if n not in (ctl or {}))]:
        where = f"{path}: controllers.{name}"
        table = (ctl or {}).get(name, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: expected a table of the law's gains, got {table!r}")
        spec = known.get(name)
        if spec is None and name not in law_names():
            raise ConfigError(f"{where}: no law {name!r} (registered: {', '.join(law_names())}; a law file's "
                              f"gains go under its name once the file is named: -c FILE, law = {{ file = \"...\" }})")
        try:
            spec = spec or law_of(name)
        except ValueError as e:
            raise ConfigError(f"{where}: {e}") from None
        table, fref = include_file(table, path.parent, where, tag=("law", name))
        files += [fref] if fref is not None else []
        table = {**table, **extra.get(name, {})}
        if table.get("law", name) != name:
            raise ConfigError(f"{where}: law = {table['law']!r} in the gains of law {name!r}")
        if isinstance(spec, LawSource):  # read, not run, here: typed where the law runs
            check_gain_names(spec, table, where)
            out[name] = PendingGains(name, {k: v for k, v in table.items() if k != "law"}, str(path))
            continue
        out[name] = decode({**table, "law": name}, spec.gains, str(path), at=f"controllers.{name}")
    return out


def read_scenario(name_or_path: str | Path, overrides: list[str] | tuple[str, ...] = (), *,
                  laws: Iterable[LawSpec | LawSource] = (), gains: Mapping[str, dict[str, Any]] | None = None,
                  model_file: str | Path | None = None,
                  run_law_files: bool = True) -> tuple[Scenario, tuple[FileRef, ...]]:
    """(the Scenario, the files it was read from: the scenario, its gains, model and law files).

    ``plant.file`` / ``model.file`` in the scenario file are relative to the scenario file; in an
    override, relative to the working directory. Both are stored absolute. A
    ``[controllers.<law>]`` table may name a gains file the same way (``file = "gains/ibc.toml"``,
    as ``twotank tune`` writes them): its fields are read in, the table's own fields over them;
    each table is typed into its law's gains struct here. ``laws``: law files named elsewhere (a
    deploy file's controller, ``-c FILE``, a sweep spec), whose tables are typed too (a law file
    read but not run here, a LawSource: :class:`PendingGains`); ``gains``: law name -> fields over
    its table (a deploy file's controller gains); ``model_file``: a model file replacing the
    scenario's ``[model]`` (a deploy file's ``[[rigs]] model``), before the overrides;
    ``run_law_files`` False: the law files of the scenario's ``laws`` list are read, not run (the
    deploy loader: the scenario's laws are what ``twotank simulate`` runs, not the deploy)."""
    path = find(name_or_path)
    doc, ref = read_toml_ref(path, "scenario")
    files = [ref]
    _absolute_files(doc, path.parent)
    if model_file is not None:
        doc["model"] = {"file": str(Path(model_file).resolve())}
    apply_overrides(doc, absolute_file_overrides(overrides))
    given = {s.name: s for s in laws}
    known = {**_named_laws(doc, path, files, run_law_files), **given}
    if "controllers" in doc or gains:
        doc["controllers"] = _typed_gains(doc.get("controllers"), known, gains or {}, path, files)
    scn = decode(doc, Scenario, str(path))
    for spec, role in ((scn.model, "model"), (scn.plant, "plant model")):
        if spec is not None and spec.file:
            files.append(model_file_ref(spec.file, role))
    return scn, tuple(files)


def load_scenario(name_or_path: str | Path, overrides: list[str] | tuple[str, ...] = (), **kw: Any) -> Scenario:
    """Load a scenario by path or name, with ``--set`` overrides (:func:`read_scenario`, without
    the files)."""
    return read_scenario(name_or_path, overrides, **kw)[0]


__all__ = ["MAX_SAMPLES", "ConfigError", "DisturbanceEvent", "Inflow", "Initial", "ModelFile", "Outlet", "PlantSpec",
           "ReferenceProfile", "Scenario", "Sensors", "absolute_file_overrides", "base_plant", "decode", "find",
           "UNCERTAIN", "Uncertainty", "PendingGains", "check_gain_names", "gain_fields", "law_file_ref",
           "load_model_file", "load_scenario", "model_file_ref", "read_model_file", "read_scenario", "resolve_plant"]
