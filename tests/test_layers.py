"""The layers of the code, checked on its imports (ast, every import statement of every module).

    twotank_msgs → core → kernels → closed loop → runtime → agents → apps

each importing only its own layer and those below it (docs/agents.md, "Layers"). Besides:
a kernel (and the core, and the closed loop) never imports Zenoh, Rerun, serial or MCAP; one
agent never imports another agent's shell (a kernel of another package is fine: the rig bridge
uses the plant's safety kernel); an import sits at the top of its module unless a comment on its
line or the line above says why (a measured start-up reason); only the registry and the CLI import
modules by name (importlib). Functions in agents/ stay short enough to hold in one's head.
Each failure names the file and the line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("msgs", "core", "kernels", "closed loop", "runtime", "agents", "apps")
RANK = {name: i for i, name in enumerate(LAYERS)}

#: Packages of agents (their shells may not import each other).
AGENT_PACKAGES = ("plant", "controller", "scheduler", "metrics", "recorder", "rig", "echo")

#: Modules placed by name (the rest by the rules of layer_of).
EXPLICIT = {
    "agents": "core",  # the package's __init__
    "agents.numeric": "core",  # the numeric helpers (kept at agents/numeric.py)
    "agents.scenario": "kernels",
    "agents.plant": "kernels", "agents.plant.model": "kernels", "agents.plant.safety": "kernels",
    "agents.plant.presence": "kernels", "agents.plant.sensors": "kernels",
    "agents.scheduler": "kernels", "agents.metrics": "kernels", "agents.metrics.marks": "kernels",
    "agents.rig": "kernels", "agents.rig.protocol": "kernels", "agents.rig.calibration": "kernels",
    "agents.rig.config": "kernels", "agents.rig.tanks": "kernels", "agents.rig.outputs": "kernels",
    "agents.recorder": "kernels", "agents.recorder.mapping": "kernels",
    "agents.echo": "kernels",
    "agents.simulate": "closed loop", "agents.summary": "closed loop", "agents.trace": "closed loop",
    "agents.loop": "closed loop",
    "agents.sweep": "closed loop", "agents.sweep.kernel": "closed loop", "agents.sweep.metrics": "closed loop",
    "agents.sweep.spec": "closed loop",
    "agents.identify": "kernels", "agents.identify.kernel": "kernels", "agents.identify.fit": "apps",
    "agents.identify.recording": "apps", "agents.identify.report": "apps", "agents.identify.cli": "apps", "agents.sweep.tune": "apps", "agents.sweep.app": "apps",
    "agents.rig.bridge": "agents", "agents.rig.link": "agents", "agents.rig.emulator": "agents",
    "agents.rig.boardsim": "agents", "agents.rig.signals": "agents",
    "agents.recorder.rrd": "agents", "agents.recorder.archive": "agents", "agents.recorder.webviewer": "agents",
    "agents.recorder.recover": "agents",
    "agents.cli": "apps", "agents.launcher": "apps", "agents.launcher.command": "apps",
    "agents.launcher.lab": "apps", "agents.launcher.topology": "apps", "agents.launcher.procs": "apps",
    "agents.launcher.supervisor": "apps", "agents.launcher.collector": "apps", "agents.launcher.outputs": "apps",
    "agents.launcher.progress": "apps", "agents.monitor": "apps", "agents.operator": "apps", "agents.demo": "apps",
    "agents.recorder.report": "apps", "agents.recorder.replay": "apps", "agents.recorder.export": "apps",
    "agents.recorder.view": "apps", "agents.recorder.traces": "apps",
    "agents.rig.calibrate": "apps", "agents.rig.emulate": "apps",
}
#: Third-party packages of I/O that no module below the runtime may import.
IO_PACKAGES = {"zenoh", "rerun", "serial", "mcap"}
#: The only modules that import others by name (importlib.import_module).
DYNAMIC_IMPORTERS = {"agents.runtime.registry", "agents.cli"}
#: Longest function (def .. last line) in agents/ and twotank_msgs/, lines.
MAX_FUNCTION_LINES = 80
#: TEMPORARY: files another helper is rewriting right now (issue 9, item 4), exempt from the
#: function-length and the import-placement rules until that lands: file → who and why. Remove an
#: entry when its file passes both (test_pending_files_still_need_it fails on a stale entry).
PENDING: dict[str, str] = {}


def layer_of(mod: str) -> str | None:
    """The layer of module ``mod`` (dotted name), or None if it is not placed."""
    if mod == "twotank_msgs" or mod.startswith("twotank_msgs."):
        return "msgs"
    if mod in EXPLICIT:
        return EXPLICIT[mod]
    parts = mod.split(".")
    if parts[:2] == ["agents", "core"]:
        return "core"
    if parts[:2] == ["agents", "runtime"]:
        return "runtime"
    if len(parts) >= 3 and parts[1] in AGENT_PACKAGES:
        if parts[2] == "agent":
            return "agents"
        if parts[2] == "kernel" or parts[1] == "controller":  # every law module is a kernel
            return "kernels"
    if mod == "agents.controller":  # the law registry
        return "kernels"
    return None


def agent_package(mod: str) -> str | None:
    parts = mod.split(".")
    return parts[1] if len(parts) >= 2 and parts[0] == "agents" and parts[1] in AGENT_PACKAGES else None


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


def test_every_module_has_a_layer():
    missing = [f"{p.relative_to(ROOT)}" for m, p in MODULES if layer_of(m) is None]
    assert not missing, f"place these modules in a layer (tests/test_layers.py EXPLICIT): {missing}"


def upward_edges(mods) -> list[str]:
    """One line per import against the layers, in the modules ``mods`` ((name, path) pairs)."""
    bad = []
    for mod, path in mods:
        mine = layer_of(mod)
        if mine is None:
            continue
        for line, name, _ in imports(mod, path):
            target = resolve(name, KNOWN)
            rel = f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{line}"
            if target in KNOWN:
                theirs = layer_of(target)
                if theirs is not None and RANK[theirs] > RANK[mine]:
                    bad.append(f"{rel}: {mod} ({mine}) imports {target} ({theirs})")
                if mine == "agents" and theirs == "agents" and agent_package(mod) != agent_package(target):
                    bad.append(f"{rel}: agent {mod} imports another agent's module {target}")
            elif target in IO_PACKAGES and RANK[mine] < RANK["runtime"]:
                bad.append(f"{rel}: {mod} ({mine}) imports {target} (I/O: runtime and above only)")
    return bad


def test_no_upward_import():
    bad = upward_edges(MODULES)
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_only_the_registry_and_the_cli_import_by_name():
    bad = []
    for mod, path in MODULES:
        if mod in DYNAMIC_IMPORTERS:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr == "import_module" or \
                    isinstance(node, ast.Name) and node.id == "__import__":
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: imports a module by name")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("src, expect", [
    ("from agents.runtime.agent import Agent\n", "agents.plant.model (kernels) imports agents.runtime.agent (runtime)"),
    ("import zenoh\n", "agents.plant.model (kernels) imports zenoh (I/O"),
    ("def f():\n    from agents.launcher import run  # lazy\n", "imports agents.launcher (apps)"),
])
def test_the_check_catches_an_upward_edge(tmp_path, src, expect):
    """The checker itself: a kernel that imports the runtime, Zenoh or an app is reported, by file and line."""
    fake = tmp_path / "model.py"
    fake.write_text('"""x"""\n' + src)
    bad = upward_edges([("agents.plant.model", fake)])
    assert len(bad) == 1 and expect in bad[0], bad
    assert bad[0].startswith(f"{fake}:{2 if 'def' not in src else 3}:")


def test_an_agent_importing_another_agents_shell_is_reported(tmp_path):
    fake = tmp_path / "agent.py"
    fake.write_text("from agents.plant.agent import PlantAgentConfig\nfrom agents.plant.safety import Safety\n")
    bad = upward_edges([("agents.rig.agent", fake)])
    assert bad == [f"{fake}:1: agent agents.rig.agent imports another agent's module agents.plant.agent"]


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
