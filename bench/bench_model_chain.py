"""From the rig's model to a prediction it is held to, on the emulated rig at real speed:
identify → tune → predict → run. Prints figures, asserts nothing.

    python bench/bench_model_chain.py [--step-s 120] [--law ibc] [--variants 200] [--keep DIR]

The emulated Arduino of deploy/rig/emulated.toml (10-bit ADC on a 5 V reference, 2 mV sensor noise,
0.5 V pump dead zone) with tanks that are not the laws' model: a pump 10 % weaker and a tank-1
outlet 10 % larger than paper-fit (its ``[emulator.plant]``, written into a copy of the rig file),
on a link of its own. Everything runs in realtime through the rig bridge, as on a lab's rig:

1. identify: deploy/identify-rig-emulated.toml (the staircase 4 … 11 … 3.9 V, ``--step-s`` per step:
   9 steps), then ``twotank identify`` on its .mcap: the model file with its [uncertainty] and
   [sensors] (noise and quantum from the residuals and the readings);
2. tune: ``twotank tune LAW --scenario paper-nominal --uncertainty MODEL.toml`` (the other options
   the defaults): gains for the identified plant ± its uncertainty, through its sensors;
3. predict and run: deploy/rig-emulated.toml (paper-nominal, 1000 s) with ``model = MODEL.toml``
   and LAW with the tuned gains, ``twotank run --predict``: the band of every figure from 200 plants
   of the model, then the run;
4. ``twotank report``: each measured figure beside its band; which steady errors fell inside.

≈ 9·step_s + 1000 s of wall clock (36 min at the default). The machine is shared: the load average
is printed before and after each realtime run; a host stall longer than a period skips board
ticks (docs/identification.md), the figure that says how clean the run was.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents.apps import predict as P  # noqa: E402
from agents.kernels.identify import physical_of  # noqa: E402
from agents.loop.scenario import load_model_file, load_scenario, read_model_file  # noqa: E402

TRUTH = {"Kp_scale": 0.9, "s1_scale": 1.1}


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def twotank(args: list[str], tmp: Path) -> tuple[subprocess.CompletedProcess, float]:
    env = dict(os.environ, XDG_CONFIG_HOME=f"{tmp}/c", XDG_DATA_HOME=f"{tmp}/d", XDG_CACHE_HOME=f"{tmp}/k")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], capture_output=True, text=True, cwd=ROOT,
                       env=env)
    if p.returncode not in (0, 3):
        sys.exit(f"twotank {' '.join(args[:3])} … failed ({p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}")
    return p, time.perf_counter() - t0


def sets(pairs) -> list[str]:
    return [a for s in pairs for a in ("--set", s)]


def board_stats(run: Path) -> str:
    """The rig bridge's last serial.stats event of a run (late ticks, watchdog trips), if any."""
    ev = run / "events.jsonl"
    last = None
    for line in ev.read_text().splitlines() if ev.is_file() else []:
        if '"serial.stats"' in line or '"run.end"' in line:
            last = json.loads(line)
    return json.dumps(last.get("data", {}))[:400] if last else "(no stats event)"


def identify(tmp: Path, wiring: list[str], step_s: float) -> Path:
    run = tmp / "ident"
    print(f"1. identify: the staircase, 9 steps of {step_s:g} s, realtime; {load()}")
    _, wall = twotank(["run", "deploy/identify-rig-emulated.toml", "--out", str(run), "--no-progress",
                       *sets([f"controllers.staircase.step_s={step_s}", f"duration_s={9 * step_s}", *wiring])], tmp)
    print(f"   {wall:.0f} s; {load()}; bridge: {board_stats(run)}")
    model = tmp / "model.toml"
    p, wall = twotank(["identify", str(run / "identify-rig-emulated.mcap"), "--out", str(model)], tmp)
    print("   " + "\n   ".join(p.stdout.splitlines()[:14]))
    truth = physical_of(load_scenario("paper-nominal", [f"plant.{k}={v}" for k, v in TRUTH.items()]).plant_params())
    got, mf = physical_of(load_model_file(model)), read_model_file(model)
    for q, mean, half in zip(mf.uncertainty.quantities, mf.uncertainty.mean, mf.uncertainty.ci95):
        name = {"Kp_cm3_s_V": "Kp", "s1_cm2": "s1", "s2_cm2": "s2"}[q]
        t = getattr(truth, name)
        print(f"   {name}: identified {mean:.5g} ± {half:.3g}, truth {t:.5g}: {100 * (mean / t - 1):+.2f} % "
              f"({abs(mean - t) / half:.2f} half-widths)")
    print(f"   sensors: noise {mf.sensors.noise_std_cm:.4f} cm, quantum {mf.sensors.quantum_cm:.4f} cm "
          f"(fit {wall:.0f} s)")
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--step-s", type=float, default=120.0, help="each staircase step, s (shipped: 240)")
    ap.add_argument("--law", default="ibc")
    ap.add_argument("--variants", type=int, default=200)
    ap.add_argument("--run-s", type=float, default=1000.0, help="the run's duration, s (paper-nominal: 1000)")
    ap.add_argument("--keep", type=Path, help="keep the runs, the model and the gains there")
    a = ap.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        rig = tmp / "emulated.toml"
        rig.write_text((ROOT / "deploy" / "rig" / "emulated.toml").read_text()
                       + "\n[emulator.plant]\n" + "".join(f"{k} = {v!r}\n" for k, v in TRUTH.items()))
        link = tmp / "rig"
        wiring = [f"rigs.0.agents.plant.config={rig}", f"rigs.0.agents.board.config={rig}",
                  f"rigs.0.agents.plant.port={link}", f"rigs.0.agents.board.link={link}"]
        model = identify(tmp, wiring, a.step_s)
        gains = tmp / f"{a.law}-model.toml"
        print(f"2. tune {a.law} for the model's plants; {load()}")
        p, wall = twotank(["tune", a.law, "--scenario", "paper-nominal", "--uncertainty", str(model), "--workers", "2",
                           "--out", str(gains)], tmp)
        print("   " + "\n   ".join(p.stdout.strip().splitlines()[-16:]) + f"\n   ({wall:.0f} s)")
        dep = tmp / "dep.toml"
        dep.write_text((ROOT / "deploy" / "rig-emulated.toml").read_text()
                       .replace('name = "nominal"', 'name = "nominal"\nmodel = "model.toml"')
                       .replace('law = "ntsmc-smooth"', f'law = "{a.law}"\ngains = {{ file = "{gains.name}" }}'))
        run = tmp / "run"
        print(f"3. predict and run paper-nominal on the emulated rig, realtime; {load()}")
        p, wall = twotank(["run", str(dep), "--predict", "--predict-variants", str(a.variants), "--out", str(run),
                           "--no-progress", *sets([*wiring, f"duration_s={a.run_s}"])], tmp)
        print(f"   {wall:.0f} s; {load()}; bridge: {board_stats(run)}")
        twotank(["report", str(run), "--no-figures"], tmp)
        rows = P.compare(json.loads((run / "prediction.json").read_text()), json.loads((run / "summary.json").read_text()))
        print("4. measured vs predicted (p5 … p95)")
        for r in rows:
            mark = {True: "inside", False: "OUTSIDE", None: "—"}[r["inside"]]
            print(f"   {r['metric']:<24}{r['measured']:>12.4g}   {r['p5']:>10.4g} … {r['p95']:<10.4g} {mark}")
        st = [r for r in rows if r["metric"].endswith("steady_error_pct")]
        print(f"   steady errors inside their bands: {sum(bool(r['inside']) for r in st)} of {len(st)}; "
              f"all figures: {sum(bool(r['inside']) for r in rows)} of {sum(r['inside'] is not None for r in rows)}")
        if a.keep:
            shutil.copytree(tmp, a.keep, dirs_exist_ok=True, ignore=shutil.ignore_patterns("rig", "c", "d", "k"))
    print(f"\ntotal {time.perf_counter() - t0:.0f} s; {load()}")


if __name__ == "__main__":
    main()
