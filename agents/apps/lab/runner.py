"""The queue and the runs: one dispatcher thread that starts each experiment as a ``twotank run``
child process (the same launcher, outputs, manifest and recordings as a user's own run) and
follows it to its end.

- Each rig target runs one experiment at a time, in queue order (``queue_key``; an instructor may
  move one to the front); a rig in maintenance starts none. Before a rig run the safety gate runs
  (:func:`agents.apps.lab.seams.gate`, on a small spawn pool: the service never forks itself) in
  state ``gating``; a refusal costs no rig time. Simulations run beside the rig queues, at most
  ``sim_workers`` at once, at niceness +10 (the pages and the rigs' realtime loops come first).
- The launcher runs in its own session (a Ctrl-C at the service's terminal does not reach it) and
  gets SIGTERM when the service dies (``PR_SET_PDEATHSIG``, also on kill -9): its normal stop,
  the controller stopped and the plant side's safety left to hold the pump at 0 V.
- Abort: SIGTERM to the launcher (its normal stop: every agent stopped, the rig bridge writes 0 V
  at once, the recordings closed); the experiment ends ``aborted``.
- At start (:meth:`Runner.recover`): an experiment still ``running`` in the store was cut short by
  the service's own end: its launcher (if still there) is stopped, it is marked ``interrupted``
  and its recordings are rebuilt from its archive with ``twotank export`` when not complete; a
  ``gating`` one goes back to the queue (it never touched the rig); queued ones stay queued.
"""

from __future__ import annotations

import ctypes
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path

import msgspec

from agents.apps.lab.config import LabConfig, Resolved
from agents.apps.lab.experiment import LAW_FILE, Spec, run_overrides
from agents.apps.lab.seams import gate_job
from agents.apps.lab.store import Store
from agents.apps.launcher.topology import ROOT, child_env, free_port
from agents.shells.recorder.recover import rrd_complete

POLL_S = 0.1  #: the dispatcher's period (also woken at once by a submission), s
STOP_WAIT_S = 60.0  #: how long a stopping launcher gets to close its run before SIGKILL, s
SIM_NICE = 10  #: niceness of a simulation's launcher and agents
_PR_SET_PDEATHSIG = 1
_LIBC = ctypes.CDLL(None, use_errno=True)


def child_setup(parent: int, nice: int) -> None:
    """In the child, between fork and exec: SIGTERM when the service dies (and if it died already),
    and its niceness. (An uploaded law runs in its controller agent only, under the ``limits`` its
    deploy table gets, :func:`agents.apps.lab.experiment.run_overrides`: the other processes of
    the run only read the file.)"""
    _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:
        os._exit(1)
    if nice:
        os.nice(nice)


def proc_start_time(pid: int) -> int | None:
    """The start time of process ``pid`` (clock ticks since boot, /proc/PID/stat field 22), which
    with the pid names one process (a pid is reused; the pair is not); None if it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])


def spec_of(e: dict) -> Spec:
    """The Spec an experiment's row keeps (JSON, checked when it was submitted)."""
    return msgspec.convert(json.loads(e["spec"]), Spec)


def exp_dir(data_dir: Path, eid: int) -> Path:
    """Experiment ``eid``'s directory: its uploaded law, its ``twotank run --out``, its logs."""
    return data_dir / "experiments" / f"{eid:06d}"


class Runner:
    """The dispatcher: starts queued experiments, follows runs and gates, recovers after a crash."""

    def __init__(self, cfg: LabConfig, targets: dict[str, Resolved], store: Store, data_dir: Path, on_end=None):
        self.cfg, self.targets, self.store, self.data_dir = cfg, targets, store, data_dir
        self.on_end = on_end or (lambda eid: None)  # the live feed of an experiment that ended
        self.lock = threading.Lock()
        self.procs: dict[int, subprocess.Popen] = {}
        self.gates: dict[int, Future] = {}
        self._pool: ProcessPoolExecutor | None = None
        self.wake, self.stopping = threading.Event(), threading.Event()
        self.thread = threading.Thread(target=self._loop, name="lab-dispatcher", daemon=True)
        self.errors = 0

    # -- life --------------------------------------------------------------------------------

    def start(self) -> None:
        self.recover()
        if any(r.is_rig for r in self.targets.values()):  # the gate's interpreter starts now, not at the first gate
            self.pool().submit(warm_up)
        self.thread.start()

    def stop(self) -> None:
        """The service's own stop: every running launcher stopped (its normal stop), each
        experiment marked ``interrupted``, the gate pool shut."""
        self.stopping.set()
        self.wake.set()
        self.thread.join(10)
        with self.lock:
            procs = dict(self.procs)
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        for eid, p in procs.items():
            self._wait_stopped(p)
            self.store.transition(eid, "interrupted", "the service was stopped while it ran", expect=["running"], rc=p.returncode)
        for eid in list(self.gates):
            self.store.transition(eid, "queued", "back in the queue: the service stopped while it was gated",
                                  expect=["gating"])
        if self._pool is not None:  # a gate still running is cut short: its experiment is queued again
            workers = list(getattr(self._pool, "_processes", {}).values())
            self._pool.shutdown(wait=False, cancel_futures=True)
            for w in workers:
                w.terminate()
                w.join(5)
            self._pool.shutdown(wait=True)  # its manager thread sees the workers gone: queues closed
            self._pool = None  # (no semaphore left for the resource tracker to warn of at exit)

    def _wait_stopped(self, p: subprocess.Popen) -> None:
        try:
            p.wait(STOP_WAIT_S)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)

    def pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            # its worker dies with the service (child_setup: PR_SET_PDEATHSIG), a kill -9 of it too
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=child_setup, initargs=(os.getpid(), 0))
        return self._pool

    def _loop(self) -> None:
        while not self.stopping.is_set():
            try:
                self._reap()
                self._gated()
                self._dispatch()
            except Exception as e:  # noqa: BLE001 (the dispatcher must outlive any one experiment)
                self.errors += 1
                print(f"twotank lab: dispatcher: {type(e).__name__}: {e}", file=sys.stderr)
            self.wake.wait(POLL_S)
            self.wake.clear()

    # -- the queue ---------------------------------------------------------------------------

    def busy(self) -> tuple[set[str], int]:
        """(rig targets with an experiment gating or running, simulations running)."""
        rigs, sims = set(), 0
        for e in self.store.experiments(states=("gating", "running"), limit=10000):
            if self.targets.get(e["target"]) is not None and self.targets[e["target"]].is_rig:
                rigs.add(e["target"])
            else:
                sims += 1
        return rigs, sims

    def _dispatch(self) -> None:
        queued = self.store.queue()
        if not queued:
            return
        rigs, sims = self.busy()
        down = self.store.maintenance()
        for e in queued:
            res = self.targets.get(e["target"])
            if res is None:
                self.store.transition(e["id"], "failed", f"target {e['target']!r} is no longer in the lab's configuration",
                                      expect=["queued"])
            elif res.is_rig:
                if e["target"] in rigs or e["target"] in down:
                    continue
                rigs.add(e["target"])
                self._gate(e, res)
            elif sims < self.cfg.sim_workers:
                sims += 1
                self._launch(e, res, expect="queued")

    def _overrides(self, e: dict, res: Resolved, port: int | None) -> list[str]:
        spec = spec_of(e)
        law = exp_dir(self.data_dir, e["id"]) / LAW_FILE if spec.law_file else None
        return run_overrides(spec, res, self.cfg, law, port)

    def _gate(self, e: dict, res: Resolved) -> None:
        if not self.store.transition(e["id"], "gating", "the safety gate runs", expect=["queued"]):
            return
        fut = self.pool().submit(gate_job, str(res.deploy_path), self._overrides(e, res, None))
        self.gates[e["id"]] = fut

    def _gated(self) -> None:
        for eid, fut in list(self.gates.items()):
            if not fut.done():
                continue
            del self.gates[eid]
            e = self.store.experiment(eid)
            if e is None or e["state"] != "gating":
                continue  # aborted while it was gated
            try:
                verdict = fut.result()
            except Exception as ex:  # noqa: BLE001 (a gate that crashed refuses)
                verdict = {"passed": False, "reasons": [f"the gate failed: {type(ex).__name__}: {ex}"], "figures": {},
                           "gate": "error"}
            self.store.update(eid, verdict=json.dumps(verdict))
            if not verdict["passed"]:
                self.store.transition(eid, "refused", "refused by the safety gate: " + "; ".join(verdict["reasons"]),
                                      expect=["gating"])
                continue
            self._launch(e, self.targets[e["target"]], expect="gating")

    def _launch(self, e: dict, res: Resolved, expect: str) -> None:
        """Start experiment ``e``'s ``twotank run`` (its state ``expect`` → running)."""
        d = exp_dir(self.data_dir, e["id"])
        out = d / "run"
        port = free_port()
        user = e["user_name"]
        argv = [sys.executable, "-m", "agents.apps.cli", "run", str(res.deploy_path), "--out", str(out), "--no-progress",
                "--no-table", "--operator", user, "--note", f"lab service experiment #{e['id']} of {user}"]
        for s in self._overrides(e, res, port):
            argv += ["--set", s]
        d.mkdir(parents=True, exist_ok=True)
        (d / "command.json").write_text(json.dumps(argv))
        nice, me = (0 if res.is_rig else SIM_NICE), os.getpid()
        with open(d / "launcher.log", "wb") as log:
            p = subprocess.Popen(argv, cwd=ROOT, env=child_env(), stdin=subprocess.DEVNULL, stdout=log,
                                 stderr=subprocess.STDOUT, start_new_session=True,
                                 preexec_fn=lambda: child_setup(me, nice))
        with self.lock:
            self.procs[e["id"]] = p
        ok = self.store.transition(e["id"], "running", f"twotank run started (pid {p.pid})", expect=[expect],
                                   started=time.time(), pid=p.pid, pid_start=proc_start_time(p.pid),
                                   endpoint=f"tcp/127.0.0.1:{port}")
        if not ok:  # aborted in between: stop it at once
            p.send_signal(signal.SIGTERM)

    def _reap(self) -> None:
        with self.lock:
            done = [(eid, p) for eid, p in self.procs.items() if p.poll() is not None]
            for eid, _ in done:
                del self.procs[eid]
        for eid, p in done:
            self._ended(eid, p.returncode)
            self.on_end(eid)

    def _ended(self, eid: int, rc: int) -> None:
        e = self.store.experiment(eid)
        out = exp_dir(self.data_dir, eid) / "run"
        status = ""
        try:
            status = json.loads((out / "summary.json").read_text()).get("status", "")
        except (OSError, ValueError):
            pass
        if e is not None and e["abort_requested"]:
            state, note = "aborted", f"aborted by {e['message'] or 'request'}; run status: {status or 'none'}"
        elif rc == 0 and status == "completed":
            state, note = "completed", "completed"
        else:
            state, note = "failed", f"twotank run exited with code {rc}: {status or tail(out.parent / 'launcher.log')}"
        self.store.transition(eid, state, note, expect=["running"], rc=rc)

    # -- requests from the pages -------------------------------------------------------------

    def abort(self, eid: int, who: str) -> bool:
        """Stop experiment ``eid`` (gating or running): SIGTERM to its launcher, at once."""
        e = self.store.experiment(eid)
        if e is None or e["state"] not in ("gating", "running"):
            return False
        self.store.update(eid, abort_requested=time.time(), message=who)
        if e["state"] == "gating":
            return self.store.transition(eid, "aborted", f"aborted by {who} while it was gated", expect=["gating"])
        with self.lock:
            p = self.procs.get(eid)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        self.wake.set()
        return True

    # -- after a crash -----------------------------------------------------------------------

    def recover(self) -> list[int]:
        """Experiments the store says are running or gating, from a service that ended without
        closing them (kill -9, a crash, a power cut): see the module docstring. Returns their ids."""
        ids = []
        for e in self.store.experiments(states=("running", "gating"), limit=100000):
            ids.append(e["id"])
            if e["state"] == "gating":
                self.store.transition(e["id"], "queued", "back in the queue: the service stopped while it was gated",
                                      expect=["gating"])
                continue
            stop_orphan(e)
            out = exp_dir(self.data_dir, e["id"]) / "run"
            note = recover_recordings(out)
            self.store.transition(e["id"], "interrupted", f"the service stopped while it ran; {note}",
                                  expect=["running"])
        return ids


def warm_up() -> bool:
    """Nothing: the gate pool's worker has imported this module (and with it the gate) once done."""
    return True


def stop_orphan(e: dict) -> None:
    """Stop the launcher of a run the previous service left (if it is still that process)."""
    pid = e.get("pid")
    if not pid or proc_start_time(pid) is None or proc_start_time(pid) != e.get("pid_start"):
        return
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + STOP_WAIT_S
    while proc_start_time(pid) is not None and time.monotonic() < deadline:
        time.sleep(0.1)
    if proc_start_time(pid) is not None:
        os.killpg(pid, signal.SIGKILL)


def recover_recordings(out: Path) -> str:
    """Rebuild the .rrd of a run cut short from its .mcap archive (``twotank export``) when it has
    no footer; what was done, in words."""
    rrds, mcaps = sorted(out.glob("*.rrd")), sorted(out.glob("*.mcap"))
    if rrds and all(rrd_complete(r) for r in rrds):
        return "its recordings are complete"
    if not mcaps:
        return "no recording to recover"
    rrd = mcaps[0].with_suffix(".rrd")
    tmp = out / f"{rrd.stem}.recovered.rrd"
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", "export", str(mcaps[0]), "--rrd", str(tmp)],
                       cwd=ROOT, env=child_env(), capture_output=True, text=True, timeout=600)
    if p.returncode != 0:
        return f"twotank export failed ({p.returncode}): {p.stderr.strip()[-300:]}"
    if rrd.exists():
        rrd.rename(out / f"{rrd.stem}.cut.rrd")
    tmp.rename(rrd)
    return f"{rrd.name} recovered from {mcaps[0].name} with twotank export"


def tail(path: Path, n: int = 3) -> str:
    """The last ``n`` lines of a log file, joined (for a failed experiment's message)."""
    try:
        return " / ".join(path.read_text(errors="replace").strip().splitlines()[-n:])
    except OSError:
        return "no log"
