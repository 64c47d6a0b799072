"""Telemetry and command messages: msgspec Structs, their JSON encoding and JSON Schemas.

One definition per message: the Struct fields (type, unit, bounds, array
length, nullability) are what msgspec encodes, validates on decode and
turns into the JSON Schema that Foxglove and the `mcap` tools see, so the
wire format, the checks and the schema cannot drift apart.

Encoding rules (the logs and every consumer depend on them):

- Compact UTF-8 JSON (no spaces), fields in declaration order, so the same
  message always encodes to the same bytes. Floats are written in
  msgspec's shortest round-trip form (``1e-7``, ``1e16``); a float field
  given a Python int is written as that integer, and an integer is
  accepted for a float field on decode (it reads back as a float).
- Non-finite floats never appear on the wire. NaN means "not available" and
  is encoded as ``null`` -- allowed only in fields whose schema says
  nullable (estimator outputs, dead-reckoned pose, ...); in Python a null
  field reads back as ``None``, not NaN. NaN or None in a non-nullable
  field, or +-inf anywhere, is an encode error (MessageError). On decode,
  ``NaN`` / ``Infinity`` tokens and overflowing literals (1e999) are
  rejected.
- Unknown extra fields are ignored on decode (a newer sender may add
  fields); missing required fields, wrong JSON types, out-of-range values,
  wrong array lengths and unknown enum values raise MessageError. Types and
  bounds are checked on decode (by msgspec, in C); encode checks only the
  non-finite rule above -- every consumer decodes what it receives.
- Fields with a default are left out of the JSON when at their default
  (the CAN frame flags, the command reply's request id, CanStats' newer
  counters); drift.Command always writes all its fields.

Every message carries ``t_ns`` (sender monotonic clock, ns) and ``seq``
(per-stream sequence number of the sender), both non-negative integers.
"""
import copy
import json
import typing
from typing import Annotated, Any, ClassVar, Literal, Optional, Union

import msgspec
import msgspec.inspect as _mi
from msgspec import Meta

from protocol import keys
from protocol.codec import MessageError, NullPlan, dumps, encode_json, parse_json, validation_reason
from protocol.foxglove import (EVENT_TO_FOXGLOVE_LEVEL, FOXGLOVE_FRAME_TRANSFORM, FOXGLOVE_LOG, FOXGLOVE_LOG_LEVELS,
                               FOXGLOVE_POSE_IN_FRAME, FOXGLOVE_SCHEMAS, foxglove_log, foxglove_time, frame_transform,
                               log_from_event, pose_in_frame, pose_in_frame_json, yaw_quaternion)

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
SCHEMA_ENCODING = "jsonschema"  # MCAP well-known schema encoding
MESSAGE_ENCODING = "json"  # MCAP well-known message encoding

UINT32_MAX = 2**32 - 1
INT64_MAX = 2**63 - 1


# --- message base ---------------------------------------------------------

class Record(msgspec.Struct, omit_defaults=True):
    """Base of every message and nested record."""


class Message(Record):
    """A top-level message: has a schema name, maybe a telemetry stream."""

    schema_name: ClassVar[str]
    stream: ClassVar[Optional[str]]  # telemetry stream name, if it is one
    schema_json: ClassVar[bytes]  # the JSON Schema's text, what goes into MCAP
    _decoder: ClassVar[msgspec.json.Decoder]
    _null_plan: ClassVar[NullPlan]

    def encode(self) -> bytes:
        """The compact JSON bytes of this message (MessageError for a non-finite or None value it may not hold)."""
        try:
            data = encode_json(self)
        except (TypeError, ValueError, OverflowError) as e:
            raise MessageError(f"{self.schema_name}: cannot encode as JSON: {e}") from None
        if b"null" in data:  # a None, or a NaN/inf msgspec wrote as null (protocol.codec.NullPlan)
            bad = self._null_plan.broken(self, data, self._decoder)
            if bad:
                raise MessageError(self.schema_name + bad)
        return data

    @classmethod
    def json_bytes(cls, *args: Any, **fields: Any) -> bytes:
        """cls(*args, **fields).encode(): for logging paths that only need the bytes."""
        return cls(*args, **fields).encode()

    def to_dict(self) -> dict:
        """The JSON-native dict as it goes on the wire (defaults left out as in encode())."""
        return msgspec.json.decode(self.encode())

    @classmethod
    def from_dict(cls, d: Any):
        """Validate a JSON-native dict (e.g. from json.loads) as this message."""
        try:
            return msgspec.convert(d, cls)
        except msgspec.ValidationError as e:
            raise MessageError(validation_reason(cls.schema_name, e)) from None

    @classmethod
    def decode(cls, payload: Union[bytes, bytearray, memoryview, str]):
        """Parse and validate payload as this message; MessageError on any garbage."""
        try:
            return cls._decoder.decode(payload)
        except msgspec.ValidationError as e:
            raise MessageError(validation_reason(cls.schema_name, e)) from None
        except msgspec.DecodeError as e:
            raise MessageError(f"{cls.schema_name}: not JSON ({e})") from None
        except TypeError:
            raise MessageError(f"{cls.schema_name}: payload must be bytes or str, "
                               f"got {type(payload).__name__}") from None

    @classmethod
    def json_schema(cls) -> dict:
        """A fresh copy of this message's JSON Schema (safe to mutate)."""
        return json.loads(cls.schema_json)


MESSAGE_TYPES: dict[str, type[Message]] = {}  # schema name -> class
STREAM_TYPES: dict[str, type[Message]] = {}  # telemetry stream -> class


def _message(schema_name: str, stream: Optional[str] = None):
    """Register a Message class under its schema name (and telemetry stream)."""

    def wrap(cls: type[Message]) -> type[Message]:
        cls.schema_name = schema_name
        cls.stream = stream
        cls._decoder = msgspec.json.Decoder(cls)
        cls._null_plan = NullPlan(_mi.type_info(cls))
        MESSAGE_TYPES[schema_name] = cls
        if stream is not None:
            STREAM_TYPES[stream] = cls
        return cls

    return wrap


# --- field types ----------------------------------------------------------

def D(desc: str, unit: Optional[str] = None, *, length: Optional[int] = None, **bounds: Any) -> Meta:
    """A field's Meta: description "desc [unit]", bounds (ge=, le=, pattern=) and a fixed array length.

    Bounds here constrain the annotated type itself; a nullable bounded
    field bounds the inner type: Annotated[Optional[NonNegFloat], D(...)].
    """
    if length is not None:
        bounds.update(min_length=length, max_length=length)
    return Meta(description=f"{desc} [{unit}]" if unit else desc, **bounds)


Phase = Literal["idle", "accelerate", "pulse", "hold", "stop", "sysid"]
Level = Literal["info", "warn", "error"]
Direction = Literal["rx", "tx"]
Verb = Literal[keys.VERBS]  # the verbs are defined once, in protocol.keys

PHASES: tuple[str, ...] = typing.get_args(Phase)
LEVELS: tuple[str, ...] = typing.get_args(Level)
VERBS: tuple[str, ...] = keys.VERBS

Count = Annotated[int, Meta(ge=0)]
NonNegFloat = Annotated[float, Meta(ge=0.0)]
Ns = Annotated[int, D("sender monotonic clock", "ns", ge=0, le=INT64_MAX)]
Seq = Annotated[int, D("sender sequence number for this stream", ge=0, le=INT64_MAX)]
Torques = Annotated[list[float], D("commanded wheel torque FL, FR, RL, RR", "N m", length=4)]


# --- messages -------------------------------------------------------------

class Ref(Record):
    """Active controller reference (the next hold's while pulsing)."""

    u: Annotated[float, D("reference longitudinal speed", "m/s")]
    beta: Annotated[float, D("reference sideslip angle", "rad")]
    r: Annotated[float, D("reference yaw rate, >0 counter-clockwise", "rad/s")]


@_message("drift.State", "state")
class State(Message):
    """Controller and estimator state, one per control period.

    Estimator and pose fields are null until the estimator / dead reckoning
    has produced a value; u and r are null before the first wheel-speed /
    IMU frames arrived.
    """

    t_ns: Ns
    seq: Seq
    phase: Annotated[Phase, D("controller phase")]
    ref: Annotated[Ref, D("controller reference")]
    u: Annotated[Optional[float], D("measured longitudinal speed (wheel odometry)", "m/s")]
    r: Annotated[Optional[float], D("measured yaw rate (gyro, bias-corrected)", "rad/s")]
    beta_est: Annotated[Optional[float], D("estimated sideslip angle", "rad")]
    beta_std: Annotated[Optional[NonNegFloat], D("estimator 1-sigma of beta", "rad")]
    beta_int: Annotated[Optional[float], D("integrator (baseline) sideslip estimate", "rad")]
    u_est: Annotated[Optional[float], D("estimated longitudinal speed", "m/s")]
    v_est: Annotated[Optional[float], D("estimated lateral speed", "m/s")]
    r_est: Annotated[Optional[float], D("estimated yaw rate", "rad/s")]
    X: Annotated[Optional[float], D("dead-reckoned world x", "m")]
    Y: Annotated[Optional[float], D("dead-reckoned world y", "m")]
    psi: Annotated[Optional[float], D("dead-reckoned heading", "rad")]
    safety_state: Annotated[str, D("safety supervisor state")]


@_message("drift.TorqueCmd", "torque_cmd")
class TorqueCmd(Message):
    """Wheel torques commanded this control period, FL, FR, RL, RR."""

    t_ns: Ns
    seq: Seq
    tau: Torques


@_message("drift.Feedback", "feedback")
class Feedback(Message):
    """Latest motor-controller feedback per wheel, FL, FR, RL, RR."""

    t_ns: Ns
    seq: Seq
    tau_meas: Annotated[list[float], D("measured wheel torque", "N m", length=4)]
    wheel_speed: Annotated[list[float], D("wheel angular speed", "rad/s", length=4)]
    axis_state: Annotated[list[Annotated[int, Meta(ge=0, le=255)]], D("ODrive axis state", length=4)]
    axis_error: Annotated[list[Annotated[int, Meta(ge=0, le=UINT32_MAX)]], D("ODrive axis error bitmask", length=4)]


@_message("drift.Safety", "safety")
class Safety(Message):
    """Safety supervisor state; published on change and periodically."""

    t_ns: Ns
    seq: Seq
    state: Annotated[str, D("supervisor state")]
    reason: Annotated[str, D("why the supervisor is in this state")]
    event: Annotated[Optional[str], D("the event that caused the last transition, if any")]


@_message("drift.CanStats", "can_stats")
class CanStats(Message):
    """CAN interface counters since start, bus load and per-node silence.

    age_ms is indexed by node in the CAN layer's order (by default the
    motor controllers FL, FR, RL, RR, then the IMU node); null = never heard.
    bus_load is a fraction of the bus bit rate (estimates may exceed 1).
    """

    t_ns: Ns
    seq: Seq
    rx_frames: Annotated[int, D("frames received", ge=0)]
    tx_frames: Annotated[int, D("frames sent", ge=0)]
    rx_errors: Annotated[dict[str, Count], D("receive-side errors by kind")]
    error_frames: Annotated[int, D("CAN error frames seen", ge=0)]
    bus_load: Annotated[float, D("bus load, fraction of bit rate", ge=0.0)]
    age_ms: Annotated[list[Optional[NonNegFloat]], D("time since last frame from each node", "ms")]
    tx_errors: Annotated[int, D("sends the kernel refused (ENOBUFS, ENETDOWN, ...)", ge=0)] = 0
    rx_dropped: Annotated[Optional[Count], D("frames the kernel dropped before the agent read them (SO_RXQ_OVFL); "
                                             "null where not readable")] = None


@_message("drift.Event", "event")
class Event(Message):
    """A human-readable event line (also mirrored as foxglove.Log)."""

    t_ns: Ns
    seq: Seq
    level: Annotated[Level, D("severity")]
    source: Annotated[str, D("emitting module, e.g. 'safety', 'controller'")]
    text: Annotated[str, D("message text")]


@_message("drift.CommandReply", "cmd_reply")
class CommandReply(Message):
    """The agent's answer to a Command (never sent for heartbeats).

    req_seq / req_sender identify the request answered, so several ground
    stations can tell their replies apart.
    """

    t_ns: Ns
    seq: Seq
    verb: Annotated[Verb, D("verb of the request")]
    accepted: Annotated[bool, D("whether the command was accepted")]
    reason: Annotated[str, D("why (rejection reason, or a short confirmation)")]
    req_seq: Annotated[Optional[Annotated[int, Meta(ge=0, le=INT64_MAX)]], D("seq of the request answered")] = None
    req_sender: Annotated[Optional[str], D("sender of the request answered")] = None


@_message("drift.Command")
class Command(Message, omit_defaults=False):
    """A ground-station request on drift/<vid>/cmd/<verb> (verb repeated in the body)."""

    t_ns: Ns
    seq: Seq
    verb: Annotated[Verb, D("what to do")]
    args: Annotated[dict[str, Any], D("verb-specific arguments (free-form JSON object)")] = msgspec.field(
        default_factory=dict)
    sender: Annotated[str, D("sender identity, e.g. 'ground-station.laptop1'")] = ""


@_message("drift.HilTruth")
class HilTruth(Message):
    """HIL plant ground truth (on hil/<vid>/truth; never exists on the car)."""

    t_ns: Ns
    seq: Seq
    X: Annotated[float, D("world x", "m")]
    Y: Annotated[float, D("world y", "m")]
    psi: Annotated[float, D("heading", "rad")]
    u: Annotated[float, D("body longitudinal speed", "m/s")]
    v: Annotated[float, D("body lateral speed, >0 left", "m/s")]
    r: Annotated[float, D("yaw rate, >0 counter-clockwise", "rad/s")]
    beta: Annotated[float, D("sideslip atan2(v, u)", "rad")]
    tau: Annotated[list[float], D("actual wheel torque FL, FR, RL, RR", "N m", length=4)]
    tau_cmd: Torques


@_message("drift.CanFrame")
class CanFrame(Message):
    """One raw CAN frame as seen on the bus (on can/<vid>/frames).

    data is lowercase hex, two digits per byte, exactly dlc bytes (empty for
    remote frames). ext / rtr / err are omitted when false.
    """

    t_ns: Ns
    seq: Seq
    id: Annotated[int, D("arbitration id (11-bit, or 29-bit when ext)", ge=0, le=0x1FFFFFFF)]
    dlc: Annotated[int, D("data length code", ge=0, le=8)]
    data: Annotated[str, D("payload bytes as hex", pattern="^([0-9a-fA-F]{2}){0,8}$")]
    dir: Annotated[Direction, D("rx: received by the logger's interface, tx: sent by it")]
    ext: Annotated[bool, D("29-bit extended id")] = False
    rtr: Annotated[bool, D("remote transmission request")] = False
    err: Annotated[bool, D("error frame")] = False

    def __post_init__(self):
        """bytes data -> lowercase hex, and the checks a schema cannot say (msgspec runs this on decode too)."""
        data = self.data
        if data.__class__ is not str:
            data = self.data = bytes(data).hex()
        elif not data.islower():  # also true for "" and all digits: lower() is then a no-op
            data = self.data = data.lower()
        if self.rtr:
            if data:
                raise MessageError("data: remote frames carry no data")
        elif len(data) != 2 * self.dlc:
            raise MessageError(f"data: {len(data) // 2} bytes but dlc={self.dlc}")
        if not self.ext and self.id > 0x7FF and not self.err:
            raise MessageError(f"id: {self.id:#x} does not fit 11 bits (set ext for 29-bit ids)")

    @property
    def payload(self) -> bytes:
        return bytes.fromhex(self.data)


class _FrameWire(msgspec.Struct, omit_defaults=True):
    """CanFrame's wire layout for a standard data frame (ext and rtr false: left out), without its checks."""

    t_ns: int
    seq: int
    id: int
    dlc: int
    data: str
    dir: str
    err: bool = False


def can_frame_json(t_ns: int, seq: int, arbitration_id: int, data: bytes, direction: str, err: bool = False) -> bytes:
    """CanFrame(...).encode() for a standard data frame from the bus, built without CanFrame's checks.

    The HIL run log's and the black box's per-frame call (~3,200 frames per
    second); tests check the bytes equal CanFrame's."""
    return encode_json(_FrameWire(t_ns, seq, arbitration_id, len(data), data.hex(), direction, err))


# --- JSON Schemas ---------------------------------------------------------

def _inline_refs(node: Any, defs: dict) -> Any:
    """msgspec's {"$ref": "#/$defs/Ref"} replaced by the definition itself (each schema self-contained)."""
    if isinstance(node, dict):
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/"):
            rest = {k: v for k, v in node.items() if k != "$ref"}  # e.g. the field's description
            return {**_inline_refs(defs[ref[len("#/$defs/"):]], defs), **rest}
        return {k: _inline_refs(v, defs) for k, v in node.items()}
    if isinstance(node, list):
        return [_inline_refs(v, defs) for v in node]
    return node


def _build_schemas() -> None:
    """schema_json for every message: msgspec's schema, with our title, dialect and one-paragraph description."""
    classes = list(MESSAGE_TYPES.values())
    _, defs = msgspec.json.schema_components(classes, ref_template="#/$defs/{name}")
    for cls in classes:
        body = _inline_refs(defs[cls.__name__], defs)
        doc = (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
        body.pop("title", None)
        body.pop("description", None)
        schema = {"$schema": JSON_SCHEMA_DIALECT, "title": cls.schema_name, "description": doc, **body}
        cls.schema_json = json.dumps(schema, separators=(",", ":")).encode()


_build_schemas()


def example_messages() -> dict[str, Message]:
    """One plausible instance of every message type, keyed by schema name.

    For tests, benchmarks and documentation of the wire format.
    """
    t = 123_456_789_012
    out = [
        State(t_ns=t, seq=41_000, phase="hold", ref=Ref(2.1, -0.42, 2.3), u=2.0813, r=2.2917, beta_est=-0.4123,
              beta_std=0.0311, beta_int=-0.398, u_est=2.0711, v_est=-0.9012, r_est=2.2871, X=3.1419, Y=-1.2345,
              psi=12.3456, safety_state="armed"),
        TorqueCmd(t_ns=t, seq=41_000, tau=[0.1234, 0.4567, -0.2345, 0.7123]),
        Feedback(t_ns=t, seq=41_000, tau_meas=[0.12, 0.45, -0.23, 0.71], wheel_speed=[41.2, 55.3, 39.9, 60.1],
                 axis_state=[8, 8, 8, 8], axis_error=[0, 0, 0, 0]),
        Safety(t_ns=t, seq=41_000, state="armed", reason="heartbeat ok", event=None),
        CanStats(t_ns=t, seq=41_000, rx_frames=1_234_567, tx_frames=654_321, rx_errors={"overrun": 0, "crc": 2},
                 error_frames=1, bus_load=0.31, age_ms=[1.2, 0.8, 1.9, 2.2, 0.4]),
        Event(t_ns=t, seq=41_000, level="info", source="controller", text="hold -> pulse"),
        CommandReply(t_ns=t, seq=12, verb="circle", accepted=True, reason="started", req_seq=3,
                     req_sender="ground-station.laptop1"),
        Command(t_ns=t, seq=3, verb="circle", args={"u": 2.1, "r": 2.3}, sender="ground-station.laptop1"),
        HilTruth(t_ns=t, seq=41_000, X=3.14, Y=-1.23, psi=12.34, u=2.08, v=-0.9, r=2.29, beta=-0.41,
                 tau=[0.12, 0.45, -0.23, 0.71], tau_cmd=[0.1234, 0.4567, -0.2345, 0.7123]),
        CanFrame(t_ns=t, seq=41_000, id=0x00E, dlc=4, data="cdcc4c3e", dir="tx"),
    ]
    return {type(x).schema_name: x for x in out}


# --- lookup and module-level API -----------------------------------------

TYPE_ALIASES: dict[str, type[Message]] = {}
for _cls in MESSAGE_TYPES.values():
    TYPE_ALIASES[_cls.schema_name] = _cls
    TYPE_ALIASES[_cls.__name__] = _cls
    if _cls.stream:
        TYPE_ALIASES[_cls.stream] = _cls
TYPE_ALIASES["truth"] = HilTruth
TYPE_ALIASES["frames"] = CanFrame
TYPE_ALIASES["command"] = Command

_KEY_CACHE: dict[str, type[Message]] = {}


def message_type(stream_or_type: Union[str, type]) -> type[Message]:
    """Resolve a stream name, class name, schema name or concrete key to a class.

    Accepted: "state", "State", "drift.State", "truth", "frames", "command",
    or a key such as "drift/car1/telemetry/state", "drift/car1/cmd/arm",
    "hil/car1/truth", "can/car1/frames".
    """
    if isinstance(stream_or_type, type) and issubclass(stream_or_type, Message):
        return stream_or_type
    if not isinstance(stream_or_type, str):
        raise MessageError(f"message type must be a str or a Message class, got {type(stream_or_type).__name__}")
    cls = TYPE_ALIASES.get(stream_or_type) or _KEY_CACHE.get(stream_or_type)
    if cls is not None:
        return cls
    if "/" in stream_or_type:
        try:
            pk = keys.parse_key(stream_or_type)
        except keys.KeyExprError as e:
            raise MessageError(str(e)) from None
        if pk.kind == "telemetry":
            cls = STREAM_TYPES.get(pk.name)
        else:
            cls = {"cmd": Command, "truth": HilTruth, "can": CanFrame}.get(pk.kind)
        if cls is not None:
            if len(_KEY_CACHE) < 4096:
                _KEY_CACHE[stream_or_type] = cls
            return cls
    raise MessageError(f"unknown message type or stream {stream_or_type!r}")


def encode(msg: Message) -> bytes:
    if not isinstance(msg, Message):
        raise MessageError(f"not a message: {type(msg).__name__}")
    return msg.encode()


def decode(stream_or_type: Union[str, type], payload: Union[bytes, bytearray, memoryview, str]) -> Message:
    """Parse and validate payload as the given type; MessageError on any garbage."""
    return message_type(stream_or_type).decode(payload)


def json_schema(stream_or_type: Union[str, type]) -> dict:
    """The JSON Schema for a drift message or a Foxglove well-known schema name."""
    if isinstance(stream_or_type, str) and stream_or_type in FOXGLOVE_SCHEMAS:
        return copy.deepcopy(FOXGLOVE_SCHEMAS[stream_or_type])
    return message_type(stream_or_type).json_schema()


def schema_name(stream_or_type: Union[str, type]) -> str:
    return message_type(stream_or_type).schema_name


__all__ = [
    "MessageError", "Record", "Message", "Ref", "State", "TorqueCmd", "Feedback", "Safety", "CanStats", "Event",
    "CommandReply", "Command", "HilTruth", "CanFrame", "MESSAGE_TYPES", "STREAM_TYPES", "PHASES", "LEVELS",
    "VERBS", "message_type", "encode", "decode", "json_schema", "schema_name", "parse_json", "dumps",
    "FOXGLOVE_SCHEMAS", "FOXGLOVE_POSE_IN_FRAME", "FOXGLOVE_FRAME_TRANSFORM", "FOXGLOVE_LOG",
    "FOXGLOVE_LOG_LEVELS", "foxglove_time", "yaw_quaternion", "pose_in_frame", "pose_in_frame_json", "frame_transform",
    "foxglove_log", "log_from_event", "example_messages", "can_frame_json", "EVENT_TO_FOXGLOVE_LEVEL", "JSON_SCHEMA_DIALECT", "SCHEMA_ENCODING",
    "MESSAGE_ENCODING",
]
