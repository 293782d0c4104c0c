"""Identification from a recording of the emulated rig (10-bit ADC, sensor noise, 0.5 V pump dead
zone), through the rig bridge in realtime: the shortened run of bench/bench_identify_rig.py.

To fit in a test, the emulated tanks are made 40 times faster (outlet areas and pump constant × 40:
the same levels at rest, time constants / 40: 1.8-5 s) and the staircase has 4 steps of 2.5 s at
Ts = 0.2 s; the recording is the recorder's .mcap archive (the input is what the board applied).
The full 36-minute staircase on the real-speed emulated rig is the bench script; its figures are in
docs/identification.md.

Why Ts = 0.2 s: what a loaded host does to a realtime run is stall a process now and then. A
stall of the emulated board longer than a period makes it skip the ticks it missed (as the
firmware does): the tanks ran on but seq·Ts did not, a stretch of time the model never sees, and
Kp, s1, s2 come out too large together. At Ts = 0.2 s the board rides out any stall shorter than
0.2 s with no time lost (measured with the board's process stopped 4 times for 150 ms: 0.4 % off;
the former 20 s run at Ts = 0.05 s came out 3.9 % off from the same stalls). Longer stalls still
cost time, more where they hit a transient (two stops of 300 ms: 2-6 % off here; the former run
2.6 % from two, 7 % from three). The rig file is
deploy/rig/emulated.toml with the board's pump watchdog at 2 s instead of 0.5 s: with one pump
command every 0.2 s, a stall of 0.3 s would trip it, and a stop inside a sample is input the
recording does not show (the watchdogs are test_rig_bridge's and test_rig_emulator's subject).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from agents.kernels.identify import physical_of
from agents.loop.scenario import load_model_file, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SPEEDUP = 40.0


def twotank(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_identify_from_a_short_realtime_staircase_of_the_emulated_rig(tmp_path):
    twin = tmp_path / "fast-twin.toml"
    twin.write_text(f'preset = "paper-fit"\norifice_area_scale = {3.443 * SPEEDUP!r}\n'
                    f"Kp_cm3_s_V = {7.687 * SPEEDUP!r}\n")
    shipped = (ROOT / "deploy" / "rig" / "emulated.toml").read_text()
    assert "\nboard_watchdog_ms = 500 " in shipped
    rig = tmp_path / "emulated.toml"
    rig.write_text(shipped.replace("\nboard_watchdog_ms = 500 ", "\nboard_watchdog_ms = 2000 "))
    link = tmp_path / "rig"
    sets = [f"plant.file={twin}", "controllers.staircase.levels_v=[4.0, 10.0, 6.0, 3.9]",
            "controllers.staircase.step_s=2.5", "duration_s=10.0", "ts_s=0.2",
            f"rigs.0.agents.plant.config={rig}", f"rigs.0.agents.board.config={rig}",
            f"rigs.0.agents.plant.port={link}", f"rigs.0.agents.board.link={link}"]
    p = twotank("run", "deploy/identify-rig-emulated.toml", "--out", str(tmp_path / "run"), "--no-progress",
                *[a for s in sets for a in ("--set", s)])
    assert p.returncode == 0, p.stderr[-3000:]
    model = tmp_path / "model.toml"
    q = twotank("identify", str(tmp_path / "run" / "identify-rig-emulated.mcap"), "--prior", str(twin),
                "--out", str(model))
    assert q.returncode == 0, q.stdout + q.stderr
    truth = physical_of(load_scenario("identify-staircase", sets[:1]).plant_params())  # Kp -10 %, s1 +10 %
    got = physical_of(load_model_file(model))
    errs = {n: getattr(got, n) / getattr(truth, n) - 1.0 for n in ("Kp", "s1", "s2")}
    print(f"emulated rig, {SPEEDUP:g}x, 10 s realtime: identified vs truth {errs}")
    # a realtime run on a shared machine sees stalls longer than a period and, rarely, a pump
    # stopped for part of a sample: 5 % here; the 36-minute bench run at real speed is the 1 % proof
    assert all(abs(e) < 0.05 for e in errs.values()), errs
    assert "held-out fit" in q.stdout
