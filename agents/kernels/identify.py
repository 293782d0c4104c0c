"""The identification model: the plant kernel (:func:`agents.kernels.plant.model.step`) driven open loop by a
recorded input, with the parameters ``twotank identify`` fits.

Parameters (name, unit; what it is in the model):

    Kp         cm³/(s·V)  pump constant: the pump's flow is Kp·u_eff
    s1, s2     cm²        effective outlet areas of tank 1 and tank 2 (s_i in the model's
                          c2 = s1/S1·√(2g), a = s2/S1·√(2g), c = s2/S2·√(2g))
    dead_zone  V          pump dead zone: below it the pump moves no water — the plant kernel's own
                          (``pump_dead_zone_v``, :func:`agents.kernels.plant.model.pump_voltage`), as the
                          emulated rig and a simulated plant have it
    offset1/2  cm         sensor offsets: reading = level + offset

The tank cross-sections S1, S2, g and the brim come from the prior (they are measured with a
ruler, not fitted). A simulation starts from the true levels (h1_0, h2_0) at sample 0, holds u_k
over [t_k, t_k+1) and returns the readings y_k = h_k + offset for k = 0..N. Pure kernel: numpy
and the plant kernel, no I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import msgspec
import numpy as np

from agents.kernels.plant.model import Coeffs, PlantParams, coefficients, step

class ParamInfo(NamedTuple):
    name: str
    unit: str
    what: str
    relative: bool  # fitted as a factor on its prior (a positive physical constant)
    key: str  # its name in a model file's [uncertainty] (agents.loop.scenario.UNCERTAIN): unit in the name


PARAMS: dict[str, ParamInfo] = {
    "Kp": ParamInfo("Kp", "cm³/(s·V)", "pump constant", True, "Kp_cm3_s_V"),
    "s1": ParamInfo("s1", "cm²", "tank-1 outlet area", True, "s1_cm2"),
    "s2": ParamInfo("s2", "cm²", "tank-2 outlet area", True, "s2_cm2"),
    "dead_zone": ParamInfo("dead_zone", "V", "pump dead zone", False, "pump_dead_zone_v"),
    "offset1": ParamInfo("offset1", "cm", "sensor offset, tank 1", False, "offset1_cm"),
    "offset2": ParamInfo("offset2", "cm", "sensor offset, tank 2", False, "offset2_cm"),
}

DEFAULT_FIT = ("Kp", "s1", "s2")


class Physical(NamedTuple):
    """The fitted quantities, in their units (see the module docstring)."""

    Kp: float
    s1: float
    s2: float
    dead_zone: float = 0.0
    offset1: float = 0.0
    offset2: float = 0.0


def physical_of(p: PlantParams) -> Physical:
    """The Physical of a parameter set (its effective Kp, outlet areas and dead zone; no offsets)."""
    return Physical(Kp=p.Kp_cm3_s_V * p.Kp_scale,
                    s1=math.pi * p.d1_cm**2 / 4.0 * p.orifice_area_scale * p.s1_scale,
                    s2=math.pi * p.d2_cm**2 / 4.0 * p.orifice_area_scale * p.s2_scale,
                    dead_zone=p.pump_dead_zone_v)


def plant_of(ph: Physical, prior: PlantParams) -> PlantParams:
    """The PlantParams with the prior's geometry and ``ph``'s Kp, outlet areas and dead zone,
    written plainly: d_i the effective diameters √(4·s_i/π), every scale factor 1."""
    return msgspec.structs.replace(prior, Kp_cm3_s_V=ph.Kp, d1_cm=math.sqrt(4.0 * ph.s1 / math.pi),
                                   d2_cm=math.sqrt(4.0 * ph.s2 / math.pi), orifice_area_scale=1.0,
                                   s1_scale=1.0, s2_scale=1.0, Kp_scale=1.0, pump_dead_zone_v=ph.dead_zone)


def coeffs_of(ph: Physical, prior: PlantParams) -> Coeffs:
    """The model coefficients for ``ph`` on the prior's tanks."""
    S1 = math.pi * prior.D1_cm**2 / 4.0
    S2 = math.pi * prior.D2_cm**2 / 4.0
    r2g = math.sqrt(2.0 * prior.g_cm_s2)
    return Coeffs(c2=ph.s1 / S1 * r2g, a=ph.s2 / S1 * r2g, c=ph.s2 / S2 * r2g, c1=ph.Kp / S2,
                  inv_S2=1.0 / S2, h_max=prior.h_max_cm, u_dz=max(ph.dead_zone, 0.0))


def simulate(ph: Physical, prior: PlantParams, u: list[float], ts_s: float, h0: tuple[float, float],
             substeps: int = 1) -> tuple[list[float], list[float]]:
    """Readings (y1, y2) in cm for k = 0..N of the model with parameters ``ph``, started at the true
    levels ``h0`` (cm), input u (N values, V, each held over one sample period ts_s s)."""
    ph = Physical(*(float(v) for v in ph))  # plain floats: the plant kernel's fast path
    k = coeffs_of(ph, prior)
    h1, h2 = float(h0[0]), float(h0[1])
    o1, o2 = ph.offset1, ph.offset2
    Y1, Y2 = [h1 + o1] * (len(u) + 1), [h2 + o2] * (len(u) + 1)
    for i, v in enumerate(u):
        h1, h2 = step(h1, h2, v, 0.0, 1.0, k, ts_s, substeps)
        Y1[i + 1] = h1 + o1
        Y2[i + 1] = h2 + o2
    return Y1, Y2


def quantum_of(m: np.ndarray) -> float:
    """The quantum (cm) the readings ``m`` (cm, NaN ignored) sit on: the smallest step between two
    distinct readings, when every reading is a whole number of such steps from the lowest (to 1 % of
    a step); 0 when they are not quantised (or too few distinct values to tell)."""
    x = np.asarray(m, dtype=np.float64)
    x = x[np.isfinite(x)]
    levels = np.unique(x)
    if levels.size < 3:
        return 0.0
    q = float(np.min(np.diff(levels)))
    if q < 1e-6:
        return 0.0
    k = (x - levels[0]) / q
    return q if float(np.max(np.abs(k - np.round(k)))) < 0.01 else 0.0


def noise_of(residuals: list[np.ndarray], quantum_cm: float) -> tuple[float, float]:
    """(σ_total, σ_gauss) in cm of a sensor from its fit residuals (cm; one array per stretch of
    consecutive samples): σ_total² = var(Δe)/2 over the first differences Δe (white noise doubles
    in a difference; slow model error nearly cancels), σ_gauss² = σ_total² − q²/12 (the Gaussian
    part, q²/12 being what a quantum q adds), at least 0."""
    d = [np.diff(e[np.isfinite(e)]) for e in residuals]
    d = np.concatenate([x for x in d if x.size] or [np.zeros(0)])
    if d.size < 2:
        return math.nan, math.nan
    total = math.sqrt(float(np.var(d)) / 2.0)
    return total, math.sqrt(max(total * total - quantum_cm * quantum_cm / 12.0, 0.0))


__all__ = ["DEFAULT_FIT", "PARAMS", "ParamInfo", "Physical", "coeffs_of", "noise_of", "physical_of", "plant_of",
           "quantum_of", "simulate"]
