"""Key expressions, message encoding/decoding and JSON Schemas (protocol.keys, protocol.messages)."""
import json
import math
import re

import jsonschema
import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import keys
from protocol import messages as m
from protocol.keys import KeyExprError
from protocol.messages import MessageError

T = 1_234_567_890_123


def samples() -> dict[str, m.Message]:
    """One realistic instance of every message type, keyed by schema name."""
    out = [
        m.State(t_ns=T, seq=7, phase="hold", ref=m.Ref(2.1, -0.42, 2.3), u=2.08, r=2.29, beta_est=-0.41,
                beta_std=0.03, beta_int=-0.39, u_est=2.07, v_est=-0.9, r_est=2.28, X=3.14, Y=-1.23, psi=12.3,
                safety_state="armed"),
        m.TorqueCmd(t_ns=T, seq=8, tau=[0.1, 0.45, -0.23, 0.8]),
        m.Feedback(t_ns=T, seq=9, tau_meas=[0.1, 0.4, -0.2, 0.7], wheel_speed=[41.2, 55.3, 39.9, 60.1],
                   axis_state=[8, 8, 8, 1], axis_error=[0, 0, 0, 2**31]),
        m.Safety(t_ns=T, seq=10, state="tripped", reason="heartbeat lost", event="gs_timeout"),
        m.CanStats(t_ns=T, seq=11, rx_frames=1000, tx_frames=900, rx_errors={"overrun": 1, "crc": 0},
                   error_frames=2, bus_load=0.31, age_ms=[1.2, 0.8, None, 2.2, 0.4]),
        m.Event(t_ns=T, seq=12, level="warn", source="safety", text="slip limit near"),
        m.CommandReply(t_ns=T, seq=13, verb="arm", accepted=False, reason="not idle", req_seq=4,
                       req_sender="ground-station.laptop1"),
        m.Command(t_ns=T, seq=14, verb="circle", args={"u": 2.0, "r": 2.3, "dir": "ccw", "n": 3},
                  sender="ground-station.laptop1"),
        m.HilTruth(t_ns=T, seq=15, X=1.0, Y=2.0, psi=0.5, u=2.0, v=-0.9, r=2.3, beta=-0.42,
                   tau=[0.1, 0.2, 0.3, 0.4], tau_cmd=[0.1, 0.2, 0.3, 0.45]),
        m.CanFrame(t_ns=T, seq=16, id=0x00E, dlc=4, data="cdcc4c3e", dir="tx"),
    ]
    return {type(x).schema_name: x for x in out}


SAMPLES = samples()


# --- keys -----------------------------------------------------------------

def test_key_builders_and_parse_round_trip():
    assert keys.telemetry_key("car1", "state") == "drift/car1/telemetry/state"
    assert keys.cmd_key("car-2", "figure-eight") == "drift/car-2/cmd/figure-eight"
    assert keys.heartbeat_key("car1") == "drift/car1/cmd/heartbeat"
    assert keys.cmd_reply_key("car1") == "drift/car1/telemetry/cmd_reply"
    assert keys.alive_key("car1", "ground-station.laptop1") == "drift/car1/alive/ground-station.laptop1"
    assert keys.hil_truth_key("sim_0") == "hil/sim_0/truth"
    assert keys.can_frames_key("car1") == "can/car1/frames"
    assert keys.foxglove_topic("car1", "pose") == "drift/car1/foxglove/pose"
    cases = {
        keys.telemetry_key("car1", "can_stats"): ("telemetry", "car1", "can_stats"),
        keys.cmd_key("car1", "set-params"): ("cmd", "car1", "set-params"),
        keys.alive_key("v.7", "agent"): ("alive", "v.7", "agent"),
        keys.hil_truth_key("car1"): ("truth", "car1", "truth"),
        keys.can_frames_key("car1"): ("can", "car1", "frames"),
        keys.foxglove_topic("car1", "tf"): ("foxglove", "car1", "tf"),
        keys.hil_foxglove_topic("car1", "pose"): ("hil_foxglove", "car1", "pose"),
    }
    for key, want in cases.items():
        pk = keys.parse_key(key)
        assert (pk.kind, pk.vehicle_id, pk.name) == want
    for s in keys.TELEMETRY_STREAMS:
        assert keys.parse_key(keys.telemetry_key("x", s)).name == s
    for v in keys.VERBS:
        assert keys.parse_key(keys.cmd_key("x", v)).name == v


def test_wildcards():
    assert keys.telemetry_wildcard() == "drift/*/telemetry/**"
    assert keys.telemetry_wildcard("car1") == "drift/car1/telemetry/**"
    assert keys.cmd_wildcard("car1") == "drift/car1/cmd/*"
    assert keys.alive_wildcard() == "drift/*/alive/*"
    assert keys.hil_truth_wildcard() == "hil/*/truth"
    assert keys.can_frames_wildcard("c") == "can/c/frames"
    assert keys.vehicle_wildcard() == "drift/*/**"
    with pytest.raises(KeyExprError):
        keys.telemetry_wildcard("*")


@pytest.mark.parametrize("vid", ["", "a/b", "car*", "**", "$x", "car#1", "car?", "a b", "-car", ".car",
                                 "car@1", "x" * 65, "car\n", "ü"])
def test_bad_vehicle_ids_are_rejected(vid):
    with pytest.raises(KeyExprError):
        keys.validate_vehicle_id(vid)
    with pytest.raises(KeyExprError):
        keys.telemetry_key(vid, "state")


def test_bad_keys_and_names():
    with pytest.raises(KeyExprError, match="unknown telemetry stream"):
        keys.telemetry_key("car1", "statee")
    with pytest.raises(KeyExprError, match="unknown command verb"):
        keys.cmd_key("car1", "launch")
    with pytest.raises(KeyExprError):
        keys.validate_vehicle_id(7)  # type: ignore[arg-type]
    for bad in ["drift/car1/telemetry", "drift/car1/telemetry/state/x", "drift/*/telemetry/state",
                "drift/car1/telemetry/bogus", "drift/car1/cmd/launch", "hil/car1/truthy", "can//frames",
                "foo/car1/telemetry/state", ""]:
        with pytest.raises(KeyExprError):
            keys.parse_key(bad)
    assert keys.parse_key("drift/car1/telemetry/future_stream", strict=False).name == "future_stream"
    with pytest.raises(KeyExprError):
        keys.parse_key("drift/car1/telemetry/fu*ture", strict=False)


def test_streams_and_verbs_agree_with_messages():
    assert set(keys.TELEMETRY_STREAMS) == set(m.STREAM_TYPES)
    assert m.VERBS == keys.VERBS
    assert m.PHASES == ("idle", "accelerate", "pulse", "hold", "stop", "sysid")
    from vehicle_agent import controller

    assert controller.PHASES == m.PHASES


# --- round trips ----------------------------------------------------------

@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip_every_type(name):
    msg = SAMPLES[name]
    payload = msg.encode()
    assert isinstance(payload, bytes)
    assert payload == json.dumps(json.loads(payload), separators=(",", ":")).encode()  # compact
    back = m.decode(name, payload)
    assert back == msg and type(back) is type(msg)
    # stable field order = dataclass order, and the same bytes every time
    assert list(json.loads(payload)) == [k for k in type(msg).__struct_fields__ if k in json.loads(payload)]
    assert msg.encode() == payload == m.encode(back)
    # every spelling of the type resolves
    cls = type(msg)
    assert m.decode(cls, payload) == msg
    assert m.decode(cls.__name__, payload) == msg
    if cls.stream:
        assert m.decode(cls.stream, payload) == msg
        assert m.decode(keys.telemetry_key("car1", cls.stream), payload) == msg


def test_decode_by_key_for_non_telemetry():
    assert isinstance(m.decode("drift/car1/cmd/circle", SAMPLES["drift.Command"].encode()), m.Command)
    assert isinstance(m.decode("hil/car1/truth", SAMPLES["drift.HilTruth"].encode()), m.HilTruth)
    assert isinstance(m.decode("can/car1/frames", SAMPLES["drift.CanFrame"].encode()), m.CanFrame)
    with pytest.raises(MessageError, match="unknown message type"):
        m.decode("drift/car1/alive/agent", b"{}")
    with pytest.raises(MessageError, match="unknown message type"):
        m.decode("nonsense", b"{}")


def test_exact_wire_form_of_a_small_message():
    msg = m.TorqueCmd(t_ns=5, seq=1, tau=[0.1, -0.2, 0.0, 1, 1e16, 1e-7][:4])
    assert msg.encode() == b'{"t_ns":5,"seq":1,"tau":[0.1,-0.2,0.0,1]}'  # an int given stays an int on the wire
    assert m.decode("torque_cmd", msg.encode()).tau == [0.1, -0.2, 0.0, 1.0]  # and reads back as a float
    small = m.TorqueCmd(t_ns=5, seq=1, tau=[1e16, 1e-7, -0.0, 5e-324])
    assert small.encode() == b'{"t_ns":5,"seq":1,"tau":[1e16,1e-7,-0.0,5e-324]}'  # msgspec's shortest form
    fr = m.CanFrame(t_ns=1, seq=2, id=0x7FF, dlc=2, data=b"\x01\xab", dir="rx", err=False)
    assert fr.encode() == b'{"t_ns":1,"seq":2,"id":2047,"dlc":2,"data":"01ab","dir":"rx"}'
    assert m.decode("frames", fr.encode()).payload == b"\x01\xab"
    ext = m.CanFrame(t_ns=1, seq=3, id=0x1FFFFFFF, dlc=0, data="", dir="tx", ext=True)
    assert ext.encode().endswith(b',"ext":true}')
    assert m.decode("frames", b'{"t_ns":1,"seq":2,"id":1,"dlc":1,"data":"AB","dir":"rx"}').data == "ab"


def test_defaults_fill_optional_fields_on_decode():
    c = m.decode("drift.Command", b'{"t_ns":1,"seq":0,"verb":"heartbeat"}')
    assert c == m.Command(t_ns=1, seq=0, verb="heartbeat", args={}, sender="")
    r = m.decode("cmd_reply", b'{"t_ns":1,"seq":0,"verb":"stop","accepted":true,"reason":"ok"}')
    assert r.req_seq is None and r.req_sender is None
    # unknown extra fields are ignored (a newer sender)
    assert m.decode("torque_cmd", b'{"t_ns":1,"seq":0,"tau":[0,0,0,0],"new":1}').tau == [0.0, 0.0, 0.0, 0.0]


def test_numpy_inputs_encode_like_python_values():
    a = m.TorqueCmd(t_ns=np.int64(5), seq=np.uint32(1), tau=np.array([0.1, -0.2, 0.0, 1.0]))
    b = m.TorqueCmd(t_ns=5, seq=1, tau=[0.1, -0.2, 0.0, 1.0])
    assert a.encode() == b.encode()
    f32 = m.TorqueCmd(t_ns=5, seq=1, tau=np.array([0.5, 0.25, 0, 1], dtype=np.float32))
    assert json.loads(f32.encode())["tau"] == [0.5, 0.25, 0.0, 1.0]
    d = json.loads(_state(ref=m.Ref(np.float64(0), 0, 0), u=np.float32(1.5)).encode())
    assert d["ref"] == {"u": 0.0, "beta": 0.0, "r": 0.0} and d["u"] == 1.5
    fb = m.Feedback(t_ns=1, seq=1, tau_meas=(0, 0, 0, 0), wheel_speed=np.zeros(4),
                    axis_state=np.array([8, 8, 8, 8]), axis_error=[0, 0, 0, 0])
    assert json.loads(fb.encode())["axis_state"] == [8, 8, 8, 8]


# --- NaN policy -----------------------------------------------------------

def _state(**kw):
    base = dict(t_ns=1, seq=1, phase="idle", ref=m.Ref(0.0, 0.0, 0.0), u=0.0, r=0.0, beta_est=None,
                beta_std=None, beta_int=None, u_est=None, v_est=None, r_est=None, X=None, Y=None, psi=None,
                safety_state="idle")
    base.update(kw)
    return m.State(**base)


def test_nan_in_a_nullable_field_becomes_null():
    msg = _state(beta_est=math.nan, X=np.nan, beta_std=float("nan"))
    d = json.loads(msg.encode())
    assert d["beta_est"] is None and d["X"] is None and d["beta_std"] is None
    assert m.decode("state", msg.encode()).beta_est is None


@pytest.mark.parametrize("bad", [
    lambda: m.TorqueCmd(t_ns=1, seq=1, tau=[0.0, math.nan, 0.0, 0.0]),
    lambda: m.TorqueCmd(t_ns=1, seq=1, tau=[0.0, math.inf, 0.0, 0.0]),
    lambda: _state(beta_est=math.inf),
    lambda: _state(ref=m.Ref(math.nan, 0.0, 0.0)),
    lambda: m.HilTruth(t_ns=1, seq=1, X=math.nan, Y=0, psi=0, u=0, v=0, r=0, beta=0, tau=[0] * 4, tau_cmd=[0] * 4),
    lambda: m.Command(t_ns=1, seq=1, verb="set-params", args={"gain": math.nan}),
])
def test_non_finite_is_an_encode_error(bad):
    with pytest.raises(MessageError) as e:
        bad().encode()
    assert "\n" not in e.value.reason


@pytest.mark.parametrize("payload", [
    b'{"t_ns":1,"seq":1,"tau":[NaN,0,0,0]}',
    b'{"t_ns":1,"seq":1,"tau":[Infinity,0,0,0]}',
    b'{"t_ns":1,"seq":1,"tau":[-Infinity,0,0,0]}',
    b'{"t_ns":1,"seq":1,"tau":[1e999,0,0,0]}',
])
def test_non_finite_tokens_are_a_decode_error(payload):
    with pytest.raises(MessageError):
        m.decode("torque_cmd", payload)


def test_error_reasons_name_the_field():
    with pytest.raises(MessageError, match=r"drift\.TorqueCmd\.tau\[1\]: non-finite"):
        m.TorqueCmd(t_ns=1, seq=1, tau=[0.0, math.nan, 0.0, 0.0]).encode()
    with pytest.raises(MessageError, match=r"drift\.State\.ref\.u: non-finite"):
        _state(ref=m.Ref(math.nan, 0.0, 0.0)).encode()
    with pytest.raises(MessageError, match=r"drift\.State\.beta_est: non-finite float inf$"):
        _state(beta_est=math.inf).encode()
    with pytest.raises(MessageError, match=r"drift\.CanStats\.age_ms\[2\]: non-finite float -inf$"):
        m.CanStats(t_ns=1, seq=1, rx_frames=0, tx_frames=0, rx_errors={}, error_frames=0, bus_load=0.0,
                   age_ms=[None, math.nan, -math.inf]).encode()
    with pytest.raises(MessageError, match=r"drift\.Safety\.reason: None in a non-nullable field"):
        m.Safety(t_ns=1, seq=1, state="armed", reason=None, event=None).encode()
    with pytest.raises(MessageError, match=r"drift\.Command\.args\['k'\]\[1\]: non-finite"):
        m.Command(t_ns=1, seq=1, verb="set-params", args={"k": [1.0, math.inf]}).encode()
    # types, bounds, enums and lengths are checked on decode, by msgspec, and named by the path
    d = json.loads(_state(phase="hold").encode())
    with pytest.raises(MessageError, match=r"drift\.State\.phase: Invalid enum value 'drift'"):
        m.State.decode(json.dumps({**d, "phase": "drift"}))
    with pytest.raises(MessageError, match=r"drift\.Feedback\.axis_state: Expected `array` of length >= 4"):
        m.Feedback.decode(b'{"t_ns":1,"seq":1,"tau_meas":[0,0,0,0],"wheel_speed":[0,0,0,0],"axis_state":[1,2,3],'
                          b'"axis_error":[0,0,0,0]}')
    with pytest.raises(MessageError, match=r"drift\.CanStats\.rx_errors\[\.\.\.\]: Expected `int` >= 0"):
        m.CanStats.from_dict({"t_ns": 1, "seq": 1, "rx_frames": 0, "tx_frames": 0, "rx_errors": {"crc": -1},
                              "error_frames": 0, "bus_load": 0.0, "age_ms": []})


def test_null_text_in_strings_is_not_a_false_alarm():
    """The non-finite check starts only when "null" is in the bytes; a string saying null passes it."""
    ev = m.Event(t_ns=1, seq=1, level="info", source="null", text='{"x": null}')
    assert m.decode("event", ev.encode()) == ev
    s = _state(beta_est=math.nan, u=None, safety_state="null")
    assert json.loads(s.encode())["beta_est"] is None and json.loads(s.encode())["safety_state"] == "null"


# --- garbage --------------------------------------------------------------

GOOD_TC = {"t_ns": 1, "seq": 2, "tau": [0.0, 0.1, 0.2, 0.3]}


def _with(d, **kw):
    out = dict(d)
    for k, v in kw.items():
        if v is _DROP:
            out.pop(k)
        else:
            out[k] = v
    return json.dumps(out).encode()


_DROP = object()


@pytest.mark.parametrize("stream,payload,reason", [
    ("torque_cmd", b"\xff\xfe{", "not JSON"),
    ("torque_cmd", b"hello", "not JSON"),
    ("torque_cmd", b"", "not JSON"),
    ("torque_cmd", b'{"t_ns":1,', "not JSON"),
    ("torque_cmd", b'{"t_ns":1,"seq":0,"tau":[0,0,0,0]} trailing', "not JSON"),
    ("torque_cmd", b"[1,2,3]", "drift.TorqueCmd: Expected `object`, got `array`"),
    ("torque_cmd", b"null", "drift.TorqueCmd: Expected `object`, got `null`"),
    ("torque_cmd", _with(GOOD_TC, tau=_DROP), "drift.TorqueCmd.tau: missing required field"),
    ("torque_cmd", _with(GOOD_TC, t_ns="1"), "t_ns: Expected `int`, got `str`"),
    ("torque_cmd", _with(GOOD_TC, t_ns=1.0), "t_ns: Expected `int`, got `float`"),
    ("torque_cmd", _with(GOOD_TC, t_ns=-1), "t_ns: Expected `int` >= 0"),
    ("torque_cmd", _with(GOOD_TC, seq=True), "seq: Expected `int`, got `bool`"),
    ("torque_cmd", _with(GOOD_TC, tau=[0, 0, 0]), "tau: Expected `array` of length >= 4"),
    ("torque_cmd", _with(GOOD_TC, tau=[0, 0, 0, "x"]), "tau[3]: Expected `float`, got `str`"),
    ("torque_cmd", _with(GOOD_TC, tau=[0, 0, 0, None]), "tau[3]: Expected `float`, got `null`"),
    ("torque_cmd", _with(GOOD_TC, tau={"a": 1}), "tau: Expected `array`, got `object`"),
    ("drift.Command", b'{"t_ns":1,"seq":1,"verb":"launch","args":{},"sender":"x"}', "drift.Command.verb: Invalid enum value 'launch'"),
    ("drift.Command", b'{"t_ns":1,"seq":1,"verb":"arm","args":[],"sender":"x"}', "args: Expected `object`, got `array`"),
    ("cmd_reply", b'{"t_ns":1,"seq":1,"verb":"arm","accepted":1,"reason":""}', "accepted: Expected `bool`, got `int`"),
    ("event", b'{"t_ns":1,"seq":1,"level":"fatal","source":"a","text":"b"}', "level: Invalid enum value 'fatal'"),
    ("state", b'{"t_ns":1}', "seq: missing required field"),
    ("can_stats", b'{"t_ns":1,"seq":1,"rx_frames":0,"tx_frames":0,"rx_errors":{"crc":0.5},"error_frames":0,'
                  b'"bus_load":0.1,"age_ms":[]}', "rx_errors[...]: Expected `int`, got `float`"),
    ("can_stats", b'{"t_ns":1,"seq":1,"rx_frames":0,"tx_frames":0,"rx_errors":{},"error_frames":0,'
                  b'"bus_load":-0.1,"age_ms":[]}', "bus_load: Expected `float` >= 0.0"),
    ("frames", b'{"t_ns":1,"seq":1,"id":14,"dlc":4,"data":"cdcc4c","dir":"tx"}', "data: 3 bytes but dlc=4"),
    ("frames", b'{"t_ns":1,"seq":1,"id":14,"dlc":1,"data":"zz","dir":"tx"}', "data: Expected `str` matching regex"),
    ("frames", b'{"t_ns":1,"seq":1,"id":14,"dlc":9,"data":"","dir":"tx"}', "dlc: Expected `int` <= 8"),
    ("frames", b'{"t_ns":1,"seq":1,"id":4096,"dlc":0,"data":"","dir":"tx"}', "does not fit 11 bits"),
    ("frames", b'{"t_ns":1,"seq":1,"id":14,"dlc":0,"data":"","dir":"up"}', "dir: Invalid enum value 'up'"),
    ("feedback", b'{"t_ns":1,"seq":1,"tau_meas":[0,0,0,0],"wheel_speed":[0,0,0,0],"axis_state":[8,8,8,8],'
                 b'"axis_error":[0,0,0,4294967296]}', "axis_error[3]: Expected `int` <= 4294967295"),
    ("state", json.dumps({**json.loads(SAMPLES["drift.State"].encode()), "ref": {"u": 1, "beta": 0}}).encode(),
     "drift.State.ref.r: missing required field"),
])
def test_garbage_is_rejected_with_a_one_line_reason(stream, payload, reason):
    with pytest.raises(MessageError) as e:
        m.decode(stream, payload)
    assert reason in e.value.reason
    assert "\n" not in e.value.reason and e.value.reason == str(e.value)


def test_decode_rejects_non_bytes_payload():
    with pytest.raises(MessageError, match="payload must be bytes"):
        m.decode("state", 12)  # type: ignore[arg-type]
    assert m.decode("torque_cmd", memoryview(b'{"t_ns":1,"seq":0,"tau":[0,0,0,0]}')).t_ns == 1
    assert m.decode("torque_cmd", bytearray(b'{"t_ns":1,"seq":0,"tau":[0,0,0,0]}')).t_ns == 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.sampled_from(sorted(m.TYPE_ALIASES)))
def test_random_bytes_only_ever_raise_message_error(payload, stream):
    try:
        m.decode(stream, payload)
    except MessageError as e:
        assert "\n" not in e.reason


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=5),
    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=6), c, max_size=5), max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(SAMPLES)), st.data())
def test_mutated_messages_decode_or_raise_message_error(name, data):
    """Replace one field with arbitrary JSON: decode succeeds only if the schema accepts it too."""
    d = json.loads(SAMPLES[name].encode())
    key = data.draw(st.sampled_from(sorted(d)))
    d[key] = data.draw(_json_values)
    payload = json.dumps(d).encode()
    validator = jsonschema.Draft202012Validator(m.json_schema(name))
    try:
        msg = m.decode(name, payload)
    except MessageError:
        return
    # accepted by decode -> accepted by the schema, and re-encodes to an equal message
    validator.validate(json.loads(payload))
    assert m.decode(name, msg.encode()) == msg


# --- JSON Schemas ---------------------------------------------------------

@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_schemas_are_valid_and_validate_encoded_messages(name):
    schema = m.json_schema(name)
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["title"] == name and schema["$schema"] == m.JSON_SCHEMA_DIALECT
    cls = m.message_type(name)
    assert list(schema["properties"]) == list(cls.__struct_fields__)
    assert {"t_ns", "seq"} <= set(schema["required"])
    v = jsonschema.Draft202012Validator(schema)
    v.validate(json.loads(SAMPLES[name].encode()))
    # and rejects what the decoder rejects, for the generic checks
    d = json.loads(SAMPLES[name].encode())
    for bad in ({**d, "t_ns": -1}, {**d, "seq": "1"}, {k: x for k, x in d.items() if k != "t_ns"}):
        assert not v.is_valid(bad)
        with pytest.raises(MessageError):
            m.decode(name, json.dumps(bad).encode())


def test_schema_details():
    s = m.json_schema("state")
    assert sorted(s["properties"]["phase"]["enum"]) == sorted(m.PHASES)
    assert s["properties"]["beta_est"]["anyOf"] == [{"type": "number"}, {"type": "null"}]
    assert s["properties"]["ref"]["required"] == ["u", "beta", "r"]
    assert "[rad]" in s["properties"]["beta_est"]["description"]
    tc = m.json_schema("torque_cmd")["properties"]["tau"]
    assert (tc["minItems"], tc["maxItems"], tc["items"]["type"]) == (4, 4, "number")
    cmd = m.json_schema("drift.Command")
    assert sorted(cmd["properties"]["verb"]["enum"]) == sorted(keys.VERBS)
    assert set(cmd["required"]) == {"t_ns", "seq", "verb"}
    # copies: mutating one does not change the next
    s["title"] = "x"
    assert m.json_schema("state")["title"] == "drift.State"
    nulls = _state()
    jsonschema.Draft202012Validator(m.json_schema("state")).validate(json.loads(nulls.encode()))


# --- Foxglove -------------------------------------------------------------

def test_foxglove_helpers_validate_against_foxglove_schemas():
    t_ns = 12_345_678_901
    pose = m.pose_in_frame(t_ns, 1.5, -2.0, math.pi / 2)
    assert pose["timestamp"] == {"sec": 12, "nsec": 345_678_901}
    assert pose["pose"]["position"] == {"x": 1.5, "y": -2.0, "z": 0.0}
    q = pose["pose"]["orientation"]
    assert q["x"] == 0.0 and q["y"] == 0.0
    assert q["z"] == pytest.approx(math.sqrt(0.5)) and q["w"] == pytest.approx(math.sqrt(0.5))
    tf = m.frame_transform(t_ns, 1.5, -2.0, -math.pi)
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "base_link")
    assert tf["rotation"]["z"] == pytest.approx(-1.0) and tf["rotation"]["w"] == pytest.approx(0.0, abs=1e-15)
    log = m.log_from_event(SAMPLES["drift.Event"])
    assert log["level"] == 3 and log["name"] == "safety" and log["message"] == "slip limit near"
    assert m.foxglove_log(0, "error", "x")["level"] == 4
    assert m.foxglove_log(0, "FATAL", "x")["level"] == 5
    for name, msg in [("foxglove.PoseInFrame", pose), ("foxglove.FrameTransform", tf), ("foxglove.Log", log)]:
        schema = m.json_schema(name)
        jsonschema.Draft202012Validator.check_schema(schema)
        jsonschema.Draft202012Validator(schema).validate(msg)
        assert set(msg) == set(schema["properties"])
    assert not jsonschema.Draft202012Validator(m.FOXGLOVE_LOG).is_valid({**log, "level": 9})
    with pytest.raises(MessageError):
        m.pose_in_frame(-1, 0, 0, 0)
    with pytest.raises(MessageError):
        m.pose_in_frame(0, math.nan, 0, 0)
    with pytest.raises(MessageError):
        m.foxglove_log(0, "loud", "x")


def test_foxglove_schema_layout():
    p = m.FOXGLOVE_POSE_IN_FRAME["properties"]
    assert list(p) == ["timestamp", "frame_id", "pose"]
    assert list(p["pose"]["properties"]) == ["position", "orientation"]
    assert list(p["pose"]["properties"]["orientation"]["properties"]) == ["x", "y", "z", "w"]
    assert list(m.FOXGLOVE_FRAME_TRANSFORM["properties"]) == [
        "timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"]
    assert list(m.FOXGLOVE_LOG["properties"]) == ["timestamp", "level", "message", "name", "file", "line"]
    assert [c["const"] for c in m.FOXGLOVE_LOG["properties"]["level"]["oneOf"]] == [0, 1, 2, 3, 4, 5]




# --- the non-finite rule on every float of every message, against the schema --

def _float_slots(value, path=()):
    """Paths (attribute names / list indices) of every float in a message."""
    if isinstance(value, float):
        yield path
    elif isinstance(value, list):
        for i, x in enumerate(value):
            yield from _float_slots(x, path + (i,))
    elif isinstance(value, m.Record):
        for name in value.__struct_fields__:
            yield from _float_slots(getattr(value, name), path + (name,))


def _replaced(value, path, new):
    if not path:
        return new
    head, rest = path[0], path[1:]
    if isinstance(value, list):
        return [_replaced(x, rest, new) if i == head else x for i, x in enumerate(value)]
    return msgspec.structs.replace(value, **{head: _replaced(getattr(value, head), rest, new)})


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_nan_is_null_exactly_where_the_schema_allows_null_and_inf_never(name):
    validator = jsonschema.Draft202012Validator(m.json_schema(name))
    slots = list(_float_slots(SAMPLES[name]))
    assert slots or name in ("drift.Safety", "drift.Event", "drift.CommandReply", "drift.CanFrame", "drift.Command")
    for path in slots:
        where = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path)
        for inf in (math.inf, -math.inf):
            with pytest.raises(MessageError, match=re.escape(f"{name}{where}: non-finite float")):
                _replaced(SAMPLES[name], path, inf).encode()
        nan = _replaced(SAMPLES[name], path, math.nan)
        try:
            payload = nan.encode()
        except MessageError as e:
            assert e.reason == f"{name}{where}: non-finite float nan in a non-nullable field"
            with_null = json.loads(SAMPLES[name].encode())
            node = with_null
            for p in path[:-1]:
                node = node[p]
            node[path[-1]] = None
            assert not validator.is_valid(with_null), where  # the schema says not nullable too
        else:
            validator.validate(json.loads(payload))  # null there is valid
            assert m.decode(name, payload) == _replaced(SAMPLES[name], path, None)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=4, max_size=4),
       st.integers(0, 2**63 - 1))
def test_every_finite_float_round_trips_exactly(tau, t_ns):
    msg = m.TorqueCmd(t_ns=t_ns, seq=0, tau=tau)
    back = m.decode("torque_cmd", msg.encode())
    assert back == msg and [math.copysign(1, x) for x in back.tau] == [math.copysign(1, x) for x in tau]
    assert json.loads(msg.encode())["tau"] == tau  # Python's json reads msgspec's float text the same


def test_dumps_refuses_non_finite_like_json_did():
    assert m.dumps({"a": [1.5, None], "b": "null"}) == b'{"a":[1.5,null],"b":"null"}'
    for bad in ({"a": math.nan}, {"a": [0.0, {"b": math.inf}]}):
        with pytest.raises(ValueError, match="non-finite"):
            m.dumps(bad)
    with pytest.raises(TypeError):
        m.dumps({"a": object()})
    assert m.pose_in_frame_json(5, 1.0, 2.0, 0.0) == m.dumps(m.pose_in_frame(5, 1.0, 2.0, 0.0))


def test_can_frame_json_is_the_frame_encoding():
    for err in (False, True):
        want = m.CanFrame(t_ns=3, seq=4, id=0x123, dlc=2, data=b"\xab\xcd", dir="rx", err=err).encode()
        assert m.can_frame_json(3, 4, 0x123, b"\xab\xcd", "rx", err) == want
    with pytest.raises(MessageError, match="does not fit 11 bits"):
        m.CanFrame(t_ns=3, seq=4, id=0x800, dlc=0, data="", dir="rx")


_ODD = [None, math.nan, math.inf, -math.inf, 0.5, "null", "x null", 3, [None, math.nan], [math.inf, 1.0], [1.0] * 5]


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(sorted(SAMPLES)), st.data())
def test_null_token_count_shortcut_agrees_with_the_full_walk(name, data):
    """encode() counts null tokens to skip its checks; it must reject exactly what the full walk rejects."""
    from protocol.codec import check_value

    base = SAMPLES[name]
    fields = base.__struct_fields__
    changes = {f: data.draw(st.sampled_from(_ODD)) for f in data.draw(st.sets(st.sampled_from(fields), max_size=3))}
    msg = msgspec.structs.replace(base, **changes) if name != "drift.CanFrame" else base
    want = check_value(type(msg)._null_plan.info, msg)
    try:
        msg.encode()
    except MessageError as e:
        assert want is not None and e.reason == name + want, changes
    else:
        assert want is None, (changes, want)
