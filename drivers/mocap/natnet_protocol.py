"""OptiTrack NatNet packets: a decoder of the published bitstream and the client's requests.

Layout from the NatNet SDK's published samples (PacketClient.cpp, NatNetClient.py) and its
NatNetTypes.h. Every packet is ``uint16 message id, uint16 payload bytes, payload``, little
endian. Supported bitstream versions: **3.0, 3.1, 4.0, 4.1, 4.2 and later 4.x** (Motive 2.x
and 3.x). Versions below 3.0 are refused with a clear error (their rigid bodies carry marker
lists and their suffix has no high-resolution stamps).

What changes with the version, and is handled here:

- 4.1+: every section of a frame (and every dataset of a model definition) is preceded by its
  size in bytes, so unknown content is skipped by size; the frame carries an *assets*
  section after the skeletons and a precision timestamp (seconds, fraction) after the
  high-resolution stamps.
- 4.2+: a rigid body description carries an orientation offset (quaternion) after its
  position offset.
- 4.0+: a rigid body description lists its markers' names.

A frame's rigid body: ``int32 id, float32 x y z, float32 qx qy qz qw, float32 mean marker
error, int16 params`` (``params & 0x01``: tracked this frame). Frame suffix: ``uint32
timecode, uint32 subframe, float64 timestamp [s], uint64 mid-exposure, uint64 data received,
uint64 transmit`` (ticks of the server's high-resolution clock, whose frequency the
server-info packet gives), ``[4.1+: uint32 secs, uint32 fraction]``, ``int16 params``
(``0x01`` recording, ``0x02`` tracked models changed).

Anything that does not fit (truncated, counts larger than the packet, unknown message, bad
version) raises :class:`NatNetError`, whose message says what and where.
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass, field
from typing import NamedTuple

# Message ids (NatNetTypes.h)
NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

# Model-definition dataset types
DATASET_MARKERSET = 0
DATASET_RIGIDBODY = 1
DATASET_SKELETON = 2
DATASET_FORCEPLATE = 3
DATASET_DEVICE = 4
DATASET_CAMERA = 5
DATASET_ASSET = 6

DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
DEFAULT_MULTICAST_GROUP = "239.255.42.99"

MIN_VERSION = (3, 0)
MAX_MAJOR = 4

Version = tuple[int, int]

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_I16 = struct.Struct("<h")
_RB = struct.Struct("<i3f4ffh")  # id, position, quaternion (x y z w), mean error, params: 38 bytes
_SUFFIX = struct.Struct("<IIdQQQ")  # timecode, subframe, timestamp, mid-exposure, received, transmit
_SERVERINFO_V3 = struct.Struct("<QH?4s")  # clock frequency, data port, is multicast, group address


class NatNetError(ValueError):
    """A packet that is not valid NatNet for the version in use (the message says what and where)."""


@dataclass(frozen=True)
class ServerInfo:
    """NAT_SERVERINFO (sSender_Server): who streams, in which bitstream version, how."""

    app_name: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_hz: int | None = None  # high-resolution clock frequency [ticks/s] (NatNet 3.0+)
    data_port: int | None = None
    multicast: bool | None = None
    multicast_group: str | None = None

    @property
    def version(self) -> Version:
        return (self.natnet_version[0], self.natnet_version[1])


@dataclass(frozen=True)
class ModelDef:
    """NAT_MODELDEF, reduced to what a bridge needs: rigid body id → name."""

    rigid_bodies: dict[int, str] = field(default_factory=dict)
    datasets: int = 0


class RigidBodyPose(NamedTuple):
    id: int
    position: tuple[float, float, float]  # metres, the server's frame
    orientation: tuple[float, float, float, float]  # x, y, z, w
    mean_error_m: float
    valid: bool  # params & 0x01: tracked in this frame


@dataclass(frozen=True)
class FrameOfData:
    frame_number: int
    rigid_bodies: list[RigidBodyPose]
    timestamp_s: float  # the server's software clock
    stamp_mid_exposure: int  # high-resolution clock ticks
    stamp_data_received: int
    stamp_transmit: int
    params: int = 0

    @property
    def models_changed(self) -> bool:
        return bool(self.params & 0x02)

    def latency_s(self, clock_hz: int | None) -> float | None:
        """Mid-exposure → transmit on the server [s], or None without a (sane) clock."""
        if not clock_hz or clock_hz <= 0 or self.stamp_transmit < self.stamp_mid_exposure:
            return None
        return (self.stamp_transmit - self.stamp_mid_exposure) / clock_hz


def check_version(version: Version) -> None:
    if not (MIN_VERSION <= tuple(version) and version[0] <= MAX_MAJOR):
        raise NatNetError(f"NatNet bitstream version {version[0]}.{version[1]} is not supported "
                          f"(3.0 to {MAX_MAJOR}.x are)")


class _Reader:
    """Bounds-checked little-endian reader over one payload."""

    __slots__ = ("buf", "pos", "end", "what")

    def __init__(self, buf: bytes | memoryview, what: str) -> None:
        self.buf = memoryview(buf)
        self.pos = 0
        self.end = len(self.buf)
        self.what = what

    def need(self, n: int, name: str) -> None:
        if n < 0 or self.pos + n > self.end:
            raise NatNetError(f"{self.what} truncated at byte {self.pos} of {self.end} reading {name} "
                              f"({n} bytes)")

    def unpack(self, st: struct.Struct, name: str) -> tuple:
        self.need(st.size, name)
        v = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return v

    def i32(self, name: str) -> int:
        return self.unpack(_I32, name)[0]

    def count(self, name: str, min_item_bytes: int) -> int:
        n = self.i32(name)
        if n < 0 or n * min_item_bytes > self.end - self.pos:
            raise NatNetError(f"{self.what}: {name} {n} does not fit in the {self.end - self.pos} bytes left "
                              f"at byte {self.pos}")
        return n

    def skip(self, n: int, name: str) -> None:
        self.need(n, name)
        self.pos += n

    def cstr(self, name: str) -> str:
        b = bytes(self.buf[self.pos:self.end])
        i = b.find(b"\0")
        if i < 0:
            raise NatNetError(f"{self.what}: unterminated {name} at byte {self.pos}")
        self.pos += i + 1
        return b[:i].decode("utf-8", errors="replace")


def split_packet(data: bytes | memoryview) -> tuple[int, memoryview]:
    """(message id, payload) of one datagram; the payload is what the header's size says."""
    if len(data) < _HEADER.size:
        raise NatNetError(f"datagram of {len(data)} bytes is shorter than the NatNet header")
    msg_id, n = _HEADER.unpack_from(data, 0)
    if n > len(data) - _HEADER.size:
        raise NatNetError(f"message {msg_id} truncated: header says {n} payload bytes, "
                          f"datagram has {len(data) - _HEADER.size}")
    return msg_id, memoryview(data)[_HEADER.size:_HEADER.size + n]


def decode_server_info(payload: bytes | memoryview) -> ServerInfo:
    r = _Reader(payload, "NAT_SERVERINFO")
    r.need(264, "sender name and versions")
    raw = bytes(r.buf[0:256])
    name = raw.split(b"\0", 1)[0].decode("utf-8", errors="replace")
    app = tuple(r.buf[256:260])
    nn = tuple(r.buf[260:264])
    r.pos = 264
    clock = port = multicast = group = None
    if nn[0] >= 3 and r.end - r.pos >= _SERVERINFO_V3.size:
        clock, port, multicast, g = r.unpack(_SERVERINFO_V3, "connection info")
        group = socket.inet_ntoa(g)
    return ServerInfo(name, app, nn, clock, port, multicast, group)  # type: ignore[arg-type]


def _sized(version: Version) -> bool:
    return version >= (4, 1)


def _skip_rigid_body_description(r: _Reader, version: Version) -> tuple[int, str]:
    name = r.cstr("rigid body name")
    rb_id = r.i32("rigid body id")
    r.skip(4 + 12, "parent id and offset")
    if version >= (4, 2):
        r.skip(16, "orientation offset")
    n = r.count("rigid body marker count", 16)
    r.skip(16 * n, "marker offsets and labels")
    if version >= (4, 0):
        for _ in range(n):
            r.cstr("marker name")
    return rb_id, name


def decode_model_def(payload: bytes | memoryview, version: Version) -> ModelDef:
    """Rigid body names by id; other datasets are parsed (to skip them) or skipped by size (4.1+)."""
    check_version(version)
    r = _Reader(payload, "NAT_MODELDEF")
    n = r.count("dataset count", 8)
    bodies: dict[int, str] = {}
    for i in range(n):
        kind = r.i32(f"dataset {i} type")
        end = None
        if _sized(version):
            size = r.i32(f"dataset {i} size")
            r.need(size, f"dataset {i}")
            end = r.pos + size
        if kind == DATASET_RIGIDBODY:
            rb_id, name = _skip_rigid_body_description(r, version)
            bodies[rb_id] = name
        elif end is not None:
            pass  # skipped by its size below
        elif kind == DATASET_MARKERSET:
            r.cstr("marker set name")
            for _ in range(r.count("marker set marker count", 1)):
                r.cstr("marker name")
        elif kind == DATASET_SKELETON:
            r.cstr("skeleton name")
            r.i32("skeleton id")
            for _ in range(r.count("skeleton rigid body count", 40)):
                _skip_rigid_body_description(r, version)
        elif kind == DATASET_FORCEPLATE:
            r.i32("force plate id")
            r.cstr("force plate serial")
            r.skip(4 * (2 + 3 + 144 + 12 + 2), "force plate geometry")
            for _ in range(r.count("force plate channel count", 1)):
                r.cstr("channel name")
        elif kind == DATASET_DEVICE:
            r.i32("device id")
            r.cstr("device name")
            r.cstr("device serial")
            r.skip(8, "device type and channel data type")
            for _ in range(r.count("device channel count", 1)):
                r.cstr("channel name")
        elif kind == DATASET_CAMERA:
            r.cstr("camera name")
            r.skip(28, "camera pose")
        else:
            raise NatNetError(f"NAT_MODELDEF: dataset {i} has unknown type {kind} (and no size to skip it)")
        if end is not None:
            r.pos = end
    return ModelDef(bodies, n)


def _skip_counted(r: _Reader, version: Version, name: str, item_bytes: int) -> None:
    """A section of fixed-size items: count, [size], items."""
    n = r.count(f"{name} count", item_bytes)
    if _sized(version):
        r.skip(r.i32(f"{name} size"), name)
    else:
        r.skip(n * item_bytes, name)


def _skip_channels(r: _Reader, name: str) -> None:
    """Force plates / devices before 4.1: per item id, channel count, per channel frame count + floats."""
    for _ in range(r.count(f"{name} count", 8)):
        r.i32(f"{name} id")
        for _ in range(r.count(f"{name} channel count", 4)):
            r.skip(4 * r.count(f"{name} channel frame count", 4), f"{name} channel data")


def decode_frame(payload: bytes | memoryview, version: Version) -> FrameOfData:
    """NAT_FRAMEOFDATA: frame number, rigid bodies, stamps; markers/skeletons/devices skipped."""
    check_version(version)
    r = _Reader(payload, "NAT_FRAMEOFDATA")
    sized = _sized(version)
    frame_number = r.i32("frame number")
    # marker sets: name + count + xyz each
    n = r.count("marker set count", 5)
    if sized:
        r.skip(r.i32("marker set size"), "marker sets")
    else:
        for _ in range(n):
            r.cstr("marker set name")
            r.skip(12 * r.count("marker set marker count", 12), "marker set markers")
    _skip_counted(r, version, "legacy marker", 12)
    # rigid bodies
    n = r.count("rigid body count", _RB.size)
    if sized:
        r.i32("rigid body size")
    block = n * _RB.size
    r.need(block, "rigid bodies")
    bodies = [RigidBodyPose(i, (x, y, z), (qx, qy, qz, qw), err, bool(params & 0x01))
              for i, x, y, z, qx, qy, qz, qw, err, params in _RB.iter_unpack(r.buf[r.pos:r.pos + block])]
    r.pos += block
    # skeletons: id, rigid body count, rigid bodies
    n = r.count("skeleton count", 8)
    if sized:
        r.skip(r.i32("skeleton size"), "skeletons")
    else:
        for _ in range(n):
            r.i32("skeleton id")
            r.skip(_RB.size * r.count("skeleton rigid body count", _RB.size), "skeleton rigid bodies")
    if sized:  # assets (4.1+)
        r.count("asset count", 8)
        r.skip(r.i32("asset size"), "assets")
    _skip_counted(r, version, "labeled marker", 26)  # id, xyz, size, params, residual
    if sized:
        for name in ("force plate", "device"):
            r.count(f"{name} count", 8)
            r.skip(r.i32(f"{name} size"), name)
    else:
        _skip_channels(r, "force plate")
        _skip_channels(r, "device")
    _tc, _sub, ts, mid, recv, tx = r.unpack(_SUFFIX, "frame suffix")
    if version >= (4, 1):
        r.skip(8, "precision timestamp")
    params = r.unpack(_I16, "frame params")[0]
    return FrameOfData(frame_number, bodies, ts, mid, recv, tx, params)


# ----------------------------------------------------------------------------- client requests


def request(msg_id: int, payload: bytes = b"") -> bytes:
    return _HEADER.pack(msg_id, len(payload)) + payload


def connect_request(version: tuple[int, int, int, int] = (4, 1, 0, 0)) -> bytes:
    """NAT_CONNECT as the SDK sample sends it: "Ping", zero padding, the client's version at 265."""
    body = bytearray(271)
    body[0:4] = b"Ping"
    body[265:269] = bytes(version)
    return request(NAT_CONNECT, bytes(body))


def model_def_request() -> bytes:
    return request(NAT_REQUEST_MODELDEF)


def keepalive_request() -> bytes:
    return request(NAT_KEEPALIVE)
