"""The control laws: pure kernels, each u = law(sample, reference, state, params), and the resolver
that finds one by the name or the file it is given.

Every law is a :class:`LawSpec` (:mod:`agents.kernels.laws.base`):

- ``gains``: its config, a frozen msgspec Struct tagged by ``law`` (``tag = "<its name>",
  tag_field = "law"``), every field defaulted (the built-in laws: to the paper's value) with its
  unit in its name, unknown fields rejected, checked on construction (subclass
  :class:`agents.kernels.laws.base.LawGains`: the pump clamp ``u_min_v``/``u_max_v`` and the level
  floor ``h_floor_cm`` every law has).
- ``prepare(gains, model, ts_s) -> P``: precomputed constants (a NamedTuple of floats) from the
  gains, the controller's model coefficients (``agents.kernels.plant.model.Coeffs``, possibly mismatched
  with the plant) and the sample period ts_s (s). Pure; ValueError naming a bad gain and its value.
- ``init(P, sample) -> state``: the law's initial state, a tuple (``()`` if stateless).
- ``bumpless(P, sample, reference, u_target) -> state`` (optional, None for stateless laws, which
  are bumpless by nature): the state whose first ``step`` on (sample, reference) outputs
  ``u_target`` (V, clipped into the pump range first, so the state stays within what the
  anti-windup allows) — how a controller restarted mid-run takes over without a bump.
- ``step(sample, reference, state, P) -> (u, new_state, internals)``: ``sample`` has ``.h1``,
  ``.h2`` (cm) and ``.t`` (s, the sample's experiment time: what an open-loop law such as
  ``staircase`` reads), ``reference`` has ``.r`` (cm), ``.r_dot`` (cm/s), ``.r_ddot`` (cm/s²); ``u`` is
  the pump voltage (V), clamped to [u_min_v, u_max_v]; ``internals`` maps the names in
  ``internals`` to floats.

Each step runs on plain floats (the single-run fast path, no numpy per call) or on numpy arrays
of shape (n,) (a batch of variants), elementwise identical. The derivations are in each module's
docstring and in docs/laws.md.

Where laws come from. A law is registered through the entry-point group ``twotank.laws``
(:mod:`agents.core.plugins`; this project's ten in its ``pyproject.toml``, another package's in
its own): the entry point names a LawSpec object or a module that is a law (module-level
``GAINS``, ``prepare``, ``init``, ``step``, ``INTERNALS``, optional ``bumpless``). Or a law is a
user's file, named where a law is named (CONVENTIONS.md): ``law = { file = "my_pi.py" }``
(optionally ``attr = "MyPI"``: that object of the file, a LawSpec or a law-like class), relative
to the file that names it; ``-c path/to/my_pi.py[:MyPI]`` on the command line. A law's name is
its gains' tag, the ``<law>`` of ``[controllers.<law>]`` and ``--set controllers.<law>.FIELD``.

The resolver (what the loaders, the CLI and ``twotank law check`` call): :func:`names`,
:func:`get` (a registered name), :func:`load_file` (a file), :func:`resolve` (either, as a config
gives it), :func:`read_file` / :func:`read_ref` (a file read, not run: a
:class:`~agents.kernels.laws.source.LawSource`, what a deploy file's loader keeps in every process
but the one that runs the law), :func:`parse_ref` (the command line's ``-c`` value),
:func:`absolute` (a reference with its file made absolute), :func:`spec_of` (the law of a gains
struct, in any process), :func:`as_spec` (the contract's shape checked on any object),
:func:`file_source` (the bytes of a law file this process read, which its import runs: their
SHA-256 goes into the manifest). A law file is imported as the module
``agents.kernels.laws.file_<hex of its absolute path>``, so that a worker process unpickling its
gains (a sweep's, a tune's) imports the same file by that name.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
import traceback
from pathlib import Path
from typing import Any, Union

import msgspec

from agents.core import plugins
from agents.core.config import ConfigError
from agents.kernels.laws import observer
from agents.kernels.laws.base import LawSpec
from agents.kernels.laws.source import LawFileError, LawSource, read as read_source


class LawFile(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A law in a user's file: ``law = { file = "my_pi.py" }`` (relative to the file naming it);
    ``attr``: the object of the file that is the law (default: the module itself, or its one
    LawSpec)."""

    file: str
    attr: str = ""


#: How a config names a law: a registered name, or a file.
LawRef = Union[str, LawFile]


_LOADED: dict[str, LawSpec] = {}                 # registered name -> its law
_BY_GAINS: dict[type, LawSpec] = {}              # gains class -> its law (registered or a file's)
_FILES: dict[tuple[str, str], LawSpec] = {}      # (absolute path, attr) -> the file's law
_NAMED: dict[tuple[str, str], str] = {}          # (absolute path, attr) -> its law's name, as its source says
_SOURCES: dict[str, bytes] = {}                  # absolute path -> the bytes read (what its module runs)
_OBSERVED: dict[type, LawSpec] = {}              # gains class -> the law with h2 from the observer
_PREFIX = __name__ + ".file_"                    # a law file's module: _PREFIX + hex(absolute path)
_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-")


# ---------------------------------------------------------------------------------------------
# Registered laws (entry points).


def names() -> list[str]:
    """The registered laws' names (entry points ``twotank.laws``; nothing imported)."""
    return plugins.names(plugins.LAWS_GROUP)


def get(name: str) -> LawSpec:
    """The registered law called ``name`` (its module imported on first use); ValueError listing
    the registered names (and how to name a file, when ``name`` looks like one)."""
    spec = _LOADED.get(name)
    if spec is not None:
        return spec
    if name not in plugins.entry_points(plugins.LAWS_GROUP):
        hint = (f"; a law in a file is named law = {{ file = \"{name}\" }} (in a TOML file) or -c {name} "
                f"(on the command line)" if name.endswith(".py") or "/" in name else "")
        raise ValueError(f"unknown control law {name!r}; known: {', '.join(names())}{hint}")
    obj = plugins.load(plugins.LAWS_GROUP, name, "control law")
    spec = as_spec(obj, f"control law {name!r} ({plugins.entry_points(plugins.LAWS_GROUP)[name].value})")
    if spec.name != name:
        raise ConfigError(f"control law {name!r} is registered under a name that is not its gains' tag "
                          f"{spec.name!r}: the entry point's name and the tag must be the same")
    _LOADED[name] = spec
    _BY_GAINS.setdefault(spec.gains, spec)
    return spec


def registered() -> dict[str, LawSpec]:
    """Every registered law, loaded (imports each one's module: for help texts and tests)."""
    return {n: get(n) for n in names()}


def law_config() -> Any:
    """The tagged union of every registered law's gains: msgspec decodes ``{"law": "bc",
    "k1_per_s": 0.032}`` into BCGains with it (``LawConfig``)."""
    return Union[tuple(s.gains for s in registered().values())]


#: Not stored: computed from the entry points when asked for (module ``__getattr__`` below).
LAWS: dict[str, LawSpec]  # name -> LawSpec of every registered law, loaded
LawConfig: Any            # the tagged union of their gains (law_config())


def __getattr__(attr: str) -> Any:
    """``LAWS`` (name -> LawSpec of every registered law) and ``LawConfig`` (the tagged union of
    their gains), computed from the entry points when asked for."""
    if attr == "LAWS":
        return registered()
    if attr == "LawConfig":
        return law_config()
    raise AttributeError(f"module {__name__!r} has no attribute {attr!r}")


# ---------------------------------------------------------------------------------------------
# The contract's shape.


def _member(obj, *attrs: str):
    for a in attrs:
        v = getattr(obj, a, None)
        if v is not None:
            return v
    return None


def _law_like(obj) -> bool:
    if obj is LawSpec:  # the descriptor's class itself (imported by a law file) is no law
        return False
    return isinstance(obj, LawSpec) or all(_member(obj, *a) is not None for a in
                                           (("GAINS", "gains"), ("prepare",), ("init",), ("step",)))


def as_spec(obj, where: str) -> LawSpec:
    """The LawSpec of a law object — a LawSpec, or a module / class / namespace with ``GAINS``
    (or ``gains``), ``prepare``, ``init``, ``step``, ``INTERNALS`` (or ``internals``) and
    optionally ``bumpless`` — with the shape of the contract checked (not its behaviour:
    ``twotank law check`` runs that). LawFileError naming ``where`` and what is missing or wrong."""
    if isinstance(obj, LawSpec):
        spec = obj
    else:
        parts = {"GAINS": _member(obj, "GAINS", "gains"), "prepare": _member(obj, "prepare"),
                 "init": _member(obj, "init"), "step": _member(obj, "step"),
                 "INTERNALS": _member(obj, "INTERNALS", "internals")}
        missing = [k for k, v in parts.items() if v is None]
        if missing:
            raise LawFileError(f"{where}: not a law: no {', '.join(missing)} (a law has GAINS, prepare, init, "
                               f"step, INTERNALS and optionally bumpless; see docs/laws.md)")
        gains = parts["GAINS"]
        name = getattr(getattr(gains, "__struct_config__", None), "tag", None)
        spec = LawSpec(name if isinstance(name, str) else "", gains, parts["prepare"], parts["init"],
                       parts["step"], parts["INTERNALS"], _member(obj, "bumpless"))
    _check_shape(spec, where)
    return spec if type(spec.internals) is tuple else spec._replace(internals=tuple(spec.internals))


def _check_shape(spec: LawSpec, where: str) -> None:
    g = spec.gains
    if not (isinstance(g, type) and issubclass(g, msgspec.Struct)):
        raise LawFileError(f"{where}: GAINS must be a msgspec.Struct class (subclass "
                           f"agents.kernels.laws.base.LawGains), got {g!r}")
    cfg = g.__struct_config__
    if cfg.tag_field != "law" or not isinstance(cfg.tag, str):
        raise LawFileError(f"{where}: {g.__name__} must be tagged with the law's name: "
                           f"class {g.__name__}(LawGains, tag=\"my_law\", tag_field=\"law\")")
    if not cfg.tag or not set(cfg.tag) <= _NAME_CHARS:
        raise LawFileError(f"{where}: the law's name (its gains' tag) {cfg.tag!r} must be letters, digits, "
                           f"'_' and '-' (it is a dotted --set key's part)")
    if spec.name != cfg.tag:
        raise LawFileError(f"{where}: LawSpec name {spec.name!r} is not its gains' tag {cfg.tag!r}")
    lacking = [f for f in ("u_min_v", "u_max_v") if f not in g.__struct_fields__]
    if lacking:
        raise LawFileError(f"{where}: {g.__name__} has no {', '.join(lacking)} (the pump clamp every law "
                           f"has: subclass agents.kernels.laws.base.LawGains)")
    for n in ("prepare", "init", "step"):
        if not callable(getattr(spec, n)):
            raise LawFileError(f"{where}: {n} must be a function, got {getattr(spec, n)!r}")
    if spec.bumpless is not None and not callable(spec.bumpless):
        raise LawFileError(f"{where}: bumpless must be a function or None, got {spec.bumpless!r}")
    if isinstance(spec.internals, str) or not all(isinstance(k, str) for k in spec.internals):
        raise LawFileError(f"{where}: INTERNALS must be a tuple of names (str), got {spec.internals!r}")


# ---------------------------------------------------------------------------------------------
# Law files.


class _FileLoader:
    """Runs a law file as a module, from the bytes this process read of it (:func:`read_file`: the
    bytes whose SHA-256 the manifest has; read now if not yet); no bytecode is written next to the
    user's file."""

    def __init__(self, path: str):
        self.path = path

    def create_module(self, spec):
        return None

    def exec_module(self, module) -> None:
        data = _SOURCES.get(self.path)
        if data is None:
            data = _SOURCES[self.path] = Path(self.path).read_bytes()
        module.__file__ = self.path
        exec(compile(data, self.path, "exec", dont_inherit=True), module.__dict__)


class _FileFinder:
    """Finds ``agents.kernels.laws.file_<hex>``: the law file whose absolute path the hex spells
    (installed when this package is imported, so any process, e.g. a spawned sweep worker, imports
    a law file's module, and unpickles its gains, by that name)."""

    @staticmethod
    def find_spec(fullname: str, path=None, target=None):
        if not fullname.startswith(_PREFIX):
            return None
        try:
            file = bytes.fromhex(fullname[len(_PREFIX):]).decode("utf-8")
        except ValueError:
            return None
        return importlib.util.spec_from_loader(fullname, _FileLoader(file), origin=file)


if not any(isinstance(f, _FileFinder) for f in sys.meta_path):
    sys.meta_path.append(_FileFinder())


def module_name(path: str | Path) -> str:
    """The module name a law file (absolute path) is imported as."""
    return _PREFIX + str(path).encode("utf-8").hex()


def _line_in(exc: BaseException, path: str) -> str:
    """ " (line N)": the last line of the law file in the exception's traceback, if any."""
    lines = [f.lineno for f in traceback.extract_tb(exc.__traceback__) if f.filename == path]
    return f" (line {lines[-1]})" if lines else ""


def _import(p: str):
    """The module of law file ``p`` (imported once per process); LawFileError on any failure."""
    name = module_name(p)
    try:
        return importlib.import_module(name)
    except SyntaxError as e:
        sys.modules.pop(name, None)
        raise LawFileError(f"law file {p}: does not import: SyntaxError: {e.msg} (line {e.lineno})") from None
    except (Exception, SystemExit) as e:  # the user's code: whatever it raises is one line, named
        sys.modules.pop(name, None)
        raise LawFileError(f"law file {p}: does not import: {type(e).__name__}: {e}{_line_in(e, p)}") from None


def _pick(mod, attr: str, where: str):
    """The object of a law file's module that is its law: ``attr``, else the module, else its one LawSpec."""
    if attr:
        if not hasattr(mod, attr):
            have = ", ".join(k for k, v in vars(mod).items() if _law_like(v) and not k.startswith("_")) or "no law"
            raise LawFileError(f"{where}: no {attr!r} in the file (it has: {have})")
        return getattr(mod, attr)
    if _law_like(mod):
        return mod
    specs = [k for k, v in vars(mod).items() if isinstance(v, LawSpec)]
    if len(specs) == 1:
        return getattr(mod, specs[0])
    if specs:
        raise LawFileError(f"{where}: several laws ({', '.join(specs)}): name one, {mod.__file__}:{specs[0]} "
                           f"or attr = \"{specs[0]}\"")
    return mod  # as_spec names what is missing


def _absolute_path(path: str | Path, base_dir: str | Path | None) -> Path:
    p = Path(path).expanduser()
    return (p if p.is_absolute() else Path(base_dir if base_dir is not None else Path.cwd()) / p).resolve()


def read_file(path: str | Path, attr: str = "", *, base_dir: str | Path | None = None) -> LawSource:
    """The law file ``path`` (relative to ``base_dir``, default the working directory) read, not
    run (:mod:`agents.kernels.laws.source`): what a loader that names a law it does not run keeps
    (its bytes, which this process's import of it runs, their SHA-256; its name and gains' fields as
    its source says them). LawFileError, one line naming the file: no such file, not Python, no
    name its source says, a registered law's name."""
    src = read_source(_absolute_path(path, base_dir), attr).named()
    if src.name in plugins.entry_points(plugins.LAWS_GROUP):
        raise LawFileError(f"{src.where}: its law's name {src.name!r} (its gains' tag) is a registered law's: "
                           f"tag its gains with another name")
    _SOURCES[src.path] = src.data
    _NAMED[(src.path, attr)] = src.name
    return src


def load_file(path: str | Path, attr: str = "", *, base_dir: str | Path | None = None) -> LawSpec:
    """The law in the file ``path`` (relative to ``base_dir``, default the working directory),
    ``attr`` the object in it (see :class:`LawFile`); imported once per process, from the bytes
    this process read of it (:func:`read_file`). LawFileError, one line naming the file: no such
    file, it does not import (the exception and its line), it is no law (what is missing), its name
    is a registered law's, or not the one its source was read to say."""
    p = _absolute_path(path, base_dir)
    key = (str(p), attr)
    hit = _FILES.get(key)
    if hit is not None:
        return hit
    where = f"law file {p}" + (f":{attr}" if attr else "")
    if str(p) not in _SOURCES:  # not read yet: read (and parsed: a syntax error names its line) now
        _SOURCES[str(p)] = read_source(p, attr).data
    spec = as_spec(_pick(_import(str(p)), attr, where), where)
    if spec.name in plugins.entry_points(plugins.LAWS_GROUP):
        raise LawFileError(f"{where}: its law's name {spec.name!r} (its gains' tag) is a registered law's: "
                           f"tag its gains with another name")
    said = _NAMED.get(key)
    if said is not None and said != spec.name:
        raise LawFileError(f"{where}: its law is named {spec.name!r} when it runs, but {said!r} as its source "
                           f"reads (the name its gains are found by): make the gains' tag that literal")
    _FILES[key] = spec
    _BY_GAINS[spec.gains] = spec
    return spec


def file_source(path: str | Path) -> bytes:
    """The bytes this process read of law file ``path`` (absolute): what its module runs here
    (KeyError: neither read nor loaded)."""
    return _SOURCES[str(path)]


def file_sha256(path: str | Path) -> str:
    """The SHA-256 (hex) of the bytes this process read of law file ``path`` (absolute)."""
    return hashlib.sha256(file_source(path)).hexdigest()


# ---------------------------------------------------------------------------------------------
# References: what configs and the command line give.


def parse_ref(text: str) -> LawRef:
    """The command line's ``-c`` value as a reference: a value ending in ``.py`` or holding ``/``
    is a file (``path/to/my_pi.py``; ``my_pi.py:MyPI`` names the object ``MyPI`` of it), anything
    else a registered name."""
    t = text.strip()
    head, sep, attr = t.rpartition(":")
    if sep and head.endswith(".py") and attr.isidentifier():
        return LawFile(head, attr)
    if t.endswith(".py") or "/" in t:
        return LawFile(t)
    return t


def absolute(ref: LawRef, base_dir: str | Path | None = None) -> LawRef:
    """``ref`` with its file (if it names one) absolute: relative to ``base_dir`` (the folder of the
    file naming it; default the working directory)."""
    if isinstance(ref, LawFile):
        p = Path(ref.file).expanduser()
        if not p.is_absolute():
            p = Path(base_dir if base_dir is not None else Path.cwd()) / p
        return LawFile(str(p.resolve()), ref.attr)
    return ref


def resolve(ref: LawRef | dict, base_dir: str | Path | None = None) -> LawSpec:
    """The law a reference names: a registered name, a :class:`LawFile` (relative to ``base_dir``)
    or its TOML table ``{file = "...", attr = "..."}``. ValueError (LawFileError) naming it."""
    if isinstance(ref, dict):
        ref = _law_file(ref)
    if isinstance(ref, LawFile):
        return load_file(ref.file, ref.attr, base_dir=base_dir)
    if isinstance(ref, str):
        return get(ref)
    raise ValueError(f"a law is a registered name or {{ file = \"...\" }}, got {ref!r}")


def read_ref(ref: LawRef | dict, base_dir: str | Path | None = None) -> LawSpec | LawSource:
    """What a loader that names a law without running it keeps (a deploy file's, in every process
    of a run): a registered name's LawSpec (an installed law: imported, as :func:`get` does), a
    law file read, not run (:func:`read_file`; :func:`resolve` runs it where the law runs).
    ValueError (LawFileError) naming it."""
    if isinstance(ref, dict):
        ref = _law_file(ref)
    if isinstance(ref, LawFile):
        return read_file(ref.file, ref.attr, base_dir=base_dir)
    return resolve(ref, base_dir)


def _law_file(table: dict) -> LawFile:
    try:
        return msgspec.convert(table, LawFile, strict=True)
    except msgspec.ValidationError as e:
        raise ConfigError(f"law = {table!r}: {e} (a law file is law = {{ file = \"my_pi.py\" }})") from None


def label(ref: LawRef) -> str:
    """How a reference reads in a message: the name, or ``path[:attr]``."""
    return ref.file + (f":{ref.attr}" if ref.attr else "") if isinstance(ref, LawFile) else ref


def spec_of(gains) -> LawSpec:
    """The law a gains struct configures: its class's law (a registered one by its tag, or the
    file whose module defines the class, imported again in a fresh process); for a model-based law
    with ``h2_from = "observer"`` the same law with h2 from the observer (agents/kernels/laws/observer.py)."""
    cls = type(gains)
    spec = _BY_GAINS.get(cls) or _spec_of_class(cls)
    if getattr(gains, "h2_from", "sensor") == "observer":
        spec = _OBSERVED.get(cls) or _OBSERVED.setdefault(cls, observer.observed(spec))
    return spec


def _spec_of_class(cls: type) -> LawSpec:
    mod = sys.modules.get(cls.__module__)
    if cls.__module__.startswith(_PREFIX) and mod is not None:  # a law file's class (a worker unpickled it)
        if _member(mod, "GAINS", "gains") is cls:
            return load_file(mod.__file__)
        for k, v in vars(mod).items():
            if not k.startswith("_") and _law_like(v) and _member(v, "GAINS", "gains") is cls:
                return load_file(mod.__file__, k)
    tag = getattr(getattr(cls, "__struct_config__", None), "tag", None)
    spec = get(tag) if isinstance(tag, str) and tag in names() else None
    if spec is None or spec.gains is not cls:
        raise ValueError(f"{cls.__name__} configures no known law (a registered law's gains, or a law file's)")
    return spec


__all__ = ["LawFile", "LawFileError", "LawRef", "LawSource", "LawSpec", "absolute", "as_spec", "file_sha256",
           "file_source", "get", "label", "law_config", "load_file", "module_name", "names", "parse_ref", "read_file",
           "read_ref", "registered", "resolve", "spec_of"]
