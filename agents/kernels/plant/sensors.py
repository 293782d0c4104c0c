"""Level sensors in simulation: a calibration error, seeded Gaussian noise and quantisation on what
the plant side reports.

    m_k = q · round((g·h_k + o + σ·z_k) / q)      (q > 0; without quantisation m_k = g·h_k + o + σ·z_k)

h_k is the true level of a tank at sample k (cm), g its sensor's gain (``gain1`` / ``gain2``, 1:
calibrated), o its offset (``offset1_cm`` / ``offset2_cm``, cm; 0: calibrated), σ =
``noise_std_cm`` (cm), q = ``quantum_cm`` (cm, the resolution of the reading: a 10-bit ADC over
~47 cm of tank 1 is ≈ 0.046 cm, :data:`ADC10_QUANTUM_CM`) and z_k a standard normal draw. With
g = 1 and o = 0 the reading is h_k + σ·z_k, bit for bit (the gain and offset are not applied). The draws come from one seeded numpy ``Generator(PCG64(seed))`` as
``standard_normal((n, 2))``, row k = (z_k for tank 1, z_k for tank 2), in sample order from k = 0:
drawn all at once (:func:`noise_table`, the in-process simulation) or block after block
(:class:`NoiseStream`, the distributed sim plant) the rows are the same numbers, so a distributed
run matches the in-process one bit for bit. In a batch every variant sees the same noise (common
random numbers: variant i still equals the single run of variant i).

The true levels drive the plant; the measured ones are what ``levels`` carries, what the law sees
and what the trace records. Pure kernel: numpy only.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: Rows drawn at a time by :class:`NoiseStream`.
BLOCK = 4096

#: One step of a 10-bit ADC on a 5 V reference over tank 1's calibration (9.3458 cm/V, the
#: paper's sensor): 5 V / 1023 · 9.3458 cm/V ≈ 0.0457 cm; its quantisation noise is q/√12 ≈ 0.013 cm.
ADC10_QUANTUM_CM = 5.0 / 1023.0 * 9.3458


def calibrated(spec) -> bool:
    """True when the sensors of a ``[sensors]`` table read the level itself (gain 1, offset 0)."""
    return (getattr(spec, "gain1", 1.0) == 1.0 and getattr(spec, "gain2", 1.0) == 1.0
            and getattr(spec, "offset1_cm", 0.0) == 0.0 and getattr(spec, "offset2_cm", 0.0) == 0.0)


def active(spec) -> bool:
    """True when a ``[sensors]`` table changes the readings (noise, quantisation, a gain or an offset)."""
    return spec is not None and (spec.noise_std_cm > 0.0 or spec.quantum_cm > 0.0 or not calibrated(spec))


def calibration(spec) -> tuple[tuple[float, float], tuple[float, float]]:
    """((gain1, offset1_cm), (gain2, offset2_cm)) of a ``[sensors]`` table: what :func:`measure`
    takes per tank."""
    return ((float(getattr(spec, "gain1", 1.0)), float(getattr(spec, "offset1_cm", 0.0))),
            (float(getattr(spec, "gain2", 1.0)), float(getattr(spec, "offset2_cm", 0.0))))


def noise_table(spec, n: int) -> np.ndarray:
    """σ·z for samples k = 0..n-1 as an (n, 2) float64 array, cm (zeros when σ = 0)."""
    if spec.noise_std_cm <= 0.0:
        return np.zeros((n, 2))
    rng = np.random.Generator(np.random.PCG64(spec.seed))
    return spec.noise_std_cm * rng.standard_normal((n, 2))


class NoiseStream:
    """The rows of :func:`noise_table` one sample at a time, drawn in blocks (memory bounded for any
    run length). ``row(k)`` must be called with k = 0, 1, 2, ... (each k once, or repeated)."""

    def __init__(self, spec):
        self.sigma = float(spec.noise_std_cm)
        self.rng = np.random.Generator(np.random.PCG64(spec.seed))
        self.k0 = 0
        self.block: list[tuple[float, float]] = []

    def row(self, k: int) -> tuple[float, float]:
        if self.sigma <= 0.0:
            return 0.0, 0.0
        while k >= self.k0 + len(self.block):
            self.k0 += len(self.block)
            self.block = [tuple(r) for r in (self.sigma * self.rng.standard_normal((BLOCK, 2))).tolist()]
        return self.block[k - self.k0]


class Readout(NamedTuple):
    """What turns true levels into readings besides the noise (:func:`readout` of a ``[sensors]``
    table): quantum q (cm, 0: none), per tank gain g and offset o (cm)."""

    q: float = 0.0
    g1: float = 1.0
    o1: float = 0.0
    g2: float = 1.0
    o2: float = 0.0


def readout(spec) -> Readout:
    """The :class:`Readout` of a ``[sensors]`` table (ideal sensors for None)."""
    if spec is None:
        return Readout()
    (g1, o1), (g2, o2) = calibration(spec)
    return Readout(float(spec.quantum_cm), g1, o1, g2, o2)


def read(ro: Readout, h1, h2, e1, e2):
    """The readings (m1, m2) in cm of the true levels ``h1``, ``h2`` (cm) with noise ``e1``, ``e2``
    (cm): :func:`measure` of each tank with its gain and offset. Every producer of readings (the
    float run, the batch engine, the sim plant) calls this, so they agree bit for bit."""
    return measure(h1, e1, ro.q, ro.g1, ro.o1), measure(h2, e2, ro.q, ro.g2, ro.o2)


def measure(h, e, q: float, gain=1.0, offset=0.0):
    """The reading of a level ``h`` (cm, float or array) with noise ``e`` (cm), quantum ``q`` (cm,
    0: none), sensor ``gain`` (reading per cm of level) and ``offset`` (cm): q·round((gain·h +
    offset + e)/q); gain 1 and offset 0 are not applied (h + e, bit for bit).

    Floats and arrays give the same bits (Python's round and numpy's round both round half to even,
    and an integer times q is the same product either way)."""
    if gain != 1.0:
        h = gain * h
    if offset != 0.0:
        h = h + offset
    m = h + e
    if q > 0.0:
        if isinstance(m, np.ndarray):
            return np.round(m / q) * q
        return round(m / q) * q
    return m


__all__ = ["ADC10_QUANTUM_CM", "BLOCK", "NoiseStream", "Readout", "active", "calibrated", "calibration", "measure", "noise_table", "read", "readout"]
