"""A limited child process: ``twotank ARGS`` run where a user's law file has to run outside its
controller agent — the safety gate (``twotank law gate``), the law check (``twotank law check``), a
prediction (``twotank predict``) — so that no process of the launcher's or the lab service's own
ever imports it.

:func:`run_limited` starts ``python -m agents.apps.cli ARGS`` with CPU-time and address-space
limits (``resource.setrlimit`` in the child, before anything of it runs: SIGXCPU at the CPU limit,
SIGKILL 5 s later; an allocation beyond the memory limit fails), a wall-clock timeout, an empty
temporary working directory, stdin closed, and an environment of :data:`KEEP` only
(:func:`limited_env`): what Python and the project need to start (the path, the locale, the time
zone, the XDG folders, the install root on ``PYTHONPATH``), and none of the caller's credentials
(an API token, a cloud key, a password in a variable). Zenoh credentials are files a deploy file
names; the child opens no session, so it never reads them. Both ``twotank run``
(:mod:`.gate`, :mod:`.command`) and the lab service (:mod:`agents.apps.lab.seams`) use it.
"""

from __future__ import annotations

import resource
import subprocess
import sys
import tempfile

from agents.apps.launcher.topology import child_env

#: The environment variables a limited child keeps (and every ``LC_*``): no credentials.
KEEP = ("PATH", "HOME", "LANG", "LANGUAGE", "TZ", "TMPDIR", "XDG_CACHE_HOME", "XDG_CONFIG_HOME",
        "XDG_DATA_HOME", "PYTHONPATH", "PYTHONUNBUFFERED")
#: The address space a limited child may use by default, MiB (numpy, the batch engine and the law).
MEMORY_MB = 2048


def limited_env() -> dict[str, str]:
    """The environment of a limited child: :func:`child_env`'s (the install root first on
    ``PYTHONPATH``), only :data:`KEEP` and ``LC_*``."""
    return {k: v for k, v in child_env().items() if k in KEEP or k.startswith("LC_")}


def _limits(cpu_s: int, memory_mb: int) -> None:  # in the child, before it runs anything
    resource.setrlimit(resource.RLIMIT_CPU, (cpu_s, cpu_s + 5))
    mem = memory_mb << 20
    resource.setrlimit(resource.RLIMIT_AS, (mem, mem))


def run_limited(args: list[str], *, timeout_s: float, cpu_s: int, memory_mb: int = MEMORY_MB,
                what: str = "twotank") -> subprocess.CompletedProcess | None:
    """``twotank ARGS`` in a limited child process (the module docstring), its output captured
    (text); None if it ran longer than ``timeout_s`` (wall s; it is killed). ``cpu_s``: its CPU
    time, s; ``memory_mb``: its address space, MiB; ``what``: the temporary folder's prefix."""
    with tempfile.TemporaryDirectory(prefix=f"{what}-") as cwd:
        try:
            return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, capture_output=True,
                                  text=True, timeout=timeout_s, preexec_fn=lambda: _limits(int(cpu_s), memory_mb),
                                  stdin=subprocess.DEVNULL, env=limited_env())
        except subprocess.TimeoutExpired:
            return None


def said(p: subprocess.CompletedProcess, n: int = 6) -> str:
    """The last ``n`` non-empty lines a child printed (stdout, then stderr), joined with " / ";
    its exit code if it printed nothing."""
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip()]
    return " / ".join(lines[-n:]) or f"exit code {p.returncode}"


__all__ = ["KEEP", "MEMORY_MB", "limited_env", "run_limited", "said"]
