"""``twotank operator --connect EP --rig R --config DEPLOY.toml``: the console of the person at the rig.

On the real rig the paper's disturbances are made by hand (water poured into tank 2, tank 1's
outlet closed). The console shows the scenario's disturbances with a countdown to each and its
instruction ("pour 250 cm³ into tank 2 over 5 s"), and the person marks when they really started
and ended with a key: ``s`` marks the start of the next disturbance not started yet, ``e`` the end
of the one in progress, ``q`` quits. Each mark is an :class:`twotank_msgs.messages.Event` on the
rig's own key ``twotank/<rig>/operator`` (so the lab router can grant the operator role exactly
that): kind ``operator.start`` / ``operator.end``, ``t``/``seq`` of the last sample the console had
seen, and in ``data`` the disturbance's ``index`` in the scenario, its ``scheduled_s`` start, the
``wall_time`` (Unix s) and the ``operator``'s name. The recorder, the launcher's trace and the
metrics read them from there.

Disturbances the rig applies itself — a valve or an auxiliary inflow driven by the rig bridge
(protocol v2 outputs, the rig file's ``outputs``) — are shown as "by the rig (OUTPUT)" and need
no marks: the console learns which from the bridge's ``serial.connected`` event (``data.outputs``,
the outputs applied on the board connected, comma-separated), and the bridge's ``output.on``/``output.off``
events say when they happened (shown in the marked columns).

``--script "start@150,end@155"`` makes the marks by itself when experiment time reaches each
offset (tests, rehearsals); ``--plain`` prints plain frames (pipes); the console ends after the
plant's ``run.end`` once nothing is left to mark, or on ``q``/Ctrl-C. It works over SSH and in
tmux (ANSI frames in the alternate screen; keys read in cbreak mode, restored on exit).
"""

from __future__ import annotations

import argparse
import os
import queue
import select
import signal
import sys
import termios
import threading
import time
import tty
from dataclasses import dataclass, field

from agents.apps.monitor import ALT_OFF, ALT_ON, HIDE, SHOW, write_frame
from agents.hardware.outputs import output_for
from agents.bus.deploy import load_deploy
from agents.bus.toolsession import add_session_args, open_tool_session, tool_zenoh
from agents.loop.scenario import load_scenario
from twotank_msgs import keys
from twotank_msgs.codec import BadMessage, Decoder, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Event

MARKS = ("start", "end")


def instruction(ev) -> str:
    """What the person at the rig does for a scenario disturbance (its ``instruction`` if it has one)."""
    given = getattr(ev, "instruction", "")
    if given:
        return given
    dur = ev.t_end_s - ev.t_start_s
    if type(ev).__name__ == "Inflow":
        vol = ev.q_cm3_s * dur
        return (f"pour {vol:.0f} cm³ into tank 2 over {dur:g} s" if vol >= 0 else
                f"draw {-vol:.0f} cm³ out of tank 2 over {dur:g} s")
    if ev.scale == 0.0:
        return f"close tank 1's outlet for {dur:g} s"
    return f"set tank 1's outlet to {ev.scale * 100:.0f} % of its area for {dur:g} s"


@dataclass
class Planned:
    """One disturbance of the scenario and what the person marked of it."""

    index: int
    kind: str
    start_s: float
    end_s: float
    what: str
    marked_start: float | None = None  # experiment time of the marks, s
    marked_end: float | None = None
    event: object = None  #: the scenario's disturbance
    by: str | None = None  #: the rig output that applies it (no marks then), None: the operator


@dataclass
class Console:
    """The console's state: the plan, the latest sample, the marks made (pure: no I/O)."""

    rig: str
    operator: str
    plan: list[Planned]
    t: float | None = None
    seq: int = 0
    h1: float | None = None
    ended: bool = False
    log: list[str] = field(default_factory=list)

    def on_levels(self, lv) -> None:
        if self.t is None or lv.seq >= self.seq:
            self.t, self.seq, self.h1 = lv.t, lv.seq, lv.h1

    def on_rig(self, ev: Event) -> None:
        """The bridge's ``serial.connected`` event: the outputs it applies decide which
        disturbances are the rig's (and which stay the operator's, e.g. on a protocol-1 board)."""
        outputs = ev.data.get("outputs")
        if ev.kind != "serial.connected" or not isinstance(outputs, str):
            return
        outputs = [o for o in outputs.split(",") if o]
        for p in self.plan:
            p.by = output_for(p.event, outputs) if p.event is not None else None

    def on_output(self, ev: Event) -> None:
        """The bridge's ``output.on`` / ``output.off``: when the rig really applied a disturbance
        (shown in the marked columns; ``data.index`` names it)."""
        i = ev.data.get("index")
        if ev.kind not in ("output.on", "output.off") or not isinstance(i, int) or not 0 <= i < len(self.plan):
            return
        p = self.plan[i]
        if ev.kind == "output.on":
            p.marked_start = ev.t
        else:
            p.marked_end = ev.t
        self.log = (self.log + [f"t {ev.t:8.1f}  {ev.source}: {ev.message}"])[-6:]

    def on_mark(self, ev: Event) -> None:
        """A mark seen on the bus (ours echoed, or another console's)."""
        i = ev.data.get("index")
        if not isinstance(i, int) or not 0 <= i < len(self.plan):
            return
        p = self.plan[i]
        if ev.kind == "operator.start":
            p.marked_start = ev.t
        elif ev.kind == "operator.end":
            p.marked_end = ev.t
        self.log = (self.log + [f"t {ev.t:8.1f}  {ev.source}: {ev.message}"])[-6:]

    def next_to(self, mark: str) -> Planned | None:
        """The disturbance a ``mark`` key press is about: the first not started (start), the first
        started and not ended (end)."""
        for p in self.plan:
            if p.by is not None:
                continue  # the rig applies it
            if mark == "start" and p.marked_start is None:
                return p
            if mark == "end" and p.marked_start is not None and p.marked_end is None:
                return p
        return None

    def mark(self, mark: str, wall_time: float) -> Event | None:
        """The event of a key press (None if there is nothing to mark or no sample seen yet)."""
        p = self.next_to(mark)
        if p is None or self.t is None:
            return None
        if mark == "start":
            p.marked_start = self.t
        else:
            p.marked_end = self.t
        sched = p.start_s if mark == "start" else p.end_s
        return Event(t=self.t, seq=self.seq, source=self.operator, kind=f"operator.{mark}",
                     message=f"disturbance {p.index} ({p.kind}, scheduled {sched:g} s) {mark}ed at t = {self.t:.1f} s "
                             f"({self.t - sched:+.1f} s)",
                     data={"index": p.index, "kind": p.kind, "scheduled_s": sched, "wall_time": wall_time,
                           "operator": self.operator})

    def done(self) -> bool:
        return self.ended and all(p.marked_end is not None or p.marked_start is None for p in self.plan)

    def frame(self) -> list[str]:
        now = f"t {self.t:8.1f} s  seq {self.seq}  h1 {self.h1:6.2f} cm" if self.t is not None else "waiting for the plant's samples"
        out = [f"twotank operator   rig {self.rig}   operator {self.operator}   {now}"
               f"{'   (run ended)' if self.ended else ''}", "",
               "  #  kind     scheduled        in        marked start  marked end  what to do"]
        for p in self.plan:
            if self.t is None:
                when = "-"
            elif self.t < p.start_s:
                when = f"{p.start_s - self.t:7.1f} s"
            elif self.t < p.end_s:
                when = "   NOW"
            else:
                when = "  past"
            ms = f"{p.marked_start:8.1f} s" if p.marked_start is not None else "       -  "
            me = f"{p.marked_end:8.1f} s" if p.marked_end is not None else "       -  "
            what = f"by the rig ({p.by}): {p.what}" if p.by else p.what
            out.append(f"  {p.index:<2d} {p.kind:<8s} {p.start_s:6.1f}-{p.end_s:<6.1f} s {when:>9s}   "
                       f"{ms}    {me}  {what}")
        nxt = self.next_to("end") or self.next_to("start")
        out += ["", f"  next: {'[e] end' if self.next_to('end') else '[s] start'} of #{nxt.index}: {nxt.what}"
                if nxt else "  nothing left to mark", "  keys: s start   e end   q quit", "", "  marks"]
        out += [f"    {ln}" for ln in self.log] or ["    -"]
        return out


def plan_of(scenario) -> list[Planned]:
    """The scenario's disturbances, in time order, as the console's plan."""
    evs = sorted(enumerate(scenario.disturbances), key=lambda ie: ie[1].t_start_s)
    return [Planned(i, type(ev).__name__.lower(), ev.t_start_s, ev.t_end_s, instruction(ev), event=ev)
            for i, ev in evs]


def parse_script(spec: str) -> list[tuple[float, str]]:
    """``"start@150,end@155.5"`` -> [(150.0, "start"), (155.5, "end")], sorted by time; ValueError
    naming the bad item."""
    out = []
    for item in filter(None, (s.strip() for s in spec.split(","))):
        mark, _, at = item.partition("@")
        try:
            t = float(at)
        except ValueError:
            t = float("nan")
        if mark not in MARKS or not t >= 0:
            raise ValueError(f"--script item {item!r}: expected start@SECONDS or end@SECONDS")
        out.append((t, mark))
    return sorted(out)


class Keys:
    """Single key presses from a terminal in cbreak mode (restored by ``close``); none off a tty."""

    def __init__(self, stream=sys.stdin):
        self.fd = stream.fileno() if stream.isatty() else None
        self._old = None
        if self.fd is not None:
            self._old = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)

    def read(self, timeout_s: float) -> str:
        if self.fd is None:
            time.sleep(timeout_s)
            return ""
        r, _, _ = select.select([self.fd], [], [], timeout_s)
        return os.read(self.fd, 16).decode(errors="ignore") if r else ""

    def close(self) -> None:
        if self._old is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._old)


def scenario_of(args):
    """The rig's scenario from ``--config`` (with ``--set``) or ``--scenario``."""
    if args.config:
        loaded = load_deploy(args.config, args.overrides)
        if args.rig not in loaded.scenarios:
            raise ValueError(f"{args.config}: no rig {args.rig!r} (rigs: {', '.join(loaded.scenarios)})")
        return loaded.scenarios[args.rig]
    return load_scenario(args.scenario, args.overrides)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="twotank operator", description="The console of the person at the rig: "
                                "coming disturbances with a countdown and what to do, marks of when they really happened.")
    p.add_argument("--rig", required=True, help="the rig at which you stand")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", metavar="DEPLOY.toml", help="the run's deploy file (its rig's scenario)")
    src.add_argument("--scenario", metavar="NAME|FILE", help="the run's scenario")
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                   help="the same overrides as the run's")
    p.add_argument("--name", default=os.environ.get("USER", "operator"), help="your name, in every mark")
    p.add_argument("--script", default="", metavar="MARK@T,...", help="make these marks at these experiment times")
    p.add_argument("--plain", action="store_true", help="plain text frames (no ANSI)")
    p.add_argument("--rate-hz", type=float, default=4.0, help="redraws per second (default 4)")
    add_session_args(p, "operator")
    return p


def cli(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    try:
        keys.check_name("rig", args.rig)
        keys.check_name("operator", args.name)
        script = parse_script(args.script)
        scen = scenario_of(args)
    except Exception as e:  # ConfigError, ValueError: a bad option or file, named
        print(f"twotank operator: {e}", file=sys.stderr)
        return 2
    try:
        session = open_tool_session(tool_zenoh(args, args.connect_timeout_s), "operator")
    except Exception as e:
        print(f"twotank operator: cannot connect to {', '.join(args.connect)}: {e}", file=sys.stderr)
        return 1
    con = Console(args.rig, args.name, plan_of(scen))
    try:
        return _loop(session, con, script, args)
    finally:
        session.close()


def _loop(session, con: Console, script: list[tuple[float, str]], args) -> int:
    inbox: queue.Queue = queue.Queue(maxsize=10000)

    def cb(sample, _q=inbox):  # never blocks: a full inbox drops (the console redraws anyway)
        try:
            _q.put_nowait((str(sample.key_expr), bytes(sample.payload)))
        except queue.Full:
            pass

    subs = [session.declare_subscriber(keys.stream(con.rig, s), cb)
            for s in (Stream.LEVELS, Stream.EVENTS, Stream.OPERATOR)]
    pub = session.declare_publisher(keys.stream(con.rig, Stream.OPERATOR))
    dec = {Stream.LEVELS.value: Decoder(Stream.LEVELS), Stream.EVENTS.value: Decoder(Stream.EVENTS),
           Stream.OPERATOR.value: Decoder(Stream.OPERATOR)}
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    ansi = not args.plain and sys.stdout.isatty()
    kb = Keys() if ansi else None
    if ansi:
        sys.stdout.write(ALT_ON + HIDE)
    period, next_draw = 1.0 / args.rate_hz, 0.0
    try:
        while not stop.is_set() and not con.done():
            while True:
                try:
                    key, data = inbox.get_nowait()
                except queue.Empty:
                    break
                stream = key.rsplit("/", 1)[1]
                try:
                    msg = dec[stream].decode(data)
                except BadMessage:
                    continue
                if stream == Stream.LEVELS.value:
                    con.on_levels(msg)
                elif stream == Stream.OPERATOR.value:
                    con.on_mark(msg)
                elif msg.kind == "run.end":
                    con.ended = True
                elif msg.kind == "serial.connected":
                    con.on_rig(msg)
                elif msg.kind in ("output.on", "output.off"):
                    con.on_output(msg)
            presses = [m for t, m in script if con.t is not None and con.t >= t]
            script[:] = [(t, m) for t, m in script if not (con.t is not None and con.t >= t)]
            ch = kb.read(0.05) if kb else (time.sleep(0.05) or "")
            presses += [{"s": "start", "e": "end"}[c] for c in ch.lower() if c in "se"]
            if "q" in ch.lower():
                break
            for m in presses:
                ev = con.mark(m, time.time())
                if ev is not None:
                    pub.put(encode(ev))  # echoed to this session too: on_mark logs it
            if time.monotonic() >= next_draw:
                next_draw = time.monotonic() + period
                write_frame(con.frame(), ansi)
        if not ansi:
            print("\n".join(con.frame()), flush=True)
        return 0
    except BrokenPipeError:
        return 0
    finally:
        if kb:
            kb.close()
        if ansi:
            sys.stdout.write(SHOW + ALT_OFF)
            sys.stdout.flush()
        for s, h in old.items():
            signal.signal(s, h)
        for d in (*subs, pub):
            try:
                d.undeclare()
            except Exception:
                pass
