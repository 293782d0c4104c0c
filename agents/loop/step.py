"""The closed-loop step, written once: law → the plant side's safety kernel → the plant model.

The in-process loop (:func:`agents.loop.simulate.simulate`, with :class:`agents.kernels.plant.safety.Safety`),
the batch engine (:mod:`agents.loop.batch`, with its elementwise twin
:class:`agents.kernels.plant.safety.SafetyBatch`) and the lock-step plant side (whose command comes from
the controller over the bus: after ``safety.command`` the shell, :mod:`agents.shells.plantside`, runs
``safety.output`` on the readings and its simulated tanks, :class:`agents.shells.plant.SimTanks`,
``model.step`` — the two calls of :func:`plant_side`) all run these steps in this order: a lock-step
run over Zenoh equals the in-process loop bit for bit, also with non-default ``[safety]`` limits (a
command clamped to ``u_max_v``) and when the overflow interlock trips.

Sample k (``now`` = t_k = k·Ts, s; m1, m2 the readings of sample k, cm; h1, h2 the true levels, cm)::

    u_k, state, internals = law.step(levels_k, reference_k, state, P)   # the controller, V
    safety.command(u_k, t_k)                   # the plant side: clamp to [u_min_v, u_max_v], or reject
    u_applied, events = safety.output(t_k, m1, m2)     # the overflow interlock on the readings
    h1, h2 = model.step(h1, h2, u_applied, q_k, o_k, k_true, Ts, substeps)   # the TRUE plant
"""

from __future__ import annotations

from agents.kernels.plant import model as plant_model


def plant_side(safety, now, m1, m2, h1, h2, q, o, k_true, ts, sub):
    """The plant side of one sample once its command is with ``safety``: the voltage to apply from
    ``now`` (s) on the readings ``m1``, ``m2`` (cm), then the true levels ``h1``, ``h2`` (cm) one
    period ``ts`` (s) later under it, with inflow ``q`` (cm³/s) and outlet scale ``o``.
    Returns (h1, h2, u_applied (V), safety events)."""
    u, events = safety.output(now, m1, m2)
    h1, h2 = plant_model.step(h1, h2, u, q, o, k_true, ts, sub)
    return h1, h2, u, events


def step(law_step, P, state, smp, ref, safety, h1, h2, q, o, k_true, ts, sub, m1=None, m2=None):
    """One closed-loop sample: the law on ``smp`` (the readings at t = smp.t) and ``ref``, its
    command through ``safety``, the plant over ``ts``. ``m1``, ``m2``: the readings the plant side
    has (cm) when the law saw others (a sweep's delayed controller input); default ``smp``'s.
    Returns (u commanded (V), the law's new state, its internals, h1, h2 (cm, true levels at
    t + ts), u applied (V))."""
    u, state, internals = law_step(smp, ref, state, P)
    safety.command(u, smp.t)
    if m1 is None:
        m1, m2 = smp.h1, smp.h2
    h1, h2, u_applied, _ = plant_side(safety, smp.t, m1, m2, h1, h2, q, o, k_true, ts, sub)
    return u, state, internals, h1, h2, u_applied
