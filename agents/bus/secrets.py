"""Per-role credentials for the lab router: ``twotank secrets init``, and reading them back.

``twotank secrets init [--dir DIR] [--roles ROLE ...] [--force]`` writes, in DIR (default
``secrets/zenoh``, created mode 0700):

- ``<role>.toml`` for each role, mode 0600: ``user = "<role>"`` and a random ``password`` — the file an
  agent's deploy entry names as its credentials (read with :func:`load_credentials`);
- ``router-users.txt``, mode 0600: the router's user/password dictionary (Zenoh
  ``transport.auth.usrpwd.dictionary_file``, one ``user:password`` line per role), rebuilt from every
  ``<role>.toml`` in DIR, so adding a role later keeps the others.

Nothing is overwritten without ``--force``. Nothing here is ever committed: DIR is in ``.gitignore``.
The usernames are the role names, which the router's access control (deploy/zenoh/router-lab.json5)
matches.
"""

from __future__ import annotations

import argparse
import os
import secrets as _random
import stat
import sys
from pathlib import Path

import msgspec

from agents.core.config import ConfigError, load

#: Every role the lab router knows (its ACL names them): one per agent kind, ``operator`` for
#: ``twotank param`` and the launcher, ``monitor`` for ``twotank monitor`` (read only).
ROLES: tuple[str, ...] = (
    "plant", "rig", "controller", "scheduler", "metrics", "recorder", "emulator", "boardsim", "monitor", "operator")
DEFAULT_DIR = Path("secrets/zenoh")
DICTIONARY = "router-users.txt"
#: Random bytes per password (base64url text of 32 characters).
PASSWORD_BYTES = 24


class Credentials(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """A Zenoh user/password pair (``transport.auth.usrpwd.user`` / ``.password``)."""

    user: str
    password: str

    def __post_init__(self) -> None:
        if not self.user or ":" in self.user or any(c.isspace() for c in self.user):
            raise ValueError(f"user {self.user!r} is invalid: non-empty, no ':' and no whitespace")
        if not self.password or "\n" in self.password:
            raise ValueError("password is invalid: non-empty, one line")

    def __repr__(self) -> str:  # never print a password by accident
        return f"Credentials(user={self.user!r}, password=<hidden>)"


def load_credentials(path: str | Path) -> Credentials:
    """The credentials in ``path`` (a ``<role>.toml`` written by ``secrets init``).

    Raises ConfigError if the file is missing, malformed, or readable by group or others (a secret
    that leaked on disk is refused rather than used).
    """
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such credentials file (make it with `twotank secrets init`)") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"{p}: credentials file is mode {stat.S_IMODE(mode):04o}; make it private: chmod 600 {p}")
    return load(p, Credentials)


def zenoh_auth_json(creds: Credentials) -> str:
    """JSON for ``config.insert_json5("transport/auth/usrpwd", ...)`` of a client session."""
    return msgspec.json.encode({"user": creds.user, "password": creds.password}).decode()


def _write_private(path: Path, text: str, force: bool) -> None:
    """Write ``text`` to ``path`` created with mode 0600 (exclusive unless ``force``)."""
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    fd = os.open(path, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)  # an existing file overwritten with --force gets 0600 too
        os.write(fd, text.encode("utf-8"))
    finally:
        os.close(fd)


def init(directory: str | Path = DEFAULT_DIR, roles: tuple[str, ...] | list[str] = ROLES, force: bool = False) -> list[Path]:
    """Write random credentials for ``roles`` and the router's dictionary into ``directory``.

    Returns the files written. Raises FileExistsError naming the first file that exists (nothing is
    written then) unless ``force``; ValueError on a bad role name.
    """
    d = Path(directory)
    roles = list(dict.fromkeys(roles))
    for r in roles:
        Credentials(user=r, password="x")  # validates the name
    targets = [d / f"{r}.toml" for r in roles]
    if not force:
        for t in targets:
            if t.exists():
                raise FileExistsError(f"{t} exists: not overwritten (use --force to replace it)")
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(d, 0o700)
    written = []
    for r, t in zip(roles, targets):
        pw = _random.token_urlsafe(PASSWORD_BYTES)
        text = (
            f"# twotank lab credentials of role {r!r}: private (mode 0600), never commit.\n"
            f'user = "{r}"\npassword = "{pw}"\n'
        )
        _write_private(t, text, force)
        written.append(t)
    # The dictionary is rebuilt from every role file in the directory (new and old roles alike).
    lines = []
    for f in sorted(d.glob("*.toml")):
        c = load_credentials(f)
        lines.append(f"{c.user}:{c.password}\n")
    dict_path = d / DICTIONARY
    _write_private(dict_path, "".join(lines), force=True)
    written.append(dict_path)
    return written


def cli(argv: list[str]) -> int:
    """``twotank secrets init``: see the module docstring."""
    ap = argparse.ArgumentParser(prog="twotank secrets", description="per-role credentials for the lab router")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("init", help="write random credentials per role and the router's dictionary")
    p.add_argument("--dir", default=str(DEFAULT_DIR), help=f"output directory (default {DEFAULT_DIR})")
    p.add_argument("--roles", nargs="+", default=list(ROLES), metavar="ROLE",
                   help=f"roles to write (default: {' '.join(ROLES)})")
    p.add_argument("--force", action="store_true", help="replace existing credentials")
    a = ap.parse_args(argv)
    try:
        files = init(a.dir, a.roles, a.force)
    except (FileExistsError, ValueError, ConfigError) as e:
        print(f"twotank secrets: {e}", file=sys.stderr)
        return 1
    for f in files:
        print(f"wrote {f} (0600)")
    print(f"router: transport.auth.usrpwd.dictionary_file = {Path(a.dir) / DICTIONARY}")
    return 0
