"""The result of a closed-loop run: one type for every producer, and its file ``<rig>.npz``.

Producers: the in-process float loop (:func:`agents.loop.simulate.simulate`), the batch engine
(:mod:`agents.loop.batch`, behind ``twotank sweep`` and ``twotank tune``), the distributed run
(``twotank run`` writes ``DIR/<rig>.npz``: :mod:`agents.apps.launcher.outputs`), a recording read
back (the recorder's ``.mcap`` archive: :func:`agents.apps.results.archive.read_results`) and
:func:`load_trace` (any ``.npz`` of them). A field means the same thing in every one of them:

=======================  =====  ===============================================================
field                    shape  meaning
=======================  =====  ===============================================================
``t_s``                  N+1    sample time t_k = k·Ts, s
``seq``                  N+1    sample index k
``h1_cm``, ``h2_cm``     N+1    the levels as the sensors read them, cm: what the plant side
                                published, the controller saw and the metrics measure (with a
                                scenario's ``[sensors]``: the true level + noise, quantised;
                                without, the true level). A sweep's delayed controller saw
                                sample max(k − d, 0) of them.
``h1_true_cm``,          N+1    the true levels, cm, where the producer knows them (simulation:
``h2_true_cm``                  in-process and batch); None for a run over the bus and for a
                                recording (a rig's true level is not known)
``r_cm``, ``r_dot_cm_s``,N+1    the reference of sample k: r (cm), ṙ (cm/s), r̈ (cm/s²)
``r_ddot_cm_s2``
``u_cmd_v``              N      the command the law sent for sample k, V
``u_applied_v``          N      the voltage the plant side applied over [t_k, t_k+1), V: the
                                command after its safety — clamped to the pump range, 0 V for a
                                non-finite or missing command, the watchdog's stop, the overflow
                                interlock's cut
``q_in_cm3_s``           N      external inflow into tank 2 over [t_k, t_k+1), cm³/s
``outlet1_scale``        N      factor on tank 1's outlet area over [t_k, t_k+1) (1: nominal)
``internals[name]``      N      the law's internals at sample k (file and dict key
                                ``internal.<name>``; units in docs/laws.md)
=======================  =====  ===============================================================

A sample a producer lacks (a run over the bus that lost it, a recording cut short) is NaN; a
field it cannot know at all is None. A batch of B variants (``n_variants`` = B; None for a single
run) has per-variant fields of shape (N+1, B) / (N, B) and the shared ones 1-D (``t_s``, ``seq``,
the reference; the disturbances unless their amplitudes vary per variant); :meth:`Result.variant`
is variant i as a single run. Without a trace a batch has only ``columns``: per-variant figures,
each (B,) (the metric columns of :mod:`agents.kernels.batchmetrics` and the engine's failure
columns).

The metrics (:mod:`agents.kernels.metrics`) of every producer are computed on ``h1_cm``,
``h2_cm`` (the levels as measured: what the metrics agent on a rig can know too) and
``u_applied_v`` (the voltage the pump got). Identification fits ``u_applied_v``.

Access: attributes, ``res["h1_cm"]`` / ``res["internal.e1"]`` / ``"h1_true_cm" in res``
(:meth:`Result.keys`: the fields present), :meth:`Result.to_dict` (name → array, the file's
arrays) and :meth:`Result.to_pandas` (one row per sample; pandas is optional, imported only there).

The file (:func:`save_trace` / :meth:`Result.save`, read back by :func:`load_trace`): a compressed
``.npz`` holding each field present by its name, ``internal.<name>`` per internal, the scalars
``scenario``, ``law``, ``rig``, ``ts_s`` (s), ``status`` (``twotank run``: how it ended),
``complete_span`` (samples k = 0.. whose levels k and k+1 and reference k all came) when known,
and ``format`` = 2. A file
of the previous format (t, h1, h2, r, u with u_applied or u_cmd) is read as this one: u is the
command where the file has u_applied (``twotank simulate``), the voltage applied where it has
u_cmd (``twotank run``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

#: The version of the .npz layout written by :func:`save_trace`.
FORMAT = 2

#: Fields of samples k = 0..N (N+1 values).
SAMPLE_FIELDS = ("t_s", "seq", "h1_cm", "h2_cm", "h1_true_cm", "h2_true_cm", "r_cm", "r_dot_cm_s", "r_ddot_cm_s2")
#: Fields of the intervals [t_k, t_k+1), k = 0..N-1 (N values).
INPUT_FIELDS = ("u_cmd_v", "u_applied_v", "q_in_cm3_s", "outlet1_scale")
#: Every array field, in the order of the file and of :meth:`Result.to_pandas`'s columns.
FIELDS = SAMPLE_FIELDS + INPUT_FIELDS
#: Fields a batch shares between its variants (always 1-D).
SHARED = ("t_s", "seq", "r_cm", "r_dot_cm_s", "r_ddot_cm_s2")

INTERNAL = "internal."


@dataclass(eq=False)  # (equality of arrays is per field: compare res[k] for k in res.keys())
class Result:
    """One closed-loop run, or a batch of B runs (the module docstring defines every field)."""

    scenario: str = ""
    law: str = ""
    t_s: np.ndarray | None = None
    seq: np.ndarray | None = None
    h1_cm: np.ndarray | None = None
    h2_cm: np.ndarray | None = None
    h1_true_cm: np.ndarray | None = None
    h2_true_cm: np.ndarray | None = None
    r_cm: np.ndarray | None = None
    r_dot_cm_s: np.ndarray | None = None
    r_ddot_cm_s2: np.ndarray | None = None
    u_cmd_v: np.ndarray | None = None
    u_applied_v: np.ndarray | None = None
    q_in_cm3_s: np.ndarray | None = None
    outlet1_scale: np.ndarray | None = None
    internals: dict[str, np.ndarray] = field(default_factory=dict)
    #: twotank_msgs.Metrics of the run (None: not computed); a batch: one per variant, or None
    metrics: Any = None
    #: a batch's per-variant figures, column → (B,) float64 (None for a single run)
    columns: dict[str, np.ndarray] | None = None
    n_variants: int | None = None  #: B for a batch, None for a single run
    wall_s: float = 0.0  #: wall-clock time of the loop (or of the run), s
    status: str = ""  #: how a ``twotank run`` ended ("completed", "aborted: ..."); "" in process
    complete_span: int | None = None  #: samples k = 0.. captured with levels k, k+1 and reference k
    rig: str = ""  #: the rig it ran on (``twotank run``: the deploy's; ``twotank simulate``: the law's name)
    ts_s: float = 0.0  #: the sample period Ts, s (0: not known)
    source: str = ""  #: where it was read from (a file), for messages; "" when produced in process

    # -- what it holds ----------------------------------------------------------------------------

    @property
    def n_samples(self) -> int:
        """N: the number of inputs (the levels have N+1 samples)."""
        if self.t_s is not None:
            return len(self.t_s) - 1
        return len(self.u_applied_v) if self.u_applied_v is not None else 0

    def keys(self) -> list[str]:
        """The array fields present, in file order (internals as ``internal.<name>``)."""
        return [f for f in FIELDS if getattr(self, f) is not None] + [INTERNAL + k for k in self.internals]

    def __contains__(self, name: str) -> bool:
        return name in self.keys()

    def __getitem__(self, name: str) -> np.ndarray:
        """A field by its name (``internal.<name>`` for an internal); KeyError naming the fields
        present for one it does not have."""
        if name.startswith(INTERNAL) and name[len(INTERNAL):] in self.internals:
            return self.internals[name[len(INTERNAL):]]
        v = getattr(self, name, None) if name in FIELDS else None
        if v is None:
            raise KeyError(f"{name!r}: not in this result (it has: {', '.join(self.keys())})")
        return v

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    def to_dict(self) -> dict[str, np.ndarray]:
        """Every array present, by field name (internals as ``internal.<name>``)."""
        return {k: self[k] for k in self.keys()}

    # -- the figures a summary reports ------------------------------------------------------------

    def _final(self, name: str):
        a = getattr(self, name)
        if a is not None:
            return a[-1] if self.n_variants is None else np.asarray(a[-1])
        if self.columns is not None and f"final_{name}" in self.columns:
            return self.columns[f"final_{name}"]
        raise KeyError(f"final_{name}: this result has neither {name} nor a final_{name} column")

    @property
    def final_h1_cm(self):
        """h1 as read at t_N, cm (float; a batch: (B,))."""
        return self._final("h1_cm")

    @property
    def final_h2_cm(self):
        """h2 as read at t_N, cm (float; a batch: (B,))."""
        return self._final("h2_cm")

    @property
    def final_h1_true_cm(self):
        """The true h1 at t_N, cm, where known (float; a batch: (B,))."""
        return self._final("h1_true_cm")

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second of the loop."""
        return self.n_samples * self.ts_s / self.wall_s if self.wall_s > 0 else math.inf

    def label(self) -> str:
        """Where it came from and its rig, for messages."""
        what = self.source or self.scenario or "a run"
        return f"{what} (rig {self.rig})" if self.rig else what

    # -- a batch's variants ------------------------------------------------------------------------

    def variant(self, i: int) -> "Result":
        """Variant ``i`` of a batch as a single run (its metrics when the batch has them; wall_s
        is the whole batch's). ValueError for a single run or a batch without a trace."""
        if self.n_variants is None:
            raise ValueError("Result.variant: a single run has no variants")
        if self.h1_cm is None:
            raise ValueError("Result.variant needs a batch run with trace=True")
        if not -self.n_variants <= i < self.n_variants:
            raise IndexError(f"Result.variant: variant {i} of a batch of {self.n_variants}")

        def col(a):
            return None if a is None else (a[:, i].copy() if a.ndim == 2 else a)

        one = Result(self.scenario, self.law, **{f: col(getattr(self, f)) for f in FIELDS},
                     internals={k: col(v) for k, v in self.internals.items()}, wall_s=self.wall_s,
                     rig=self.rig, ts_s=self.ts_s, source=self.source)
        if isinstance(self.metrics, list):
            one.metrics = self.metrics[i]
        return one

    # -- tables -----------------------------------------------------------------------------------

    def table(self) -> dict[str, np.ndarray]:
        """One column per field present (internals as ``internal.<name>``), one row per sample
        k = 0..N (an input field is NaN on row N: nothing is held over [t_N, t_N+1) in the run);
        a batch: rows variant-major with a ``variant`` column first, the shared fields repeated."""
        if self.t_s is None:
            raise ValueError("Result.table needs a trace (a batch run with trace=True)")
        n1 = self.n_samples + 1
        b = self.n_variants
        out: dict[str, np.ndarray] = {}
        if b is not None:
            out["variant"] = np.repeat(np.arange(b), n1)
        for name in self.keys():
            a = np.asarray(self[name])
            if a.shape[0] == n1 - 1:  # an input: NaN, held over no interval of the run at N
                a = np.concatenate([a.astype(np.float64), np.full((1,) + a.shape[1:], np.nan)])
            if b is not None:
                a = a.T.reshape(-1) if a.ndim == 2 else np.tile(a, b)
            out[name] = a
        return out

    def to_pandas(self):
        """:meth:`table` as a ``pandas.DataFrame`` (pandas is optional: ``pip install pandas``,
        or the ``pandas`` extra; ImportError saying so when it is missing)."""
        try:
            import pandas as pd  # lazy: pandas is an optional extra, needed here only
        except ImportError:
            raise ImportError("Result.to_pandas needs pandas, which twotank-lab does not require: "
                              "pip install pandas (or 'twotank-lab[pandas]'); Result.table() gives the "
                              "same columns as numpy arrays") from None
        return pd.DataFrame(self.table())

    # -- the file ---------------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the run as a compressed .npz (the module docstring gives its layout)."""
        return save_trace(path, self)


def from_bus(n: int, levels: dict, reference: dict, commands: dict, disturbance: dict, controller: dict) -> Result:
    """The trace of a run over the bus, k = 0..N (N = ``n``), from its messages by seq (each a dict
    seq → message of ``twotank_msgs``; a sample that did not come is NaN): t_s, h1_cm, h2_cm (the
    levels as published), r_cm, r_dot_cm_s, r_ddot_cm_s2 of samples 0..N; u_applied_v of k from
    levels k+1's ``u_applied`` (what the plant applied over the interval that ended there);
    u_cmd_v from ``commands`` (seq → the law's command, V); q_in_cm3_s, outlet1_scale from the
    disturbance of sample k; the law and its internals from ``controller``. No true levels: the bus
    carries the readings only. Shared by the launcher's trace and the archive read back."""
    def over(msgs: dict, attr: str, ks: range, shift: int = 0) -> np.ndarray:
        return np.array([getattr(msgs[k + shift], attr) if k + shift in msgs else np.nan for k in ks],
                        dtype=np.float64)

    samples, inputs = range(n + 1), range(n)
    first = controller[0] if 0 in controller else next(iter(controller.values()), None)
    names = list(first.internals) if first is not None else []
    return Result(
        law=first.law if first is not None else "", t_s=over(levels, "t", samples),
        seq=np.arange(n + 1, dtype=np.int64), h1_cm=over(levels, "h1", samples), h2_cm=over(levels, "h2", samples),
        r_cm=over(reference, "r", samples), r_dot_cm_s=over(reference, "r_dot", samples),
        r_ddot_cm_s2=over(reference, "r_ddot", samples),
        u_cmd_v=np.array([commands.get(k, np.nan) for k in inputs], dtype=np.float64),
        u_applied_v=over(levels, "u_applied", inputs, 1), q_in_cm3_s=over(disturbance, "q_in", inputs),
        outlet1_scale=over(disturbance, "outlet1_scale", inputs),
        internals={nm: np.array([controller[k].internals.get(nm, np.nan) if k in controller else np.nan
                                 for k in inputs], dtype=np.float64) for nm in names})


def save_trace(path: str | Path, res: Result) -> Path:
    """Write ``res`` (a single run) as a compressed .npz (see the module docstring); its path."""
    if res.n_variants is not None:
        raise ValueError("save_trace: a batch has no trace file; save res.variant(i)")
    p = Path(path)
    arrays: dict[str, Any] = res.to_dict()
    arrays.update(scenario=np.array(res.scenario), law=np.array(res.law), rig=np.array(res.rig),
                  ts_s=np.array(float(res.ts_s)), format=np.array(FORMAT))
    if res.status:
        arrays["status"] = np.array(res.status)
    if res.complete_span is not None:
        arrays["complete_span"] = np.array(res.complete_span)
    np.savez_compressed(p, **arrays)
    return p


def load_trace(path: str | Path) -> Result:
    """The run of an .npz written by :func:`save_trace` (or by the previous format: the module
    docstring says how its fields are read). ValueError naming the file if it is not a trace."""
    p = Path(path)
    try:
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"{p}: not a readable .npz trace ({e})") from None
    if "format" not in arrays:
        arrays = _previous_format(p, arrays)
    res = Result(scenario=str(arrays.pop("scenario", "")), law=str(arrays.pop("law", "")),
                 status=str(arrays.pop("status", "")), rig=str(arrays.pop("rig", p.stem)),
                 ts_s=float(arrays.pop("ts_s", 0.0)), source=str(p))
    span = arrays.pop("complete_span", None)
    res.complete_span = None if span is None else int(span)
    arrays.pop("format", None)
    for k, v in arrays.items():
        if k in FIELDS:
            setattr(res, k, v)
        elif k.startswith(INTERNAL):
            res.internals[k[len(INTERNAL):]] = v
    if res.t_s is None or res.h1_cm is None:
        raise ValueError(f"{p}: not a trace of a run (no t_s / h1_cm; it has: {', '.join(sorted(arrays))})")
    if not res.ts_s and len(res.t_s) > 1 and np.isfinite(res.t_s[1]):  # the previous format has no ts_s
        res.ts_s = float(res.t_s[1] - res.t_s[0])
    return res


def _previous_format(p: Path, a: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The arrays of a file of the previous layout under this layout's names: t, h1, h2, r as
    t_s, h1_cm, h2_cm, r_cm; u as u_cmd_v with u_applied as u_applied_v (``twotank simulate``),
    or u as u_applied_v with u_cmd as u_cmd_v (``twotank run``)."""
    if "t" not in a or "h1" not in a:
        raise ValueError(f"{p}: not a trace of a run (no t_s / h1_cm; it has: {', '.join(sorted(a))})")
    if "u_applied" in a:
        u_cmd, u_app = a.pop("u", None), a.pop("u_applied")
        a.pop("u_cmd", None)
    elif "u_cmd" in a:
        u_app, u_cmd = a.pop("u", None), a.pop("u_cmd")
    else:
        raise ValueError(f"{p}: a trace of the previous format with u but neither u_applied nor u_cmd: "
                         "whether u is the command or the voltage applied cannot be told; run it again")
    out = {"t_s": a.pop("t"), "h1_cm": a.pop("h1"), "h2_cm": a.pop("h2"), "u_cmd_v": u_cmd, "u_applied_v": u_app}
    if "r" in a:
        out["r_cm"] = a.pop("r")
    out["seq"] = np.arange(len(out["t_s"]), dtype=np.int64)
    out.update(a)  # internal.*, scenario, law, status, complete_span
    return {k: v for k, v in out.items() if v is not None}


__all__ = ["FIELDS", "FORMAT", "INPUT_FIELDS", "Result", "SAMPLE_FIELDS", "SHARED", "from_bus", "load_trace",
           "save_trace"]
