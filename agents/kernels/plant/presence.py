"""Who of a rig is up: the plant side's record of its rig's liveliness tokens, turned into the events
``agent.lost`` (warning) and ``agent.up`` (info) — so a recording shows every agent's gap.

The plant side (sim plant or rig bridge) reports them, once per change, because it already follows
every agent of its rig for the start, it is the rig's clock (the events carry the sample they
happened at), it exists on a lab without the launcher (systemd), and the lab router's ACL lets it
put events (the launcher runs as ``operator``, which may not). Pure: no I/O, no clock.
"""

from __future__ import annotations

from agents.kernels.plant.safety import SafetyEvent


class Presence:
    """Tokens of ``names`` (the rig's other agents). ``change(name, up)`` → the event to publish,
    or None: a loss of an agent that was up; a token appearing after ``start()`` or after a loss
    (the first tokens before the run starts are the normal start, not events)."""

    def __init__(self, names):
        self.names = set(names)
        self.up: set[str] = set()
        self.lost: set[str] = set()
        self.started = False

    def start(self) -> None:
        """The run started (sample 0 out): from now on every token that appears is news."""
        self.started = True

    def change(self, name: str, up: bool) -> SafetyEvent | None:
        if name not in self.names:
            return None
        if up:
            if name in self.up:
                return None
            self.up.add(name)
            back = name in self.lost
            self.lost.discard(name)
            if not (back or self.started):
                return None
            return SafetyEvent("agent.up", "info", f"agent {name} is {'back' if back else 'up'}",
                               {"agent": name, "back": back})
        if name not in self.up:
            return None
        self.up.discard(name)
        self.lost.add(name)
        return SafetyEvent("agent.lost", "warning", f"agent {name} lost (liveliness token gone)", {"agent": name})
