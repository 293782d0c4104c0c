"""What a user asks for (:class:`Spec`: scenario, target, law and gains or an uploaded law file,
duration and reference points), checked against the lab's limits, and the ``twotank run``
command line that runs it (:func:`run_overrides`): the target's deploy file with ``--set``
overrides, so an experiment is a ``twotank run`` and nothing else (CONVENTIONS.md: one launcher).

``exp.toml`` for ``twotank lab submit`` is the same fields::

    scenario = "paper-nominal"
    target = "sim"
    law = "bc"                    # or law = { file = "my_law.py" } (relative to exp.toml)
    duration_s = 120.0
    points = [[0.0, 4.0], [60.0, 10.0], [120.0, 10.0]]
    [gains]
    k1_per_s = 0.05
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import msgspec
from msgspec import Meta

from agents.apps.lab.config import LabConfig, Resolved
from agents.core.config import ConfigError, decode, read_toml
from agents.bus.deploy import Loaded, load_deploy
from agents.kernels.laws import get as law_of

#: The name an uploaded law is kept under in its experiment's directory (never the upload's name).
LAW_FILE = "law.py"


class Spec(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One experiment as asked. ``law``: a built-in law's name (``gains``: its fields); with an
    uploaded file, ``law_file`` is its original name (for the page; the file is kept as law.py)."""

    scenario: str
    target: str
    law: str = "bc"
    gains: dict[str, float] = {}
    duration_s: Annotated[float, Meta(gt=0.0)] | None = None
    points: list[tuple[float, float]] | None = None
    law_file: str = ""
    note: Annotated[str, Meta(max_length=500)] = ""


class SpecError(ValueError):
    """An experiment the lab does not take, with the reason for the user."""


def _points(spec: Spec, cfg: LabConfig, duration_s: float) -> None:
    pts, lim = spec.points, cfg.limits
    if pts is None:
        return
    if not 2 <= len(pts) <= lim.max_profile_points:
        raise SpecError(f"points: {len(pts)} reference points; the lab takes 2 to {lim.max_profile_points}")
    last = -1.0
    for i, (t, h) in enumerate(pts):
        if not (math.isfinite(t) and math.isfinite(h)):
            raise SpecError(f"points[{i}]: ({t}, {h}) is not a finite time and level")
        if t <= last or t < 0 or t > duration_s:
            raise SpecError(f"points[{i}]: time {t:g} s must increase, from 0 to the duration ({duration_s:g} s)")
        if not lim.level_min_cm <= h <= lim.level_max_cm:
            raise SpecError(f"points[{i}]: level {h:g} cm is outside the lab's range "
                            f"{lim.level_min_cm:g}..{lim.level_max_cm:g} cm")
        last = t


def check_spec(spec: Spec, cfg: LabConfig, targets: dict[str, Resolved]) -> Resolved:
    """The target of ``spec`` if the lab takes it; SpecError naming what it does not take."""
    if spec.target not in targets:
        raise SpecError(f"target {spec.target!r}: not one of this lab's ({', '.join(targets)})")
    if spec.scenario not in cfg.scenarios:
        raise SpecError(f"scenario {spec.scenario!r}: not in this lab's list ({', '.join(cfg.scenarios)})")
    if not spec.law_file:
        if spec.law not in cfg.laws:
            raise SpecError(f"law {spec.law!r}: not one of this lab's ({', '.join(cfg.laws)}), or upload a law file")
        known = set(law_of(spec.law).gains.__struct_fields__) - {"law"}
        bad = sorted(set(spec.gains) - known)
        if bad:
            raise SpecError(f"gains: {', '.join(bad)} not a gain of {spec.law} (its gains: {', '.join(sorted(known))})")
    elif spec.gains:
        raise SpecError("gains: an uploaded law takes its gains from its own file")
    for k, v in spec.gains.items():
        if not math.isfinite(v):
            raise SpecError(f"gains.{k}: {v} is not a finite number")
    if spec.duration_s is not None and spec.duration_s > cfg.limits.max_duration_s:
        raise SpecError(f"duration_s: {spec.duration_s:g} s is longer than this lab allows ({cfg.limits.max_duration_s:g} s)")
    return targets[spec.target]


def run_overrides(spec: Spec, res: Resolved, cfg: LabConfig, law_path: Path | None = None,
                  router_port: int | None = None, with_law: bool = True) -> list[str]:
    """The ``--set`` list of the experiment's ``twotank run`` of its target's deploy file
    (``with_law`` False: without the law and its gains, the deploy file's own law left)."""
    ctrl = f"rigs.0.agents.{res.controller}"
    out = list(res.target.set) + [f"scenario={json.dumps(spec.scenario)}"]
    if router_port is not None:  # the service watches the run through the router its launcher starts
        out.append(f"router.listen={json.dumps([f'tcp/127.0.0.1:{router_port}'])}")
    if with_law and law_path is not None:
        out.append(f"{ctrl}.law={{ file = {json.dumps(str(law_path))} }}")
        out.append(f"{ctrl}.limits={{ cpu_s = {cfg.limits.controller_cpu_s!r}, memory_mb = {cfg.limits.controller_memory_mb} }}")
    elif with_law:
        out.append(f"{ctrl}.law={json.dumps(spec.law)}")
        out += [f"{ctrl}.gains.{k}={float(v)!r}" for k, v in sorted(spec.gains.items())]
    if not res.has_recorder:  # every experiment is recorded: the downloads are its .rrd and .mcap
        out.append('rigs.0.agents.recorder.kind="recorder"')
    if spec.duration_s is not None:
        out.append(f"duration_s={float(spec.duration_s)!r}")
    if spec.points is not None:
        out.append("reference.points=" + json.dumps([[float(t), float(h)] for t, h in spec.points]))
    return out


def load_checked(spec: Spec, res: Resolved, cfg: LabConfig, law_path: Path | None = None) -> Loaded:
    """The experiment loaded as its ``twotank run`` will load it (every field, the law's gains and
    the scenario checked); SpecError with the loader's message otherwise. An uploaded law
    (``law_path``, its staged file) is read, not run: the deploy loader only reads a law file (its
    name and gains' names from its source), and an uploaded one runs only in its experiment's
    controller (and in its check and gate children: seams), never in the service."""
    try:
        loaded = load_deploy(res.deploy_path, run_overrides(spec, res, cfg, law_path, None,
                                                             with_law=law_path is not None or not spec.law_file))
    except ConfigError as e:
        msg = str(e).replace(str(res.deploy_path), res.name)
        raise SpecError(msg.replace(str(law_path), spec.law_file) if law_path is not None else msg) from None
    scen = loaded.scenarios[res.rig]
    _points(spec, cfg, scen.duration_s)
    if scen.duration_s > cfg.limits.max_duration_s:
        raise SpecError(f"duration_s: scenario {spec.scenario!r} lasts {scen.duration_s:g} s, longer than this lab "
                        f"allows ({cfg.limits.max_duration_s:g} s): give a shorter duration_s")
    return loaded


def read_exp_file(path: str | Path) -> tuple[Spec, Path | None]:
    """An ``exp.toml`` (``twotank lab submit``): the Spec and the law file it names (relative to
    it), if any; ConfigError naming the file and field."""
    path = Path(path)
    doc: dict[str, Any] = read_toml(path)
    law_file = None
    if isinstance(doc.get("law"), dict):
        table = doc.pop("law")
        if set(table) != {"file"} or not isinstance(table["file"], str):
            raise ConfigError(f"{path}: law: a name (\"bc\") or {{ file = \"my_law.py\" }}")
        law_file = (path.parent / table["file"]).resolve()
        doc["law_file"] = law_file.name
        doc["law"] = ""
    return decode(doc, Spec, str(path)), law_file


def queue_estimate_s(e: dict, n: int = 1) -> float:
    """What ``n`` experiments of ``e["duration_s"]`` scheduled seconds in all will take, wall s
    (a queue's estimate): a rig run as long as it lasts plus ~10 s to start and stop each; a
    lock-step simulation ~50× real time plus ~5 s each."""
    return e["duration_s"] + 10.0 * n if e["rig_queue"] else e["duration_s"] / 50.0 + 5.0 * n
