"""A law file read, not run: what a loader may know of a user's law without executing a line of it.

A deploy file that names a law file (``law = { file = "my_pi.py" }``) is loaded by every process of
a run — the launcher, the plant side, the scheduler, the metrics agent, the recorder — but only the
controller agent runs the law. So the loaders read a law file (:func:`read`) instead of importing
it: its bytes once (their SHA-256 for the manifest; the same bytes are what the controller's
import runs, :func:`agents.kernels.laws.load_file`), checked to be Python that parses
(``ast.parse``: a file that is not text, not UTF-8 or not Python is one line naming its line), and
from its source, statically:

- the law's name, its gains' tag — the ``<law>`` of ``[controllers.<law>]`` and of the manifest —
  written as a literal: ``class MyPIGains(LawGains, tag="my_pi", tag_field="law")``, found as the
  loader of the file will find it (``attr``, else the module's ``GAINS``, else its one
  ``LawSpec(...)``, else its one tagged class). A loader that does not run the file refuses one
  whose name cannot be read so (:meth:`LawSource.named`, saying how to write it);
- its gains' field names, when the gains class derives (in the file) from the project's
  :class:`agents.kernels.laws.base.LawGains` / ``ModelGains``: a misspelled gain in a deploy file
  is refused before anything starts. Otherwise None (the controller types the gains).

What the file does when it runs (its imports, its checks, its prepare) is known only where it
runs: the controller agent, or the user's own tools (``simulate``, ``sweep``, ``tune``, ``law
check``) and the safety gate's limited child process.
"""

from __future__ import annotations

import ast
from pathlib import Path

import msgspec

from agents.core.config import ConfigError
from agents.kernels.laws import base

#: The module a law file imports the gains bases from, whose classes' fields are known here.
BASE_MODULE = base.__name__


class LawFileError(ConfigError):
    """A law file that cannot be used: one line naming the file and what is wrong (found by reading
    it, here, or by running it, :func:`agents.kernels.laws.load_file`)."""


class LawSource(msgspec.Struct, frozen=True):
    """A law file as read (not run): ``path`` (absolute), ``attr`` (the object of the file that is
    the law, "" for the default), ``name`` (its gains' tag, read from the source), ``fields`` (its
    gains' field names, or None when the source does not say them all) and ``data`` (the bytes
    read: what the controller's import runs, the manifest's SHA-256)."""

    path: str
    attr: str
    name: str
    fields: tuple[str, ...] | None
    data: bytes

    @property
    def where(self) -> str:
        return f"law file {self.path}" + (f":{self.attr}" if self.attr else "")

    def named(self) -> "LawSource":
        """This source, if its law's name could be read (what a loader that does not run it needs to
        find its gains by); LawFileError saying how to write it otherwise."""
        if self.name:
            return self
        raise LawFileError(f"{self.where}: its law's name cannot be read from it (a deploy file's loader reads a law "
                           f"file; only its controller runs it): no gains class tagged with a literal name, "
                           f"class MyGains(LawGains, tag=\"my_law\", tag_field=\"law\"), that the law names "
                           f"(GAINS = MyGains, or LawSpec(\"my_law\", MyGains, ...))")


def read(path: str | Path, attr: str = "") -> LawSource:
    """The law file ``path`` (absolute) read and parsed, not run (the module docstring); ``name``
    "" when the source does not say it (:meth:`LawSource.named`). LawFileError naming the file: no
    such file, unreadable, not Python."""
    p = Path(path)
    where = f"law file {p}" + (f":{attr}" if attr else "")
    if not p.is_file():
        raise LawFileError(f"{where}: no such file")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise LawFileError(f"{where}: cannot be read: {e.strerror or e}") from None
    try:
        tree = ast.parse(data, str(p))  # bytes: a PEP 263 coding line is honoured, as by the import
    except SyntaxError as e:  # also: not UTF-8 (and no coding line), a NUL byte
        raise LawFileError(f"{where}: does not import: SyntaxError: {e.msg} (line {e.lineno})") from None
    except ValueError as e:  # a source ast.parse refuses outright (e.g. null bytes on older Pythons)
        raise LawFileError(f"{where}: does not import: {e}") from None
    mod = _Module(tree)
    gains = mod.gains_of_law(attr)
    name = (mod.tags.get(gains) if gains else mod.spec_names.get(attr) if attr else None) or ""
    return LawSource(str(p), attr, name, mod.fields(gains) if gains and name else None, data)


class _Module:
    """What a law file's module-level source says: its tagged classes, assignments, imports."""

    def __init__(self, tree: ast.Module):
        self.classes = {n.name: n for n in tree.body if isinstance(n, ast.ClassDef)}
        self.tags = {c: t for c, n in self.classes.items() if (t := _tag(n))}
        self.assigned = {t.id: n.value for n in tree.body if isinstance(n, ast.Assign)
                         for t in n.targets if isinstance(t, ast.Name)}
        self.imported = {(a.asname or a.name): (n.module or "", a.name) for n in tree.body
                         if isinstance(n, ast.ImportFrom) for a in n.names}
        specs = {k: v for k, v in self.assigned.items() if _is_lawspec(v)}
        self.spec_names = {k: s for k, v in specs.items() if (s := _const(_arg(v, 0, "name")))}
        self.spec_gains = {k: g.id for k, v in specs.items() if isinstance(g := _arg(v, 1, "gains"), ast.Name)}

    def gains_of_law(self, attr: str) -> str | None:
        """The gains class (its name in the file) of the law the loader picks: ``attr``, else the
        module (its ``GAINS``), else its one LawSpec, else its one tagged class; None if unknown."""
        if attr:
            if attr in self.spec_gains:
                return self.spec_gains[attr]
            cls = self.classes.get(attr)
            body = {t.id: n.value for n in (cls.body if cls else ()) if isinstance(n, ast.Assign)
                    for t in n.targets if isinstance(t, ast.Name)}
            g = body.get("GAINS", body.get("gains"))
            return g.id if isinstance(g, ast.Name) else None
        g = self.assigned.get("GAINS", self.assigned.get("gains"))
        if g is not None:
            return g.id if isinstance(g, ast.Name) else None
        if len(self.spec_gains) == 1:
            return next(iter(self.spec_gains.values()))
        return next(iter(self.tags)) if len(self.tags) == 1 and not self.spec_names else None

    def fields(self, cls: str, depth: int = 0) -> tuple[str, ...] | None:
        """The field names of class ``cls`` of the file: its annotated fields and its bases'
        (a base of the file, or one of :data:`BASE_MODULE`); None where a base is unknown."""
        node = self.classes.get(cls)
        if node is None or depth > 20:
            return None
        out: list[str] = []
        for b in node.bases:
            got = self._base_fields(b, depth)
            if got is None:
                return None
            out += [f for f in got if f not in out]
        for n in node.body:
            if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name) and not _classvar(n.annotation):
                out += [n.target.id] if n.target.id not in out else []
        return tuple(out)

    def _base_fields(self, b: ast.expr, depth: int) -> tuple[str, ...] | None:
        if not isinstance(b, ast.Name):
            return None
        if b.id in self.classes:
            return self.fields(b.id, depth + 1)
        module, name = self.imported.get(b.id, ("", ""))
        known = getattr(base, name, None) if module == BASE_MODULE else None
        if isinstance(known, type) and issubclass(known, msgspec.Struct):
            return tuple(known.__struct_fields__)
        return None


def _tag(node: ast.ClassDef) -> str | None:
    kw = {k.arg: _const(k.value) for k in node.keywords}
    return kw.get("tag") if kw.get("tag_field") == "law" else None


def _const(node) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


def _is_lawspec(node: ast.expr) -> bool:
    f = node.func if isinstance(node, ast.Call) else None
    return (isinstance(f, ast.Name) and f.id == "LawSpec") or (isinstance(f, ast.Attribute) and f.attr == "LawSpec")


def _arg(call: ast.Call, i: int, kw: str):
    if len(call.args) > i:
        return call.args[i]
    return next((k.value for k in call.keywords if k.arg == kw), None)


def _classvar(ann: ast.expr) -> bool:
    node = ann.value if isinstance(ann, ast.Subscript) else ann
    return (isinstance(node, ast.Name) and node.id == "ClassVar") or (isinstance(node, ast.Attribute)
                                                                      and node.attr == "ClassVar")


__all__ = ["BASE_MODULE", "LawFileError", "LawSource", "read"]
