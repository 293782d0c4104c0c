"""The control laws: a registry of pure kernels, each u = law(sample, reference, state, params).

Every law is a :class:`LawSpec`:

- ``gains``: its config, a frozen msgspec Struct tagged by ``law`` (``[controller] law = "bc"``),
  every field defaulted to the paper's value, unknown fields rejected; checked on construction.
- ``prepare(gains, model, ts_s) -> P``: precomputed constants (a NamedTuple of floats) from the
  gains, the controller's model coefficients (``agents.kernels.plant.model.Coeffs``, possibly mismatched
  with the plant) and the sample period ts_s (s). Pure; ValueError naming a bad gain and its value.
- ``init(P, sample) -> state``: the law's initial state, a tuple (``()`` if stateless).
- ``bumpless(P, sample, reference, u_target) -> state`` (optional, None for stateless laws, which
  are bumpless by nature): the state whose first ``step`` on (sample, reference) outputs
  ``u_target`` (V, clipped into the pump range first, so the state stays within what the
  anti-windup allows) — how a controller restarted mid-run takes over without a bump.
- ``step(sample, reference, state, P) -> (u, new_state, internals)``: ``sample`` has ``.h1``,
  ``.h2`` (cm) and ``.t`` (s, the sample's experiment time: what an open-loop law such as
  ``staircase`` reads), ``reference`` has ``.r`` (cm), ``.r_dot`` (cm/s), ``.r_ddot`` (cm/s²); ``u`` is
  the pump voltage (V), clamped to [u_min_v, u_max_v]; ``internals`` maps the names in
  ``internals`` to floats.

Each step runs on plain floats (the single-run fast path, no numpy per call) or on numpy arrays
of shape (n,) (a batch of variants), elementwise identical. The derivations are in each module's
docstring and in docs/laws.md.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

from agents.kernels.laws import backstepping, bcstd, constant, lqi, ntsmc, observer, pid, staircase, stsmc


class LawSpec(NamedTuple):
    name: str                    # "ntsmc", "ntsmc-smooth", "bc", "ibc", "pid", "constant", "staircase"
    gains: type                  # the msgspec.Struct config of the law (tag = name, tag_field = "law")
    prepare: Callable            # prepare(gains, model: Coeffs, ts_s: float) -> P
    init: Callable               # init(P, sample) -> state
    step: Callable               # step(sample, reference, state, P) -> (u, new_state, internals)
    internals: tuple[str, ...]   # the keys of the internals dict
    bumpless: Callable | None = None  # bumpless(P, sample, reference, u_target V) -> state (None: stateless)


LAWS: dict[str, LawSpec] = {
    "ntsmc": LawSpec("ntsmc", ntsmc.NTSMCGains, ntsmc.prepare, ntsmc.init, ntsmc.step, ntsmc.INTERNALS),
    "ntsmc-smooth": LawSpec("ntsmc-smooth", ntsmc.NTSMCSmoothGains, ntsmc.prepare, ntsmc.init,
                            ntsmc.step, ntsmc.INTERNALS),
    "bc": LawSpec("bc", backstepping.BCGains, backstepping.prepare_bc, backstepping.init_bc,
                  backstepping.step_bc, backstepping.BC_INTERNALS),
    "ibc": LawSpec("ibc", backstepping.IBCGains, backstepping.prepare_ibc, backstepping.init_ibc,
                   backstepping.step_ibc, backstepping.IBC_INTERNALS, backstepping.bumpless_ibc),
    "pid": LawSpec("pid", pid.PIDGains, pid.prepare, pid.init, pid.step, pid.INTERNALS, pid.bumpless),
    "constant": LawSpec("constant", constant.ConstantGains, constant.prepare, constant.init,
                        constant.step, constant.INTERNALS),
    "bc-std": LawSpec("bc-std", bcstd.BCStdGains, bcstd.prepare, bcstd.init, bcstd.step, bcstd.INTERNALS),
    "stsmc": LawSpec("stsmc", stsmc.STSMCGains, stsmc.prepare, stsmc.init, stsmc.step, stsmc.INTERNALS,
                     stsmc.bumpless),
    "lqi": LawSpec("lqi", lqi.LQIGains, lqi.prepare, lqi.init, lqi.step, lqi.INTERNALS, lqi.bumpless),
    "staircase": LawSpec("staircase", staircase.StaircaseGains, staircase.prepare, staircase.init,
                         staircase.step, staircase.INTERNALS),
}

#: The config of any law, tagged by its ``law`` field: decodes ``{"law": "bc", "k1_per_s": 0.032}``.
LawConfig = (ntsmc.NTSMCGains | ntsmc.NTSMCSmoothGains | backstepping.BCGains
             | backstepping.IBCGains | pid.PIDGains | constant.ConstantGains
             | bcstd.BCStdGains | stsmc.STSMCGains | lqi.LQIGains | staircase.StaircaseGains)


def get(name: str) -> LawSpec:
    """The law called ``name``; ValueError listing the known names."""
    try:
        return LAWS[name]
    except KeyError:
        raise ValueError(f"unknown control law {name!r}; known: {', '.join(LAWS)}") from None


def spec_of(gains) -> LawSpec:
    """The law a gains struct configures (by its tag): the registry's, or for a model-based law
    with ``h2_from = "observer"`` the same law with h2 from the observer (agents/kernels/laws/observer.py)."""
    spec = get(type(gains).__struct_config__.tag)
    if getattr(gains, "h2_from", "sensor") == "observer":
        spec = _OBSERVED.get(spec.name) or _OBSERVED.setdefault(spec.name, observer.observed(spec))
    return spec


_OBSERVED: dict[str, LawSpec] = {}


__all__ = ["LAWS", "LawConfig", "LawSpec", "get", "spec_of"]
