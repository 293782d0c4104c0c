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


def check_name(what: str, name: str) -> str:
    """Return ``name`` if it is a valid rig or agent name (letters, digits, ``_``, ``-``), else raise."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{what} name {name!r} is invalid: use letters, digits, '_' or '-'")
    return name


def stream(rig: str, s: Stream | str) -> str:
    """Key of stream ``s`` of rig ``rig``: ``twotank/<rig>/<stream>``."""
    return f"{PREFIX}/{check_name('rig', rig)}/{Stream(s).value}"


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


ALL = f"{PREFIX}/**"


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
