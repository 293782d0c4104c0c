"""Entry points of the installed distributions: how laws and agent kinds register themselves.

The project and any other installed package declare, in their ``pyproject.toml``::

    [project.entry-points."twotank.laws"]       # a law: a module, or a LawSpec object
    bc = "agents.kernels.laws.backstepping:BC"
    [project.entry-points."twotank.agents"]     # an agent kind: a module exporting AGENT
    echo = "agents.shells.echo"

:func:`entry_points` reads every distribution's entry points once per process
(``importlib.metadata``: ~25 ms of start-up for its import and the scan, measured with
``python -X importtime``, so it is imported on first use and its answer kept) and :func:`load`
imports one of them, by name, only when asked: a process imports the laws and agent kinds it uses,
nothing else. The metadata is the installed one: after adding an entry point to ``pyproject.toml``,
``pip install -e .`` again.
"""

from __future__ import annotations

from typing import Any

from agents.core.config import ConfigError

#: The entry-point group of the control laws (agents.kernels.laws).
LAWS_GROUP = "twotank.laws"
#: The entry-point group of the agent kinds (agents.bus.registry).
AGENTS_GROUP = "twotank.agents"
GROUPS = (LAWS_GROUP, AGENTS_GROUP)

_found: dict[str, dict[str, list[Any]]] | None = None  # group -> name -> [EntryPoint, ...]


def _scan() -> dict[str, dict[str, list[Any]]]:
    """Every entry point of :data:`GROUPS` over the installed distributions (one scan)."""
    # lazy: importlib.metadata costs ~25 ms at import (email, zipfile, csv); only a lookup needs it
    from importlib.metadata import entry_points as all_entry_points

    found = all_entry_points()  # one scan of every distribution (each call would scan them again)
    out: dict[str, dict[str, list[Any]]] = {g: {} for g in GROUPS}
    for group in GROUPS:
        for ep in found.select(group=group):
            same = out[group].setdefault(ep.name, [])
            if all(e.value != ep.value for e in same):  # a distribution found twice on the path counts once
                same.append(ep)
    return out


def entry_points(group: str) -> dict[str, Any]:
    """name -> EntryPoint of ``group`` (:data:`LAWS_GROUP` or :data:`AGENTS_GROUP`), in name order;
    read once per process. A name two distributions register differently maps to the first one
    found; :func:`load` refuses it, naming both."""
    global _found
    if group not in GROUPS:
        raise ValueError(f"entry-point group {group!r}: one of {', '.join(GROUPS)}")
    if _found is None:
        _found = _scan()
    return {name: eps[0] for name, eps in sorted(_found[group].items())}


def names(group: str) -> list[str]:
    """The names registered in ``group`` (nothing imported)."""
    return list(entry_points(group))


def load(group: str, name: str, what: str) -> Any:
    """The object entry point ``name`` of ``group`` names, imported now (``what``: "law",
    "agent kind", for the messages). ConfigError naming it and its target when it is not
    registered, registered twice, or does not import (the error's last line)."""
    eps = entry_points(group)
    if name not in eps:
        known = ", ".join(eps) or "none (is twotank-lab installed? pip install -e .)"
        raise ConfigError(f"unknown {what} {name!r}; registered: {known}")
    dups = _found[group][name] if _found is not None else []
    if len(dups) > 1:
        raise ConfigError(f"{what} {name!r} is registered twice, differently: "
                          + " and ".join(f"{e.value} ({_dist(e)})" for e in dups) + "; uninstall one")
    ep = eps[name]
    try:
        return ep.load()
    except Exception as e:  # an import error of a registered module: one line, naming it
        raise ConfigError(f"{what} {name!r} ({ep.value}, from {_dist(ep)}) does not import: "
                          f"{type(e).__name__}: {e}") from None


def _dist(ep) -> str:
    d = getattr(ep, "dist", None)
    return f"{d.name} {d.version}" if d is not None else "an installed distribution"


def forget() -> None:
    """Read the entry points again on the next call (after installing a package in this process)."""
    global _found
    _found = None


__all__ = ["AGENTS_GROUP", "GROUPS", "LAWS_GROUP", "entry_points", "forget", "load", "names"]
