"""Stopping the processes a test started: by their pid, with a signal, then SIGKILL if they hang."""

from __future__ import annotations

import signal
import subprocess
from typing import Iterable


def stop(procs: Iterable[subprocess.Popen | None], sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> None:
    """Send ``sig`` to every process still running (in the order given), then wait for each up to
    ``timeout_s``; one that does not exit by then is killed. None entries are skipped."""
    procs = [p for p in procs if p is not None]
    for p in procs:
        if p.poll() is None:
            p.send_signal(sig)
    for p in procs:
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)
