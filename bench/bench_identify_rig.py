"""Identification on the emulated rig, end to end, in realtime: the proof of docs/identification.md.

    python bench/bench_identify_rig.py                 # the full 36-min staircase (36 min of wall clock)
    python bench/bench_identify_rig.py --speedup 20    # the same on a rig 20x faster (~2 min)

1. ``twotank run deploy/identify-rig-emulated.toml``: the staircase law on the emulated Arduino
   (10-bit ADC, sensor noise, 0.5 V pump dead zone) through the rig bridge, realtime, recorded;
2. ``twotank identify DIR/identify-staircase.mcap``: Kp, s1, s2 from the archive (the input is
   what the board applied: levels' ``u_applied``);
3. ``twotank simulate experiment-external -c bc`` with the nominal model and with the identified one.

Prints the identified parameters against the emulated rig's truth (the scenario's plant: pump 10 %
weaker, tank-1 outlet 10 % larger than paper-fit) and BC's steady error per plateau.

``--speedup N`` makes the emulated tanks N times faster (outlet areas and pump constant × N: the
same levels at rest, time constants / N; the staircase's steps / N) — the shortened run of the
tests, for a quick look. Figures on a shared machine: realtime runs see its load (late ticks are
printed by the emulator's log).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def twotank(*args, cwd=ROOT):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True)


def fast_twin(path: Path, speedup: float) -> None:
    """A model file: paper-fit with the outlet areas and the pump constant × speedup."""
    path.write_text(f'description = "paper-fit {speedup:g}x faster"\npreset = "paper-fit"\n'
                    f"orifice_area_scale = {3.443 * speedup!r}\nKp_cm3_s_V = {7.687 * speedup!r}\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speedup", type=float, default=1.0, help="emulated tanks this many times faster (1: the real thing)")
    ap.add_argument("--out", type=Path, default=None, help="run directory (default: a temporary one)")
    args = ap.parse_args()
    import msgspec

    from agents.kernels.identify import physical_of
    from agents.loop.scenario import load_model_file, load_scenario

    out = args.out or Path(tempfile.mkdtemp(prefix="ident-rig-"))
    out.mkdir(parents=True, exist_ok=True)
    sets = []
    prior = "paper-fit"
    if args.speedup != 1.0:
        twin = out / "fast-twin.toml"
        fast_twin(twin, args.speedup)
        step = 240.0 / args.speedup
        sets = [f"plant.file={twin}", f"controllers.staircase.step_s={step!r}", f"duration_s={9 * step!r}"]
        prior = str(twin)
    scen = load_scenario("identify-staircase", sets)
    truth = physical_of(scen.plant_params())
    print(f"emulated rig: {scen.duration_s:g} s of staircase (realtime), truth Kp {truth.Kp:.5g} cm³/(s·V), "
          f"s1 {truth.s1:.5g} cm², s2 {truth.s2:.5g} cm²; load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores",
          flush=True)
    link = out / "rig"  # a private pty link: other runs of the emulated rig keep /tmp/twotank-rig-emulated
    sets += [f"rigs.0.agents.plant.port={link}", f"rigs.0.agents.board.link={link}"]
    t0 = time.monotonic()
    p = twotank("run", "deploy/identify-rig-emulated.toml", "--out", str(out / "run"), "--no-progress",
                *[a for s in sets for a in ("--set", s)])
    wall = time.monotonic() - t0
    if p.returncode != 0:
        print(p.stderr, file=sys.stderr)
        return 1
    print(f"run: {wall:.0f} s of wall clock; {p.stderr.strip().splitlines()[-1]}")
    for log in (out / "run" / "logs").glob("*board*"):
        print("board:", *[ln for ln in log.read_text().splitlines() if "stopped after" in ln][-1:])
    model = out / "run" / "model.toml"
    q = twotank("identify", str(out / "run" / "identify-rig-emulated.mcap"), "--out", str(model), "--prior", prior)
    print(q.stdout)
    if q.returncode != 0:
        print(q.stderr, file=sys.stderr)
        return 1
    got = physical_of(load_model_file(model))
    for name in ("Kp", "s1", "s2"):
        v, w = getattr(got, name), getattr(truth, name)
        print(f"{name}: identified {v:.5g}, truth {w:.5g}: error {100 * (v / w - 1):+.3f} %")
    if args.speedup == 1.0:
        for label, over in (("nominal model (paper-fit)", []), ("identified model", [f"model.file={model}"])):
            s = load_scenario("experiment-external", over)
            from agents.loop.simulate import simulate

            res = simulate(s, s.gains("bc"))
            errs = [p.steady_error_pct for p in res.metrics.plateaus]
            print(f"BC on experiment-external, {label}: steady error per plateau "
                  + " / ".join(f"{e:.2f}" for e in errs) + " %")
    print(f"files: {out / 'run'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
