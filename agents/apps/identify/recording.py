"""Recordings for identification: what a rig (or a simulation of one) measured and what it applied,
as the one result type (:class:`agents.core.result.Result`).

A RECORDING of ``twotank identify`` is one of

- a run directory: ``summary.json`` (:mod:`agents.core.summary`, for the rigs) and one trace per
  rig, ``<rig>.npz`` (:func:`agents.core.result.load_trace`); ``twotank simulate`` and ``twotank
  run`` (sim plant, emulated or real rig) write it. A directory without ``summary.json`` but with
  an ``.mcap`` archive is read through the archive.
- an ``.mcap`` archive (the recorder's lossless copy of the bus), read back as the same result
  (:func:`agents.apps.results.readback.read_results`). An archive cut short (a killed recorder) is
  read up to its cut.

What is fitted: the levels as read (``h1_cm``, ``h2_cm``: a missing sample is NaN and left out of
the fit) against the model driven by the voltage the plant side applied (``u_applied_v``: after its
clamp, watchdog and overflow interlock — what the pump really got, not what the law asked for).
:func:`fit_input` gives that input: where a sample's applied voltage is missing (its levels sample
did not come), the command of that sample, else the previous value held, as the plant side holds
its last command. I/O module (numpy, the archive reader); no Zenoh.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from agents.apps.results.readback import read_results
from agents.core.result import Result, load_trace
from agents.core.summary import read_summary


class RecordingError(ValueError):
    """A recording that cannot be read or used, naming the file and what is wrong."""


def fit_input(rec: Result) -> np.ndarray:
    """The pump input of ``rec`` the model is driven with (N,) V: ``u_applied_v``; where it is
    missing, ``u_cmd_v`` of that sample; where both are, the previous value held (0 V before the
    first)."""
    u = np.array(rec.u_applied_v, dtype=np.float64)
    if rec.u_cmd_v is not None:
        u = np.where(np.isfinite(u), u, rec.u_cmd_v)
    last = 0.0
    for k in range(len(u)):
        if math.isfinite(u[k]):
            last = u[k]
        else:
            u[k] = last
    return u


def cut_spans(rec: Result, u: np.ndarray | None = None) -> list[tuple[int, int]]:
    """The spans [k0, k1) of input samples in which the plant side cut the pump (its overflow
    interlock, its watchdog, a rejected command): 0 V applied while the command in force — the
    last one the controller sent, held — asked for more. ``u``: the applied voltage to use
    (default :func:`fit_input`). Empty when the recording has no commands (``u_cmd_v`` None)."""
    if rec.u_cmd_v is None:
        return []
    ua = fit_input(rec) if u is None else np.asarray(u, dtype=np.float64)
    cmd = np.array(rec.u_cmd_v, dtype=np.float64)
    last = 0.0
    for k in range(len(cmd)):  # a missing command: the one in force is the last one sent
        if math.isfinite(cmd[k]):
            last = cmd[k]
        else:
            cmd[k] = last
    cut = (ua <= 0.0) & (cmd > 0.0)
    edges = np.flatnonzero(np.diff(np.concatenate(([0], cut.astype(np.int8), [0]))))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def _check(rec: Result) -> Result:
    n = rec.n_samples
    if n < 10:
        raise RecordingError(f"{rec.label()}: only {n} samples: too short to identify anything")
    if not (math.isfinite(rec.ts_s) and rec.ts_s > 0):
        raise RecordingError(f"{rec.label()}: no usable sample period (got {rec.ts_s!r} s)")
    if rec.u_applied_v is None:
        raise RecordingError(f"{rec.label()}: the trace has no u_applied_v (the voltage applied)")
    good = np.isfinite(rec.h1_cm) & np.isfinite(rec.h2_cm)
    if good.sum() < 10:
        raise RecordingError(f"{rec.label()}: fewer than 10 samples with both levels")
    if not np.isfinite(rec.h1_cm[0]) or not np.isfinite(rec.h2_cm[0]):
        first = int(np.argmax(good))
        raise RecordingError(f"{rec.label()}: the levels of sample 0 are missing (first complete sample: {first})")
    return rec


def read_run_dir(d: Path, rig: str | None = None) -> list[Result]:
    """The recordings of a run directory (one per rig, or only ``rig``)."""
    if not (d / "summary.json").is_file():
        arch = sorted(d.glob("*.mcap"))
        if not arch:
            raise RecordingError(f"{d}: neither summary.json (+ <rig>.npz traces) nor an .mcap archive")
        return [r for a in arch for r in read_mcap(a, rig)]
    try:
        summary = read_summary(d)
    except ValueError as e:
        raise RecordingError(str(e)) from None
    rigs = [r["rig"] for r in summary["runs"]]
    if rig is not None:
        if rig not in rigs:
            raise RecordingError(f"{d}: no rig {rig!r} (it has: {', '.join(rigs)})")
        rigs = [rig]
    out = []
    for name in rigs:
        p = d / f"{name}.npz"
        if not p.is_file():
            raise RecordingError(f"{p}: the trace of rig {name!r} is missing")
        try:
            res = load_trace(p)
        except ValueError as e:
            raise RecordingError(str(e)) from None
        res.rig, res.source = name, str(d)
        res.ts_s = summary.get("ts_s") or res.ts_s
        out.append(_check(res))
    return out


def read_mcap(path: Path, rig: str | None = None) -> list[Result]:
    """The recordings of an MCAP archive (one per rig that has levels, or only ``rig``)."""
    try:
        return [_check(r) for r in read_results(path, rig)]
    except RecordingError:
        raise
    except ValueError as e:
        raise RecordingError(str(e)) from None


def read(paths, rig: str | None = None) -> list[Result]:
    """Every recording of ``paths`` (run directories or .mcap files), in order."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            out += read_run_dir(p, rig)
        elif p.is_file():
            out += read_mcap(p, rig)
        else:
            raise RecordingError(f"{p}: no such file or directory")
    return out


__all__ = ["cut_spans", "RecordingError", "fit_input", "read", "read_mcap", "read_run_dir"]
