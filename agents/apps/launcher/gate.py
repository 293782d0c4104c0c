"""The safety gate before the hardware: ``twotank run`` (and the lab service) runs it before a run
whose plant side is real hardware or the board simulator, and refuses to start the run if it fails.

:func:`gate` takes a loaded deploy file and returns a :class:`agents.loop.gate.Verdict`
(:func:`checked`, what ``twotank run`` calls, runs it in a limited child process when a gated
rig's law is a user's file: that code runs in its controller and in that child only). Each rig
with an agent of kind ``rig`` or ``boardsim`` (:data:`GATED_KINDS`) is gated: its controller's
law (a registered one or a user's file, with the rig's gains) runs on the batch engine over
``[gate] plants`` plants (:mod:`agents.loop.gate`) under the rig's scenario (profile,
disturbances, Ts, duration, with the run's ``--set`` overrides) and the deploy file's ``[safety]``:

- the plants: the rig's model — the model file the deploy names (``[[rigs]] model``, or the
  scenario's ``model.file``), else the scenario's plant. A model file with an ``[uncertainty]``
  (``twotank identify`` writes one) gives them as identified: its plant ± that uncertainty
  (:func:`agents.loop.plants.plants_from_model`: N(mean, covariance) of the fitted quantities,
  its sensor offsets included); otherwise the default spread ``[gate] spread`` on Kp, s1 and s2;
- the sensors: ``[gate] noise_std_cm`` / ``quantum_cm`` when given, else the model file's
  ``[sensors]`` (the noise and quantum the identification measured), else a 10-bit ADC on a 5 V
  reference over the rig file's tank-1 calibration (quantum = gain·5 V/1023, the Mega's; noise
  half a quantum), else the paper's calibration.

:func:`manifest_entry` is what the run's manifest (and so summary.json and ``twotank report``)
records: ``mode`` ("on" / "off": ``--gate off``, the instructor's), ``state`` ("passed",
"refused", "off", "not needed": no hardware plant side), and the verdict.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec

from agents.apps.launcher.limited import run_limited, said as child_said
from agents.bus.deploy import Loaded
from agents.hardware.calibration import ADC_MAX, VREF_V, Calibration

if TYPE_CHECKING:
    from agents.loop.gate import Plants, Verdict

#: The agent kinds whose presence on a rig means hardware (or the board simulator) behind the pump.
GATED_KINDS = ("rig", "boardsim")
#: The exit code of a run the gate refused (nothing was started).
REFUSED_RC = 3
#: CPU time and wall time of a gate in its limited child at most (1,000 plants of a 1000 s profile
#: take a few CPU seconds; a law that keeps the tanks near empty makes the plant model refine its steps)
CHILD_CPU_S, CHILD_TIMEOUT_S = 300, 600.0


def gated_rigs(loaded: Loaded) -> list[str]:
    """The rigs of ``loaded`` whose plant side is hardware or the board simulator."""
    return [r.name for r in loaded.deploy.rigs if any(a.kind in GATED_KINDS for a in loaded.rig_agents(r.name))]


def rig_sensors(loaded: Loaded, rig: str, identified=None) -> tuple[float, float]:
    """(noise std, quantum), cm, of ``rig``'s level sensors as the gate reads its plants (module
    docstring); ``identified``: the model file's ``[sensors]``, if it has one."""
    cfg = loaded.deploy.gate
    if identified is not None:
        noise, quantum = float(identified.noise_std_cm), float(identified.quantum_cm)
    else:
        cal = Calibration()
        for a in loaded.rig_agents(rig):
            ref = next((f for f in a.files if "calibration" in f.facts), None)
            if ref is not None:
                cal = msgspec.convert(ref.facts["calibration"], Calibration)
                break
        quantum = cal.h1.gain_cm_per_v * VREF_V / ADC_MAX
        noise = 0.5 * quantum
    return (noise if cfg.noise_std_cm is None else cfg.noise_std_cm,
            quantum if cfg.quantum_cm is None else cfg.quantum_cm)


def rig_plants(loaded: Loaded, rig: str) -> Plants:
    """The plants the gate runs ``rig``'s law on (module docstring): the model file's identified
    uncertainty, else the rig's model spread; read through the rig's sensors."""
    # lazy: the batch engine (agents.loop.batch, agents.loop.simulate: 60-80 ms of imports, python
    # -X importtime) is imported by a gated run only, not by every twotank run's start
    from agents.loop.gate import Plants, spread_plants, with_sensors
    from agents.loop.plants import ADC10_SENSORS, plants_from_model
    from agents.loop.scenario import read_model_file, resolve_plant

    cfg, scen = loaded.deploy.gate, loaded.scenarios[rig]
    model_file = scen.model.file if scen.model is not None and scen.model.file else scen.plant.file
    mf = read_model_file(model_file) if model_file else None
    if mf is not None and mf.uncertainty is not None:
        noise, quantum = rig_sensors(loaded, rig, mf.sensors)
        sens = msgspec.structs.replace(mf.sensors or ADC10_SENSORS, noise_std_cm=noise, quantum_cm=quantum)
        ps = plants_from_model(model_file, cfg.plants, cfg.seed, sensors=sens)
        return Plants(ps.n, ps.cols, f"model file {model_file} ± its identified uncertainty "
                                     f"({', '.join(mf.uncertainty.quantities)})")
    centre = resolve_plant(scen.model) if scen.model is not None and scen.model.file else scen.plant_params()
    name = f"model file {model_file}" if model_file else f"scenario {scen.name}'s plant"
    noise, quantum = rig_sensors(loaded, rig, mf.sensors if mf is not None else None)
    return with_sensors(spread_plants(centre, cfg.plants, cfg.spread, cfg.seed, name=name), noise, quantum)


def gate(loaded: Loaded) -> Verdict:
    """The safety gate of the run of ``loaded`` (every gated rig; a deploy without one passes,
    ``gate`` saying so). Reasons and figures are prefixed with the rig when there are several."""
    from agents.loop.gate import Verdict, run_gate  # lazy: as in rig_plants, for a gated run only

    rigs = gated_rigs(loaded)
    if not rigs:
        return Verdict(True, [], {}, "no rig or boardsim plant side: nothing to gate")
    reasons, figures, what = [], {}, []
    for rig in rigs:
        ctrl = loaded.find_kind(rig, "controller")
        if ctrl is None:
            what.append(f"rig {rig}: no controller (nothing commands the pump but the plant side)")
            continue
        spec, gains = ctrl.config.law_gains(loaded.scenarios[rig])
        v = run_gate(loaded.scenarios[rig], gains, rig_plants(loaded, rig), loaded.deploy.gate, loaded.deploy.safety,
                     label=f"rig {rig}, law {spec.name} ({ctrl.config.law_label})")
        pre = f"rig {rig}: " if len(rigs) > 1 else ""
        reasons += [pre + r for r in v.reasons]
        figures.update({(f"{rig}." if len(rigs) > 1 else "") + k: x for k, x in v.figures.items()})
        what.append(v.gate)
    return Verdict(not reasons, reasons, figures, "; ".join(what))


def checked(loaded: Loaded, overrides: list[str] | tuple[str, ...]) -> Verdict:
    """The safety gate of ``loaded`` as ``twotank run`` and the lab service run it: :func:`gate`
    in this process when every gated rig's law is a registered one; when one is a law file (a
    user's code, which only its controller agent and this gate run) in a limited child process
    (:mod:`.limited`: ``twotank law gate DEPLOY --set ... --json``), never in this one.
    ``overrides``: the ``--set`` items ``loaded`` was loaded with (files in them absolute)."""
    if not loaded.law_files(gated_rigs(loaded)):
        return gate(loaded)
    return gate_child(loaded.path, overrides)


def gate_child(deploy: str | Path, overrides: list[str] | tuple[str, ...]) -> Verdict:
    """``twotank law gate DEPLOY --set ... --json`` in a limited child process: its verdict (a
    refusal saying why when it gives none: a limit, a crash, the timeout)."""
    from agents.loop.gate import Verdict  # lazy: as in rig_plants, for a gated run only

    p = run_limited(["law", "gate", str(Path(deploy).resolve()), *(a for o in overrides for a in ("--set", o)),
                     "--json"], timeout_s=CHILD_TIMEOUT_S, cpu_s=CHILD_CPU_S, what="twotank-gate")
    if p is None:
        return Verdict(False, [f"the gate took more than {CHILD_TIMEOUT_S:g} s"], {}, "the safety gate")
    try:
        return msgspec.json.decode(p.stdout.strip().splitlines()[-1], type=Verdict)
    except (msgspec.DecodeError, msgspec.ValidationError, IndexError):
        return Verdict(False, [f"the gate did not give a verdict: {child_said(p)}"], {}, "the safety gate")


def manifest_entry(loaded: Loaded, mode: str, verdict: Verdict | None) -> dict[str, Any]:
    """The manifest's ``gate``: mode ("on" / "off"), state, the [gate] criteria, the verdict."""
    if mode == "off":
        state = "off" if gated_rigs(loaded) else "not needed"
    elif verdict is None or not gated_rigs(loaded):
        state = "not needed"
    else:
        state = "passed" if verdict.passed else "refused"
    return {"mode": mode, "state": state, "rigs": gated_rigs(loaded), "criteria": msgspec.to_builtins(loaded.deploy.gate),
            "verdict": msgspec.to_builtins(verdict) if verdict is not None else None}


def lines(verdict: Verdict) -> list[str]:
    """The verdict as text: what ran and how long it took, then one line per failed criterion."""
    took = sum(v for k, v in verdict.figures.items() if k.endswith("wall_s"))
    if verdict.passed:
        return [f"safety gate passed ({verdict.gate}; {took:.1f} s)"]
    return [f"the safety gate REFUSES this run ({verdict.gate}; {took:.1f} s):", *(f"  - {r}" for r in verdict.reasons)]


def say(verdict: Verdict | None, mode: str, loaded: Loaded) -> None:
    """The gate's lines on stderr (``twotank run``): what ran and its verdict, a line per failed criterion."""
    p = lambda m: print(m, file=sys.stderr)  # noqa: E731
    if mode == "off":
        if gated_rigs(loaded):
            p("twotank run: the safety gate is OFF (--gate off): the law goes to the hardware unchecked; "
              "the manifest says so")
        return
    if verdict is None or not gated_rigs(loaded):
        return
    head, *rest = lines(verdict)
    p(f"twotank run: {head}")
    for r in rest:
        p(r)
    if not verdict.passed:
        p("twotank run: nothing was started. Simulate the law (twotank simulate SCENARIO -c LAW), fix it, try again; "
          "[gate] in the deploy file sets the criteria")


__all__ = ["GATED_KINDS", "REFUSED_RC", "checked", "gate", "gate_child", "gated_rigs", "lines",
           "manifest_entry", "rig_plants", "rig_sensors", "say"]
