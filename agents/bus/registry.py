"""The agent registry: the agent kinds, and what each agent module declares about itself.

Each agent module exports one descriptor, ``AGENT = AgentKind(...)``: its kind, its deploy-table
Struct, its body, and the few facts the rest of the lab needs about it (is it its rig's clock, is it
on a step's critical path, does it write files, does the run wait for its final figures). The
command line (``twotank agent KIND``), the deploy loader (which Struct decodes a table), the
session (CPU placement) and the launcher (clock, ``--out``, the end of a run) read only that.

Adding an agent kind = one new module with its ``AGENT`` + one entry point in the group
``twotank.agents`` (this project's ``pyproject.toml``, or another installed package's own:
``[project.entry-points."twotank.agents"] echo = "agents.shells.echo"``), nothing else.

:func:`lookup` imports a kind's module on first use (:mod:`agents.core.plugins`). That is the
runtime's only way to an agent module: the runtime imports no agent package, and a process imports
only the kinds its deploy file names. Measured (shared 2-core machine, 3 runs): the runtime imports
in 0.12-1.1 s, the four simulation kinds add 0.3-2.4 s, the recorder's module (Rerun) 1.2-6.8 s,
about 4x the runtime: a rig bridge on a deploy without a recorder never pays for it.
"""

from __future__ import annotations

import argparse
import types
from dataclasses import dataclass
from typing import Any, Callable

from agents.core import plugins
from agents.core.config import ConfigError


def kinds() -> list[str]:
    """The registered agent kinds (entry points ``twotank.agents``; nothing imported)."""
    return plugins.names(plugins.AGENTS_GROUP)


@dataclass(frozen=True)
class AgentKind:
    """What an agent module declares about itself (its module's ``AGENT``).

    kind: the name in deploy files and on the command line (``twotank agent KIND``).
    config: the msgspec Struct of its deploy table (``forbid_unknown_fields``; a ``kind`` field).
    body: ``body(agent)``, run by :func:`agents.bus.agent.run_agent` with the session open.
    clock: the plant side of its rig (sim plant, rig bridge): publishes ``levels``, a run ends at
      its last sample, and the launcher makes it wait for the launcher's token before sample 0.
    critical: on a step's critical path (sample -> command -> next sample): its threads share the
      critical core (:func:`agents.bus.session.place_threads`); otherwise it is a listener.
    placed: False leaves its threads where the OS puts them (no CPU placement at all).
    wait_for_launcher: starts only once the launcher's token is up (the launcher passes
      ``--wait-for launcher``; the clock kinds always do): the scheduler's first window.
    outputs: writes files of the run: the launcher passes ``--out DIR`` (the run's directory).
    stops_last: the launcher stops it after every other agent (the recorder: it records their last
      messages and their tokens going away).
    final_metrics: publishes final Metrics at the end of the run: the launcher waits for them.
    options: adds this kind's own command-line options to the agent parser (read in
      ``agent.args``), e.g. the recorder's ``--out`` and ``--run``.
    publishes: the streams (names) it puts on, besides ``events`` (every agent) and ``levels``
      (every clock kind): the router ``twotank run`` starts admits an agent's puts on these keys
      of its rig only (:mod:`agents.bus.runacl`), and :meth:`agents.bus.agent.Agent.publisher`
      refuses a stream its kind does not declare.
    """

    kind: str
    config: type
    body: Callable[[Any], Any]
    clock: bool = False
    critical: bool = False
    placed: bool = True
    wait_for_launcher: bool = False
    outputs: bool = False
    stops_last: bool = False
    final_metrics: bool = False
    options: Callable[[argparse.ArgumentParser], None] | None = None
    publishes: tuple[str, ...] = ()

    def streams(self) -> frozenset[str]:
        """Every stream an agent of this kind may put on: ``events``, ``levels`` for a clock kind,
        and its ``publishes``."""
        return frozenset(("events",) + (("levels",) if self.clock else ()) + tuple(self.publishes))

    @property
    def role(self) -> str | None:
        """The CPU placement role: "critical", "listener" or None (not placed)."""
        if not self.placed:
            return None
        return "critical" if self.critical else "listener"


_LOOKED_UP: dict[str, AgentKind] = {}


def lookup(kind: str, where: str = "") -> AgentKind:
    """The descriptor of ``kind`` (its module imported on first use); ConfigError naming ``where``
    and the registered kinds for an unknown kind, or naming the kind when its module does not
    import or declares no (or another) kind."""
    hit = _LOOKED_UP.get(kind)
    if hit is not None:
        return hit
    pre = f"{where}: " if where else ""
    try:
        obj = plugins.load(plugins.AGENTS_GROUP, kind, "agent kind")
    except ConfigError as e:
        raise ConfigError(f"{pre}{e}") from None
    target = plugins.entry_points(plugins.AGENTS_GROUP)[kind].value
    spec = getattr(obj, "AGENT", None) if isinstance(obj, types.ModuleType) else obj
    if not isinstance(spec, AgentKind):
        raise ConfigError(f"{pre}agent kind {kind!r} ({target}) exports no AGENT = AgentKind(...)")
    if spec.kind != kind:
        raise ConfigError(f"{pre}{target} declares kind {spec.kind!r}, registered as {kind!r}")
    if "-" in kind:
        raise ConfigError(f"{pre}agent kind {kind!r} ({target}): a kind name has no '-' (systemd splits KIND-NAME-RIG on it)")
    _LOOKED_UP[kind] = spec
    return spec
