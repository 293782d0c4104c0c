"""One typed loader for every configuration file (scenarios, deploy files, rig configs).

TOML is decoded straight into msgspec Structs declared with ``forbid_unknown_fields=True``, so a
misspelled or missing field fails at load time with an error naming the field and the file.
``--set a.b=VALUE`` overrides are applied to the raw document before decoding, so they get the same
checks. Nothing here reads environment variables or globals.
"""

from __future__ import annotations

import hashlib
import re
import tomllib
from pathlib import Path
from typing import Any, TypeVar

import msgspec
import msgspec.inspect as mi

T = TypeVar("T")

#: Files up to this size are kept whole (their text) in their FileRef, bytes (the manifest embeds them).
MAX_EMBED_BYTES = 256 << 10


class ConfigError(ValueError):
    """A configuration file (or override) that does not match its schema."""


# What a configuration file may hold. A config is written by a person (the largest shipped file is
# ~4 kB; a reference profile with a point every 0.1 s of a 1000 s run is ~150 kB): these bounds
# are far above that and far below what costs a user time (tomllib parses ~1 MB/s, once in every
# agent process) or a traceback (tomllib and msgspec recurse once per level).
#: Bytes of one config file (1 MiB).
MAX_FILE_BYTES = 1 << 20
#: Levels of tables and arrays nested in one document (the deploy files use 5).
MAX_DEPTH = 32
#: Items of any one array or keys of any one table.
MAX_ITEMS = 100_000
#: Points of a scenario's reference profile (a point every 0.1 s of a 1000 s run).
MAX_PROFILE_POINTS = 10_000
#: Disturbance events of a scenario.
MAX_DISTURBANCES = 1_000


def check_shape(doc: Any, source: str) -> None:
    """ConfigError naming ``source``, the place (dotted) and the bound when the decoded document
    ``doc`` nests tables and arrays more than :data:`MAX_DEPTH` deep or holds an array or table of
    more than :data:`MAX_ITEMS` entries. Iterative: a deep document cannot overflow the stack here."""
    stack: list[tuple[Any, str, int]] = [(doc, "", 0)]
    while stack:
        node, where, depth = stack.pop()
        if not isinstance(node, (dict, list)):
            continue
        at = f" (at `{where if len(where) <= 60 else where[:60] + '...'}`)" if where else ""
        if depth >= MAX_DEPTH:
            raise ConfigError(f"{source}: nested more than {MAX_DEPTH} levels deep{at}: a config holds at most "
                              f"{MAX_DEPTH} levels of tables and arrays")
        if len(node) > MAX_ITEMS:
            raise ConfigError(f"{source}: {len(node):,} entries in one {'table' if isinstance(node, dict) else 'array'}"
                              f"{at}: a config holds at most {MAX_ITEMS:,} in any one")
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for k, v in items:
            if isinstance(v, (dict, list)):
                stack.append((v, f"{where}[{k}]" if isinstance(k, int) else (f"{where}.{k}" if where else str(k)), depth + 1))


class FileRef(msgspec.Struct, frozen=True):
    """A file a configuration was read from, as the loader read it (parsed once; the manifest
    reports it from here): ``role`` ("scenario", "gains", "model", "law file", ...), absolute
    ``path``, ``sha256`` (hex) and ``bytes`` of what was read, its text (``content``; None above
    :data:`MAX_EMBED_BYTES`) and ``facts`` the loader took from it (a rig file's calibration)."""

    role: str
    path: str
    sha256: str
    bytes: int
    content: str | None = None
    facts: dict[str, Any] = {}

    @classmethod
    def of(cls, path: str | Path, role: str, data: bytes, **facts: Any) -> "FileRef":
        """The FileRef of ``data``, the bytes read from ``path``."""
        text = data.decode("utf-8", errors="replace") if len(data) <= MAX_EMBED_BYTES else None
        return cls(role, str(Path(path).resolve()), hashlib.sha256(data).hexdigest(), len(data), text, facts)


def _dotted(msg: str, at: str = "") -> str:
    """msgspec's "... - at `$.a.b[0]`" as "... (at a.b[0])", and `x` field names kept; ``at``: the
    path of the decoded value in its file (prefixed)."""
    m = re.search(r" - at `\$\.?(.*)`$", msg)
    where = m.group(1) if m else ""
    where = f"{at}.{where}" if at and where else at or where
    head = msg[: m.start()] if m else msg
    return f"{head} (at `{where}`)" if where else head


def _candidates(t, part: str) -> list:
    """The types one path step (a field name or an index) leads to from the msgspec type info ``t``."""
    if isinstance(t, mi.UnionType):
        return [x for m in t.types for x in _candidates(m, part)]
    if isinstance(t, (mi.StructType, mi.DataclassType)):
        return [f.type for f in t.fields if part in (f.name, f.encode_name)]
    if isinstance(t, (mi.ListType, mi.VarTupleType, mi.SetType, mi.FrozenSetType)) and part.isdigit():
        return [t.item_type]
    if isinstance(t, mi.DictType):
        return [t.value_type]
    return []


def _literals(t) -> list:
    if isinstance(t, mi.LiteralType):
        return list(t.values)
    if isinstance(t, mi.EnumType):
        return [m.value for m in t.cls]
    if isinstance(t, mi.UnionType):
        return [v for m in t.types for v in _literals(m)]
    return []


def enum_choices(typ: type, where: str) -> list:
    """The values a Literal/Enum field at the dotted path ``where`` (``rigs[0].mode``) of ``typ`` takes."""
    types = [mi.type_info(typ)]
    for part in re.findall(r"[^.\[\]]+", where):
        types = [x for t in types for x in _candidates(t, part)]
    out: list = []
    for t in types:
        out += [v for v in _literals(t) if v not in out]
    return out


def decode(doc: dict[str, Any], typ: type[T], source: str, at: str = "") -> T:
    """Decode a raw TOML document into ``typ``; raise ConfigError naming ``source`` and the field
    (and, for a value outside a fixed set, the values it takes). ``at``: where ``doc`` sits in its
    file (``controllers.bc``), for the messages."""
    check_shape(doc, source)  # the file's own bounds were checked when read; overrides may add to it
    try:
        return msgspec.convert(doc, typ, strict=True)
    except msgspec.ValidationError as e:
        msg = str(e)
        m = re.search(r" - at `\$\.?(.*)`$", msg)
        if msg.startswith("Invalid enum value") and m:
            try:
                choices = enum_choices(typ, m.group(1))
            except Exception:  # a type the walk does not know: the plain message
                choices = []
            if choices:
                raise ConfigError(f"{source}: {_dotted(msg, at)}; valid values: "
                                  + ", ".join(repr(c) for c in choices)) from None
        raise ConfigError(f"{source}: {_dotted(msg, at)}") from None
    except (ValueError, TypeError) as e:  # raised by a Struct's __post_init__ check
        raise ConfigError(f"{source}: {at + ': ' if at else ''}{e}") from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """The raw TOML document at ``path``; ConfigError if missing or not TOML."""
    return read_toml_ref(path, "")[0]


def read_toml_ref(path: str | Path, role: str) -> tuple[dict[str, Any], FileRef]:
    """(the raw TOML document at ``path``, its FileRef in ``role``): the file read once;
    ConfigError naming the file if it is missing, unreadable, not TOML, larger than
    :data:`MAX_FILE_BYTES` or shaped beyond :func:`check_shape`'s bounds."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)  # a bounded read: a FIFO or a device has no size to check first
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read it: {e.strerror or e}") from None
    if len(data) > MAX_FILE_BYTES:
        size = p.stat().st_size if p.is_file() else None
        raise ConfigError(f"{p}: {f'{size:,} bytes' if size else 'too large'}: a config file holds at most "
                          f"{MAX_FILE_BYTES:,} bytes (1 MiB)")
    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: not UTF-8 ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    except RecursionError:  # tomllib recurses once per level: a few hundred levels exhaust the stack
        raise ConfigError(f"{p}: nested more than {MAX_DEPTH} levels deep: a config holds at most "
                          f"{MAX_DEPTH} levels of tables and arrays") from None
    check_shape(doc, str(p))
    return doc, FileRef.of(p, role, data)


def parse_value(text: str) -> Any:
    """A ``--set`` value: a TOML literal (number, bool, string in quotes, array, inline table),
    else the bare text as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    except RecursionError:  # as read_toml: the value nests too deep for the parser
        raise ConfigError(f"--set value {text[:20]}...: nested more than {MAX_DEPTH} levels deep") from None


def _child(node: Any, part: str, path: str, item: str, create: bool) -> Any:
    """node[part] for a table or a list (``part`` an index); create missing tables if asked."""
    if isinstance(node, list):
        if not part.isdigit() or int(part) >= len(node):
            raise ConfigError(f"--set {item!r}: {path} has no element {part!r} (it has {len(node)})")
        return node[int(part)]
    if not isinstance(node, dict):
        raise ConfigError(f"--set {item!r}: {path} is a value, not a table")
    if part not in node and create:
        node[part] = {}
    return node.get(part)


def apply_overrides(doc: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Apply ``KEY=VALUE`` overrides (dotted keys, numbers index lists) to a raw document, in place.

    Missing tables are created; whether the key exists in the schema is checked when the document
    is decoded into its type (an unknown key fails there, named).
    """
    for item in overrides:
        key, sep, value = item.partition("=")
        parts = key.strip().split(".")
        if not sep or not all(parts):
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE with a dotted KEY")
        node: Any = doc
        for i, part in enumerate(parts[:-1]):
            node = _child(node, part, ".".join(parts[:i]) or "the document", item, create=True)
        last, where = parts[-1], ".".join(parts[:-1]) or "the document"
        if isinstance(node, list):
            _child(node, last, where, item, create=False)
            node[int(last)] = parse_value(value.strip())
        elif isinstance(node, dict):
            node[last] = parse_value(value.strip())
        else:
            raise ConfigError(f"--set {item!r}: {where} is a value, not a table")
    return doc


def include_file(table: dict[str, Any], base_dir: str | Path, where: str, *, tag: tuple[str, str] | None = None,
                 role: str = "gains") -> tuple[dict[str, Any], FileRef | None]:
    """(the table, the included file's FileRef or None): a table with ``file = "…"``
    (CONVENTIONS.md: relative to the file that names it, here ``base_dir``) gives that TOML file's
    fields, the table's own fields over them; a table without ``file`` is returned as it is.
    ``tag = (field, value)``: the included file may carry that field (e.g. ``law = "ibc"`` in a
    gains file) and must then have that value; it is dropped. ConfigError naming ``where`` and the
    file on a missing file, bad TOML or a wrong tag."""
    if not isinstance(table, dict) or "file" not in table:
        return table, None
    ref = table["file"]
    if not isinstance(ref, str) or not ref:
        raise ConfigError(f"{where}.file: expected a path (str), got {ref!r}")
    p = Path(ref)
    p = p if p.is_absolute() else Path(base_dir) / p
    try:
        inc, fref = read_toml_ref(p, role)
    except ConfigError as e:
        raise ConfigError(f"{where}.file: {e}") from None
    if tag is not None and tag[0] in inc:
        got = inc.pop(tag[0])
        if got != tag[1]:
            raise ConfigError(f"{where}.file: {p} has {tag[0]} = {got!r}, expected {tag[1]!r}")
    own = {k: v for k, v in table.items() if k != "file"}
    return {**inc, **own}, fref


def load(path: str | Path, typ: type[T], overrides: list[str] | tuple[str, ...] = ()) -> T:
    """Read the TOML file at ``path``, apply ``overrides``, decode into ``typ`` (errors name both)."""
    doc = read_toml(path)
    apply_overrides(doc, overrides)
    return decode(doc, typ, str(path))
