"""The launcher's child processes: start one with its log file, wait for the router to listen, and
stop them all in phases (SIGTERM, wait, SIGKILL as a last resort, always by pid)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

RECORDER_MAX_WAIT_S = 600.0  #: the longest the launcher waits for a recorder to finish its files, s
STOP_GRACE_S = 5.0  #: after SIGTERM, how long an agent or the router gets before SIGKILL, s
RECORDER_LINGER_S = 0.2  #: at most this long after the recorders exit, for their last event to get out, s

#: What ``twotank router`` prints once its session is open and listening (agents.bus.router).
ROUTER_READY = b"router listening on"

#: stop_all's order: the agents, then those that record the others (they see them go), then the router.
STOP_AGENT, STOP_RECORDER, STOP_ROUTER = 0, 1, 2


class Proc:
    """A child process of the launcher: what it is (``label``), its Popen, its log file, and the
    phase :func:`stop_all` stops it in."""

    def __init__(self, label: str, argv: list[str], log_path: Path, env: dict, stop_phase: int = STOP_AGENT):
        self.label = label
        self.stop_phase = stop_phase
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.popen = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                      env=env)  # the caller's cwd: relative paths mean what they said

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    def tail(self, n: int = 8) -> str:
        """The last ``n`` lines of its log, indented (for an error message)."""
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + ln for ln in lines[-n:])

    def close_log(self) -> None:
        try:
            self._log.close()
        except OSError:
            pass


def wait_listening(router: Proc, timeout_s: float, stop: threading.Event | None = None) -> bool:
    """Wait until ``router`` has printed :data:`ROUTER_READY` in its log (it listens: a client
    connecting now gets in at its first attempt, with no retry backoff). False if it exited, did
    not listen within ``timeout_s``, or ``stop`` was set."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
        try:
            if ROUTER_READY in router.log_path.read_bytes():
                return True
        except OSError:
            pass
        if router.poll() is not None:
            return False
        time.sleep(0.005)
    return False


def stop_all(procs: list[Proc], grace_s: float = STOP_GRACE_S, recorder_wait_s: float = RECORDER_MAX_WAIT_S,
             settled: Callable[[], bool] | None = None) -> None:
    """SIGTERM every live process, wait up to ``grace_s``, SIGKILL what is left (by pid), reap all;
    phase by phase (:data:`STOP_AGENT`, then :data:`STOP_RECORDER`, then :data:`STOP_ROUTER`): a
    recorder stopped after the agents has already seen every other token go away, so it need not
    linger for them, and the router goes last. A recorder is not given a fixed grace: it is waited
    for while it writes what it has (saying so every 5 s), up to ``recorder_wait_s``; the router
    stays up meanwhile, and after the recorders exit until ``settled()`` says their last event
    (``recorder.finished``) is in, at most RECORDER_LINGER_S (all of it without ``settled``)."""
    for phase in sorted({p.stop_phase for p in procs}):
        group = [p for p in procs if p.stop_phase == phase]
        for p in group:
            _terminate(p)
        patient = phase == STOP_RECORDER
        t0 = time.monotonic()
        deadline = t0 + (recorder_wait_s if patient else grace_s)
        for p in group:
            _reap(p, deadline, t0 if patient else None)
        if patient and group:
            _linger(settled, RECORDER_LINGER_S)  # their last event through the router before it stops


def _linger(settled: Callable[[], bool] | None, limit_s: float) -> None:
    end = time.monotonic() + limit_s
    while time.monotonic() < end and not (settled is not None and settled()):
        time.sleep(0.005)


def _terminate(p: Proc) -> None:
    """SIGTERM ``p``; one stopped by a signal (SIGSTOP, a stall's frozen agent) cannot act on it
    until continued, and would only be killed after the grace: it is killed at once."""
    if p.poll() is None:
        try:
            if _stopped(p.pid):
                print(f"twotank run: {p.label} (pid {p.pid}) is stopped (frozen): killing it", file=sys.stderr)
                p.popen.kill()
            else:
                p.popen.send_signal(signal.SIGTERM)
        except ProcessLookupError:
            pass


def _stopped(pid: int) -> bool:
    """Is process ``pid`` stopped by a signal (state T in /proc/<pid>/stat; False where unknown)?"""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rfind(")") + 2:].startswith("T")


def _reap(p: Proc, deadline: float, patient_since: float | None) -> None:
    """Wait for ``p`` until ``deadline`` (monotonic), then SIGKILL it; ``patient_since``: say every
    5 s that it is still being waited for (a recorder finishing its files), since that time."""
    while True:
        rem = max(0.0, deadline - time.monotonic())
        try:
            p.popen.wait(min(rem, 5.0) if patient_since is not None else rem)
            break
        except subprocess.TimeoutExpired:
            if patient_since is not None and time.monotonic() < deadline:
                print(f"twotank run: waiting for {p.label} to finish its files "
                      f"({time.monotonic() - patient_since:.0f} s)", file=sys.stderr)
                continue
            print(f"twotank run: {p.label} (pid {p.pid}) ignored SIGTERM: killing it", file=sys.stderr)
            p.popen.kill()
            p.popen.wait()
            break
    p.close_log()
