"""The wire contract (twotank_msgs): round trips, bad bytes, schema evolution, the schema CLI, keys."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

from twotank_msgs import (ALL_MESSAGES, SCHEMA_VERSION, STREAM_TYPES, BadMessage, Controller, Decoder,
                          Disturbance, DisturbanceMetrics, Event, Levels, Metrics, PlateauMetrics, Pump,
                          Reference, Stream, decoder, encode, keys)

ROOT = Path(__file__).resolve().parent.parent
pack = msgspec.msgpack.encode

SAMPLES = {
    Stream.LEVELS: Levels(t=12.3, seq=123, h1=10.25, h2=4.5, u_applied=7.1, overflow=True),
    Stream.PUMP: Pump(t=12.3, seq=123, u=11.5, source="ntsmc"),
    Stream.REFERENCE: Reference(t=12.3, seq=123, r=10.0, r_dot=0.12, r_ddot=-0.5),
    Stream.DISTURBANCE: Disturbance(t=460.0, seq=4600, q_in=7.687, outlet1_scale=0.0),
    Stream.CONTROLLER: Controller(t=12.3, seq=123, law="bc", u=6.7, internals={"e1": -0.1, "S": 2.5}),
    Stream.METRICS: Metrics(
        t=1000.0, seq=10000, final=True, iae_cm_s=123.4, ise_cm2_s=56.7, u_max_v=12.0, u_min_v=0.0,
        u_mean_v=6.5, energy_v2_s=45000.0, tv_u_v=321.0, time_above_29_s=0.5, error_pct=1.2,
        plateaus=[PlateauMetrics(r_cm=10.0, t_start_s=50.0, t_end_s=300.0, rise_time_s=42.0,
                                 overshoot_pct=3.0, steady_error_pct=0.5, ramp_end_error_pct=12.0,
                                 u_steady_v=7.1, settling_time_s=90.0)],
        disturbances=[DisturbanceMetrics(kind="inflow", t_start_s=460.0, t_end_s=480.0, peak_dev_cm=0.4,
                                         rejection_time_s=55.0)],
    ),
    Stream.EVENTS: Event(t=460.0, seq=4600, source="plant", kind="safety.nan", severity="error",
                         message="pump command was NaN: pump held at 0 V", data={"u": 0.0, "n": 3, "ok": False}),
    Stream.OPERATOR: Event(t=151.2, seq=1512, source="ana", kind="operator.start",
                           message="disturbance 0 (inflow, scheduled 150 s) started at t = 151.2 s (+1.2 s)",
                           data={"index": 0, "kind": "inflow", "scheduled_s": 150.0, "wall_time": 1.7e9,
                                 "operator": "ana"}),
}


def levels_doc(**kw):
    doc = {"type": "Levels", "t": 1.0, "seq": 10, "h1": 10.0, "h2": 4.0}
    doc.update(kw)
    return doc


def test_every_stream_has_a_sample_here():
    assert set(SAMPLES) == set(Stream) == set(STREAM_TYPES)
    assert {type(m) for m in SAMPLES.values()} == set(ALL_MESSAGES)


@pytest.mark.parametrize("stream", list(Stream), ids=lambda s: s.value)
def test_round_trip_every_message(stream):
    msg = SAMPLES[stream]
    data = encode(msg)
    assert isinstance(data, bytes)
    assert Decoder(stream).decode(data) == msg
    assert decoder(stream.value).decode(data) == msg  # by name, too
    assert Decoder().decode(data) == msg  # the any-message decoder (recorder, replay)
    assert type(Decoder().decode(data)) is type(msg)


@pytest.mark.parametrize("stream", list(Stream), ids=lambda s: s.value)
def test_a_message_of_another_stream_is_rejected(stream):
    other = SAMPLES[Stream.PUMP if stream is not Stream.PUMP else Stream.LEVELS]
    with pytest.raises(BadMessage) as ei:
        Decoder(stream).decode(encode(other))
    assert ei.value.stream == stream.value
    assert "type" in ei.value.reason


@pytest.mark.parametrize("data, why", [
    (b"\xc1", "malformed"),
    (b"", "truncated"),
    (encode(SAMPLES[Stream.LEVELS])[:-3], "truncated"),
    (b"not msgpack at all", ""),
    (pack([1, 2, 3]), "Expected `object`"),
])
def test_undecodable_bytes(data, why):
    with pytest.raises(BadMessage) as ei:
        Decoder(Stream.LEVELS).decode(data)
    e = ei.value
    assert isinstance(e, ValueError)
    assert e.stream == "levels" and e.size == len(data)
    assert why in e.reason
    assert str(e).startswith(f"bad message on 'levels' ({len(data)} bytes): ")


@pytest.mark.parametrize("doc, field", [
    (levels_doc(h1="10"), "h1"),  # wrong type
    (levels_doc(seq=1.5), "seq"),
    (levels_doc(overflow="yes"), "overflow"),
    (levels_doc(h1=math.nan), "h1"),  # NaN
    (levels_doc(h2=math.inf), "h2"),  # inf
    (levels_doc(h1=-50.0), "h1"),  # out of bounds
    (levels_doc(t=-1.0), "t"),
    (levels_doc(seq=-1), "seq"),
    (levels_doc(seq=2**63), "seq"),  # beyond a float-exact integer: garbage or an attack
    (levels_doc(seq=2**53 + 1), "seq"),
    ({"type": "Levels", "t": 1.0, "seq": 1, "h1": 1.0}, "h2"),  # missing field
])
def test_bad_levels_name_the_field(doc, field):
    with pytest.raises(BadMessage) as ei:
        Decoder(Stream.LEVELS).decode(pack(doc))
    assert f"`{field}`" in ei.value.reason or f"$.{field}" in ei.value.reason


def test_seq_bound_is_float_exact():
    assert Decoder(Stream.PUMP).decode(pack({"type": "Pump", "t": 0.0, "seq": 2**53, "u": 1.0})).seq == 2**53


def test_missing_type_tag():
    """A stream's decoder knows the type (msgspec makes the tag optional there); the any-message
    decoder cannot tell, and names the missing tag."""
    doc = {"t": 1.0, "seq": 1, "h1": 1.0, "h2": 1.0}
    assert Decoder(Stream.LEVELS).decode(pack(doc)) == Levels(t=1.0, seq=1, h1=1.0, h2=1.0)
    with pytest.raises(BadMessage) as ei:
        Decoder().decode(pack(doc))
    assert ei.value.stream == "any" and "`type`" in ei.value.reason


@pytest.mark.parametrize("stream, doc", [
    (Stream.PUMP, {"type": "Pump", "t": 0.0, "seq": 0, "u": math.nan}),
    (Stream.PUMP, {"type": "Pump", "t": 0.0, "seq": 0, "u": -math.inf}),
    (Stream.PUMP, {"type": "Pump", "t": 0.0, "seq": 0, "u": 1e6}),
    (Stream.REFERENCE, {"type": "Reference", "t": 0.0, "seq": 0, "r": 10.0, "r_dot": math.nan}),
    (Stream.REFERENCE, {"type": "Reference", "t": 0.0, "seq": 0, "r": -1.0}),
    (Stream.DISTURBANCE, {"type": "Disturbance", "t": 0.0, "seq": 0, "outlet1_scale": -0.5}),
    (Stream.DISTURBANCE, {"type": "Disturbance", "t": 0.0, "seq": 0, "q_in": math.inf}),
    (Stream.CONTROLLER, {"type": "Controller", "t": 0.0, "seq": 0, "law": "bc", "u": math.nan}),
    (Stream.EVENTS, {"type": "Event", "t": 0.0, "seq": 0, "source": "x", "kind": "k", "severity": "fatal"}),
])
def test_nan_inf_and_out_of_bounds_rejected(stream, doc):
    with pytest.raises(BadMessage) as ei:
        Decoder(stream).decode(pack(doc))
    assert ei.value.stream == stream.value and ei.value.reason


def test_unknown_fields_from_a_newer_sender_are_accepted():
    got = Decoder(Stream.LEVELS).decode(pack(levels_doc(h3=2.0, calibration={"a1": 9.3})))
    assert got == Levels(t=1.0, seq=10, h1=10.0, h2=4.0)
    # and an older sender's message (optional fields absent) gets the defaults
    old = Decoder(Stream.METRICS).decode(pack({"type": "Metrics", "t": 0.0, "seq": 0}))
    assert old.final is False and old.plateaus == [] and old.n_samples == 0


def test_decoders_survive_bad_messages():
    d = Decoder(Stream.PUMP)
    with pytest.raises(BadMessage):
        d.decode(b"\x00garbage")
    assert d.decode(encode(SAMPLES[Stream.PUMP])) == SAMPLES[Stream.PUMP]


def test_schema_cli_prints_valid_json_with_every_message():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-m", "twotank_msgs", "schema"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["version"] == SCHEMA_VERSION
    for m in ALL_MESSAGES:
        assert m.__name__ in doc["$defs"]
        assert {"$ref": f"#/$defs/{m.__name__}"} in doc["messages"]
    assert doc["streams"] == {s.value: t.__name__ for s, t in STREAM_TYPES.items()}
    levels = doc["$defs"]["Levels"]
    assert set(levels["required"]) >= {"t", "seq", "h1", "h2", "type"}
    assert levels["properties"]["h1"]["minimum"] == -10.0
    ver = subprocess.run([sys.executable, "-m", "twotank_msgs", "version"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=60)
    assert ver.returncode == 0 and ver.stdout.strip() == str(SCHEMA_VERSION)
    bad = subprocess.run([sys.executable, "-m", "twotank_msgs", "nonsense"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "invalid choice" in bad.stderr


# -- keys -------------------------------------------------------------------------------------------

def test_key_builders_and_parse():
    assert keys.stream("rig-1", Stream.LEVELS) == "twotank/rig-1/levels"
    assert keys.stream("sim", "pump") == "twotank/sim/pump"
    assert keys.alive("sim", "plant_0") == "twotank/sim/alive/plant_0"
    assert keys.params("sim", "ctl") == "twotank/sim/params/ctl"
    assert keys.alive_all("sim") == "twotank/sim/alive/*"
    assert keys.everything() == "twotank/*/*"
    assert keys.ALL == "twotank/**"
    for s in Stream:
        assert keys.parse(keys.stream("lab", s)) == ("lab", s.value, None)
    assert keys.parse(keys.alive("lab", "metrics")) == ("lab", "alive", "metrics")
    assert keys.parse(keys.params("lab", "ctl")) == ("lab", "params", "ctl")


@pytest.mark.parametrize("name", ["", "a/b", "a b", "*", "**", "rig$", "é", None, 3])
def test_invalid_names_rejected(name):
    with pytest.raises(ValueError, match="invalid"):
        keys.stream(name, Stream.LEVELS)
    with pytest.raises(ValueError, match="invalid"):
        keys.alive("sim", name)
    with pytest.raises(ValueError, match="invalid"):
        keys.params("sim", name)


def test_unknown_stream_rejected():
    with pytest.raises(ValueError):
        keys.stream("sim", "levles")


@pytest.mark.parametrize("key", ["twotank/sim/levles", "other/sim/levels", "twotank/sim", "twotank/sim/alive",
                                 "twotank/sim/levels/extra", "twotank/sim/oops/agent", ""])
def test_parse_rejects_foreign_keys(key):
    with pytest.raises(ValueError):
        keys.parse(key)
