"""A law that raises mid-run: caught at the sample it raised at, as a user meets it.

- In process (``twotank simulate``): a clear error naming the law and the sample, the run's status
  ``law_error`` in summary.json, and the other laws of the comparison still run.
- On the emulated rig (deploy/rig-emulated.toml's agents, a recorder added, the law a user's file
  outside the repository, real processes, realtime): the controller publishes
  ``controller.law_error`` with the traceback's last line and withholds its commands, the plant
  side's watchdog stops the pump within 3 periods, and the run ends with status ``law_error``
  with its summary, a .rrd that ``rerun rrd verify`` accepts and a complete .mcap.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.apps.law import new
from agents.shells.recorder.recover import mcap_complete, rrd_complete

ROOT = Path(__file__).resolve().parents[1]
T_RAISE_S = 3.0  #: the law raises from this sample time on (sample 30 at Ts = 0.1 s)


def raiser(folder: Path, name: str = "raiser") -> Path:
    """The starting file of ``twotank law new`` that raises from t = T_RAISE_S on."""
    path = new(name, folder)[0]
    text = path.read_text()
    old = "    (sigma,) = state\n"
    assert text.count(old) == 1
    path.write_text(text.replace(old, old + f"    if sample.t >= {T_RAISE_S}:\n"
                                            f"        raise RuntimeError(\"boom: the law gave up\")\n"))
    return path


def twotank(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def test_simulate_names_the_law_and_the_sample_and_the_others_still_run(tmp_path):
    law = raiser(tmp_path)
    p = twotank("simulate", "paper-nominal", "-c", str(law), "-c", "bc", "--set", "duration_s=20",
                "--out", str(tmp_path / "sim"), cwd=tmp_path)
    assert p.returncode == 1, p.stdout + p.stderr
    assert re.search(r"law 'raiser' raised at sample 30 \(t = 3 s\): RuntimeError: boom: the law gave up "
                     r"\(raiser\.py, line \d+, in step\)", p.stderr), p.stderr
    summary = json.loads((tmp_path / "sim" / "summary.json").read_text())
    runs = {r["controller"]: r for r in summary["runs"]}
    assert runs["raiser"]["status"] == "law_error" and "sample 30" in runs["raiser"]["error"]
    assert runs["bc"]["status"] == "completed" and runs["bc"]["metrics"]["u_max_v"] > 0
    assert (tmp_path / "sim" / "bc.npz").is_file() and not (tmp_path / "sim" / "raiser.npz").exists()


RIG_DEPLOY = """
scenario = "paper-nominal"
mode = "realtime"
[safety]
overflow_cm = 29.0
overflow_release_cm = 28.0
watchdog_periods = 3
[[rigs]]
name = "nominal"
[rigs.agents.plant]
kind = "rig"
config = "{rig}"
[rigs.agents.controller]
kind = "controller"
law = {{ file = "raiser.py" }}
[rigs.agents.scheduler]
kind = "scheduler"
[rigs.agents.metrics]
kind = "metrics"
[rigs.agents.recorder]
kind = "recorder"
[rigs.agents.board]
kind = "emulator"
config = "{rig}"
"""


def emulated_rig(tmp_path: Path) -> Path:
    """deploy/rig/emulated.toml with its pty linked in ``tmp_path`` (tests run side by side)."""
    text = (ROOT / "deploy" / "rig" / "emulated.toml").read_text()
    rig = tmp_path / "emulated.toml"
    rig.write_text(re.sub(r'(?m)^port = "[^"]*"', f'port = "{tmp_path / "pty"}"', text))
    return rig


@pytest.mark.realtime  # the emulated rig, on the wall clock
def test_a_law_raising_on_the_emulated_rig_stops_the_pump_and_ends_the_run_with_law_error(tmp_path):
    raiser(tmp_path)
    deploy = tmp_path / "my-rig.toml"
    deploy.write_text(RIG_DEPLOY.format(rig=emulated_rig(tmp_path)))
    out = tmp_path / "run"
    # --gate off: the safety gate would refuse this law before the rig (it raises in simulation
    # too); an instructor runs it anyway, as a law that raises only on the real sensors would
    p = twotank("run", str(deploy), "--out", str(out), "--no-progress", "--gate", "off", "--set", "duration_s=15",
                cwd=tmp_path, timeout=90)
    assert p.returncode == 1, p.stdout + p.stderr[-3000:]
    assert "status law_error" in p.stderr, p.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "law_error" and summary["runs"][0]["status"] == "law_error"
    (err,) = summary["law_errors"]
    k = err["seq"]
    assert k == round(T_RAISE_S / 0.1) and err["agent"] == "controller" and err["law"] == "raiser"
    assert re.search(r"RuntimeError: boom: the law gave up \(raiser\.py, line \d+, in step\)", err["error"]), err
    # no command from sample k on; the pump applied 0 V within 3 periods and from then on
    tr = np.load(out / "nominal.npz")
    u_cmd, u = tr["u_cmd_v"], tr["u_applied_v"]  # u[j]: what the pump got over [t_j, t_j+1), from levels j+1
    assert np.isfinite(u_cmd[:k]).all() and u_cmd[:k].max() > 1.0 and np.isnan(u_cmd[k:]).all()
    held = u[k:]
    held = held[np.isfinite(held)]
    first_zero = int(np.argmax(held == 0.0))
    assert held[first_zero] == 0.0 and first_zero <= 3 and (held[first_zero:] == 0.0).all(), u[k - 2:k + 10]
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    stale = [e for e in events if e["kind"] == "watchdog.stale"]
    assert stale and k < stale[0]["seq"] <= k + 3, [(e["kind"], e["seq"]) for e in events if e["seq"] >= k - 1]
    # the recordings are complete and verified
    rec = summary["recording"]
    assert rec["complete"] is True and {Path(f).suffix for f in rec["files"]} == {".rrd", ".mcap"}, rec
    rrd = next(out.glob("*.rrd"))
    assert rrd_complete(rrd) and mcap_complete(next(out.glob("*.mcap")))
    v = subprocess.run(["rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stdout + v.stderr
    assert "raiser.py" in (out / "logs" / "nominal.controller.log").read_text()  # the whole traceback, logged
