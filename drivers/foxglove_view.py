"""Foxglove live view of asfm: a 3D scene of the forces and plain channels for plots.

Served with ``foxglove-sdk`` (the Foxglove WebSocket protocol; open Foxglove → "Open
connection" → ``ws://HOST:PORT``). Everything is in the ENU world frame ``world``.

Channels (``<drone>`` is the telemetry key's drone chunk):

=============================  =============================================================
``/asfm/scene``                ``foxglove.SceneUpdate`` (protobuf): entities below
``/asfm/<drone>/distances``    companion error, distance to the human, nearest person, floor [m]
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
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import foxglove
import foxglove.messages as fm
import msgspec
from foxglove.channels import SceneUpdateChannel

from asfm.schemas import MocapFrame, Telemetry, defaults

from . import viz_style as vs

_json = msgspec.json.Encoder()
STATES = ("IDLE", "TAKEOFF", "FOLLOW", "HOLD", "LANDING", "LANDED", "FAILSAFE")
SCENE_TOPIC = "/asfm/scene"
FRAME_ID = "world"

_NUM = {"type": ["number", "null"]}
_VEC = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "norm": _NUM}}


def _obj(props: dict[str, Any], title: str) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props}


PLOT_SCHEMAS: dict[str, dict[str, Any]] = {
    "distances": _obj({"companion_m": _NUM, "human_m": _NUM, "nearest_person_m": _NUM, "floor_m": _NUM},
                      "asfm.Distances"),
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
                      "nearest_person_m": tel.nearest_person_m, "floor_m": floor_m},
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


class FoxgloveView:
    """Channels on one foxglove ``Context``, fed with asfm messages (thread-safe: one lock).

    ``serve(host, port)`` starts a WebSocket server on this context (port 0: any free port).
    Scene updates are rate-limited to ``scene_rate_hz``; the plot channels get every
    telemetry message. Create the view with the ``drones`` you expect and before ``serve``:
    foxglove-sdk 0.30 advertises a channel created while a client is connected before it can
    take subscriptions to it (the client's immediate subscribe is refused, "Unknown channel
    ID", seen here about one time in six), so channels of a drone first heard later may
    need the client to reconnect.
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
        self.scene_period_s = 1.0 / scene_rate_hz if scene_rate_hz > 0 else 0.0
        self._scene_ch = SceneUpdateChannel(SCENE_TOPIC, context=self.context)
        self._plot_ch: dict[str, dict[str, foxglove.Channel]] = {}
        self._frame: MocapFrame | None = None
        self._tel: dict[str, Telemetry] = {}
        self._last_scene = -math.inf
        self._lock = threading.Lock()
        self.server = None
        self.scene_updates = 0
        for d in drones:
            self._channels(d)

    def serve(self, host: str = "127.0.0.1", port: int = 8765, name: str = "asfm"):
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        return self.server

    @property
    def port(self) -> int | None:
        return self.server.port if self.server is not None else None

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
            if now_s - self._last_scene >= self.scene_period_s:
                self._last_scene = now_s
                self._scene_ch.log(self.scene.update(self._frame, self._tel))
                self.scene_updates += 1

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None


def build_layout(drone: str = defaults.DRONE):
    """The Foxglove layout of ``deploy/foxglove-layout.json`` (``foxglove.layouts``): the 3D
    scene on the left; on the right the distance, force, setpoint and latency/rate plots and
    the state timeline of ``drone``'s plain channels."""
    import foxglove.layouts as fl

    def series(path: str, label: str, rgba=None, style=None) -> fl.PlotSeries:
        return fl.PlotSeries(value=f"/asfm/{drone}/{path}", label=label, enabled=True,
                             timestamp_method="receiveTime", color=vs.hex_colour(rgba) if rgba else None,
                             line_style=style)

    def plot(title: str, paths: list[fl.PlotSeries], y_label: str) -> fl.SplitItem:
        return fl.SplitItem(content=fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=paths, show_legend=True, legend_display="floating", is_synced=True, x_axis_val="timestamp",
            time_window_mode="sliding", following_view_width=30.0, y_axis_label=y_label)))

    scene = fl.ThreeDeePanel(title="asfm scene", config=fl.ThreeDeeConfig(
        follow_tf=FRAME_ID, follow_mode="follow-none",
        topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
        camera_state=fl.ThreeDeeCameraState(distance=18.0, perspective=True, phi=55.0, theta_offset=30.0,
                                            target=(0.0, 0.0, 0.0), target_offset=(0.0, 0.0, 0.0),
                                            target_orientation=(0.0, 0.0, 0.0, 1.0), fovy=45.0, near=0.05,
                                            far=500.0)))
    red, grey, people = (1.0, 0.0, 0.0, 1.0), (0.6, 0.6, 0.6, 1.0), vs.FORCE_STYLE["people"][1]
    plots = fl.SplitContainer(direction="column", items=[
        plot("distances", [series("distances.companion_m", "companion error", vs.COMPANION_RGBA),
                           series("distances.nearest_person_m", "nearest person", people),
                           series("distances.floor_m", "separation floor", red, "dashed")], "m"),
        plot("forces |f|", [series(f"forces.{c}.norm", label, rgba)
                            for c, (label, rgba) in vs.FORCE_STYLE.items()], "m/s²"),
        plot("setpoint, horizontal", [series("setpoint.raw_h_mps", "before shaping", grey),
                                      series("setpoint.shaped_h_mps", "sent", vs.DRONE_RGBA),
                                      series("setpoint.max_speed_h_mps", "limit", red, "dashed")], "m/s"),
        plot("latency and rates", [series("latency.latency_ms", "frame → setpoint [ms]"),
                                   series("latency.mocap_age_ms", "mocap age [ms]"),
                                   series("rates.setpoint_hz", "setpoints [Hz]")], ""),
        fl.SplitItem(proportion=0.6, content=fl.StateTransitionsPanel(
            title="state", config=fl.StateTransitionsConfig(
                paths=[fl.StateTransitionsSeries(value=f"/asfm/{drone}/state.state", label="supervisor",
                                                 timestamp_method="receiveTime")],
                is_synced=True, time_window_mode="sliding"))),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=scene), fl.SplitItem(proportion=2, content=plots)]))


def layout_json(drone: str = defaults.DRONE) -> str:
    """:func:`build_layout` as the indented JSON that ships in ``deploy/``."""
    import json as _json

    return _json.dumps(_json.loads(build_layout(drone).to_json()), indent=2) + "\n"
