"""The rig bridge through a real pty (the emulator) and a real router: watchdogs, unplug/replug,
and a short realtime run of deploy/rig-emulated.toml."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import serial
import zenoh

from agents.hardware import protocol as p
from twotank_msgs import keys
from twotank_msgs.codec import Decoder, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Pump
from agents.apps.launcher import free_port
from procs import stop

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
PY = [sys.executable, "-m", "agents.apps.cli"]


DEPLOY = """
scenario = "paper-nominal"
mode = "realtime"
[safety]
watchdog_periods = 3
[[rigs]]
name = "bench"
[rigs.agents.plant]
kind = "rig"
port = "{link}"
wait_for = ["controller"]
[rigs.agents.controller]
kind = "controller"
law = "constant"
"""


class Bus:
    """The test's Zenoh session: plays the controller (token + pump answers), records levels/events."""

    def __init__(self, endpoint: str, rig: str):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("connect/timeout_ms", "15000")  # the router was just spawned: wait for it to listen
        self.s = zenoh.open(conf)
        self.lock = threading.Lock()
        self.levels, self.events = [], []
        self.answer_u: float | None = None
        self.rig = rig
        self.pub = self.s.declare_publisher(keys.stream(rig, Stream.PUMP))
        self.dl, self.de = Decoder(Stream.LEVELS), Decoder(Stream.EVENTS)
        self.subs = [self.s.declare_subscriber(keys.stream(rig, Stream.LEVELS), self._on_levels),
                     self.s.declare_subscriber(keys.stream(rig, Stream.EVENTS), self._on_event)]
        self.token = self.s.liveliness().declare_token(keys.alive(rig, "controller"))

    def _on_levels(self, sample):
        lv = self.dl.decode(sample.payload.to_bytes())
        with self.lock:
            self.levels.append(lv)
            u = self.answer_u
        if u is not None:  # a test controller: answer each sample (tiny, so done in the callback)
            self.pub.put(encode(Pump(t=lv.t, seq=lv.seq, u=u, source="test")))

    def _on_event(self, sample):
        ev = self.de.decode(sample.payload.to_bytes())
        with self.lock:
            self.events.append(ev)

    def wait(self, cond, timeout_s: float, what: str):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self.lock:
                if cond(self):
                    return
            time.sleep(0.02)
        with self.lock:
            raise AssertionError(f"timed out waiting for {what}; events: {[e.kind for e in self.events]}, "
                                 f"last levels: {self.levels[-3:]}")

    def kinds(self):
        with self.lock:
            return [e.kind for e in self.events]

    def close(self):
        for x in self.subs + [self.pub, self.token]:
            x.undeclare()
        self.s.close()


@pytest.fixture
def lab(tmp_path):
    procs = []

    def spawn(args, name):
        log = open(tmp_path / f"{name}.log", "w")
        proc = subprocess.Popen(PY + args, stdout=subprocess.PIPE if name == "emulator" else log, stderr=log,
                                cwd=ROOT, env=ENV, text=True)
        procs.append(proc)
        return proc

    yield spawn, tmp_path
    stop(reversed(procs))


def test_watchdogs_and_unplug_replug(lab):
    spawn, tmp = lab
    ep = f"tcp/127.0.0.1:{free_port()}"
    link = str(tmp / "rig")
    (tmp / "deploy.toml").write_text(DEPLOY.format(link=link))
    spawn(["router", "--listen", ep], "router")
    emu = spawn(["emulate-rig", "--link", link, "--set", "watchdog_ms=300", "--set", "pump_dead_zone_v=0"], "emulator")
    assert emu.stdout.readline().startswith("/dev/")
    bus = Bus(ep, "bench")
    try:
        bridge = spawn(["agent", "rig", "--config", str(tmp / "deploy.toml"), "--connect", ep], "bridge")
        bus.answer_u = 6.0
        bus.wait(lambda b: any(lv.u_applied == 6.0 for lv in b.levels), 20, "the pump at 6 V")
        assert "serial.connected" in bus.kinds()

        # the controller goes silent: the bridge's watchdog (3 periods) stops the pump
        bus.answer_u = None
        bus.wait(lambda b: "watchdog.stale" in [e.kind for e in b.events], 5, "watchdog.stale")
        bus.wait(lambda b: b.levels[-1].u_applied == 0.0, 2, "the pump at 0 V")
        bus.answer_u = 6.0
        bus.wait(lambda b: b.levels[-1].u_applied == 6.0, 3, "the pump back at 6 V")

        # the cable is pulled: an event, no crash, no levels; plugged back: resumes, time runs on
        emu.send_signal(signal.SIGUSR1)
        bus.wait(lambda b: "serial.lost" in [e.kind for e in b.events], 5, "serial.lost")
        with bus.lock:
            k_lost = bus.levels[-1].seq
        time.sleep(0.5)                                  # 5 board periods
        with bus.lock:
            assert bus.levels[-1].seq == k_lost       # the board is the clock: no samples, no levels
        emu.send_signal(signal.SIGUSR1)
        assert emu.stdout.readline().startswith("/dev/")
        bus.wait(lambda b: [e.kind for e in b.events].count("serial.connected") >= 2, 10, "serial.connected again")
        bus.wait(lambda b: b.levels[-1].u_applied == 6.0 and b.levels[-1].seq > k_lost + 5, 5, "levels resumed")
        assert bridge.poll() is None
        with bus.lock:
            seqs = [lv.seq for lv in bus.levels]
        assert seqs == sorted(set(seqs))                 # strictly increasing across the replug

        # the host dies: the board's own watchdog stops the pump
        bridge.send_signal(signal.SIGKILL)
        bridge.wait(5)
        time.sleep(0.6)                                  # > the board's 300 ms watchdog
        port = serial.Serial(link, 115200, timeout=0.05)
        port.reset_input_buffer()
        par, got, end = p.Parser(), [], time.monotonic() + 0.6
        while time.monotonic() < end:
            got += [f for f in par.feed(port.read(256)) if type(f) is p.Sample]
        port.close()
        assert got and all(s.status & p.WATCHDOG and s.pump_mv == 0 for s in got)
    finally:
        bus.close()


DISTURBANCES = ('disturbances=[{kind="outlet", t_start_s=1.5, t_end_s=2.5, scale=0.0}, '
                '{kind="inflow", t_start_s=3.0, t_end_s=4.0, q_cm3_s=50.0}]')
V2_DURATION_S = 5.0  # the inflow's end (4 s) and 1 s more: the board confirms within 0.3 s
V1_DURATION_S = 6.0  # covers the valve's start (1.5 s); ends after the v2 run's last output change
RIG_WITH_OUTPUTS = """
port = "{link}"
outputs = ["outlet1_valve", "inflow2"]
[emulator]
proto = {proto}
"""


def _start_run(out: Path, duration_s: float, sets: list[str]) -> subprocess.Popen:
    """`twotank run deploy/rig-emulated.toml` with the disturbances, its stderr to OUT.stderr."""
    args = PY + ["run", "deploy/rig-emulated.toml", "--out", str(out), "--no-progress",
                 "--set", f"duration_s={duration_s}", "--set", DISTURBANCES]
    for x in sets:
        args += ["--set", x]
    with open(f"{out}.stderr", "w") as err:
        return subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=err)


@pytest.fixture(scope="module")
def rig_runs(tmp_path_factory):
    """Two `twotank run deploy/rig-emulated.toml` side by side (each its own router on a free port,
    its own pty link), with the scenario's two disturbances: emulator, bridge, scheduler,
    controller, metrics.

    ``v2``: the deploy file as shipped (its rig file deploy/rig/emulated.toml: a protocol-2 board,
    both outputs listed; only the pty link moved to a private path), 5 s: (out dir, events, link).
    Two tests check different things of it: the deploy file's run as a whole, and the outputs.
    ``v1``: a rig file listing both outputs on a protocol-1 board, 6 s: its events. It ends after
    the v2 run's last output change, so that its teardown does not fall in the v2 run's 0.3 s
    confirmation windows (its own checks are not timed)."""
    tmp = tmp_path_factory.mktemp("rig-runs")
    link2, out2, link1, out1 = str(tmp / "v2-link"), tmp / "v2", str(tmp / "v1-link"), tmp / "v1"
    rig1 = tmp / "v1.toml"
    rig1.write_text(RIG_WITH_OUTPUTS.format(link=link1, proto=1))
    procs = [_start_run(out2, V2_DURATION_S, [f"rigs.0.agents.plant.port={link2}", f"rigs.0.agents.board.link={link2}"]),
             _start_run(out1, V1_DURATION_S, [f"rigs.0.agents.plant.config={rig1}", f"rigs.0.agents.board.config={rig1}"])]
    try:
        for proc in procs:
            proc.wait(90)
    finally:
        stop(procs)
    for name, proc, out in (("v2", procs[0], out2), ("v1", procs[1], out1)):
        assert proc.returncode == 0, f"the {name} run exited {proc.returncode}: {Path(f'{out}.stderr').read_text()[-3000:]}"

    def events(out):
        return [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]

    return {"v2": (out2, events(out2), link2), "v1": events(out1)}


def test_short_realtime_run_of_the_rig_deploy_file(rig_runs):
    """`twotank run deploy/rig-emulated.toml` as shipped: emulator, bridge, scheduler, controller, metrics."""
    out, events, link = rig_runs["v2"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary
    # The manifest has the firmware the board said in its hello, and the rig file's calibration.
    rig = summary["manifest"]["rigs"][0]
    assert rig["plant_side"] == "rig" and rig["firmware"] == "1.1.0"  # the emulated board is a v2 board (firmware 1.1.0)
    assert rig["calibration"]["path"] == str(ROOT / "deploy" / "rig" / "emulated.toml")
    assert rig["calibration"]["h2"]["gain_cm_per_v"] == 8.5106
    kinds = [e["kind"] for e in events]
    assert "serial.connected" in kinds and "run.end" in kinds
    end = next(e for e in events if e["kind"] == "run.end" and e["source"] == "plant")
    assert end["data"]["corrupted"] == 0 and end["data"]["samples"] == round(V2_DURATION_S / 0.1)
    assert not os.path.lexists(link)                    # the emulator removed its link


def test_the_bridge_applies_the_disturbances_its_outputs_can_and_a_v1_board_leaves_them_to_the_operator(rig_runs):
    """deploy/rig-emulated.toml with a rig file listing both outputs: on a protocol-2 board (the
    shipped rig file, :func:`rig_runs`) the bridge closes tank 1's outlet valve over [1.5, 2.5) s and
    runs the inflow into tank 2 over [3, 4) s
    (the board confirms each change: output.on / output.off at those samples), and publishes the
    firmware version; on a protocol-1 board it says the outputs are unavailable and drives none."""
    v2_out, ev2, _ = rig_runs["v2"]
    hello = next(e for e in ev2 if e["kind"] == "serial.connected")
    assert hello["data"]["fw_version"] == "1.1.0" and hello["data"]["proto"] == 2
    assert hello["data"]["outputs"] == "outlet1_valve,inflow2"
    outs = [(e["kind"], e["data"]["output"], e["t"]) for e in ev2 if e["kind"] in ("output.on", "output.off")]
    # On a loaded host a late pump command can trip the board's watchdog mid-disturbance: it puts
    # the output safe (output.off, with a board.watchdog event) and the bridge sets it again
    # (output.on). Each output's first on and last off are the disturbance's.
    trips = sum(e["kind"] == "board.watchdog" and e["t"] > 0 for e in ev2)
    assert 4 <= len(outs) <= 4 + 2 * trips, (outs, trips)
    first_on = {o: t for k, o, t in reversed(outs) if k == "output.on"}
    last_off = {o: t for k, o, t in outs if k == "output.off"}
    assert [(k, o) for k, o, _ in outs][:1] == [("output.on", "outlet1_valve")] and outs[-1][:2] == ("output.off", "inflow2")
    # confirmed by the board's next sample after the one the disturbance starts or ends at
    for t, want in ((first_on["outlet1_valve"], 1.5), (last_off["outlet1_valve"], 2.5), (first_on["inflow2"], 3.0),
                    (last_off["inflow2"], 4.0)):
        assert want < t <= want + 0.3, outs
    applied = [e for e in ev2 if e["kind"].startswith("output.")]
    assert {(e["data"].get("index"), e["kind"], e["data"].get("scheduled_s")) for e in applied} >= {
        (0, "output.on", 1.5), (0, "output.off", 2.5), (1, "output.on", 3.0), (1, "output.off", 4.0)}
    assert not [e for e in ev2 if e["kind"] == "outputs.unavailable"]
    # the metrics place both disturbances at those times (the rig's marks), not the scheduled ones
    run = json.loads((v2_out / "summary.json").read_text())["runs"][0]
    dist = run["metrics"]["disturbances"]
    assert [d["time_source"] for d in dist] == ["marked", "marked"] and run["disturbance_times"] == "marked"
    assert [d["t_start_s"] for d in dist] == [first_on["outlet1_valve"], first_on["inflow2"]]
    ev1 = rig_runs["v1"]  # the valve's disturbance starts at 1.5 s: not applied
    hello1 = next(e for e in ev1 if e["kind"] == "serial.connected")
    assert hello1["data"]["proto"] == 1 and hello1["data"]["outputs"] == ""
    un = [e for e in ev1 if e["kind"] == "outputs.unavailable"]
    assert un and un[0]["data"]["outputs"] == "outlet1_valve,inflow2" and "operator" in un[0]["message"]
    assert not [e for e in ev1 if e["kind"].startswith("output.")]
    assert next(e for e in ev1 if e["kind"] == "run.end" and e["source"] == "plant")["data"]["corrupted"] == 0
