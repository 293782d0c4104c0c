"""The signals an emulated board answers (the Python emulator and the board simulator alike):
SIGUSR1 pulls or plugs the USB cable, SIGUSR2 presses the reset button, and, when the process
owns them (not under the agent runtime, which has its own), SIGTERM/SIGINT stop it. Handlers only
count; a self-pipe (``fd``) wakes up the ``select`` of the board's loop.
"""

from __future__ import annotations

import os
import signal


class Signals:
    """Counted signals (``take("usr1")``, ``take("usr2")``, ``stopped()``) and the wake-up pipe
    ``fd``; ``close`` puts back what it changed."""

    def __init__(self, own_stop: bool):
        self.counts = {"usr1": 0, "usr2": 0, "stop": 0}
        self.fd, self._wfd = os.pipe()
        os.set_blocking(self.fd, False)
        os.set_blocking(self._wfd, False)
        self._old_wakeup = signal.set_wakeup_fd(self._wfd)
        bump = lambda name: lambda *_: self.counts.__setitem__(name, self.counts[name] + 1)  # noqa: E731
        handlers = {signal.SIGUSR1: bump("usr1"), signal.SIGUSR2: bump("usr2")}
        if own_stop:
            handlers.update({signal.SIGTERM: bump("stop"), signal.SIGINT: bump("stop")})
        self._prev = {sig: signal.signal(sig, h) for sig, h in handlers.items()}

    def take(self, name: str) -> bool:
        """True (once per signal received) if ``name`` ("usr1", "usr2") came."""
        if self.counts[name]:
            self.counts[name] -= 1
            return True
        return False

    def stopped(self) -> bool:
        """A SIGTERM or SIGINT came (only counted when this object owns them)."""
        return self.counts["stop"] > 0

    def drain(self) -> None:
        try:
            os.read(self.fd, 64)
        except OSError:
            pass

    def close(self) -> None:
        signal.set_wakeup_fd(self._old_wakeup)
        for sig in (signal.SIGUSR1, signal.SIGUSR2):  # SIGTERM/SIGINT stay handled: a second one while
            signal.signal(sig, self._prev[sig])       # closing must not kill us with a non-zero status
        os.close(self.fd)
        os.close(self._wfd)
