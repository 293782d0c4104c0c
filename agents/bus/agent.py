"""The agent runtime: what every agent process shares (the guide: docs/agents.md).

An agent module declares itself once, ``AGENT = AgentKind(kind, ConfigStruct, body, ...)``
(:mod:`agents.bus.registry`); ``twotank agent KIND`` runs :func:`run_agent` with it, which
calls ``body(agent)`` with the session open. :class:`Agent` gives the body:

- ``agent.loaded`` / ``agent.entry.config`` / ``agent.scenario``: the deploy file, this agent's
  table (decoded by its kind's config Struct) and its rig's scenario;
- ``agent.session``: the Zenoh session (client around the router unless the deploy says peer);
- ``agent.publisher(Stream.X)``: a declared publisher on ``twotank/<rig>/<stream>`` (in a
  lock-step run, a per-sample stream's also feeds its batch key: :mod:`agents.bus.feed`);
- ``agent.subscribe(Stream.X)``: the samples go, as ``(tag, bytes)``, into ``agent.inbox``, a
  bounded queue that the body drains from its own thread. Subscriber callbacks never block and
  never decode: they only hand the bytes off (a full inbox drops and counts);
- ``agent.watch(other_agent)``: liveliness of another agent (history on), as ``("alive", name,
  bool)`` items in the inbox;
- declared handlers, the shell of an agent (what to do on which stream): ``agent.on(Stream.X,
  handler)`` (each sample decoded), ``agent.on_pair(Stream.LEVELS, Stream.REFERENCE, handler,
  wait_s=...)`` ("on levels k with reference k", :mod:`agents.core.pairing`),
  ``agent.on_alive(name, handler)``, ``agent.on_item(tag, handler)``, ``serve_params(...,
  on_set=handler)``; ``agent.serve()`` is the loop that hands each item to its handler;
- ``agent.params``: a :class:`ParamStore` answering ``twotank/<rig>/params/<agent>``;
- ``agent.event(kind, message, ...)``: an Event on ``twotank/<rig>/events``;
- ``agent.ready()``: declares the liveliness token ``twotank/<rig>/alive/<agent>`` — call it
  once every subscriber is declared, so whoever sees the token can rely on them;
- ``agent.stopping``: set by SIGINT/SIGTERM (the inbox is woken too); the body returns, the
  runtime undeclares everything, closes the session and exits 0.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import queue
import resource
import signal
import sys
import threading
import time
from typing import Any, Callable

import msgspec
import zenoh

from agents.core.config import ConfigError
from agents.core.pairing import LeadJoin
from agents.bus.deploy import AgentEntry, AgentLimits, Loaded, load_deploy
from agents.bus.events import EventLimiter
from agents.bus.feed import Feed, FeedPublisher
from agents.bus.lifecycle import LAUNCHER, OUTAGE_S, Outbox, RunWatch
from agents.bus.registry import AgentKind, lookup
from agents.bus.session import open_session
from agents.bus.toolsession import add_connect
from twotank_msgs import keys
from twotank_msgs.codec import BadMessage, BatchDecoder, Decoder, encode
from twotank_msgs.keys import SAMPLED, Stream
from twotank_msgs.messages import Event

#: Events of one kind an agent publishes at once, then a second (the rest are counted; see event()).
EVENT_BURST = 10
EVENT_RATE_PER_S = 1.0

LAB_PERIOD_S = 0.2  #: the runtime's lab thread: held events, the resend after an outage, the run's end, s

#: Inbox item tags the runtime itself produces.
ALIVE = "alive"  # ("alive", agent_name, is_alive)
WAKE = "wake"  # (WAKE, None, None): a stop request woke the body


def setup_logging(rig: str, name: str, level: str = "INFO") -> logging.Logger:
    """Log lines on stderr naming the rig and the agent: ``12:00:01.123 INFO nominal/plant: ...``."""
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    return logging.getLogger(f"{rig}/{name}")


class Inbox:
    """A bounded, non-blocking hand-off from Zenoh callbacks to the agent's thread.

    ``put`` never blocks (a full inbox drops the item and counts it in ``dropped``); ``get(timeout)``
    returns the next ``(tag, a, b)`` item or None on timeout.
    """

    def __init__(self, capacity: int = 100_000):
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.capacity = capacity
        self.dropped = 0

    def put(self, item: tuple) -> None:
        if self._q.qsize() >= self.capacity:
            self.dropped += 1
            return
        self._q.put(item)

    def get(self, timeout: float | None = None) -> tuple | None:
        try:
            return self._q.get(timeout=timeout) if timeout is None or timeout > 0 else self._q.get_nowait()
        except queue.Empty:
            return None

    def get_nowait(self) -> tuple | None:
        try:
            return self._q.get_nowait()
        except queue.Empty:
            return None

    def pending(self) -> int:
        """How many items are waiting (approximate while callbacks keep putting)."""
        return self._q.qsize()

    def wake(self) -> None:
        """Unblock a waiting ``get`` (used on stop requests)."""
        self._q.put((WAKE, None, None))


def drain_batched(polled: list[tuple[str, Any]], inbox: Inbox) -> int:
    """Move samples from the Zenoh FIFO subscribers ``polled`` ((tag, subscriber) pairs) into
    ``inbox``, only while it has room: what does not fit waits in the FIFO (which back-pressures)
    instead of being dropped by a full inbox (a lost levels would stall the metrics for good).
    Returns how many were moved."""
    moved = 0
    for tag, sub in polled:
        while inbox.pending() < inbox.capacity:
            smp = sub.try_recv()
            if smp is None:
                break
            inbox.put((tag, smp.payload.to_bytes(), None))
            moved += 1
    return moved


class ParamStore:
    """An agent's run-time parameters: a msgspec Struct, read and changed through the queryable.

    ``current`` is the Struct in force (read it from the agent's thread). A ``set`` from the
    queryable is validated at once — the changes merged into the latest offered values (so two
    sets before the next take() both hold) and converted
    into the Struct type, so unknown keys, wrong types and failed ``__post_init__`` checks are an
    error reply naming the key and the value, and nothing changes — then queued; the agent's
    thread picks it up with :meth:`take` at a sample boundary (so a change applies to whole
    samples) and the runtime publishes a ``param.set`` event.
    ``validate``: an optional extra check ``f(new_struct)`` raising ValueError.
    """

    def __init__(self, value: msgspec.Struct, validate: Callable[[Any], None] | None = None,
                 readonly: tuple[str, ...] = ()):
        self.current = value
        # The newest accepted Struct (current plus every queued change); offer() runs on a Zenoh
        # thread, so it is read and replaced under the lock.
        self._latest = value
        self._lock = threading.Lock()
        self._validate = validate
        self._readonly = set(readonly) | self._tag_fields(value)
        self._pending: queue.SimpleQueue = queue.SimpleQueue()

    @staticmethod
    def _tag_fields(value) -> set[str]:
        tf = getattr(type(value).__struct_config__, "tag_field", None)
        return {tf} if tf and getattr(type(value).__struct_config__, "tag", None) else set()

    def as_dict(self) -> dict[str, Any]:
        return msgspec.to_builtins(self.current)

    def check(self, changes: dict[str, Any]) -> msgspec.Struct:
        """The new Struct with ``changes`` applied to the latest offered values (the queued changes
        included); ValueError naming the bad key or value."""
        with self._lock:
            return self._check(self._latest, changes)

    def _check(self, latest: msgspec.Struct, changes: dict[str, Any]) -> msgspec.Struct:
        if not isinstance(changes, dict) or not changes:
            raise ValueError("a parameter set needs a non-empty JSON object {key: value}")
        base = msgspec.to_builtins(latest)
        for k in changes:
            if k in self._readonly:
                raise ValueError(f"parameter {k!r} cannot be changed at run time")
            if k not in base:
                raise ValueError(f"unknown parameter {k!r}; known: {', '.join(sorted(set(base) - self._readonly))}")
        try:
            new = msgspec.convert({**base, **changes}, type(self.current), strict=False)
        except msgspec.ValidationError as e:
            raise ValueError(f"bad value in {changes}: {e}") from None
        except (ValueError, TypeError) as e:
            raise ValueError(f"bad value in {changes}: {e}") from None
        if self._validate is not None:
            self._validate(new)
        return new

    def offer(self, changes: dict[str, Any]) -> msgspec.Struct:
        """Validate and queue a change (called from the queryable); returns the new Struct."""
        with self._lock:
            new = self._check(self._latest, changes)
            self._latest = new
            self._pending.put((new, dict(changes)))
        return new

    def take(self) -> tuple[msgspec.Struct, dict[str, Any]] | None:
        """The next queued (new params, changes) and make it current, or None. Agent thread only."""
        if self._pending.empty():  # the common case, once per sample: no exception raised and caught
            return None
        try:
            new, changes = self._pending.get_nowait()
        except queue.Empty:
            return None
        self.current = new
        return new, changes


class Agent:
    """One agent process's runtime state (see the module docstring)."""

    def __init__(self, kind: str, args: argparse.Namespace, loaded: Loaded, entry: AgentEntry,
                 role: str | None = None):
        self.kind, self.args, self.loaded, self.entry = kind, args, loaded, entry
        self.rig, self.name = entry.rig, entry.name
        self.config = entry.config
        self.deploy = loaded.deploy
        self.scenario = loaded.scenarios[entry.rig]
        self.log = setup_logging(self.rig, self.name, args.log_level)
        self.inbox = Inbox()
        self.stop_event = threading.Event()
        self.params: ParamStore | None = None
        self._on_set: Callable[[Any], Any] | None = None  # serve_params' on_set
        self._decls: list[Any] = []
        self._polled: list[tuple[str, Any]] = []
        self._pubs: dict[Stream, zenoh.Publisher] = {}
        self._token = None
        self._handlers: dict[str, Callable[..., Any]] = {}  # inbox tag -> handler(a, b)
        self._alive: dict[str | None, Callable[[str, bool], Any]] = {}  # agent name (None: any) -> handler
        self._joins: list[LeadJoin] = []  # on_pair's, answered by serve()
        self._handlers[ALIVE] = self._on_alive_item
        self.bad_messages = 0  #: undecodable samples the handlers of on() did not get
        mode = args.mode or self.deploy.zenoh.mode
        if self.deploy.mode == "lockstep":  # CPU placement serves the lock-step step's latency only
            role = role or (entry.spec.role if entry.spec is not None else None)
        else:
            role = None
        self.session = open_session(self.deploy.zenoh, mode=mode, connect=args.connect or None,
                                    listen=args.listen or None, kind=kind, name=self.name, role=role,
                                    zid=getattr(args, "zid", None))
        #: lock-step: the observers read the per-sample streams in batches (None: every sample alone)
        self.feed: Feed | None = None
        if self.deploy.observer_batch() > 1:
            self.feed = Feed(self.deploy.observer_batch(), self.deploy.lockstep.observer_flush_s, self.log)
        self._events = self.publisher(Stream.EVENTS)
        self.events = EventLimiter(EVENT_BURST, EVENT_RATE_PER_S)  #: per-kind rate limit and counts
        self._ev_lock = threading.Lock()
        self._closing = threading.Event()
        self._client = mode == "client"  # a client has a router whose link can go (a peer: no one link)
        self.outbox = Outbox()  #: events kept for a resend across a router outage (agents.bus.lifecycle)
        #: the run's supervisor (the launcher's token) and the router link; ``held``: started by the
        #: launcher (``--held-by``), this process exits when the run is over (else: the next run)
        self.held = bool(getattr(args, "held_by", None))
        self.run_watch = RunWatch(self.held, time.monotonic(),
                                  outage_s=max(OUTAGE_S, 2 * (self.deploy.stall_s or 0.0)),
                                  start_s=max(self.deploy.lockstep.start_timeout_s, 10.0))
        self.ended: str | None = None  #: why the run is over for this agent, when the launcher went
        self._follow_launcher(getattr(args, "held_by", None) or LAUNCHER)
        self._lab_thread = threading.Thread(target=self._lab_loop, name="lab", daemon=True)
        self._lab_thread.start()
        self.log.info("session open (%s mode, connect %s)", mode, args.connect or self.deploy.zenoh.connect)

    # -- properties ------------------------------------------------------------------------
    @property
    def stopping(self) -> bool:
        return self.stop_event.is_set()

    def stop(self) -> None:
        """Ask the body to return (what SIGINT/SIGTERM do)."""
        self.stop_event.set()
        self.inbox.wake()

    # -- declarations ----------------------------------------------------------------------
    def key(self, stream: Stream) -> str:
        return keys.stream(self.rig, stream)

    def publisher(self, stream: Stream, *, express: bool = False) -> zenoh.Publisher | FeedPublisher:
        """A publisher on this rig's ``stream`` (one per stream, reused): ``put(bytes)``. Congestion
        control: BLOCK in lockstep (a lock-step run must not lose a sample to a full queue), DROP in
        realtime (a BLOCK put on a full queue can stall the sender for seconds, and the plant's
        clock and the rig bridge must never wait for a slow subscriber). ``express``: send at
        once, without waiting to batch (for the messages on a step's critical path). In a
        lock-step run with :attr:`feed`, a per-sample stream's messages also go, batched, to its
        batch key (:class:`~agents.bus.feed.FeedPublisher`)."""
        pub = self._pubs.get(stream)
        if pub is None:
            spec = self.entry.spec
            if spec is not None and stream.value not in spec.streams():
                raise ValueError(f"agent kind {self.kind!r} publishes on {stream.value!r}, which its AgentKind does "
                                 f"not declare (publishes=...): twotank run's router would drop every message")
            cc = zenoh.CongestionControl.BLOCK if self.deploy.mode == "lockstep" else zenoh.CongestionControl.DROP
            pub = self.session.declare_publisher(self.key(stream), congestion_control=cc, express=express)
            if self.feed is not None and stream in SAMPLED:
                pub = self.feed.publisher(stream, pub, self.session.declare_publisher(
                    keys.batch(self.rig, stream), congestion_control=cc))
            self._pubs[stream] = pub
        return pub

    def batches(self, stream: Stream) -> bool:
        """Whether the observers of ``stream`` read it from its batch key in this run."""
        return self.feed is not None and stream in SAMPLED

    def subscribe(self, stream: Stream, tag: str | None = None, rig: str | None = None) -> None:
        """Subscribe to ``stream`` of ``rig`` (default: this rig): each sample goes into the inbox
        as ``(tag or stream.value, payload bytes, None)``. The callback only hands off."""
        tag = tag or stream.value
        put = self.inbox.put

        def on_sample(sample: zenoh.Sample, _tag=tag, _put=put):
            _put((_tag, sample.payload.to_bytes(), None))

        self._decls.append(self.session.declare_subscriber(keys.stream(rig or self.rig, stream), on_sample))

    def subscribe_batched(self, stream: Stream, tag: str | None = None, rig: str | None = None,
                          capacity: int = 200_000) -> None:
        """Like :meth:`subscribe`, for listeners off the critical path (metrics, recorder, scheduler):
        samples wait in a Zenoh FIFO channel (no Python work, no wake-up per sample) and
        :meth:`get` moves them into the inbox every ``poll_s``. Fewer context switches on a
        loaded machine leave the CPU to the plant and the controller. Where :meth:`batches`
        (lock-step), the stream's batch key: each inbox item is then a Batch's bytes."""
        key = (keys.batch if self.batches(stream) else keys.stream)(rig or self.rig, stream)
        sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self._decls.append(sub)
        self._polled.append((tag or stream.value, sub))

    def subscribe_ring(self, stream: Stream, capacity: int, tag: str | None = None, rig: str | None = None) -> None:
        """Like :meth:`subscribe_batched`, through a Zenoh ring channel of ``capacity`` samples:
        what arrives while it is full pushes out the oldest, in Zenoh's own threads, without the
        GIL. For a key a broken client may flood (the plant's ``pump`` in realtime): the flood
        costs this process at most ``capacity`` decodes per poll, and the link never stalls."""
        sub = self.session.declare_subscriber(keys.stream(rig or self.rig, stream), zenoh.handlers.RingChannel(capacity))
        self._decls.append(sub)
        self._polled.append((tag or stream.value, sub))

    def drain(self) -> int:
        """Move what the batched and ring subscribers hold into the inbox (as far as it has room);
        returns how many samples moved."""
        return drain_batched(self._polled, self.inbox)

    def get(self, timeout: float | None = 0.5, poll_s: float = 0.01) -> tuple | None:
        """The next inbox item (None after ``timeout``), draining the batched subscribers first."""
        if not self._polled:
            return self.inbox.get(timeout)
        deadline = time.monotonic() + (timeout or 0.0)
        while True:
            drain_batched(self._polled, self.inbox)
            item = self.inbox.get_nowait()
            if item is not None:
                return item
            rem = deadline - time.monotonic()
            if rem <= 0 or self.stopping:
                return None
            item = self.inbox.get(min(poll_s, rem))
            if item is not None:
                return item

    def watch(self, agent_name: str, rig: str | None = None) -> None:
        """Follow another agent's liveliness token: ``("alive", agent_name, True/False)`` items in
        the inbox, starting with the current state (history on)."""
        put = self.inbox.put

        def on_token(sample: zenoh.Sample, _n=agent_name, _put=put):
            _put((ALIVE, _n, sample.kind == zenoh.SampleKind.PUT))

        self._decls.append(self.session.liveliness().declare_subscriber(
            keys.alive(rig or self.rig, agent_name), on_token, history=True))

    def serve_params(self, value: msgspec.Struct, validate: Callable[[Any], None] | None = None,
                     readonly: tuple[str, ...] = (), on_set: Callable[[Any], Any] | None = None) -> ParamStore:
        """Declare ``twotank/<rig>/params/<agent>``: a query without payload gets the parameters
        as JSON; a query whose payload is a JSON object sets them (validated; an error reply
        names the bad key or value and nothing changes). ``on_set(new)``: on a parameter set,
        called by :meth:`take_params` at the sample boundary where it applies."""
        store = ParamStore(value, validate, readonly)
        self.params = store
        self._on_set = on_set
        key = keys.params(self.rig, self.name)
        log = self.log

        def on_query(query: zenoh.Query):
            try:
                payload = query.payload
                if payload is None or len(payload) == 0:
                    query.reply(key, json.dumps(store.as_dict()))
                    return
                try:
                    changes = json.loads(payload.to_bytes())
                except ValueError as e:
                    query.reply_err(f"parameter set: payload is not JSON ({e})")
                    return
                try:
                    new = store.offer(changes)
                except ValueError as e:
                    log.warning("parameter set refused: %s", e)
                    query.reply_err(str(e))
                    return
                log.info("parameter set accepted: %s", changes)
                query.reply(key, msgspec.json.encode(new))
            finally:
                query.drop()

        self._decls.append(self.session.declare_queryable(key, on_query))
        return store

    def take_params(self, seq: int = 0, t: float = 0.0) -> msgspec.Struct | None:
        """At a sample boundary: the new parameters if a set arrived (then ``on_set(new)`` of
        :meth:`serve_params` is called and the ``param.set`` event stamped with this sample
        published), else None."""
        if self.params is None:
            return None
        got = self.params.take()
        if got is None:
            return None
        new, changes = got
        data = {k: (v if isinstance(v, (int, float, str, bool)) else json.dumps(v)) for k, v in changes.items()}
        if self._on_set is not None:
            self._on_set(new)
        self.event("param.set", f"parameters changed from sample {seq}: {changes}", seq=seq, t=t, data=data)
        return new

    # -- declarative handlers (the shell of an agent: what to do on which stream) -------------
    def on(self, stream: Stream, handler: Callable[[Any], Any], *, batched: bool = False, rig: str | None = None,
           on_bad: Callable[[BadMessage], Any] | None = None, check: Callable[[Any], str | None] | None = None,
           ring: int | None = None) -> None:
        """On each sample of ``stream`` (of ``rig``, default this one): ``handler(msg)``, decoded,
        called from :meth:`serve` on the agent's thread (the Zenoh callback only hands the bytes
        off). ``batched``: through :meth:`subscribe_batched` (listeners off the critical path: in a
        lock-step run, a per-sample stream's batches, each message handed to ``handler`` in turn);
        ``ring``: through :meth:`subscribe_ring` of that capacity (a key a client may flood).
        A sample that does not decode goes to ``on_bad(error)``, by default an event
        ``<kind>.bad_message`` (warning); it is counted in ``bad_messages`` and never raises.
        ``check(msg)``: a further test of a decoded sample, returning why it is bad (it then goes
        to ``on_bad`` as a BadMessage) or None."""
        tag = stream.value if rig is None else f"{rig}/{stream.value}"
        if ring is not None:
            self.subscribe_ring(stream, ring, tag=tag, rig=rig)
        else:
            (self.subscribe_batched if batched else self.subscribe)(stream, tag=tag, rig=rig)
        dec = Decoder(stream)

        def bad(e: BadMessage) -> Any:
            self.bad_messages += 1
            return on_bad(e) if on_bad is not None else self.event(f"{self.kind}.bad_message", str(e),
                                                                   severity="warning")

        def on_bytes(data: bytes, _b, _dec=dec.decode, _h=handler) -> Any:
            try:
                msg = _dec(data)
            except BadMessage as e:
                return bad(e)
            if check is not None and (why := check(msg)) is not None:
                return bad(BadMessage(stream.value, why, len(data)))
            return _h(msg)

        if batched and ring is None and self.batches(stream):  # a Batch: each of its messages in turn
            bdec = BatchDecoder(stream)

            def on_batch(data: bytes, _b, _dec=bdec.decode, _one=on_bytes) -> Any:
                try:
                    items = _dec(data)
                except BadMessage as e:
                    return bad(e)
                for item in items:
                    _one(item, None)

            self._handlers[tag] = on_batch
        else:
            self._handlers[tag] = on_bytes

    def on_pair(self, lead: Stream, others: Stream | tuple[Stream, ...], handler: Callable[..., Any], *,
                wait_s: float, on_missing: Callable[[Any, tuple], tuple | None] | None = None,
                batched: bool = False, check: Callable[[Any], str | None] | None = None) -> LeadJoin:
        """On each sample k of ``lead`` with sample k of each of ``others``: ``handler(lead_k,
        *others_k)``, in the lead's order ("on levels k with reference k"). The others may come
        first (kept by seq); a lead waits at most ``wait_s`` (s) for them, then goes to
        ``on_missing(lead_k, found)`` (found: the others' samples, None where missing), which
        returns the samples to use instead or None (skip it). ``check(lead)``: why a lead sample
        is bad (it is then counted and reported as an undecodable one, and never waited for), or
        None. Subscribes with :meth:`on`;
        :meth:`serve` answers the leads and wakes up when a wait is over. Returns the
        :class:`~agents.core.pairing.LeadJoin`."""
        others = (others,) if isinstance(others, Stream) else tuple(others)
        join = LeadJoin([s.value for s in others], handler, wait_s, on_missing)
        self.on(lead, join.lead, batched=batched, check=check)
        for s in others:
            self.on(s, join.adder(s.value), batched=batched)
        self._joins.append(join)
        return join

    def on_item(self, tag: str, handler: Callable[..., Any]) -> None:
        """``handler(a, b, ...)`` for the inbox items ``(tag, a, b, ...)`` the agent puts there
        itself (e.g. the rig bridge's serial thread, the recorder's callbacks)."""
        self._handlers[tag] = handler

    def on_alive(self, name: str | None, handler: Callable[[str, bool], Any], rig: str | None = None) -> None:
        """Follow agent ``name``'s liveliness (:meth:`watch`): ``handler(name, up)`` on each change.
        ``name`` None: the handler of every watched agent that has none of its own (watch them
        with :meth:`watch`)."""
        if name is not None:
            self.watch(name, rig)
        self._alive[name] = handler

    def dispatch(self, item: tuple | None) -> Any:
        """Hand one inbox item ``(tag, a, b, ...)`` to its handler, ``handler(a, b, ...)`` (None, a
        wake-up or an unhandled tag: nothing); returns what the handler returned."""
        if item is None:
            return None
        h = self._handlers.get(item[0])
        if h is None:
            return None
        return h(item[1], item[2]) if len(item) == 3 else h(*item[1:])

    def _on_alive_item(self, name: str, up: bool) -> Any:
        h = self._alive.get(name) or self._alive.get(None)
        return h(name, up) if h is not None else None

    def serve(self, timeout: float = 0.5, idle: Callable[[], Any] | None = None,
              until: Callable[[], bool] | None = None) -> None:
        """The agent's loop: every inbox item to its handler, until stopped (or ``until()`` is
        true, checked after each item); then the pairs of :meth:`on_pair` that are complete (or
        whose wait is over) to theirs; ``idle()`` after each item and each ``timeout`` (s)
        without one (deadlines, periodic work)."""
        get, dispatch = self.get, self.dispatch
        joins = tuple(self._joins)
        if len(joins) == 1:  # the controller's case, on the critical path: no loop over joins
            join = joins[0]
            wait, flush = join.wait, join.flush
            while not self.stopping and not (until is not None and until()):
                dispatch(get(wait(timeout)))
                flush()
                if idle is not None:
                    idle()
            return
        while not self.stopping and not (until is not None and until()):
            dispatch(get(min(timeout, *[j.wait(timeout) for j in joins]) if joins else timeout))
            for j in joins:
                j.flush()
            if idle is not None:
                idle()

    def ready(self) -> None:
        """Declare the liveliness token (after every subscriber and queryable).

        Also freezes the objects made so far (imports, config, session: ~63k) out of the garbage
        collector: a full collection over them takes ~10 ms (a third of the 100 Hz watchdog, 30x a
        lock-step step); afterwards collections only walk what the loop allocates."""
        if self._token is None:
            gc.collect()
            gc.freeze()
            self._token = self.session.liveliness().declare_token(keys.alive(self.rig, self.name))
            self.log.info("up: %s", keys.alive(self.rig, self.name))

    # -- publishing ------------------------------------------------------------------------
    def event(self, kind: str, message: str = "", *, severity: str = "info", seq: int = 0, t: float = 0.0,
              data: dict[str, Any] | None = None) -> None:
        """Publish an Event (and log it: warnings and errors at their level), rate-limited per kind
        (:mod:`agents.bus.events`: EVENT_BURST at once, then EVENT_RATE_PER_S a second; the
        latest suppressed one goes out once a token is back, with ``data["suppressed"]``, the count
        of its kind dropped since the previous one)."""
        ev = Event(t=max(0.0, float(t)), seq=max(0, int(seq)), source=self.name, kind=kind, severity=severity,
                   message=message, data=data or {})
        with self._ev_lock:
            n = self.events.offer(kind, ev, time.monotonic())
        if n is None:  # held: the lab thread publishes it once its kind has a token again
            return
        self._publish_event(ev, n)

    def _publish_event(self, ev: Event, suppressed: int) -> None:
        if suppressed:
            ev = msgspec.structs.replace(ev, data={**ev.data, "suppressed": suppressed})
        level = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}[ev.severity]
        self.log.log(level, "event %s: %s%s", ev.kind, ev.message,
                     f" ({suppressed} more of its kind suppressed)" if suppressed else "")
        payload = encode(ev)
        try:
            self._events.put(payload)
        except Exception as e:  # a closing session must not turn an event into a crash
            self.log.warning("could not publish event %s: %s", ev.kind, e)
        linked = self.linked()
        with self._ev_lock:
            self.outbox.sent(payload, time.monotonic(), linked)

    def flush_events(self, force: bool = False) -> None:
        """Publish the held (suppressed) events whose kind has a token again (``force``: all)."""
        with self._ev_lock:
            due = self.events.due(time.monotonic(), force)
        for _kind, ev, n in due:
            self._publish_event(ev, n)

    # -- the run's life (agents.bus.lifecycle) -------------------------------------------------
    def linked(self) -> bool:
        """Whether the session reaches a router now (a peer session: always, it has no one link)."""
        if not self._client:
            return True
        try:
            return bool(self.session.info.routers_zid())
        except Exception:  # noqa: BLE001 (a closed session reaches no one)
            return False

    def _follow_launcher(self, name: str) -> None:
        """The run's supervisor's token and the router link's events, straight into :attr:`run_watch`,
        stamped as Zenoh reports them (not through the inbox: a busy body must not delay the end of
        the run, nor a late look misjudge it)."""
        def on_token(sample: zenoh.Sample) -> None:
            with self._ev_lock:
                self.run_watch.token(sample.kind == zenoh.SampleKind.PUT, time.monotonic())

        def on_transport(event) -> None:  # a client's one transport is its router's
            with self._ev_lock:
                self.run_watch.link(event.kind == zenoh.SampleKind.PUT, time.monotonic())

        if self._client:
            self._decls.append(self.session.info.declare_transport_events_listener(on_transport, history=False))
            self.run_watch.link(self.linked(), time.monotonic())
        self._decls.append(self.session.liveliness().declare_subscriber(keys.alive(self.rig, name), on_token,
                                                                        history=True))

    def _lab_loop(self) -> None:
        """Every LAB_PERIOD_S: the held events whose kind has a token again, the events kept through
        a router outage once the link is back, and whether the run is over for this agent."""
        while not self._closing.wait(LAB_PERIOD_S):
            try:
                if self.events.held:
                    self.flush_events()
                self._resend()
                self._check_run()
            except Exception as e:  # noqa: BLE001 (a closing session: the loop ends with it)
                self.log.debug("lab loop: %s", e)

    def _resend(self) -> None:
        linked, now = self.linked(), time.monotonic()
        with self._ev_lock:
            self.outbox.link(linked, now)
            due, dropped = self.outbox.due(now), self.outbox.dropped
        for payload in due:
            self._events.put(payload)
        if due:
            self.log.warning("router link back: %d event(s) sent again%s", len(due),
                             f" ({dropped} lost: more than {self.outbox.capacity} waited)" if dropped else "")

    def _check_run(self) -> None:
        if self.ended is not None or self.stopping:
            return
        with self._ev_lock:
            why = self.run_watch.check(time.monotonic())
        if why is None:
            return
        self.ended = why
        then = "stopping" if self.held else "ending this run; ready for the next one"
        self.event("launcher.lost", f"{why}: {then}", severity="warning",
                   data={"held": self.held, "reason": why})
        self.stop()

    # -- teardown --------------------------------------------------------------------------
    def close(self) -> None:
        """Publish the held events, undeclare the token, subscribers, queryable and publishers, close
        the session."""
        self._closing.set()
        if self.feed is not None:  # what waits for a batch goes out before the publishers go
            self.feed.close()
        try:
            self.flush_events(force=True)
        except Exception:
            pass
        for obj in ([self._token] if self._token is not None else []) + self._decls + list(self._pubs.values()):
            try:
                obj.undeclare()
            except Exception:
                pass
        self._token = None
        self._decls.clear()
        self._pubs.clear()
        try:
            self.session.close()
        except Exception:
            pass


def agent_parser(kind: str, options: Callable[[argparse.ArgumentParser], None] | None = None
                 ) -> argparse.ArgumentParser:
    """The command line every agent takes (``twotank agent KIND ...``), plus the kind's own
    ``options`` (its descriptor's)."""
    p = argparse.ArgumentParser(prog=f"twotank agent {kind}", description=f"Run the {kind} agent of a deploy file.")
    p.add_argument("--config", required=True, metavar="DEPLOY.toml", help="the deploy file")
    p.add_argument("--name", default=None, help=f"agent name in the deploy file (default: the only {kind} agent)")
    p.add_argument("--rig", default=None, help="rig name (default: the rig that has an agent of that name)")
    add_connect(p, required=False, help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; overrides "
                                        "zenoh.connect)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (peer mode; repeatable)")
    p.add_argument("--mode", choices=("client", "peer"), default=None, help="override zenoh.mode")
    p.add_argument("--zid", default=None, metavar="HEX",
                   help="this agent's Zenoh id (twotank run gives each agent one: its router admits the "
                        "agent's puts on its own keys by it, agents.bus.runacl)")
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                   help="override a deploy or scenario field (same as twotank run --set)")
    p.add_argument("--wait-for", action="append", default=[], metavar="AGENT",
                   help="(plant: before sample 0; scheduler: before its first window) also wait for this agent's liveliness token")
    p.add_argument("--held-by", default=None, metavar="AGENT",
                   help="the run's supervisor (what twotank run passes: launcher): exit once its liveliness "
                        "token is gone for good (the rig set safe, the files closed). Without it, an agent "
                        "ends its run when the launcher's token goes and serves the next run")
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    if options is not None:
        options(p)
    return p


def apply_limits(limits: AgentLimits) -> None:
    """The agent table's ``limits`` on this process (``resource.setrlimit``), before its session
    and its body: CPU time (soft at ``cpu_s``: SIGXCPU; hard 5 s later: SIGKILL) and address space."""
    if limits.cpu_s is not None:
        s = int(math.ceil(limits.cpu_s))
        resource.setrlimit(resource.RLIMIT_CPU, (s, s + 5))
    if limits.memory_mb is not None:
        m = int(limits.memory_mb) << 20
        resource.setrlimit(resource.RLIMIT_AS, (m, m))


def resolve_entry(loaded: Loaded, kind: str, name: str | None, rig: str | None) -> AgentEntry:
    """The deploy entry this process runs; ConfigError naming what is ambiguous or missing."""
    cands = [a for a in loaded.agents if (rig is None or a.rig == rig) and (a.name == name if name else a.kind == kind)]
    if not cands:
        raise ConfigError(f"{loaded.path}: no {kind} agent{f' named {name!r}' if name else ''}"
                          f"{f' on rig {rig!r}' if rig else ''}")
    if len(cands) > 1:
        where = ", ".join(f"{a.rig}/{a.name}" for a in cands)
        raise ConfigError(f"{loaded.path}: several agents match ({where}): give --rig and --name")
    if cands[0].kind != kind:
        raise ConfigError(f"{loaded.path}: agent {cands[0].rig}/{cands[0].name} is a {cands[0].kind!r}, not a {kind!r}")
    return cands[0]


def run_agent(spec: AgentKind | str, argv: list[str], body: Callable[[Agent], Any] | None = None) -> int:
    """Parse ``argv``, load the deploy file, open the session, run the kind's body, clean up.

    ``spec``: the kind's descriptor (or its registered name, then ``body`` may replace its body).
    An agent not started by the launcher (no ``--held-by``) serves successive runs: when a run's
    launcher goes away (:mod:`agents.bus.lifecycle`), the body returns as on SIGTERM, everything is
    closed, and a fresh agent (the deploy file read again, a new session) waits for the next run.

    Returns the exit code: 0 after a normal end, SIGINT/SIGTERM or the launcher's loss, 2 on a
    configuration error (deploy file, credentials file), 1 if the session cannot open or the body
    raised (an OSError — a port in use, a file it cannot write — is logged as one line, anything
    else with its traceback).
    """
    if isinstance(spec, str):
        try:
            spec = lookup(spec)
        except ConfigError as e:
            print(f"twotank agent: {e}", file=sys.stderr)
            return 2
    body = body or spec.body
    args = agent_parser(spec.kind, spec.options).parse_args(argv)
    terminate = threading.Event()
    current: list[Agent] = []

    def on_signal(signum, _frame):
        terminate.set()
        for agent in current:
            agent.log.info("%s: stopping", signal.Signals(signum).name)
            agent.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    while True:
        agent = _open_agent(spec, args)
        if isinstance(agent, int):
            return agent
        current[:] = [agent]
        if terminate.is_set():
            agent.stop()
        rc = _run_body(agent, body)
        if rc != 0 or terminate.is_set() or agent.held or agent.ended is None:
            return rc
        agent.log.info("the run is over (%s): ready for the next run", agent.ended)
        gc.unfreeze()  # the next run's ready() freezes its own start-up objects


def _open_agent(spec: AgentKind, args: argparse.Namespace) -> Agent | int:
    """The agent of ``args`` with its session open, or the exit code of why not (2: configuration)."""
    kind = spec.kind
    try:
        loaded = load_deploy(args.config, args.overrides)
        entry = resolve_entry(loaded, kind, args.name, args.rig)
    except ConfigError as e:
        print(f"twotank agent {kind}: {e}", file=sys.stderr)
        return 2
    apply_limits(entry.limits)
    check_law = getattr(entry.config, "check_law", None)
    try:  # the law runs here (a law file: imported for the first time, under the limits), before the session
        if check_law is not None:
            check_law(loaded.scenarios[entry.rig])
    except Exception as e:  # noqa: BLE001 (a law file's code, its prepare: whatever it raises is one line)
        why = str(e) if isinstance(e, (ConfigError, ValueError)) else f"{type(e).__name__}: {e}"
        print(f"twotank agent {kind}: {loaded.path}: rig {entry.rig}, agent {entry.name}: law: {why}", file=sys.stderr)
        return 2
    try:  # the session opens here: a bad credentials file is a configuration error, not a crash
        return Agent(kind, args, loaded, entry, role=spec.role)
    except ConfigError as e:
        print(f"twotank agent {kind}: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # zenoh refusing the config or the router (TLS files, auth)
        print(f"twotank agent {kind}: cannot open the Zenoh session: {e}", file=sys.stderr)
        return 1


def _run_body(agent: Agent, body: Callable[[Agent], Any]) -> int:
    """Run ``body(agent)``, then close the agent; the exit code (see :func:`run_agent`)."""
    rc = 0
    try:
        body(agent)
    except ConfigError as e:
        agent.log.error("%s", e)
        rc = 2
    except OSError as e:  # the environment said no (a port in use, a file it cannot write): one line
        agent.log.error("agent failed: %s", e)
        rc = 1
    except Exception:
        agent.log.exception("agent failed")
        rc = 1
    finally:
        if agent.inbox.dropped:
            agent.log.warning("inbox dropped %d items (full)", agent.inbox.dropped)
        agent.close()
        agent.log.info("closed")
    return rc
