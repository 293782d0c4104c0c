"""Who may put what on the router ``twotank run`` starts: the access control of the default lab.

The lab's record of a run is what its own agents published: the plant side's samples, the
controller's commands, the scheduler's references. On an open router anyone who reaches its port
can put on those keys, and a Zenoh sample carries no proof of who sent it (``Sample.source_info``
is empty unless the sender fills it in, and then it says whatever the sender wrote). So the proof
is where the sample came in:

- the run's own processes (the launcher and every agent it starts) reach the router through a Unix
  socket in a directory only this user may open (:func:`private_dir`, mode 0700), each with a
  Zenoh id the launcher drew for it (:func:`new_zid`, passed as ``--zid``);
- everyone else (a monitor, the operator console, ``twotank param``, a remote viewer, and any
  stranger) comes in through the TCP endpoint of ``router.listen``, as before.

The router's access control (:func:`acl`, default deny) then admits, at its ingress:

- from anyone: subscribing to ``twotank/**`` and to the liveliness tokens (reading everything, as
  before), queries on ``twotank/<rig>/params/*`` (``twotank param``), and puts on
  ``twotank/<rig>/operator`` of the run's rigs (the console's marks; each client at most
  OPERATOR_RATE_HZ of them, each at most :data:`agents.bus.session.OPERATOR_PUT_MAX_BYTES`);
- from each agent, on the socket and with its own id: puts on the streams its kind declares
  (:meth:`agents.bus.registry.AgentKind.streams`: levels for the plant side, pump and controller
  for the controller, ...) of its own rig and their batch keys, its own liveliness token
  ``twotank/<rig>/alive/<name>``, its own params queryable and its replies;
- from the launcher, on the socket with its id: its tokens ``twotank/<rig>/alive/launcher`` and
  events (``agent.restarted``).

Everything else is dropped by the router before it reaches anyone: a stranger's levels, pump,
reference, disturbance, batch or events puts, its liveliness tokens, puts on rigs the run does not
have, and an agent's puts on another's keys. A flood from a stranger costs the router its reading
and one look-up per message; no agent sees it. Pure: builds the JSON the router reads.
"""

from __future__ import annotations

import os
import secrets
import tempfile
from pathlib import Path

from twotank_msgs import keys
from twotank_msgs.keys import SAMPLED, Stream

#: The Zenoh link protocol of the run's own sessions.
LOCAL = "unixsock-stream"
#: Operator marks a client may put a second, at most (a person presses a key; a flood is cut).
OPERATOR_RATE_HZ = 20.0
#: A Unix socket's path is at most 107 bytes (sun_path); the private directory goes where it fits.
_SUN_PATH_MAX = 107

_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_DELIVER = ["put", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
            "declare_liveliness_subscriber", "liveliness_query"]
_SAMPLED = frozenset(s.value for s in SAMPLED)


def new_zid() -> str:
    """A fresh Zenoh id (32 hex digits, neither end a zero digit: its text is its canonical form)."""
    z = secrets.token_hex(16)
    return ("a" if z[0] == "0" else z[0]) + z[1:-1] + ("a" if z[-1] == "0" else z[-1])


def private_dir() -> Path:
    """A new directory only this user may open (mode 0700), short enough for a Unix socket in it."""
    base = tempfile.gettempdir()
    if len(base) + 40 > _SUN_PATH_MAX:
        base = "/tmp"
    return Path(tempfile.mkdtemp(prefix="twotank-run-", dir=base))


def local_endpoint(directory: Path) -> str:
    """The router's Unix-socket endpoint in ``directory`` (the run's own processes connect there)."""
    path = str(Path(directory) / "router.sock")
    if len(path) > _SUN_PATH_MAX:
        raise ValueError(f"{path}: longer than a Unix socket path may be ({_SUN_PATH_MAX} bytes)")
    return f"{LOCAL}/{path}"


def stream_keys(rig: str, streams) -> list[str]:
    """The keys of ``streams`` (names) of ``rig``, with the batch key of each per-sample one."""
    out = []
    for s in sorted(streams):
        out.append(keys.stream(rig, Stream(s)))
        if s in _SAMPLED:
            out.append(keys.batch(rig, Stream(s)))
    return out


def _rule(rid: str, messages: list[str], key_exprs: list[str], flow: str = "ingress") -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def acl(rigs: list[str], agents: list[tuple[str, str, str, frozenset[str]]], launcher_zid: str) -> dict:
    """The router's ``access_control`` for a run: ``rigs`` (names), ``agents`` as (rig, name, zid,
    streams it may put on), the launcher's zid. See the module docstring for what it admits."""
    rules = [_rule("read", _READ, [keys.ALL]),
             _rule("params-query", ["query"], [f"{keys.PREFIX}/*/params/*"]),
             _rule("operator", ["put"], [keys.stream(r, Stream.OPERATOR) for r in rigs]),
             _rule("deliver", _DELIVER, [keys.ALL], flow="egress"),
             _rule("launcher", ["liveliness_token"], [keys.alive(r, "launcher") for r in rigs]),
             _rule("launcher-events", ["put"], [keys.stream(r, Stream.EVENTS) for r in rigs])]
    subjects = [{"id": "everyone"}, {"id": "launcher", "link_protocols": [LOCAL], "zids": [launcher_zid]}]
    policies = [{"id": "everyone", "rules": ["read", "params-query", "operator", "deliver"], "subjects": ["everyone"]},
                {"id": "launcher", "rules": ["launcher", "launcher-events"], "subjects": ["launcher"]}]
    for rig, name, zid, streams in agents:
        who = f"{rig}/{name}"
        rules += [_rule(f"{who}:put", ["put"], stream_keys(rig, streams)),
                  _rule(f"{who}:token", ["liveliness_token"], [keys.alive(rig, name)]),
                  _rule(f"{who}:params", ["declare_queryable", "reply"], [keys.params(rig, name)])]
        subjects.append({"id": who, "link_protocols": [LOCAL], "zids": [zid]})
        policies.append({"id": who, "rules": [f"{who}:put", f"{who}:token", f"{who}:params"], "subjects": [who]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path``, readable by this user only."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


__all__ = ["LOCAL", "OPERATOR_RATE_HZ", "acl", "local_endpoint", "new_zid", "private_dir", "stream_keys",
           "write_private"]
