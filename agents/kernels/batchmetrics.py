"""The metrics kernel vectorised across variants: :class:`agents.kernels.metrics.MetricsKernel`'s
figures for B runs of one scenario at once, fed in time chunks of shape (chunk, B).

Pure kernel: numpy only, no I/O. Every definition is the one of :mod:`agents.kernels.metrics`
(read its docstring); this module computes the same figures with the same IEEE operations in the
same order, column by column, so variant i's figures are bit for bit those of a ``MetricsKernel``
fed variant i's samples (tests/test_sweep.py checks it):

- sums are accumulated strictly in sample order (a reduction along the time axis of a (chunk, B)
  array, which numpy does row after row — see ``_acc``), starting from the running total;
- extremes and counts are exact; "first sample at which" and "last sample outside" are
  ``argmax`` along the time axis, per column;
- window membership depends on the sample times only, which every variant shares, so each window
  is one slice of the chunk for the whole batch.

A figure the scalar kernel reports as None (not reached, no sample yet) is NaN here. The result
(:meth:`BatchMetrics.result`) is a dict of float64 arrays of shape (B,), keyed by the flat column
names of :func:`columns`: run figures (``iae_cm_s`` …), ``p<i>.<field>`` per plateau i and
``d<j>.<field>`` per disturbance j (``PlateauMetrics`` / ``DisturbanceMetrics`` field names);
:meth:`BatchMetrics.snapshot` gives the same figures as one ``twotank_msgs.Metrics`` per variant,
equal to a ``MetricsKernel``'s snapshot of that variant (NaN back to None).

Cost: about 40 array operations per chunk on (chunk, B) values, independent of B otherwise: a
few µs per variant for a 10,000-sample run (the per-variant scalar kernel costs ≈ 1 ms).
"""

from __future__ import annotations

import math

import numpy as np

from agents.kernels.metrics import DisturbanceWindows, PlateauWindows, event_kind, windows
from agents.kernels.reference import plateaus
from twotank_msgs.messages import DisturbanceMetrics, Metrics, PlateauMetrics

RUN_FIELDS = ("iae_cm_s", "ise_cm2_s", "energy_v2_s", "u_max_v", "u_min_v", "u_mean_v", "tv_u_v",
              "time_above_29_s", "error_pct")
PLATEAU_FIELDS = ("rise_time_s", "overshoot_pct", "steady_error_pct", "ramp_end_error_pct",
                  "u_steady_v", "settling_time_s", "y_final_cm")
DIST_FIELDS = ("peak_dev_cm", "rejection_time_s", "t_peak_s", "peak_error_cm", "pre_error_cm")


def _acc(acc: np.ndarray, x: np.ndarray) -> np.ndarray:
    """acc + x[0] + x[1] + ... along axis 0, strictly in order, per column (x: (c, B)).

    ``np.add.reduce`` along axis 0 of a C-ordered (c, B ≥ 2) array adds row after row (pairwise
    summation only applies along a contiguous reduction axis, which this is not), and is ~60x
    faster than ``np.add.accumulate`` along axis 0. One column would make the axis contiguous
    (pairwise), so B = 1 is padded to two columns.
    """
    c, b = x.shape
    if c == 0:
        return acc
    buf = np.zeros((c + 1, max(b, 2)))
    buf[0, :b] = acc
    buf[1:, :b] = x
    return np.add.reduce(buf, axis=0)[:b]


def _cross(t0, y0, t1, y1, level):
    """Time at which (t0, y0)–(t1, y1) reaches ``level`` (arrays): t1 where y1 == y0, as the
    scalar kernel's ``_cross``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = t0 + (level - y0) / (y1 - y0) * (t1 - t0)
    return np.where(y1 == y0, t1, tc)


def _last_true(mask: np.ndarray):
    """(any, index of the last True) along axis 0, per column."""
    anyv = mask.any(axis=0)
    return anyv, mask.shape[0] - 1 - mask[::-1].argmax(axis=0)


class _Plateau(PlateauWindows):
    def __init__(self, p, t_resp_end: float, half: float, window_s: float, band_pct: float, b: int):
        super().__init__(p, t_resp_end, half, window_s, band_pct)
        nan = np.full(b, np.nan)
        self.t10, self.t90 = nan.copy(), nan.copy()
        self.prev_t = None          # time of the latest response-window sample (shared)
        self.prev_y = nan.copy()    # its h1, per variant
        self.y_ext = nan.copy()
        self.settle_t = nan.copy()
        self.resp_seen = False
        self.n_tail = 0
        self.s_h1, self.s_err, self.s_u = np.zeros(b), np.zeros(b), np.zeros(b)
        self.hold_seen = False
        self.ramp_end_err = nan.copy()

    def chunk(self, t, h1, ae, r, u):
        cols = np.arange(h1.shape[1])
        i0, i1 = np.searchsorted(t, self.resp)
        if i1 > i0:
            ts, ys = t[i0:i1], h1[i0:i1]
            if self.sgn != 0.0:
                for name, level in (("t10", self.l10), ("t90", self.l90)):
                    cur = getattr(self, name)
                    todo = np.isnan(cur)
                    if not todo.any():
                        continue
                    hit = self.sgn * (ys - level) >= 0.0
                    anyh = hit.any(axis=0) & todo
                    if not anyh.any():
                        continue
                    i = hit.argmax(axis=0)
                    t1, y1 = ts[i], ys[i, cols]
                    if self.prev_t is None:  # no earlier window sample: the crossing is t1 where i = 0
                        t0 = ts[np.maximum(i - 1, 0)]
                        y0 = ys[np.maximum(i - 1, 0), cols]
                        tc = np.where(i > 0, _cross(t0, y0, t1, y1, level), t1)
                    else:
                        t0 = np.where(i > 0, ts[np.maximum(i - 1, 0)], self.prev_t)
                        y0 = np.where(i > 0, ys[np.maximum(i - 1, 0), cols], self.prev_y)
                        tc = _cross(t0, y0, t1, y1, level)
                    setattr(self, name, np.where(anyh, tc, cur))
            self.prev_t, self.prev_y = float(ts[-1]), ys[-1].copy()
            out = ae[i0:i1] > self.band
            anyo, k = _last_true(out)
            after = np.where(k + 1 < len(ts), ts[np.minimum(k + 1, len(ts) - 1)], np.nan)
            self.settle_t = np.where(anyo, after, np.where(np.isnan(self.settle_t), ts[0], self.settle_t))
            self.resp_seen = True
            self._extreme(ys)
        j0, j1 = np.searchsorted(t, self.tail)
        if j1 > j0:
            self.n_tail += int(j1 - j0)
            self.s_h1 = _acc(self.s_h1, h1[j0:j1])
            if self.r > 0.0:
                self.s_err = _acc(self.s_err, ae[j0:j1] / r[j0:j1, None] * 100.0)
            self.s_u = _acc(self.s_u, u[j0:j1])
            self._extreme(h1[j0:j1])
        if not self.hold_seen:
            k0, k1 = np.searchsorted(t, self.hold)
            if k1 > k0:
                self.hold_seen = True
                if r[k0] > 0.0:
                    self.ramp_end_err = ae[k0] / r[k0] * 100.0

    def _extreme(self, ys):
        if self.sgn == 0.0:
            return
        y = ys.max(axis=0) if self.sgn > 0 else ys.min(axis=0)
        better = np.isnan(self.y_ext) | (self.sgn * (y - self.y_ext) > 0.0)
        self.y_ext = np.where(better, y, self.y_ext)

    def result(self, prefix: str, out: dict) -> None:
        b = self.s_h1.shape[0]
        nan = np.full(b, np.nan)
        y_inf = self.s_h1 / self.n_tail if self.n_tail else nan
        over = nan
        if self.sgn != 0.0 and self.n_tail:
            with np.errstate(invalid="ignore", divide="ignore"):
                over = np.where(y_inf > 0.0, self.sgn * (self.y_ext - y_inf) / y_inf * 100.0, np.nan)
        out[f"{prefix}.rise_time_s"] = self.t90 - self.t10
        out[f"{prefix}.overshoot_pct"] = over
        out[f"{prefix}.steady_error_pct"] = self.s_err / self.n_tail if self.n_tail and self.r > 0.0 else nan
        out[f"{prefix}.ramp_end_error_pct"] = self.ramp_end_err
        out[f"{prefix}.u_steady_v"] = self.s_u / self.n_tail if self.n_tail else nan
        out[f"{prefix}.settling_time_s"] = self.settle_t - self.t_ramp if self.resp_seen else nan
        out[f"{prefix}.y_final_cm"] = y_inf


class _Disturbance(DisturbanceWindows):
    def __init__(self, kind: str, t_start: float, t_end: float, t_win_end: float, r_ref, half: float,
                 window_s: float, band_pct: float, floor_cm: float, b: int):
        super().__init__(t_start, t_win_end, r_ref, half, window_s, band_pct, floor_cm)
        self.kind, self.t_end = kind, t_end
        self.n_pre, self.s_pre = 0, np.zeros(b)
        self.e_pre = None
        self.band = None
        nan = np.full(b, np.nan)
        self.peak, self.t_peak, self.peak_err, self.settle_t = nan.copy(), nan.copy(), nan.copy(), nan.copy()
        self.seen = False

    def chunk(self, t, e, ae, r):
        i0, i1 = self._chunk_window(t, e, _acc)
        if i1 <= i0:
            return
        ts, aes = t[i0:i1], ae[i0:i1]
        if self.band is None:
            rr = self.r_ref if self.r_ref is not None else float(r[i0])
            self.e_pre = self.s_pre / self.n_pre if self.n_pre else np.zeros_like(self.s_pre)
            self.band = max(self.band_pct / 100.0 * rr, self.floor)
        cols = np.arange(e.shape[1])
        devs = np.abs(e[i0:i1] - self.e_pre)
        k = devs.argmax(axis=0)
        dk = devs[k, cols]
        better = np.isnan(self.peak) | (dk > self.peak)
        self.peak = np.where(better, dk, self.peak)
        self.t_peak = np.where(better, ts[k], self.t_peak)
        m = aes.max(axis=0)
        self.peak_err = np.where(np.isnan(self.peak_err) | (m > self.peak_err), m, self.peak_err)
        out = (devs > self.band) & (aes > self.band)
        anyo, k = _last_true(out)
        after = np.where(k + 1 < len(ts), ts[np.minimum(k + 1, len(ts) - 1)], np.nan)
        self.settle_t = np.where(anyo, after, np.where(np.isnan(self.settle_t), ts[0], self.settle_t))
        self.seen = True

    def result(self, prefix: str, out: dict) -> None:
        b = self.s_pre.shape[0]
        nan = np.full(b, np.nan)
        out[f"{prefix}.peak_dev_cm"] = self.peak
        out[f"{prefix}.rejection_time_s"] = self.settle_t - self.t_start if self.seen else nan
        out[f"{prefix}.t_peak_s"] = self.t_peak
        out[f"{prefix}.peak_error_cm"] = self.peak_err
        out[f"{prefix}.pre_error_cm"] = self.e_pre if self.e_pre is not None else nan


class BatchMetrics:
    """Streaming metrics of B variants of one scenario (same plateaus, disturbances, Ts).

    ``update(t, h1, h2, r, u)``: t and r 1-D (chunk,) shared by the variants, h1, h2, u of shape
    (chunk, B), samples k = 0..N-1 in increasing time across updates (t_k s, levels cm, u_k V
    held over [t_k, t_k + Ts)). ``result()``: dict column → (B,) float64 (NaN = None).
    Arguments as :class:`agents.kernels.metrics.MetricsKernel`'s.
    """

    def __init__(self, n_variants: int, plateaus, disturbances=(), ts_s: float = 0.1, *,
                 window_s: float = 20.0, band_pct: float = 2.0, band_floor_cm: float = 0.1,
                 h_high_cm: float = 29.0):
        b = int(n_variants)
        if b < 1:
            raise ValueError(f"BatchMetrics: n_variants must be >= 1, got {n_variants!r}")
        for name, v in (("ts_s", ts_s), ("window_s", window_s), ("band_pct", band_pct)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"BatchMetrics: {name} must be a finite number > 0, got {v!r}")
        self.b, self.ts_s, self.h_high_cm = b, float(ts_s), float(h_high_cm)
        half = 0.5 * self.ts_s
        plats, dists = windows(plateaus, disturbances)
        self._plateaus = [_Plateau(p, t_resp_end, half, window_s, band_pct, b) for p, t_resp_end in plats]
        self._dists = [_Disturbance(event_kind(e), float(e.t_start_s), float(e.t_end_s), t_win_end, r_ref, half,
                                    window_s, band_pct, band_floor_cm, b) for e, t_win_end, r_ref in dists]
        self.n = 0
        z = np.zeros(b)
        self._s_ae, self._s_e2, self._s_u, self._s_u2, self._s_tv = z.copy(), z.copy(), z.copy(), z.copy(), z.copy()
        self._n_high = np.zeros(b, dtype=np.int64)
        self._u_max = self._u_min = None
        self._last_t = None
        self._last_u = self._last_h1 = None
        self._last_r = None

    @classmethod
    def from_scenario(cls, n_variants: int, scenario, **kw) -> "BatchMetrics":
        """The batch metrics of an ``agents.loop.scenario.Scenario``: its plateaus, disturbances, Ts."""
        return cls(n_variants, plateaus(scenario.reference, scenario.duration_s), scenario.disturbances,
                   scenario.ts_s, **kw)

    def update(self, t, h1, h2, r, u) -> None:
        """Feed a chunk (see the class docstring). Raises ValueError on bad shapes or times."""
        t = np.asarray(t, dtype=np.float64)
        r = np.asarray(r, dtype=np.float64)
        n = t.shape[0]
        for name, a in (("h1", h1), ("h2", h2), ("u", u)):
            if np.shape(a) != (n, self.b):
                raise ValueError(f"BatchMetrics.update: {name} must have shape ({n}, {self.b}), got {np.shape(a)}")
        if r.shape != (n,):
            raise ValueError(f"BatchMetrics.update: r must have shape ({n},), got {r.shape}")
        if n == 0:
            return
        if self._last_t is not None and not t[0] > self._last_t:
            raise ValueError(f"BatchMetrics.update: t = {t[0]!r} s does not follow the last sample's t = {self._last_t!r} s")
        e = h1 - r[:, None]
        ae = np.abs(e)
        self._s_ae = _acc(self._s_ae, ae)
        self._s_e2 = _acc(self._s_e2, e * e)
        self._s_u = _acc(self._s_u, u)
        self._s_u2 = _acc(self._s_u2, u * u)
        if self._last_u is not None:
            du = np.abs(np.diff(u, axis=0, prepend=self._last_u[None, :]))
        else:
            du = np.abs(np.diff(u, axis=0))
        self._s_tv = _acc(self._s_tv, du)
        self._n_high += np.count_nonzero((h1 > self.h_high_cm) | (h2 > self.h_high_cm), axis=0)
        umax, umin = u.max(axis=0), u.min(axis=0)
        self._u_max = umax if self._u_max is None else np.maximum(self._u_max, umax)
        self._u_min = umin if self._u_min is None else np.minimum(self._u_min, umin)
        for p in self._plateaus:
            p.chunk(t, h1, ae, r, u)
        for d in self._dists:
            d.chunk(t, e, ae, r)
        self.n += n
        self._last_t, self._last_u, self._last_h1, self._last_r = float(t[-1]), u[-1].copy(), h1[-1].copy(), float(r[-1])

    def result(self) -> dict[str, np.ndarray]:
        """Every figure so far: column name → (B,) float64, NaN where the scalar kernel has None."""
        b, ts = self.b, self.ts_s
        nan = np.full(b, np.nan)
        out = {
            "iae_cm_s": self._s_ae * ts, "ise_cm2_s": self._s_e2 * ts, "energy_v2_s": self._s_u2 * ts,
            "u_max_v": self._u_max if self._u_max is not None else nan,
            "u_min_v": self._u_min if self._u_min is not None else nan,
            "u_mean_v": self._s_u / self.n if self.n else nan,
            "tv_u_v": self._s_tv, "time_above_29_s": self._n_high * ts,
            "error_pct": (np.abs(self._last_h1 - self._last_r) / self._last_r * 100.0
                          if self._last_r is not None and self._last_r > 0.0 else nan),
        }
        for i, p in enumerate(self._plateaus):
            p.result(f"p{i}", out)
        for j, d in enumerate(self._dists):
            d.result(f"d{j}", out)
        return {k: np.asarray(v, dtype=np.float64) for k, v in out.items()}


    def snapshot(self, t: float | None = None, seq: int | None = None, final: bool = False) -> list[Metrics]:
        """The figures so far as one :class:`twotank_msgs.Metrics` per variant, each what
        :meth:`agents.kernels.metrics.MetricsKernel.snapshot` gives for that variant's samples (NaN
        → None). t, seq: the stamp (default: the latest sample's t and index n − 1)."""
        cols = self.result()
        t = float(t if t is not None else (self._last_t if self._last_t is not None else 0.0))
        seq = int(seq if seq is not None else max(self.n - 1, 0))
        rows = {c: [_none(x) for x in v.tolist()] for c, v in cols.items()}
        out = []
        for i in range(self.b):
            plats = [PlateauMetrics(r_cm=p.r, t_start_s=p.t_start, t_end_s=p.t_end, t_ramp_s=p.t_ramp,
                                    **{f: rows[f"p{j}.{f}"][i] for f in PLATEAU_FIELDS})
                     for j, p in enumerate(self._plateaus)]
            dists = [DisturbanceMetrics(kind=d.kind, t_start_s=d.t_start, t_end_s=d.t_end, band_cm=d.band,
                                        **{f: rows[f"d{j}.{f}"][i] for f in DIST_FIELDS})
                     for j, d in enumerate(self._dists)]
            run = {f: rows[f][i] for f in RUN_FIELDS}
            for f in _ALWAYS:  # figures the scalar kernel always has (sums, counts: 0 before any sample)
                run[f] = float(cols[f][i])
            out.append(Metrics(t=t, seq=seq, final=bool(final), plateaus=plats, disturbances=dists, n_samples=self.n,
                               **run))
        return out


#: Run figures that are never None (a sum or a count).
_ALWAYS = ("iae_cm_s", "ise_cm2_s", "energy_v2_s", "tv_u_v", "time_above_29_s")


def _none(x: float):
    return None if math.isnan(x) else x


def columns(n_plateaus: int, n_disturbances: int) -> list[str]:
    """The metric column names of a scenario with that many plateaus and disturbances, in order."""
    return ([*RUN_FIELDS] + [f"p{i}.{f}" for i in range(n_plateaus) for f in PLATEAU_FIELDS]
            + [f"d{j}.{f}" for j in range(n_disturbances) for f in DIST_FIELDS])


def from_metrics(m) -> dict[str, float]:
    """A ``twotank_msgs.Metrics`` as the same flat columns (None → NaN): how tests compare the
    scalar kernel with this one."""
    nanf = lambda v: math.nan if v is None else float(v)  # noqa: E731
    out = {f: nanf(getattr(m, f)) for f in RUN_FIELDS}
    for i, p in enumerate(m.plateaus):
        for f in PLATEAU_FIELDS:
            out[f"p{i}.{f}"] = nanf(getattr(p, f))
    for j, d in enumerate(m.disturbances):
        for f in DIST_FIELDS:
            out[f"d{j}.{f}"] = nanf(getattr(d, f))
    return out


__all__ = ["BatchMetrics", "columns", "from_metrics"]
