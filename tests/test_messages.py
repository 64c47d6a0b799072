"""Key expressions, message encoding/decoding and JSON Schemas (protocol.keys, protocol.messages)."""
import json
import math

import jsonschema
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
    assert list(json.loads(payload)) == [k for k in type(msg)._fields if k in json.loads(payload)]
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
    msg = m.TorqueCmd(t_ns=5, seq=1, tau=[0.1, -0.2, 0.0, 1])
    assert msg.encode() == b'{"t_ns":5,"seq":1,"tau":[0.1,-0.2,0.0,1.0]}'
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
    d = json.loads(_state(ref=(np.float64(0), 0, 0), u=np.float32(1.5)).encode())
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
    with pytest.raises(MessageError, match=r"drift\.State\.phase: 'drift' is not one of idle\|"):
        _state(phase="drift").encode()
    with pytest.raises(MessageError, match=r"drift\.Feedback\.axis_state: expected 4 elements, got 3"):
        m.Feedback(t_ns=1, seq=1, tau_meas=[0] * 4, wheel_speed=[0] * 4, axis_state=[1, 2, 3],
                   axis_error=[0] * 4).encode()
    with pytest.raises(MessageError, match=r"drift\.CanStats\.rx_errors\['crc'\]: -1 is below the minimum 0"):
        m.CanStats(t_ns=1, seq=1, rx_frames=0, tx_frames=0, rx_errors={"crc": -1}, error_frames=0,
                   bus_load=0.0, age_ms=[]).encode()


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
    ("torque_cmd", b"\xff\xfe{", "not valid UTF-8"),
    ("torque_cmd", b"hello", "not JSON"),
    ("torque_cmd", b"", "not JSON"),
    ("torque_cmd", b'{"t_ns":1,', "not JSON"),
    ("torque_cmd", b'{"t_ns":1} trailing', "not JSON"),
    ("torque_cmd", b"[1,2,3]", "expected a JSON object, got array"),
    ("torque_cmd", b"null", "expected a JSON object, got null"),
    ("torque_cmd", _with(GOOD_TC, tau=_DROP), "tau: missing required field"),
    ("torque_cmd", _with(GOOD_TC, t_ns="1"), "t_ns: expected integer, got string"),
    ("torque_cmd", _with(GOOD_TC, t_ns=1.0), "t_ns: expected integer, got number"),
    ("torque_cmd", _with(GOOD_TC, t_ns=-1), "t_ns: -1 is below the minimum 0"),
    ("torque_cmd", _with(GOOD_TC, seq=True), "seq: expected integer, got boolean"),
    ("torque_cmd", _with(GOOD_TC, tau=[0, 0, 0]), "tau: expected 4 elements, got 3"),
    ("torque_cmd", _with(GOOD_TC, tau=[0, 0, 0, "x"]), "tau[3]: expected number, got string"),
    ("torque_cmd", _with(GOOD_TC, tau=[0, 0, 0, None]), "tau[3]: expected number, got null"),
    ("torque_cmd", _with(GOOD_TC, tau={"a": 1}), "tau: expected array, got object"),
    ("drift.Command", b'{"t_ns":1,"seq":1,"verb":"launch","args":{},"sender":"x"}', "verb: 'launch' is not one of"),
    ("drift.Command", b'{"t_ns":1,"seq":1,"verb":"arm","args":[],"sender":"x"}', "args: expected an object"),
    ("cmd_reply", b'{"t_ns":1,"seq":1,"verb":"arm","accepted":1,"reason":""}', "accepted: expected boolean"),
    ("event", b'{"t_ns":1,"seq":1,"level":"fatal","source":"a","text":"b"}', "level: 'fatal' is not one of"),
    ("state", b'{"t_ns":1}', "seq: missing required field"),
    ("can_stats", b'{"t_ns":1,"seq":1,"rx_frames":0,"tx_frames":0,"rx_errors":{"crc":0.5},"error_frames":0,'
                  b'"bus_load":0.1,"age_ms":[]}', "rx_errors['crc']: expected integer"),
    ("can_stats", b'{"t_ns":1,"seq":1,"rx_frames":0,"tx_frames":0,"rx_errors":{},"error_frames":0,'
                  b'"bus_load":-0.1,"age_ms":[]}', "bus_load: -0.1 is below the minimum 0.0"),
    ("frames", b'{"t_ns":1,"seq":1,"id":14,"dlc":4,"data":"cdcc4c","dir":"tx"}', "data: 3 bytes but dlc=4"),
    ("frames", b'{"t_ns":1,"seq":1,"id":14,"dlc":1,"data":"zz","dir":"tx"}', "data: must be an even-length hex"),
    ("frames", b'{"t_ns":1,"seq":1,"id":14,"dlc":9,"data":"","dir":"tx"}', "dlc: 9 is above the maximum 8"),
    ("frames", b'{"t_ns":1,"seq":1,"id":4096,"dlc":0,"data":"","dir":"tx"}', "does not fit 11 bits"),
    ("frames", b'{"t_ns":1,"seq":1,"id":14,"dlc":0,"data":"","dir":"up"}', "dir: 'up' is not one of rx|tx"),
    ("feedback", b'{"t_ns":1,"seq":1,"tau_meas":[0,0,0,0],"wheel_speed":[0,0,0,0],"axis_state":[8,8,8,8],'
                 b'"axis_error":[0,0,0,4294967296]}', "axis_error[3]: 4294967296 is above the maximum"),
    ("state", json.dumps({**json.loads(SAMPLES["drift.State"].encode()), "ref": {"u": 1, "beta": 0}}).encode(),
     "ref.r: missing required field"),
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
    assert list(schema["properties"]) == list(cls._fields)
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
    assert s["properties"]["phase"]["enum"] == list(m.PHASES)
    assert s["properties"]["beta_est"]["type"] == ["number", "null"]
    assert s["properties"]["ref"]["required"] == ["u", "beta", "r"]
    assert "[rad]" in s["properties"]["beta_est"]["description"]
    tc = m.json_schema("torque_cmd")["properties"]["tau"]
    assert (tc["minItems"], tc["maxItems"], tc["items"]["type"]) == (4, 4, "number")
    cmd = m.json_schema("drift.Command")
    assert cmd["properties"]["verb"]["enum"] == list(keys.VERBS)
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


# --- fast text encoders: exactly the bytes of the checked path -------------
#
# Every message class's encode() is a generated text encoder; _encode_checked
# is the reference (wire dict -> json's encoder). They must agree on every
# input: the same bytes, or the same MessageError.

EDGE_FLOATS = [0.0, -0.0, 1.0, -1.0, 0.1, -0.42, 1 / 3, 2.0 ** 53, 2.0 ** 53 + 2, 1e15, 1e16, 9.999999999999999e15,
               1e-4, 1e-5, 1e-7, 1e22, 1e23, 1.7976931348623157e308, -1.7976931348623157e308, 5e-324, -5e-324,
               2.2250738585072014e-308, 123456789.123456789, 0.30000000000000004, math.pi, 4.0e-320]
JUNK = [math.nan, -math.nan, math.inf, -math.inf, None, True, False, 0, 1, -1, 7, 2 ** 63 - 1, 2 ** 63, -2 ** 63,
        10 ** 30, "", "hold", "x\u00e9\u2028\"\\\x00", b"ab", bytearray(b"\x01"), [], [1.0], [0.0] * 4, (0.0,) * 4,
        [0.0] * 5, [math.nan] * 4, [None] * 4, [1, 2, 3, 4], [True] * 4, {}, {"a": 1}, {1: 2}, {"a": math.nan},
        {"a": [1, {"b": None}]}, np.float64(0.1), np.float64(math.nan), np.float32(0.1), np.int64(3), np.uint8(4),
        np.bool_(True), np.array([0.5, 0.25, 0.0, 1.0]), np.zeros(4, dtype=np.float32), np.array(1.0),
        np.array([1, 2, 3, 4]), m.Ref(1.0, 2.0, 3.0), m.Ref(math.nan, 0.0, 0.0), (1.0, 2.0, 3.0), object()]


def _finite_floats(lo=None):
    f = st.floats(allow_nan=False, allow_infinity=False, min_value=lo)
    edge = [x for x in EDGE_FLOATS if lo is None or x >= lo]
    return st.one_of(f, st.sampled_from(edge), st.sampled_from(edge).map(np.float64), f.map(np.float64))


def _valid(hint, meta):
    """A strategy of wire-ready values for a field (mostly what the fast path takes)."""
    import typing

    inner, nullable = m._unwrap_optional(hint)
    origin = typing.get_origin(inner)
    lo, hi = meta.get("min"), meta.get("max")
    if inner is float:
        s = _finite_floats(lo)
    elif inner is int:
        s = st.integers(int(lo) if lo is not None else -2 ** 70, int(hi) if hi is not None else 2 ** 70)
    elif inner is bool:
        s = st.booleans()
    elif inner is str:
        s = st.text(max_size=12)
    elif origin is typing.Literal:
        s = st.sampled_from(typing.get_args(inner))
    elif origin is list:
        (ih,) = typing.get_args(inner)
        item = _valid(ih, {"min": meta.get("item_min"), "max": meta.get("item_max")})
        n = meta.get("length")
        s = st.lists(item, min_size=n or 0, max_size=n or 6)
        s = st.one_of(s, s.map(tuple))
    elif origin is dict:
        _, vh = typing.get_args(inner)
        if vh is typing.Any:
            json_leaf = st.one_of(st.none(), st.booleans(), st.integers(), _finite_floats(), st.text(max_size=5))
            v = st.recursive(json_leaf, lambda c: st.one_of(st.lists(c, max_size=3),
                                                           st.dictionaries(st.text(max_size=4), c, max_size=3)),
                             max_leaves=6)
        else:
            v = _valid(vh, {"min": meta.get("item_min"), "max": meta.get("item_max")})
        s = st.dictionaries(st.text(max_size=6), v, max_size=4)
    elif isinstance(inner, type) and issubclass(inner, m._Struct):
        s = st.builds(inner, *[_valid(c_hint, c_meta) for c_hint, c_meta in _hints(inner)])
    else:
        raise AssertionError(hint)
    return st.one_of(st.none(), s) if nullable else s


def _hints(cls):
    import dataclasses
    import typing

    h = typing.get_type_hints(cls)
    return [(h[f.name], dict(f.metadata)) for f in dataclasses.fields(cls)]


def _outcome(f):
    try:
        return ("bytes", f())
    except MessageError as e:
        return ("MessageError", str(e))
    except Exception as e:  # noqa: BLE001 - whatever the checked path raises, the fast one must too
        return (type(e).__name__, str(e))


def _assert_same(cls, values: dict):
    import dataclasses

    msg = cls(**values)
    want = _outcome(msg._encode_checked)
    assert _outcome(msg.encode) == want, (cls.__name__, values)
    fresh = dict(values)  # json_bytes builds nothing, but the fallback builds the message from these
    assert _outcome(lambda: cls.json_bytes(**fresh)) == _outcome(lambda: cls(**values)._encode_checked())
    return want[0] == "bytes", cls._fast_text(*(getattr(msg, f.name) for f in dataclasses.fields(cls)))


CLASSES = sorted(m.MESSAGE_TYPES.values(), key=lambda c: c.schema_name)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(CLASSES), st.data())
def test_fast_encoder_matches_checked_on_valid_values(cls, data):
    import dataclasses

    vals = {f.name: data.draw(_valid(h, meta), label=f.name)
            for f, (h, meta) in zip(dataclasses.fields(cls), _hints(cls))}
    if cls is m.CanFrame and data.draw(st.booleans(), label="consistent frame"):
        vals.update(ext=False, rtr=False, err=data.draw(st.booleans()), id=data.draw(st.integers(0, 0x7FF)))
        vals["data"] = data.draw(st.binary(max_size=8)).hex()
        vals["dlc"] = len(vals["data"]) // 2
    ok, fast = _assert_same(cls, vals)
    if ok and cls is not m.CanFrame:
        assert fast is not m._FAIL_  # wire-ready values really took the fast path (float64 included)


@settings(max_examples=600, deadline=None)
@given(st.sampled_from(sorted(SAMPLES)), st.data())
def test_fast_encoder_matches_checked_on_edge_and_junk_values(name, data):
    """One or two fields of a valid message replaced by edge values and junk of every kind."""
    import dataclasses

    base = SAMPLES[name]
    cls = type(base)
    vals = {f.name: getattr(base, f.name) for f in dataclasses.fields(cls)}
    pool = st.one_of(st.sampled_from(JUNK), st.sampled_from(EDGE_FLOATS), _finite_floats(),
                     st.lists(st.one_of(st.sampled_from(EDGE_FLOATS + JUNK[:16]), _finite_floats()),
                              min_size=3, max_size=5))
    for _ in range(data.draw(st.integers(1, 2))):
        vals[data.draw(st.sampled_from(sorted(vals)))] = data.draw(pool)
    _assert_same(cls, vals)


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_fast_encoder_is_taken_for_the_samples(name):
    import dataclasses

    msg = SAMPLES[name]
    fast = type(msg)._fast_text(*(getattr(msg, f.name) for f in dataclasses.fields(type(msg))))
    assert fast == msg._encode_checked() == msg.encode()


def test_fast_encoder_edge_texts():
    """The texts themselves, for the cases that differ between float printers."""
    t = m.TorqueCmd(t_ns=0, seq=0, tau=[-0.0, 1e16, 5e-324, np.float64(1e-7)])
    assert t.encode() == b'{"t_ns":0,"seq":0,"tau":[-0.0,1e+16,5e-324,1e-07]}' == t._encode_checked()
    s = _state(beta_std=-0.0, u=None, phase="hold", safety_state="\u00e9\"")
    assert s.encode() == s._encode_checked() and b'"beta_std":-0.0' in s.encode()
    assert b'"safety_state":"\\u00e9\\""' in s.encode()
    with pytest.raises(MessageError, match=r"beta_std: -1\.0 is below the minimum 0\.0"):
        _state(beta_std=-1.0).encode()
    with pytest.raises(MessageError, match=r"State\.u: non-finite"):
        m.State.json_bytes(**{**{f: getattr(s, f) for f in m.State._fields}, "u": math.inf})
    r = m.CommandReply(t_ns=1, seq=2, verb="arm", accepted=True, reason="ok")
    assert r.encode() == b'{"t_ns":1,"seq":2,"verb":"arm","accepted":true,"reason":"ok"}' == r._encode_checked()
    f = m.CanFrame.json_bytes(t_ns=1, seq=2, id=0x123, dlc=2, data=b"\xab\xcd", dir="rx", err=True)
    assert f == m.CanFrame(1, 2, 0x123, 2, "abcd", "rx", err=True)._encode_checked()


@settings(max_examples=400, deadline=None)
@given(st.one_of(st.integers(-5, 2 ** 64), st.sampled_from(JUNK)),
       *[st.one_of(_finite_floats(), st.sampled_from(EDGE_FLOATS + JUNK)) for _ in range(3)],
       st.one_of(st.just("world"), st.text(max_size=6), st.sampled_from(JUNK)))
def test_pose_in_frame_json_matches_the_dict_path(t_ns, X, Y, psi, frame_id):
    assert _outcome(lambda: m.pose_in_frame_json(t_ns, X, Y, psi, frame_id)) == \
        _outcome(lambda: m._dumps_ascii(m.pose_in_frame(t_ns, X, Y, psi, frame_id)))


def test_memoized_numbers_print_exactly_as_repr():
    """fld(memo=True) fields look their text up in a shared table: zeros (0.0 == -0.0) never go in it."""
    m._MEMO.clear()
    for v in [0.0, -0.0, 1e16, 5e-324, 0.1, 0.1, -0.0, 0.0, 2.0 ** 60, -1e-7]:
        t = m.TorqueCmd(t_ns=0, seq=0, tau=[v, -v, np.float64(v), v])
        assert t.encode() == t._encode_checked()
        want = m._dumps_ascii(m.pose_in_frame(3, v, -v, 0.5))
        assert m.pose_in_frame_json(3, v, -v, 0.5) == want
    assert 0.0 not in m._MEMO and m._MEMO[0.1] == "0.1" and m._MEMO[1e16] == "1e+16"
    assert b"[-0.0,0.0,-0.0,-0.0]" in m.TorqueCmd(t_ns=0, seq=0, tau=[-0.0, 0.0, -0.0, -0.0]).encode()
    for i in range(m._MEMO_MAX + 10):
        assert m._memo_repr(i + 0.5) == repr(i + 0.5)
    assert 0 < len(m._MEMO) <= m._MEMO_MAX
