"""What an ended experiment's page offers beyond the files ``twotank run`` wrote: the report with
its figures (``twotank report RUN``) and the traces as CSV (``twotank export RUN --csv``, zipped),
each made once, when first asked for, by the same commands a user runs, in a child process, one
at a time (the service's CPU is the pages' and the rigs')."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from agents.apps.lab.runner import child_setup
from agents.apps.launcher.topology import ROOT, child_env

TIMEOUT_S = 300.0
REPORT, CSV = "report", "csv"


def _made(run: Path, kind: str) -> bool:
    return (run / "report.md").is_file() if kind == REPORT else (run / "csv.zip").is_file()


class Products:
    """The report and CSV of each run directory: ``state(run, kind)`` is "ready", "pending"
    (being made: asked for now if it was not) or "failed: why"."""

    def __init__(self):
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lab-products")
        self.lock = threading.Lock()
        self.pending: set[tuple[str, str]] = set()
        self.failed: dict[tuple[str, str], str] = {}
        self.procs: set[subprocess.Popen] = set()  #: the commands running now (stopped at close)

    def state(self, run: Path, kind: str, make: bool = True) -> str:
        key = (str(run), kind)
        if _made(run, kind):
            return "ready"
        with self.lock:
            if key in self.failed:
                return "failed: " + self.failed[key]
            if key not in self.pending and make and (run / "summary.json").is_file():
                self.pending.add(key)
                self.pool.submit(self._make, run, kind)
            return "pending" if key in self.pending else "absent"

    def _make(self, run: Path, kind: str) -> None:
        key = (str(run), kind)
        try:
            err = make_report(run, self.procs) if kind == REPORT else make_csv(run, self.procs)
        except Exception as e:  # noqa: BLE001 (said on the page)
            err = f"{type(e).__name__}: {e}"
        with self.lock:
            self.pending.discard(key)
            if err:
                self.failed[key] = err

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
        for p in list(self.procs):
            p.terminate()


def _twotank(procs: set, *args: str) -> str:
    """Run ``twotank ARGS`` (the installed code), stopped if the service dies; "" or the error's
    last lines. Not niced, unlike the simulations: a user is waiting on the page for it."""
    me = os.getpid()
    p = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", *args], cwd=ROOT, env=child_env(),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
                         preexec_fn=lambda: child_setup(me, 0))
    procs.add(p)
    try:
        _, err = p.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        p.kill()
        _, err = p.communicate()
    finally:
        procs.discard(p)
    return "" if p.returncode == 0 else f"twotank {args[0]} exited {p.returncode}: {err.strip()[-400:]}"


def make_report(run: Path, procs: set) -> str:
    """``twotank report RUN``, its figures as SVG only (what the page shows)."""
    return _twotank(procs, "report", str(run), "--formats", "svg")


def make_csv(run: Path, procs: set) -> str:
    """``twotank export RUN --csv RUN/csv``, zipped to RUN/csv.zip (written whole, then renamed)."""
    err = _twotank(procs, "export", str(run), "--csv", str(run / "csv"))
    if err:
        return err
    tmp = run / "csv.zip.part"
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted((run / "csv").glob("*.csv")):
            z.write(f, f"csv/{f.name}")
    tmp.rename(run / "csv.zip")
    return ""
