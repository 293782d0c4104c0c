"""One plant-side shell, two backends (agents/shells/plantside.py): what the sim plant did and the
rig bridge did not (or the other way round) now holds for both, shown on the rig backend with real
processes — a router, the emulated board on a pseudo-terminal, the rig bridge (``twotank agent
rig``) and beside it a sim plant (``twotank agent plant``) of another rig of the same deploy file;
the test's own session plays both controllers and the recorder of a third rig.

- both wait before sample 0 for the recorder of another rig (the rig bridge did not);
- both serve the same run-time parameters, the deploy file's ``[safety]`` limits (the rig bridge
  served only its calibration), checked and applied alike; the rig adds its own, the calibration;
- the rig's safety events carry the safety counters, as the sim plant's (they did not).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
import zenoh

from agents.core.limits import SafetyLimits
from agents.hardware.calibration import Calibration
from agents.shells.plantside import params_type
from labnet import Observer, client_config, free_port, wait_for
from procs import stop
from twotank_msgs import keys
from twotank_msgs.codec import Decoder, encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Pump

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
PY = [sys.executable, "-m", "agents.apps.cli"]
RIGS = ("bench", "sim")  #: the rig bridge's rig and the sim plant's; both agents are named "plant"
COUNTERS = {"rejected", "clamped", "watchdog_trips", "interlock_trips", "stale_seq"}
U_V = 6.0  #: what the test's controllers answer

DEPLOY = """
scenario = "paper-nominal"
mode = "realtime"
[safety]
watchdog_periods = 3
[[rigs]]
name = "bench"
[rigs.agents.plant]
kind = "rig"
port = "{link}"
[rigs.agents.controller]
kind = "controller"
law = "constant"
[[rigs]]
name = "sim"
[rigs.agents.plant]
kind = "plant"
[rigs.agents.controller]
kind = "controller"
law = "constant"
[[rigs]]
name = "lab"
[rigs.agents.rec]
kind = "recorder"
"""


class Controllers:
    """The test's controllers of both rigs (a token each, a pump answer to every levels, tiny, so
    in the callback) and the recorder token of rig ``lab``, on one session."""

    def __init__(self, endpoint: str):
        self.s = zenoh.open(client_config(endpoint))
        self.dec = Decoder(Stream.LEVELS)
        self.pubs = {r: self.s.declare_publisher(keys.stream(r, Stream.PUMP)) for r in RIGS}
        self.subs = [self.s.declare_subscriber(keys.stream(r, Stream.LEVELS), self._answer(r)) for r in RIGS]
        self.tokens = {r: self.s.liveliness().declare_token(keys.alive(r, "controller")) for r in RIGS}
        self.rec = None

    def _answer(self, rig: str):
        def on_levels(sample):
            lv = self.dec.decode(sample.payload.to_bytes())
            self.pubs[rig].put(encode(Pump(t=lv.t, seq=lv.seq, u=U_V, source="test")))
        return on_levels

    def recorder_up(self) -> None:
        if self.rec is None:
            self.rec = self.s.liveliness().declare_token(keys.alive("lab", "rec"))

    def put(self, rig: str, payload: bytes) -> None:
        self.pubs[rig].put(payload)

    def params(self, rig: str) -> dict:
        """The plant side's parameters, through its queryable."""
        for reply in self.s.get(keys.params(rig, "plant"), timeout=5.0):
            return json.loads(reply.ok.payload.to_string())
        raise AssertionError(f"no reply from {keys.params(rig, 'plant')}")

    def close(self) -> None:
        for x in [*self.subs, *self.pubs.values(), *self.tokens.values(), *([self.rec] if self.rec else [])]:
            x.undeclare()
        self.s.close()


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """Router, emulated board, rig bridge and sim plant up and waiting (the controllers' tokens are
    there, the recorder's not yet): (endpoint, controllers, observers by rig, agent procs, log dir)."""
    tmp = tmp_path_factory.mktemp("plant-side")
    ep = f"tcp/127.0.0.1:{free_port()}"
    link = str(tmp / "rig")
    deploy = tmp / "deploy.toml"
    deploy.write_text(DEPLOY.format(link=link))
    procs, logs = [], []

    def spawn(args, name, stdout=None):
        logs.append(open(tmp / f"{name}.log", "w"))
        procs.append(subprocess.Popen(PY + args, stdout=stdout or logs[-1], stderr=logs[-1], cwd=ROOT, env=ENV, text=True))
        return procs[-1]

    ctl = obs = None
    try:
        spawn(["router", "--listen", ep], "router")
        emu = spawn(["emulate-rig", "--link", link, "--set", "pump_dead_zone_v=0"], "emulator", stdout=subprocess.PIPE)
        assert emu.stdout.readline().startswith("/dev/")
        ctl = Controllers(ep)
        obs = {r: Observer(ep, r) for r in RIGS}
        agents = {r: spawn(["agent", "rig" if r == "bench" else "plant", "--config", str(deploy), "--rig", r,
                            "--name", "plant", "--connect", ep, "--set", "duration_s=600"], f"{r}-plant")
                  for r in RIGS}
        yield ep, ctl, obs, agents, tmp
    finally:
        for o in (obs or {}).values():
            o.close()
        if ctl is not None:
            ctl.close()
        stop(reversed(procs))
        for f in logs:
            f.close()


def running(lab) -> None:
    """The run going on both rigs (the recorder's token up; each test may run alone)."""
    _, ctl, obs, _, tmp = lab
    ctl.recorder_up()
    assert wait_for(lambda: all(obs[r].decoded(Stream.LEVELS) for r in RIGS), 60), \
        {r: (tmp / f"{r}-plant.log").read_text()[-2000:] for r in RIGS}


def events(obs, kind: str) -> list:
    return [ev for ev, _ in obs.decoded(Stream.EVENTS) if ev.kind == kind and ev.source == "plant"]


def twotank_param(ep: str, rig: str, *args: str) -> subprocess.CompletedProcess:
    """``twotank param ARGS --connect EP --rig RIG --agent plant``, as a user runs it."""
    return subprocess.run(PY + ["param", args[0], "--connect", ep, "--rig", rig, "--agent", "plant", *args[1:]],
                          cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=30)


def test_both_plant_sides_wait_for_the_recorder_of_another_rig(lab):
    """Rig ``lab``'s recorder records every rig: neither the rig bridge nor the sim plant starts its
    run before its token is up (the bridge does not even open the port), then both do."""
    _, ctl, obs, agents, tmp = lab
    assert wait_for(lambda: all(any(n == "plant" and up for n, up, _ in obs[r].alive_log) for r in RIGS), 60), \
        {r: (tmp / f"{r}-plant.log").read_text()[-2000:] for r in RIGS}
    time.sleep(2.0)  # up and waiting: 20 sample periods without a sample
    assert all(p.poll() is None for p in agents.values())
    assert not obs["bench"].decoded(Stream.LEVELS) and not obs["sim"].decoded(Stream.LEVELS)
    assert not events(obs["bench"], "serial.connected")
    ctl.recorder_up()
    assert wait_for(lambda: all(any(lv.u_applied == U_V for lv, _ in obs[r].decoded(Stream.LEVELS)) for r in RIGS), 30), \
        {r: (tmp / f"{r}-plant.log").read_text()[-2000:] for r in RIGS}
    assert events(obs["bench"], "serial.connected")


def test_both_backends_serve_the_same_safety_parameters_and_apply_them(lab):
    """`twotank param get` on each plant side: the same ``[safety]`` limits (the rig adds its
    calibration); `twotank param set u_max_v=5` clamps the 6 V commands to 5 V on both, a bad set is
    refused on both naming the field, and the rig's own calibration applies to its levels."""
    ep, ctl, obs, _, _ = lab
    running(lab)
    got = {}
    for r in RIGS:
        p = twotank_param(ep, r, "get")
        assert p.returncode == 0, p.stderr
        got[r] = json.loads(p.stdout)
    safety = set(SafetyLimits.__struct_fields__)
    assert set(got["sim"]) == safety and set(got["bench"]) == safety | {"h1", "h2"}
    assert {k: got["bench"][k] for k in safety} == got["sim"] == msgspec.to_builtins(SafetyLimits(watchdog_periods=3))
    assert got["bench"]["h1"] == {"gain_cm_per_v": 9.3458, "offset_cm": 0.0}

    try:
        for r in RIGS:
            bad = twotank_param(ep, r, "set", "overflow_release_cm=29.5")
            assert bad.returncode == 1 and "overflow_release_cm" in bad.stdout + bad.stderr, bad
            p = twotank_param(ep, r, "set", "u_max_v=5")
            assert p.returncode == 0, p.stderr
        for r in RIGS:
            assert wait_for(lambda r=r: events(obs[r], "param.set") and
                            obs[r].decoded(Stream.LEVELS)[-1][0].u_applied == 5.0, 10), \
                [lv.u_applied for lv, _ in obs[r].decoded(Stream.LEVELS)[-5:]]
            assert events(obs[r], "param.set")[-1].data == {"u_max_v": 5}
        assert ctl.params("bench")["u_max_v"] == ctl.params("sim")["u_max_v"] == 5.0

        # the rig's own parameter: its calibration (the sim plant has none), from the next sample on
        unknown = twotank_param(ep, "sim", "set", "h1={gain_cm_per_v=18.6916}")
        assert unknown.returncode == 1 and "unknown parameter 'h1'" in unknown.stdout + unknown.stderr
        assert twotank_param(ep, "bench", "set", "h1={gain_cm_per_v=18.6916}").returncode == 0  # twice the gain
        assert wait_for(lambda: [e for e in events(obs["bench"], "param.set") if "h1" in e.data], 10)
        k = next(e.seq for e in events(obs["bench"], "param.set") if "h1" in e.data)  # the last sample before it
        assert wait_for(lambda: obs["bench"].decoded(Stream.LEVELS)[-1][0].seq > k, 10)
        h1 = {lv.seq: lv.h1 for lv, _ in obs["bench"].decoded(Stream.LEVELS)}
        before, after = h1[max(s for s in h1 if s <= k)], h1[min(s for s in h1 if s > k)]
        assert after == pytest.approx(2 * before, rel=0.05), (k, before, after)
    finally:
        for r, sets in (("bench", ["u_max_v=12", "h1={gain_cm_per_v=9.3458}"]), ("sim", ["u_max_v=12"])):
            assert twotank_param(ep, r, "set", *sets).returncode == 0


def test_the_rig_safety_events_carry_the_counters_as_the_sim_plants_do(lab):
    """Garbage on ``pump``, a seq answering no recent sample, the controller's token gone: the rig bridge's
    ``safety.rejected``, ``safety.stale_seq`` and ``watchdog.controller_lost`` events carry the five
    safety counters (the sim plant's did, the bridge's did not), the counts included; the pump is at
    0 V once the controller is gone, and back when it returns."""
    _, ctl, obs, _, tmp = lab
    running(lab)
    for r in RIGS:
        ctl.put(r, b"\xc1 not msgpack")
        ctl.put(r, encode(Pump(t=0.0, seq=10**6, u=U_V, source="test")))  # answers a sample from the future
    for r in RIGS:
        assert wait_for(lambda r=r: events(obs[r], "safety.rejected") and events(obs[r], "safety.stale_seq"), 10), \
            (tmp / f"{r}-plant.log").read_text()[-2000:]
        for kind, counter in (("safety.rejected", "rejected"), ("safety.stale_seq", "stale_seq")):
            ev = events(obs[r], kind)[-1]
            assert COUNTERS <= set(ev.data) and ev.data[counter] >= 1, (r, ev)
    ctl.tokens["bench"].undeclare()
    assert wait_for(lambda: events(obs["bench"], "watchdog.controller_lost"), 10)
    lost = events(obs["bench"], "watchdog.controller_lost")[-1]
    assert COUNTERS <= set(lost.data) and lost.data["watchdog_trips"] >= 1
    k_lost = lost.seq
    assert wait_for(lambda: obs["bench"].decoded(Stream.LEVELS)[-1][0].seq > k_lost + 3, 10)
    assert all(lv.u_applied == 0.0 for lv, _ in obs["bench"].decoded(Stream.LEVELS) if lv.seq > k_lost + 1)
    ctl.tokens["bench"] = ctl.s.liveliness().declare_token(keys.alive("bench", "controller"))
    assert wait_for(lambda: obs["bench"].decoded(Stream.LEVELS)[-1][0].u_applied == U_V, 10)


def test_a_backend_parameter_may_not_shadow_a_safety_limit():
    """The shell serves the safety limits under their own names: a backend whose own parameters
    reuse one is refused, naming it; without a clash the backend's fields come after the limits."""
    class Shadow(msgspec.Struct, frozen=True):
        u_max_v: float = 24.0

    with pytest.raises(ValueError, match=r"\['u_max_v'\] clash with the safety limits"):
        params_type(Shadow())
    assert params_type(None) is SafetyLimits
    both = params_type(Calibration())
    assert both.__struct_fields__ == (*SafetyLimits.__struct_fields__, "h1", "h2")
    with pytest.raises(msgspec.ValidationError, match="u_min_v"):  # the limits' own checks hold
        msgspec.convert({"u_min_v": 6.0, "u_max_v": 5.0}, both)
