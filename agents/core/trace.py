"""The result of one closed-loop run, and its trace file (``<rig>.npz``), written once for every
producer: the in-process float loop (:func:`agents.loop.simulate.simulate`), the batch loop (a variant of
:class:`agents.loop.simulate.BatchResult`, :meth:`~agents.loop.simulate.BatchResult.run`) and the distributed
launcher (``twotank run``, :mod:`agents.apps.launcher.outputs`).

The file (:func:`save_trace`, read back by :func:`load_trace`): a compressed ``.npz`` holding
t, h1, h2, r (N+1 samples k = 0..N; s, cm), u (N samples, V: u[k] held over [t_k, t_k+1)), one
array ``internal.<name>`` (N) per law internal, the scalars ``scenario`` and ``law``, and when known
``u_applied`` (N, V: what the pump got after the plant side's safety) and ``u_cmd`` (N, V: the
controller's commands). In-process runs know both sides of the safety kernel: u is the law's
command, u_applied what was applied. A run over the bus keeps what the plant reports it applied
(``Levels.u_applied``) as u and the rig's controller's commands as u_cmd (issue "Nothing crashes":
a stranger's pump commands are never the law's output), plus the ``status`` of its end and its
``complete_span`` (samples) as extra arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class RunResult:
    """One closed-loop run. Arrays over samples k = 0..N (t, h1, h2, r: N+1 values) or k = 0..N-1
    (u and every internal: N values, u_k held over [t_k, t_k+1)). Units: s, cm, V."""

    scenario: str
    law: str
    t: np.ndarray
    h1: np.ndarray
    h2: np.ndarray
    r: np.ndarray
    u: np.ndarray
    internals: dict[str, np.ndarray]
    metrics: Any = None  # twotank_msgs.Metrics, or None when not computed
    wall_s: float = 0.0
    u_applied: np.ndarray | None = None  #: (N,) V: what the pump got over [t_k, t_k+1), after safety
    u_cmd: np.ndarray | None = None  #: (N,) V: the controller's commands, when u is what was applied

    @property
    def final_h1(self) -> float:
        return float(self.h1[-1])

    @property
    def final_h2(self) -> float:
        return float(self.h2[-1])

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second of the loop."""
        return float(self.t[-1]) / self.wall_s if self.wall_s > 0 else math.inf


def save_trace(path: str | Path, res: RunResult, extra: dict | None = None) -> Path:
    """Write a run's trace as a compressed .npz (the module docstring gives its arrays and units),
    plus the arrays of ``extra`` (``twotank run``: ``status``; ``complete_span``, samples)."""
    p = Path(path)
    arrays = {"t": res.t, "h1": res.h1, "h2": res.h2, "r": res.r, "u": res.u,
              "scenario": np.array(res.scenario), "law": np.array(res.law)}
    if res.u_applied is not None:  # (N,) V after the plant side's safety
        arrays["u_applied"] = res.u_applied
    if res.u_cmd is not None:  # (N,) V, the controller's commands
        arrays["u_cmd"] = res.u_cmd
    arrays.update({f"internal.{k}": v for k, v in res.internals.items()})
    arrays.update(extra or {})
    np.savez_compressed(p, **arrays)
    return p


def load_trace(path: str | Path) -> dict[str, np.ndarray]:
    """A trace written by :func:`save_trace`, as a dict of arrays."""
    with np.load(Path(path)) as z:
        return {k: z[k] for k in z.files}
