"""What the recorder keeps: the run's own messages, well-formed and bounded (pure: the wire contract
and the core only; no Rerun, no I/O).

:class:`Intake` decides, message by message, before anything is mapped or archived:

- the key is a stream of one of the run's rigs (``twotank/<rig>/<stream>``; another rig, a key
  outside the lab's layout: ``unknown_rig`` / ``not_a_stream``);
- the payload decodes as that stream's message, within its size bound (``undecodable``);
- it is from the agent that owns the key, as far as the message says: a levels that can be the
  plant side's (:func:`agents.core.limits.not_a_plant_sample`), a pump command from the rig's
  controller (its ``source``), an event from an agent of the rig or the launcher (``not_the_owner``);
- the key's budget is not spent (``over_budget``): a per-sample stream or metrics at most
  ``4 (N + 1) + 10,000`` messages, events 100,000 and operator marks 10,000 per rig. What the
  run's agents send stays far below (republished windows, restarts); a flood stops there, so the
  files stay bounded whatever arrives.

Everything refused is counted by reason (:attr:`Intake.rejected`) and never written. (The router
``twotank run`` starts lets no one but the owner put on a key, :mod:`agents.bus.runacl`; this
holds wherever the recorder runs.) Liveliness tokens: of the run's agents (and the launcher) on
its rigs only (``unknown_agent``).
"""

from __future__ import annotations

from typing import Any

from agents.core.limits import not_a_plant_sample
from twotank_msgs import keys
from twotank_msgs.codec import BadMessage, Decoder
from twotank_msgs.keys import SAMPLED, Stream

#: Messages a key may put into the recording: per-sample streams and metrics (x (N + 1), + slack),
#: events and operator marks (a rig's, in all).
PER_SAMPLE, SLACK, EVENTS_MAX, OPERATOR_MAX = 4, 10_000, 100_000, 10_000
LAUNCHER = "launcher"  #: the launcher's agent name on the bus (its events, its tokens)


class Intake:
    """The recorder's door (see the module docstring). ``rigs``: rig -> (N, Ts s, its agents'
    names, its controller's name or None)."""

    def __init__(self, rigs: dict[str, tuple[int, float, set[str], str | None]]):
        self.rigs = rigs
        self._dec = {s.value: Decoder(s) for s in Stream}
        self._left: dict[tuple[str, str], int] = {}
        self.rejected: dict[str, int] = {}

    def _no(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def admit(self, key: str, payload: bytes) -> Any:
        """The decoded message of ``payload`` on ``key`` if the recording keeps it, else None (counted)."""
        try:
            rig, stream, _ = keys.parse(key)
        except ValueError:
            return self._no("not_a_stream")
        spec = self.rigs.get(rig)
        if spec is None:
            return self._no("unknown_rig")
        dec = self._dec.get(stream)
        if dec is None:
            return self._no("not_a_stream")
        try:
            msg = dec.decode(payload)
        except BadMessage:
            return self._no("undecodable")
        n, ts, _agents, controller = spec
        if stream == "levels" and not_a_plant_sample(msg.seq, msg.t, msg.u_applied, n, ts) is not None:
            return self._no("not_the_owner")
        if stream == "pump" and controller is not None and msg.source != controller:
            return self._no("not_the_owner")
        if stream == "events" and msg.source not in _agents and msg.source != LAUNCHER:
            return self._no("not_the_owner")
        left = self._left.get((rig, stream))
        if left is None:
            left = (PER_SAMPLE * (n + 1) + SLACK if stream in _BUDGETED else
                    EVENTS_MAX if stream == "events" else OPERATOR_MAX)
        if left <= 0:
            return self._no("over_budget")
        self._left[(rig, stream)] = left - 1
        return msg

    def admit_token(self, key: str) -> bool:
        """Whether a liveliness change of ``key`` is one of the run's agents' (or the launcher's)."""
        try:
            rig, kind, agent = keys.parse(key)
        except ValueError:
            self._no("not_a_stream")
            return False
        spec = self.rigs.get(rig)
        if kind != "alive" or spec is None or (agent not in spec[2] and agent != LAUNCHER):
            self._no("unknown_agent")
            return False
        return True

    @property
    def n_rejected(self) -> int:
        return sum(self.rejected.values())


_BUDGETED = frozenset(s.value for s in SAMPLED) | {Stream.METRICS.value}

__all__ = ["Intake"]
