"""Elementwise helpers that work on plain floats *and* numpy arrays.

Kernels (plant, laws, metrics) are written once with these, so the same function runs a single
experiment at plain-float speed (``math``, no numpy per-call overhead) and a batch of variants on
arrays. Each helper takes the fast path when its first argument is a Python float (or int).
"""

from __future__ import annotations

import math

import numpy as np

_SCALARS = (float, int)


def sqrt_floor(x, floor: float = 0.0):
    """√max(x, floor): a square root that never sees a negative level (floor in the unit of x)."""
    if type(x) in _SCALARS:
        return math.sqrt(x if x > floor else floor)
    return np.sqrt(np.maximum(x, floor))


def clip(x, lo: float, hi: float):
    """x clipped to [lo, hi] (lo, hi scalars)."""
    if type(x) in _SCALARS:
        return lo if x < lo else (hi if x > hi else x)
    return np.clip(x, lo, hi)


def maximum(x, lo: float):
    """max(x, lo), elementwise."""
    if type(x) in _SCALARS:
        return x if x > lo else lo
    return np.maximum(x, lo)


def minimum(x, hi: float):
    """min(x, hi), elementwise."""
    if type(x) in _SCALARS:
        return x if x < hi else hi
    return np.minimum(x, hi)


def sign(x):
    """sign(x) ∈ {-1, 0, 1}, elementwise."""
    if type(x) in _SCALARS:
        return (x > 0) - (x < 0) + 0.0
    return np.sign(x)


def spow(x, a: float):
    """Signed power sign(x)·|x|^a (real for negative x; the paper's odd-ratio powers p/q)."""
    if type(x) in _SCALARS:
        return math.copysign(abs(x) ** a, x) if x != 0.0 else 0.0
    return np.sign(x) * np.abs(x) ** a


def sat(x):
    """Saturation: x clipped to [-1, 1] (the boundary-layer replacement of sign)."""
    return clip(x, -1.0, 1.0)


def where(cond, a, b):
    """a where cond else b, elementwise (cond a bool for scalars)."""
    if type(cond) is bool:
        return a if cond else b
    return np.where(cond, a, b)


def isfinite(x):
    """True where x is finite (neither NaN nor ±inf)."""
    if type(x) in _SCALARS:
        return math.isfinite(x)
    return np.isfinite(x)


def fmt_figure(x, sig: int = 4, max_decimals: int = 6) -> str:
    """A figure for a table: fixed-point with ``sig`` significant digits (at most ``max_decimals``
    decimals), thousands grouped, never in exponent notation ("88,836", "7.963", "0.02934");
    "—" for None, NaN or ±inf (a figure that is not defined); ints as they are ("1,216")."""
    if x is None:
        return "—"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, (int, np.integer)):
        return f"{int(x):,}"
    if not isinstance(x, (float, np.floating)):
        return str(x)
    x = float(x)
    if not math.isfinite(x):
        return "—"
    if x == 0.0:
        return "0"
    d = min(max_decimals, max(0, sig - 1 - math.floor(math.log10(abs(x)))))
    s = f"{x:,.{d}f}"
    return "0" if s in ("-0", "-0." + "0" * d) else s


def percentiles(values: list[float], qs=(50, 99)) -> dict[str, float]:
    """Nearest-rank percentiles of ``values`` (empty: {}), keyed "p50", "p99", ... (the values' unit)."""
    if not values:
        return {}
    s = sorted(values)
    return {f"p{q}": s[min(len(s) - 1, max(0, math.ceil(q / 100 * len(s)) - 1))] for q in qs}
