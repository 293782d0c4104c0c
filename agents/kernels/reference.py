"""Reference and disturbance kernel: the profile and the events of a scenario (their config
Structs), and r(t), ṙ(t), r̈(t) and the disturbances in force at time t.

Pure functions of time (s) and those structs; no I/O.
"""

from __future__ import annotations

import bisect
import math
from typing import Annotated, NamedTuple

import msgspec
from msgspec import Meta

from agents.core.config import MAX_PROFILE_POINTS

_Cfg = dict(frozen=True, forbid_unknown_fields=True)


class ReferenceProfile(msgspec.Struct, **_Cfg):
    """Piecewise-linear reference for h1: ``points`` = [[t_s, r_cm], ...], t increasing.

    Before the first point r holds the first level, after the last point the last level. r̈ is 0
    between corners (the corners' impulses are not fed to the laws).
    """

    points: list[tuple[float, Annotated[float, Meta(ge=0.0, le=30.0)]]]

    def __post_init__(self):
        if len(self.points) < 1:
            raise ValueError("reference.points needs at least one [t_s, r_cm] point")
        if len(self.points) > MAX_PROFILE_POINTS:
            raise ValueError(f"reference.points: {len(self.points):,} points: a profile holds at most "
                             f"{MAX_PROFILE_POINTS:,} (a point every 0.1 s of a 1000 s run)")
        ts = [p[0] for p in self.points]
        if any(not math.isfinite(t) for t in ts) or any(b <= a for a, b in zip(ts, ts[1:])):
            raise ValueError(f"reference.points times must be finite and strictly increasing, got {ts}")


class Inflow(msgspec.Struct, tag="inflow", tag_field="kind", **_Cfg):
    """Water poured into tank 2 at ``q_cm3_s`` cm³/s over [t_start_s, t_end_s)."""

    t_start_s: Annotated[float, Meta(ge=0.0)]
    t_end_s: Annotated[float, Meta(ge=0.0)]
    q_cm3_s: Annotated[float, Meta(ge=-1000.0, le=1000.0)]

    def __post_init__(self):
        _check_interval(self)


class Outlet(msgspec.Struct, tag="outlet", tag_field="kind", **_Cfg):
    """Tank 1's outlet area scaled by ``scale`` (0: closed) over [t_start_s, t_end_s)."""

    t_start_s: Annotated[float, Meta(ge=0.0)]
    t_end_s: Annotated[float, Meta(ge=0.0)]
    scale: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.0

    def __post_init__(self):
        _check_interval(self)


def _check_interval(ev):
    if not ev.t_end_s > ev.t_start_s:
        raise ValueError(f"disturbance {ev.__struct_config__.tag!r}: t_end_s ({ev.t_end_s}) must be after t_start_s ({ev.t_start_s})")


DisturbanceEvent = Inflow | Outlet



class Ref(NamedTuple):
    """Reference at one instant: r (cm), r_dot (cm/s), r_ddot (cm/s²)."""

    r: float
    r_dot: float
    r_ddot: float


class Dist(NamedTuple):
    """Disturbances over one sample interval: q_in (cm³/s into tank 2), outlet1_scale (factor)."""

    q_in: float
    outlet1_scale: float


class Plateau(NamedTuple):
    """A constant segment of the reference: level r_cm held over [t_start_s, t_end_s), reached by
    the ramp that began at t_ramp_s from level r_prev_cm."""

    r_cm: float
    r_prev_cm: float
    t_ramp_s: float
    t_start_s: float
    t_end_s: float


class ProfileTable(NamedTuple):
    ts: tuple[float, ...]
    rs: tuple[float, ...]


def table(profile: ReferenceProfile) -> ProfileTable:
    """The profile's corner points as tuples (what :func:`reference` reads)."""
    return ProfileTable(tuple(p[0] for p in profile.points), tuple(p[1] for p in profile.points))


def reference(t: float, tab: ProfileTable) -> Ref:
    """r, ṙ, r̈ of the piecewise-linear profile at time t (s). On a corner, the segment that starts
    there (ṙ is right-continuous)."""
    ts, rs = tab.ts, tab.rs
    i = bisect.bisect_right(ts, t)
    if i == 0:
        return Ref(rs[0], 0.0, 0.0)
    if i >= len(ts):
        return Ref(rs[-1], 0.0, 0.0)
    t0, t1, r0, r1 = ts[i - 1], ts[i], rs[i - 1], rs[i]
    slope = (r1 - r0) / (t1 - t0)
    return Ref(r0 + slope * (t - t0), slope, 0.0)


def disturbance(t: float, events) -> Dist:
    """Sum of the inflows and product of the outlet scales of the events active at t: [start, end)."""
    q, scale = 0.0, 1.0
    for ev in events:
        if ev.t_start_s <= t < ev.t_end_s:
            if type(ev) is Inflow:
                q += ev.q_cm3_s
            elif type(ev) is Outlet:
                scale *= ev.scale
    return Dist(q, scale)


def plateaus(profile: ReferenceProfile, duration_s: float) -> list[Plateau]:
    """The constant segments of the profile that begin within the run, the hold after the last
    point included. A plateau with no ramp before it has r_prev_cm = r_cm and t_ramp_s = t_start_s."""
    pts = list(profile.points)
    if pts[-1][0] < duration_s:
        pts.append((duration_s, pts[-1][1]))
    out: list[Plateau] = []
    prev_r, ramp_t = pts[0][1], pts[0][0]
    sloped = False  # was the previous segment part of a ramp?
    for (t0, r0), (t1, r1) in zip(pts, pts[1:]):
        if t0 >= duration_s:
            break
        if r1 != r0:
            if not sloped:  # a ramp of several sloped pieces starts at its first piece
                prev_r, ramp_t = r0, t0
            sloped = True
            continue
        sloped = False
        if out and out[-1].r_cm == r0 and out[-1].t_end_s == t0:
            out[-1] = out[-1]._replace(t_end_s=min(t1, duration_s))
        else:
            out.append(Plateau(r0, prev_r, ramp_t, t0, min(t1, duration_s)))
    return out
