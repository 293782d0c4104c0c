"""The plants a model file stands for: its identified plant ± its uncertainty, read through its sensors.

A model file (:data:`agents.loop.scenario.ModelFile`, written by ``twotank identify``) holds a
plant (the PlantParams fields), ``[uncertainty]`` (the fitted quantities' mean and covariance) and
``[sensors]`` (the noise std and quantum the fit saw, the sensor offsets it fitted). Everything
that needs "the rig's plants" — ``twotank tune --uncertainty MODEL.toml``, a sweep spec's
``uncertainty = "MODEL.toml"``, ``twotank predict`` and the safety gate — draws them here, with
:func:`plants_from_model`, and runs them on the batch engine (:func:`agents.loop.batch.run_block`,
``cols=sample.cols``, a ``seed`` for the per-variant noise streams).

Draw i: θ_i ~ N(mean, k²·covariance) (k = ``inflate``), redrawn while a pump constant or an
outlet area is not > 0, a dead zone clipped at 0 V. θ_i is applied to the file's plant as factors
on the mean — Kp_scale·Kp_i/Kp, s1_scale·s1_i/s1, s2_scale·s2_i/s2, so the file's own plant is the
centre — and absolutely for the dead zone (``pump_dead_zone_v``) and the sensor offsets. Every
PlantParams field of the file's plant is a column (the scenario's plant is replaced, whatever it
was), and the sensors' noise and quantum are columns too: the file's ``[sensors]``, else
:data:`ADC10_SENSORS` (a 10-bit ADC on the paper's sensor). The draws come from one generator
seeded by ``seed`` (numpy's PCG64), so the same file, n and seed give the same plants anywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from agents.core.config import ConfigError
from agents.kernels.plant.model import PlantParams
from agents.kernels.plant.sensors import ADC10_QUANTUM_CM
from agents.loop.scenario import Sensors, load_model_file, read_model_file

#: The sensors assumed when a model file has no ``[sensors]``: a 10-bit ADC on a 5 V reference over
#: the paper's tank-1 calibration (quantum 0.0457 cm) with half a step of Gaussian noise (0.023 cm;
#: the emulated rig's 2 mV noise is 0.019 cm on tank 1).
ADC10_SENSORS = Sensors(noise_std_cm=0.5 * ADC10_QUANTUM_CM, quantum_cm=ADC10_QUANTUM_CM)

#: The quantities that are factors on the plant (name → PlantParams scale field), and must be > 0.
_RELATIVE = {"Kp_cm3_s_V": "Kp_scale", "s1_cm2": "s1_scale", "s2_cm2": "s2_scale"}
#: The sensor columns a draw sets absolutely (quantity → Sensors field).
_SENSOR = {"offset1_cm": "offset1_cm", "offset2_cm": "offset2_cm"}
#: The sensors' fields the batch engine takes per variant.
SENSOR_COLUMNS = ("noise_std_cm", "quantum_cm", "offset1_cm", "offset2_cm", "gain1", "gain2")


@dataclass
class PlantSample:
    """``n`` plants of a model file. ``cols``: the batch engine's columns (``plant``: every
    PlantParams field, (n,) each; ``sensors``: :data:`SENSOR_COLUMNS`, (n,) each); ``quantities``:
    the drawn θ, name → (n,) in its unit; ``nominal``: the file's plant; ``sensors``: the file's
    (or the default) sensors; ``source``: the file."""

    source: str
    n: int
    cols: dict[str, dict[str, np.ndarray]]
    quantities: dict[str, np.ndarray]
    nominal: PlantParams
    sensors: Sensors

    def plant(self, i: int) -> PlantParams:
        """Plant i as PlantParams (validated)."""
        return msgspec.structs.replace(self.nominal, **{f: float(v[i]) for f, v in self.cols["plant"].items()})


def _draw(mean: np.ndarray, cov: np.ndarray, names: list[str], n: int, rng: np.random.Generator) -> np.ndarray:
    """n rows of N(mean, cov), rows with a non-positive pump constant or outlet area redrawn."""
    pos = np.array([q in _RELATIVE for q in names])
    out = rng.multivariate_normal(mean, cov, size=n, method="eigh")
    for _ in range(100):
        bad = np.nonzero((out[:, pos] <= 0.0).any(axis=1))[0]
        if not bad.size:
            return out
        out[bad] = rng.multivariate_normal(mean, cov, size=bad.size, method="eigh")
    raise ConfigError(f"uncertainty: the covariance puts most draws of {', '.join(np.array(names)[pos])} at or "
                      "below 0: not a usable uncertainty")


def plants_from_model(model_file: str | Path, n: int, seed: int, *, inflate: float = 1.0,
                      sensors: Sensors | None = None) -> PlantSample:
    """``n`` plants drawn from ``model_file``'s identified plant ± its ``[uncertainty]`` (the
    module docstring), seeded by ``seed``, read through its ``[sensors]`` (or ``sensors``, else
    :data:`ADC10_SENSORS`). ``inflate`` multiplies the standard deviations (1: as identified).
    ConfigError naming the file when it has no ``[uncertainty]`` or a bad one."""
    if n < 1:
        raise ValueError(f"plants_from_model: n must be >= 1, got {n}")
    if not (np.isfinite(inflate) and inflate >= 0.0):
        raise ValueError(f"plants_from_model: inflate must be a finite number >= 0, got {inflate!r}")
    path = Path(model_file)
    mf = read_model_file(path)
    base = load_model_file(path)
    unc = mf.uncertainty
    if unc is None:
        raise ConfigError(f"{path}: no [uncertainty] table (the fitted quantities' mean and covariance): "
                          "write the model with `twotank identify`, or give one")
    sens = sensors or mf.sensors or ADC10_SENSORS
    names = list(unc.quantities)
    mean = np.array(unc.mean, dtype=np.float64)
    cov = np.array(unc.covariance, dtype=np.float64) * inflate**2
    theta = _draw(mean, cov, names, n, np.random.default_rng([int(seed), 0x504C414E]))
    plant = {f: np.full(n, float(getattr(base, f))) for f in PlantParams.__struct_fields__}
    sensor = {f: np.full(n, float(getattr(sens, f))) for f in SENSOR_COLUMNS}
    for j, q in enumerate(names):
        if q in _RELATIVE:
            fld = _RELATIVE[q]
            plant[fld] = getattr(base, fld) * (theta[:, j] / mean[j])
        elif q == "pump_dead_zone_v":
            plant[q] = np.clip(theta[:, j], 0.0, 12.0)
        else:
            sensor[_SENSOR[q]] = np.clip(theta[:, j], -10.0, 10.0)
    return PlantSample(str(path), n, {"plant": plant, "sensors": sensor},
                       {q: theta[:, j].copy() for j, q in enumerate(names)}, base, sens)


__all__ = ["ADC10_SENSORS", "PlantSample", "SENSOR_COLUMNS", "plants_from_model"]
