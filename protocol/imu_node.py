"""The project's IMU node: three frames per sample (gyro, accel, status).

Ids 0x090 (gyro), 0x091 (accel), 0x092 (status). They sit in node 4's
CANSimple block (0x080-0x09F), which no ODrive may use (node ids 0..3 take
0x000-0x07F, and :data:`protocol.odrive.RESERVED_NODE_IDS` forbids 4), so
they cannot collide with a motor controller; they rank below all motor
traffic and below the project e-stop (0x080). Sent in id order: gyro,
accel, then status. A receiver joins them by counter nibble in any order
(:class:`ImuAssembler`): the bus keeps the order, a host's receive path
may not.

Encoding: scaled signed integers, three 20-bit fields per frame (bits 0,
20, 40; Intel byte order) plus the low 4 bits of the sample counter in
bits 60-63. Three float32 axes would need 12 bytes, i.e. two frames per
vector and ~70 % more bus bits per sample; 20-bit integers fit one frame
and still beat the paper's sensor (Table: gyro 0.004 deg/s, accelerometer
0.09 mg) with the range this car needs (|r| <= 10 rad/s, |a| <= 4 g):

=========  ===============================  =============================
field      LSB                              range (raw -2^19 .. 2^19-1)
=========  ===============================  =============================
gyro       2e-5 rad/s = 0.00115 deg/s       +-10.486 rad/s
accel      1e-4 m/s^2 = 0.0102 mg           +-52.43 m/s^2 = +-5.35 g
=========  ===============================  =============================

Status frame (DLC 8): byte 0 sample counter (u8, rolling), byte 1 flags
(:class:`ImuFlags`), bytes 2-3 the node's sample time t_us (u16, wraps every
65.536 ms; lets a receiver measure sampling jitter without a synchronised
clock), byte 4 die temperature (i8, deg C), bytes 5-6 reserved (sent as 0,
carried through decode so the CRC covers them as received), byte 7
CRC-8/SAE-J1850 over gyro data (8 bytes) + accel data (8 bytes) + status
bytes 0-6. The CRC ties the three frames to one sample: a corrupted, stale
or mixed-up frame gives ``FrameError(kind="checksum")``; frames whose
counter nibbles disagree give ``kind="counter"`` (:func:`check_sample`; the
assembler joins frames by nibble, so there a frame with a wrong nibble
leaves its sample incomplete); a counter step other than +1 between good
samples is reported as ``ImuSample.missed``.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntFlag
from typing import ClassVar, Iterable

from .wire import FrameError, check_dlc, crc8, is_int, to_raw

__all__ = [
    "GYRO_ID",
    "ACCEL_ID",
    "STATUS_ID",
    "IMU_IDS",
    "GYRO_LSB",
    "ACCEL_LSB",
    "FIELD_BITS",
    "GYRO_MAX",
    "ACCEL_MAX",
    "ImuFlags",
    "ImuGyro",
    "ImuAccel",
    "ImuStatus",
    "ImuSample",
    "ImuMessage",
    "decode_imu",
    "sample_frames",
    "check_sample",
    "decode_sample",
    "ImuAssembler",
    "sample_payloads",
    "clamp_axes",
]

GYRO_ID = 0x090
ACCEL_ID = 0x091
STATUS_ID = 0x092
IMU_IDS = (GYRO_ID, ACCEL_ID, STATUS_ID)

FIELD_BITS = 20
_RAW_MIN, _RAW_MAX = -(1 << (FIELD_BITS - 1)), (1 << (FIELD_BITS - 1)) - 1
GYRO_LSB = 2e-5  # rad/s per count
ACCEL_LSB = 1e-4  # m/s^2 per count
GYRO_MAX = _RAW_MAX * GYRO_LSB  # largest encodable positive rate
ACCEL_MAX = _RAW_MAX * ACCEL_LSB

_MASK = (1 << FIELD_BITS) - 1
_U64 = struct.Struct("<Q")
_STATUS = struct.Struct("<BBHbH")  # counter, flags, t_us, temp_c, reserved -> 7 bytes


class ImuFlags(IntFlag):
    NONE = 0
    GYRO_SATURATED = 0x01  # a gyro axis hit full scale this sample
    ACCEL_SATURATED = 0x02
    SELF_TEST_FAILED = 0x04
    NOT_CALIBRATED = 0x08  # bias calibration not done / invalid
    OVERRUN = 0x10  # the node missed its sampling deadline (sample is late)


def _received(msg, data: bytes):
    """Remember the payload a message was decoded from: the sample CRC is then
    checked over the bytes as received, without re-encoding. ``init=False``
    keeps it out of ``dataclasses.replace`` copies, which re-encode."""
    object.__setattr__(msg, "_rx", bytes(data))
    return msg


def _check_nibble(counter: int) -> int:
    if not is_int(counter) or not 0 <= counter <= 15:
        raise FrameError(f"counter nibble {counter!r} not in 0..15", "range")
    return counter


def _pack_vec(name: str, counter: int, xyz: tuple[float, float, float], lsb: float) -> bytes:
    word = int(_check_nibble(counter)) << 60
    for i, (axis, v) in enumerate(zip("xyz", xyz)):
        try:
            raw = to_raw(f"{name}.{axis}", v, lsb, FIELD_BITS)
        except OverflowError:  # (to_raw's round(inf)): out of range like any other too-large value
            raise FrameError(f"{name}.{axis}={v!r} outside the representable range", "range") from None
        word |= (raw & _MASK) << (FIELD_BITS * i)
    return _U64.pack(word)


_SIGN = 1 << (FIELD_BITS - 1)
_LOW = _SIGN - 1


def _unpack_vec(data: bytes, lsb: float) -> tuple[int, tuple[float, float, float]]:
    (word,) = _U64.unpack(data)
    a, b, c = word & _MASK, (word >> FIELD_BITS) & _MASK, (word >> (2 * FIELD_BITS)) & _MASK
    # sign_extend written out
    xyz = (((a & _LOW) - (a & _SIGN)) * lsb, ((b & _LOW) - (b & _SIGN)) * lsb, ((c & _LOW) - (c & _SIGN)) * lsb)
    return word >> 60, xyz


@dataclass(frozen=True)
class _Vec3Frame:
    """A three-axis reading frame (gyro or accel): a 4-bit counter and three 20-bit axes in LSB units."""

    counter: int  # low 4 bits of the sample counter
    x: float
    y: float
    z: float
    _rx: bytes | None = field(default=None, init=False, compare=False, repr=False)

    ARB_ID: ClassVar[int]
    LSB: ClassVar[float]
    NAME: ClassVar[str]
    DLC = 8
    _enc = None  # the encoded payload, kept by encode() (not a field: no effect on eq, repr, replace)

    def encode(self) -> tuple[int, bytes]:
        data = self._enc
        if data is None:
            data = _pack_vec(self.NAME, self.counter, (self.x, self.y, self.z), self.LSB)
            object.__setattr__(self, "_enc", data)
        return self.ARB_ID, data

    @classmethod
    def from_payload(cls, data: bytes):
        c, (x, y, z) = _unpack_vec(data, cls.LSB)
        return _received(cls(c, x, y, z), data)


@dataclass(frozen=True)
class ImuGyro(_Vec3Frame):
    """Body rates [rad/s] (x fwd, y left, z up: z = yaw rate r, CCW positive)."""

    ARB_ID = GYRO_ID
    LSB = GYRO_LSB
    NAME = "gyro"


@dataclass(frozen=True)
class ImuAccel(_Vec3Frame):
    """Specific force [m/s^2] in the body frame."""

    ARB_ID = ACCEL_ID
    LSB = ACCEL_LSB
    NAME = "accel"


@dataclass(frozen=True)
class ImuStatus:
    """Closes a sample. ``crc`` is sent as given: build it with :func:`sample_frames`."""

    counter: int  # u8 rolling sample counter
    flags: int = 0  # ImuFlags bits
    t_us: int = 0  # node sample time mod 2^16 us
    temperature_c: int = 0  # i8
    crc: int = 0
    reserved: int = 0  # bytes 5-6: 0 from a conforming node; kept so the CRC covers the bytes as received
    _rx: bytes | None = field(default=None, init=False, compare=False, repr=False)

    ARB_ID = STATUS_ID
    DLC = 8
    _enc = None

    def header(self) -> bytes:
        """Bytes 0-6 (everything the CRC covers from this frame)."""
        c, f, t, tc, crc, rs = self.counter, self.flags, self.t_us, self.temperature_c, self.crc, self.reserved
        if (c.__class__ is int and f.__class__ is int and t.__class__ is int and tc.__class__ is int
                and crc.__class__ is int and rs.__class__ is int and 0 <= c <= 255 and 0 <= f <= 255
                and 0 <= t <= 0xFFFF and -128 <= tc <= 127 and 0 <= crc <= 255 and 0 <= rs <= 0xFFFF):
            return _STATUS.pack(c, f, t, tc, rs)
        for name, v, lo, hi in (
            ("counter", self.counter, 0, 255),
            ("flags", self.flags, 0, 255),
            ("t_us", self.t_us, 0, 0xFFFF),
            ("temperature_c", self.temperature_c, -128, 127),
            ("crc", self.crc, 0, 255),
            ("reserved", self.reserved, 0, 0xFFFF),
        ):
            if not is_int(v) or not lo <= v <= hi:
                raise FrameError(f"status.{name}={v!r} not an int in {lo}..{hi}", "range")
        return _STATUS.pack(int(self.counter), int(self.flags), int(self.t_us), int(self.temperature_c), int(self.reserved))

    def encode(self) -> tuple[int, bytes]:
        data = self._enc
        if data is None:
            data = self.header() + bytes([int(self.crc)])
            object.__setattr__(self, "_enc", data)
        return STATUS_ID, data

    @classmethod
    def from_payload(cls, data: bytes) -> "ImuStatus":
        counter, flags, t_us, temp, reserved = _STATUS.unpack_from(data)
        return _received(cls(counter, flags, t_us, temp, data[7], reserved), data)


ImuMessage = ImuGyro | ImuAccel | ImuStatus
_TYPES = {GYRO_ID: ImuGyro, ACCEL_ID: ImuAccel, STATUS_ID: ImuStatus}


def decode_imu(arbitration_id: int, data: bytes) -> ImuMessage:
    cls = _TYPES.get(arbitration_id)
    if cls is None:
        raise FrameError(f"id 0x{arbitration_id:03X} is not an IMU frame", "unknown_id")
    if len(data) != 8:
        check_dlc(cls.__name__, data, (8,))
    return cls.from_payload(data if data.__class__ is bytes else bytes(data))


@dataclass(frozen=True)
class ImuSample:
    """One checked IMU sample: what an estimator consumes."""

    counter: int
    gyro: tuple[float, float, float]  # rad/s
    accel: tuple[float, float, float]  # m/s^2
    flags: int = 0
    t_us: int = 0
    temperature_c: int = 0
    missed: int = 0  # samples lost since the previous good one (counter jump - 1); 0 for the first


def _crc_of(gyro: ImuGyro, accel: ImuAccel, status: ImuStatus) -> int:
    g = gyro._rx if gyro._rx is not None else gyro.encode()[1]
    a = accel._rx if accel._rx is not None else accel.encode()[1]
    s = status._rx[:7] if status._rx is not None else status.header()
    return crc8(g + a + s)


def sample_frames(sample: ImuSample) -> tuple[ImuGyro, ImuAccel, ImuStatus]:
    """The three messages of one sample, with matching counters and a valid CRC."""
    c = sample.counter
    if not is_int(c) or not 0 <= c <= 255:
        raise FrameError(f"sample counter {c!r} not in 0..255", "range")
    c = int(c)
    g = ImuGyro(c & 0xF, *sample.gyro)
    a = ImuAccel(c & 0xF, *sample.accel)
    s = ImuStatus(c, int(sample.flags), sample.t_us, sample.temperature_c, 0)
    return g, a, ImuStatus(s.counter, s.flags, s.t_us, s.temperature_c, _crc_of(g, a, s))


def check_sample(gyro: ImuGyro, accel: ImuAccel, status: ImuStatus, missed: int = 0) -> ImuSample:
    """Verify that three decoded frames form one intact sample."""
    nib = status.counter & 0xF
    if gyro.counter != nib or accel.counter != nib:
        raise FrameError(
            f"counter nibbles gyro={gyro.counter} accel={accel.counter} status={status.counter}&0xF={nib} disagree",
            "counter",
        )
    want = _crc_of(gyro, accel, status)
    if status.crc != want:
        raise FrameError(f"sample {status.counter}: CRC 0x{status.crc:02X}, computed 0x{want:02X}", "checksum")
    return ImuSample(
        status.counter,
        (gyro.x, gyro.y, gyro.z),
        (accel.x, accel.y, accel.z),
        status.flags,
        status.t_us,
        status.temperature_c,
        missed,
    )


def decode_sample(frames: Iterable[tuple[int, bytes]]) -> ImuSample:
    """One-shot: decode a sample's three (id, data) frames, any order."""
    got: dict[int, ImuMessage] = {}
    for arb, data in frames:
        got[arb] = decode_imu(arb, data)
    missing = [f"0x{i:03X}" for i in IMU_IDS if i not in got]
    if missing:
        raise FrameError(f"sample lacks frame(s) {', '.join(missing)}", "counter")
    return check_sample(got[GYRO_ID], got[ACCEL_ID], got[STATUS_ID])  # type: ignore[arg-type]


class ImuAssembler:
    """Joins the frame stream into checked samples (pure: no clock, no I/O).

    A sample's three frames are joined by their counter nibble, in whatever
    order they arrive. The node sends them in id order and a CAN bus keeps
    that order, but a receiving host need not: Linux may deliver frames
    queued on two CPUs' backlogs out of order (the VM tier saw a status frame
    read before the gyro and accel frames the kernel had stamped 2.6 ms
    earlier). The counter nibbles and the CRC already bind the frames to one
    sample, so arrival order carries no information and is not required.

    ``push`` returns an :class:`ImuSample` when a frame completes a good
    sample, None otherwise, and raises FrameError("checksum") when the three
    frames of a nibble do not make one sample (a corrupted or stale frame).
    At most two samples are open at once, the one being closed and the one
    after it. A sample that never completes (a frame lost or corrupted in its
    nibble) is dropped, counted in ``dropped``, and shows as ``missed`` on the
    next good sample. A bad sample does not advance the counter reference.
    """

    _OPEN_MAX = 2

    def __init__(self) -> None:
        self._open: dict[int, list] = {}  # nibble -> [gyro, accel, status] payloads (None: not yet), oldest first
        self._last: int | None = None
        self.good = 0
        self.bad = 0  # samples whose frames were all there but did not check (CRC)
        self.dropped = 0  # samples left incomplete

    def push(self, msg: ImuMessage) -> ImuSample | None:
        if not isinstance(msg, (ImuGyro, ImuAccel, ImuStatus)):
            raise TypeError(f"not an IMU message: {msg!r}")
        return self.push_frame(*msg.encode())

    def push_frame(self, arbitration_id: int, data: bytes) -> ImuSample | None:
        """One received frame of an IMU id, as (id, payload): the receiver's hot path (three frames a
        sample at the IMU rate), no message objects are built. ``push`` of a message is this on its
        encoding."""
        if data.__class__ is not bytes:
            data = bytes(data)
        if len(data) != 8 or arbitration_id not in _TYPES:
            decode_imu(arbitration_id, data)  # raises the frame's FrameError (unknown_id, bad_dlc)
        slot = arbitration_id - GYRO_ID  # 0 gyro, 1 accel, 2 status
        nib = data[0] & 0xF if slot == 2 else data[7] >> 4  # status byte 0; the vectors' bits 60-63
        open_ = self._open
        frames = open_.get(nib)
        if frames is None or frames[slot] is not None:
            # a new sample; a second frame of one kind means the frames held under this nibble were a
            # lost sample's (or a duplicate): start again from this one
            if frames is not None:
                del open_[nib]
                self.dropped += 1
            if len(open_) >= self._OPEN_MAX:
                del open_[next(iter(open_))]
                self.dropped += 1
            frames = open_[nib] = [None, None, None]
        frames[slot] = data
        if None in frames:
            return None
        del open_[nib]
        if open_:  # samples opened before this one are lost; keep only the next one, which may have begun
            nxt = (nib + 1) & 0xF
            for k in [k for k in open_ if k != nxt]:
                del open_[k]
                self.dropped += 1
        return self._close(*frames)

    def _close(self, gyro: bytes, accel: bytes, status: bytes) -> ImuSample:
        counter, flags, t_us, temp, _ = _STATUS.unpack_from(status)
        want = crc8(gyro + accel + status[:7])
        if status[7] != want:
            self.bad += 1
            raise FrameError(f"sample {counter}: CRC 0x{status[7]:02X}, computed 0x{want:02X}", "checksum")
        _, gxyz = _unpack_vec(gyro, GYRO_LSB)
        _, axyz = _unpack_vec(accel, ACCEL_LSB)
        missed = 0 if self._last is None else (counter - self._last - 1) % 256
        self._last = counter
        self.good += 1
        return ImuSample(counter, gxyz, axyz, flags, t_us, temp, missed)


def sample_payloads(counter: int, gyro: tuple[float, float, float], accel: tuple[float, float, float],
                    flags: int = 0, t_us: int = 0, temperature_c: int = 0) -> list[tuple[int, bytes]]:
    """``[m.encode() for m in sample_frames(ImuSample(counter, gyro, accel, flags, t_us,
    temperature_c))]``, byte for byte and error for error, without the intermediate messages: an
    IMU node's (or emulator's) hot path."""
    if (counter.__class__ is int and flags.__class__ is int and t_us.__class__ is int
            and temperature_c.__class__ is int and 0 <= counter <= 255 and 0 <= flags <= 255
            and 0 <= t_us <= 0xFFFF and -128 <= temperature_c <= 127 and len(gyro) == 3 and len(accel) == 3):
        g = _pack_vec("gyro", counter & 0xF, tuple(gyro), GYRO_LSB)
        a = _pack_vec("accel", counter & 0xF, tuple(accel), ACCEL_LSB)
        head = _STATUS.pack(counter, flags, t_us, temperature_c, 0)
        return [(GYRO_ID, g), (ACCEL_ID, a), (STATUS_ID, head + bytes((crc8(g + a + head),)))]
    s = ImuSample(counter, gyro, accel, flags=flags, t_us=t_us, temperature_c=temperature_c)
    return [m.encode() for m in sample_frames(s)]


def clamp_axes(xyz: Iterable[float], lsb: float) -> tuple[tuple[float, float, float], bool]:
    """Clip a reading to what the 20-bit field holds; True if any axis was clipped.

    For emulators: a real sensor saturates and says so (ImuFlags.*_SATURATED)
    rather than refusing to send.
    """
    lo, hi = _RAW_MIN * lsb, _RAW_MAX * lsb
    out, sat = [], False
    for v in xyz:
        c = min(max(float(v), lo), hi)
        sat |= c != v
        out.append(c)
    if len(out) != 3:
        raise ValueError(f"expected 3 axes, got {len(out)}")
    return (out[0], out[1], out[2]), sat
