"""What ``twotank run`` writes from what it collected (agents/apps/launcher/outputs.py), on a
collector filled by hand with the messages a run would have put (no Zenoh): issue 31, items 2 and
22, and a summary with a status whatever the trace holds (item 1).

- the final h1 / h2 are the run's last samples, not those before its first gap (a run that lost
  samples mid-run reported the level at the gap as final);
- the trace is as long as what came: an interrupted run of 10^7 samples costs the memory of the
  few it had (it took the launcher to 2.3 GB), and a scenario of more samples than a run may hold
  is refused, naming them (ts_s = 1e-9 drove the launcher out of memory);
- levels that cannot be the plant's are left out and counted, operator marks a stranger put do
  not crash the summary.
"""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pytest

from agents.apps.launcher.collector import Collector
from agents.apps.launcher.outputs import build_trace, rig_outputs, write_outputs
from agents.bus.deploy import load_deploy
from agents.core.config import ConfigError
from agents.loop.scenario import MAX_SAMPLES
from labnet import REPO
from twotank_msgs import encode
from twotank_msgs.messages import Event, Levels, Pump, Reference

RIG = "nominal"
DEPLOY = REPO / "deploy" / "paper-nominal.toml"


def h1_at(k: int) -> float:
    return 4.0 + 0.01 * k


def collected(loaded, seqs, extra_levels=(), operator=()) -> Collector:
    """A collector holding what the rig's plant, controller and scheduler put for samples ``seqs``."""
    scen = loaded.scenarios[RIG]
    col = Collector([RIG], {RIG: (scen.n_samples, scen.ts_s)})
    ts = scen.ts_s
    col.raw[(RIG, "levels")] = [encode(Levels(t=k * ts, seq=k, h1=h1_at(k), h2=3.0 + 0.001 * k, u_applied=6.0))
                                for k in seqs] + [encode(m) for m in extra_levels]
    col.raw[(RIG, "reference")] = [encode(Reference(t=k * ts, seq=k, r=5.0)) for k in seqs]
    col.raw[(RIG, "pump")] = [encode(Pump(t=k * ts, seq=k, u=6.0, source="controller")) for k in seqs]
    col.raw[(RIG, "operator")] = [encode(m) for m in operator]
    return col


def test_final_levels_are_the_last_samples_not_those_before_a_gap(tmp_path):
    loaded = load_deploy(DEPLOY, ["duration_s=10"])  # samples 0..100
    seqs = [k for k in range(101) if not 40 <= k <= 49]  # ten lost mid-run (a router restart)
    entry, captured = rig_outputs(loaded, collected(loaded, seqs), tmp_path, RIG, "completed", 1.0)
    assert entry["final"] == {"h1_cm": h1_at(100), "h2_cm": pytest.approx(3.1)}
    assert captured["complete_span"] == 39 and captured["samples"] == 91


def test_an_interrupted_long_run_costs_what_it_captured(tmp_path):
    loaded = load_deploy(DEPLOY, ["duration_s=1e6"])  # 10^7 samples: the most a run may hold
    assert loaded.scenarios[RIG].n_samples == MAX_SAMPLES
    col = collected(loaded, range(200))
    tracemalloc.start()
    res, missing, _ = build_trace(col, RIG, MAX_SAMPLES, "controller", ts=0.1)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(res.h1_cm) == 200 and len(res.u_applied_v) == 199 and np.isfinite(res.h1_cm).all()
    assert peak < 5 << 20, f"{peak / 1e6:.1f} MB for 200 samples"  # was ~1 GB of NaN and lists of 10^7
    assert missing == {"levels": 0, "reference": 0, "pump": 0, "not_the_plant": 0}
    write_outputs(loaded, col, tmp_path, "interrupted", 1.0, 0.0)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["runs"][0]["final"]["h1_cm"] == h1_at(199)
    assert len(np.load(tmp_path / f"{RIG}.npz")["h1_cm"]) == 200


@pytest.mark.parametrize("sets", [["ts_s=1e-9", "duration_s=100"], ["duration_s=1e7"]])
def test_more_samples_than_a_run_may_hold_is_refused_naming_them(sets):
    with pytest.raises(ConfigError, match=r"samples, more than the 10,000,000 a run may hold"):
        load_deploy(DEPLOY, sets)


def test_levels_no_plant_sends_are_counted_and_marks_never_crash_the_summary(tmp_path):
    """Levels a stranger put (t not seq·Ts, u = -50 V, a seq past the end) stay out of the trace;
    an operator mark on the scenario's disturbance (a stranger's too) still gives a summary."""
    loaded = load_deploy(DEPLOY, ["duration_s=10", 'disturbances=[{kind="inflow", t_start_s=2.0, t_end_s=3.0, q_cm3_s=50.0}]'])
    spoofs = [Levels(t=0.0, seq=50, h1=99.0, h2=1.0), Levels(t=6.0, seq=60, h1=99.0, h2=1.0, u_applied=-50.0),
              Levels(t=99.0, seq=990, h1=99.0, h2=1.0)]
    marks = [Event(t=2.5, seq=25, source="stranger", kind="operator.start", data={"index": 0}),
             Event(t=0.5, seq=5, source="stranger", kind="operator.end", data={"index": 0})]
    col = collected(loaded, range(101), spoofs, marks)
    write_outputs(loaded, col, tmp_path, "completed", 1.0, 0.0)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "completed"
    cap = summary["captured"][RIG]
    assert cap["not_the_plant"] == 3 and cap["complete_span"] == 100 and "metrics_error" not in cap
    tr = np.load(tmp_path / f"{RIG}.npz")
    assert np.array_equal(tr["h1_cm"], [h1_at(k) for k in range(101)]) and set(tr["u_applied_v"]) == {6.0}
    assert summary["runs"][0]["disturbance_times"] == "marked"
