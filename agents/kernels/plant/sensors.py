"""Level sensors in simulation: seeded Gaussian noise and quantisation on what the plant side reports.

    m_k = q · round((h_k + σ·z_k) / q)      (q > 0; without quantisation m_k = h_k + σ·z_k)

h_k is the true level of a tank at sample k (cm), σ = ``noise_std_cm`` (cm), q = ``quantum_cm``
(cm, the resolution of the reading: a 10-bit ADC over ~47 cm of tank 1 is ≈ 0.046 cm) and z_k a
standard normal draw. The draws come from one seeded numpy ``Generator(PCG64(seed))`` as
``standard_normal((n, 2))``, row k = (z_k for tank 1, z_k for tank 2), in sample order from k = 0:
drawn all at once (:func:`noise_table`, the in-process simulation) or block after block
(:class:`NoiseStream`, the distributed sim plant) the rows are the same numbers, so a distributed
run matches the in-process one bit for bit. In a batch every variant sees the same noise (common
random numbers: variant i still equals the single run of variant i).

The true levels drive the plant; the measured ones are what ``levels`` carries, what the law sees
and what the trace records. Pure kernel: numpy only.
"""

from __future__ import annotations

import numpy as np

#: Rows drawn at a time by :class:`NoiseStream`.
BLOCK = 4096


def active(spec) -> bool:
    """True when a ``[sensors]`` table changes the readings (noise or quantisation)."""
    return spec is not None and (spec.noise_std_cm > 0.0 or spec.quantum_cm > 0.0)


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


def measure(h, e, q: float):
    """The reading of a level ``h`` (cm, float or array) with noise ``e`` (cm) and quantum ``q`` (cm, 0: none).

    Floats and arrays give the same bits (Python's round and numpy's round both round half to even,
    and an integer times q is the same product either way)."""
    m = h + e
    if q > 0.0:
        if isinstance(m, np.ndarray):
            return np.round(m / q) * q
        return round(m / q) * q
    return m


__all__ = ["BLOCK", "NoiseStream", "active", "measure", "noise_table"]
