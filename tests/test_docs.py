"""The README and the documentation site (docs/, mkdocs.yml) say what the tree has.

The README is the front door (at most ~200 lines, a link to every page); every page is in the
site's nav; every relative link and every path of the tree a page names (``agents/...``,
``deploy/...``, ``tests/...``, ``bench/...``, ``docs/...``) exists, and every module named by its
dotted name (``agents.kernels.laws.LAWS``) defines what is named; every ``twotank`` command names a
real verb and only options its ``--help`` lists; docs/layout.md names every module, package, bench
script and deploy folder, and docs/reference.md every verb, scenario and deploy file. Each failure
names the file and the line. (``mkdocs build --strict``, run by .ci/run, checks the site's own links
and anchors as mkdocs renders them.)
"""

from __future__ import annotations

import ast
import contextlib
import io
import re
import shlex
import unicodedata
from functools import cache
from pathlib import Path

import pytest

from agents.apps.cli import VERBS, resolve

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md"))
TEXTS = [README, *PAGES]
#: The folders of the tree a page may name by path (relative to the repository's root).
TREE = ("agents", "twotank_msgs", "deploy", "tests", "bench", "docs", ".ci")
PATH_RE = re.compile(r"(?<![\w./~$-])((?:%s)/[\w./@*<>-]*)" % "|".join(re.escape(t) for t in TREE))
DOTTED_RE = re.compile(r"(?<![\w./-])((?:agents|twotank_msgs)(?:\.[A-Za-z_]\w*)+)")
LINK_RE = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE_RE = re.compile(r"^\s*```")
#: Dotted names on the pages that are not modules of the tree: a page's file name, "any module" in
#: an example, and a module of an experiment measured and left out (docs/performance.md's history).
NOT_MODULES = {"agents.md", "agents.x", "agents.bus.warm"}


def rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def prose_and_code(path: Path):
    """(line number, line, inside a fenced code block) for each line of a Markdown file."""
    in_code = False
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if FENCE_RE.match(line):
            in_code = not in_code
            continue
        yield i, line, in_code


def placeholder(path: str) -> bool:
    """A path the user makes (``deploy/rig/MYRIG.toml``, ``deploy/MY-identify.toml``) or a pattern
    with a placeholder in it (``agents/shells/<kind>.py``)."""
    return "<" in path or any(part.startswith("MY") for part in path.split("/"))


def named_paths(path: Path):
    """(line, path) for each path of the tree the file names, trailing punctuation stripped."""
    for i, line, _ in prose_and_code(path):
        for m in PATH_RE.finditer(line):
            p = m.group(1).rstrip(".,;:)")
            if p and not placeholder(p):
                yield i, p


def test_every_path_named_exists():
    bad = []
    for text in TEXTS:
        for i, p in named_paths(text):
            ok = any(ROOT.glob(p)) if "*" in p else (ROOT / p).exists()
            if not ok:
                bad.append(f"{rel(text)}:{i}: {p} does not exist")
    assert not bad, "\n".join(bad)


# ---------------------------------------------------------------------------------------------
# Links and their anchors


def _slug_markdown(title: str) -> str:
    """Python-Markdown's toc slug (what mkdocs renders)."""
    s = unicodedata.normalize("NFKD", title).encode("ascii", "ignore").decode("ascii")
    s = re.sub(r"[^\w\s-]", "", s).strip().lower()
    return re.sub(r"[-\s]+", "-", s)


def _slug_github(title: str) -> str:
    """GitHub's heading anchor (what a reader of the repository's pages follows)."""
    return re.sub(r"[^\w\- ]", "", title.strip().lower()).replace(" ", "-")


@cache
def anchors(path: Path) -> tuple[set[str], set[str]]:
    """The heading anchors of a Markdown file: (mkdocs's, GitHub's)."""
    md, gh = set(), set()
    for _, line, in_code in prose_and_code(path):
        m = re.match(r"#{1,6} (.+)", line)
        if m and not in_code:
            title = m.group(1).replace("`", "")
            md.add(_slug_markdown(title))
            gh.add(_slug_github(title))
    return md, gh


def test_every_relative_link_and_its_anchor_exists():
    bad = []
    for text in TEXTS:
        for i, line, in_code in prose_and_code(text):
            for m in LINK_RE.finditer(line if not in_code else ""):
                target = m.group(1)
                if re.match(r"[a-z]+:", target):
                    continue  # https:, mailto:
                file, _, anchor = target.partition("#")
                dest = (text.parent / file).resolve() if file else text
                if not dest.exists():
                    bad.append(f"{rel(text)}:{i}: link to {target}: {file} does not exist")
                elif anchor and dest.suffix == ".md":
                    md, gh = anchors(dest)
                    # the README is read on the repository's pages, the docs on the site and there
                    if anchor not in md or (text == README and anchor not in gh):
                        bad.append(f"{rel(text)}:{i}: link to {target}: {rel(dest)} has no heading #{anchor}")
    assert not bad, "\n".join(bad)


# ---------------------------------------------------------------------------------------------
# Dotted names


def module_file(name: str) -> Path | None:
    base = ROOT.joinpath(*name.split("."))
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.exists():
            return cand
    return None


@cache
def top_level_names(path: Path) -> set[str]:
    names = set()
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                names.update(n.id for n in ast.walk(t) if isinstance(n, ast.Name))
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return names


def dotted_ok(name: str) -> bool:
    """Whether ``a.b.c.Name`` is a module of the tree, or a name defined at a module's top level."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        f = module_file(".".join(parts[:i]))
        if f is not None:
            return i == len(parts) or parts[i] in top_level_names(f)
    return False


def test_every_dotted_module_name_exists():
    bad = []
    for text in TEXTS:
        for i, line, _ in prose_and_code(text):
            for m in DOTTED_RE.finditer(line):
                name = m.group(1).rstrip(".")
                if name in NOT_MODULES:
                    continue
                if not dotted_ok(name):
                    bad.append(f"{rel(text)}:{i}: {name} is not a module of the tree nor a name in one")
    assert not bad, "\n".join(bad)


# ---------------------------------------------------------------------------------------------
# Commands


def commands(path: Path):
    """(line, argv after ``twotank``) of each twotank command the file gives: each line of a code
    block that runs one, and each inline code span that starts with ``twotank VERB``."""
    for i, line, in_code in prose_and_code(path):
        spans = [line] if in_code else re.findall(r"`(twotank [^`]+)`", line)
        for span in spans:
            for part in re.split(r"&&|;|\s&\s", span.split(" #")[0]):
                part = part.strip().removeprefix("$ ")
                if part.startswith("twotank "):
                    try:
                        yield i, shlex.split(part)[1:]
                    except ValueError:  # an unclosed quote: a synopsis cut by the line's end
                        yield i, part.split()[1:]


@cache
def help_text(argv: tuple[str, ...]) -> str:
    """What ``twotank VERB ... --help`` prints (in this process: every verb's parser, no spawn)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        try:
            resolve(VERBS[argv[0]][0])(list(argv[1:]) + ["--help"])
        except SystemExit:
            pass
    return out.getvalue()


def options(argv: list[str]) -> list[str]:
    """The option names an argv uses (``--set``, ``--level`` ...), synopsis brackets stripped."""
    opts = []
    for tok in argv:
        for t in re.split(r"[\[\]|]", tok):
            if re.match(r"--[a-z]", t):
                opts.append(t.split("=")[0].rstrip(".,:)"))
    return opts


def test_every_twotank_command_names_a_verb_and_its_options():
    bad = []
    for text in TEXTS:
        for i, argv in commands(text):
            if not argv or argv[0] in ("VERB", "--help", "--version"):
                continue
            verb = argv[0]
            if verb not in VERBS:
                bad.append(f"{rel(text)}:{i}: twotank {verb}: no such verb")
                continue
            # the sub-command (param get, secrets init) or agent kind decides the options offered
            head = [verb] + [t for t in argv[1:2] if re.fullmatch(r"[a-z][a-z-]*", t)]
            text_help = help_text(tuple(head))
            for opt in options(argv[1:]):
                if not re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", text_help):
                    bad.append(f"{rel(text)}:{i}: twotank {verb}: {opt} is not an option of `twotank {' '.join(head)}`")
    assert not bad, "\n".join(bad)


# ---------------------------------------------------------------------------------------------
# The front door, the site's nav, the pages that list the tree


def test_the_readme_is_a_front_door_to_every_page():
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 200, "README.md is the front door: at most ~200 lines; move the rest to docs/"
    linked = set(re.findall(r"\]\(docs/([\w-]+\.md)", text))
    missing = sorted(p.name for p in PAGES if p.name not in linked)
    assert not missing, f"README.md links no page of the site named {missing}"
    assert "](docs/img/viewer-compare.png)" in text


def code_lines(path: Path) -> list[str]:
    return [line.split("  #")[0].strip() for _, line, in_code in prose_and_code(path) if in_code]


def test_the_front_door_and_the_start_page_give_the_same_commands():
    """The README's commands of a fresh clone are the site's start page's, as written."""
    readme = [c for c in code_lines(README) if c.startswith("python3 -m venv")]
    assert len(readme) >= 2
    start = code_lines(DOCS / "index.md")
    assert [c for c in readme if c not in start] == []


def test_every_page_is_in_the_sites_nav():
    nav = set(re.findall(r":\s*([\w-]+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(encoding="utf-8"), re.M))
    assert nav == {p.name for p in PAGES}


def named(page: str) -> str:
    return (DOCS / page).read_text(encoding="utf-8")


def test_the_layout_page_names_every_module_package_script_and_deploy_folder():
    page = named("layout.md")
    paths = set(re.findall(r"`([^`\s]+)`", page))
    want = []
    for pkg in ("agents", "twotank_msgs"):
        for f in sorted((ROOT / pkg).rglob("*.py")):
            if f.name != "__init__.py":
                want.append(rel(f))
            elif f.parent != ROOT / pkg and not (f.parent.parent == ROOT / "agents"):
                # a sub-package (agents/kernels/plant/): by its folder, or by its __init__.py
                # when that holds code of its own; a layer's package is the page's heading
                if rel(f) not in paths:
                    want.append(rel(f.parent) + "/")
    want += [rel(f) for f in sorted((ROOT / "bench").glob("*.py"))]
    want += [rel(d) + "/" for d in sorted((ROOT / "deploy").iterdir()) if d.is_dir()]
    missing = [w for w in want if w not in paths]
    assert not missing, f"docs/layout.md does not name: {missing}"
    for layer in sorted(d for d in (ROOT / "agents").iterdir() if (d / "__init__.py").exists()):
        assert f"`{rel(layer)}/`" in page, f"docs/layout.md has no section for {rel(layer)}/"


def test_the_reference_names_every_verb_scenario_and_deploy_file():
    page = named("reference.md")
    rows = set(re.findall(r"^\| `([^`]+)` \|", page, re.M))
    want = [f"twotank {v}" for v in VERBS]
    want += [f.stem for f in sorted((ROOT / "deploy" / "scenarios").glob("*.toml"))]
    want += [rel(f) for f in sorted((ROOT / "deploy").glob("*.toml"))]
    missing = [w for w in want if w not in rows]
    assert not missing, f"docs/reference.md has no row for: {missing}"
    verbs = {r.split()[1] for r in rows if r.startswith("twotank ")}
    assert verbs <= set(VERBS), f"docs/reference.md lists verbs the CLI has not: {sorted(verbs - set(VERBS))}"


@pytest.mark.parametrize("check, text, expect", [
    (test_every_path_named_exists, "see `agents/controller/` for the laws\n", "agents/controller/ does not exist"),
    (test_every_relative_link_and_its_anchor_exists, "[laws](docs/laws.md#no-such-heading)\n", "has no heading #no-such-heading"),
    (test_every_dotted_module_name_exists, "`agents.kernels.laws.NOPE`\n", "agents.kernels.laws.NOPE is not"),
    (test_every_twotank_command_names_a_verb_and_its_options, "```sh\ntwotank simulate paper-nominal --nope 3\n```\n",
     "--nope is not an option"),
    (test_every_twotank_command_names_a_verb_and_its_options, "`twotank simulat paper-nominal`\n", "no such verb"),
])
def test_the_checks_catch_a_stale_page(monkeypatch, tmp_path, check, text, expect):
    """Each check fails on a page with one stale reference, naming it (a README as the tree's own)."""
    stale = ROOT / "README.md"
    monkeypatch.setitem(globals(), "TEXTS", [tmp_path / "README.md"])
    monkeypatch.setitem(globals(), "README", tmp_path / "README.md")
    (tmp_path / "README.md").write_text(stale.read_text(encoding="utf-8").split("\n", 1)[0] + "\n" + text)
    (tmp_path / "docs").symlink_to(DOCS)  # its links resolve as the README's do
    monkeypatch.setitem(globals(), "rel", lambda p: p.name)
    with pytest.raises(AssertionError, match=re.escape(expect)):
        check()
