"""The layers of the code and the shape of its modules.

The layers themselves are declared once, as import-linter contracts in ``pyproject.toml``
(apps > hardware > shells > bus > loop > kernels > core > twotank_msgs; no package cycle; no I/O
below the bus; no agent shell importing another's): :func:`test_lint_imports_keeps_every_contract`
runs ``lint-imports`` (as ``.ci/run`` does), and a module's layer is the folder it sits in. Besides:
an import sits at the top of its module unless a comment on its line or the line above says why
(a measured start-up reason); only the registries and the CLI import modules by name
(importlib, entry points); functions in agents/ stay short enough to hold in one's head. Each failure names the
file and the line.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONTRACTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
LAYERS = next(c for c in CONTRACTS if c["type"] == "layers")["layers"]

#: The only modules that import others by name: the entry points' reader (agents.core.plugins),
#: the two registries that go through it (agents.kernels.laws, which imports law files too, and
#: agents.bus.registry) and the CLI (its verbs).
DYNAMIC_IMPORTERS = {"agents.core.plugins", "agents.kernels.laws", "agents.bus.registry", "agents.apps.cli"}
#: What importing by name looks like: importlib's functions, and reading the entry points.
BY_NAME = {"import_module", "__import__", "spec_from_file_location", "spec_from_loader", "module_from_spec",
           "entry_points"}
#: Longest function (def .. last line) in agents/ and twotank_msgs/, lines.
MAX_FUNCTION_LINES = 80
#: TEMPORARY: files another helper is rewriting right now, exempt from the function-length and the
#: import-placement rules until that lands: file → who and why. Remove an entry when its file
#: passes both (test_pending_files_still_need_it fails on a stale entry).
PENDING: dict[str, str] = {}


def modules() -> list[tuple[str, Path]]:
    out = []
    for pkg in ("agents", "twotank_msgs"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            if parts[-1] == "__main__":
                continue
            out.append((".".join(parts), path))
    return out


def imports(mod: str, path: Path):
    """(line, imported module, in a function) of each import statement of the module."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]

    def visit(node, in_func):
        for child in ast.iter_child_nodes(node):
            func = in_func or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                for a in child.names:
                    yield child.lineno, a.name, in_func
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    head = base[:len(base) - (child.level - 1)] if child.level > 1 else base
                    target = ".".join(head + ([child.module] if child.module else []))
                else:
                    target = child.module or ""
                names = [f"{target}.{a.name}" for a in child.names]
                # "from pkg import module" imports the module; "from module import name" the module
                for n in names:
                    yield child.lineno, n, in_func
            yield from visit(child, func)

    yield from visit(tree, False)


def resolve(name: str, known: set[str]) -> str:
    """The module a dotted import name refers to: the longest known prefix (``a.b.C`` → ``a.b``)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        cand = ".".join(parts[:i])
        if cand in known:
            return cand
    return parts[0]


MODULES = modules()
KNOWN = {m for m, _ in MODULES}


def _lint_imports(cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("lint-imports")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-c", "from importlinter.cli import lint_imports_command as c; c()"]
    return subprocess.run(cmd + ["--no-cache"], cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


def test_lint_imports_keeps_every_contract():
    p = _lint_imports(ROOT)
    assert p.returncode == 0 and " 0 broken" in p.stdout, p.stdout + p.stderr


def test_every_module_sits_in_a_layer():
    """A module's layer is its folder: every module of agents/ is inside one of the contract's layers."""
    outside = [f"{p.relative_to(ROOT)}" for m, p in MODULES
               if m != "agents" and not any(m == layer or m.startswith(layer + ".") for layer in LAYERS)]
    assert not outside, f"move these modules into a layer's folder ({', '.join(LAYERS)}): {outside}"


@pytest.mark.parametrize("where, src, expect", [
    ("agents/kernels/plant/bad.py", "from agents.bus.agent import Agent\n", "agents.kernels is not allowed to import agents.bus"),
    ("agents/kernels/plant/bad.py", "import zenoh\n", "agents.kernels.plant.bad -> zenoh"),
    ("agents/core/bad.py", "def f():\n    from agents.apps.launcher import run  # lazy\n", "agents.core is not allowed to import agents.apps"),
    ("agents/shells/recorder/bad.py", "from agents.shells.plant import PlantAgentConfig\n", "agents.shells.recorder is not allowed to import agents.shells.plant"),
])
def test_the_contracts_catch_a_bad_import(tmp_path, where, src, expect):
    """The contracts themselves: a copy of the tree with one bad import (a kernel importing the bus
    or Zenoh, a lazy upward import, one shell importing another's) breaks them, naming the import."""
    for pkg in ("agents", "twotank_msgs"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    (tmp_path / where).write_text('"""x"""\n' + src)
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    p = _lint_imports(tmp_path, env)
    assert p.returncode == 1 and expect in p.stdout, p.stdout + p.stderr


def by_name(path: Path) -> list[int]:
    """The lines of ``path`` that import a module by name (:data:`BY_NAME`)."""
    lines = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Attribute) and node.attr in BY_NAME or isinstance(node, ast.Name) and node.id in BY_NAME \
                or isinstance(node, ast.ImportFrom) and any(a.name in BY_NAME for a in node.names):
            lines.append(node.lineno)
    return sorted(set(lines))


def test_only_the_registries_and_the_cli_import_by_name():
    bad = [f"{path.relative_to(ROOT)}:{line}: imports a module by name" for mod, path in MODULES
           if mod not in DYNAMIC_IMPORTERS for line in by_name(path)]
    assert not bad, "\n".join(bad)
    stale = [m for m in DYNAMIC_IMPORTERS if not any(mod == m and by_name(path) for mod, path in MODULES)]
    assert not stale, f"these modules import nothing by name now: remove them from DYNAMIC_IMPORTERS: {stale}"


# ---------------------------------------------------------------------------------------------
# Functions short enough to hold in one's head; imports at the top unless a comment says why.


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def long_functions(mods) -> list[str]:
    """One line per function (def .. its last line) longer than MAX_FUNCTION_LINES, in ``mods``."""
    bad = []
    for _, path in mods:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    bad.append(f"{_rel(path)}:{node.lineno}: {node.name} is {n} lines (at most {MAX_FUNCTION_LINES})")
    return bad


def _reason(line: str) -> bool:
    """Whether a source line carries a comment that says something (a pragma alone says nothing)."""
    if "#" not in line:
        return False
    text = line.split("#", 1)[1]
    for pragma in ("noqa", "type:", "pragma"):
        if pragma in text:
            text = text.split(pragma, 1)[0]
    return sum(ch.isalpha() for ch in text) >= 10


def _import_line(line: str) -> bool:
    return line.lstrip().startswith(("import ", "from "))


def late_imports(mods) -> list[str]:
    """One line per import inside a function without a comment giving its reason: on its line or
    on the line just above (for a group of import lines: on one of the group or the line above it)."""
    bad = []
    for mod, path in mods:
        lines = path.read_text(encoding="utf-8").splitlines()
        seen = set()
        for line, name, in_func in imports(mod, path):
            if not in_func or line in seen:
                continue
            seen.add(line)
            i = line - 1
            ok = _reason(lines[i])
            while not ok and i > 0:  # up through the group of import lines, to the line above it
                i -= 1
                ok = _reason(lines[i])
                if not _import_line(lines[i]):
                    break
            if not ok:
                bad.append(f"{_rel(path)}:{line}: {name} imported inside a function with no comment giving "
                           f"the reason (a measured start-up cost, an optional extra): move it to the top")
    return bad


def _checked():
    return [(m, p) for m, p in MODULES if _rel(p) not in PENDING]


def test_no_function_longer_than_the_limit():
    bad = long_functions(_checked())
    assert not bad, "split these functions:\n" + "\n".join(bad)


def test_imports_at_the_top_unless_a_comment_says_why():
    bad = late_imports(_checked())
    assert not bad, "\n".join(bad)


def test_pending_files_still_need_it():
    """The PENDING allowlist is temporary: each entry names a file that exists and still breaks a rule."""
    stale = []
    for rel in PENDING:
        path = ROOT / rel
        mods = [(m, p) for m, p in MODULES if p == path]
        if not mods:
            stale.append(f"{rel}: no such module any more")
        elif not long_functions(mods) and not late_imports(mods):
            stale.append(f"{rel}: passes both rules now")
    assert not stale, "remove these PENDING entries (tests/test_layers.py):\n" + "\n".join(stale)


def test_the_checks_catch_a_long_function_and_a_late_import(tmp_path):
    """The checkers themselves: a function of 81 lines and an uncommented function-level import are
    reported by file, line and name; a commented one and a pragma-only one are told apart."""
    fake = tmp_path / "mod.py"
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES - 1))
    fake.write_text('"""x"""\n\n\ndef short():\n' + body + "\n\ndef long():\n" + body + "    return 0\n")
    assert long_functions([("agents.x", fake)]) == [
        f"{fake}:{MAX_FUNCTION_LINES + 6}: long is {MAX_FUNCTION_LINES + 1} lines (at most {MAX_FUNCTION_LINES})"]
    fake.write_text("def f():\n"
                    "    import numpy  # lazy: numpy costs 80 ms at start-up\n"
                    "    # lazy: the optional extra [report]\n"
                    "    import matplotlib\n"
                    "    import matplotlib.pyplot  # (a group: the comment above covers it)\n"
                    "    x = 1\n"
                    "    import json  # noqa: F401\n"
                    "    from os import path\n")
    bad = late_imports([("agents.x", fake)])
    assert [b.split(": ")[0:2] for b in bad] == [[f"{fake}:7", "json imported inside a function with no comment giving "
                                                 "the reason (a measured start-up cost, an optional extra)"],
                                                [f"{fake}:8", "os.path imported inside a function with no comment "
                                                 "giving the reason (a measured start-up cost, an optional extra)"]], bad


def test_the_session_options_are_declared_once():
    """``--connect`` and the TLS / credentials options of every verb come from one place
    (agents/bus/toolsession.py: add_connect, add_session_args): no parser declares them itself."""
    opts = {"--connect", "--connect-timeout-s", "--credentials", "--ca", "--cert", "--key"}
    bad = []
    for mod, path in MODULES:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "add_argument" \
                    and node.args and isinstance(node.args[0], ast.Constant) and node.args[0].value in opts \
                    and mod != "agents.bus.toolsession":
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: declares {node.args[0].value} (use agents.bus.toolsession)")
    assert not bad, "\n".join(bad)
