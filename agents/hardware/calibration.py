"""Sensor calibration of the rig: raw ADC count -> sensor voltage -> level, and its fit.

    V = adc · vref / adc_max                 (V; on the Mega vref = 5 V, adc_max = 1023)
    level_cm = gain_cm_per_v · V + offset_cm

The paper's sensors (pressure sensor + instrumentation amplifier) have gain a1 = 9.3458 cm/V
(tank 1) and a2 = 8.5106 cm/V (tank 2) and no offset. :func:`fit` finds gain and offset from raw
readings taken at known levels (``twotank calibrate``).

Pure kernel: standard library and msgspec structs only.
"""

from __future__ import annotations

import math
from typing import Annotated, NamedTuple, Sequence

import msgspec
from msgspec import Meta

A1_CM_PER_V = 9.3458
A2_CM_PER_V = 8.5106
ADC_MAX = 1023
VREF_V = 5.0
GAIN_MAX_CM_PER_V = 1000.0  # bounds of SensorCal: beyond them a fit is a wiring / typing mistake
OFFSET_MAX_CM = 100.0
#: Readings within SAME_READING_V (V) of each other for levels at least SAME_LEVEL_SPAN_CM apart did
#: not change (10 mV is 0.09 cm at the paper's 9.35 cm/V, a 1 cm step ~107 mV, 22 ADC counts).
SAME_READING_V, SAME_LEVEL_SPAN_CM = 0.010, 1.0


class SensorCal(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One sensor's line: level_cm = gain_cm_per_v · V + offset_cm."""

    gain_cm_per_v: Annotated[float, Meta(gt=0.0, le=GAIN_MAX_CM_PER_V)]
    offset_cm: Annotated[float, Meta(ge=-OFFSET_MAX_CM, le=OFFSET_MAX_CM)] = 0.0


class Calibration(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Both sensors: ``h1`` (tank 1) and ``h2`` (tank 2). Defaults: the paper's gains, no offset."""

    h1: SensorCal = SensorCal(A1_CM_PER_V)
    h2: SensorCal = SensorCal(A2_CM_PER_V)


def volts(adc: float, adc_max: int = ADC_MAX, vref_v: float = VREF_V) -> float:
    """Sensor voltage (V) of a raw ADC count."""
    return adc * vref_v / adc_max


def level_cm(adc: float, cal: SensorCal, adc_max: int = ADC_MAX, vref_v: float = VREF_V) -> float:
    """Level (cm) a sensor reports for a raw ADC count."""
    return cal.gain_cm_per_v * (adc * vref_v / adc_max) + cal.offset_cm


def adc_of_level(h_cm: float, cal: SensorCal, adc_max: int = ADC_MAX, vref_v: float = VREF_V) -> float:
    """The (unquantised) ADC count at which a sensor reports level ``h_cm`` (inverse of level_cm)."""
    return (h_cm - cal.offset_cm) / cal.gain_cm_per_v * adc_max / vref_v


class Fit(NamedTuple):
    """Result of a calibration fit: the line, its rms residual (cm) and the number of points."""

    cal: SensorCal
    rms_cm: float
    n: int


def fit(points: Sequence[tuple[float, float]], adc_max: int = ADC_MAX, vref_v: float = VREF_V,
        sensor: str = "sensor") -> Fit:
    """Least-squares line level_cm = gain·V + offset through (raw adc, known level cm) points.

    One point (or all at one raw value): gain only, offset 0 (the paper's h = a·V). Raises
    ValueError naming the problem (and ``sensor``, e.g. "h1"): no points, non-finite values,
    readings that did not change between points at different levels (within SAME_READING_V for
    levels SAME_LEVEL_SPAN_CM or more apart: a sensor not connected, or the level not changed), a
    non-positive gain (sensor wired backwards or levels typed in the wrong order), a gain above
    GAIN_MAX_CM_PER_V or an offset beyond ±OFFSET_MAX_CM (SensorCal's bounds).
    """
    pts = [(float(r), float(h)) for r, h in points]
    if not pts:
        raise ValueError(f"calibration of {sensor}: the fit needs at least one (raw, level) point")
    for r, h in pts:
        if not (math.isfinite(r) and math.isfinite(h)):
            raise ValueError(f"calibration of {sensor}: point (raw={r!r}, level_cm={h!r}) is not finite")
    vs = [volts(r, adc_max, vref_v) for r, _ in pts]
    hs = [h for _, h in pts]
    n = len(pts)
    h_span, v_span = max(hs) - min(hs), max(vs) - min(vs)
    if h_span >= SAME_LEVEL_SPAN_CM and v_span < SAME_READING_V:
        raws = [r for r, _ in pts]
        raise ValueError(f"calibration of {sensor}: readings did not change between points: is the sensor connected? "
                         f"(raw {min(raws):.1f}..{max(raws):.1f}, {v_span * 1000:.2f} mV apart, for levels "
                         f"{min(hs):g}..{max(hs):g} cm)")
    vm, hm = sum(vs) / n, sum(hs) / n
    svv = sum((v - vm) ** 2 for v in vs)
    if n == 1 or svv <= 1e-12 * max(1.0, vm * vm):
        if vm <= 0:
            raise ValueError(f"calibration of {sensor}: mean sensor voltage {vm!r} V is not > 0; cannot fit a gain")
        gain, offset = hm / vm, 0.0
    else:
        gain = sum((v - vm) * (h - hm) for v, h in zip(vs, hs)) / svv
        offset = hm - gain * vm
    if not gain > 0:
        raise ValueError(f"calibration of {sensor}: fitted gain {gain:.4g} cm/V is not > 0 (levels in the wrong order, "
                         "or the sensor reads backwards)")
    if gain > GAIN_MAX_CM_PER_V:
        raise ValueError(f"calibration of {sensor}: fitted gain {gain:.4g} cm/V is above "
                         f"{GAIN_MAX_CM_PER_V:g} cm/V (are the raw readings from this sensor?)")
    if not abs(offset) <= OFFSET_MAX_CM:
        raise ValueError(f"calibration of {sensor}: fitted offset {offset:+.4g} cm is beyond "
                         f"±{OFFSET_MAX_CM:g} cm (levels typed wrong, or the sensor is not linear)")
    rms = math.sqrt(sum((gain * v + offset - h) ** 2 for v, h in zip(vs, hs)) / n)
    return Fit(SensorCal(gain_cm_per_v=gain, offset_cm=offset), rms, n)
