"""Firmware in the loop through the real rig bridge: a board reset mid-run (reset button, and a
USB replug that reboots the board), and the closed loop of deploy/rig-firmware.toml against the
same run on the sim plant (deploy/paper-realtime.toml).

Everything is a real program started as a user starts it (`twotank router`, `twotank agent rig`,
`twotank emulate-rig --firmware`, `twotank run`), on real pseudo-terminals and a real router.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from agents.apps.launcher import free_port
from agents.kernels.plant.model import coefficients, steady_state
from agents.loop.scenario import load_scenario
from agents.loop.simulate import load_trace
from firmware import Board, rig_file
from procs import stop
from test_rig_bridge import Bus

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
PY = [sys.executable, "-m", "agents.apps.cli"]

# ts_s = 50 ms, not the board's boot period (100 ms): a board that rebooted is back at 100 ms
# until the bridge sends its settings again, which shows in the board's trace.
DEPLOY = """
scenario = "paper-nominal"
mode = "realtime"
[safety]
watchdog_periods = 6
[[rigs]]
name = "bench"
[rigs.agents.plant]
kind = "rig"
config = "{rig}"
wait_for = ["controller"]
[rigs.agents.controller]
kind = "controller"
law = "constant"
"""


def _kinds(b: Bus) -> list[str]:
    """Event kinds, for a Bus.wait condition (which holds the bus lock: Bus.kinds would deadlock)."""
    return [e.kind for e in b.events]


def _wait_board_time(board: Board, event: str, after_s: float, timeout_s: float = 30.0) -> None:
    """Wait until the board's trace is ``after_s`` of board time past its first ``event``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        tr = board.trace()
        t0 = next((r["t"] for r in tr if r["ev"] == event), None)
        if t0 is not None and tr[-1]["t"] >= t0 + after_s:
            return
        time.sleep(0.05)
    raise AssertionError(f"the board's trace did not reach {after_s} s after {event!r} in {timeout_s} s")


def _periods_after(trace: list[dict], t0: float, t1: float) -> list[float]:
    starts = [r["t_start"] for r in trace if r["ev"] == "Sample" and t0 < r["t_start"] < t1]
    return [b - a for a, b in zip(starts, starts[1:])]


def test_board_reset_and_replug_mid_run(tmp_path, firmware_binaries):
    ep = f"tcp/127.0.0.1:{free_port()}"
    link = str(tmp_path / "board-link")
    rig = rig_file(tmp_path / "rig.toml", link, firmware_binaries[1], firmware_binaries[0])
    (tmp_path / "deploy.toml").write_text(DEPLOY.format(rig=rig))
    logs = []

    def spawn(args, name):
        logs.append(open(tmp_path / f"{name}.log", "w"))
        return subprocess.Popen(PY + args, stdout=logs[-1], stderr=logs[-1], cwd=ROOT, env=ENV)

    router = spawn(["router", "--listen", ep], "router")
    board = Board(tmp_path, firmware_binaries)
    bus = Bus(ep, "bench")
    bridge = None
    try:
        bridge = spawn(["agent", "rig", "--config", str(tmp_path / "deploy.toml"), "--connect", ep,
                        "--set", "ts_s=0.05", "--set", "duration_s=600"], "bridge")
        bus.answer_u = 6.0
        bus.wait(lambda b: len(b.levels) > 20 and b.levels[-1].u_applied == 6.0, 30, "the pump at 6 V")
        assert bus.kinds().count("serial.connected") == 1

        # the reset button: the firmware reboots on the same port and says hello unasked
        board.proc.send_signal(signal.SIGUSR2)
        bus.wait(lambda b: _kinds(b).count("serial.connected") >= 2, 10, "serial.connected after the reset")
        with bus.lock:
            n_reset = len(bus.levels)
        bus.wait(lambda b: len(b.levels) > n_reset + 30 and b.levels[-1].u_applied == 6.0, 15,
                 "levels and pump back after the reset")

        # the cable: unplugged, the bridge loses the port; plugged back, the board reboots (USB power)
        board.proc.send_signal(signal.SIGUSR1)
        bus.wait(lambda b: "serial.lost" in _kinds(b), 10, "serial.lost")
        with bus.lock:
            k_lost = bus.levels[-1].seq
        _wait_board_time(board, "unplugged", 0.8)        # > the board's 500 ms watchdog, in its time
        with bus.lock:
            assert bus.levels[-1].seq == k_lost          # the board is the clock: no samples, no levels
            n_lost = len(bus.levels)
        board.proc.send_signal(signal.SIGUSR1)
        assert board.proc.stdout.readline().startswith("/dev/")
        bus.wait(lambda b: _kinds(b).count("serial.connected") >= 3, 15, "serial.connected after the replug")
        bus.wait(lambda b: len(b.levels) > n_lost + 30 and b.levels[-1].u_applied == 6.0, 15,
                 "levels and pump back after the replug")
        assert bridge.poll() is None and board.proc.poll() is None
        with bus.lock:
            seqs = [lv.seq for lv in bus.levels]
        assert seqs == sorted(set(seqs))                 # experiment time ran on across both reboots
    finally:
        bus.close()
        stop([bridge])
        rc = board.stop()
        stop([router])
        for f in logs:
            f.close()
    assert rc == 0
    tr = board.trace()
    resets = [r["t"] for r in tr if r["ev"] == "reset"]
    unplugged = next(r["t"] for r in tr if r["ev"] == "unplugged")
    assert len(resets) == 2 and resets[0] < unplugged < resets[1]
    # after each reboot the bridge set the period again: back to 50 ms from its T frame on
    t_end = max(r["t"] for r in tr)
    for t_boot, t_next in zip(resets, [unplugged, t_end]):
        t_set = next((r["t"] for r in tr if r["ev"] == "SetPeriod" and t_boot < r["t"] < t_next), None)
        assert t_set is not None, f"the bridge did not set the period again after the reboot at {t_boot:.3f} s"
        periods = _periods_after(tr, t_set + 0.051, t_next)
        assert len(periods) >= 10 and all(abs(d - 0.050) < 0.0025 for d in periods), periods
    # unplugged, the firmware's watchdog stopped the pump (the MCU runs on; nobody feeds it)
    off = [r["t"] for r in tr if r["ev"] == "duty" and r["duty"] == 0 and unplugged < r["t"] < resets[1]]
    assert off and off[0] - unplugged <= 0.5 + 0.1, (off, unplugged)
    assert all(s["pump_mv"] == 0 for s in tr if s["ev"] == "Sample" and off[0] + 0.01 < s["t"] < resets[1])


# The paper's first plateau (10 cm), shortened to stay well inside a test's minute: entered from
# rest at 9 cm, 20 s (BC saturates the pump at 12 V for ~12 s, then comes off it as h1 nears 10 cm).
DURATION_S = 20.0


def _scenario() -> list[str]:
    k = coefficients(load_scenario("paper-nominal").plant_params())
    h2, _u = steady_state(9.0, k)
    return [f"duration_s={DURATION_S}", "initial.h1_cm=9.0", f"initial.h2_cm={h2}",
            f"reference.points=[[0.0, 10.0], [{DURATION_S}, 10.0]]", "rigs.0.agents.controller.law=bc"]


def test_bc_on_the_firmware_rig_tracks_as_on_the_sim_plant(tmp_path, firmware_binaries):
    link = str(tmp_path / "rig-link")
    rig = rig_file(tmp_path / "rig.toml", link, firmware_binaries[1], firmware_binaries[0])

    def start(deploy: str, out: Path, extra: list[str]) -> subprocess.Popen:
        args = PY + ["run", deploy, "--out", str(out), "--no-progress"]
        for s in _scenario() + extra:
            args += ["--set", s]
        return subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    sim = start("deploy/paper-realtime.toml", tmp_path / "sim", [])
    fil = start("deploy/rig-firmware.toml", tmp_path / "fil",
                [f"rigs.0.agents.plant.config={rig}", f"rigs.0.agents.board.config={rig}"])
    logs = {}
    try:
        for name, proc in (("sim", sim), ("fil", fil)):
            logs[name], _ = proc.communicate(timeout=DURATION_S + 60)
            assert proc.returncode == 0, f"the {name} run exited {proc.returncode}:\n{logs[name][-3000:]}"
    finally:
        stop([sim, fil], sig=signal.SIGTERM, timeout_s=20)

    a = load_trace(tmp_path / "sim" / "nominal.npz")
    b = load_trace(tmp_path / "fil" / "nominal.npz")
    n = int(round(DURATION_S / 0.1)) + 1
    assert len(a["t_s"]) == len(b["t_s"]) == n
    # A realtime run on a loaded host may miss a sample (a NaN in its trace): compare the samples
    # both runs have, and require nearly all of them.
    both = np.isfinite(a["h1_cm"]) & np.isfinite(b["h1_cm"])
    assert both.sum() >= 0.98 * n, f"{n - both.sum()} of {n} samples missing from the traces"
    assert np.allclose(a["r_cm"], b["r_cm"])
    rel = np.where(both, np.abs(b["h1_cm"] - a["h1_cm"]) / a["r_cm"], 0.0)  # CONVENTIONS.md: max |h1 - h1_sim| / r
    k = int(np.argmax(rel))
    print(f"max |h1_fil - h1_sim| / r = {rel.max() * 100:.3f} % at t = {a['t_s'][k]:.1f} s "
          f"(sim {a['h1_cm'][k]:.4f} cm, firmware {b['h1_cm'][k]:.4f} cm)")
    # the loop really worked: h1 rose towards the plateau (0.34 cm in 20 s unloaded; a realtime
    # run on a loaded host loses some pump time to its watchdog), the pump came off its 12 V limit
    assert a["h1_cm"][-1] > a["h1_cm"][0] + 0.15 and b["h1_cm"][-1] > b["h1_cm"][0] + 0.15
    assert a["u_applied_v"][0] == b["u_applied_v"][0] == 12.0 and a["u_applied_v"][-1] < 11.0 and b["u_applied_v"][-1] < 11.0
    assert rel.max() <= 0.01, (f"h1 on the firmware rig leaves 1 % of the sim run's at t = {a['t_s'][k]:.1f} s: "
                               f"sim {a['h1_cm'][k]:.4f} cm, firmware {b['h1_cm'][k]:.4f} cm")
    assert not os.path.lexists(link)                     # the board simulator removed its link
