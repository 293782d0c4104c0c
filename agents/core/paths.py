"""Where the install lives (the root that holds ``agents/``, ``twotank_msgs/`` and ``deploy/``), and
the one check of a place a command is about to write (:func:`output_dir`, :func:`output_file`): every
verb that writes (``simulate``, ``run``, ``export``, ``report``) checks its output path with them before
it starts, so a bad one is one line naming the option and the path (exit 2), never a traceback after
the work is done."""

from __future__ import annotations

import tempfile
from pathlib import Path

from agents.core.config import ConfigError

#: The install root (a git checkout, or not): holds agents/, twotank_msgs/ and deploy/.
ROOT = Path(__file__).resolve().parents[2]
#: The deploy files, scenarios, gains and firmware shipped with the project.
DEPLOY_DIR = ROOT / "deploy"


def _cannot_write(d: Path) -> str | None:
    """None when a file can be created in the existing directory ``d``, else why not (the OS's
    reason). A real attempt, not ``os.access``: root passes every access check and still cannot
    write in /proc or /sys, nor anyone on a read-only mount."""
    try:
        with tempfile.TemporaryFile(dir=d):
            return None
    except OSError as e:
        return e.strerror or str(e)


def output_dir(path: str | Path, option: str = "--out", *, empty: bool = False) -> Path:
    """``path`` as the directory a command may write its files in: an existing directory or one that
    can be created (its nearest existing ancestor is a directory this process can write in), and,
    with ``empty``, holding nothing yet (a run's directory: a second run would mix its files with the
    first's). Nothing is created. ConfigError naming ``option`` and the path otherwise."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{option} {p}: exists and is not a directory")
    if p.is_dir():
        held = sorted(q.name for q in p.iterdir()) if empty else []
        if held:
            more = ", ..." if len(held) > 4 else ""
            raise ConfigError(f"{option} {p} is not empty (it holds {', '.join(held[:4])}{more}): give a new "
                              f"directory, or leave {option} out for a fresh runs/<name>-<time>/")
        base = p
    else:
        base = next(a for a in p.absolute().parents if a.exists())
        if not base.is_dir():
            raise ConfigError(f"{option} {p}: {base}: is not a directory")
    why = _cannot_write(base)
    if why:
        raise ConfigError(f"{option} {p}: cannot write in {base} ({why})")
    return p


def output_file(path: str | Path, option: str) -> Path:
    """``path`` as a file a command may write (or overwrite): not a directory, in an existing
    directory this process can write in (an output file's directory is not created: a mistyped
    one is named instead). ConfigError naming ``option`` and the path otherwise."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{option} {p}: is a directory, not a file")
    parent = p.absolute().parent
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "no such directory"
        raise ConfigError(f"{option} {p}: {parent}: {what}")
    why = _cannot_write(parent)
    if why:
        raise ConfigError(f"{option} {p}: cannot write in {parent} ({why})")
    return p
