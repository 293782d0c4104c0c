"""The figures of docs/laws.md that were corrected after outside checks, measured with the project's
own commands (each printed with the `twotank simulate` line that gives the run). Prints figures,
asserts nothing.

    python bench/bench_laws_claims.py

1. NTSMC's chattering on the 10 cm hold (150–300 s) of paper-nominal against the boundary layer φ
   and the length unit: 0 ↔ 12 V switches (consecutive samples at the two limits), total variation
   of u, h1's range; and over the whole 1000 s profile, TV(u) and switches at φ = 0.01 m (the former
   default) and 0.003 m (the default).
2. IBC and PID "with the mismatch": paper-nominal with the experiments' plant (Kp −10 %, s1 +10 %,
   no pours) and experiment-external (that mismatch and the three pours), steady error per plateau.
3. STSMC's dither on the holds: the period-2 step |u_k − u_k−1| (median) and u's peak-to-peak over
   the last 100 s of each plateau, paper-nominal and experiment-external.
4. One level sensor: the observer's cost (steady error per plateau, h2 measured → from the
   observer) on experiment-external, and with the tank-2 outlet 20 % smaller as the only mismatch
   (``plant.s2_scale=0.8``, pump and tank-1 outlet as modelled); ĥ2 − h2 at the plateaus' ends and
   at worst after the first 60 s.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents.loop.scenario import load_scenario  # noqa: E402
from agents.loop.simulate import simulate  # noqa: E402

MISMATCH = ["plant.Kp_scale=0.9", "plant.s1_scale=1.1"]
ONLY_S2 = ["plant.s2_scale=0.8", "plant.Kp_scale=1.0", "plant.s1_scale=1.0"]


def run(scenario: str, law: str, sets=()):
    sc = load_scenario(scenario, list(sets))
    return simulate(sc, sc.gains(law))


def command(scenario: str, law: str, sets=()) -> str:
    return f"twotank simulate {scenario} -c {law}" + "".join(f" --set {s}" for s in sets)


def switches(u: np.ndarray) -> int:
    """Jumps between the pump limits (≤ 0.01 V ↔ ≥ 11.99 V) from one sample to the next."""
    lo, hi = u[:-1], u[1:]
    return int(np.sum(((lo <= 0.01) & (hi >= 11.99)) | ((lo >= 11.99) & (hi <= 0.01))))


def window(res, t0: float, t1: float) -> np.ndarray:
    t = res.t_s[:-1]
    return (t >= t0) & (t < t1)


def steady(res) -> str:
    return " / ".join(f"{p.steady_error_pct:.2f}" for p in res.metrics.plateaus)


def chattering() -> None:
    print("1. NTSMC on paper-nominal's 10 cm hold, 150-300 s (exact model)")
    print(f"   {'unit':<5}{'phi':>7}{'switches':>10}{'TV(u) V':>10}{'h1 range cm':>16}")
    for unit, phi in (("m", 0.001), ("m", 0.003), ("m", 0.01), ("m", 0.1), ("m", 1.0), ("cm", 0.01), ("cm", 1.0)):
        sets = [f"controllers.ntsmc.phi_boundary={phi}", f'controllers.ntsmc.length_unit="{unit}"']
        r = run("paper-nominal", "ntsmc", sets)
        m = window(r, 150.0, 300.0)
        u, h = r.u_applied_v[m], r.h1_cm[:-1][m]
        print(f"   {unit:<5}{phi:>7g}{switches(u):>10}{np.sum(np.abs(np.diff(u))):>10,.0f}"
              f"{h.min():>9.2f}–{h.max():.2f}   ({command('paper-nominal', 'ntsmc', sets)})")
    for phi in (0.01, 0.003):
        sets = [f"controllers.ntsmc.phi_boundary={phi}"]
        r = run("paper-nominal", "ntsmc", sets)
        print(f"   whole profile, phi = {phi:g} m: TV(u) {r.metrics.tv_u_v:,.1f} V, {switches(r.u_applied_v)} switches"
              f"   ({command('paper-nominal', 'ntsmc', sets)})")


def mismatch() -> None:
    print("2. steady error per plateau 10 / 16 / 8 cm (%) with the experiments' mismatch")
    for law in ("bc", "ibc", "pid", "stsmc"):
        a, b = run("paper-nominal", law, MISMATCH), run("experiment-external", law)
        print(f"   {law:<6} paper-nominal + mismatch (no pours): {steady(a):<22} experiment-external (mismatch + "
              f"pours): {steady(b)}")
    print(f"   ({command('paper-nominal', 'ibc', MISMATCH)}; {command('experiment-external', 'ibc')})")


def dither() -> None:
    print("3. STSMC's dither, last 100 s of each plateau (|du| median, u peak-to-peak), V")
    for scen in ("paper-nominal", "experiment-external"):
        r = run(scen, "stsmc")
        cells = []
        for t0, t1, lab in ((200.0, 300.0, "10 cm"), (500.0, 600.0, "16 cm"), (900.0, 1000.0, "8 cm")):
            u = r.u_applied_v[window(r, t0, t1)]
            cells.append(f"{lab}: {np.median(np.abs(np.diff(u))):.3f} / {u.max() - u.min():.3f}")
        print(f"   {scen:<20} " + ";  ".join(cells) + f"   ({command(scen, 'stsmc')})")


def observer() -> None:
    print("4. h2 measured -> from the observer: steady error per plateau (%), h2_hat - h2 (cm)")
    for label, sets in (("experiment-external", []), ("experiment-external, tank-2 outlet -20 % only", ONLY_S2)):
        for law in ("bc", "ibc", "stsmc", "lqi"):
            a = run("experiment-external", law, sets)
            obs = [*sets, f'controllers.{law}.h2_from="observer"']
            b = run("experiment-external", law, obs)
            d = b.internals["h2_hat"] - b.h2_true_cm[:-1]
            t = b.t_s[:-1]
            ends = " / ".join(f"{d[(t >= e - 20) & (t < e)].mean():+.2f}" for e in (300.0, 600.0, 1000.0))
            worst = float(np.max(np.abs(d[t >= 60.0])))
            print(f"   {label:<48} {law:<6} {steady(a):<20} -> {steady(b):<20} h2_hat - h2 at the plateaus' ends "
                  f"{ends}, worst {worst:.2f}")
        print(f"   ({command('experiment-external', 'ibc', [*sets, 'controllers.ibc.h2_from=observer'])})")


def main() -> None:
    t0 = time.perf_counter()
    chattering()
    mismatch()
    dither()
    observer()
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
