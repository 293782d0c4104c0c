"""What the closed loop feeds the law and the plant at each sample, written once for the float run
(:func:`agents.loop.simulate.simulate`) and the batch engine (:mod:`agents.loop.batch`): the samples
the law reads (the attributes of the bus messages), the scheduler kernel evaluated at every sample
time (the same IEEE operations as the scheduler agent's, so the same bits) and the readings of the
level sensors (:mod:`agents.kernels.plant.sensors`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import agents.kernels.laws as registry
from agents.kernels import reference as sched
from agents.kernels.plant import sensors
from agents.loop.scenario import Inflow, Outlet, Scenario


# ---------------------------------------------------------------------------------------------
# What the law reads: small reusable objects with the attributes of the bus messages.


class LevelsSample:
    """A plant sample as the law sees it (the fields of ``twotank_msgs.Levels`` it may read):
    t (s), seq, h1, h2 (cm; floats, or arrays of shape (B,) in a batch)."""

    __slots__ = ("t", "seq", "h1", "h2")

    def __init__(self, t=0.0, seq=0, h1=0.0, h2=0.0):
        self.t, self.seq, self.h1, self.h2 = t, seq, h1, h2


class ReferenceSample:
    """The reference as the law sees it (fields of ``twotank_msgs.Reference``): t (s), seq,
    r (cm), r_dot (cm/s), r_ddot (cm/s²)."""

    __slots__ = ("t", "seq", "r", "r_dot", "r_ddot")

    def __init__(self, t=0.0, seq=0, r=0.0, r_dot=0.0, r_ddot=0.0):
        self.t, self.seq, self.r, self.r_dot, self.r_ddot = t, seq, r, r_dot, r_ddot


# ---------------------------------------------------------------------------------------------
# Schedules: the scheduler kernel evaluated at every sample time, vectorised.


@dataclass(frozen=True)
class Schedule:
    """Per-sample inputs of a run (arrays of N+1 samples, k = 0..N): t_k = k·Ts (s), r, ṙ, r̈
    (cm, cm/s, cm/s²), q_in (cm³/s into tank 2), outlet1 (factor on tank 1's outlet)."""

    t: np.ndarray
    r: np.ndarray
    r_dot: np.ndarray
    r_ddot: np.ndarray
    q_in: np.ndarray
    outlet1: np.ndarray

    def lists(self) -> tuple[list, list, list, list, list, list]:
        """t, r, ṙ, r̈, q_in, outlet1 as lists of Python floats (what a loop indexes sample by sample:
        a list item is the fastest to read, and the same value as the array's)."""
        return (self.t.tolist(), self.r.tolist(), self.r_dot.tolist(), self.r_ddot.tolist(),
                self.q_in.tolist(), self.outlet1.tolist())


def sample_times(n_samples: int, ts_s: float) -> np.ndarray:
    """t_k = k·Ts for k = 0..n (s): each a product k·Ts, exactly what the plant stamps (seq·Ts)."""
    return np.arange(n_samples + 1, dtype=np.float64) * ts_s


def reference_arrays(t: np.ndarray, tab: sched.ProfileTable):
    """(r, ṙ, r̈) of :func:`agents.kernels.reference.reference` at every time of ``t``, with the same
    floating-point operations (so the same bits): bisect_right ↔ searchsorted(side="right")."""
    ts = np.asarray(tab.ts, dtype=np.float64)
    rs = np.asarray(tab.rs, dtype=np.float64)
    i = np.searchsorted(ts, t, side="right")
    r = np.where(i == 0, rs[0], rs[-1])
    r_dot = np.zeros_like(t)
    mid = (i > 0) & (i < len(ts))
    if mid.any():
        j = i[mid]
        t0, t1, r0, r1 = ts[j - 1], ts[j], rs[j - 1], rs[j]
        slope = (r1 - r0) / (t1 - t0)
        r[mid] = r0 + slope * (t[mid] - t0)
        r_dot[mid] = slope
    return r, r_dot, np.zeros_like(t)


def disturbance_arrays(t: np.ndarray, events) -> tuple[np.ndarray, np.ndarray]:
    """(q_in, outlet1_scale) of :func:`agents.kernels.reference.disturbance` at every time of ``t``:
    inflows summed and outlet scales multiplied in event order, active over [start, end)."""
    q = np.zeros_like(t)
    scale = np.ones_like(t)
    for ev in events:
        active = (ev.t_start_s <= t) & (t < ev.t_end_s)
        if type(ev) is Inflow:
            q = np.where(active, q + ev.q_cm3_s, q)
        elif type(ev) is Outlet:
            scale = np.where(active, scale * ev.scale, scale)
    return q, scale


def schedule(scenario: Scenario) -> Schedule:
    """The scenario's per-sample inputs for k = 0..N."""
    t = sample_times(scenario.n_samples, scenario.ts_s)
    r, r_dot, r_ddot = reference_arrays(t, sched.table(scenario.reference))
    q, o = disturbance_arrays(t, scenario.disturbances)
    return Schedule(t, r, r_dot, r_ddot, q, o)


def law_spec(law_cfg):
    """The registry's LawSpec of a gains struct (its ``law`` tag names the law)."""
    return registry.spec_of(law_cfg)


def readings(scenario, n: int):
    """(noisy, E1, E2, readout, read): whether ``[sensors]`` changes the readings, and then the
    seeded noise of h1 and h2 for samples 0..n (cm, lists), the sensors' quantum, gains and offsets
    (:class:`agents.kernels.plant.sensors.Readout`) and the reading function
    (``read(readout, h1, h2, e1, e2)``, agents.kernels.plant.sensors); the same rows for the float
    run and for every variant of a batch that reads the scenario's sensors (common random numbers)."""
    if not sensors.active(scenario.sensors):
        return False, None, None, None, None
    E = sensors.noise_table(scenario.sensors, n + 1)
    return True, E[:, 0].tolist(), E[:, 1].tolist(), sensors.readout(scenario.sensors), sensors.read


__all__ = ["LevelsSample", "ReferenceSample", "Schedule", "disturbance_arrays", "law_spec", "readings",
           "reference_arrays", "sample_times", "schedule"]
