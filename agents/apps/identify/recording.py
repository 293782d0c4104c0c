"""Recordings for identification: what a rig (or a simulation of one) measured and what it applied.

A RECORDING of ``twotank identify`` is one of

- a run directory: ``summary.json`` (:mod:`agents.core.summary`, for the rigs and ``ts_s``) and one
  trace per rig, ``<rig>.npz`` (:func:`agents.loop.simulate.save_trace`): t, h1, h2 (N+1 samples, the
  levels as published: the readings) and u (N samples, the pump command held over [t_k, t_k+1));
  ``twotank simulate`` and ``twotank run`` (sim plant, emulated or real rig) write it. A directory
  without ``summary.json`` but with an ``.mcap`` archive is read through the archive.
- an ``.mcap`` archive (:mod:`agents.shells.recorder.archive`, the recorder's lossless copy of the bus):
  ``twotank/<rig>/levels`` gives seq, h1, h2 and ``u_applied`` (the voltage the plant side applied
  over the interval that ended at that sample, after its safety); u_k is taken from levels k+1's
  ``u_applied``, or from ``pump`` k where that sample is missing. An archive cut short (a killed
  recorder) is read up to its cut.

Samples the recording lacks are NaN (levels: left out of the fit; u: the previous value held, as
the plant side holds its last command). I/O module (numpy, the archive reader); no Zenoh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.shells.recorder import archive
from agents.loop.simulate import load_trace
from agents.core.summary import read_summary
from twotank_msgs.codec import BadMessage, Decoder


class RecordingError(ValueError):
    """A recording that cannot be read or used, naming the file and what is wrong."""


@dataclass
class Recording:
    """One experiment: t (N+1,) s, h1, h2 (N+1,) cm (readings, NaN where missing), u (N,) V held over
    [t_k, t_k+1), ts_s the sample period (s); ``source`` names where it came from."""

    source: str
    rig: str
    ts_s: float
    t: np.ndarray
    h1: np.ndarray
    h2: np.ndarray
    u: np.ndarray

    @property
    def n(self) -> int:
        """Number of input samples N (the levels have N+1)."""
        return len(self.u)

    @property
    def duration_s(self) -> float:
        return self.n * self.ts_s

    def label(self) -> str:
        return f"{self.source} (rig {self.rig})"


def _hold(u: np.ndarray) -> np.ndarray:
    """u with every NaN replaced by the previous finite value (0 V before the first)."""
    u = np.array(u, dtype=np.float64)
    last = 0.0
    for k in range(len(u)):
        if math.isfinite(u[k]):
            last = u[k]
        else:
            u[k] = last
    return u


def _check(rec: Recording) -> Recording:
    if rec.n < 10:
        raise RecordingError(f"{rec.label()}: only {rec.n} samples: too short to identify anything")
    if not (math.isfinite(rec.ts_s) and rec.ts_s > 0):
        raise RecordingError(f"{rec.label()}: no usable sample period (got {rec.ts_s!r} s)")
    good = np.isfinite(rec.h1) & np.isfinite(rec.h2)
    if good.sum() < 10:
        raise RecordingError(f"{rec.label()}: fewer than 10 samples with both levels")
    if not np.isfinite(rec.h1[0]) or not np.isfinite(rec.h2[0]):
        first = int(np.argmax(good))
        raise RecordingError(f"{rec.label()}: the levels of sample 0 are missing (first complete sample: {first})")
    return rec


def read_run_dir(d: Path, rig: str | None = None) -> list[Recording]:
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
            tr = load_trace(p)
        except (OSError, ValueError) as e:
            raise RecordingError(f"{p}: not a readable trace ({e})") from None
        missing = [k for k in ("t", "h1", "h2", "u") if k not in tr]
        if missing:
            raise RecordingError(f"{p}: the trace lacks {', '.join(missing)}")
        t = np.asarray(tr["t"], dtype=np.float64)
        ts = summary.get("ts_s") or (float(t[1] - t[0]) if len(t) > 1 else float("nan"))
        out.append(_check(Recording(str(d), name, float(ts), t, np.asarray(tr["h1"], dtype=np.float64),
                                    np.asarray(tr["h2"], dtype=np.float64), _hold(tr["u"]))))
    return out


def read_mcap(path: Path, rig: str | None = None) -> list[Recording]:
    """The recordings of an MCAP archive (one per rig that has levels, or only ``rig``)."""
    dec_lv, dec_pu = Decoder("levels"), Decoder("pump")
    levels: dict[str, dict[int, object]] = {}
    pumps: dict[str, dict[int, float]] = {}
    try:
        for rec in archive.iter_records(path):
            if rec.is_liveliness:
                continue
            parts = rec.key.split("/")
            if len(parts) != 3:
                continue
            r, stream = parts[1], parts[2]
            try:
                if stream == "levels":
                    m = dec_lv.decode(rec.data)
                    levels.setdefault(r, {})[m.seq] = m
                elif stream == "pump":
                    m = dec_pu.decode(rec.data)
                    pumps.setdefault(r, {})[m.seq] = m.u
            except BadMessage:
                continue  # garbage on the bus: recorded, not measured
    except (OSError, ValueError) as e:
        raise RecordingError(f"{path}: {e}") from None
    rigs = sorted(levels)
    if rig is not None:
        if rig not in levels:
            raise RecordingError(f"{path}: no levels of rig {rig!r} (it has: {', '.join(rigs) or 'none'})")
        rigs = [rig]
    if not rigs:
        raise RecordingError(f"{path}: no levels in the archive")
    out = []
    for name in rigs:
        lv, pu = levels[name], pumps.get(name, {})
        n = max(lv)  # the last sample N (levels 0..N; u 0..N-1)
        nan = float("nan")
        k_last = max(k for k in lv if k > 0) if n > 0 else 0
        # the plant side stamps t = seq·Ts: Ts back from the latest sample, to 12 digits
        ts = float(f"{lv[k_last].t / k_last:.12g}") if k_last else nan
        t = np.arange(n + 1) * ts
        h1 = np.array([lv[k].h1 if k in lv else nan for k in range(n + 1)])
        h2 = np.array([lv[k].h2 if k in lv else nan for k in range(n + 1)])
        u = np.array([lv[k + 1].u_applied if (k + 1) in lv else pu.get(k, nan) for k in range(n)])
        out.append(_check(Recording(str(path), name, ts, t, h1, h2, _hold(u))))
    return out


def read(paths, rig: str | None = None) -> list[Recording]:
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


__all__ = ["Recording", "RecordingError", "read", "read_mcap", "read_run_dir"]
