"""What a ``twotank run`` leaves in its directory, whatever its end: ``summary.json`` (the file
``twotank simulate`` writes, :mod:`agents.core.summary`, with the run's own sections), one trace per rig
``<rig>.npz`` (the result type of :mod:`agents.core.result`) and ``events.jsonl``; and the lines on
stderr that say so.

The trace's ``u_applied_v`` is what the plant applied (``u_applied`` of the levels), its
``u_cmd_v`` the rig's controller's commands; commands from any other source are counted in the
summary, never stored as the law's output. The true levels are not known over the bus
(``h1_true_cm`` None). Metrics: the final ones of the rig's metrics agent when the run completed, else
computed from the captured prefix of the trace (samples 0..m-1 with their levels and reference);
computed from the trace with the operator-marked disturbance times when any was marked (each
disturbance says which times it used: ``time_source``, :mod:`agents.kernels.marks`). The run's
manifest (:mod:`agents.bus.manifest`) goes into summary.json with the firmware the boards reported.

The trace holds samples 0..K, K the last one captured (N once the run reached its end): its memory
is that of what came, never that of the scenario's length. Its final h1, h2 are sample K's. A
levels message that cannot be a sample of the plant side (a t that is not seq·Ts, a voltage outside
the pump's range: :func:`agents.core.limits.not_a_plant_sample`) is left out and counted
(``not_the_plant``).
Whatever the trace holds, a summary with a status is written: a metrics computation that fails is
one line on stderr and ``metrics_error`` in the rig's ``captured`` section.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import msgspec
import numpy as np

from agents.apps.launcher.collector import FINAL_METRICS_WAIT_S, Collector, decode_all
from agents.kernels import marks
from agents.shells.recorder.recover import mcap_complete, rrd_complete
from agents.bus.deploy import Loaded
from agents.core.limits import not_a_plant_sample
from agents.bus.manifest import firmware_of, with_firmware
from agents.loop.simulate import compute_metrics
from agents.core.summary import build_run_entry, write_summary
from agents.core.result import Result, from_bus, save_trace
from twotank_msgs.codec import BadMessage, Decoder
from twotank_msgs.messages import Metrics


@dataclass
class Commands:
    """The pump commands of a rig: by_source counts every source's; unexpected those not from
    ``source`` (the rig's controller agent), counted, never taken as the law's output."""

    source: str
    by_source: dict[str, int] = field(default_factory=dict)
    unexpected: int = 0


def _by_seq(col: Collector, rig: str, stream: str, n: int) -> dict[int, Any]:
    """The decoded messages of ``rig``'s ``stream`` by seq, seqs 0..n only (the last copy of a seq
    wins: a scheduler republishes its window to an agent that comes back)."""
    return {m.seq: m for m in decode_all(col.raw_of(rig, stream), stream) if m.seq <= n}


def plant_samples(col: Collector, rig: str, n: int, ts: float) -> tuple[dict[int, Any], int]:
    """(levels by seq, how many were not the plant's): a levels message that cannot be a sample of
    the rig's plant side (:func:`agents.core.limits.not_a_plant_sample`) is left out."""
    lv, bad = {}, 0
    for m in decode_all(col.raw_of(rig, "levels"), "levels"):
        if not_a_plant_sample(m.seq, m.t, m.u_applied, n, ts) is None:
            lv[m.seq] = m
        else:
            bad += 1
    return lv, bad


def build_trace(col: Collector, rig: str, n: int, controller: str | None = None,
                ts: float | None = None) -> tuple[Result, dict, Commands]:
    """(trace, missing, commands) from the collected samples of ``rig`` (NaN where a sample did not
    come, :func:`agents.core.result.from_bus`): t_s, seq, h1_cm, h2_cm (the levels as published),
    r_cm, r_dot_cm_s, r_ddot_cm_s2 over k = 0..K; u_applied_v over k = 0..K-1, what the plant applied
    over [t_k, t_k+1) (``u_applied`` of levels k+1); u_cmd_v the commands of ``controller`` (a pump
    message's ``source``; None: any), by seq; the disturbance the scheduler gave sample k; the
    internals the controller reported. K is the last levels seq captured (N for a run that reached
    its end): the arrays are as long as what came, not as the scenario. ``ts`` (s): levels that
    cannot be the plant's are left out (:func:`plant_samples`, counted in
    ``missing["not_the_plant"]``). ``missing``: per stream, how many seqs up to K were not captured."""
    if ts is not None:
        lv, foreign = plant_samples(col, rig, n, ts)
    else:
        lv, foreign = _by_seq(col, rig, "levels", n), 0
    rf, ct, ds = (_by_seq(col, rig, s, n) for s in ("reference", "controller", "disturbance"))
    pumps = [m for m in decode_all(col.raw_of(rig, "pump"), "pump") if m.seq <= n]
    cmds = Commands(controller or "")
    for m in pumps:
        cmds.by_source[m.source] = cmds.by_source.get(m.source, 0) + 1
    cmds.unexpected = sum(c for s, c in cmds.by_source.items() if controller is not None and s != controller)
    pu = {m.seq: m for m in pumps if controller is None or m.source == controller}
    last = max(lv) if lv else 0
    missing = {"levels": last + 1 - len(lv), "reference": last + 1 - sum(k <= last for k in rf),
               "pump": last - sum(k < last for k in pu), "not_the_plant": foreign}
    res = from_bus(last, lv, rf, {k: m.u for k, m in pu.items() if k < last}, ds, ct)
    return res, missing, cmds


def captured_prefix(res: Result, n: int | None = None) -> int:
    """How many samples k = 0.. have their levels k and k+1 and reference k in the trace: the span
    metrics can be computed over (N for a complete run; ``n``: at most this many)."""
    kk = len(res.u_applied_v) if n is None else min(n, len(res.u_applied_v))
    ok = (np.isfinite(res.h1_cm[1:kk + 1]) & np.isfinite(res.h1_cm[:kk]) & np.isfinite(res.r_cm[:kk])
          & np.isfinite(res.u_applied_v[:kk]))
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if bad.size else kk


def last_sample(res: Result) -> int:
    """The index of the trace's last sample with its levels (the run's end, or its last before an
    interruption; 0 if none): where its final h1, h2 are read, whatever gaps came before."""
    got = np.flatnonzero(np.isfinite(res.h1_cm) & np.isfinite(res.h2_cm))
    return int(got[-1]) if got.size else 0


def event_counts(raw: list[bytes]) -> dict[str, dict[str, int]]:
    """Per event kind: how many were published, and how many their sources suppressed (the
    ``suppressed`` counts of the per-kind rate limit, agents.bus.events)."""
    out: dict[str, dict[str, int]] = {}
    for ev in decode_all(raw, "events"):
        c = out.setdefault(ev.kind, {"published": 0, "suppressed": 0})
        c["published"] += 1
        s = ev.data.get("suppressed", 0)
        c["suppressed"] += s if isinstance(s, int) and not isinstance(s, bool) else 0
    return dict(sorted(out.items()))


def recording_files(out: Path, since: float) -> dict[str, bool]:
    """The .rrd / .mcap files the run's recorders wrote under ``out`` (modified after ``since``,
    a time.time()), and whether each has its footer."""
    files = {}
    for f in sorted(out.glob("*.rrd")) + sorted(out.glob("*.mcap")):
        try:
            if f.stat().st_mtime < since:
                continue
        except OSError:
            continue
        files[f.name] = rrd_complete(f) if f.suffix == ".rrd" else mcap_complete(f)
    return files


def write_events(path: Path, raw: list[bytes]) -> None:
    """``events.jsonl``: one JSON object per event that decodes, in the order received."""
    with open(path, "wb") as f:
        for ev in decode_all(raw, "events"):
            f.write(msgspec.json.encode(ev) + b"\n")


def _rig_metrics(loaded: Loaded, col: Collector, rig: str, res: Result, m: int, status: str):
    """The rig's final Metrics: its metrics agent's on a completed run (unless that agent joined
    mid-run), else computed from the first ``m`` samples of the trace."""
    scen = loaded.scenarios[rig]
    metrics = None
    if rig in col.final_metrics and status == "completed":
        metrics = Decoder("metrics").decode(col.final_metrics[rig])
        if metrics.from_seq:  # a metrics agent that joined mid-run: the trace has it all
            print(f"twotank run: rig {rig}: the metrics agent's figures start at sample "
                  f"{metrics.from_seq} (partial); the summary's are computed from the trace", file=sys.stderr)
            metrics = None
    elif status == "completed" and loaded.find_kind(rig, "metrics") is not None:
        print(f"twotank run: rig {rig}: no final metrics from its metrics agent within "
              f"{FINAL_METRICS_WAIT_S:g} s of the last sample; the summary's are computed from the trace",
              file=sys.stderr)
    if metrics is None:
        metrics = Metrics(t=m * scen.ts_s, seq=m) if m < 2 else \
            compute_metrics(scen, res.t_s[:m], res.h1_cm[:m], res.h2_cm[:m], res.r_cm[:m], res.u_applied_v[:m])
    return metrics


def rig_events(col: Collector, kind: str) -> list[tuple[str, Any]]:
    """(rig, Event) of every collected event of ``kind``, in arrival order."""
    dec, out = Decoder("events"), []
    for rig, b in zip(col.event_rigs, col.events):
        try:
            ev = dec.decode(b)
        except BadMessage:
            continue
        if ev.kind == kind:
            out.append((rig, ev))
    return out


def marked_times(scen, col: Collector, rig: str, res: Result, m: int, metrics):
    """(metrics, windows): the disturbance windows of ``rig`` from its operator's marks and its
    bridge's output changes (:mod:`agents.kernels.marks`) and, when any disturbance was marked, the
    metrics computed again from the trace's samples 0..n-1 that came (m: its complete span, at
    least 2 for any figure) with them; else ``metrics`` as they were."""
    applied = [ev for kind in (marks.RIG_START, marks.RIG_END) for r, ev in rig_events(col, kind) if r == rig]
    wins = marks.windows(scen.disturbances, decode_all(col.raw_of(rig, "operator"), "operator") + applied)
    kk = len(res.u_applied_v)  # samples 0..kk-1 (the run's N, or fewer if it ended before)
    if marks.any_marked(wins) and m >= 2:  # every sample that came (a lost one is skipped, not the rest)
        metrics = marks.metrics_with_windows(scen, wins, res.t_s[:kk], res.h1_cm[:kk], res.h2_cm[:kk], res.r_cm[:kk],
                                              res.u_applied_v[:kk])
        used = ", ".join(f"#{w.index} {w.t_start_s:g}-{w.t_end_s:g} s (scheduled {w.scheduled_t_start_s:g})"
                         for w in wins if w.time_source == marks.MARKED)
        print(f"twotank run: rig {rig}: disturbance metrics from the operator's marks: {used}", file=sys.stderr)
    return metrics, wins


def _times_of(wins) -> str:
    marked = sum(w.time_source == marks.MARKED for w in wins)
    return "none" if not wins else "marked" if marked == len(wins) else "scheduled" if not marked else "partly marked"


def rig_metrics(loaded: Loaded, col: Collector, rig: str, res: Result, m: int, status: str):
    """(metrics, windows, error) of a rig (:func:`_rig_metrics`, then :func:`marked_times`); a
    failure is one line on stderr and an ``error`` string, never the end of the summary: the
    figures are then those of no sample."""
    scen = loaded.scenarios[rig]
    try:
        return (*marked_times(scen, col, rig, res, m, _rig_metrics(loaded, col, rig, res, m, status)), None)
    except (ValueError, ArithmeticError, BadMessage) as e:
        print(f"twotank run: rig {rig}: the metrics could not be computed from the trace: {e}", file=sys.stderr)
        return Metrics(t=0.0, seq=0), [], f"{type(e).__name__}: {e}"


def rig_outputs(loaded: Loaded, col: Collector, out: Path, rig: str, status: str, wall: float) -> tuple[dict, dict]:
    """Write ``out/<rig>.npz``; return (the rig's ``runs`` entry, its ``captured`` section). The
    final h1, h2 are those of the last sample captured, whatever gaps came before it."""
    scen = loaded.scenarios[rig]
    n = scen.n_samples
    ctrl = loaded.find_kind(rig, "controller")
    res, missing, cmds = build_trace(col, rig, n, ctrl.name if ctrl else None, ts=scen.ts_s)
    res.scenario, res.rig, res.ts_s = scen.name, rig, float(scen.ts_s)
    res.law = res.law or (getattr(ctrl.config, "law_label", "") if ctrl else "")
    m = captured_prefix(res, n)
    captured = {"samples": int(np.isfinite(res.h1_cm).sum()), "complete_span": m, "t_s": m * scen.ts_s,
                "commands_by_source": cmds.by_source, "unexpected_commands": cmds.unexpected,
                "not_the_plant": missing.pop("not_the_plant")}
    lost = {k: v for k, v in missing.items() if v}
    if lost and status == "completed":
        print(f"twotank run: rig {rig}: samples missing from the trace: {lost}", file=sys.stderr)
    if captured["not_the_plant"]:
        print(f"twotank run: rig {rig}: {captured['not_the_plant']} levels message(s) that cannot be the "
              f"plant's (t not seq x Ts, u outside the pump's range): counted, not in the trace", file=sys.stderr)
    if cmds.unexpected:
        print(f"twotank run: rig {rig}: {cmds.unexpected} pump command(s) from other sources than "
              f"{cmds.source!r} ({cmds.by_source}): counted, not in the trace", file=sys.stderr)
    res.status, res.complete_span = status, m
    save_trace(out / f"{rig}.npz", res)
    res.metrics, wins, error = rig_metrics(loaded, col, rig, res, m, status)
    if error:
        captured["metrics_error"] = error
    res.wall_s = wall
    last = last_sample(res)
    entry = build_run_entry(rig, res.law, res.h1_cm[last], res.h2_cm[last], res.metrics, wall_s=wall,
                            real_time_factor=m * scen.ts_s / wall if wall > 0 else None,
                            status=status, unexpected_commands=cmds.unexpected, disturbance_times=_times_of(wins))
    entry["metrics"]["disturbances"] = marks.annotate(entry["metrics"].get("disturbances") or [], wins)
    return entry, captured


def write_run_summary(loaded: Loaded, out: Path, entries: list[dict], status: str,
                      sections: Mapping[str, Any]) -> Path:
    """``out/summary.json`` of a ``twotank run``: the scenario of the first rig, its ``runs``
    (one entry per rig), the run's ``status``, ``source``, ``deploy``, ``mode``, and every key of
    ``sections`` as a top-level section (``captured``, ``recording``, ``events``, ``trace_dropped``,
    and whatever else a caller records about the run)."""
    first = loaded.scenarios[loaded.deploy.rigs[0].name]
    return write_summary(out, first.name, entries, status=status, duration_s=first.duration_s, ts_s=first.ts_s,
                         substeps=first.substeps, source="twotank run", deploy=str(loaded.path),
                         mode=loaded.deploy.mode, **sections)


def warn_if_incomplete(out: Path, files: dict[str, bool]) -> None:
    """Say loudly which recording files have no footer, and the line that rebuilds them."""
    if all(files.values()):
        return
    bad = ", ".join(f for f, ok in files.items() if not ok)
    stem = next(iter(files)).rsplit(".", 1)[0]
    print(f"\ntwotank run: *** THE RECORDING IS INCOMPLETE: {bad} has no footer (its recorder was "
          f"killed or failed). Rebuild it up to its last flush with:\n    twotank export {out} "
          f"--rrd {out / (stem + '.recovered.rrd')} --mcap {out / (stem + '.recovered.mcap')}\n",
          file=sys.stderr)


def say_end(loaded: Loaded, out: Path, status: str, wall: float) -> None:
    """The closing line on stderr: what was run, how fast, and what was written."""
    rigs = [r.name for r in loaded.deploy.rigs]
    wrote = f"{out / 'summary.json'}, {', '.join(f'{r}.npz' for r in rigs)}, events.jsonl"
    if status != "completed":
        print(f"twotank run: {status}; wrote what was captured: {wrote}", file=sys.stderr)
        return
    total = max(loaded.scenarios[r].n_samples * loaded.scenarios[r].ts_s for r in rigs)
    on_rig = [r for r in rigs if loaded.find_kind(r, "rig") is not None]
    what = ("simulated" if not on_rig else
            f"run on the rig{'s' if len(on_rig) > 1 else ''} ({', '.join(on_rig)})" if len(on_rig) == len(rigs)
            else f"run (on the rig: {', '.join(on_rig)}; simulated: {', '.join(r for r in rigs if r not in on_rig)})")
    print(f"twotank run: {total:g} s {what} in {wall:.2f} s ({total / wall if wall > 0 else 0:.1f}x real "
          f"time); wrote {wrote}", file=sys.stderr)


def write_outputs(loaded: Loaded, col: Collector, out: Path, status: str, wall: float, since: float,
                  manifest: dict | None = None, sections: Mapping[str, Any] | None = None) -> None:
    """Every ``<rig>.npz`` and ``summary.json`` from what was collected, whatever the end
    (``status``); ``since``: the run's start (time.time()), to find its recording files;
    ``manifest``: the run's, with the firmware the boards reported (``serial.connected`` events);
    ``sections``: more top-level sections of summary.json."""
    entries, captured = [], {}
    for rig in (r.name for r in loaded.deploy.rigs):
        entry, captured[rig] = rig_outputs(loaded, col, out, rig, status, wall)
        entries.append(entry)
    files = recording_files(out, since)
    warn_if_incomplete(out, files)
    law_errors = [{"rig": rig, "agent": ev.source, "seq": ev.seq, "t_s": ev.t, "message": ev.message, **ev.data}
                  for rig, ev in rig_events(col, "controller.law_error")]
    write_run_summary(loaded, out, entries, status, {
        **({"law_errors": law_errors} if law_errors else {}),
        "captured": captured, "recording": {"files": files, "complete": all(files.values())},
        "events": event_counts(col.events), "trace_dropped": col.dropped,
        **({"manifest": with_firmware(manifest, firmware_of(rig_events(col, "serial.connected")))}
           if manifest is not None else {}),
        **(sections or {})})
    say_end(loaded, out, status, wall)
