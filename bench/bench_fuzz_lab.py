"""A stranger fuzzes, spoofs and floods a realtime ``twotank run``: what it costs the lab, what
reaches the run's record (issue 31, items 1, 19 and 20; the shortened test: tests/test_fuzz_lab.py).

    flock /work/suite.lock python bench/bench_fuzz_lab.py                 # 5 phases of 20 s
    python bench/bench_fuzz_lab.py --phase-s 10 --open                     # router.own_keys = false

One realtime run of deploy/paper-nominal.toml (Ts = 0.1 s, the constant law at 6 V, its recorder)
on its default open loopback router, in five phases: quiet (the warm-up), fuzz (tests/fuzz.py's
hostile payloads flat out on levels, pump, reference, disturbance, operator and the levels batch
key, with spoofed levels and pump commands of the current, the last and past samples), quiet,
flood (1 MiB puts flat out on levels, and levels on new rig names), quiet. The stranger is a plain
zenoh-python client (tests/stranger.py); an observer session (as a monitor) timestamps every
levels k and pump k it gets. Printed per phase: the stranger's puts, the sample → pump latency as
the observer sees it (p50 / p99, ms), the RSS of the router, the agents and the launcher (MB, at
the phase's end). At the end: the run's status, whether its trace is the plant's samples and
the law's 6 V throughout, what the plant rejected, what the recorder refused (by reason), the
.rrd's size and `rerun rrd verify`, the .mcap's footer. ``--open``: the same with the router open
to everyone's puts, so the agents' own defences are what stands.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from agents.bus.deploy import ZenohConfig  # noqa: E402
from agents.bus.session import open_session  # noqa: E402
from agents.core.numeric import percentiles  # noqa: E402
from agents.shells.recorder.recover import mcap_complete  # noqa: E402
from labnet import REPO, free_port, rss_kb  # noqa: E402
from stranger import Stranger  # noqa: E402
from twotank_msgs import BadMessage, Decoder, keys  # noqa: E402
from twotank_msgs.keys import Stream  # noqa: E402

RIG = "nominal"
PHASES = ("quiet", "fuzz", "quiet after fuzz", "flood", "quiet after flood")
RERUN = Path(sys.executable).parent / "rerun"


class Watch:
    """The observer: arrival time (monotonic, s) of each levels k and pump k (k = 0..n), and the levels."""

    def __init__(self, endpoint: str, n: int):
        self.session = open_session(ZenohConfig(), connect=[endpoint], connect_timeout_ms=60000)
        self.lv_at: dict[int, float] = {}
        self.pu_at: dict[int, float] = {}
        self.levels: dict[int, object] = {}
        dl, dp = Decoder(Stream.LEVELS), Decoder(Stream.PUMP)

        def on_levels(s):
            try:
                lv = dl.decode(s.payload.to_bytes())
            except BadMessage:  # a stranger's, on a router that lets it through (--open)
                return
            if lv.seq > n:  # a stranger's too: no sample of this run
                return
            self.lv_at.setdefault(lv.seq, time.monotonic())
            self.levels.setdefault(lv.seq, lv)

        def on_pump(s):
            try:
                self.pu_at.setdefault(dp.decode(s.payload.to_bytes()).seq, time.monotonic())
            except BadMessage:
                pass

        self.subs = [self.session.declare_subscriber(keys.stream(RIG, Stream.LEVELS), on_levels),
                     self.session.declare_subscriber(keys.stream(RIG, Stream.PUMP), on_pump)]

    def latency_ms(self, k0: int, k1: int) -> dict[str, float]:
        d = [self.pu_at[k] - self.lv_at[k] for k in range(k0, k1) if k in self.pu_at and k in self.lv_at]
        return {q: v * 1e3 for q, v in percentiles(d).items()} if d else {}

    def last(self) -> int:
        return max(self.lv_at, default=-1)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def lab_pids(launcher: int) -> dict[str, int]:
    """The run's processes by name (router, plant, controller, ..., launcher), children of ``launcher``."""
    out = {"launcher": launcher}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) != launcher:
            continue
        words = cmd.split()
        if "router" in words:
            out["router"] = int(d.name)
        elif "agent" in words:
            out[words[words.index("agent") + 1]] = int(d.name)
    return out


def attack(stranger: Stranger, phase: str, watch: Watch, seconds: float, n_total: int) -> None:
    """What the stranger does during ``phase`` for ``seconds`` (until its ``stop`` is set: the run ended)."""
    t_end = time.monotonic() + seconds
    if phase == "fuzz":
        while time.monotonic() < t_end and not stranger.stop.is_set():
            k = max(watch.last(), 0)
            stranger.spoof(k + 1, (k + 1) * 0.1, h1=29.0)  # plausible: the next sample
            stranger.spoof(n_total, n_total * 0.1)  # the run's last sample
            stranger.spoof(k, 0.0)  # a past t
            stranger.fuzz(50, seed=int(time.monotonic() * 1000) % 10**6, k=k)
    elif phase == "flood":
        big = b"\x00" * (1 << 20)
        th = threading.Thread(target=stranger.flood, args=(keys.stream(RIG, Stream.LEVELS), big, seconds), daemon=True)
        th.start()
        i = 0
        while time.monotonic() < t_end and not stranger.stop.is_set():
            stranger.new_rigs(200, seed=i)
            i += 1
        th.join()
    else:
        stranger.stop.wait(max(0.0, t_end - time.monotonic()))


def recorder_counts(mcap: Path) -> dict:
    try:
        with open(mcap, "rb") as f:
            return next((dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == "twotank.recorder"), {})
    except Exception as e:  # noqa: BLE001 (an incomplete file: say so)
        return {"unreadable": str(e)}


def run(phase_s: float, open_router: bool, tmp: Path) -> int:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    n = int(round((len(PHASES) * phase_s + 10.0) / 0.1))
    out = tmp / "run"
    sets = ["mode=realtime", f"duration_s={n / 10:g}", 'rigs.0.agents.controller.law="constant"',
            "rigs.0.agents.controller.gains.u_v=6.0", f'router.listen=["{ep}"]'] + (["router.own_keys=false"] if open_router else [])
    log = tmp / "twotank-run.log"
    with open(log, "wb") as f:  # a file, not a pipe: a launcher with much to say never blocks on it
        proc = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-nominal.toml", "--out",
                                 str(out), "--no-progress", "--no-table", *[x for s in sets for x in ("--set", s)]],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=f)
    watch = Watch(ep, n)
    stranger = None
    rows = []
    try:
        while watch.last() < 10:
            if proc.poll() is not None:
                print(log.read_text())
                return 1
            time.sleep(0.05)
        stranger = Stranger(ep, RIG)
        threading.Thread(target=lambda: (proc.wait(), stranger.stop.set()), daemon=True).start()  # the run's end ends the attack
        for phase in PHASES:
            if stranger.stop.is_set():
                rows.append((f"(run ended at {watch.last()})", 0, {}, {}))
                break
            k0, sent0 = watch.last(), sum(stranger.sent.values())
            attack(stranger, phase, watch, phase_s, n)
            pids = lab_pids(proc.pid)
            rows.append((phase, sum(stranger.sent.values()) - sent0, watch.latency_ms(k0 + 1, watch.last()),
                         {name: rss_kb(pid) / 1024 for name, pid in pids.items()}))
        proc.wait(timeout=phase_s + 600)
    finally:
        if stranger is not None:
            stranger.close()
        watch.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=120)
    report(rows, out, n, watch, log.read_text(), proc.returncode, open_router)
    return 0


def report(rows, out: Path, n: int, watch: Watch, err: str, rc: int, open_router: bool) -> None:
    names = ["router", "launcher", "plant", "controller", "scheduler", "metrics", "recorder"]
    print(f"\nrealtime twotank run, Ts = 0.1 s, {n} samples, router {'open to every put' if open_router else 'default (the run keeps its keys)'}")
    print(f"{'phase':<18} {'stranger puts':>13} {'latency p50/p99 ms':>19}  RSS MB: " + " ".join(f"{x:>10}" for x in names))
    for phase, sent, lat, rss in rows:
        la = f"{lat.get('p50', float('nan')):.2f} / {lat.get('p99', float('nan')):.2f}" if lat else "-"
        print(f"{phase:<18} {sent:>13,} {la:>19}          " + " ".join(f"{rss.get(x, 0):10.1f}" for x in names))
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    print(f"\ntwotank run: rc {rc}, status {summary.get('status')!r}; captured {summary.get('captured', {}).get(RIG)}")
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()] if (out / "events.jsonl").exists() else []
    end = next((e["data"] for e in events if e["kind"] == "run.end"), {})
    print(f"plant run.end: rejected {end.get('rejected')}, stale_seq {end.get('stale_seq')}, watchdog trips "
          f"{end.get('watchdog_trips')}, latency p50/p99 {end.get('latency_p50_ms', 0):.2f} / {end.get('latency_p99_ms', 0):.2f} ms")
    if (out / f"{RIG}.npz").exists():
        tr = np.load(out / f"{RIG}.npz")
        same = len(tr["h1_cm"]) == n + 1 and all(k in watch.levels and tr["h1_cm"][k] == watch.levels[k].h1 for k in range(n + 1))
        u = tr["u_applied_v"]  # what the pump got over [t_k, t_k+1): the law's 6 V unless a stranger reached it
        print(f"trace: {len(tr['h1_cm'])} samples, every h1 the plant's as the observer got it: {same}; u applied = 6 V at "
              f"{int(np.sum(u[2:] == 6.0))} of {len(u) - 2} samples; u range {np.nanmin(u):g}..{np.nanmax(u):g} V, "
              f"h1 max {np.nanmax(tr['h1_cm']):.2f} cm")
    rrd, mcap = out / "paper-nominal.rrd", out / "paper-nominal.mcap"
    v = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=600) if rrd.exists() else None
    print(f"recorder: {recorder_counts(mcap)}")
    print(f".rrd {rrd.stat().st_size / 1e6 if rrd.exists() else 0:.2f} MB, rerun rrd verify: "
          f"{'ok' if v is not None and v.returncode == 0 else (v.stdout + v.stderr).strip()[-300:] if v else 'no file'}; "
          f".mcap {mcap.stat().st_size / 1e6 if mcap.exists() else 0:.2f} MB, footer: {mcap.exists() and mcap_complete(mcap)}")
    if rc != 0:
        print(err[-3000:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phase-s", type=float, default=20.0, help="seconds of each of the five phases")
    ap.add_argument("--open", action="store_true", help="router.own_keys = false: anyone may put on the run's keys")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        return run(a.phase_s, a.open, Path(d))


if __name__ == "__main__":
    raise SystemExit(main())
