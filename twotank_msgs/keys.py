"""Zenoh key expressions of the lab: ``twotank/<rig>/<stream>``, liveliness and parameter keys."""

from __future__ import annotations

import enum
import re

PREFIX = "twotank"
_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


class Stream(str, enum.Enum):
    """The data streams of one rig."""

    LEVELS = "levels"
    PUMP = "pump"
    REFERENCE = "reference"
    DISTURBANCE = "disturbance"
    CONTROLLER = "controller"
    METRICS = "metrics"
    EVENTS = "events"
    #: marks of the person at the rig (``twotank operator``): Event messages, kinds ``operator.*``
    OPERATOR = "operator"


#: The streams with one message per sample. In a lock-step run the lab's own observers (metrics,
#: recorder, the launcher's trace, the scheduler) read them from their batch keys (:func:`batch`):
#: each message still goes, alone, to the stream's key for the loop (controller, plant) and for any
#: other subscriber; a run of them goes to ``twotank/<rig>/batch/<stream>`` as one
#: :class:`~twotank_msgs.messages.Batch`.
SAMPLED = frozenset({Stream.LEVELS, Stream.PUMP, Stream.REFERENCE, Stream.DISTURBANCE, Stream.CONTROLLER})
BATCH = "batch"


def check_name(what: str, name: str) -> str:
    """Return ``name`` if it is a valid rig or agent name (letters, digits, ``_``, ``-``), else raise."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{what} name {name!r} is invalid: use letters, digits, '_' or '-'")
    return name


def stream(rig: str, s: Stream | str) -> str:
    """Key of stream ``s`` of rig ``rig``: ``twotank/<rig>/<stream>``."""
    return f"{PREFIX}/{check_name('rig', rig)}/{Stream(s).value}"


def batch(rig: str, s: Stream | str) -> str:
    """Batch key of a per-sample stream ``s`` of rig ``rig``: ``twotank/<rig>/batch/<stream>`` (its
    messages, several at a time, as one Batch: the lock-step observers' feed)."""
    st = Stream(s)
    if st not in SAMPLED:
        raise ValueError(f"stream {st.value!r} has no batch key: only {sorted(x.value for x in SAMPLED)} do")
    return f"{PREFIX}/{check_name('rig', rig)}/{BATCH}/{st.value}"


def unbatch(key: str) -> str | None:
    """The stream key whose messages a batch key carries (``twotank/r/batch/levels`` ->
    ``twotank/r/levels``), or None if ``key`` is not a batch key."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[0] == PREFIX and parts[2] == BATCH and parts[3] in _SAMPLED_NAMES:
        return f"{PREFIX}/{parts[1]}/{parts[3]}"
    return None


def alive(rig: str, agent: str) -> str:
    """Liveliness token key of an agent: ``twotank/<rig>/alive/<agent>``."""
    return f"{PREFIX}/{check_name('rig', rig)}/alive/{check_name('agent', agent)}"


def params(rig: str, agent: str) -> str:
    """Parameter queryable key of an agent: ``twotank/<rig>/params/<agent>``."""
    return f"{PREFIX}/{check_name('rig', rig)}/params/{check_name('agent', agent)}"


def alive_all(rig: str = "*") -> str:
    """Key expression matching every liveliness token of ``rig`` (``*``: every rig)."""
    return f"{PREFIX}/{rig}/alive/*"


def stream_all(s: Stream | str) -> str:
    """Key expression matching stream ``s`` of every rig: ``twotank/*/<stream>``."""
    return f"{PREFIX}/*/{Stream(s).value}"


def everything(rig: str = "*") -> str:
    """Key expression matching every stream of ``rig`` (``*``: every rig)."""
    return f"{PREFIX}/{rig}/*"


def batch_all(s: Stream | str, rig: str = "*") -> str:
    """Key expression matching the batch key of stream ``s`` of ``rig`` (``*``: every rig)."""
    return f"{PREFIX}/{rig}/{BATCH}/{Stream(s).value}"


ALL = f"{PREFIX}/**"
_SAMPLED_NAMES = frozenset(s.value for s in SAMPLED)


def parse(key: str) -> tuple[str, str, str | None]:
    """Split a key into (rig, kind, agent): kind is a stream name, ``alive`` or ``params``.

    Raises ValueError on a key outside the lab's layout.
    """
    parts = str(key).split("/")
    if len(parts) == 3 and parts[0] == PREFIX:
        Stream(parts[2])  # raises ValueError on an unknown stream
        return parts[1], parts[2], None
    if len(parts) == 4 and parts[0] == PREFIX and parts[2] in ("alive", "params"):
        return parts[1], parts[2], parts[3]
    raise ValueError(f"key {key!r} is not a twotank key")
