"""Streaming metrics of a run (paper, eq. 47–48, Table 2): fed sample by sample or in chunks.

Pure kernel: numpy and ``twotank_msgs`` only, no I/O. A long run needs no full history: the kernel
keeps a fixed number of accumulators per plateau of the reference and per disturbance. B runs of one
scenario at once (the batch engine, sweeps, tuning): :class:`agents.kernels.batchmetrics.BatchMetrics`,
the same figures vectorised across the variants, bit for bit.

Every producer feeds it the levels as the sensors read them (the result fields ``h1_cm``, ``h2_cm``)
and the voltage the plant side applied (``u_applied_v``): what a rig's metrics agent can know.

Feed :meth:`MetricsKernel.update` with ``(t, h1, h2, r, u)``: Python floats (one sample, what the
metrics agent does per bus sample) or 1-D numpy arrays (a chunk, e.g. the whole run from the
in-process simulator). Sample k is (t_k s, h1_k cm, h2_k cm, r_k cm, u_k V) with u_k the pump
voltage held over [t_k, t_k + Ts). Times must increase strictly across all updates.

**Chunk invariance.** Every figure is bit-for-bit the same however the run is cut into chunks
(one chunk, sample by sample, or anything in between): sums are accumulated strictly in sample
order (Python ``+=`` one sample at a time, ``np.add.accumulate`` on a chunk — never the pairwise
``np.sum``), per-sample terms are the same IEEE operations on both paths, extremes and counts are
exact, and crossing times are interpolated with Python floats from the two samples around them.

Definitions (e = h1 − r in cm; "a sample is in [a, b)" means its interval's midpoint
t + Ts/2 is in [a, b), which makes window membership immune to t = k·Ts rounding):

Per run
  iae_cm_s        Σ|e|·Ts (rectangle rule: sample k covers [t_k, t_k + Ts))
  ise_cm2_s       Σe²·Ts
  energy_v2_s     Σu²·Ts
  u_max_v, u_min_v, u_mean_v   extremes and mean of u over the samples
  tv_u_v          total variation Σ|u_k − u_{k−1}| (V): the chattering figure
  time_above_29_s Ts × number of samples with h1 > 29 cm or h2 > 29 cm
  error_pct       eq. 47 at the latest sample: |h1 − r| / r · 100 (None if r = 0)

Per plateau (level r held over [t_start, t_end), reached by a ramp from r_prev that began at t_ramp;
step Δ = r − r_prev). The *response window* is [t_ramp, t_end), cut short at the start of the first
disturbance that begins inside it (a disturbance is not part of the step response). The *tail* is
the plateau's last ``window_s`` = 20 s, [max(t_start, t_end − 20), t_end).
  rise_time_s         t90 − t10: the first times (searched from the ramp start, in the response
                      window) at which h1 reaches r_prev + 10 % Δ and r_prev + 90 % Δ, linearly
                      interpolated between samples. None if Δ = 0 or not both reached.
  overshoot_pct       eq. 48, (y_max − y_∞)/y_∞ · 100 with y_∞ the mean h1 over the tail and y_max
                      the largest h1 over the response window and the tail. For a downward step
                      (Δ < 0) the undershoot below y_∞: (y_∞ − y_min)/y_∞ · 100. Never negative
                      (the tail is in the search). None if Δ = 0 or no tail sample yet.
  steady_error_pct    eq. 47 averaged over the tail samples (those with r > 0: eq. 47 is undefined at r = 0).
  ramp_end_error_pct  eq. 47 at the first sample of the hold (t ≥ t_start).
  u_steady_v          mean u over the tail.
  settling_time_s     (first sample time after the last sample with |e| > 2 % of r in the response
                      window) − t_ramp. The ±2 % band is around r, not y_∞ (y_∞ is known only at
                      the end, a band around r keeps it streaming): with a static error above 2 %
                      the response never settles and the figure is None. None while the latest
                      sample of the window is outside the band.
  y_final_cm          y_∞.

Per disturbance (starting at t_d; its window is [t_d, end of the plateau whose [t_ramp, t_end)
holds t_d), or to the end of the run if none does). ē_pre is the signed mean error over the 20 s
(``window_s``) before t_d (0 if no sample there): the tracking error the disturbance found, which
under model mismatch is a static error of several % that must not be mistaken for its effect.
  peak_dev_cm         max |e − ē_pre| over the window: the disturbance's own effect (= max |h1 − r|
                      when the loop was on the reference before it). t_peak_s: when (first
                      occurrence). peak_error_cm: the literal max |h1 − r| over the window.
  rejection_time_s    (first sample time after the last sample "outside" in the window) − t_d, a
                      sample being outside when both |e − ē_pre| > band_cm (not back to the error it
                      had) and |e| > band_cm (not on the reference either: an integrator may remove
                      the pre-disturbance error meanwhile); band_cm = max(2 % of r, 0.1 cm), r the
                      plateau's level (or the first window sample's r). 0 if no sample is outside;
                      None while the latest window sample is outside.
"""

from __future__ import annotations

import math

import numpy as np

from agents.kernels.reference import plateaus
from twotank_msgs.messages import DisturbanceMetrics, Metrics, PlateauMetrics

_SCALARS = (float, int)


def _acc(acc: float, x: np.ndarray) -> float:
    """acc + x[0] + x[1] + ... added strictly left to right (same rounding as a Python loop)."""
    if x.size == 0:
        return acc
    return float(np.add.accumulate(np.concatenate(((acc,), x)))[-1])


def _cross(t0: float, y0: float, t1: float, y1: float, level: float) -> float:
    """Time (s) at which the segment (t0, y0)–(t1, y1) reaches ``level`` (linear interpolation)."""
    if y1 == y0:
        return t1
    return t0 + (level - y0) / (y1 - y0) * (t1 - t0)


def windows(plateaus, disturbances):
    """The plateaus in time order, each with the end of its response window (s: its end, or the
    start of the first disturbance that begins inside [t_ramp, t_end)); and the disturbances in
    time order, each with the end of its window (s: that of the plateau whose [t_ramp, t_end) holds
    its start, else inf) and that plateau's level (cm, None if none). Shared with the batch
    metrics (:mod:`agents.kernels.batchmetrics`)."""
    plats = sorted(plateaus, key=lambda p: p.t_start_s)
    events = sorted(disturbances, key=lambda e: e.t_start_s)
    out_p = [(p, min([p.t_end_s, *[e.t_start_s for e in events if p.t_ramp_s <= e.t_start_s < p.t_end_s]]))
             for p in plats]
    out_d = []
    for e in events:
        home = [p for p in plats if p.t_ramp_s <= e.t_start_s < p.t_end_s]
        out_d.append((e, home[0].t_end_s if home else math.inf, float(home[0].r_cm) if home else None))
    return out_p, out_d


class PlateauWindows:
    """One plateau: its step's levels and its windows on the sample time t (a sample is in [a, b)
    when its midpoint t + Ts/2 is, i.e. t in [a - Ts/2, b - Ts/2)); ``half`` = Ts/2 (s). The base
    of the accumulators here and of the batch ones (:mod:`agents.kernels.batchmetrics`)."""

    def __init__(self, p, t_resp_end: float, half: float, window_s: float, band_pct: float):
        self.r, self.r_prev = float(p.r_cm), float(p.r_prev_cm)
        self.t_ramp, self.t_start, self.t_end = float(p.t_ramp_s), float(p.t_start_s), float(p.t_end_s)
        step = self.r - self.r_prev
        self.sgn = 1.0 if step > 0 else (-1.0 if step < 0 else 0.0)
        self.l10 = self.r_prev + 0.1 * step
        self.l90 = self.r_prev + 0.9 * step
        self.band = band_pct / 100.0 * self.r
        self.resp = (self.t_ramp - half, t_resp_end - half)
        self.tail = (max(self.t_start, self.t_end - window_s) - half, self.t_end - half)
        self.hold = (self.t_start - half, self.t_end - half)


class DisturbanceWindows:
    """One disturbance starting at ``t_start`` (s): its window up to ``t_win_end`` and the
    ``window_s`` before it (on the sample time, as :class:`PlateauWindows`), the reference level of
    its band (cm, None: the first window sample's r), the band's % and floor (cm)."""

    def __init__(self, t_start: float, t_win_end: float, r_ref, half: float, window_s: float,
                 band_pct: float, floor_cm: float):
        self.t_start = t_start
        self.win = (t_start - half, t_win_end - half)
        self.pre = (t_start - window_s - half, t_start - half)
        self.r_ref, self.band_pct, self.floor = r_ref, band_pct, floor_cm

    def _chunk_window(self, t, e, acc):
        """Add the chunk's samples before the start (``e``: signed error, cm) to the pre-disturbance
        sum with ``acc``; return the index range (i0, i1) of its samples in the window."""
        j0, j1 = np.searchsorted(t, self.pre)
        if j1 > j0:
            self.n_pre += int(j1 - j0)
            self.s_pre = acc(self.s_pre, e[j0:j1])
        return np.searchsorted(t, self.win)


class _Plateau(PlateauWindows):
    """Accumulators of one plateau."""

    def __init__(self, p, t_resp_end: float, half: float, window_s: float, band_pct: float):
        super().__init__(p, t_resp_end, half, window_s, band_pct)
        self.t10 = self.t90 = None
        self.prev = None  # (t, h1) of the latest response-window sample: crossing interpolation
        self.y_ext = None  # max h1 (upward step) / min h1 (downward) over response window and tail
        self.settle_t = None
        self.resp_seen = False
        self.n_tail = 0
        self.n_err = 0  # tail samples with r > 0 (eq. 47 is undefined at r = 0: such a sample is skipped)
        self.s_h1 = self.s_err = self.s_u = 0.0
        self.hold_seen = False
        self.ramp_end_err = None

    # -- one sample (Python floats) -------------------------------------------------------------
    def sample(self, t, h1, ae, r, u):
        lo, hi = self.resp
        in_resp = lo <= t < hi
        if in_resp:
            if self.sgn != 0.0:
                if self.t10 is None and self.sgn * (h1 - self.l10) >= 0.0:
                    self.t10 = t if self.prev is None else _cross(*self.prev, t, h1, self.l10)
                if self.t90 is None and self.sgn * (h1 - self.l90) >= 0.0:
                    self.t90 = t if self.prev is None else _cross(*self.prev, t, h1, self.l90)
            self.prev = (t, h1)
            if ae > self.band:
                self.settle_t = None
            elif self.settle_t is None:
                self.settle_t = t
            self.resp_seen = True
        lo, hi = self.tail
        in_tail = lo <= t < hi
        if in_tail:
            self.n_tail += 1
            self.s_h1 += h1
            if self.r > 0.0 and r > 0.0:
                self.s_err += ae / r * 100.0
                self.n_err += 1
            self.s_u += u
        if (in_resp or in_tail) and self.sgn != 0.0:
            if self.y_ext is None or self.sgn * (h1 - self.y_ext) > 0.0:
                self.y_ext = h1
        lo, hi = self.hold
        if not self.hold_seen and lo <= t < hi:
            self.hold_seen = True
            if r > 0.0:
                self.ramp_end_err = ae / r * 100.0

    # -- a chunk (1-D arrays, t sorted) ---------------------------------------------------------
    def chunk(self, t, h1, ae, r, u):
        i0, i1 = np.searchsorted(t, self.resp)
        if i1 > i0:
            ts, ys = t[i0:i1], h1[i0:i1]
            if self.sgn != 0.0:
                for name, level in (("t10", self.l10), ("t90", self.l90)):
                    if getattr(self, name) is None:
                        hit = self.sgn * (ys - level) >= 0.0
                        if hit.any():
                            i = int(hit.argmax())
                            prev = (float(ts[i - 1]), float(ys[i - 1])) if i > 0 else self.prev
                            tc = float(ts[i]) if prev is None else _cross(*prev, float(ts[i]), float(ys[i]), level)
                            setattr(self, name, tc)
            self.prev = (float(ts[-1]), float(ys[-1]))
            out = ae[i0:i1] > self.band
            if out.any():
                k = len(out) - 1 - int(out[::-1].argmax())  # last sample outside the band
                self.settle_t = float(ts[k + 1]) if k + 1 < len(ts) else None
            elif self.settle_t is None:
                self.settle_t = float(ts[0])
            self.resp_seen = True
            self._extreme(ys)
        j0, j1 = np.searchsorted(t, self.tail)
        if j1 > j0:
            self.n_tail += int(j1 - j0)
            self.s_h1 = _acc(self.s_h1, h1[j0:j1])
            if self.r > 0.0:
                rr = r[j0:j1]
                pos = rr > 0.0  # eq. 47 is undefined at r = 0: skipped, as sample() does
                self.s_err = _acc(self.s_err, ae[j0:j1][pos] / rr[pos] * 100.0)
                self.n_err += int(np.count_nonzero(pos))
            self.s_u = _acc(self.s_u, u[j0:j1])
            self._extreme(h1[j0:j1])
        if not self.hold_seen:
            k0, k1 = np.searchsorted(t, self.hold)
            if k1 > k0:
                self.hold_seen = True
                if r[k0] > 0.0:
                    self.ramp_end_err = float(ae[k0] / r[k0] * 100.0)

    def _extreme(self, ys):
        if self.sgn == 0.0:
            return
        y = float(ys.max() if self.sgn > 0 else ys.min())
        if self.y_ext is None or self.sgn * (y - self.y_ext) > 0.0:
            self.y_ext = y

    def result(self) -> PlateauMetrics:
        y_inf = self.s_h1 / self.n_tail if self.n_tail else None
        over = None
        if self.sgn != 0.0 and y_inf is not None and self.y_ext is not None and y_inf > 0.0:
            over = self.sgn * (self.y_ext - y_inf) / y_inf * 100.0
        rise = self.t90 - self.t10 if self.t10 is not None and self.t90 is not None else None
        settle = self.settle_t - self.t_ramp if self.resp_seen and self.settle_t is not None else None
        return PlateauMetrics(
            r_cm=self.r, t_start_s=self.t_start, t_end_s=self.t_end,
            rise_time_s=rise, overshoot_pct=over,
            steady_error_pct=self.s_err / self.n_err if self.n_err and self.r > 0.0 else None,
            ramp_end_error_pct=self.ramp_end_err,
            u_steady_v=self.s_u / self.n_tail if self.n_tail else None,
            settling_time_s=settle, t_ramp_s=self.t_ramp, y_final_cm=y_inf,
        )


class _Disturbance(DisturbanceWindows):
    """Accumulators of one disturbance event."""

    def __init__(self, kind: str, t_start: float, t_end: float, t_win_end: float, r_ref,
                 half: float, window_s: float, band_pct: float, floor_cm: float):
        super().__init__(t_start, t_win_end, r_ref, half, window_s, band_pct, floor_cm)
        self.kind, self.t_end = kind, t_end
        self.n_pre, self.s_pre = 0, 0.0  # signed e before the start: the pre-disturbance error
        self.e_pre = None  # its mean, fixed (with the band) at the first window sample
        self.band = None
        self.peak = self.t_peak = None  # max |e - e_pre|
        self.peak_err = None  # max |e|
        self.settle_t = None
        self.seen = False

    def _fix(self, r_first: float):
        r = self.r_ref if self.r_ref is not None else r_first
        self.e_pre = self.s_pre / self.n_pre if self.n_pre else 0.0
        self.band = max(self.band_pct / 100.0 * r, self.floor)

    def sample(self, t, e, ae, r):
        lo, hi = self.pre
        if lo <= t < hi:
            self.n_pre += 1
            self.s_pre += e
            return
        lo, hi = self.win
        if not lo <= t < hi:
            return
        if self.band is None:
            self._fix(r)
        dev = abs(e - self.e_pre)
        if self.peak is None or dev > self.peak:
            self.peak, self.t_peak = dev, t
        if self.peak_err is None or ae > self.peak_err:
            self.peak_err = ae
        if dev > self.band and ae > self.band:
            self.settle_t = None
        elif self.settle_t is None:
            self.settle_t = t
        self.seen = True

    def chunk(self, t, e, ae, r):
        i0, i1 = self._chunk_window(t, e, _acc)
        if i1 <= i0:
            return
        ts, aes = t[i0:i1], ae[i0:i1]
        if self.band is None:
            self._fix(float(r[i0]))
        devs = np.abs(e[i0:i1] - self.e_pre)
        k = int(devs.argmax())
        if self.peak is None or devs[k] > self.peak:
            self.peak, self.t_peak = float(devs[k]), float(ts[k])
        m = float(aes.max())
        if self.peak_err is None or m > self.peak_err:
            self.peak_err = m
        out = (devs > self.band) & (aes > self.band)
        if out.any():
            k = len(out) - 1 - int(out[::-1].argmax())
            self.settle_t = float(ts[k + 1]) if k + 1 < len(ts) else None
        elif self.settle_t is None:
            self.settle_t = float(ts[0])
        self.seen = True

    def result(self) -> DisturbanceMetrics:
        rej = self.settle_t - self.t_start if self.seen and self.settle_t is not None else None
        return DisturbanceMetrics(kind=self.kind, t_start_s=self.t_start, t_end_s=self.t_end,
                                  peak_dev_cm=self.peak, rejection_time_s=rej,
                                  t_peak_s=self.t_peak, band_cm=self.band,
                                  pre_error_cm=self.e_pre, peak_error_cm=self.peak_err)


def event_kind(ev) -> str:
    """"inflow" / "outlet" of a scenario disturbance event (its msgspec tag), else its class name."""
    kind = getattr(ev, "kind", None)
    if isinstance(kind, str):
        return kind
    tag = getattr(getattr(type(ev), "__struct_config__", None), "tag", None)
    return tag if isinstance(tag, str) else type(ev).__name__.lower()


class MetricsKernel:
    """Streaming metrics of one run (see the module docstring for every definition).

    plateaus: the reference's constant segments, objects with ``r_cm, r_prev_cm, t_ramp_s,
      t_start_s, t_end_s`` (``agents.kernels.reference.plateaus(profile, duration_s)``).
    disturbances: events with ``t_start_s, t_end_s`` (the scenario's Inflow / Outlet).
    ts_s: sample period, s (the rectangle width of every integral).
    window_s: length of the plateau tail for y_∞, steady error and steady voltage (paper: 20 s), and
      of the span before a disturbance its pre-disturbance error is averaged over, s.
    band_pct: settling band and base rejection band, % of r.
    band_floor_cm: smallest rejection band, cm (keeps sensor noise at low levels out of it).
    h_high_cm: level above which time is counted in ``time_above_29_s``, cm.
    """

    def __init__(self, plateaus, disturbances=(), ts_s: float = 0.1, *, window_s: float = 20.0,
                 band_pct: float = 2.0, band_floor_cm: float = 0.1, h_high_cm: float = 29.0):
        for name, v in (("ts_s", ts_s), ("window_s", window_s), ("band_pct", band_pct)):
            if not (isinstance(v, _SCALARS) and math.isfinite(v) and v > 0):
                raise ValueError(f"MetricsKernel: {name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(band_floor_cm) and band_floor_cm >= 0):
            raise ValueError(f"MetricsKernel: band_floor_cm must be >= 0, got {band_floor_cm!r}")
        self.ts_s = float(ts_s)
        self.h_high_cm = float(h_high_cm)
        half = 0.5 * self.ts_s
        plats, dists = windows(plateaus, disturbances)
        self._plateaus = [_Plateau(p, t_resp_end, half, window_s, band_pct) for p, t_resp_end in plats]
        self._dists = [_Disturbance(event_kind(e), float(e.t_start_s), float(e.t_end_s), t_win_end, r_ref, half,
                                    window_s, band_pct, band_floor_cm) for e, t_win_end, r_ref in dists]
        self.n = 0
        self._s_ae = self._s_e2 = self._s_u = self._s_u2 = self._s_tv = 0.0
        self._n_high = 0
        self._u_max = self._u_min = None
        self._last = None  # (t, h1, r, u) of the latest sample

    @classmethod
    def from_scenario(cls, scenario, disturbances=None, **kw) -> "MetricsKernel":
        """The kernel of an ``agents.loop.scenario.Scenario``: its plateaus, disturbances and Ts;
        ``disturbances`` (objects with ``t_start_s``, ``t_end_s``, ``kind``) replace the
        scenario's, e.g. the operator-marked windows of :mod:`agents.kernels.marks`."""
        return cls(plateaus(scenario.reference, scenario.duration_s),
                   scenario.disturbances if disturbances is None else disturbances, scenario.ts_s, **kw)

    @property
    def n_samples(self) -> int:
        """Samples fed so far."""
        return self.n

    def update(self, t, h1, h2, r, u) -> None:
        """Feed one sample (Python floats) or a chunk (1-D arrays of one length, t increasing).

        t s, h1 and h2 cm, r cm, u V (held over [t, t + Ts)). Raises ValueError on non-finite
        values, mismatched shapes or a time that does not increase.
        """
        if isinstance(t, _SCALARS) or isinstance(t, np.generic):
            self._sample(float(t), float(h1), float(h2), float(r), float(u))
        else:
            self._chunk(t, h1, h2, r, u)

    def _check_time(self, t0: float):
        if self._last is not None and not t0 > self._last[0]:
            raise ValueError(f"MetricsKernel.update: t = {t0!r} s does not follow the last sample's "
                             f"t = {self._last[0]!r} s")

    def _sample(self, t, h1, h2, r, u):
        for name, v in (("t", t), ("h1", h1), ("h2", h2), ("r", r), ("u", u)):
            if not math.isfinite(v):
                raise ValueError(f"MetricsKernel.update: {name} = {v!r} is not finite")
        self._check_time(t)
        e = h1 - r
        ae = abs(e)
        self._s_ae += ae
        self._s_e2 += e * e
        self._s_u += u
        self._s_u2 += u * u
        if self._last is not None:
            self._s_tv += abs(u - self._last[3])
        if h1 > self.h_high_cm or h2 > self.h_high_cm:
            self._n_high += 1
        if self._u_max is None or u > self._u_max:
            self._u_max = u
        if self._u_min is None or u < self._u_min:
            self._u_min = u
        for p in self._plateaus:
            p.sample(t, h1, ae, r, u)
        for d in self._dists:
            d.sample(t, e, ae, r)
        self.n += 1
        self._last = (t, h1, r, u)

    def _chunk(self, t, h1, h2, r, u):
        arrs = {}
        for name, v in (("t", t), ("h1", h1), ("h2", h2), ("r", r), ("u", u)):
            a = np.asarray(v, dtype=np.float64)
            if a.ndim != 1:
                raise ValueError(f"MetricsKernel.update: {name} must be a float or a 1-D array, got shape {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"MetricsKernel.update: {name} has non-finite values")
            arrs[name] = a
        t, h1, h2, r, u = arrs["t"], arrs["h1"], arrs["h2"], arrs["r"], arrs["u"]
        n = t.shape[0]
        if any(a.shape[0] != n for a in (h1, h2, r, u)):
            raise ValueError("MetricsKernel.update: t, h1, h2, r, u must have the same length, got "
                             f"{[a.shape[0] for a in (t, h1, h2, r, u)]}")
        if n == 0:
            return
        self._check_time(float(t[0]))
        if n > 1 and not (np.diff(t) > 0).all():
            raise ValueError("MetricsKernel.update: t must increase strictly within a chunk")
        e = h1 - r
        ae = np.abs(e)
        self._s_ae = _acc(self._s_ae, ae)
        self._s_e2 = _acc(self._s_e2, e * e)
        self._s_u = _acc(self._s_u, u)
        self._s_u2 = _acc(self._s_u2, u * u)
        du = np.abs(np.diff(u, prepend=self._last[3])) if self._last is not None else np.abs(np.diff(u))
        self._s_tv = _acc(self._s_tv, du)
        self._n_high += int(np.count_nonzero((h1 > self.h_high_cm) | (h2 > self.h_high_cm)))
        umax, umin = float(u.max()), float(u.min())
        if self._u_max is None or umax > self._u_max:
            self._u_max = umax
        if self._u_min is None or umin < self._u_min:
            self._u_min = umin
        for p in self._plateaus:
            p.chunk(t, h1, ae, r, u)
        for d in self._dists:
            d.chunk(t, e, ae, r)
        self.n += n
        self._last = (float(t[-1]), float(h1[-1]), float(r[-1]), float(u[-1]))

    def snapshot(self, t: float | None = None, seq: int | None = None, final: bool = False) -> Metrics:
        """The figures so far as a :class:`twotank_msgs.Metrics` (``final`` marks the run's last).

        t, seq: the stamp of the message (default: the latest sample's t and index n − 1).
        Figures that need samples not yet seen are None (or provisional, as documented).
        """
        last = self._last
        if t is None:
            t = last[0] if last is not None else 0.0
        if seq is None:
            seq = max(self.n - 1, 0)
        err = None
        if last is not None and last[2] > 0.0:
            err = abs(last[1] - last[2]) / last[2] * 100.0
        ts = self.ts_s
        return Metrics(
            t=float(t), seq=int(seq), final=bool(final),
            iae_cm_s=self._s_ae * ts, ise_cm2_s=self._s_e2 * ts,
            u_max_v=self._u_max, u_min_v=self._u_min,
            u_mean_v=self._s_u / self.n if self.n else None,
            energy_v2_s=self._s_u2 * ts, tv_u_v=self._s_tv,
            time_above_29_s=self._n_high * ts, error_pct=err,
            plateaus=[p.result() for p in self._plateaus],
            disturbances=[d.result() for d in self._dists],
            n_samples=self.n,
        )


__all__ = ["DisturbanceWindows", "MetricsKernel", "PlateauWindows", "event_kind", "windows"]
