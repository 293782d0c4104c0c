"""The coupled two-tank model (paper, section 2, eq. 6), integrated between samples.

    dh1/dt = -(s1/S1)·√(2g·h1) + (s2/S1)·√(2g·h2)
    dh2/dt = -(s2/S2)·√(2g·h2) + (Kp·u_p + q_d)/S2,   u_p = 0 if u < u_dz else u

Levels in cm, time in s, pump voltage u in V, inflow q_d in cm³/s. S_i = π·D_i²/4 are the tank
cross-sections, s_i = π·d_i²/4 the outlet orifices, u_dz = ``pump_dead_zone_v`` the pump's dead
zone (below it the pump moves no water; 0 by default: u_p = u, bit for bit). A level never goes below 0 (an empty tank
does not drain) and never above the brim ``h_max_cm`` (the tank spills; reported as overflow).

Pure kernel: numpy only, no I/O. Every function takes plain floats (fast single-run path) or numpy
arrays (a batch of variants, elementwise).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import msgspec
import numpy as np

from agents.core.numeric import _SCALARS, clip, maximum, sqrt_floor


class PlantParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Physical parameters of a two-tank rig (Table 1 of the paper, cm / s / V).

    ``orifice_area_scale`` multiplies both outlet areas (1 for Table 1, 3.443 for the
    ``paper-fit`` preset). ``s1_scale``, ``s2_scale`` and ``Kp_scale`` are further factors on the
    tank-1 outlet area, tank-2 outlet area and pump constant: how a scenario makes the real plant
    differ from the controller's model. ``pump_dead_zone_v``: below this voltage the pump moves no
    water (V; a real pump's motor does not turn below a threshold; 0: none).
    """

    D1_cm: float = 15.0 * math.sqrt(2.0)
    D2_cm: float = 15.0 * math.sqrt(2.0)
    d1_cm: float = 0.38
    d2_cm: float = 0.48
    Kp_cm3_s_V: float = 7.687
    g_cm_s2: float = 981.0
    orifice_area_scale: float = 1.0
    s1_scale: float = 1.0
    s2_scale: float = 1.0
    Kp_scale: float = 1.0
    h_max_cm: float = 30.0
    pump_dead_zone_v: float = 0.0

    def __post_init__(self):
        for name in ("D1_cm", "D2_cm", "d1_cm", "d2_cm", "Kp_cm3_s_V", "g_cm_s2",
                     "orifice_area_scale", "Kp_scale", "h_max_cm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"plant parameter {name} must be a finite number > 0, got {v!r}")
        for name in ("s1_scale", "s2_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"plant parameter {name} must be a finite number >= 0, got {v!r}")
        v = self.pump_dead_zone_v
        if not (math.isfinite(v) and 0.0 <= v <= 12.0):
            raise ValueError(f"plant parameter pump_dead_zone_v must be a finite voltage in 0..12 V, got {v!r}")


#: Named parameter sets. ``table1`` is Table 1 as printed. ``paper-fit`` scales both orifice areas
#: by 3.443: a fit (not a value of the paper) that reproduces the paper's simulated steady pump
#: voltages (7.1 / 9.0 / 6.4 V at 10 / 16 / 8 cm, u ≈ 2.25·√h1) and maps 12 V to ≈ 28 cm.
PRESETS: dict[str, PlantParams] = {
    "table1": PlantParams(),
    "paper-fit": PlantParams(orifice_area_scale=3.443),
}


def preset(name: str) -> PlantParams:
    """The named parameter set; raises ValueError naming the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown plant preset {name!r}; known: {', '.join(PRESETS)}") from None


class Coeffs(NamedTuple):
    """Model coefficients derived from :class:`PlantParams` (the paper's shorthands).

    c2 = (s1/S1)·√(2g)  [cm^½/s]   tank-1 outflow: dh1 ∋ -c2·√h1
    a  = (s2/S1)·√(2g)  [cm^½/s]   tank-2 → tank-1 inflow: dh1 ∋ +a·√h2
    c  = (s2/S2)·√(2g)  [cm^½/s]   tank-2 outflow: dh2 ∋ -c·√h2 (= a when S1 = S2; the paper's b, c)
    c1 = Kp/S2          [cm/(s·V)] pump gain: dh2 ∋ +c1·u
    inv_S2 = 1/S2       [1/cm²]    inflow q_d (cm³/s) → dh2 (cm/s)
    h_max               [cm]       brim of both tanks
    u_dz                [V]        pump dead zone: below it the pump moves no water (0: none)
    """

    c2: float
    a: float
    c: float
    c1: float
    inv_S2: float
    h_max: float
    u_dz: float = 0.0


def coefficients(p: PlantParams) -> Coeffs:
    """The model coefficients of a parameter set."""
    S1 = math.pi * p.D1_cm**2 / 4.0
    S2 = math.pi * p.D2_cm**2 / 4.0
    s1 = math.pi * p.d1_cm**2 / 4.0 * p.orifice_area_scale * p.s1_scale
    s2 = math.pi * p.d2_cm**2 / 4.0 * p.orifice_area_scale * p.s2_scale
    r2g = math.sqrt(2.0 * p.g_cm_s2)
    return Coeffs(
        c2=s1 / S1 * r2g,
        a=s2 / S1 * r2g,
        c=s2 / S2 * r2g,
        c1=p.Kp_cm3_s_V * p.Kp_scale / S2,
        inv_S2=1.0 / S2,
        h_max=p.h_max_cm,
        u_dz=p.pump_dead_zone_v,
    )


def derivatives(t, x, u, k: Coeffs):
    """(dh1/dt, dh2/dt) in cm/s at levels x = (h1, h2) cm under inputs u = (u_V, q_d cm³/s, outlet1_scale).

    The python-control ``updfcn(t, x, u, params)`` shape; t is unused (the model is time-invariant).
    """
    h1, h2 = x
    u_v, q_d, outlet1 = u
    u_v = pump_voltage(u_v, k.u_dz)
    r1 = sqrt_floor(h1)
    r2 = sqrt_floor(h2)
    return (-k.c2 * outlet1 * r1 + k.a * r2, -k.c * r2 + k.c1 * u_v + k.inv_S2 * q_d)


#: Below this level (cm) a step is refined ×REFINE_FACTOR: √h has no bounded slope at 0, so a
#: single RK4 step across a tank running dry loses accuracy (1.1e-6 cm measured at Ts = 0.1 s).
REFINE_BELOW_CM = 1.0
REFINE_FACTOR = 16


def pump_voltage(u_v, u_dz):
    """The voltage that moves water (V): 0 where ``u_v`` is below the dead zone ``u_dz`` (V), else
    ``u_v`` itself (floats or arrays; with no dead zone, ``u_v`` unchanged, the same object)."""
    if type(u_dz) not in _SCALARS:
        if np.ndim(u_dz) == 0:
            u_dz = float(u_dz)
        elif not np.any(u_dz > 0.0):
            return u_v
        else:
            return np.where(np.asarray(u_v) < u_dz, 0.0, u_v)
    if u_dz <= 0.0:
        return u_v
    if type(u_v) in _SCALARS:
        return 0.0 if u_v < u_dz else u_v
    return np.where(np.asarray(u_v) < u_dz, 0.0, u_v)


def _rk4(h1, h2, u_v, q_d, outlet1, k: Coeffs, dt: float, substeps: int):
    """Fixed-step RK4 of the model over dt with ``substeps`` steps, levels kept in [0, h_max]."""
    h = dt / substeps
    c2o = k.c2 * outlet1
    a, c = k.a, k.c
    f2 = k.c1 * u_v + k.inv_S2 * q_d  # the constant part of dh2/dt over the step
    hmax = k.h_max
    for _ in range(substeps):
        r1, r2 = sqrt_floor(h1), sqrt_floor(h2)
        k11, k12 = -c2o * r1 + a * r2, -c * r2 + f2
        r1, r2 = sqrt_floor(h1 + 0.5 * h * k11), sqrt_floor(h2 + 0.5 * h * k12)
        k21, k22 = -c2o * r1 + a * r2, -c * r2 + f2
        r1, r2 = sqrt_floor(h1 + 0.5 * h * k21), sqrt_floor(h2 + 0.5 * h * k22)
        k31, k32 = -c2o * r1 + a * r2, -c * r2 + f2
        r1, r2 = sqrt_floor(h1 + h * k31), sqrt_floor(h2 + h * k32)
        k41, k42 = -c2o * r1 + a * r2, -c * r2 + f2
        h1 = clip(h1 + h / 6.0 * (k11 + 2.0 * k21 + 2.0 * k31 + k41), 0.0, hmax)
        h2 = clip(h2 + h / 6.0 * (k12 + 2.0 * k22 + 2.0 * k32 + k42), 0.0, hmax)
    return h1, h2


def _take(x, idx):
    """x[idx] for a per-variant array, x itself for a value shared by every variant."""
    return x[idx] if isinstance(x, np.ndarray) and x.ndim else x


def step(h1, h2, u_v, q_d, outlet1, k: Coeffs, dt: float, substeps: int = 1):
    """Levels (h1, h2) in cm after ``dt`` s under inputs held constant (zero-order hold).

    Fixed-step RK4 with ``substeps`` steps (×REFINE_FACTOR where a tank is below
    REFINE_BELOW_CM, elementwise for arrays); after each, levels are kept within [0, h_max].
    u_v: pump voltage (V) as applied (the caller clamps it; below ``k.u_dz`` the pump moves no
    water, :func:`pump_voltage`); q_d: inflow into tank 2 (cm³/s);
    outlet1: factor on tank 1's outlet (1 nominal, 0 closed). Any argument may be a per-variant
    array (k's fields too); an element's result does not depend on the other elements.
    """
    u_v = pump_voltage(u_v, k.u_dz)
    if type(h1) in _SCALARS and type(h2) in _SCALARS:
        if h1 < REFINE_BELOW_CM or h2 < REFINE_BELOW_CM:
            substeps *= REFINE_FACTOR
        return _rk4(h1, h2, u_v, q_d, outlet1, k, dt, substeps)
    if all(np.ndim(x) == 0 for x in (h1, h2, u_v, q_d, outlet1, *k)):
        # numpy scalars / 0-d arrays: one experiment, so the plain-float path (np.nonzero below
        # cannot index 0-d arrays)
        return step(float(h1), float(h2), float(u_v), float(q_d), float(outlet1),
                    Coeffs(*(float(f) for f in k)), dt, substeps)
    h1, h2 = np.broadcast_arrays(np.asarray(h1, dtype=float), np.asarray(h2, dtype=float))
    n1, n2 = _rk4(h1, h2, u_v, q_d, outlet1, k, dt, substeps)
    low = np.nonzero((h1 < REFINE_BELOW_CM) | (h2 < REFINE_BELOW_CM))
    if low[0].size:
        kk = Coeffs(*(_take(f, low) for f in k))
        r1, r2 = _rk4(h1[low], h2[low], _take(u_v, low), _take(q_d, low), _take(outlet1, low),
                      kk, dt, substeps * REFINE_FACTOR)
        n1, n2 = np.array(n1, dtype=float), np.array(n2, dtype=float)
        n1[low], n2[low] = r1, r2
    return n1, n2


def overflowing(h1, h2, k: Coeffs):
    """True where a tank is at its brim (spilling)."""
    return maximum(h1, h2) >= k.h_max


def steady_state(h1, k: Coeffs, outlet1: float = 1.0):
    """(h2 cm, u V) that hold tank 1 at level h1 cm at rest: h2 = (c2/a)²·h1, u = c·√h2 / c1."""
    h2 = (k.c2 * outlet1 / k.a) ** 2 * h1
    return h2, k.c * sqrt_floor(h2) / k.c1


def time_constants(h1, k: Coeffs):
    """Linearised time constants (τ1, τ2) in s of the two tanks at rest at level h1 (τ_i = 2√h_i / c)."""
    h2, _ = steady_state(h1, k)
    return 2.0 * sqrt_floor(h1) / k.c2, 2.0 * sqrt_floor(h2) / k.c
