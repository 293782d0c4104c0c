"""The law contract, run: what ``twotank law check FILE`` (and the lab service, on an uploaded file)
says of a law — each check with pass / fail and why.

:func:`check_law` takes a law file (``path[:attr]``) or a registered name; :func:`check_spec` a
loaded :class:`LawSpec`. Both return a :class:`LawReport`. The checks, in order (a check that
cannot run because an earlier one failed is reported as not run, and fails):

``imports``
    the file imports and is a law (:func:`agents.kernels.laws.load_file`: GAINS tagged with the
    law's name, prepare, init, step, INTERNALS, optionally bumpless).
``gains``
    the gains construct from their defaults, and a NaN in any float gain is refused (by the
    gains' ``check`` or by ``prepare``), so a bad ``--set`` never reaches the pump.
``prepare``
    ``prepare(defaults, model, Ts)`` runs on the paper-fit model at the period checked.
``floats``, ``arrays``
    the law runs :data:`STEPS` samples from ``init`` at every point of a grid — levels
    :data:`LEVELS_CM` for h1 and h2 (an empty tank's noisy reading, the floor, the brim), the
    references :data:`REFERENCES` (plateaus and ramps) — once on plain floats (a run), once on
    numpy arrays of every grid point at once (a batch), without raising.
``floats = arrays``
    both give the same u and the same state at every sample of every point (to
    :data:`SAME_REL` relative: numpy's and libm's powers may differ by an ulp).
``finite, clamped``
    u is finite and within the gains' [u_min_v, u_max_v] everywhere, on both paths.
``internals``
    step returns the INTERNALS names, no more, no less (the recorder plots them by name).
``deterministic``
    the float run, done again (every :data:`RERUN_EVERY`-th grid point), gives the same bits.
``state not mutated``
    step returns a new state and leaves the one it was given (and the prepared constants) as they
    were (``sigma += e`` on an array state would change the caller's copy).
``bumpless``
    where the law declares ``bumpless``: at every grid point and target voltage in
    :data:`BUMPLESS_TARGETS_V`, the first step from that state outputs the target clipped into
    the pump range (to :data:`BUMPLESS_TOL_V`).
``step time``
    the float step's 99th-percentile time over :data:`TIMING_STEPS` calls is at most
    ``realtime_share`` of Ts (default :data:`REALTIME_SHARE`): a slower law is refused for
    realtime, where a sample's answer must come well within its period.

Pure (numpy, the plant model's coefficients, the registry); the user's code runs in this process:
the lab service runs it in a child process with limits.
"""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import msgspec
import numpy as np

from agents.kernels.laws import LawFile, LawSpec, absolute, label, parse_ref, resolve
from agents.kernels.laws.base import error_line
from agents.kernels.plant.model import coefficients, preset

#: The levels of the grid, cm, for h1 and for h2: an empty tank's noisy reading, the floor, near
#: it, the operating range, the brim.
LEVELS_CM = (-0.05, 0.0, 0.05, 1.0, 4.0, 10.0, 16.0, 25.0, 30.0)
#: The references of the grid: (r cm, ṙ cm/s): plateaus and the paper's ramps, up and down.
REFERENCES = ((4.0, 0.0), (10.0, 0.12), (16.0, 0.0), (8.0, -0.16), (25.0, 0.0))
#: Samples run from init at each grid point (enough for an integrator or a filter to move).
STEPS = 12
#: What the levels do around each grid point over the steps, cm (a sensor's wobble; 0 every
#: other sample, so the exact floor is seen).
WOBBLE_CM = (0.0, 0.03, 0.0, -0.02)
#: Floats and arrays agree when |a − b| <= SAME_REL·max(1, |a|, |b|) (bits for + − × ÷ √).
SAME_REL = 1e-9
#: The determinism check runs the float path again on every RERUN_EVERY-th grid point.
RERUN_EVERY = 5
#: Bumpless targets, V (the last two beyond the pump: the first u is the limit).
BUMPLESS_TARGETS_V = (0.5, 3.0, 6.0, 9.0, 11.5, 50.0, -5.0)
BUMPLESS_TOL_V = 1e-6
#: The step's 99th-percentile time may take at most this share of Ts for realtime.
REALTIME_SHARE = 0.1
TIMING_STEPS = 2000
#: The model the law is prepared with (the paper-fit preset; the law's own model may differ).
MODEL = coefficients(preset("paper-fit"))


class Check(NamedTuple):
    """One check: its name, whether it passed, and why (the figure or the first failure)."""

    name: str
    passed: bool
    why: str


class LawReport(msgspec.Struct):
    """What the check says of a law: ``law`` its name ("" when it did not load), ``source`` the
    file (or the registered name) checked, ``ts_s`` the sample period (s) the step time was held
    against, ``checks`` in order."""

    source: str
    law: str
    ts_s: float
    checks: list[Check]

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c.passed for c in self.checks)

    def reasons(self) -> list[str]:
        """One line per failed check: ``name: why``."""
        return [f"{c.name}: {c.why}" for c in self.checks if not c.passed]

    def lines(self) -> list[str]:
        """The report as text: a heading, one line per check (PASS / FAIL), the verdict."""
        w = max((len(c.name) for c in self.checks), default=0)
        head = f"law {self.law or '?'} ({self.source}), checked at Ts = {self.ts_s:g} s"
        body = [f"  {'PASS' if c.passed else 'FAIL'}  {c.name:<{w}}  {c.why}" for c in self.checks]
        n_bad = sum(not c.passed for c in self.checks)
        tail = "PASS: every check passed" if self.passed else f"FAIL: {n_bad} of {len(self.checks)} checks failed"
        return [head, *body, tail]


# ---------------------------------------------------------------------------------------------
# What the law reads (the attributes of the bus messages it may use, and no more).


class _Levels:
    __slots__ = ("t", "seq", "h1", "h2")

    def __init__(self, t, seq, h1, h2):
        self.t, self.seq, self.h1, self.h2 = t, seq, h1, h2


class _Ref:
    __slots__ = ("t", "seq", "r", "r_dot", "r_ddot")

    def __init__(self, t, seq, r, r_dot):
        self.t, self.seq, self.r, self.r_dot, self.r_ddot = t, seq, r, r_dot, 0.0 * r_dot


class Grid:
    """The grid's B points (h1, h2 cm; r cm, ṙ cm/s as arrays of B) and their samples."""

    def __init__(self):
        pts = [(a, b, r, rd) for a in LEVELS_CM for b in LEVELS_CM for r, rd in REFERENCES]
        self.h1, self.h2, self.r, self.rd = (np.array(c, dtype=np.float64) for c in zip(*pts))
        self.b = len(pts)

    def where(self, i: int, k: int | None = None) -> str:
        """Point i (at step k) as a user reads it."""
        at = f"h1 = {self.h1[i]:g} cm, h2 = {self.h2[i]:g} cm, r = {self.r[i]:g} cm, ṙ = {self.rd[i]:g} cm/s"
        return at if k is None else f"{at} (sample {k} from init)"

    def sample(self, k: int, ts: float, i: int | None = None):
        """(levels, reference) of step k: point i on floats, or every point on arrays (i None)."""
        w = WOBBLE_CM[k % len(WOBBLE_CM)]
        t = k * ts
        if i is None:
            return (_Levels(t, k, self.h1 + w, self.h2 + w), _Ref(t, k, self.r + self.rd * t, self.rd.copy()))
        r, rd = float(self.r[i]), float(self.rd[i])
        return _Levels(t, k, float(self.h1[i]) + w, float(self.h2[i]) + w), _Ref(t, k, r + rd * t, rd)


# ---------------------------------------------------------------------------------------------
# State: its leaves, compared.


def leaves(x) -> list:
    """The numbers of a state (tuples, lists, dicts of floats or arrays), in order."""
    if isinstance(x, (tuple, list)):
        return [v for item in x for v in leaves(item)]
    if isinstance(x, dict):
        return [v for k in sorted(x, key=str) for v in leaves(x[k])]
    return [x]


def same_bits(a, b) -> bool:
    """a and b (states, P) equal bit for bit, NaN equal to NaN."""
    la, lb = leaves(a), leaves(b)
    if len(la) != len(lb):
        return False
    for x, y in zip(la, lb):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if np.shape(x) != np.shape(y) or not np.array_equal(x, y, equal_nan=True):
                return False
        elif not (x == y or (x != x and y != y)):
            return False
    return True


def _num(x) -> str:
    """A figure in a message: all its digits that matter ("nan", "5.000043515", "4.5")."""
    return f"{float(x):.10g}"


def _close(a: float, b: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= SAME_REL * max(1.0, abs(a), abs(b))


# ---------------------------------------------------------------------------------------------
# The runs over the grid.


class Run(NamedTuple):
    """One path's run over the grid: u (STEPS, B), each step's state leaves (floats: per point),
    internals keys seen, the first exception (or None) and the first mutation found (or "")."""

    u: np.ndarray
    states: list
    keys: set
    error: str
    mutated: str


class _Stepper:
    """step(smp, ref, state) -> (u, state, internals); when ``watch``, checks that the state given
    is left as it was (``mutated``: where it first was not; the run goes on)."""

    def __init__(self, spec: LawSpec, P, watch: bool):
        self.step, self.P, self.watch, self.mutated = spec.step, P, watch, ""
        self.at = ""

    def __call__(self, smp, ref, state):
        before = copy.deepcopy(state) if self.watch and not self.mutated else None
        out = self.step(smp, ref, state, self.P)
        if before is not None and not same_bits(before, state):
            self.mutated = f"step changed the state it was given, in place, at {self.at}"
        return out


def float_run(spec: LawSpec, P, grid: Grid, ts: float, watch: bool = True, every: int = 1) -> Run:
    """The law on plain floats, STEPS samples from init at each grid point (every ``every``-th)."""
    u = np.full((STEPS, grid.b), np.nan)
    states: list = [[None] * grid.b for _ in range(STEPS)]
    keys: set = set()
    step = _Stepper(spec, P, watch)
    for i in range(0, grid.b, every):
        k = 0
        try:
            smp, ref = grid.sample(0, ts, i)
            state = spec.init(P, smp)
            for k in range(STEPS):
                smp, ref = grid.sample(k, ts, i)
                step.at = grid.where(i, k)
                uk, state, internals = step(smp, ref, state)
                u[k, i] = float(uk)
                states[k][i] = copy.deepcopy(leaves(state))
                keys |= set(internals)
        except Exception as e:  # noqa: BLE001 (the user's code: whatever it raises is reported)
            return Run(u, states, keys, f"{error_line(e)} at {grid.where(i, k)}", step.mutated)
    return Run(u, states, keys, "", step.mutated)


def array_run(spec: LawSpec, P, grid: Grid, ts: float) -> Run:
    """The law on numpy arrays of every grid point at once, STEPS samples from init."""
    u = np.full((STEPS, grid.b), np.nan)
    states: list = []
    keys: set = set()
    step = _Stepper(spec, P, True)
    k = 0
    try:
        smp, ref = grid.sample(0, ts)
        state = spec.init(P, smp)
        for k in range(STEPS):
            smp, ref = grid.sample(k, ts)
            step.at = f"arrays of every grid point, sample {k} from init"
            uk, state, internals = step(smp, ref, state)
            u[k] = np.broadcast_to(np.asarray(uk, dtype=np.float64), (grid.b,))
            states.append([np.broadcast_to(np.asarray(v, dtype=np.float64), (grid.b,)).copy() for v in leaves(state)])
            keys |= set(internals)
    except Exception as e:  # noqa: BLE001 (the user's code)
        return Run(u, states, keys, f"{error_line(e)} (arrays of every grid point, sample {k} from init)", step.mutated)
    return Run(u, states, keys, "", step.mutated)


# ---------------------------------------------------------------------------------------------
# The checks.


def _gains(spec: LawSpec, model, ts: float) -> tuple[Check, Any]:
    """The gains' defaults, and NaN refused in each float gain (by the gains or by prepare)."""
    try:
        g = spec.gains()
    except Exception as e:  # noqa: BLE001
        return Check("gains", False, f"{spec.gains.__name__}() fails: {error_line(e)} (every gain needs a "
                                     f"default, and the defaults must pass its check)"), None
    floats = [f for f in spec.gains.__struct_fields__ if type(getattr(g, f)) is float]
    taken = []
    for f in floats:
        try:
            bad = msgspec.structs.replace(g, **{f: math.nan})
        except (ValueError, TypeError):
            continue
        try:
            spec.prepare(bad, model, ts)
        except (ValueError, TypeError):
            continue
        except Exception as e:  # noqa: BLE001
            return Check("gains", False, f"prepare with {f} = NaN raises {error_line(e)} (a bad gain must be a "
                                         f"ValueError naming it)"), g
        taken.append(f)
    if taken:
        return Check("gains", False, f"NaN accepted in {', '.join(taken)}: neither {spec.gains.__name__}.check nor "
                                     f"prepare refuses it (use agents.kernels.laws.base.finite / positive)"), g
    vals = ", ".join(f"{f}={getattr(g, f)!r}" for f in spec.gains.__struct_fields__)
    return Check("gains", True, f"defaults {vals}; NaN refused in each of the {len(floats)} float gains"), g


def _same(fl: Run, ar: Run, grid: Grid, n_state: int) -> Check:
    """Floats and arrays: the same u and state leaves at every sample of every point."""
    for k in range(STEPS):
        for i in range(grid.b):
            a, b = fl.u[k, i], ar.u[k, i]
            if not _close(a, b):
                return Check("floats = arrays", False, f"u = {_num(a)} V on floats, {_num(b)} V on arrays at {grid.where(i, k)} "
                                                       f"(use agents.core.numeric's clip, where, sqrt_floor: not math, "
                                                       f"min/max or if on a level)")
            fs, as_ = fl.states[k][i], ar.states[k]
            if len(fs) != len(as_):
                return Check("floats = arrays", False, f"the state has {len(fs)} numbers on floats, {len(as_)} on arrays")
            for j, (x, y) in enumerate(zip(fs, as_)):
                if not _close(float(x), float(y[i])):
                    return Check("floats = arrays", False, f"state[{j}] = {_num(x)} on floats, {_num(y[i])} on "
                                                           f"arrays at {grid.where(i, k)}")
    return Check("floats = arrays", True, f"u and the state ({n_state} number{'s' if n_state != 1 else ''}) agree at {STEPS} samples of each of "
                                          f"{grid.b} grid points")


def _bounded(fl: Run, ar: Run, grid: Grid, g) -> Check:
    lo, hi = float(g.u_min_v), float(g.u_max_v)
    for name, run in (("floats", fl), ("arrays", ar)):
        bad = ~np.isfinite(run.u) | (run.u < lo) | (run.u > hi)
        if bad.any():
            k, i = (int(x[0]) for x in np.nonzero(bad))
            return Check("finite, clamped", False, f"u = {_num(run.u[k, i])} V on {name} at {grid.where(i, k)} (must be finite, "
                                                   f"within [{lo:g}, {hi:g}] V)")
    return Check("finite, clamped", True, f"u finite and within [{lo:g}, {hi:g}] V at every sample "
                                          f"(u from {np.min(fl.u):.3g} to {np.max(fl.u):.3g} V)")


def _internals(spec: LawSpec, fl: Run, ar: Run) -> Check:
    want = set(spec.internals)
    for name, run in (("floats", fl), ("arrays", ar)):
        if run.keys != want:
            diff = [f"lack {', '.join(sorted(want - run.keys))}" if want - run.keys else "",
                    f"add {', '.join(sorted(run.keys - want))}" if run.keys - want else ""]
            return Check("internals", False, f"step's internals on {name} {' and '.join(d for d in diff if d)} "
                                             f"(INTERNALS: {', '.join(spec.internals) or 'none'})")
    return Check("internals", True, f"{', '.join(spec.internals) or 'none'}")


def _deterministic(spec: LawSpec, P, grid: Grid, ts: float, fl: Run) -> Check:
    again = float_run(spec, P, grid, ts, watch=False, every=RERUN_EVERY)
    pts = list(range(0, grid.b, RERUN_EVERY))
    for i in pts:
        for k in range(STEPS):
            a, b = again.u[k, i], fl.u[k, i]
            if again.error or not (a == b or (a != a and b != b)) or not same_bits(again.states[k][i], fl.states[k][i]):
                return Check("deterministic", False, f"a second run differs at {grid.where(i, k)} (no random numbers, "
                                                     f"clocks or module-level state in a law)")
    return Check("deterministic", True, f"a second float run of {len(pts)} grid points gives the same bits")


def _mutation(spec: LawSpec, P, P0, fl: Run, ar: Run) -> Check:
    if fl.mutated or ar.mutated:
        return Check("state not mutated", False, (fl.mutated or ar.mutated) + " (return a new state: "
                                                 "sigma = sigma + e, never sigma += e on an array)")
    if not same_bits(P0, P):
        return Check("state not mutated", False, "the prepared constants P changed during the steps (P is read only)")
    return Check("state not mutated", True, "step leaves the state it is given and P as they were")


def _bumpless(spec: LawSpec, P, grid: Grid, ts: float, g) -> Check:
    if spec.bumpless is None:
        return Check("bumpless", True, "not declared (a restarted controller starts from init)")
    lo, hi = float(g.u_min_v), float(g.u_max_v)
    worst = 0.0
    for i in range(grid.b):
        smp, ref = grid.sample(0, ts, i)
        if not (2.0 <= smp.h1 <= 28.0 and 1.0 <= smp.h2 <= 28.0):
            continue  # restarts happen where the law runs, not at a dry tank
        for target in BUMPLESS_TARGETS_V:
            want = min(max(target, lo), hi)
            try:
                u = float(spec.step(smp, ref, spec.bumpless(P, smp, ref, target), P)[0])
            except Exception as e:  # noqa: BLE001
                return Check("bumpless", False, f"raises {error_line(e)} for u_target = {target:g} V at {grid.where(i)}")
            if not abs(u - want) <= BUMPLESS_TOL_V:
                return Check("bumpless", False, f"first u = {_num(u)} V for u_target = {target:g} V (want {want:g} V) "
                                                f"at {grid.where(i)}")
            worst = max(worst, abs(u - want))
    return Check("bumpless", True, f"first u = the target (clipped to [{lo:g}, {hi:g}] V) within {worst:.1e} V")


def _timing(spec: LawSpec, P, ts: float, share: float) -> Check:
    """The float step's time, p99 over TIMING_STEPS calls at a held 10 cm plateau."""
    smp, ref = _Levels(0.0, 0, 10.0, 6.3), _Ref(0.0, 0, 10.0, 0.0)
    state = spec.init(P, smp)
    step, clock = spec.step, time.perf_counter_ns
    took = []
    for k in range(TIMING_STEPS):
        smp.t = ref.t = k * ts
        smp.seq = ref.seq = k
        t0 = clock()
        _, state, _ = step(smp, ref, state, P)
        took.append(clock() - t0)
        if k >= 100 and sum(took) > 5e8:  # 0.5 s of steps: plenty to say it is too slow
            break
    took.sort()
    p99 = took[min(len(took) - 1, int(0.99 * len(took)))] * 1e-9
    budget = share * ts
    why = (f"p99 {p99 * 1e3:.3g} ms, median {took[len(took) // 2] * 1e-6:.3g} ms per step over {len(took)} steps; "
           f"at most {budget * 1e3:.3g} ms ({share:.0%} of Ts = {ts:g} s) for realtime")
    return Check("step time", p99 <= budget, why if p99 <= budget else "too slow for realtime: " + why)


def check_spec(spec: LawSpec, *, ts_s: float = 0.1, realtime_share: float = REALTIME_SHARE, source: str = "") -> LawReport:
    """Run the contract (the module docstring) on the law ``spec`` at sample period ``ts_s`` (s)."""
    if not (math.isfinite(ts_s) and ts_s > 0.0) or not (0.0 < realtime_share <= 1.0):
        raise ValueError(f"check: ts_s must be > 0 s and realtime_share in (0, 1], got {ts_s!r}, {realtime_share!r}")
    rep = LawReport(source or spec.name, spec.name, float(ts_s), [Check("imports", True, _describe(spec))])
    with np.errstate(all="ignore"):  # a NaN or an overflow is reported by the checks, not warned about
        rep.checks += _contract(spec, float(ts_s), realtime_share)
    return rep


def _contract(spec: LawSpec, ts: float, share: float) -> list[Check]:
    gains, g = _gains(spec, MODEL, ts)
    out = [gains]
    if g is None:
        return out + [_not_run("prepare", "the gains do not construct")]
    try:
        P = spec.prepare(g, MODEL, ts)
    except Exception as e:  # noqa: BLE001
        return out + [Check("prepare", False, f"prepare(defaults, the paper-fit model, {ts:g} s) raises {error_line(e)}")]
    out.append(Check("prepare", True, f"prepared at Ts = {ts:g} s on the paper-fit model"))
    grid, P0 = Grid(), copy.deepcopy(P)
    fl, ar = float_run(spec, P, grid, ts), array_run(spec, P, grid, ts)
    out.append(Check("floats", not fl.error, fl.error and f"step raises {fl.error}" or
                     f"{STEPS} samples at each of {grid.b} grid points (levels {', '.join(map(format, LEVELS_CM))} cm)"))
    out.append(Check("arrays", not ar.error, ar.error and f"step raises {ar.error}" or
                     f"{STEPS} samples of {grid.b} points at once"))
    if fl.error or ar.error:
        why = "the law raised on the grid"
        return out + [_not_run(n, why) for n in ("floats = arrays", "finite, clamped", "internals", "deterministic",
                                                 "state not mutated", "bumpless", "step time")]
    n_state = len(fl.states[0][0]) if fl.states and fl.states[0][0] is not None else 0
    out += [_same(fl, ar, grid, n_state), _bounded(fl, ar, grid, g), _internals(spec, fl, ar),
            _deterministic(spec, P, grid, ts, fl), _mutation(spec, P, P0, fl, ar), _bumpless(spec, P, grid, ts, g)]
    out.append(_guarded("step time", lambda: _timing(spec, P, ts, share)))
    return out


def _guarded(name: str, fn: Callable[[], Check]) -> Check:
    try:
        return fn()
    except Exception as e:  # noqa: BLE001
        return Check(name, False, f"raises {error_line(e)}")


def _not_run(name: str, why: str) -> Check:
    return Check(name, False, f"not run: {why}")


def _describe(spec: LawSpec) -> str:
    return (f"law {spec.name!r}: gains {spec.gains.__name__}, internals {', '.join(spec.internals) or 'none'}, "
            f"bumpless {'declared' if spec.bumpless is not None else 'not declared'}")


def _source(path: Path) -> str:
    """Why a law file cannot be a Python module at all ("" if it can): missing, not UTF-8 text, or
    not Python (nothing of it is run to tell)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        return f"law file {path}: {e.strerror or e}"
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        return f"law file {path}: not UTF-8 text ({e.reason} at byte {e.start})"
    try:
        compile(text, str(path), "exec", dont_inherit=True)
    except SyntaxError as e:
        return f"law file {path}: not Python: {e.msg} (line {e.lineno})"
    except ValueError as e:  # a NUL byte in the source
        return f"law file {path}: not Python: {e}"
    return ""


def check_law(path: str | Path, attr: str = "", *, ts_s: float = 0.1, realtime_share: float = REALTIME_SHARE,
              base_dir: str | Path | None = None) -> LawReport:
    """The contract run on the law of file ``path`` (``attr``: the object in it; a ``path:attr``
    or a registered name is taken too), relative to ``base_dir`` (default: the working
    directory). A file that does not load is a report whose ``imports`` check failed, naming why:
    not UTF-8, not Python, it raises on import, or it is no law."""
    text = str(path)
    ref = parse_ref(f"{text}:{attr}" if attr else text)
    if isinstance(ref, LawFile):
        file = Path(absolute(ref, base_dir).file)
        why = _source(file) if file.is_file() else ""
        if why:
            return LawReport(text, "", float(ts_s), [Check("imports", False, why)])
    try:
        spec = resolve(ref, base_dir)
    except ValueError as e:  # LawFileError (a file that does not load), or an unknown registered name
        return LawReport(text, "", float(ts_s), [Check("imports", False, str(e))])
    return check_spec(spec, ts_s=ts_s, realtime_share=realtime_share, source=label(ref))


__all__ = ["BUMPLESS_TARGETS_V", "Check", "LEVELS_CM", "LawReport", "REALTIME_SHARE", "REFERENCES", "STEPS",
           "check_law", "check_spec"]
