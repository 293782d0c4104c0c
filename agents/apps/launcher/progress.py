"""The progress line of ``twotank run`` on stderr: sim time, × real time, ETA."""

from __future__ import annotations

import sys
import time


class Progress:
    """A progress line on stderr: sim time, × real time, ETA (redrawn on a tty, plain lines every
    10 % else)."""

    def __init__(self, total_s: float, stream=sys.stderr):
        self.total, self.stream = total_s, stream
        self.tty = stream.isatty()
        self.t0 = time.monotonic()
        self.last_plain = -1.0

    def update(self, sim_s: float, final: bool = False) -> None:
        """Show ``sim_s`` (s of experiment done); ``final``: the last update (ends the line)."""
        wall = time.monotonic() - self.t0
        rate = sim_s / wall if wall > 0 else 0.0
        eta = (self.total - sim_s) / rate if rate > 0 else float("inf")
        frac = min(1.0, sim_s / self.total) if self.total > 0 else 1.0
        text = f"sim {sim_s:8.1f} / {self.total:g} s  {rate:7.1f}x real time  ETA {eta:5.1f} s" if eta != float("inf") \
            else f"sim {sim_s:8.1f} / {self.total:g} s  (starting)"
        if self.tty:
            bar = "#" * int(frac * 30)
            self.stream.write(f"\r[{bar:<30}] {text}" + ("\n" if final else ""))
            self.stream.flush()
        elif final or frac - self.last_plain >= 0.1:
            self.last_plain = frac
            self.stream.write(f"twotank run: {frac * 100:5.1f}%  {text}\n")
            self.stream.flush()
