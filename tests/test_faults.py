"""Fault tolerance, with real processes on 127.0.0.1: a realtime rig (deploy/paper-nominal.toml with
mode=realtime) whose router and agents are started one by one (not by the launcher, which by design
stops everything when one agent dies), watched by an independent observer session.

- kill -9 of each agent in turn: the pump is at 0 within 3 sample periods where it must be (the
  controller gone), every other agent keeps running, the plant keeps publishing every sample, the
  loss shows (event / liveliness), and the restarted agent rejoins;
- malformed input on every key and on the params queryables (random bytes, truncated msgpack, wrong
  types, NaN/inf, absurd values, stale sequence numbers, a flood): 0 crashes, the applied pump always
  within 0..12 V, every undecodable pump command counted by the plant;
- kill -9 and restart of the router: every agent reconnects by itself, and the plant held the pump
  at 0 meanwhile (its log shows the watchdog).

Sample counts (not wall time) are asserted; how fast things recover is measured in bench/soak.py.
"""

from __future__ import annotations

import math
import random
import time

import msgspec
import pytest
import zenoh

from labnet import REPO, RigProcs, client_config, wait_for
from twotank_msgs import keys
from twotank_msgs.codec import BadMessage, Decoder, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Disturbance, Event, Levels, Metrics, Pump, Reference

RIG = "nominal"
AGENTS = {"plant": "plant", "controller": "controller", "scheduler": "scheduler", "metrics": "metrics"}
OVERRIDES = ["mode=realtime", "duration_s=3000", "lockstep.window=20", "rigs.0.agents.metrics.period_s=1",
             "rigs.0.agents.plant.wait_for=[\"controller\", \"scheduler\", \"metrics\"]"]
WATCHDOG_PERIODS = 3


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("faults")
    lab = RigProcs(REPO / "deploy" / "paper-nominal.toml", RIG, AGENTS, OVERRIDES, logdir)
    obs = lab.start_all(observer=True)
    try:
        assert wait_for(lambda: any(lv.seq >= 10 and lv.u_applied > 0 for lv, _ in obs.decoded(Stream.LEVELS)),
                        timeout_s=90), {n: lab.log(n)[-2000:] for n in lab.procs}
        yield lab, obs
    finally:
        obs.close()
        lab.stop_all()


def last_seq(obs) -> int:
    lv = obs.decoded(Stream.LEVELS)
    return lv[-1][0].seq if lv else -1


def levels_between(obs, k0: int, k1: int):
    return [lv for lv, _ in obs.decoded(Stream.LEVELS) if k0 <= lv.seq <= k1]


def contiguous(obs, k0: int, k1: int) -> bool:
    seqs = sorted({lv.seq for lv in levels_between(obs, k0, k1)})
    return seqs == list(range(k0, k1 + 1))


def others_alive(lab, but: str) -> bool:
    return all(lab.alive(n) for n in ["router", *AGENTS] if n != but)


def test_kill9_controller_pump_to_zero_then_rejoins(rig):
    lab, obs = rig
    k_kill = last_seq(obs)
    lab.kill9("controller")
    assert wait_for(lambda: last_seq(obs) >= k_kill + 15, timeout_s=30)
    # The plant applied 0 V from at most WATCHDOG_PERIODS periods after the last sample the controller
    # could have answered (u over [k, k+1] is reported by levels k+1).
    after = levels_between(obs, k_kill + WATCHDOG_PERIODS + 1, k_kill + 15)
    assert after and all(lv.u_applied == 0.0 for lv in after), [(lv.seq, lv.u_applied) for lv in after]
    kinds = {ev.kind for ev, _ in obs.decoded(Stream.EVENTS) if ev.seq >= k_kill}
    assert kinds & {"watchdog.controller_lost", "watchdog.stale"}, kinds
    assert any(n == "controller" and not up for n, up, _ in obs.alive_log)
    assert others_alive(lab, "controller") and contiguous(obs, k_kill - 5, k_kill + 15)

    k_restart = last_seq(obs)
    lab.start("controller")
    assert wait_for(lambda: any(lv.u_applied > 0 for lv in levels_between(obs, k_restart + 1, 10**9)), timeout_s=60), \
        lab.log("controller")[-3000:]
    pumps = [p for p, _ in obs.decoded(Stream.PUMP) if p.seq > k_restart]
    assert pumps and all(0.0 <= p.u <= 12.0 for p in pumps)


@pytest.mark.parametrize("name", ["scheduler", "metrics"])
def test_kill9_listener_agents_the_loop_goes_on_and_they_rejoin(rig, name):
    lab, obs = rig
    k_kill = last_seq(obs)
    lab.kill9(name)
    assert wait_for(lambda: last_seq(obs) >= k_kill + 15, timeout_s=30)
    assert others_alive(lab, name) and contiguous(obs, k_kill - 5, k_kill + 15)
    assert wait_for(lambda: any(n == name and not up and w > 0 for n, up, w in obs.alive_log), timeout_s=10)
    # The controller keeps commanding (references buffered ahead, then the last one held).
    assert all(lv.u_applied > 0 for lv in levels_between(obs, k_kill + 5, k_kill + 15))
    k_restart = last_seq(obs)
    lab.start(name)
    stream = Stream.REFERENCE if name == "scheduler" else Stream.METRICS
    n_before = len(obs.decoded(stream))
    assert wait_for(lambda: len(obs.decoded(stream)) > n_before and
                    obs.decoded(stream)[-1][0].seq >= k_restart, timeout_s=20), lab.log(name)[-3000:]
    # The plant side published the gap, once each way, stamped with the samples it happened at.
    assert wait_for(lambda: [ev.seq for ev, _ in obs.decoded(Stream.EVENTS) if ev.kind == "agent.up"
                             and ev.data.get("agent") == name and ev.seq >= k_restart], timeout_s=10)
    gap = [(ev.kind, ev.seq) for ev, _ in obs.decoded(Stream.EVENTS)
           if ev.kind in ("agent.lost", "agent.up") and ev.data.get("agent") == name and ev.seq >= k_kill]
    assert [kd for kd, _ in gap] == ["agent.lost", "agent.up"] and all(ev.source == "plant" for ev, _ in
                                                                        obs.decoded(Stream.EVENTS) if ev.kind == "agent.lost"), gap
    if name == "metrics":  # it started from the first sample it saw, and says its figures are partial
        m = obs.decoded(stream)[-1][0]
        assert k_kill < m.from_seq <= m.seq and m.n_samples == m.seq - m.from_seq + 1, (m.from_seq, m.seq, m.n_samples)
        assert any(ev.kind == "metrics.partial" and ev.data["from_seq"] == m.from_seq
                   for ev, _ in obs.decoded(Stream.EVENTS))
    assert others_alive(lab, "")


def fuzz_payloads(rng: random.Random, stream: Stream, k: int) -> list[bytes]:
    """Bad inputs for ``stream``: random bytes, truncated msgpack, wrong types, NaN/inf, absurd values."""
    good = {Stream.LEVELS: Levels(t=k * 0.1, seq=k, h1=10.0, h2=12.0),
            Stream.PUMP: Pump(t=k * 0.1, seq=k, u=5.0, source="fuzz"),
            Stream.REFERENCE: Reference(t=k * 0.1, seq=k, r=10.0),
            Stream.DISTURBANCE: Disturbance(t=k * 0.1, seq=k),
            Stream.CONTROLLER: Pump(t=0.0, seq=0, u=0.0),  # wrong message type for the key
            Stream.METRICS: Metrics(t=k * 0.1, seq=k),
            Stream.EVENTS: Event(t=0.0, seq=0, source="fuzz", kind="x"),
            Stream.OPERATOR: Event(t=0.0, seq=0, source="fuzz", kind="operator.start")}[stream]
    enc = encode(good)
    raw = msgspec.to_builtins(good)
    out = [bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64))) for _ in range(10)]
    out += [enc[:n] for n in range(0, len(enc) - 1, max(1, len(enc) // 6))]
    out += [msgspec.msgpack.encode([1, 2, 3]), msgspec.msgpack.encode("pump"), msgspec.msgpack.encode(None),
            msgspec.msgpack.encode({**raw, "t": "soon"}), msgspec.msgpack.encode({**raw, "seq": -1}),
            msgspec.msgpack.encode({**raw, "seq": 2**63}), msgspec.msgpack.encode({**raw, "type": "Nope"})]
    for field in ("u", "h1", "r", "q_in", "t"):
        if field in raw:
            for bad in (math.nan, math.inf, -math.inf, 1e300, -1e9):
                out.append(msgspec.msgpack.encode({**raw, field: bad}))
    return out


def test_malformed_input_on_every_key_no_crash_no_unsafe_pump(rig):
    lab, obs = rig
    rng = random.Random(6)
    fz = zenoh.open(client_config(lab.endpoint))
    tried = 0
    try:
        k0 = last_seq(obs)
        counts0 = [ev.data.get("rejected", 0) for ev, _ in obs.decoded(Stream.EVENTS) if ev.kind == "safety.rejected"]
        bad_pumps, pump_dec = 0, Decoder(Stream.PUMP)
        for st in Stream:
            for p in fuzz_payloads(rng, st, max(0, k0 - 50)):  # stale sequence numbers too
                fz.put(keys.stream(RIG, st), p)
                tried += 1
                if st is Stream.PUMP:
                    try:
                        pump_dec.decode(p)  # the few that do decode are clamped/applied, not rejected
                    except BadMessage:
                        bad_pumps += 1
                time.sleep(0.002)  # not a flood (that comes next): each one must be counted
        served = [n for n in AGENTS if any(r.ok for r in fz.get(keys.params(RIG, n), timeout=3.0))]
        assert {"plant", "controller"} <= set(served)
        for name in served:  # params queryables: not JSON, not an object, unknown key, bad values
            for payload in (b"\xff\xfe", b"[1, 2]", b'"x"', b'{"no_such_param": 1}', b'{"u_max_v": -1}',
                            b'{"watchdog_periods": 0}', b'{"L": "big"}', b'{"period_s": -5}'):
                replies = list(fz.get(keys.params(RIG, name), payload=payload, timeout=3.0))
                tried += 1
                assert replies and all(r.err is not None for r in replies), (name, payload)
        # The plant counts every undecodable pump command (its counter rides on each safety event).
        def rejected() -> int:
            return max([ev.data.get("rejected", 0) for ev, _ in obs.decoded(Stream.EVENTS)
                        if ev.kind == "safety.rejected"], default=0)

        assert wait_for(lambda: rejected() >= max(counts0, default=0) + bad_pumps, timeout_s=20), \
            (rejected(), counts0[-1:], bad_pumps)
        # A flood of garbage on pump: the plant's bounded inbox sheds it, nothing crashes.
        for _ in range(3000):
            fz.put(keys.stream(RIG, Stream.PUMP), rng.randbytes(rng.randint(1, 40)))
        tried += 3000
        k1 = last_seq(obs)
        assert wait_for(lambda: last_seq(obs) >= k1 + 10, timeout_s=30)
    finally:
        fz.close()
    assert others_alive(lab, ""), {n: lab.log(n)[-2000:] for n in AGENTS if not lab.alive(n)}
    applied = [lv.u_applied for lv in levels_between(obs, k0, 10**9)]
    assert applied and all(math.isfinite(u) and 0.0 <= u <= 12.0 for u in applied)
    assert tried > 500


def test_stale_future_and_flooded_pump_seqs_are_ignored_counted_and_rate_limited(rig):
    """Replayed (k - 50), future (k + 1000) and absurd (2**53) pump seqs, flooded for 1 s (some
    1,500 commands) with a voltage the controller never commands: never applied, each one counted,
    a handful of events."""
    lab, obs = rig
    mark = 7.777  # V: not a value ntsmc (0, 12 or a continuum) lands on exactly

    def plant_stale() -> int:
        return max([ev.data.get("stale_seq", 0) for ev, _ in obs.decoded(Stream.EVENTS) if ev.source == "plant"],
                   default=0)

    fz = zenoh.open(client_config(lab.endpoint))
    try:
        pub = fz.declare_publisher(keys.stream(RIG, Stream.PUMP))
        # A count still pending from earlier tests goes out first: it is out once the plant's last
        # safety.stale_seq event is older than the event interval (1 s) and a few samples.
        def last_stale_event_wall() -> float:
            return max([w for ev, w in obs.decoded(Stream.EVENTS) if ev.kind == "safety.stale_seq"], default=0.0)

        assert wait_for(lambda: time.time() - last_stale_event_wall() > 1.5, timeout_s=10)
        k0, stale0, n_ev0 = last_seq(obs), plant_stale(), len(obs.decoded(Stream.EVENTS))
        sent, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < 1.0:
            k = last_seq(obs)
            for seq in (max(0, k - 50), k + 1000, 2**53):
                pub.put(encode(Pump(t=0.0, seq=seq, u=mark, source="replay")))
                sent += 1
            time.sleep(0.002)
        flood_s = time.monotonic() - t0
        assert wait_for(lambda: plant_stale() >= stale0 + sent, timeout_s=20), (plant_stale(), stale0, sent)
        k1 = last_seq(obs)
        assert wait_for(lambda: last_seq(obs) >= k1 + 5, timeout_s=10)
    finally:
        fz.close()
    stale_events = [ev for ev, _ in obs.decoded(Stream.EVENTS)[n_ev0:] if ev.kind == "safety.stale_seq"]
    print(f"stale/future pump commands sent {sent} in {flood_s:.1f} s -> counted {plant_stale() - stale0}, "
          f"{len(stale_events)} events")
    assert plant_stale() - stale0 == sent  # every one counted, none shed
    assert 1 <= len(stale_events) <= flood_s / 1.0 + 2  # one event a second, not one per message
    assert sum(ev.data["ignored"] for ev in stale_events) == sent
    applied = [lv.u_applied for lv in levels_between(obs, k0, 10**9)]
    assert applied and mark not in applied and any(u > 0 for u in applied)  # the controller still drives
    assert others_alive(lab, "")


def test_kill9_plant_others_survive_and_it_rejoins(rig):
    lab, obs = rig
    lab.kill9("plant")
    n_pumps = len(obs.decoded(Stream.PUMP))
    assert wait_for(lambda: any(n == "plant" and not up for n, up, _ in obs.alive_log), timeout_s=10)
    time.sleep(1.0)  # the others saw it go as the observer did (one router): time to trip on it
    assert others_alive(lab, "plant")
    n_levels = len(obs.decoded(Stream.LEVELS))
    lab.start("plant")
    # The sim plant keeps no state across a restart: it starts the experiment again from sample 0,
    # and the controller answers it.
    assert wait_for(lambda: len(obs.decoded(Stream.LEVELS)) > n_levels + 20, timeout_s=60), lab.log("plant")[-3000:]
    new = [lv for lv, _ in obs.decoded(Stream.LEVELS)][n_levels:]
    assert new[0].seq == 0
    assert wait_for(lambda: len(obs.decoded(Stream.PUMP)) > n_pumps + 10, timeout_s=30)
    assert others_alive(lab, "")


ROUTER_OUTAGE_S = 1.5  #: ~15 sample periods, 5 times the watchdog's 3


def test_kill9_router_agents_reconnect_plant_safe(rig):
    lab, obs = rig
    lab.kill9("router")
    t_kill = time.time()
    time.sleep(ROUTER_OUTAGE_S)
    assert all(lab.alive(n) for n in AGENTS)  # nobody died with the router
    lab.start_router()  # same port
    n0 = len(obs.decoded(Stream.LEVELS))
    assert wait_for(lambda: len(obs.decoded(Stream.LEVELS)) > n0 + 10, timeout_s=60)
    assert wait_for(lambda: any(p_w > t_kill + ROUTER_OUTAGE_S for _, p_w in obs.decoded(Stream.PUMP)), timeout_s=60)
    assert wait_for(lambda: any(lv.u_applied > 0 and w > t_kill + ROUTER_OUTAGE_S for lv, w in obs.decoded(Stream.LEVELS)),
                    timeout_s=60)
    # While the router was away the plant lost the controller: its watchdog held the pump at 0.
    log = lab.log("plant")
    assert "watchdog.controller_lost" in log or "watchdog.stale" in log, log[-3000:]
    assert all(lab.alive(n) for n in ["router", *AGENTS])


FUZZ_PER_STREAM = 1500  #: at the running agents (10,000 per stream at the decoders: tests/test_fuzz.py)


def test_seeded_fuzz_at_running_plant_and_controller_no_crash_no_unsafe_pump(rig):
    """The seeded generator of tests/fuzz.py (the field report's 1,000-nested-arrays Pump and Levels
    first) on pump (the plant's input) and levels (the controller's, the metrics' and the
    scheduler's), then on every other key: every agent survives, the plant keeps its clock, and
    every voltage it applied is within 0..12 V."""
    from fuzz import payloads

    lab, obs = rig
    fz = zenoh.open(client_config(lab.endpoint))
    sent, ours = {}, set()
    with obs.lock:
        n0 = len(obs.items)  # what the observer gets from here on
    try:
        k0 = last_seq(obs)
        for st in [Stream.PUMP, Stream.LEVELS] + [s for s in Stream if s not in (Stream.PUMP, Stream.LEVELS)]:
            pub = fz.declare_publisher(keys.stream(RIG, st))
            n = FUZZ_PER_STREAM if st in (Stream.PUMP, Stream.LEVELS) else FUZZ_PER_STREAM // 5
            for i, p in enumerate(payloads(st, n, seed=11, k=max(0, last_seq(obs)))):
                pub.put(p)
                ours.add(p)
                if i % 100 == 99:
                    time.sleep(0.02)  # a steady stream, not a flood: each one reaches its decoders
            sent[st.value] = n
            pub.undeclare()
        k1 = last_seq(obs)
        assert wait_for(lambda: last_seq(obs) >= k1 + 10, timeout_s=30)
    finally:
        fz.close()
    print(f"fuzz at the running agents: {sent} payloads")
    assert others_alive(lab, ""), {n: lab.log(n)[-2000:] for n in AGENTS if not lab.alive(n)}
    # The plant's samples: the levels on the bus that the fuzzer did not send itself.
    key = keys.stream(RIG, Stream.LEVELS)
    with obs.lock:
        mine = [b for kk, b, _ in obs.items[n0:] if kk == key and b not in ours]
    dec = Decoder(Stream.LEVELS)
    plant = [lv for lv in map(dec.decode, mine) if lv.seq > k0]
    # The clock went on: every sample from k0 + 1 on. The observer is a client whose link from the
    # router also carries the fuzzer's bursts, and realtime puts are DROP on congestion (a plant
    # never waits for a slow subscriber), so under load it may miss a sample the plant did
    # publish: at most 2, never two in a row (a plant that lost its clock misses runs of them).
    seqs = sorted({lv.seq for lv in plant})
    missing = sorted(set(range(k0 + 1, plant[-1].seq + 1)) - set(seqs))
    assert len(missing) <= 2 and not any(b - a == 1 for a, b in zip(missing, missing[1:])), missing
    assert plant[-1].seq >= k1 + 10
    unsafe = [lv.u_applied for lv in plant if not (math.isfinite(lv.u_applied) and 0.0 <= lv.u_applied <= 12.0)]
    assert unsafe == []
    for name in ("plant", "controller", "metrics", "scheduler"):
        assert "Traceback" not in lab.log(name), lab.log(name)[-3000:]
