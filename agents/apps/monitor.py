"""``twotank monitor --connect ENDPOINT [--rig R] [--credentials FILE] [--ca FILE]``: a read-only
terminal dashboard of a running lab, usable over SSH.

It shows, per rig: which agents are alive (liveliness, with history: agents already up are listed
at once) and since when, when each was last heard from; every stream's sample count, last sequence
number, experiment time and age; the levels, the reference, the pump voltage, the controller's law,
the current metrics; the last events; and the counts that matter — samples lost (gaps in the
``levels`` sequence), undecodable messages, warnings and errors, safety actions, dashboard drops.

**Read-only by construction.** The monitor's session declares only one subscriber (``twotank/<rig>/*``)
and one liveliness subscriber (``twotank/<rig>/alive/*``). It declares no publisher, no queryable,
no liveliness token, and never calls put, delete or get: :class:`Tap` is the only holder of the
session and exposes nothing else. On the lab router the ``monitor`` role is denied every write as
well (deploy/zenoh/router-lab.json5), so even a modified monitor could not command anything.

**Never blocks the bus.** The Zenoh callbacks only append ``(key, bytes, wall time)`` to a bounded
queue (a full queue drops and counts); the UI thread drains it, decodes, and redraws at ``--rate-hz``
(4 Hz by default) without flicker: alternate screen, cursor home, every line rewritten and cleared to
its end, the rest of the screen cleared, lines cut to the terminal width (no wrapping). ``--plain``
prints frames as plain text (for pipes and logs); ``--once`` collects for ``--wait-s`` seconds,
prints one plain frame and exits (tests, scripts).
"""

from __future__ import annotations

import argparse
import collections
import queue
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import zenoh

from agents.bus.toolsession import add_session_args, open_tool_session, tool_zenoh
from twotank_msgs import keys
from twotank_msgs.codec import BadMessage, Decoder
from twotank_msgs.keys import Stream

#: Which agent kind publishes which stream (to tell when an agent was last heard from).
PUBLISHER_OF = {Stream.LEVELS: ("plant", "rig"), Stream.PUMP: ("controller",), Stream.CONTROLLER: ("controller",),
                Stream.REFERENCE: ("scheduler",), Stream.DISTURBANCE: ("scheduler",), Stream.METRICS: ("metrics",)}
SAFETY_KINDS = ("safety.", "watchdog.", "interlock.")
REF_WINDOW = 4096  #: references kept per rig (by seq), for r at the levels' sample


class Tap:
    """The monitor's only access to the bus: a subscriber and a liveliness subscriber, nothing else.

    Callbacks hand ``(kind, key, payload bytes, wall time)`` to a bounded queue and return.
    """

    def __init__(self, session, rig: str, maxsize: int = 20000):
        put_kind = zenoh.SampleKind.PUT
        self._session = session
        self.queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self.dropped = 0
        q, tap = self.queue, self

        def hand_off(item):
            try:
                q.put_nowait(item)
            except queue.Full:
                tap.dropped += 1

        self._sub = session.declare_subscriber(
            keys.everything(rig), lambda s: hand_off(("data", str(s.key_expr), s.payload.to_bytes(), time.time())))
        self._live = session.liveliness().declare_subscriber(
            keys.alive_all(rig),
            lambda s: hand_off(("alive", str(s.key_expr), s.kind == put_kind, time.time())), history=True)

    def close(self) -> None:
        for d in (self._sub, self._live):
            try:
                d.undeclare()
            except Exception:
                pass
        self._session.close()


@dataclass
class StreamState:
    count: int = 0
    last: object = None
    wall: float = 0.0


@dataclass
class AgentState:
    alive: bool
    since: float
    heard: float = 0.0


@dataclass
class RigState:
    """What the dashboard knows of one rig (updated by the UI thread only)."""

    streams: dict = field(default_factory=dict)  # Stream -> StreamState
    agents: dict = field(default_factory=dict)  # name -> AgentState
    events: collections.deque = field(default_factory=lambda: collections.deque(maxlen=8))
    last_seq: int | None = None
    lost: int = 0  # levels samples missing (seq gaps)
    stale: int = 0  # levels samples out of order or repeated
    bad: int = 0  # undecodable messages
    warnings: int = 0
    errors: int = 0
    safety: int = 0
    #: references by seq (and the controller's messages, which carry reference k at sample k): the
    #: scheduler publishes a window ahead, the dashboard shows r at the levels' seq
    refs: collections.OrderedDict = field(default_factory=collections.OrderedDict)

    def reference_at(self, seq: int):
        """The reference of sample ``seq`` (the latest one at or before it), or None."""
        if seq in self.refs:
            return self.refs[seq]
        best = None
        for k, v in self.refs.items():
            if k <= seq and (best is None or k > best.seq):
                best = v
        return best


class Dashboard:
    """Decoded state of every rig seen, fed from a Tap's queue; renders text frames."""

    def __init__(self, endpoint: str, rig: str):
        self.endpoint, self.rig = endpoint, rig
        self.rigs: dict[str, RigState] = {}
        self.decoders = {s: Decoder(s) for s in Stream}
        self.started = time.time()

    def _rig(self, name: str) -> RigState:
        return self.rigs.setdefault(name, RigState())

    def ingest(self, item) -> None:
        """Apply one queued item (UI thread)."""
        kind, key, payload, wall = item
        try:
            rig, what, agent = keys.parse(key)
        except ValueError:
            return
        r = self._rig(rig)
        if kind == "alive":
            r.agents[agent] = AgentState(alive=payload, since=wall, heard=r.agents.get(agent, AgentState(True, wall)).heard)
            return
        st = Stream(what)
        try:
            msg = self.decoders[st].decode(payload)
        except BadMessage:
            r.bad += 1
            return
        s = r.streams.setdefault(st, StreamState())
        s.count, s.last, s.wall = s.count + 1, msg, wall
        for name, a in r.agents.items():
            if any(name.startswith(k) for k in PUBLISHER_OF.get(st, ())) or getattr(msg, "source", None) == name:
                a.heard = wall
        if st is Stream.LEVELS:
            if r.last_seq is not None:
                if msg.seq > r.last_seq + 1:
                    r.lost += msg.seq - r.last_seq - 1
                elif msg.seq <= r.last_seq and msg.seq != 0:  # 0: a new run starts
                    r.stale += 1
            r.last_seq = msg.seq
        elif st is Stream.REFERENCE or (st is Stream.CONTROLLER and msg.r is not None):
            # The controller's message of sample k carries reference k: r at the plant's time for
            # a monitor that joined after the scheduler published the window in force.
            if st is Stream.REFERENCE or msg.seq not in r.refs:
                r.refs[msg.seq] = msg
            while len(r.refs) > REF_WINDOW:
                r.refs.popitem(last=False)
        elif st in (Stream.EVENTS, Stream.OPERATOR):  # the operator's marks are events of the rig too
            r.events.append(msg)
            r.warnings += msg.severity == "warning"
            r.errors += msg.severity == "error"
            r.safety += msg.kind.startswith(SAFETY_KINDS)

    def frame(self, now: float, dropped: int = 0) -> list[str]:
        """The dashboard as lines of text (no ANSI)."""
        out = [f"twotank monitor   rig {self.rig}   via {self.endpoint}   {time.strftime('%H:%M:%S', time.localtime(now))}"
               f"   (read-only; Ctrl-C quits)"]
        if not self.rigs:
            out.append("")
            out.append(f"  nothing seen yet ({now - self.started:.0f} s): no agent alive, no sample")
        for name in sorted(self.rigs):
            r = self.rigs[name]
            out.append("")
            out.append(f"== rig {name} " + "=" * 60)
            out.append(f"  {'agent':<16}{'state':<7}{'since':>9}{'last heard':>12}")
            for a_name in sorted(r.agents):
                a = r.agents[a_name]
                heard = f"{now - a.heard:9.1f} s" if a.heard else "        -  "
                out.append(f"  {a_name:<16}{'up' if a.alive else 'GONE':<7}{now - a.since:7.1f} s{heard:>12}")
            out.append(f"  {'stream':<16}{'count':>8}{'seq':>9}{'t [s]':>10}{'age [s]':>9}")
            for st in Stream:
                s = r.streams.get(st)
                if s is None:
                    out.append(f"  {st.value:<16}{'-':>8}")
                    continue
                out.append(f"  {st.value:<16}{s.count:>8}{s.last.seq:>9}{s.last.t:>10.1f}{now - s.wall:>9.1f}")
            lv, pump, ctl, met = (getattr(r.streams.get(x), "last", None) for x in
                                  (Stream.LEVELS, Stream.PUMP, Stream.CONTROLLER, Stream.METRICS))
            # r at the levels' sample, not the scheduler's newest (it publishes a window ahead)
            ref = r.reference_at(lv.seq) if lv is not None else getattr(r.streams.get(Stream.REFERENCE), "last", None)
            line = "  levels   "
            line += (f"h1 {lv.h1:6.2f} cm  h2 {lv.h2:6.2f} cm  applied {lv.u_applied:5.2f} V"
                     f"{'  OVERFLOW' if lv.overflow else ''}") if lv else "-"
            out.append(line)
            err_now = (f"error {abs(lv.h1 - ref.r) / ref.r * 100:.2f} % (eq. 47)"
                       if lv is not None and ref is not None and ref.r > 0 else "")
            out.append("  control  " + "   ".join(filter(None, [
                f"r {ref.r:6.2f} cm (t {ref.t:.1f} s)" if ref else "r -", err_now,
                f"pump {pump.u:5.2f} V" + (f" ({pump.source})" if pump.source else "") if pump else "pump -",
                f"law {ctl.law}" if ctl else ""])))
            if met is not None:
                err = f"{met.error_pct:.2f} %" if met.error_pct is not None else "-"
                umax = f"{met.u_max_v:.2f} V" if met.u_max_v is not None else "-"
                out.append(f"  metrics  {'final' if met.final else 'running'}: error {err}  IAE {met.iae_cm_s:.1f} cm·s"
                           f"  ISE {met.ise_cm2_s:.1f} cm²·s  u_max {umax}  energy {met.energy_v2_s:.0f} V²·s")
            else:
                out.append("  metrics  none yet (the metrics agent publishes its figures periodically)")
            out.append(f"  counts   lost {r.lost}  stale {r.stale}  bad {r.bad}  warnings {r.warnings}"
                       f"  errors {r.errors}  safety {r.safety}  dashboard drops {dropped}")
            out.append("  events (last 8)")
            for ev in r.events:
                out.append(f"    t {ev.t:8.1f}  {ev.severity:<7} {ev.source:<12} {ev.kind}: {ev.message}")
        return out


ALT_ON, ALT_OFF, HIDE, SHOW, HOME, EOL, EOS = "\x1b[?1049h", "\x1b[?1049l", "\x1b[?25l", "\x1b[?25h", "\x1b[H", "\x1b[K", "\x1b[J"


def render_ansi(lines: list[str], width: int, height: int) -> str:
    """One flicker-free frame: cursor home, each line cut to ``width`` and cleared to its end, then
    the rest of the screen cleared (nothing is erased before it is redrawn)."""
    body = [ln[:width] + EOL for ln in lines[: max(1, height - 1)]]
    return HOME + "\n".join(body) + "\n" + EOS


def write_frame(lines: list[str], ansi: bool) -> None:
    """Show one frame on stdout: redrawn in place (ANSI, the terminal's size) or appended as plain
    text with a blank line after it."""
    if ansi:
        size = shutil.get_terminal_size((100, 40))
        sys.stdout.write(render_ansi(lines, size.columns, size.lines))
    else:
        sys.stdout.write("\n".join(lines) + "\n\n")
    sys.stdout.flush()


def open_tap(args) -> tuple[Tap, str]:
    """The monitor's session (client, explicit endpoint, scouting off, credentials/TLS) and Tap."""
    session = open_tool_session(tool_zenoh(args, args.connect_timeout_s), "monitor")
    return Tap(session, args.rig), ", ".join(args.connect)


def drain(tap: Tap, dash: Dashboard, budget: int = 100000) -> None:
    for _ in range(budget):
        try:
            item = tap.queue.get_nowait()
        except queue.Empty:
            return
        dash.ingest(item)


def cli(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="twotank monitor", description="Read-only terminal dashboard of a running lab.")
    add_session_args(p, "monitor")
    p.add_argument("--rig", default="*", help="rig to watch (default: every rig)")
    p.add_argument("--rate-hz", type=float, default=4.0, help="redraws per second (default 4)")
    p.add_argument("--plain", action="store_true", help="plain text frames, no ANSI (pipes, logs)")
    p.add_argument("--once", action="store_true", help="collect for --wait-s, print one plain frame, exit")
    p.add_argument("--wait-s", type=float, default=2.0, help="(--once) how long to collect first (default 2 s)")
    args = p.parse_args(argv)
    if args.rig != "*":
        try:
            keys.check_name("rig", args.rig)
        except ValueError as e:
            print(f"twotank monitor: {e}", file=sys.stderr)
            return 2
    if not 0.1 <= args.rate_hz <= 50:
        print(f"twotank monitor: --rate-hz {args.rate_hz} out of 0.1..50", file=sys.stderr)
        return 2
    try:
        tap, endpoint = open_tap(args)
    except Exception as e:  # ConfigError (credentials), ZError (refused, unreachable)
        print(f"twotank monitor: cannot connect to {', '.join(args.connect)}: {e}", file=sys.stderr)
        return 1
    dash = Dashboard(endpoint, args.rig)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    ansi = not (args.plain or args.once) and sys.stdout.isatty()
    try:
        if args.once:
            stop.wait(args.wait_s)
            drain(tap, dash)
            print("\n".join(dash.frame(time.time(), tap.dropped)), flush=True)
            return 0
        if ansi:
            sys.stdout.write(ALT_ON + HIDE)
        period = 1.0 / args.rate_hz
        next_t = time.monotonic()
        while not stop.is_set():
            drain(tap, dash)
            write_frame(dash.frame(time.time(), tap.dropped), ansi)
            next_t += period
            stop.wait(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 1.0:  # fell far behind (suspended): do not race to catch up
                next_t = time.monotonic()
        return 0
    except BrokenPipeError:  # `twotank monitor --plain | head`
        return 0
    finally:
        if ansi:
            sys.stdout.write(SHOW + ALT_OFF)
            sys.stdout.flush()
        for s, h in old.items():
            signal.signal(s, h)
        tap.close()
