"""The launcher's guard: the last one out of a run whose launcher died (kill -9, a crash, its
terminal closed) before it could end the run.

``twotank run`` starts it first (``python agents/apps/launcher/guard.py RUN_DIR``: run as a file, so
that it imports the standard library only and costs the start-up nothing), and tells it on its
standard input, one line each, every process it starts (``pid PID START_TICKS ROLE``) and, at the
end of the run, ``done``. Its input closing without ``done`` means the launcher is gone. Then:

1. it waits for the launcher's agents to exit — they follow the launcher's liveliness token and stop
   by themselves (:mod:`agents.bus.lifecycle`: the rig set safe, the recorder's files closed) —
   SIGTERMs any left after AGENTS_WAIT_S and SIGKILLs them STOP_GRACE_S later;
2. it stops the router the launcher started (the router never outlives its launcher);
3. it writes the run's summary (``twotank export RUN_DIR --summary --status "aborted: launcher
   lost"``: summary.json, the traces and events.jsonl from the recorder's archive).

Every process is signalled by pid, and only if it is still the one the launcher started (its start
time in /proc matches). SIGINT and SIGHUP are ignored: a Ctrl-C in the terminal goes to the launcher,
which ends the run itself; a closed terminal kills the launcher, and the guard does its work.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

AGENTS_WAIT_S = 120.0  #: how long the agents get to stop by themselves (a recorder finishing its files), s
STOP_GRACE_S = 5.0  #: after SIGTERM, how long a process gets before SIGKILL, s
STATUS = "aborted: launcher lost"


def start_ticks(pid: int) -> int | None:
    """The start time of process ``pid`` (clock ticks since boot, /proc/<pid>/stat field 22), or
    None if there is no such process (or it is a zombie: it has exited)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rfind(")") + 2:].split()
    return None if fields[0] == "Z" else int(fields[19])


def alive(pid: int, ticks: int) -> bool:
    """Whether ``pid`` still runs and is the process that started at ``ticks``."""
    return start_ticks(pid) == ticks


def say(msg: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} guard: {msg}", file=sys.stderr, flush=True)


def read_launcher(stream) -> tuple[list[tuple[int, int, str]], bool]:
    """The processes the launcher announced (pid, start ticks, role) and whether it said ``done``."""
    procs, done = [], False
    for line in stream:
        parts = line.split()
        if parts[:1] == ["done"]:
            done = True
        elif len(parts) == 4 and parts[0] == "pid":
            procs.append((int(parts[1]), int(parts[2]), parts[3]))
    return procs, done


def stop(procs: list[tuple[int, int, str]], wait_s: float) -> None:
    """Wait up to ``wait_s`` for ``procs`` to exit, then SIGTERM those left, then SIGKILL."""
    for sig, grace in ((None, wait_s), (signal.SIGTERM, STOP_GRACE_S), (signal.SIGKILL, STOP_GRACE_S)):
        left = [p for p in procs if alive(p[0], p[1])]
        if not left:
            return
        if sig is not None:
            say(f"{', '.join(f'{role} (pid {pid})' for pid, _, role in left)} still up: {sig.name}")
            for pid, _, _ in left:
                os.kill(pid, sig)
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline and any(alive(p[0], p[1]) for p in left):
            time.sleep(0.1)


def main(argv: list[str]) -> int:
    run_dir = Path(argv[0])
    for s in (signal.SIGINT, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)
    procs, done = read_launcher(sys.stdin)
    if done:
        return 0
    log = open(run_dir / "logs" / "guard.log", "ab", buffering=0)  # only a run that needed it has one
    os.dup2(log.fileno(), 1)
    os.dup2(log.fileno(), 2)
    say(f"the launcher is gone without ending its run ({run_dir}): its agents stop by themselves")
    stop([p for p in procs if p[2] != "router"], AGENTS_WAIT_S)
    stop([p for p in procs if p[2] == "router"], 0.0)
    say(f"writing the run's summary ({STATUS})")
    r = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", str(run_dir), "--summary",
                        "--status", STATUS], stdin=subprocess.DEVNULL)
    return r.returncode


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))


class Guard:
    """The launcher's side: start the guard, announce each process, say ``done`` at the end (a
    guard that is gone is no error: the run goes on without it)."""

    def __init__(self, run_dir: Path, env: dict):
        self.popen = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), str(run_dir)],
                                      stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      env=env, text=True, start_new_session=True)

    def _say(self, line: str) -> None:
        try:
            self.popen.stdin.write(line + "\n")
            self.popen.stdin.flush()
        except (OSError, ValueError):
            pass

    def note(self, pid: int, role: str) -> None:
        """Process ``pid`` (``role``: "router", or an agent's rig.name) was started for the run."""
        ticks = start_ticks(pid)
        if ticks is not None:
            self._say(f"pid {pid} {ticks} {role}")

    def done(self) -> None:
        """The run has ended (its outputs written): the guard exits."""
        self._say("done")
        try:
            self.popen.stdin.close()
            self.popen.wait(5)
        except (OSError, ValueError, subprocess.TimeoutExpired):
            pass
