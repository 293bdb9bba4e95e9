"""Foxglove live view of asfm: a 3D scene of the forces and plain channels for plots.

Served with ``foxglove-sdk`` (the Foxglove WebSocket protocol; open Foxglove → "Open
connection" → ``ws://HOST:PORT``). Everything is in the ENU world frame ``world``.

Channels (``<drone>`` is the telemetry key's drone chunk):

=============================  =============================================================
``/asfm/scene``                ``foxglove.SceneUpdate`` (protobuf): entities below
``/asfm/<drone>/distances``    companion error, distance to the human, nearest person, floor,
                               nearest other drone (centres; none alone) [m]
``/asfm/<drone>/forces``       each force component {x, y, z, norm} [m/s²]
``/asfm/<drone>/setpoint``     velocity before (``raw``) and after (``shaped``) shaping, and
                               the shaping limits [m/s]
``/asfm/<drone>/rates``        control tick and setpoint rates [Hz]
``/asfm/<drone>/latency``      frame → setpoint latency, mocap age [ms]
``/asfm/<drone>/state``        supervisor state (name and index), reason, active guards
=============================  =============================================================

Scene entities (ids): ``person/<name>`` (cylinder; the accompanied human coloured and
labelled), ``personal_space/<name>`` (disc of radius ``personal_space_m`` on the floor),
``obstacle/<name>``, ``<drone>/drone`` (box), ``<drone>/companion`` and
``<drone>/companion_pred`` (spheres), ``<drone>/companion_zone`` (disc),
``<drone>/prediction`` (the human's predicted path, a line on the floor) and
``<drone>/force/<component>`` (arrows from the drone, ``viz_style`` scale and colours).
Every entity has a lifetime of ``lifetime_s``: when the feed stops the scene empties
instead of showing a frozen flight.

Subprotocols: foxglove-sdk 0.30 accepts only ``foxglove.sdk.v1`` and ``foxglove.sdk.v1.1``
(its handshake answers anything else with HTTP 400) and has no setting for more. Clients of
the older name, ``foxglove.websocket.v1`` (Lichtblick, Foxglove Studio), speak the same
protocol as ``foxglove.sdk.v1`` (the same messages: channels advertised with their schema
inline), only under the old name. So the SDK server listens on a loopback port of its own
and :class:`SubprotocolFront` owns the public ``host:port``: it renames the legacy offer in
the upgrade request, the SDK's answer back, and then relays bytes both ways untouched.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections.abc import Sequence
from typing import Any

import foxglove
import foxglove.messages as fm
import msgspec
from foxglove.channels import SceneUpdateChannel

from asfm.schemas import MocapFrame, Telemetry, defaults

from . import viz_style as vs

log = logging.getLogger("asfm.drivers.foxglove_view")
_json = msgspec.json.Encoder()
STATES = ("IDLE", "TAKEOFF", "FOLLOW", "HOLD", "LANDING", "LANDED", "FAILSAFE")
SCENE_TOPIC = "/asfm/scene"
FRAME_ID = "world"

_NUM = {"type": ["number", "null"]}
_VEC = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "norm": _NUM}}


def _obj(props: dict[str, Any], title: str) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props}


PLOT_SCHEMAS: dict[str, dict[str, Any]] = {
    "distances": _obj({"companion_m": _NUM, "human_m": _NUM, "nearest_person_m": _NUM, "floor_m": _NUM,
                       "nearest_drone_m": _NUM}, "asfm.Distances"),
    "forces": _obj({c: _VEC for c in vs.FORCE_COMPONENTS}, "asfm.ForceComponents"),
    "setpoint": _obj({"raw": _VEC, "shaped": _VEC, "raw_h_mps": _NUM, "shaped_h_mps": _NUM,
                      "max_speed_h_mps": _NUM, "max_speed_v_mps": _NUM}, "asfm.SetpointShaping"),
    "rates": _obj({"tick_hz": _NUM, "setpoint_hz": _NUM}, "asfm.Rates"),
    "latency": _obj({"latency_ms": _NUM, "mocap_age_ms": _NUM}, "asfm.Latency"),
    "state": _obj({"state": {"type": "string"}, "state_index": {"type": "integer"},
                   "reason": {"type": "string"}, "guards": {"type": "string"}}, "asfm.State"),
}


def _v(p) -> fm.Vector3:
    return fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _c(rgba) -> fm.Color:
    return fm.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def _pose(p, q=_IDENTITY) -> fm.Pose:
    return fm.Pose(position=_v(p), orientation=fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def arrow_orientation(d) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) turning +x onto the direction ``d`` (an arrow's axis)."""
    n = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    if n < 1e-12:
        return (0.0, 0.0, 0.0, 1.0)
    ux, uy, uz = d[0] / n, d[1] / n, d[2] / n
    # q = (x̂ × u, 1 + x̂·u) normalised; x̂ × u = (0, −uz, uy)
    w = 1.0 + ux
    if w < 1e-9:  # opposite to +x: half turn about z
        return (0.0, 0.0, 1.0, 0.0)
    qn = math.sqrt(w * w + uz * uz + uy * uy)
    return (0.0, -uz / qn, uy / qn, w / qn)


def _vec_json(v) -> dict[str, float | None]:
    if v is None:
        return {"x": None, "y": None, "z": None, "norm": None}
    return {"x": v[0], "y": v[1], "z": v[2], "norm": math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)}


def plot_messages(tel: Telemetry, *, floor_m: float, max_speed_h_mps: float,
                  max_speed_v_mps: float) -> dict[str, dict[str, Any]]:
    """The plain plot channels' messages of one telemetry message ({channel leaf: JSON})."""
    f = tel.forces
    sp = tel.setpoint.velocity if tel.setpoint else None
    raw = tel.setpoint_raw

    def h(v):
        return None if v is None else math.hypot(v[0], v[1])

    return {
        "distances": {"companion_m": tel.distance_companion_m, "human_m": tel.distance_human_m,
                      "nearest_person_m": tel.nearest_person_m, "floor_m": floor_m,
                      "nearest_drone_m": tel.nearest_drone_m},
        "forces": {c: _vec_json(getattr(f, c) if f else None) for c in vs.FORCE_COMPONENTS},
        "setpoint": {"raw": _vec_json(raw), "shaped": _vec_json(sp), "raw_h_mps": h(raw),
                     "shaped_h_mps": h(sp), "max_speed_h_mps": _finite(max_speed_h_mps),
                     "max_speed_v_mps": _finite(max_speed_v_mps)},
        "rates": {"tick_hz": tel.tick_rate_hz, "setpoint_hz": tel.setpoint_rate_hz},
        "latency": {"latency_ms": tel.latency_ms, "mocap_age_ms": tel.mocap_age_ms},
        "state": {"state": tel.state, "state_index": STATES.index(tel.state) if tel.state in STATES else -1,
                  "reason": tel.reason, "guards": ",".join(tel.guards)},
    }


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


class SceneBuilder:
    """Pure: mocap frame + telemetry of each drone → ``foxglove.SceneUpdate``."""

    def __init__(self, *, personal_space_m: float = 0.5, person_height_m: float = 1.8,
                 companion_zone_m: float = vs.COMPANION_ZONE_RADIUS_M, lifetime_s: float = 1.0) -> None:
        self.personal_space_m = personal_space_m
        self.person_height_m = person_height_m
        self.companion_zone_m = companion_zone_m
        self.lifetime = fm.Duration(sec=int(lifetime_s), nsec=int((lifetime_s % 1.0) * 1e9))
        # built once: a scene of 30 people is ~100 of these per update (bench/bench_viz.py)
        d, h, r2 = 2 * vs.PERSON_RADIUS_M, person_height_m, 2 * personal_space_m
        self._person_size, self._disc_size = _v((d, d, h)), _v((r2, r2, 0.02))
        self._rgba = {k: _c(v) for k, v in (("human", vs.HUMAN_RGBA), ("pedestrian", vs.PEDESTRIAN_RGBA),
                                             ("space", vs.PERSONAL_SPACE_RGBA))}

    def _entity(self, eid: str, ts: fm.Timestamp, **prims) -> fm.SceneEntity:
        return fm.SceneEntity(timestamp=ts, frame_id=FRAME_ID, id=eid, lifetime=self.lifetime, **prims)

    def bodies(self, frame: MocapFrame, ts: fm.Timestamp) -> list[fm.SceneEntity]:
        out = []
        h = self.person_height_m
        for b in frame.bodies:
            if not b.valid:
                continue
            x, y, _ = b.position
            if b.kind in ("human", "pedestrian"):
                rgba = self._rgba[b.kind]
                texts = [fm.TextPrimitive(pose=_pose((x, y, h + 0.25)), billboard=True, font_size=14.0,
                                          scale_invariant=True, color=rgba,
                                          text=f"{b.name} (accompanied)")] if b.kind == "human" else None
                out.append(self._entity(f"person/{b.name}", ts, cylinders=[fm.CylinderPrimitive(
                    pose=_pose((x, y, h / 2)), size=self._person_size, bottom_scale=1.0, top_scale=1.0,
                    color=rgba)], texts=texts))
                out.append(self._entity(f"personal_space/{b.name}", ts, cylinders=[fm.CylinderPrimitive(
                    pose=_pose((x, y, 0.01)), size=self._disc_size, bottom_scale=1.0, top_scale=1.0,
                    color=self._rgba["space"])]))
            elif b.kind == "obstacle":
                s = b.shape
                if s is not None and hasattr(s, "size_m"):
                    sx, sy, sz = s.size_m
                    zc = s.bottom_m + sz / 2
                    prim = {"cubes": [fm.CubePrimitive(pose=_pose((x, y, zc)), size=_v((sx, sy, sz)),
                                                       color=_c(vs.OBSTACLE_RGBA))]}
                else:
                    r = getattr(s, "radius_m", 0.3)
                    hz = getattr(s, "height_m", 2.0)
                    prim = {"cylinders": [fm.CylinderPrimitive(
                        pose=_pose((x, y, hz / 2)), size=_v((2 * r, 2 * r, hz)), bottom_scale=1.0,
                        top_scale=1.0, color=_c(vs.OBSTACLE_RGBA))]}
                out.append(self._entity(f"obstacle/{b.name}", ts, **prim))
        return out

    def drone(self, drone: str, tel: Telemetry, ts: fm.Timestamp) -> list[fm.SceneEntity]:
        out = []
        p = tel.drone_position
        if p is not None:
            out.append(self._entity(f"{drone}/drone", ts, cubes=[fm.CubePrimitive(
                pose=_pose(p), size=_v(vs.DRONE_SIZE_M), color=_c(vs.DRONE_RGBA))],
                texts=[fm.TextPrimitive(pose=_pose((p[0], p[1], p[2] + 0.3)), billboard=True, font_size=14.0,
                                        scale_invariant=True, color=_c(vs.DRONE_RGBA),
                                        text=f"{drone} {tel.state}")]))
        s = 0.18
        if tel.companion_point is not None:
            out.append(self._entity(f"{drone}/companion", ts, spheres=[fm.SpherePrimitive(
                pose=_pose(tel.companion_point), size=_v((s, s, s)), color=_c(vs.COMPANION_RGBA))]))
            r2 = 2 * self.companion_zone_m
            out.append(self._entity(f"{drone}/companion_zone", ts, cylinders=[fm.CylinderPrimitive(
                pose=_pose(tel.companion_point), size=_v((r2, r2, 0.02)), bottom_scale=1.0, top_scale=1.0,
                color=_c(vs.COMPANION_ZONE_RGBA))]))
        if tel.companion_point_pred is not None:
            out.append(self._entity(f"{drone}/companion_pred", ts, spheres=[fm.SpherePrimitive(
                pose=_pose(tel.companion_point_pred), size=_v((s, s, s)), color=_c(vs.COMPANION_PRED_RGBA))]))
        if tel.prediction is not None and tel.prediction.points:
            pts = [fm.Point3(x=float(q[0]), y=float(q[1]), z=0.05) for q in tel.prediction.points]
            if tel.human_position is not None:
                pts.insert(0, fm.Point3(x=tel.human_position[0], y=tel.human_position[1], z=0.05))
            out.append(self._entity(f"{drone}/prediction", ts, lines=[fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineStrip, thickness=0.05, points=pts,
                color=_c(vs.PREDICTION_RGBA))]))
        if tel.forces is not None and p is not None:
            for comp, (_, rgba) in vs.FORCE_STYLE.items():
                f = getattr(tel.forces, comp)
                n = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
                length = min(vs.FORCE_SCALE_M_PER_MPS2 * n, vs.FORCE_ARROW_MAX_M)
                head = min(0.12, 0.4 * length)
                out.append(self._entity(f"{drone}/force/{comp}", ts, arrows=[fm.ArrowPrimitive(
                    pose=_pose(p, arrow_orientation(f)), shaft_length=max(length - head, 0.0),
                    shaft_diameter=0.03, head_length=head, head_diameter=0.08, color=_c(rgba))]))
        return out

    def update(self, frame: MocapFrame | None, telemetry: dict[str, Telemetry],
               ts: fm.Timestamp | None = None) -> fm.SceneUpdate:
        ts = ts or fm.Timestamp.now()
        ents = self.bodies(frame, ts) if frame is not None else []
        for drone, tel in telemetry.items():
            ents.extend(self.drone(drone, tel, ts))
        return fm.SceneUpdate(entities=ents)


# --------------------------------------------------------------------------- subprotocol front

SDK_SUBPROTOCOLS = ("foxglove.sdk.v1.1", "foxglove.sdk.v1")  # what foxglove-sdk 0.30's handshake accepts
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"  # Lichtblick, Foxglove Studio: foxglove.sdk.v1 on the wire
_LEGACY_AS = "foxglove.sdk.v1"  # what a legacy offer is renamed to for the SDK
HANDSHAKE_MAX_BYTES = 16 * 1024  # an upgrade request or answer longer than this is not a Foxglove client's
HANDSHAKE_TIMEOUT_S = 5.0  # a peer that has not finished its handshake by then is dropped [s]
ACCEPT_RETRY_S = 0.1  # pause after a failed accept() (out of file descriptors) [s]
RELAY_CHUNK_BYTES = 256 * 1024  # one recv() of the relay: a scene update is tens of kB [bytes]
# A client that acknowledges nothing for this long (gone without closing: Wi-Fi lost) is dropped,
# so its relay does not hold two threads for the kernel's ~15 min retransmission timeout [s].
CLIENT_ACK_TIMEOUT_S = 10.0
_PROTOCOL_HEADER = b"sec-websocket-protocol"


def _header_name(line: bytes) -> bytes:
    return line.partition(b":")[0].strip().lower()


def offered_subprotocols(lines: list[bytes]) -> list[str]:
    """The subprotocols a WebSocket upgrade request's header lines offer, in order."""
    out = []
    for line in lines[1:]:
        if _header_name(line) == _PROTOCOL_HEADER:
            out += [v.strip().decode("latin-1") for v in line.partition(b":")[2].split(b",") if v.strip()]
    return out


def rewrite_request(head: bytes) -> tuple[bytes, bool]:
    """An upgrade request for the SDK: a legacy-only offer renamed; True when it was.

    ``head`` is the request up to and including its blank line. An offer naming any SDK
    subprotocol is left as it is (the SDK chooses); one naming neither is left too (the SDK
    refuses it, as before).
    """
    lines = head[:-4].split(b"\r\n")
    offered = offered_subprotocols(lines)
    if any(o in SDK_SUBPROTOCOLS for o in offered) or LEGACY_SUBPROTOCOL not in offered:
        return head, False
    kept = [lines[0]] + [ln for ln in lines[1:] if _header_name(ln) != _PROTOCOL_HEADER]
    kept.append(b"Sec-WebSocket-Protocol: " + _LEGACY_AS.encode())
    return b"\r\n".join(kept) + b"\r\n\r\n", True


def rewrite_response(head: bytes) -> bytes:
    """The SDK's answer to a renamed offer, with the chosen subprotocol named back as offered."""
    lines = head[:-4].split(b"\r\n")
    out = [lines[0]]
    for line in lines[1:]:
        if _header_name(line) == _PROTOCOL_HEADER and line.partition(b":")[2].strip() == _LEGACY_AS.encode():
            line = b"Sec-WebSocket-Protocol: " + LEGACY_SUBPROTOCOL.encode()
        out.append(line)
    return b"\r\n".join(out) + b"\r\n\r\n"


def _read_head(sock: socket.socket) -> bytes | None:
    """Bytes from ``sock`` up to the end of an HTTP head (and whatever came with it), or None."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        if len(buf) > HANDSHAKE_MAX_BYTES:
            return None
        chunk = sock.recv(4096)
        if not chunk:
            return None
        buf += chunk
    return buf


def _peer(sock: socket.socket) -> str:
    try:
        host, port = sock.getpeername()[:2]
    except OSError:
        return "?"
    return f"{host}:{port}"


def _head_and_rest(buf: bytes) -> tuple[bytes, bytes]:
    end = buf.find(b"\r\n\r\n") + 4
    return buf[:end], buf[end:]


class SubprotocolFront:
    """A TCP front on ``host:port`` for the SDK server on ``127.0.0.1:backend_port``.

    Each connection: the upgrade request is read, a ``foxglove.websocket.v1``-only offer is
    renamed ``foxglove.sdk.v1`` (:func:`rewrite_request`), the SDK's answer renamed back
    (:func:`rewrite_response`); then bytes are relayed both ways as they come (two threads per
    client, blocking sockets, ``TCP_NODELAY``; each relay step is a ``recv``/``sendall`` pair,
    a few µs of Python per WebSocket write of the SDK). When either side closes, both do.
    A slow client backs up into the socket buffers and then into the SDK's per-client queue,
    which drops the oldest data messages as it does for a direct client; one that acknowledges
    nothing for ``CLIENT_ACK_TIMEOUT_S`` is dropped. The SDK sees every client as a loopback
    peer of this front (its log lines name 127.0.0.1); the front logs the real address.
    """

    def __init__(self, host: str, port: int, backend_port: int) -> None:
        self.backend = ("127.0.0.1", backend_port)
        family, _, _, _, addr = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM,
                                                   flags=socket.AI_PASSIVE)[0]
        self._listener = socket.create_server(addr, family=family, backlog=16)
        self.port: int = self._listener.getsockname()[1]
        self._lock = threading.Lock()
        self._socks: set[socket.socket] = set()
        self._closed = False
        self.connections = 0  # accepted so far
        self.renamed = 0  # of which offered only foxglove.websocket.v1
        self._thread = threading.Thread(target=self._accept, name="asfm-foxglove-front", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._listener.accept()
            except OSError as exc:
                if self._closed:  # close() shut the listener
                    return
                log.warning("foxglove front: accept failed (%s); retrying", exc)  # e.g. out of fds
                time.sleep(ACCEPT_RETRY_S)
                continue
            self.connections += 1
            threading.Thread(target=self._serve, args=(conn,), name="asfm-foxglove-client",
                             daemon=True).start()

    def _track(self, *socks: socket.socket) -> bool:
        with self._lock:
            if self._closed:
                return False
            self._socks.update(socks)
            return True

    def _serve(self, client: socket.socket) -> None:
        backend = None
        try:
            if not self._track(client):
                return
            client.settimeout(HANDSHAKE_TIMEOUT_S)
            buf = _read_head(client)
            if buf is None:
                return
            head, rest = _head_and_rest(buf)
            head, renamed = rewrite_request(head)
            backend = socket.create_connection(self.backend, timeout=HANDSHAKE_TIMEOUT_S)
            if not self._track(backend):
                return
            for s in (client, backend):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if hasattr(socket, "TCP_USER_TIMEOUT"):  # Linux
                client.setsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT,
                                  int(CLIENT_ACK_TIMEOUT_S * 1000))  # [ms]
            backend.sendall(head + rest)
            log.info("foxglove: client %s connected%s", _peer(client),
                     f" (offers only {LEGACY_SUBPROTOCOL}: served as {_LEGACY_AS})" if renamed else "")
            if renamed:
                with self._lock:
                    self.renamed += 1
                answer = _read_head(backend)
                if answer is None:
                    return
                ahead, arest = _head_and_rest(answer)
                client.sendall(rewrite_response(ahead) + arest)
            client.settimeout(None)
            backend.settimeout(None)
            down = threading.Thread(target=self._relay, args=(backend, client), daemon=True,
                                    name="asfm-foxglove-relay")
            down.start()
            self._relay(client, backend)
            down.join()
        except OSError as exc:
            log.debug("foxglove front: connection ended: %s", exc)
        finally:
            for s in (client, backend):
                if s is not None:
                    self._drop(s)

    def _relay(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(RELAY_CHUNK_BYTES)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        # Either side gone: end both directions (the other relay's recv returns at once).
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def _drop(self, s: socket.socket) -> None:
        with self._lock:
            self._socks.discard(s)
        s.close()

    def close(self) -> None:
        """Stop accepting and end every relayed connection."""
        with self._lock:
            self._closed = True
            socks = list(self._socks)
        try:
            self._listener.shutdown(socket.SHUT_RDWR)  # wakes the accept() (Linux)
        except OSError:
            pass
        self._listener.close()
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self._thread.join(2.0)


class FoxgloveView:
    """Channels on one foxglove ``Context``, fed with asfm messages (thread-safe: one lock).

    ``serve(host, port)`` starts a WebSocket server on this context (port 0: any free port),
    behind a :class:`SubprotocolFront` so that ``foxglove.websocket.v1`` clients connect too.
    The plot channels get every telemetry message. Scene updates are due on a fixed grid of
    monotonic deadlines ``t0 + k / scene_rate_hz`` (t0: the first telemetry message): a message
    at or past the next deadline publishes one update and the next deadline is the first grid
    point after it. Deadlines missed while no telemetry came are skipped, never made up in a
    burst, and the grid does not slide by how late a message was: with telemetry every 20 ms
    a 20 Hz scene runs at 20 Hz (spacings of 40 and 60 ms), not at 16.7 Hz (every third
    message) as it did when each update restarted the period at its own arrival.

    Create the view with every drone of the site in ``drones`` and before ``serve`` (``asfm
    foxglove --drones``/``--config``): foxglove-sdk 0.30 advertises a channel created while a
    client is connected before it can take subscriptions to it (the client's immediate
    subscribe is refused, "Unknown channel ID", seen here about one time in six), so the
    channels of a drone first heard later may need the client to reconnect.
    """

    def __init__(self, *, scene_rate_hz: float = 20.0, personal_space_m: float = 0.5,
                 person_height_m: float = 1.8, max_speed_h_mps: float = 2.5, max_speed_v_mps: float = 1.0,
                 lifetime_s: float = 1.0, drones: tuple[str, ...] = ()) -> None:
        self.context = foxglove.Context()
        self.scene = SceneBuilder(personal_space_m=personal_space_m, person_height_m=person_height_m,
                                  lifetime_s=lifetime_s)
        self.floor_m = personal_space_m
        self.max_h = max_speed_h_mps
        self.max_v = max_speed_v_mps
        self.scene_period_s = 1.0 / scene_rate_hz if scene_rate_hz > 0 else 0.0  # 0: every message
        self._scene_ch = SceneUpdateChannel(SCENE_TOPIC, context=self.context)
        self._plot_ch: dict[str, dict[str, foxglove.Channel]] = {}
        self._frame: MocapFrame | None = None
        self._tel: dict[str, Telemetry] = {}
        self._scene_t0: float | None = None  # the deadline grid's origin [s, time.monotonic()]
        self._scene_k = 0  # index of the next due deadline on that grid
        self._lock = threading.Lock()
        self.server = None
        self.front: SubprotocolFront | None = None
        self.scene_updates = 0
        for d in drones:
            self._channels(d)

    def serve(self, host: str = "127.0.0.1", port: int = 8765, name: str = "asfm"):
        """Serve on ``host:port``: the SDK server on a loopback port, the front on this one."""
        server = foxglove.start_server(name=name, host="127.0.0.1", port=0, context=self.context)
        try:
            self.front = SubprotocolFront(host, port, backend_port=server.port)
        except BaseException:
            server.stop()
            raise
        self.server = server
        return server

    @property
    def port(self) -> int | None:
        """The port clients connect to (the front's)."""
        return self.front.port if self.front is not None else None

    def scene_due(self, now_s: float) -> bool:
        """True when a scene update is due at ``now_s``; then the next deadline is set.

        Deadline k is ``t0 + k · scene_period_s``, computed from the origin (no accumulated
        rounding). Called under the lock.
        """
        p = self.scene_period_s
        if p <= 0:
            return True
        if self._scene_t0 is None:
            self._scene_t0, self._scene_k = now_s, 1
            return True
        if now_s < self._scene_t0 + self._scene_k * p:
            return False
        # the first grid point after now: every deadline passed meanwhile is skipped
        self._scene_k = max(self._scene_k + 1, math.floor((now_s - self._scene_t0) / p) + 1)
        return True

    def _channels(self, drone: str) -> dict[str, foxglove.Channel]:
        ch = self._plot_ch.get(drone)
        if ch is None:
            ch = self._plot_ch[drone] = {
                leaf: foxglove.Channel(f"/asfm/{drone}/{leaf}", schema=schema, context=self.context)
                for leaf, schema in PLOT_SCHEMAS.items()
            }
        return ch

    def on_frame(self, frame: MocapFrame) -> None:
        with self._lock:
            self._frame = frame

    def on_telemetry(self, drone: str, tel: Telemetry, now_s: float | None = None) -> None:
        now_s = time.monotonic() if now_s is None else now_s
        with self._lock:
            self._tel[drone] = tel
            ch = self._channels(drone)
            for leaf, msg in plot_messages(tel, floor_m=self.floor_m, max_speed_h_mps=self.max_h,
                                           max_speed_v_mps=self.max_v).items():
                ch[leaf].log(_json.encode(msg))  # bytes: 3× cheaper than the SDK encoding a dict (bench_viz)
            if self.scene_due(now_s):
                self._scene_ch.log(self.scene.update(self._frame, self._tel))
                self.scene_updates += 1

    def close(self) -> None:
        if self.front is not None:
            self.front.close()
            self.front = None
        if self.server is not None:
            self.server.stop()
            self.server = None


def _drone_list(drones) -> list[str]:
    names = [drones] if isinstance(drones, str) else list(drones)
    if not names:
        raise ValueError("a layout needs at least one drone")
    return names


def build_layout(drones: str | Sequence[str] = defaults.DRONE):
    """The Foxglove layout of ``deploy/foxglove-layout.json`` (``foxglove.layouts``): the 3D
    scene on the left (every drone is in it); on the right the distance, force, setpoint and
    latency/rate plots and the state timeline of a drone's plain channels. One drone (a name):
    that column. Several: one tab per drone, each that column for its drone (one plot per
    quantity and drone keeps each legend readable and the tabs cost nothing while hidden),
    with the distance to the nearest other drone in its distances plot."""
    import foxglove.layouts as fl

    names = _drone_list(drones)
    several = len(names) > 1
    red, grey, people = (1.0, 0.0, 0.0, 1.0), (0.6, 0.6, 0.6, 1.0), vs.FORCE_STYLE["people"][1]

    def column(drone: str) -> fl.SplitContainer:
        def series(path: str, label: str, rgba=None, style=None) -> fl.PlotSeries:
            return fl.PlotSeries(value=f"/asfm/{drone}/{path}", label=label, enabled=True,
                                 timestamp_method="receiveTime", color=vs.hex_colour(rgba) if rgba else None,
                                 line_style=style)

        def plot(title: str, paths: list[fl.PlotSeries], y_label: str) -> fl.SplitItem:
            return fl.SplitItem(content=fl.PlotPanel(title=f"{drone}: {title}" if several else title,
                                                     config=fl.PlotConfig(
                paths=paths, show_legend=True, legend_display="floating", is_synced=True,
                x_axis_val="timestamp", time_window_mode="sliding", following_view_width=30.0,
                y_axis_label=y_label)))

        distances = [series("distances.companion_m", "companion error", vs.COMPANION_RGBA),
                     series("distances.nearest_person_m", "nearest person", people),
                     series("distances.floor_m", "separation floor", red, "dashed")]
        if several:
            distances.append(series("distances.nearest_drone_m", "nearest drone", vs.DRONE_RGBA))
        return fl.SplitContainer(direction="column", items=[
            plot("distances", distances, "m"),
            plot("forces |f|", [series(f"forces.{c}.norm", label, rgba)
                                for c, (label, rgba) in vs.FORCE_STYLE.items()], "m/s²"),
            plot("setpoint, horizontal", [series("setpoint.raw_h_mps", "before shaping", grey),
                                          series("setpoint.shaped_h_mps", "sent", vs.DRONE_RGBA),
                                          series("setpoint.max_speed_h_mps", "limit", red, "dashed")], "m/s"),
            plot("latency and rates", [series("latency.latency_ms", "frame → setpoint [ms]"),
                                       series("latency.mocap_age_ms", "mocap age [ms]"),
                                       series("rates.setpoint_hz", "setpoints [Hz]")], ""),
            fl.SplitItem(proportion=0.6, content=fl.StateTransitionsPanel(
                title=f"{drone}: state" if several else "state", config=fl.StateTransitionsConfig(
                    paths=[fl.StateTransitionsSeries(value=f"/asfm/{drone}/state.state", label="supervisor",
                                                     timestamp_method="receiveTime")],
                    is_synced=True, time_window_mode="sliding"))),
        ])

    scene = fl.ThreeDeePanel(title="asfm scene", config=fl.ThreeDeeConfig(
        follow_tf=FRAME_ID, follow_mode="follow-none",
        topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
        camera_state=fl.ThreeDeeCameraState(distance=18.0, perspective=True, phi=55.0, theta_offset=30.0,
                                            target=(0.0, 0.0, 0.0), target_offset=(0.0, 0.0, 0.0),
                                            target_orientation=(0.0, 0.0, 0.0, 1.0), fovy=45.0, near=0.05,
                                            far=500.0)))
    right = (fl.TabContainer(tabs=[fl.TabItem(title=d, content=column(d)) for d in names]) if several
             else column(names[0]))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=scene), fl.SplitItem(proportion=2, content=right)]))


def layout_json(drones: str | Sequence[str] = defaults.DRONE) -> str:
    """:func:`build_layout` as the indented JSON that ships in ``deploy/`` (drone1's)."""
    import json as _json

    return _json.dumps(_json.loads(build_layout(drones).to_json()), indent=2) + "\n"
