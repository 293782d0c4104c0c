"""Accounts and secrets of the lab service: passwords hashed with scrypt (``hashlib.scrypt``,
a fresh 16-byte salt each, parameters stored with the hash so they can be raised later), session
ids, CSRF tokens and API tokens from ``secrets`` (only their SHA-256 is stored), and the login's
rate limit. A password is never stored, logged or put on a command line in clear.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets
import threading
import time

#: scrypt's cost: N = 2^14, r = 8, p = 1 (16 MiB, ~50 ms here): the interactive-login figure of
#: the scrypt paper and of OWASP's password-storage guidance.
SCRYPT_N, SCRYPT_R, SCRYPT_P = 1 << 14, 8, 1
MIN_PASSWORD = 8  #: characters at least


def hash_password(password: str) -> str:
    """``scrypt$N$r$p$<salt b64>$<hash b64>`` of ``password`` (ValueError if it is too short)."""
    if len(password) < MIN_PASSWORD:
        raise ValueError(f"a password needs at least {MIN_PASSWORD} characters")
    salt = secrets.token_bytes(16)
    h = hashlib.scrypt(password.encode(), salt=salt, n=SCRYPT_N, r=SCRYPT_R, p=SCRYPT_P, dklen=32)
    b64 = lambda b: base64.b64encode(b).decode()  # noqa: E731
    return f"scrypt${SCRYPT_N}${SCRYPT_R}${SCRYPT_P}${b64(salt)}${b64(h)}"


def verify_password(password: str, stored: str) -> bool:
    """Whether ``password`` matches ``stored`` (constant-time compare; False for a removed account)."""
    try:
        kind, n, r, p, salt, want = stored.split("$")
        if kind != "scrypt":
            return False
        got = hashlib.scrypt(password.encode(), salt=base64.b64decode(salt), n=int(n), r=int(r), p=int(p),
                             dklen=len(base64.b64decode(want)))
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got, base64.b64decode(want))


#: Spent on a login for an unknown user, so that its answer takes as long as a wrong password's.
_DUMMY = None


def dummy_hash() -> str:
    global _DUMMY
    if _DUMMY is None:
        _DUMMY = hash_password(secrets.token_urlsafe(12))
    return _DUMMY


def new_secret() -> str:
    """A fresh secret for a session id, a CSRF token or an API token (256 bits, URL-safe)."""
    return secrets.token_urlsafe(32)


def digest(secret: str) -> str:
    """What the store keeps of a secret: its SHA-256, hex."""
    return hashlib.sha256(secret.encode()).hexdigest()


def same(a: str | None, b: str | None) -> bool:
    """Constant-time equality of two secrets (False when either is missing)."""
    return bool(a) and bool(b) and hmac.compare_digest(str(a).encode(), str(b).encode())


class LoginLimiter:
    """Failed logins per key (a user name, a client address) within a sliding window: once a
    key has ``max_failures`` of them it is locked until the oldest leaves the window. In memory:
    a restart forgets them (the window is minutes)."""

    def __init__(self, max_failures: int, window_s: float):
        self.max, self.window = max_failures, window_s
        self._fails: dict[str, list[float]] = {}
        self._lock = threading.Lock()

    def _recent(self, key: str, now: float) -> list[float]:
        xs = [t for t in self._fails.get(key, []) if now - t < self.window]
        if xs:
            self._fails[key] = xs
        else:
            self._fails.pop(key, None)
        return xs

    def locked_for(self, keys: list[str], now: float | None = None) -> float:
        """Seconds until every one of ``keys`` may try again (0: not locked)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            wait = 0.0
            for k in keys:
                xs = self._recent(k, now)
                if len(xs) >= self.max:
                    wait = max(wait, self.window - (now - xs[-self.max]))
            return wait

    def failed(self, keys: list[str], now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            for k in keys:
                self._fails.setdefault(k, []).append(now)

    def succeeded(self, key: str) -> None:
        with self._lock:
            self._fails.pop(key, None)
