"""The secure lab across hosts: router, rig PC, control PC and a colleague's laptop, each its own
network stack (:mod:`netlab`), run as a lab runs it, with faults between the hosts.

    sudo python bench/netlab_run.py [--duration-s 60] [--faults ctl,router,mon] [--only hosts,one-host,faults]

What runs where: the commands of docs/lab-network.md's "The lab across hosts", read from it
(:func:`documented_lab`) and run as written, each on its host, with
``LAB`` set to the router host's address and the run shortened by ``--set duration_s=…`` on each
agent's line (deploy/lab-example.toml; per-role credentials and the lab CA; certificates from
deploy/zenoh/make-certs.sh naming the router host's address)::

    router  198.18.0.1  twotank secrets init; make-certs.sh; twotank router ...; twotank run --host lab-host
                        (the run's supervisor, and the recorder: live gRPC stream on 198.18.0.1:9876)
    rig     198.18.0.2  twotank agent plant      (the sim plant stands in for the rig bridge)
    ctl     198.18.0.3  twotank agent controller / scheduler / metrics
    mon     198.18.0.4  twotank monitor ...; twotank view rerun+http://198.18.0.1:9876/proxy (--save live.rrd)

Faults (each optional, at fixed experiment times so runs compare):
  ctl     the control PC's cable pulled for 2 s: the plant's watchdog holds the pump at 0 within
          ``safety.watchdog_periods``; control resumes by itself when the cable is back.
  router  the router host's router killed (SIGKILL) and restarted 1 s later: the plant keeps its
          clock; every agent reconnects by itself.
  mon     the laptop's cable flapping (5 × 0.3 s): nothing on the other hosts notices.

Printed figures: sample → pump latency p50/p99 across hosts (and, with ``--one-host``, the same
run with every process on one host), time to resume after each fault, samples lost at the
supervisor and at the recorder.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
from netlab import NetLab, available  # noqa: E402  (bench/ is not a package)

DEPLOY = REPO / "deploy" / "lab-example.toml"
#: Where the lab across hosts is documented (the first page that has the section), and its title.
DOCS = (REPO / "docs" / "lab-network.md",)
SECTION = "The lab across hosts"
#: The doc's host comments ("# rig PC") -> netlab hosts.
DOC_HOSTS = {"lab host": "router", "rig pc": "rig", "control pc": "ctl", "laptop": "mon"}
ROUTER_CONFIG = REPO / "deploy" / "zenoh" / "router-lab.json5"
RIG = "rig1"
PORT = 7447
GRPC_PORT = 9876
#: deploy-file host -> netlab host (deploy/lab-example.toml names the hosts of a real lab)
HOST_OF = {"lab-host": "router", "rig-pc": "rig", "control-pc": "ctl", "laptop": "mon"}


def twotank(*args: str) -> list[str]:
    return [sys.executable, "-m", "agents.apps.cli", *args]


@dataclass
class DocLab:
    """The documented commands: the address line (``LAB=10.0.0.2``), the lab host's one-time setup,
    each host's commands in order (netlab host -> lines), and the file they were read from."""

    source: Path
    variable: str
    once: list[str]
    hosts: dict[str, list[str]]

    def script(self, line: str, address: str) -> list[str]:
        """``line`` as the doc's reader runs it: in a shell, after its address line with ``address``."""
        return ["bash", "-c", f"{self.variable}={address}\n{line}"]

    def find(self, host: str, verb: str) -> list[str]:
        """The lines of ``host`` whose command starts with ``verb`` (e.g. "twotank agent")."""
        return [x for x in self.hosts.get(host, []) if x.startswith(verb)]


def documented_lab(docs: tuple[Path, ...] = DOCS) -> DocLab:
    """The first ``sh`` block after the heading SECTION of the first of ``docs`` that has one: its
    ``NAME=value`` line, and its commands grouped by the comment lines naming a host (``# rig PC``;
    ``# once, ...``: the setup). ValueError naming what is missing."""
    for doc in docs:
        if not doc.is_file():
            continue
        lines = doc.read_text().splitlines()
        at = next((i for i, x in enumerate(lines) if x.lstrip("#").strip() == SECTION and x.startswith("#")), None)
        if at is None:
            continue
        start = next(i for i in range(at, len(lines)) if lines[i].strip() == "```sh") + 1
        block = lines[start:next(i for i in range(start, len(lines)) if lines[i].strip() == "```")]
        return _parse_block(doc, block)
    raise ValueError(f"no section {SECTION!r} with an sh block in {', '.join(map(str, docs))}")


def _parse_block(doc: Path, block: list[str]) -> DocLab:
    variable, once, hosts, group = "", [], {}, None
    for line in (x.strip() for x in block):
        if not line:
            continue
        if line.startswith("#"):
            text = line.lstrip("# ").lower()
            group = "once" if text.startswith("once") else \
                next((h for key, h in DOC_HOSTS.items() if text.startswith(key) or f" {key}" in text.split(":")[0]), None)
            if group is None:
                raise ValueError(f"{doc}: {line!r} names no host of {sorted(DOC_HOSTS)}")
        elif group is None and "=" in line.split()[0]:
            variable = line.split("=", 1)[0]
        elif group == "once":
            once.append(line)
        elif group is not None:
            hosts.setdefault(group, []).append(line)
    if not variable or not once or set(hosts) != set(DOC_HOSTS.values()):
        raise ValueError(f"{doc}: the block needs an address line, a 'once' group and every host "
                         f"({sorted(DOC_HOSTS.values())}); got {variable!r}, {len(once)} setup lines, {sorted(hosts)}")
    return DocLab(doc, variable, once, hosts)


@dataclass
class Proc:
    label: str
    popen: subprocess.Popen
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


@dataclass
class LabRun:
    """One multi-host run of the documented lab (:func:`documented_lab`) on a :class:`NetLab`
    (hosts as in HOST_OF), in ``work`` (the repository's ``deploy/`` linked there: the commands name
    it from the repository root, and the secrets, certificates and runs land in ``work``)."""

    lab: NetLab
    work: Path
    duration_s: float = 30.0
    sets: list[str] = field(default_factory=list)
    procs: dict[str, Proc] = field(default_factory=dict)
    doc: DocLab = field(default_factory=documented_lab)
    supervised: bool = True
    one_host: bool = False  #: every process on the router host (the comparison for the latency)
    runs: int = 0  #: `twotank run` lines started so far

    @property
    def address(self) -> str:
        return self.lab.addr["router"]

    @property
    def endpoint(self) -> str:
        return f"tls/{self.address}:{PORT}"

    @property
    def out(self) -> Path:
        """The directory of the latest run (``twotank run`` without --out: runs/lab-example-<time>/)."""
        found = sorted((self.work / "runs").glob("lab-example-*"), key=lambda d: d.stat().st_mtime)
        return found[-1] if found else self.work / "runs" / "none"

    def env(self) -> dict:
        e = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1",
                 PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
        for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
            e.setdefault(k, str(self.work / "xdg" / k.lower()))
        return e

    def shorten(self, line: str) -> str:
        """The documented ``line``, its run shortened (``--set duration_s``) if it runs an agent or a run."""
        extra = "".join(f" --set '{x}'" for x in [f"duration_s={self.duration_s:g}", *self.sets])
        return line + extra if line.startswith(("twotank agent", "twotank run")) else line

    def prepare(self) -> None:
        """The doc's one-time setup, on the lab host: per-role credentials and certificates."""
        self.work.mkdir(parents=True, exist_ok=True)
        if not (self.work / "deploy").exists():
            (self.work / "deploy").symlink_to(REPO / "deploy")
        for line in self.doc.once:
            self.lab.run("router", self.doc.script(line, self.address), check=True, capture_output=True,
                         cwd=self.work, env=self.env())

    def start(self, label: str, host: str, line: str) -> Proc:
        host = "router" if self.one_host else host
        log = self.work / "logs" / f"{label}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        f = open(log, "ab")
        # exec: the shell becomes the command, so that a signal to the process reaches it
        p = self.lab.popen(host, self.doc.script("exec " + self.shorten(line), self.address),
                           cwd=self.work, env=self.env(), stdout=f, stderr=subprocess.STDOUT)
        f.close()
        self.procs[label] = Proc(label, p, log)
        return self.procs[label]

    def start_router(self) -> Proc:
        n = self.procs["router-log"].text().count("router listening") if "router-log" in self.procs else 0
        p = self.start("router", "router", self.doc.find("router", "twotank router")[0])
        self.procs["router-log"] = p
        deadline = time.monotonic() + 30
        while p.text().count("router listening") <= n:
            if p.popen.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"router did not listen:\n{p.text()[-2000:]}")
            time.sleep(0.05)
        return p

    def start_agents(self) -> None:
        """Every documented agent of the rig PC and the control PC."""
        for host in ("rig", "ctl"):
            for line in self.doc.find(host, "twotank agent"):
                self.start(line.split("--name ")[1].split()[0], host, line)

    def start_supervisor(self) -> Proc:
        """The documented ``twotank run`` of the lab host (again for each run: a fresh directory)."""
        self.runs += 1
        return self.start(f"supervisor.{self.runs}", "router", self.doc.find("router", "twotank run")[0])

    def start_all(self) -> Proc:
        """The router, then every host's agents, then the supervisor (order does not matter to the
        agents: clients wait for their router, the plant waits for the others' tokens); returns the
        process whose output says when the run has started and whose exit ends it."""
        self.start_router()
        self.start_agents()
        if not self.supervised:
            line = self.doc.find("ctl", "twotank agent")[0].replace("controller", "recorder")
            self.start("recorder", "router", line + f" --out {self.work / 'runs' / 'lab-example-unsupervised'}")
            return self.procs["plant"]
        return self.start_supervisor()

    def start_viewer(self) -> Proc:
        """The laptop's documented ``twotank view`` of the live stream (it waits for the recorder)."""
        return self.start("viewer", "mon", self.doc.find("mon", "twotank view")[0])

    @staticmethod
    def wait_for_text(p: Proc, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in p.text():
                return
            if p.popen.poll() is not None:
                raise RuntimeError(f"{p.label} exited {p.popen.returncode} before {text!r}:\n{p.text()[-2000:]}")
            time.sleep(0.05)
        raise TimeoutError(f"{p.label}: no {text!r} after {timeout_s} s:\n{p.text()[-2000:]}")

    def kill_router(self) -> None:
        p = self.procs.pop("router")
        p.popen.kill()
        p.popen.wait(10)
        self.procs["router-old"] = p

    def monitor_once(self, wait_s: float = 2.0) -> subprocess.CompletedProcess:
        """The laptop's documented dashboard, for ``wait_s`` then interrupted as a person would (Ctrl-C)."""
        p = self.start("monitor", "mon", self.doc.find("mon", "twotank monitor")[0])
        time.sleep(wait_s)
        p.popen.send_signal(signal.SIGINT)
        try:
            p.popen.wait(20)
        except subprocess.TimeoutExpired:
            p.popen.kill()
            p.popen.wait(5)
        del self.procs["monitor"]
        return subprocess.CompletedProcess(p.popen.args, p.popen.returncode, p.text(), "")

    def stop_all(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> dict[str, int | None]:
        """Stop every process (supervisor and agents first, the router last); their exit codes."""
        keep = [k for k in self.procs if k not in ("router", "router-old", "router-log")]
        order = keep + [k for k in ("router",) if k in self.procs]
        for k in order:
            if self.procs[k].popen.poll() is None:
                self.procs[k].popen.send_signal(sig)
        codes = {}
        for k in order:
            p = self.procs[k].popen
            try:
                codes[k] = p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                codes[k] = p.wait(10)
        return codes


def load_summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def read_events(run_dir: Path) -> list[dict]:
    path = run_dir / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


# -- what the recordings say -------------------------------------------------------------------
def read_bus(mcap_path: Path) -> dict[str, list[tuple[int, object]]]:
    """Every decodable message of the recorder's MCAP by stream: {stream: [(log_time_ns, msg)]}.

    Read with the ``mcap`` library's own reader and ``twotank_msgs`` (not the recorder's code), so
    the figures do not depend on the code under test."""
    from mcap.reader import make_reader

    from twotank_msgs.codec import BadMessage, Decoder

    dec, out = Decoder(), {}
    with open(mcap_path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            parts = channel.topic.split("/")
            if len(parts) != 3 or parts[0] != "twotank":
                continue
            try:
                out.setdefault(parts[2], []).append((message.log_time, dec.decode(message.data)))
            except BadMessage:
                continue
    return out


def samples_lost(levels: list[tuple[int, object]], n: int) -> list[int]:
    """The seqs 0..n-1 missing from ``levels``."""
    have = {m.seq for _, m in levels}
    return [k for k in range(n) if k not in have]


def pump_gap(levels: list[tuple[int, object]], cut_ns: int, back_ns: int, ts_s: float) -> dict:
    """Around a cut of the controller from ``cut_ns`` to ``back_ns`` (wall clock, ns): how soon the
    plant side applied 0 V (s after the cut, from the samples' u_applied) and how soon after the
    cable was back a non-zero command was applied again (s)."""
    after = [(w, m) for w, m in levels if w >= cut_ns]
    zero = next(((w, m) for w, m in after if m.u_applied == 0.0), None)
    resumed = next(((w, m) for w, m in levels if w >= back_ns and m.u_applied > 0.0), None)
    before = [m.seq for w, m in levels if w < cut_ns]
    return {"zero_after_s": (zero[0] - cut_ns) / 1e9 if zero else float("nan"),
            "cut_seq": before[-1] if before else -1,
            "zero_seq": zero[1].seq if zero else -1,
            "resume_after_s": (resumed[0] - back_ns) / 1e9 if resumed else float("nan"),
            "zero_samples": sum(1 for w, m in levels if cut_ns <= w and (resumed is None or w < resumed[0])
                                and m.u_applied == 0.0)}


def ranges(seqs: list[int]) -> str:
    """[3, 4, 5, 9] -> "3..5,9" (short enough to print)."""
    out, start = [], None
    for i, k in enumerate(seqs):
        if start is None:
            start = k
        if i + 1 == len(seqs) or seqs[i + 1] != k + 1:
            out.append(f"{start}..{k}" if k > start else f"{k}")
            start = None
    return ",".join(out) or "-"


def missing_between(levels: list[tuple[int, object]], t0_ns: int, t1_ns: int) -> int:
    """How many seqs are missing between the first and the last sample received in [t0, t1]."""
    seqs = sorted({m.seq for w, m in levels if t0_ns <= w <= t1_ns})
    return (seqs[-1] - seqs[0] + 1 - len(seqs)) if seqs else -1


def events_of(bus: dict, kind_prefix: str, t0_ns: int = 0, t1_ns: int = 2**63) -> list:
    return [m for w, m in bus.get("events", []) if m.kind.startswith(kind_prefix) and t0_ns <= w <= t1_ns]


# -- the run with its faults -------------------------------------------------------------------
#: experiment time (s) at which each fault starts; the run must last past the last one + 10 s
FAULT_AT_S = {"ctl": 6.0, "router": 14.0, "mon": 22.0}


def run_with_faults(run: LabRun, faults: list[str], live_view: bool = True,
                    fault_at_s: dict[str, float] | None = None) -> dict:
    """Start the lab, apply ``faults`` at ``fault_at_s`` (default FAULT_AT_S: experiment time, s,
    of each fault's start), wait for the end, stop everything; figures."""
    fault_at_s = FAULT_AT_S if fault_at_s is None else fault_at_s
    for f in faults:
        if f not in FAULT_AT_S:
            raise ValueError(f"fault {f!r}: not one of {', '.join(FAULT_AT_S)}")
        if f not in fault_at_s:
            raise ValueError(f"fault {f!r}: no time for it in fault_at_s {fault_at_s}")
    need = max([fault_at_s[f] for f in faults], default=0.0) + 8.0
    if run.duration_s < need:
        raise ValueError(f"duration_s {run.duration_s:g} s: at least {need:g} s for faults {faults}")
    run.prepare()
    marks: dict[str, int] = {}
    fig: dict = {"faults": ",".join(faults) or "none"}
    try:
        if live_view:  # before the run: it waits for the recorder's stream
            run.start_viewer()
        sup = run.start_all()
        run.wait_for_text(sup, "agents up" if run.supervised else ": starting", 60)
        start_ns = time.time_ns()

        def at(t_s: float) -> None:
            time.sleep(max(0.0, start_ns / 1e9 + t_s - time.time()))

        for f in sorted(faults, key=fault_at_s.get):
            at(fault_at_s[f])
            marks |= apply_fault(run, f)
        mon = run.monitor_once()
        fig["monitor_after_faults"] = "ok" if mon.returncode in (0, 130) and "plant" in mon.stdout else \
            f"exit {mon.returncode}: {mon.stdout.strip()[-200:]}"
        if run.supervised:
            sup.popen.wait(run.duration_s + 60)
            fig["supervisor_exit"] = sup.popen.returncode
        else:
            run.wait_for_text(sup, "run finished", run.duration_s + 60)
        if live_view:
            run.procs["viewer"].popen.wait(30)  # the stream ended with the recorder: saved
    finally:
        codes = run.stop_all()
    bad = {k: v for k, v in codes.items() if v != 0}
    fig["exit_codes"] = "all 0" if not bad else ",".join(f"{k}={v}" for k, v in bad.items())
    fig |= analyse(run, marks, faults)
    fig["ok"] = not bad and fig.get("summary_status") in ("completed", "n/a")
    return fig


def apply_fault(run: LabRun, fault: str) -> dict[str, int]:
    """Apply ``fault`` now (see the module docstring); the wall-clock marks (ns) of its start and end."""
    marks: dict[str, int] = {}
    if fault == "ctl":
        marks["ctl_cut"] = time.time_ns()
        run.lab.cut("ctl")
        time.sleep(2.0)
        marks["ctl_back"] = time.time_ns()
        run.lab.restore("ctl")
    elif fault == "router":
        marks["router_kill"] = time.time_ns()
        run.kill_router()
        time.sleep(1.0)
        marks["router_back"] = time.time_ns()
        run.start_router()
    elif fault == "mon":
        marks["mon_flap"] = time.time_ns()
        for _ in range(5):
            run.lab.cut("mon")
            time.sleep(0.3)
            run.lab.restore("mon")
            time.sleep(0.3)
        marks["mon_flap_end"] = time.time_ns()
    return marks


def analyse(run: LabRun, marks: dict[str, int], faults: list[str]) -> dict:
    """The figures of a finished run from its summary, events and the recorder's archive."""
    out = run.out
    fig: dict = {}
    fig["summary_status"] = load_summary(out).get("status", "completed") if (out / "summary.json").exists() else \
        ("n/a" if not run.supervised else "missing")
    ts_s = 0.1
    n = int(round(run.duration_s / ts_s)) + 1
    mcaps = sorted(out.glob("*.mcap"))
    bus = read_bus(mcaps[0]) if mcaps else {}
    levels = bus.get("levels", [])
    lost = samples_lost(levels, n)
    fig["samples"] = n
    fig["lost_at_recorder"] = len(lost)
    fig["lost_seqs"] = ranges(lost)
    ends = [m for m in events_of(bus, "run.end") if m.source == "plant"]
    if ends:
        d = ends[-1].data
        fig["latency_p50_ms"] = round(float(d.get("latency_p50_ms", float("nan"))), 3)
        fig["latency_p99_ms"] = round(float(d.get("latency_p99_ms", float("nan"))), 3)
        fig["lateness_p99_ms"] = round(float(d.get("lateness_p99_ms", float("nan"))), 3)
    if "ctl_cut" in marks:
        g = pump_gap(levels, marks["ctl_cut"], marks["ctl_back"], ts_s)
        fig["ctl_pump_zero_after_s"] = round(g["zero_after_s"], 3)
        fig["ctl_resume_after_s"] = round(g["resume_after_s"], 3)
        fig["ctl_samples_to_zero"] = g["zero_seq"] - g["cut_seq"] if g["zero_seq"] >= 0 else -1
        fig["ctl_watchdog_events"] = len(events_of(bus, "watchdog.", marks["ctl_cut"], marks["ctl_back"] + 5 * 10**9))
        fig["ctl_lost_events"] = len(events_of(bus, "agent.lost", marks["ctl_cut"], marks["ctl_back"] + 5 * 10**9))
    if "router_kill" in marks:
        down = [k for k in lost]  # samples the recorder missed: only while the router was away
        fig["router_down_samples_missed"] = len(down)
        seq_at = lambda ns: max([m.seq for w, m in levels if w <= ns], default=-1)  # noqa: E731
        fig["router_outage_seqs"] = f"{seq_at(marks['router_kill'])}..{seq_at(marks['router_back'] + 10 * 10**9)}"
        fig["router_missed_outside_outage"] = len([k for k in lost if not seq_at(marks["router_kill"]) < k
                                                   <= seq_at(marks["router_back"] + 10 * 10**9)])
        back = [w for w, m in levels if w >= marks["router_back"]]
        fig["router_resume_after_s"] = round((back[0] - marks["router_back"]) / 1e9, 3) if back else float("nan")
    if "mon_flap" in marks:
        t0, t1 = marks["mon_flap"], marks["mon_flap_end"] + 2 * 10**9
        fig["mon_flap_plant_events"] = len([m for m in events_of(bus, "", t0, t1)
                                            if m.kind.startswith(("safety", "agent.lost", "lockstep"))])
        fig["mon_flap_samples_missed"] = missing_between(levels, t0, t1)
    live = run.work / "live.rrd"
    if live.exists():
        from agents.shells.recorder.rrd import read_series
        got = read_series(live, f"/{RIG}/levels/h1")
        fig["lost_at_live_viewer"] = n - len({int(k) for k in got["seq"]} & set(range(n)))
    else:
        fig["lost_at_live_viewer"] = "no live.rrd"
    return fig


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python bench/netlab_run.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--duration-s", type=float, default=60.0, help="each run's experiment time (default 60 s)")
    p.add_argument("--faults", default="ctl,router,mon", help="comma list of ctl, router, mon (or none)")
    p.add_argument("--only", default="hosts,one-host,faults",
                   help="which runs: hosts (across hosts, no fault), one-host (every process on one host, "
                        "no fault), faults (across hosts with --faults); default all three")
    p.add_argument("--out", default="", help="keep the work directories under DIR (default: temp, removed)")
    p.add_argument("--unsupervised", action="store_true", help="no `twotank run --host` supervisor (agents only)")
    a = p.parse_args(argv)
    ok, why = available()
    if not ok:
        print(f"netlab_run: network namespaces are not available here: {why}", file=sys.stderr)
        return 2
    faults = [f for f in a.faults.split(",") if f and f != "none"]
    runs = {"hosts": ([], False), "one-host": ([], True), "faults": (faults, False)}
    only = [r for r in a.only.split(",") if r]
    for r in only:
        if r not in runs:
            print(f"netlab_run: --only {r!r}: not one of {', '.join(runs)}", file=sys.stderr)
            return 2
    figs: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="netlab-") as tmp:
        base = Path(a.out).resolve() if a.out else Path(tmp)
        for name in only:
            fl, one = runs[name]
            print(f"-- run {name!r}: {a.duration_s:g} s realtime, faults {','.join(fl) or 'none'}", flush=True)
            with NetLab() as lab:
                figs[name] = run_with_faults(LabRun(lab, base / name, a.duration_s, supervised=not a.unsupervised,
                                                    one_host=one), fl)
    keys = list(dict.fromkeys(k for f in figs.values() for k in f))
    print(f"\n{'figure':30s}" + "".join(f"{n:>16s}" for n in figs))
    for k in keys:
        print(f"{k:30s}" + "".join(f"{str(f.get(k, '-')):>16s}" for f in figs.values()))
    return 0 if all(f.get("ok") for f in figs.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
