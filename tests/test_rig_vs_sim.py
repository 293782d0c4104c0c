"""The swap is faithful: the same controller (ntsmc-smooth) against the sim plant
(deploy/paper-realtime.toml) and against the emulated rig through the bridge
(deploy/rig-emulated.toml, noise, quantisation, dead zone and offsets off) tracks the same
reference to within 1 % of the level and 0.1 V of the pump, sample by sample.

Both runs are the real launcher (`twotank run`) as subprocesses, in realtime, side by side (each
its own router on a free port, its own pty link). The scenario is paper-nominal shortened to 6 s
with a reference the pump can follow in that time (a ramp 4 -> 4.3 cm over 6 s, 0.05 cm/s): the
controller works the pump all along (0.3 .. 7.5 V on the sim, never saturated), so every sample
compares the closed loop, not two tanks at rest or a pump pinned at a limit.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from agents.loop.simulate import load_trace
from procs import stop

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
PY = [sys.executable, "-m", "agents.apps.cli"]

DURATION_S = 6.0
H1_END_CM = 4.3  # the ramp's end: from 4.0 cm at t = 0
U_TOL_V = 0.1  #: how far the two runs' pump voltages may be apart at any sample
SCENARIO = [f"duration_s={DURATION_S}", f"reference.points=[[0.0, 4.0], [{DURATION_S}, {H1_END_CM}]]"]

# An ideal emulated rig: the paper's sensors exactly calibrated, 24-bit ADC (1 LSB = 0.3 uV),
# no noise, no offset, no dead zone, no model mismatch.
RIG_FILE = """
description = "ideal emulated rig (test_rig_vs_sim)"
port = "{link}"
baud = 115200
board_watchdog_ms = 500
[calibration.h1]
gain_cm_per_v = 9.3458
offset_cm = 0.0
[calibration.h2]
gain_cm_per_v = 8.5106
offset_cm = 0.0
[emulator]
adc_bits = 24
pump_dead_zone_v = 0.0
[emulator.h1]
gain_cm_per_v = 9.3458
offset_v = 0.0
noise_v = 0.0
[emulator.h2]
gain_cm_per_v = 8.5106
offset_v = 0.0
noise_v = 0.0
"""


def start_run(deploy: str, out: Path, extra: list[str]) -> subprocess.Popen:
    args = PY + ["run", deploy, "--out", str(out), "--no-progress"]
    for s in SCENARIO + extra:
        args += ["--set", s]
    return subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(proc: subprocess.Popen, what: str) -> None:
    try:
        log, _ = proc.communicate(timeout=DURATION_S + 60)
    except subprocess.TimeoutExpired:
        proc.terminate()  # the launcher stops its agents and router on SIGTERM
        log, _ = proc.communicate(timeout=20)
        raise AssertionError(f"{what} did not finish:\n{log[-3000:]}")
    assert proc.returncode == 0, f"{what} exited {proc.returncode}:\n{log[-3000:]}"


def test_same_controller_tracks_the_same_on_sim_and_emulated_rig(tmp_path):
    link = tmp_path / "rig"
    rig_file = tmp_path / "ideal-rig.toml"
    rig_file.write_text(RIG_FILE.format(link=link))
    sim = start_run("deploy/paper-realtime.toml", tmp_path / "sim", [])
    rig = start_run("deploy/rig-emulated.toml", tmp_path / "rig-run",
                    [f"rigs.0.agents.plant.config={rig_file}", f"rigs.0.agents.board.config={rig_file}"])
    try:
        finish(sim, "the sim run")
        finish(rig, "the rig run")
    finally:  # SIGTERM: the launcher stops its agents and router (SIGKILL would orphan them)
        stop([sim, rig], timeout_s=30)

    a = load_trace(tmp_path / "sim" / "nominal.npz")
    b = load_trace(tmp_path / "rig-run" / "nominal.npz")
    n = int(round(DURATION_S / 0.1)) + 1
    assert len(a["t_s"]) == len(b["t_s"]) == n
    assert np.array_equal(a["t_s"], b["t_s"])            # both clocks are t = seq * Ts from sample 0
    assert np.isfinite(a["h1_cm"]).all() and np.isfinite(b["h1_cm"]).all(), "samples missing from a trace"
    assert np.allclose(a["r_cm"], b["r_cm"])               # the same reference
    # The loop really tracked (not two idle traces that agree): h1 rose with the ramp and ends on it.
    assert a["h1_cm"][0] == 4.0 and abs(a["h1_cm"][-1] - H1_END_CM) < 0.05
    # The same commands too, sample by sample: the closed loop hides a plant that differs in the
    # levels (a pump 0.4x as strong stays within 1 % of h1 on this ramp), not in the voltage it
    # needs to track (measured: at most 0.011 V apart, the board's 1 mV steps and the sensors).
    du = np.abs(b["u_applied_v"] - a["u_applied_v"])
    j = int(np.argmax(du))
    print(f"max |u_rig - u_sim| = {du.max():.4f} V (at t = {a['t_s'][j]:.1f} s; u {a['u_applied_v'].min():.2f} .. {a['u_applied_v'].max():.2f} V)")
    assert du.max() <= U_TOL_V, (f"the rig run's pump leaves the sim run's by {du.max():.3f} V at t = {a['t_s'][j]:.1f} s: "
                                 f"sim {a['u_applied_v'][j]:.3f} V, rig {b['u_applied_v'][j]:.3f} V")
    dev = np.abs(b["h1_cm"] - a["h1_cm"])
    rel = dev / a["h1_cm"]
    k = int(np.argmax(rel))
    print(f"max |h1_rig - h1_sim| = {dev.max():.4f} cm; max relative {rel.max() * 100:.3f} % "
          f"(at t = {a['t_s'][k]:.1f} s: sim {a['h1_cm'][k]:.4f} cm, rig {b['h1_cm'][k]:.4f} cm)")
    assert rel.max() <= 0.01, (f"h1 of the rig run leaves 1 % of the sim run's at t = {a['t_s'][k]:.1f} s: "
                               f"sim {a['h1_cm'][k]:.4f} cm, rig {b['h1_cm'][k]:.4f} cm")
