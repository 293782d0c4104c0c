"""``twotank identify RECORDING... [--out FILE.toml] [--fit NAMES]``: a rig's model from its recordings.

Reads the recordings (:mod:`agents.apps.identify.recording`: run directories or .mcap archives, from
simulation, the emulated rig or the real rig; several are fitted together), fits the physical
parameters by nonlinear least squares on the simulation error (:mod:`agents.apps.identify.fit`), prints
the table (parameter, prior, identified, 95 % interval; residual RMS on the fitted part and on the
held-out part of each recording), writes the model file (a TOML usable wherever a preset is:
``[model] file = ...``, ``--set model.file=...``, ``[[rigs]] model = ...``) and the fit report
(:mod:`agents.apps.identify.report`: PNG + CSV) next to the first recording.

A parameter the recordings do not determine (interval wider than ``--max-interval`` of its value)
is named with the reason, and no model file is written (exit status 3) unless ``--force``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import sys
from pathlib import Path

import msgspec
import numpy as np

from agents.core.config import ConfigError
from agents.apps.identify import report
from agents.apps.identify.fit import Z95, FitError, fit
from agents.kernels.identify import DEFAULT_FIT, PARAMS, Physical, physical_of, plant_of
from agents.apps.identify.recording import RecordingError, read
from agents.kernels.plant.model import preset
from agents.loop.scenario import load_model_file, read_model_file

EXIT_NOT_IDENTIFIED = 3


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v), ensure_ascii=False)


def model_file_text(res, sources: list[str], prior_uncertainty=None) -> str:
    """The model file of a fit: the identified plant (every PlantParams field, written plainly: the
    effective outlet diameters, scale factors 1, the dead zone), its ``[uncertainty]`` (the
    identified quantities' mean and covariance), its ``[sensors]`` (the noise and quantum of the
    readings, the offsets) and an ``[identification]`` table with the figures (informational).
    ``prior_uncertainty``: the prior model file's ``[uncertainty]``: its quantities this fit did not
    fit are carried over (their block of its covariance; uncorrelated with this fit's)."""
    p = plant_of(res.identified, res.prior_params)
    ph = res.identified
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    lines = [
        f"# Model file written by `twotank identify` at {stamp} from:",
        *[f"#   {s}" for s in sources],
        "# Use it wherever a preset goes: [model] file = \"THIS.toml\" (scenario; relative to the scenario file),",
        "# `--set model.file=THIS.toml` (relative to the working directory), `model = \"THIS.toml\"` in a deploy",
        "# file's [[rigs]] entry (relative to the deploy file), or [plant] file = ... for a simulated twin.",
        "# Its [uncertainty] and [sensors] are the plants `twotank tune --uncertainty`, `twotank sweep`",
        "# (uncertainty = \"THIS.toml\"), `twotank predict` and the safety gate sample.",
        f"description = {_toml_value(f'identified from {len(res.fits)} recording(s): ' + ', '.join(sources))}",
    ]
    fitted = lambda n: "yes" if n in res.names else "no, the prior"  # noqa: E731
    notes = {"Kp_cm3_s_V": f"pump constant, cm³/(s·V) (fitted: {fitted('Kp')})",
             "d1_cm": f"effective tank-1 outlet diameter: area s1 = {ph.s1:.6g} cm² (fitted: {fitted('s1')})",
             "d2_cm": f"effective tank-2 outlet diameter: area s2 = {ph.s2:.6g} cm² (fitted: {fitted('s2')})",
             "pump_dead_zone_v": f"below it the pump moves no water, V (fitted: {fitted('dead_zone')})"}
    for f, v in msgspec.structs.asdict(p).items():
        lines.append(f"{f} = {_toml_value(float(v))}" + (f"    # {notes[f]}" if f in notes else ""))
    lines += _uncertainty_lines(res, prior_uncertainty) + _sensors_lines(res) + _identification_lines(res, sources)
    return "\n".join(lines) + "\n"


def _uncertainty_lines(res, prior=None) -> list[str]:
    """``[uncertainty]``: the identified quantities (not those named not identified), mean and
    covariance, and those of ``prior`` (an Uncertainty) that this fit did not fit."""
    keep = [n for n in res.names if n not in res.not_identified]
    idx = [res.names.index(n) for n in keep]
    keys = [PARAMS[n].key for n in keep]
    mean = [float(res.value(n)) for n in keep]
    fitted = {PARAMS[n].key for n in res.names}
    old = [j for j, q in enumerate(prior.quantities) if q not in fitted] if prior is not None else []
    cov = np.zeros((len(keep) + len(old),) * 2)
    cov[:len(keep), :len(keep)] = res.covariance[np.ix_(idx, idx)]
    if old:
        cov[len(keep):, len(keep):] = np.array(prior.covariance)[np.ix_(old, old)]
        keys += [prior.quantities[j] for j in old]
        mean += [float(prior.mean[j]) for j in old]
    if not keys:
        return []
    ci = [float(Z95 * math.sqrt(cov[j, j])) for j in range(len(keys))]
    rows = ",\n              ".join(_toml_value([float(x) for x in row]) for row in cov)
    return ["", "[uncertainty]         # the identified quantities: mean and covariance (95 % = 1.96·σ)"
            + (f"; {', '.join(keys[len(keep):])} from the prior" if old else ""),
            f"quantities = {_toml_value(keys)}",
            f"mean = {_toml_value(mean)}",
            f"covariance = [{rows}]",
            f"ci95 = {_toml_value(ci)}"]


def _sensors_lines(res) -> list[str]:
    """``[sensors]``: the readings' noise and quantum (from the residuals and the readings), the offsets."""
    (t1, g1, q1), (t2, g2, q2) = res.noise
    return ["", "[sensors]             # the sensors the fit saw: Gaussian noise from the residuals, quantum of the readings",
            f"noise_std_cm = {_toml_value(float(res.noise_std_cm))}    # h1 {g1:.4g}, h2 {g2:.4g} cm "
            f"(with the quantum: {t1:.4g}, {t2:.4g} cm)",
            f"quantum_cm = {_toml_value(float(q1))}    # h1's; h2's {q2:.4g} cm",
            f"offset1_cm = {_toml_value(float(res.identified.offset1))}    # fitted: "
            f"{'yes' if 'offset1' in res.names else 'no'}",
            f"offset2_cm = {_toml_value(float(res.identified.offset2))}    # fitted: "
            f"{'yes' if 'offset2' in res.names else 'no'}"]


def _identification_lines(res, sources: list[str]) -> list[str]:
    ph = res.identified
    lines = ["", "[identification]      # what the fit found (informational: the laws read the fields above)",
             f"method = {_toml_value(res.method)}",
             "input = \"u_applied_v: the voltage the plant side applied\"",
             f"recordings = {_toml_value(sources)}",
             f"fitted = {_toml_value(list(res.names))}",
             f"holdout_fraction = {_toml_value(float(res.holdout))}",
             f"covariance_inflation = {_toml_value(float(res.inflation))}"]
    for nm, info in PARAMS.items():
        lines.append(f"{info.key} = {_toml_value(float(getattr(ph, nm)))}")
        if nm in res.names:
            lines.append(f"{info.key}_ci95 = {_toml_value(float(res.ci95[nm]))}")
            lines.append(f"{info.key}_prior = {_toml_value(float(getattr(res.prior, nm)))}")
    if res.dead_zone_range_v:
        lines.append(f"pump_dead_zone_v_range = {_toml_value([float(x) for x in res.dead_zone_range_v])}")
    lines.append(f"rms_fit_cm = {_toml_value(float(res.rms_cm))}")
    for i, f in enumerate(res.fits):
        if f.rms_holdout_cm is not None:
            lines.append(f"rms_holdout_h1_cm_{i} = {_toml_value(float(f.rms_holdout_cm[0]))}")
            lines.append(f"rms_holdout_h2_cm_{i} = {_toml_value(float(f.rms_holdout_cm[1]))}")
        if f.cuts:
            ts = f.recording.ts_s
            lines.append(f"pump_cut_s_{i} = {_toml_value([[a * ts, b * ts] for a, b in f.cuts])}")
    lines.append(f"not_identified = {_toml_value(sorted(res.not_identified))}")
    return lines


def _fmt(v: float, unit_digits: int = 5) -> str:
    return "—" if v is None else (f"{v:.{unit_digits}g}" if math.isfinite(v) else "∞")


def table(res) -> list[str]:
    """The printed table: one line per fitted parameter, then the residuals per recording."""
    rows = [("parameter", "prior", "identified", "95 % interval")]
    dz = res.dead_zone_range_v
    for nm in res.names:
        info = PARAMS[nm]
        half = res.ci95[nm]
        v = res.value(nm)
        rel = f" (± {100 * half / abs(v):.2f} %)" if info.relative and math.isfinite(half) and v else ""
        flag = "   NOT IDENTIFIED" if nm in res.not_identified else ""
        rng = f" ({dz[0]:.3g} … {dz[1]:.3g} V)" if nm == "dead_zone" and dz and math.isfinite(half) else ""
        rows.append((f"{nm}: {info.what} ({info.unit})", _fmt(getattr(res.prior, nm)), _fmt(v),
                     f"± {_fmt(half, 3)}{rel}{rng}{flag}"))
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    out = ["  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) if i < 3 else c for i, c in enumerate(r)).rstrip()
           for r in rows]
    out.insert(1, "-" * len(out[0]))
    out.append("")
    out.append("input: the voltage the plant side applied (u_applied_v), not the command")
    out.append(f"residual RMS, fitted part (all recordings, both tanks): {res.rms_cm:.4f} cm")
    for f in res.fits:
        rec = f.recording
        t_h = f.k_holdout * rec.ts_s
        held = (f"held-out fit (t ≥ {t_h:g} s): h1 {f.rms_holdout_cm[0]:.4f} cm, h2 {f.rms_holdout_cm[1]:.4f} cm"
                if f.rms_holdout_cm else "no held-out part (--holdout 0)")
        out.append(f"  {rec.label()}: {rec.n_samples * rec.ts_s:g} s; fitted part h1 {f.rms_fit_cm[0]:.4f} cm, "
                   f"h2 {f.rms_fit_cm[1]:.4f} cm; {held}")
    for f in res.fits:
        if f.cuts:
            ts = f.recording.ts_s
            spans = ", ".join(f"{a * ts:g}–{b * ts:g} s" for a, b in f.cuts)
            out.append(f"  warning: {f.recording.label()}: the plant side cut the pump (its overflow interlock or "
                       f"watchdog: 0 V applied while the command asked for more) over t = {spans}: fitted on the "
                       f"stretches where it was not (those spans and a sample either side left out, each stretch "
                       f"from its own initial levels)")
    if res.noise:
        (t1, g1, q1), (t2, g2, q2) = res.noise
        out.append(f"sensor noise from the residuals: h1 σ {g1:.4f} cm, quantum {q1:.4g} cm; h2 σ {g2:.4f} cm, "
                   f"quantum {q2:.4g} cm")
    if res.inflation > 1.0:
        out.append(f"intervals widened ×{math.sqrt(res.inflation):.2f}: the held-out residuals are larger than the "
                   f"fitted ones (model error)")
    if res.correlations:
        out.append("correlations of the estimates: " + ", ".join(f"{k} {v:+.3f}" for k, v in res.correlations.items()))
    return out


def _parse_fixed(items: list[str]) -> dict[str, float]:
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or k.strip() not in PARAMS:
            raise ValueError(f"--start {it!r}: expected NAME=VALUE with NAME one of {', '.join(PARAMS)}")
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ValueError(f"--start {it!r}: {v!r} is not a number") from None
    return out


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="twotank identify", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Fit a rig's physical parameters (pump constant, outlet areas; optionally a pump dead "
                    "zone and sensor offsets) to its recordings; print them with their 95 % intervals and "
                    "the held-out fit; write a model file and a fit report.",
        epilog="parameters (--fit): " + "; ".join(f"{n}: {i.what} ({i.unit})" for n, i in PARAMS.items())
        + f"\ndefault --fit {','.join(DEFAULT_FIT)}. Method and choices: docs/identification.md.")
    ap.add_argument("recordings", nargs="+", metavar="RECORDING",
                    help="a run directory (summary.json + <rig>.npz, or an .mcap in it) or an .mcap archive")
    ap.add_argument("--out", metavar="FILE.toml", help="the model file to write (default: model.toml next to "
                    "the first recording)")
    ap.add_argument("--fit", default=",".join(DEFAULT_FIT), metavar="NAMES",
                    help=f"comma-separated parameters to fit (default {','.join(DEFAULT_FIT)})")
    ap.add_argument("--prior", default="paper-fit", metavar="PRESET|FILE.toml",
                    help="the starting point and the tanks' geometry: a preset or a model file (default paper-fit)")
    ap.add_argument("--start", action="append", default=[], metavar="NAME=VALUE",
                    help="start (or fix, if not fitted) a parameter at VALUE in its unit, e.g. dead_zone=0.5")
    ap.add_argument("--rig", default=None, help="only this rig of each recording")
    ap.add_argument("--holdout", type=float, default=0.25, metavar="FRACTION",
                    help="last fraction of each recording kept out of the fit, to check it (default 0.25)")
    ap.add_argument("--max-interval", type=float, default=5.0, metavar="PCT",
                    help="a Kp/s1/s2 whose 95 %% half-width exceeds PCT %% of its value is not identified (default 5)")
    ap.add_argument("--report", metavar="DIR", help="where the fit report goes (default: next to the model file)")
    ap.add_argument("--force", action="store_true", help="write the model file even if a parameter is not identified")
    return _run(ap.parse_args(argv))


def _prior(text: str):
    """(the prior PlantParams, its model file's whole document or None) of ``--prior``."""
    if text.endswith(".toml") or Path(text).exists():
        return load_model_file(text), read_model_file(text)
    return preset(text), None


def _run(args) -> int:
    """``twotank identify`` with parsed arguments: read, fit, print, write; the exit status."""
    try:
        if not 0.0 <= args.holdout < 0.9:
            raise FitError(f"--holdout must be in [0, 0.9), got {args.holdout!r}")
        prior, prior_doc = _prior(args.prior)
        fixed = _parse_fixed(args.start)
        recs = read(args.recordings, args.rig)
        names = tuple(n.strip() for n in args.fit.split(",") if n.strip())
        sens = prior_doc.sensors if prior_doc is not None and prior_doc.sensors is not None else None
        offsets = {"offset1": sens.offset1_cm, "offset2": sens.offset2_cm} if sens else {}
        start = Physical(**{**physical_of(prior)._asdict(), **offsets, **fixed})
        print(f"twotank identify: {len(recs)} recording(s), fitting {', '.join(names)} "
              f"(simulation error; last {100 * args.holdout:g} % of each held out)", file=sys.stderr, flush=True)
        res = fit(recs, prior, names, holdout=args.holdout, start=start, max_rel_ci=args.max_interval / 100.0)
    except ModuleNotFoundError as e:
        print(f"twotank identify: needs scipy ({e}): pip install -e \".[identify]\"", file=sys.stderr)
        return 2
    except (RecordingError, FitError, ConfigError, ValueError) as e:
        print(f"twotank identify: error: {e}", file=sys.stderr)
        return 2
    first = Path(args.recordings[0])
    home = first if first.is_dir() else first.parent
    out = Path(args.out) if args.out else home / "model.toml"
    report_dir = Path(args.report) if args.report else out.parent
    print("\n".join(table(res)))
    if not res.success:
        print(f"twotank identify: warning: the optimiser stopped without converging: {res.message}", file=sys.stderr)
    written = report.write(res, report_dir, stem=out.stem)
    print(f"fit report: {', '.join(str(p) for p in written)}")
    if res.not_identified:
        for why in res.not_identified.values():
            print(f"twotank identify: not identified: {why}", file=sys.stderr)
        if not args.force:
            print(f"twotank identify: no model file written (a parameter is not identified; fit fewer with "
                  f"--fit, record a longer or richer experiment, or --force)", file=sys.stderr)
            return EXIT_NOT_IDENTIFIED
    sources = [r.label() for r in recs]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(model_file_text(res, sources, prior_doc.uncertainty if prior_doc else None), encoding="utf-8")
    print(f"wrote {out}   (use: --set model.file={out}, or model = \"...\" in a deploy file's [[rigs]])")
    return EXIT_NOT_IDENTIFIED if res.not_identified else 0


__all__ = ["cli", "model_file_text", "table"]
