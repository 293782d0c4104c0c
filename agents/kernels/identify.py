"""The identification model: the plant kernel (:func:`agents.kernels.plant.model.step`) driven open loop by a
recorded input, with the parameters ``twotank identify`` fits.

Parameters (name, unit; what it is in the model):

    Kp         cm³/(s·V)  pump constant: the pump's flow is Kp·u_eff
    s1, s2     cm²        effective outlet areas of tank 1 and tank 2 (s_i in the model's
                          c2 = s1/S1·√(2g), a = s2/S1·√(2g), c = s2/S2·√(2g))
    dead_zone  V          pump dead zone: below it the pump moves no water (as the emulated rig):
                          u_eff = u·ramp((u − dead_zone)/DZ_WIDTH_V + ½), ramp = clip to [0, 1]; the
                          ramp of DZ_WIDTH_V (0.1 V) makes the fit's cost continuous in dead_zone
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

from agents.kernels.plant.model import Coeffs, PlantParams, coefficients, step

#: Width of the dead zone's ramp, V.
DZ_WIDTH_V = 0.1


class ParamInfo(NamedTuple):
    name: str
    unit: str
    what: str
    relative: bool  # fitted as a factor on its prior (a positive physical constant)


PARAMS: dict[str, ParamInfo] = {
    "Kp": ParamInfo("Kp", "cm³/(s·V)", "pump constant", True),
    "s1": ParamInfo("s1", "cm²", "tank-1 outlet area", True),
    "s2": ParamInfo("s2", "cm²", "tank-2 outlet area", True),
    "dead_zone": ParamInfo("dead_zone", "V", "pump dead zone", False),
    "offset1": ParamInfo("offset1", "cm", "sensor offset, tank 1", False),
    "offset2": ParamInfo("offset2", "cm", "sensor offset, tank 2", False),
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
    """The Physical of a parameter set (its effective Kp and outlet areas; no dead zone, no offsets)."""
    return Physical(Kp=p.Kp_cm3_s_V * p.Kp_scale,
                    s1=math.pi * p.d1_cm**2 / 4.0 * p.orifice_area_scale * p.s1_scale,
                    s2=math.pi * p.d2_cm**2 / 4.0 * p.orifice_area_scale * p.s2_scale)


def plant_of(ph: Physical, prior: PlantParams) -> PlantParams:
    """The PlantParams with the prior's geometry and ``ph``'s Kp and outlet areas, written plainly:
    d_i the effective diameters √(4·s_i/π), every scale factor 1."""
    return msgspec.structs.replace(prior, Kp_cm3_s_V=ph.Kp, d1_cm=math.sqrt(4.0 * ph.s1 / math.pi),
                                   d2_cm=math.sqrt(4.0 * ph.s2 / math.pi), orifice_area_scale=1.0,
                                   s1_scale=1.0, s2_scale=1.0, Kp_scale=1.0)


def coeffs_of(ph: Physical, prior: PlantParams) -> Coeffs:
    """The model coefficients for ``ph`` on the prior's tanks."""
    S1 = math.pi * prior.D1_cm**2 / 4.0
    S2 = math.pi * prior.D2_cm**2 / 4.0
    r2g = math.sqrt(2.0 * prior.g_cm_s2)
    return Coeffs(c2=ph.s1 / S1 * r2g, a=ph.s2 / S1 * r2g, c=ph.s2 / S2 * r2g, c1=ph.Kp / S2,
                  inv_S2=1.0 / S2, h_max=prior.h_max_cm)


def effective_input(u: list[float], dead_zone: float) -> list[float]:
    """u_eff (V) of each u (V) through the dead zone (unchanged when dead_zone <= 0)."""
    if dead_zone <= 0.0:
        return u
    w = DZ_WIDTH_V
    out = []
    for v in u:
        f = (v - dead_zone) / w + 0.5
        out.append(v if f >= 1.0 else (0.0 if f <= 0.0 else v * f))
    return out


def simulate(ph: Physical, prior: PlantParams, u: list[float], ts_s: float, h0: tuple[float, float],
             substeps: int = 1) -> tuple[list[float], list[float]]:
    """Readings (y1, y2) in cm for k = 0..N of the model with parameters ``ph``, started at the true
    levels ``h0`` (cm), input u (N values, V, each held over one sample period ts_s s)."""
    ph = Physical(*(float(v) for v in ph))  # plain floats: the plant kernel's fast path
    k = coeffs_of(ph, prior)
    ue = effective_input(u, ph.dead_zone)
    h1, h2 = float(h0[0]), float(h0[1])
    o1, o2 = ph.offset1, ph.offset2
    Y1, Y2 = [h1 + o1] * (len(u) + 1), [h2 + o2] * (len(u) + 1)
    for i, v in enumerate(ue):
        h1, h2 = step(h1, h2, v, 0.0, 1.0, k, ts_s, substeps)
        Y1[i + 1] = h1 + o1
        Y2[i + 1] = h2 + o2
    return Y1, Y2


__all__ = ["DEFAULT_FIT", "DZ_WIDTH_V", "PARAMS", "ParamInfo", "Physical", "coeffs_of", "effective_input",
           "physical_of", "plant_of", "simulate"]
