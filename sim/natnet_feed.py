"""A simulated OptiTrack Motive: the simulated world's MocapFrames as a NatNet stream.

:class:`NatNetServer` answers NAT_CONNECT (NAT_SERVERINFO) and NAT_REQUEST_MODELDEF
(NAT_MODELDEF) on its command socket and streams NAT_FRAMEOFDATA, unicast to every client
that connected (and keeps sending keep-alives) or multicast to a group, in bitstream
version 3.x or 4.x (the layout of :mod:`asfm.drivers.mocap.natnet_protocol`). Positions go
out Y-up, as Motive streams by default; the high-resolution stamps carry the frame's age
(mid-exposure = the frame's ``stamp_s``, transmit = now, clock ``clock_hz``).

:class:`NatNetFeedSink` is what :class:`asfm.sim.feed.MocapFeed` calls instead of publishing
on Zenoh (``asfm sim world --mocap natnet``); :func:`body_map_toml` writes the body map the
bridge needs for a scenario (NatNet carries no kinds or shapes).
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time
from collections.abc import Sequence

from asfm.drivers.mocap import natnet_protocol as nn
from asfm.drivers.mocap.axes import enu_to_yup
from asfm.schemas import Box, Cylinder, MocapFrame, defaults

from .feed import obstacle_bodies
from .scenario import Scenario

log = logging.getLogger("asfm.sim.natnet")

CLIENT_TIMEOUT_S = 5.0  # a unicast client without keep-alives this long is forgotten
_RB = struct.Struct("<i3f4ffh")
_SUFFIX = struct.Struct("<IIdQQQ")


def _pkt(msg_id: int, payload: bytes) -> bytes:
    return struct.pack("<HH", msg_id, len(payload) & 0xFFFF) + payload


def _cstr(s: str) -> bytes:
    return s.encode() + b"\0"


class NatNetServer:
    """Command socket on ``host:command_port``, data socket on ``host:data_port`` (0 = any free)."""

    def __init__(self, host: str = "127.0.0.1", command_port: int = 0, data_port: int = 0, *,
                 multicast_group: str | None = None, multicast_port: int = nn.DEFAULT_DATA_PORT,
                 version: tuple[int, int] = (4, 1),
                 app_name: str = "asfm simulated Motive", clock_hz: int = 10_000_000) -> None:
        nn.check_version(version)
        self.host = host
        self.version = version
        self.app_name = app_name
        self.clock_hz = clock_hz
        self.multicast_group = multicast_group
        self.multicast_port = multicast_port  # the port clients of the group listen on
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind((host, command_port))
        self.data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.data.bind((host, data_port))
        if multicast_group:
            self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(host))
            self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self.cmd.settimeout(0.2)
        self.ids: dict[str, int] = {}
        self.clients: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()
        self._changed_until = 0
        self.frames_sent = 0
        self.model_requests = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="natnet-server", daemon=True)

    @property
    def command_port(self) -> int:
        return self.cmd.getsockname()[1]

    @property
    def data_port(self) -> int:
        return self.data.getsockname()[1]

    def start(self) -> NatNetServer:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.cmd.close()
        self.data.close()

    def __enter__(self) -> NatNetServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ command channel
    def server_info(self) -> bytes:
        name = self.app_name.encode()[:255].ljust(256, b"\0")
        group = socket.inet_aton(self.multicast_group or "0.0.0.0")
        body = name + bytes((3, 0, 0, 0)) + bytes((*self.version, 0, 0))
        port = self.multicast_port if self.multicast_group else self.data_port
        body += struct.pack("<QH?4s", self.clock_hz, port, bool(self.multicast_group), group)
        return _pkt(nn.NAT_SERVERINFO, body)

    def model_def(self) -> bytes:
        with self._lock:
            items = sorted(self.ids.items(), key=lambda kv: kv[1])
        out = bytearray(struct.pack("<i", len(items)))
        for name, rb_id in items:
            d = _cstr(name) + struct.pack("<ii3f", rb_id, -1, 0.0, 0.0, 0.0)
            if self.version >= (4, 2):
                d += struct.pack("<4f", 0.0, 0.0, 0.0, 1.0)
            d += struct.pack("<i", 0)  # no markers
            out += struct.pack("<i", nn.DATASET_RIGIDBODY)
            if self.version >= (4, 1):
                out += struct.pack("<i", len(d))
            out += d
        return _pkt(nn.NAT_MODELDEF, bytes(out))

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.cmd.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            if len(data) < 4:
                continue
            msg_id = int.from_bytes(data[:2], "little")
            now = time.monotonic()
            if msg_id in (nn.NAT_CONNECT, nn.NAT_KEEPALIVE):
                with self._lock:
                    self.clients[addr] = now
            try:
                if msg_id == nn.NAT_CONNECT:
                    self.cmd.sendto(self.server_info(), addr)
                elif msg_id == nn.NAT_REQUEST_MODELDEF:
                    self.model_requests += 1
                    self.cmd.sendto(self.model_def(), addr)
            except OSError as exc:
                log.debug("NatNet reply to %s failed: %s", addr, exc)

    # ------------------------------------------------------------------ data channel
    def frame_packet(self, frame_number: int, bodies: list[tuple[str, tuple, tuple, bool]],
                     mid_exposure_s: float, transmit_s: float | None = None) -> bytes:
        """NAT_FRAMEOFDATA of (name, Y-up position, quaternion x y z w, tracked) bodies."""
        sized = self.version >= (4, 1)
        with self._lock:
            for name, *_ in bodies:
                if name not in self.ids:
                    self.ids[name] = len(self.ids) + 1
                    self._changed_until = frame_number + 20  # flag "tracked models changed" a while
            ids = dict(self.ids)
        rbs = b"".join(_RB.pack(ids[n], *p, *q, 0.0002, 1 if ok else 0) for n, p, q, ok in bodies)

        def section(count: int, data: bytes = b"") -> bytes:
            return struct.pack("<i", count) + (struct.pack("<i", len(data)) if sized else b"") + data

        out = struct.pack("<i", frame_number) + section(0) + section(0) + section(len(bodies), rbs)
        out += section(0)  # skeletons
        if sized:
            out += section(0)  # assets
        out += section(0) + section(0) + section(0)  # labeled markers, force plates, devices
        tx = time.monotonic() if transmit_s is None else transmit_s
        out += _SUFFIX.pack(0, 0, mid_exposure_s, int(mid_exposure_s * self.clock_hz),
                            int(tx * self.clock_hz), int(tx * self.clock_hz))
        if sized:
            out += struct.pack("<II", 0, 0)
        params = 0x02 if frame_number < self._changed_until else 0
        out += struct.pack("<hi", params, 0)  # params, end-of-data tag
        return _pkt(nn.NAT_FRAMEOFDATA, out)

    def send(self, packet: bytes) -> None:
        """To the multicast group, or to every unicast client heard from recently."""
        if self.multicast_group:
            targets = [(self.multicast_group, self.multicast_port)]
        else:
            now = time.monotonic()
            with self._lock:
                for a in [a for a, t in self.clients.items() if now - t > CLIENT_TIMEOUT_S]:
                    del self.clients[a]
                targets = list(self.clients)
        for addr in targets:
            try:
                self.data.sendto(packet, addr)
            except OSError as exc:
                log.debug("NatNet frame to %s failed: %s", addr, exc)
        self.frames_sent += 1


class NatNetFeedSink:
    """MocapFrame (ENU) → NatNet frame of data (Y-up), frame number = the frame's seq."""

    def __init__(self, server: NatNetServer) -> None:
        self.server = server

    def __call__(self, frame: MocapFrame) -> None:
        if not 0 <= frame.seq < 2**31:  # NatNet's frame number is an int32: not representable
            return
        bodies = []
        for b in frame.bodies:
            p, q = enu_to_yup(b.position, b.orientation)
            bodies.append((b.name, p, q, b.valid))
        self.server.send(self.server.frame_packet(frame.seq, bodies, frame.stamp_s))


def body_map_toml(scenario: Scenario, human: str | Sequence[str] = "human",
                  drone: str | Sequence[str] = defaults.DRONE) -> str:
    """The body map of the simulated world's bodies (names as :class:`MocapFeed` gives them; a
    world of several drones: ``human`` and ``drone`` name each of its people and drones)."""
    humans = [human] if isinstance(human, str) else list(human)
    drones = [drone] if isinstance(drone, str) else list(drone)
    lines = ["# body map of the simulated world (written by asfm)", ""]
    for h in humans:
        lines += [f'[bodies."{h}"]', 'kind = "human"', ""]
    for d in drones:
        lines += [f'[bodies."{d}"]', 'kind = "drone"', ""]
    lines += ['[bodies."ped*"]', 'kind = "pedestrian"', ""]
    for b in obstacle_bodies(scenario):
        lines += [f'[bodies."{b.name}"]', 'kind = "obstacle"']
        if isinstance(b.shape, Cylinder):
            lines.append(f'shape = {{ type = "cylinder", radius_m = {b.shape.radius_m!r}, '
                         f'height_m = {b.shape.height_m!r} }}')
        elif isinstance(b.shape, Box):
            sx, sy, sz = b.shape.size_m
            bottom = f", bottom_m = {b.shape.bottom_m!r}" if b.shape.bottom_m else ""
            lines.append(f'shape = {{ type = "box", size_m = [{sx!r}, {sy!r}, {sz!r}]{bottom} }}')
        lines.append("")
    return "\n".join(lines)
