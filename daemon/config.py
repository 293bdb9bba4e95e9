"""Daemon configuration: a TOML file decoded into frozen msgspec Structs, every error naming its key.

``asfm run --config FILE``. Every key is optional; the defaults are the embedded demo setup
(Zenoh peer on loopback, simulated vehicle on UDP loopback). Each tunable is declared once, below
(the daemon's sections) or in :mod:`asfm.daemon.model.params` (``[model]``), with its unit,
default and range (:func:`asfm.schemas.tunables.tunable`); msgspec checks the ranges while
decoding, ``__post_init__`` the rules that tie several keys together. Unknown keys are errors (a
typo must not silently keep a default). From the same declarations: the reference table
``docs/config-reference.md`` (``asfm config reference``) and the example ``deploy/asfm.toml``
(``asfm config example``), both checked against the code by the tests.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any, Literal

import msgspec

from asfm.schemas import defaults, tunables
from asfm.schemas.tunables import tunable

from .model.params import PRESETS, WEIGHT_SETS, ControllerParams
from .model.response import RESPONSES
from .tracker import Clock


class ConfigError(ValueError):
    """A bad configuration value; the message starts with the dotted key.

    It is always one line: a control character a value carries into the message (a path
    with a newline in it) is shown escaped, as ``repr`` would show it.
    """

    def __init__(self, message: str) -> None:
        super().__init__("".join(c if c.isprintable() else repr(c)[1:-1] for c in str(message)))


class _Section(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """A table of the config file."""


_RATE_HZ = dict(gt=0, le=500)  # the control tick and the streams it drives must stay schedulable
_TIMEOUT_S = dict(gt=0, le=3600)
_LAT = tunable(float, "latitude [°]", ge=-90, le=90)
_LON = tunable(float, "longitude [°]", ge=-180, le=180)
_ALT = tunable(float, "altitude AMSL [m]", ge=-1000, le=1.0e5)
_LOCAL = tunable(float, "[m]", ge=-1.0e6, le=1.0e6)
DronePose = Literal["mocap", "vehicle"]
LinkBack = Literal["land", "hold", "wait"]
_MAVLINK_SCHEMES = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")


class ZenohSection(_Section, frozen=True):
    endpoint: tunable(str, "the session's endpoint; \"\" = ASFM_ZENOH_ENDPOINT or tcp/127.0.0.1:7450 "
                      "(peer, loopback, no router)") = ""
    config_file: tunable(str, "a full Zenoh JSON5 config that replaces the embedded default, e.g. a "
                         "hardened site's /etc/asfm/site/daemon.json5 (asfm site init)") = ""


class MavlinkSection(_Section, frozen=True):
    url: tunable(str, "the autopilot's MAVLink connection: udpin:HOST:PORT, udpout:HOST:PORT, "
                 "tcp:HOST:PORT, tcpin:HOST:PORT or a serial device such as /dev/ttyUSB0,921600") = \
        defaults.MAVLINK_URL
    heartbeat_timeout_s: tunable(float, "no heartbeat for this long: the link is down [s]",
                                 **_TIMEOUT_S) = 3.0
    stream_silence_s: tunable(float, "a vehicle that streams (more than its heartbeat) and then sends "
                              "nothing for this long: the link is down, before the heartbeat time-out "
                              "(0: heartbeats only) [s]", ge=0, le=60) = 1.0
    command_timeout_s: tunable(float, "wait this long for a COMMAND_ACK [s]", **_TIMEOUT_S) = 1.0
    command_retries: tunable(int, "a command unanswered is sent again this many times", ge=0, le=100) = 3
    vision_rate_hz: tunable(float, "the drone's mocap pose → the autopilot's estimator "
                            "(VISION_POSITION_ESTIMATE); 0 = off [Hz]", ge=0, le=500) = 50.0
    drone_pose: tunable(DronePose, "where the drone's pose comes from: mocap (the body bodies.drone) or "
                        "vehicle (its own LOCAL_POSITION_NED: GPS, VIO, SITL), placed in the site's ENU by "
                        "p_site = local_origin_enu + Rz(local_yaw_rad)·p_local (deploy/AUTOPILOT.md)") = \
        "mocap"
    local_origin_enu: tunable(tuple[_LOCAL, _LOCAL, _LOCAL],
                              "the vehicle's local origin in the site's ENU (drone_pose = vehicle) [m]") = \
        (0.0, 0.0, 0.0)
    local_yaw_rad: tunable(float, "site east → the vehicle's local east, counter-clockwise [rad]",
                           ge=-math.pi, le=math.pi) = 0.0
    pose_rate_hz: tunable(float, "LOCAL_POSITION_NED + ATTITUDE asked for with drone_pose = vehicle [Hz]",
                          ge=0, le=500) = 50.0
    set_ekf_origin: tunable(bool, "send SET_GPS_GLOBAL_ORIGIN on every connection, so an EKF fed only "
                            "vision poses has an origin (ArduPilot needs one)") = False
    ekf_origin: tunable(tuple[_LAT, _LON, _ALT], "the EKF origin: latitude °, longitude °, altitude m "
                        "AMSL") = (0.0, 0.0, 0.0)
    stream_rate_hz: tunable(float, "SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED, … asked of the autopilot at "
                            "this rate on every (re)connection (ArduPilot sends them only when asked) [Hz]",
                            ge=0.5, le=500) = 20.0
    offboard_stream_margin_s: tunable(float, "PX4 takes OFFBOARD after > 1 s of setpoints at > 2 Hz; the "
                                      "driver streams this much longer before asking: what the link may "
                                      "delay its first setpoint by [s]", ge=0, le=5) = 0.3

    def __post_init__(self) -> None:
        if err := mavlink_url_error(self.url):
            raise ValueError(f"url: {err}")


LinkLossAction = Literal["land", "hold"]


class VehicleSection(_Section, frozen=True):
    """The autopilot's own link-loss failsafe: what flies the drone when this daemon cannot reach it
    (asfm.drivers.mavlink.params; deploy/AUTOPILOT.md). Its parameters are read at every connection
    and reported (asfm ctl status: vehicle_failsafe); with enforce_failsafe they are set and checked
    back, and take-off is refused, naming the parameter, until they hold."""

    enforce_failsafe: tunable(bool, "set the vehicle's link-loss failsafe parameters below at every "
                              "connection, check them back, refuse take-off until they hold") = False
    link_loss_timeout_s: tunable(float, "our setpoints silent this long: ArduCopter stops flying the last "
                                 "velocity command (GUID_TIMEOUT), PX4 leaves OFFBOARD (COM_OF_LOSS_T); "
                                 "it flies on at that velocity meanwhile: at 1.1 m/s, 0.5 s and the "
                                 "autopilot's braking drift ≈ 1 m; the daemon's stream never pauses "
                                 "this long unless something is wrong [s]", ge=0.1, le=5) = 0.5
    link_loss_action: tunable(LinkLossAction, "then: land (ArduCopter FS_GCS_ENABLE 5, PX4 COM_OBL_RC_ACT 4) "
                              "or hold (FS_GCS_ENABLE 7 Brake, COM_OBL_RC_ACT 5 Hold)") = "land"
    gcs_loss_timeout_s: tunable(float, "ArduCopter: our heartbeat unheard this long → link_loss_action "
                                "(FS_GCS_TIMEOUT; PX4 acts on the setpoints' silence alone) [s]",
                                ge=2, le=120) = 3.0


class BodiesSection(_Section, frozen=True):
    human: tunable(str, "the accompanied human's mocap rigid-body name", min_length=1) = "human"
    drone: tunable(str, "the drone's mocap rigid-body name", min_length=1) = defaults.DRONE

    def __post_init__(self) -> None:
        if self.human == self.drone:
            raise ValueError(f"drone: must differ from bodies.human (both {self.human!r})")


class ControlSection(_Section, frozen=True):
    rate_hz: tunable(float, "the control tick; it sets model.dt_s [Hz]", **_RATE_HZ) = 50.0
    frame_grace_s: tunable(float, "wait this long past a tick deadline for a fresh frame: one mocap "
                           "period (≥ 8.3 ms at 120 Hz) makes every tick use a frame that arrived after its "
                           "deadline; below one control period [s]", ge=0, lt=1) = 0.010
    hold_frames_between_ticks: tunable(bool, "mocap frames that arrive after a tick wait, and are "
                                       "ingested in one batch just before the next deadline (fewer cold "
                                       "wake-ups; the tick still fires on the first frame after its "
                                       "deadline); false: each batch at once") = True
    late_tick_slots_max: tunable(int, "a tick k periods after the last (the slots between missed: a "
                                 "starved process) steps the controller min(k, this) times on its scene "
                                 "and sends the last command, so shaping and braking keep wall time "
                                 "(1: once, whatever the delay)", ge=1, le=10) = 3
    takeoff_height_m: tunable(float, "take-off height [m]", gt=0, le=100) = 1.8
    # 30 s: PX4 v1.15.2 in SITL took 9–19 s from arming to the height; 20 s left no margin.
    takeoff_timeout_s: tunable(float, "a take-off not done by then (from NAV_TAKEOFF accepted) is "
                               "abandoned [s]", **_TIMEOUT_S) = 30.0
    takeoff_reached_fraction: tunable(float, "take-off is done once the drone has climbed this fraction "
                                      "of takeoff_height_m above its height when it armed",
                                      gt=0, le=1) = 0.9
    in_air_height_m: tunable(float, "landed state unknown (no EXTENDED_SYS_STATE): an armed drone higher "
                             "than this is in the air; below takeoff_height_m [m]", gt=0, le=100) = 0.3
    land_timeout_s: tunable(float, "a landing not done by then is reported [s]", **_TIMEOUT_S) = 30.0
    # The autopilot's own land descends blind; under the daemon's velocity control the descent keeps
    # the separation floor, the approach envelope, the other drones' separation and downwash.
    land_descent_mps: tunable(float, "LANDING in the air with a fresh pose: descend under the guards at "
                              "this speed to land_handover_m, then the autopilot lands; 0: the autopilot's "
                              "land at once [m/s]", ge=0, le=3) = 0.7
    land_handover_m: tunable(float, "the guarded descent hands over to the autopilot's land at this "
                             "height (the geofence's floor does not hold it up); below takeoff_height_m "
                             "[m]", gt=0, le=100) = 0.2
    telemetry: tunable(bool, "publish telemetry on Zenoh every tick") = True
    cpu_latency_us: tunable(int, "≥ 0: hold a PM QoS request for at most this CPU wake-up latency while "
                            "running (asfm.daemon.cpu_latency; needs deploy/99-asfm-cpu-latency.rules); "
                            "-1: leave the CPUs alone [µs]", ge=-1, le=1_000_000) = -1

    def __post_init__(self) -> None:
        if not self.frame_grace_s < 1.0 / self.rate_hz:
            raise ValueError(f"frame_grace_s: must be below one control period (1/rate_hz = "
                             f"{1000.0 / self.rate_hz:.1f} ms), got {self.frame_grace_s:g} s")
        if not self.land_handover_m < self.takeoff_height_m:
            raise ValueError(f"land_handover_m: must be below takeoff_height_m "
                             f"({self.takeoff_height_m:g} m), got {self.land_handover_m:g}")
        if not self.in_air_height_m < self.takeoff_height_m:
            raise ValueError(f"in_air_height_m: must be below takeoff_height_m "
                             f"({self.takeoff_height_m:g} m), got {self.in_air_height_m:g}")


class SupervisorSection(_Section, frozen=True):
    human_timeout_s: tunable(float, "the human unseen this long → HOLD [s]", **_TIMEOUT_S) = 0.5
    human_land_timeout_s: tunable(float, "… this long → LANDING; ≥ human_timeout_s [s]", **_TIMEOUT_S) = 5.0
    drone_timeout_s: tunable(float, "the drone unseen this long → HOLD [s]", **_TIMEOUT_S) = 0.3
    drone_land_timeout_s: tunable(float, "… this long → LANDING; ≥ drone_timeout_s [s]", **_TIMEOUT_S) = 2.0
    battery_land_pct: tunable(float, "battery below this → LANDING [%]", ge=0, le=100) = 20.0
    auto_takeoff: tunable(bool, "take off as soon as human, drone and vehicle are seen") = False
    link_back_action: tunable(LinkBack, "the vehicle link back after a link-loss FAILSAFE with the vehicle "
                              "in the air: land it, hold it there until an operator says follow, or wait "
                              "for an operator (resume / land); a landing the loss interrupted, or a "
                              "battery below battery_land_pct, lands it whatever this says") = "land"
    request_window_s: tunable(float, "an operator request stamped further than this from this host's wall "
                              "clock is refused (a replay, or a clock not synchronised) [s]",
                              gt=0, le=3600) = 10.0

    def __post_init__(self) -> None:
        for what in ("human", "drone"):
            hold, land = getattr(self, f"{what}_timeout_s"), getattr(self, f"{what}_land_timeout_s")
            if land < hold:
                raise ValueError(f"{what}_land_timeout_s: must be ≥ supervisor.{what}_timeout_s "
                                 f"({hold:g} s), got {land:g}")


class TrackerSection(_Section, frozen=True):
    """Mocap input: velocity filter and the per-source trust rules (asfm.daemon.tracker)."""

    velocity_tau_s: tunable(float, "low-pass time constant of the finite-difference velocity [s]",
                            gt=0, le=10) = 0.08
    max_speed_mps: tunable(float, "jumps faster than this are mocap glitches: dropped [m/s]", gt=0) = 15.0
    clock: tunable(Clock, "shared: stamps are this host's time.monotonic() (sources on this machine, the "
                   "wire convention); per_source: a source on another host, its clock offset learned") = \
        "shared"
    max_stamp_offset_s: tunable(float, "|receive − stamp| (minus the learned offset) beyond this: dropped "
                                "[s]", gt=0) = defaults.MAX_STAMP_OFFSET_S
    max_seq_jump: tunable(int, "a sequence this far ahead of its source's is suspect",
                          ge=1, le=10**9) = 10_000
    max_frame_rate_hz: tunable(float, "no source sends faster: a sequence that advances more than "
                               "1 + Δstamp × this is a jump, re-locked only by a consistent stream [Hz]",
                               gt=0, le=1.0e6) = 2000.0
    publisher_silence_s: tunable(float, "a second publisher of a source whose publisher sent within this "
                                 "is an alarm (HOLD, its frames dropped) until it has been this silent; "
                                 "after this long a new publisher may take over the source [s]",
                                 gt=0, le=60) = 0.5
    resync_frames: tunable(int, "consistent suspect frames in a row that re-lock a source", ge=1, le=100) = 3
    sources: tunable(list[str], "the mocap sources frames are taken from (asfm/<site>/mocap/<source>/frame); "
                     "[] = any, each new one logged with its publisher") = msgspec.field(default_factory=list)
    max_position_m: tunable(float, "a coordinate beyond this is implausible: the body is left out [m]",
                            gt=0) = 1000.0
    frozen_after_s: tunable(float, "a drone in the air whose pose stays bit-identical this long is a "
                            "frozen feed: stale from then on (real mocap always has noise); 0 = off [s]",
                            ge=0, le=3600) = 0.5


class DronesSection(_Section, frozen=True):
    """The other drones of the site (asfm.daemon.tracker, "Other drones"). Every daemon of a site lists
    the same names: a drone's rank, the drone guards' tie-break, is its index in the sorted names, so
    every daemon computes the same ranks without asking anyone (drones found from the daemons'
    liveliness tokens would rank differently while one daemon is starting, and a drone whose daemon
    is down would be missing although it is in the room)."""

    names: tunable(list[str], "every drone of the site, this one (`drone`) included: their daemons' `drone` "
                   "names (asfm/<site>/<name>/telemetry); rank = index in the sorted names; [] = this drone "
                   "alone (drone bodies of the mocap are avoided all the same, without sharing)") = \
        msgspec.field(default_factory=list)
    bodies: tunable(dict[str, str], "each drone's mocap rigid-body name, by drone name; a drone not listed: "
                    "its name (this drone's is bodies.drone)") = msgspec.field(default_factory=dict)
    telemetry_timeout_s: tunable(float, "a neighbour's telemetry (its last setpoint) older than this: it no "
                                 "longer takes its half of the pair corrections, this drone takes them whole "
                                 "[s]", gt=0, le=10) = 0.3
    margin_rate_mps: tunable(float, "a neighbour in the air that does not share (telemetry silent, or held "
                             "where last seen): the pair's separation grows by this × how long [m/s]",
                             ge=0, le=20) = 1.0
    margin_max_m: tunable(float, "… by at most this (a neighbour never heard: at once) [m]",
                          ge=0, le=10) = 1.0
    vanished_hold_s: tunable(float, "a neighbour gone from the mocap while flying is avoided at its last "
                             "pose until this long after it was last seen [s]", gt=0, le=600) = 10.0

    def __post_init__(self) -> None:
        from asfm.schemas.keys import Keys

        seen: set[str] = set()
        for k, name in enumerate(self.names):
            try:
                Keys(drone=name)
            except ValueError as exc:
                raise ValueError(f"names[{k}]: {exc}") from None
            if name in seen:
                raise ValueError(f"names[{k}]: drone {name!r} is listed twice (one daemon per drone)")
            seen.add(name)
        owner: dict[str, str] = {}
        for name, body in self.bodies.items():
            if name not in seen:
                raise ValueError(f"bodies.{name}: {name!r} is not in drones.names "
                                 f"({', '.join(self.names) or 'empty'})")
            if not body:
                raise ValueError(f"bodies.{name}: empty body name")
        for name in self.names:
            body = self.body_of(name)
            if body in owner:
                raise ValueError(f"bodies.{name}: drones {owner[body]!r} and {name!r} both have the mocap "
                                 f"body {body!r}")
            owner[body] = name

    def body_of(self, name: str) -> str:
        """The mocap rigid-body name of drone ``name`` (default: the name itself)."""
        return self.bodies.get(name, name)

    def ranks(self) -> dict[str, int]:
        """Each listed drone's rank: its index in the sorted names (the same on every daemon)."""
        return {name: k for k, name in enumerate(sorted(self.names))}


class PredictorSection(_Section, frozen=True):
    path: tunable(str, "the human path predictor's weights file; \"\" = the shipped default") = ""


class FoxgloveSection(_Section, frozen=True):
    """The daemon serving its own Foxglove live view (asfm.drivers.foxglove_view, daemon/sinks.py)."""

    enabled: tunable(bool, "serve the Foxglove live view") = False
    host: tunable(str, "interface to serve on: loopback; open it up (e.g. 0.0.0.0) only on a trusted "
                  "network (no authentication)") = "127.0.0.1"
    port: tunable(int, "Foxglove → Open connection → ws://HOST:PORT; 0 = any free port (logged)",
                  ge=0, le=65535) = 8765
    scene_rate_hz: tunable(float, "3D scene updates per second (the plot channels get every tick) [Hz]",
                           ge=1, le=100) = 20.0


class RecordSection(_Section, frozen=True):
    """The daemon recording its telemetry, events and vehicle state into rotated MCAP files."""

    dir: tunable(str, "\"\" = off; else files <dir>/asfm-<site>-<drone>-<UTC time>.mcap") = ""
    rotate_s: tunable(float, "a new file after this long [s]", gt=0, le=1.0e6) = 600.0
    keep_files: tunable(int, "keep at most this many files, the oldest removed first; 0 = keep all",
                        ge=0, le=10**6) = 0
    flush_s: tunable(float, "chunks reach the disk at least this often: what a crash loses [s]",
                     gt=0, le=3600) = 1.0


class Ros2Section(_Section, frozen=True):
    """The daemon in a ROS 2 graph over rmw_zenoh_cpp (asfm.drivers.ros2, daemon/sinks.py): one ROS 2
    node <namespace>/<drone> publishing pose, human/pose, odom, setpoint, forces, state and /tf from a
    second Zenoh session that connects to the ROS 2 host's router; asfm ros2 does it for a whole site."""

    enabled: tunable(bool, "publish the telemetry as ROS 2 topics") = False
    endpoint: tunable(str, "the ROS 2 host's Zenoh router (rmw_zenohd) to connect to; retried while it is "
                      "down") = "tcp/127.0.0.1:7447"
    config_file: tunable(str, "a full Zenoh JSON5 config for that session instead (TLS, another router); "
                         "\"\" = none") = ""
    domain_id: tunable(int, "ROS_DOMAIN_ID of the graph", ge=0, le=232) = 0
    namespace: tunable(str, "the node and its topics: <namespace>/<drone>/… (a ROS 2 name, / for none)") = \
        "/asfm"
    frame_id: tunable(str, "tf id of the ENU world frame the poses are in") = "world"
    rate_hz: tunable(float, "at most this many telemetry ticks a second into ROS 2; 0 = every tick (+12 % "
                     "of the daemon's CPU at 50 Hz against +4 % at 25) [Hz]", ge=0, le=500) = \
        defaults.ROS2_RATE_HZ
    forces_rate_hz: tunable(float, "the forces MarkerArray at most this often (most of the ROS 2 output's "
                            "cost); 0 = every tick [Hz]", ge=0, le=500) = defaults.ROS2_FORCES_RATE_HZ

    def __post_init__(self) -> None:
        from asfm.drivers.ros2.rmw_zenoh import check_name

        try:
            check_name("", self.namespace, absolute=True)
        except ValueError as exc:
            raise ValueError(f"namespace: {str(exc).strip()}") from None
        if not self.frame_id or self.frame_id.startswith("/"):
            raise ValueError(f"frame_id: {self.frame_id!r} must be a tf frame id without a leading '/'")
        if self.enabled and not self.config_file and "/" not in self.endpoint:
            raise ValueError(f"endpoint: {self.endpoint!r} is not a Zenoh locator such as tcp/127.0.0.1:7447")


class DaemonConfig(_Section, frozen=True):
    site: tunable(str, "key chunk: asfm/<site>/…") = defaults.SITE
    drone: tunable(str, "key chunk: asfm/<site>/<drone>/…") = defaults.DRONE
    model_file: tunable(str, "a parameter file (what asfm fit writes): its [model] tables join this "
                        "file's [model]; a key set in both with different values is an error; relative "
                        "paths from this file's folder") = ""
    zenoh: tunable(ZenohSection, "the Zenoh session") = msgspec.field(default_factory=ZenohSection)
    mavlink: tunable(MavlinkSection, "the link to the autopilot") = \
        msgspec.field(default_factory=MavlinkSection)
    vehicle: tunable(VehicleSection, "the autopilot's own link-loss failsafe") = \
        msgspec.field(default_factory=VehicleSection)
    bodies: tunable(BodiesSection, "mocap rigid-body names") = msgspec.field(default_factory=BodiesSection)
    control: tunable(ControlSection, "the control loop") = msgspec.field(default_factory=ControlSection)
    supervisor: tunable(SupervisorSection, "when to hold and when to land") = \
        msgspec.field(default_factory=SupervisorSection)
    tracker: tunable(TrackerSection, "mocap input") = msgspec.field(default_factory=TrackerSection)
    drones: tunable(DronesSection, "the other drones of the site") = \
        msgspec.field(default_factory=DronesSection)
    predictor: tunable(PredictorSection, "the human path predictor") = \
        msgspec.field(default_factory=PredictorSection)
    foxglove: tunable(FoxgloveSection, "the daemon's own Foxglove live view") = \
        msgspec.field(default_factory=FoxgloveSection)
    record: tunable(RecordSection, "the daemon recording its telemetry into MCAP") = \
        msgspec.field(default_factory=RecordSection)
    ros2: tunable(Ros2Section, "the daemon's telemetry as ROS 2 topics (rmw_zenoh_cpp)") = \
        msgspec.field(default_factory=Ros2Section)
    model: tunable(ControllerParams, "ASFM: F = α f_goal(g_pred) + β f_goal(g_now) + γ Σ f_people + "
                   "δ Σ f_obst + ε Σ f_drones + f_h; weights = \"NAME\" sets α, β, γ, δ, k_h, c_h from a "
                   "named set (shipped, random_search_30s), a weight set on its own winning") = \
        msgspec.field(default_factory=ControllerParams)

    def __post_init__(self) -> None:
        from asfm.schemas.keys import Keys

        for name in ("site", "drone"):
            try:
                Keys(**{name: getattr(self, name)})
            except ValueError as exc:
                raise ValueError(f"{name}: {exc}") from None
        for k, source in enumerate(self.tracker.sources):
            try:
                Keys(self.site).mocap_for(source)
            except ValueError as exc:
                raise ValueError(f"tracker.sources[{k}]: {exc}") from None
        if err := _drones_error(self):
            raise ValueError(err)
        if self.ros2.enabled:
            from asfm.drivers.ros2.rmw_zenoh import ros_token

            try:
                ros_token(self.drone)
            except ValueError:
                raise ValueError(f"drone: {self.drone!r} is no ROS 2 node name (with [ros2] enabled; '-' "
                                 "becomes '_', and it must not start with a digit or hold '__')") from None
        if err := _fence_error(self):
            raise ValueError(err)


def _drones_error(cfg: DaemonConfig) -> str:
    """'' if [drones] fits this daemon: its own drone listed, its body bodies.drone, no other drone's
    body the human's or this drone's."""
    d, b = cfg.drones, cfg.bodies
    if not d.names:
        return ""
    if cfg.drone not in d.names:
        return (f"drones.names: this drone {cfg.drone!r} (`drone`) is not in the list "
                f"({', '.join(d.names)}); every daemon of the site lists every drone, itself included")
    if cfg.drone in d.bodies and d.bodies[cfg.drone] != b.drone:
        return (f"drones.bodies.{cfg.drone}: {d.bodies[cfg.drone]!r} is this drone, whose body is "
                f"bodies.drone ({b.drone!r}): keep one")
    for name in d.names:
        if name == cfg.drone:
            continue
        body = d.body_of(name)
        if body in (b.human, b.drone):
            what = ("the accompanied human's (bodies.human)" if body == b.human
                    else "this drone's (bodies.drone)")
            return f"drones.bodies.{name}: body {body!r} of drone {name!r} is {what}"
    return ""


def _fence_error(cfg: DaemonConfig) -> str:
    """'' if the geofence is a box the companion geometry and the take-off fit inside."""
    g, m = cfg.model.guards, cfg.model
    lo, hi, margin = g.fence_min, g.fence_max, g.fence_margin_m
    for axis, name in enumerate("xyz"):
        if not lo[axis] < hi[axis]:
            return (f"model.guards.fence_min[{axis}]: must be below fence_max[{axis}] "
                    f"({name}: {lo[axis]:g} ≥ {hi[axis]:g})")
    need = 2.0 * (m.companion.distance_m + margin)
    for axis, name in enumerate("xy"):
        if hi[axis] - lo[axis] < need:
            return (f"model.guards.fence_max[{axis}]: the fence is {hi[axis] - lo[axis]:g} m wide "
                    f"in {name}; the companion point needs ≥ {need:g} m "
                    f"(2 × (companion.distance_m + fence_margin_m))")
    z_lo, z_hi = lo[2] + margin, hi[2] - margin
    h = cfg.control.takeoff_height_m
    if not z_lo <= h <= z_hi:
        return (f"control.takeoff_height_m: {h:g} m is outside the fence's usable heights "
                f"{z_lo:g}–{z_hi:g} m (fence_min/max z with fence_margin_m)")
    hc = m.companion.height_m
    if not z_lo <= hc <= z_hi:
        return (f"model.companion.height_m: {hc:g} m is outside the fence's usable heights "
                f"{z_lo:g}–{z_hi:g} m")
    return ""


# -- presets: a name where the file may give a table ----------------------------------------


def _expand_weights(table: dict[str, Any], key: str) -> dict[str, Any]:
    """A [model] table's ``weights = "NAME"`` (a set of WEIGHT_SETS) as the six keys it names;
    a weight also set on its own in the table wins (as a key after a preset)."""
    table = dict(table)
    name = table.pop("weights")
    if not isinstance(name, str) or name not in WEIGHT_SETS:
        raise ConfigError(f"{key}.weights: unknown weight set {name!r} (one of {', '.join(WEIGHT_SETS)})")
    w = WEIGHT_SETS[name]
    for k in ("alpha", "beta", "gamma", "delta"):
        table.setdefault(k, getattr(w, k))
    height = table.get("height", {})
    if isinstance(height, dict):  # anything else is the decoder's error to name
        table["height"] = {"k_h": w.k_h, "c_h": w.c_h, **height}
    return table


def _preset(value: Any, presets: dict[str, Any], key: str) -> Any:
    """A preset's name as the table it stands for; anything else as it is (the decoder checks)."""
    if not isinstance(value, str):
        return value
    if value not in presets:
        raise ConfigError(f"{key}: unknown preset {value!r} (one of {', '.join(sorted(presets))})")
    return msgspec.to_builtins(presets[value])


def _model_table(table: Any, key: str) -> Any:
    """A ``[model]`` table with its names (weights, drone_person, anticipation.response) expanded."""
    if not isinstance(table, dict):
        return table
    if "weights" in table:
        table = _expand_weights(table, key)
    if "drone_person" in table:
        table = {**table, "drone_person": _preset(table["drone_person"], PRESETS, f"{key}.drone_person")}
    ant = table.get("anticipation")
    if isinstance(ant, dict) and "response" in ant:
        resp = _preset(ant["response"], RESPONSES, f"{key}.anticipation.response")
        table = {**table, "anticipation": {**ant, "response": resp}}
    return table


def build(cls: type, data: Any, prefix: str = "") -> Any:
    """``cls`` (a Struct or dataclass) decoded from ``data``; errors name the dotted key under
    ``prefix``."""
    try:
        return tunables.convert(data, cls, error=ConfigError)
    except ConfigError as exc:
        msg = str(exc)
        if not prefix:
            raise
        if msg.startswith("(top level)"):
            raise ConfigError(prefix + msg.removeprefix("(top level)")) from None
        raise ConfigError(f"{prefix}.{msg}") from None


def mavlink_url_error(url: str) -> str:
    """'' for a MAVLink connection string pymavlink can open, else what is wrong with it.

    Forms: udpin:HOST:PORT, udpout:HOST:PORT, udp:…, udpbcast:…, tcp:HOST:PORT, tcpin:HOST:PORT,
    or a serial device with an optional baud rate (/dev/ttyUSB0,921600; COM3,57600).
    """
    if not url:
        return "empty"
    if url.startswith(_MAVLINK_SCHEMES):
        rest = url.split(":", 1)[1]
        host, sep, port = rest.rpartition(":")
        if not sep or not host or host.startswith("/"):
            return f"{url!r}: expected {url.split(':', 1)[0]}:HOST:PORT"
        if not port.isdigit() or not 1 <= int(port) <= 65535:
            return f"{url!r}: port {port!r} must be a number within 1–65535"
        return ""
    dev, _, baud = url.partition(",")
    if dev.startswith("/") or dev.upper().startswith("COM"):
        if baud and (not baud.isdigit() or int(baud) <= 0):
            return f"{url!r}: baud rate {baud!r} must be a positive whole number"
        return ""
    return (f"{url!r} is not a MAVLink connection string (udpin:HOST:PORT, udpout:HOST:PORT, "
            f"tcp:HOST:PORT, tcpin:HOST:PORT, or a serial device such as /dev/ttyUSB0,921600)")


def _read_toml(p: Path, label: str) -> dict[str, Any]:
    """The TOML table of file ``p``; any failure is one ConfigError, file errors led by ``label``
    (what the file is: "config file", "model_file:"), content errors by the file's path."""
    try:
        return tomllib.loads(p.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{label} {p} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"{label} {p} is a directory") from None
    except PermissionError:
        raise ConfigError(f"{label} {p}: permission denied") from None
    except OSError as exc:  # a name too long, a device that fails to read, …
        raise ConfigError(f"{label} {p}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except ValueError as exc:  # a path with a NUL byte in it
        raise ConfigError(f"{label} {p}: {exc}") from None


# What a config file that flies (asfm run --config FILE) must set itself: which capture space it
# is, and the fence of that room. The built-in fence is a ±50 m box, no room's walls.
FLYING_KEYS = (("site",), ("model", "guards", "fence_min"), ("model", "guards", "fence_max"))


def check_flying_file(path: str | Path) -> None:
    """ConfigError naming the first of :data:`FLYING_KEYS` the file (with its ``model_file``)
    does not set: a daemon that flies must not do it inside defaults nobody chose."""
    p = Path(path)
    data = _with_model_file(_read_toml(p, "config file"), p.parent)
    for key in FLYING_KEYS:
        node: Any = data
        for part in key:
            node = node.get(part) if isinstance(node, dict) else None
        if node is None:
            what = "the capture space it flies in" if key == ("site",) else "this room's capture volume"
            raise ConfigError(f"{'.'.join(key)}: not set in {p}; a config that flies must set it ({what}; "
                              "asfm config example shows every key)")


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> DaemonConfig:
    """Read a TOML config (None: all defaults). ``overrides`` is merged on top (CLI flags)."""
    data: dict[str, Any] = {}
    if path is not None:
        data = _read_toml(Path(path), "config file")
    if overrides:
        data = _merge(data, overrides)
    data = _with_model_file(data, Path(path).parent if path is not None else Path.cwd())
    if isinstance(data.get("model"), dict):
        data = {**data, "model": _model_table(data["model"], "model")}
    cfg = build(DaemonConfig, data)
    if abs(cfg.model.dt_s - 1.0 / cfg.control.rate_hz) > 1e-9:
        # One source of truth for the tick: the control rate sets the model's dt.
        model = dataclasses.replace(cfg.model, dt_s=1.0 / cfg.control.rate_hz)
        cfg = msgspec.structs.replace(cfg, model=model)
    return cfg


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# -- parameter files (asfm fit) ----------------------------------------------------------------


def model_from_table(table: dict[str, Any], base: ControllerParams | None = None,
                     prefix: str = "model") -> ControllerParams:
    """ControllerParams from a ``[model]`` table applied on top of ``base`` (default: the
    defaults), through the config's own builder: a bad key or value is named."""
    if not isinstance(table, dict):
        raise ConfigError(f"{prefix}: expected a table, got {type(table).__name__}")
    table = _model_table(table, prefix)
    if base is None:
        return build(ControllerParams, table, prefix)
    return build(ControllerParams, _merge(msgspec.to_builtins(base), table), prefix)


def read_model_file(path: str | Path) -> dict[str, Any]:
    """The ``[model]`` table of a parameter file, checked by :func:`build` (errors name the file
    and the key). An ``[apf]`` table (the sweep's APF baseline) is allowed and not the daemon's
    business; any other top-level key is an error."""
    p = Path(path)
    data = _read_toml(p, "model_file:")
    extra = sorted(set(data) - {"model", "apf"})
    if extra:
        raise ConfigError(f"{p}: {extra[0]}: unknown key (a parameter file holds [model], and [apf] "
                          "for the sweep)")
    table = data.get("model", {})
    try:
        model_from_table(table)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None
    return table


def _conflicts(a: dict[str, Any], b: dict[str, Any], prefix: str) -> list[tuple[str, Any, Any]]:
    out = []
    for k in a.keys() & b.keys():
        if isinstance(a[k], dict) and isinstance(b[k], dict):
            out += _conflicts(a[k], b[k], f"{prefix}.{k}")
        elif a[k] != b[k]:
            out.append((f"{prefix}.{k}", a[k], b[k]))
    return sorted(out)


def _with_model_file(data: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    """``data`` with its ``model_file``'s [model] merged into its own [model] (see DaemonConfig)."""
    mf = data.get("model_file", "")
    if mf == "":
        return data
    if not isinstance(mf, str):
        raise ConfigError(f"model_file: expected a string (a path), got {mf!r}")
    try:
        p = Path(mf).expanduser()
    except RuntimeError as exc:  # ~user that does not exist
        raise ConfigError(f"model_file: {mf}: {exc}") from None
    p = p if p.is_absolute() else base_dir / p
    try:
        table = read_model_file(p)
    except ConfigError as exc:  # named by this file's key, like every other error here
        msg = str(exc)
        raise ConfigError(msg if msg.startswith("model_file") else f"model_file: {msg}") from None
    own = data.get("model", {})
    if not isinstance(own, dict):
        return data  # build() names the bad [model]
    clash = _conflicts(own, table, "model")
    if clash:
        key, here, there = clash[0]
        raise ConfigError(f"{key}: set to {here!r} here and to {there!r} in model_file {p}: keep one")
    return {**data, "model": _merge(table, own), "model_file": str(p)}


# -- the generated documents ----------------------------------------------------------------------

EXAMPLE_HEADER = """\
asfm daemon configuration: `asfm run --config FILE` (deploy/asfm.service: /etc/asfm/asfm.toml).
Generated from the code by `asfm config example`: every key, set to its default unless the
deployment below needs otherwise, after a comment with its unit [in brackets] and range. Every key
is optional; a wrong key or value stops the daemon with one line naming it (`asfm config check
FILE`). The reference table: docs/config-reference.md. Set at least mavlink.url, bodies and
model.guards.fence_min/fence_max (the capture volume) for a site, and drones.names (the same list
on every daemon) where several drones fly."""

# What the shipped deploy/asfm.toml sets beyond the defaults: the service holds a 0 µs CPU
# wake-up latency request (deploy/99-asfm-cpu-latency.rules grants the access), and enforces the
# vehicle's own link-loss failsafe (a flight must not depend on the autopilot's defaults for it).
DEPLOYED: dict[str, Any] = {"control": {"cpu_latency_us": 0}, "vehicle": {"enforce_failsafe": True}}


def example_config(overrides: dict[str, Any] | None = None) -> str:
    """The commented example config (``deploy/asfm.toml`` with :data:`DEPLOYED`): every key."""
    return tunables.example_toml(load_config(None, DEPLOYED if overrides is None else overrides),
                                 EXAMPLE_HEADER)


def reference_markdown() -> str:
    """Every key of the config file, its type, unit, default and range (docs/config-reference.md)."""
    return ("# Daemon configuration reference\n\n"
            "Generated from the code by `asfm config reference` (`asfm.daemon.config`, "
            "`asfm.daemon.model.params`); a test checks it. Every key is optional. `model.drone_person` "
            "and `model.anticipation.response` also take a preset's name, `model.weights` a named weight "
            "set (shipped, random_search_30s) for α, β, γ, δ, k_h and c_h. The commented example: "
            "`deploy/asfm.toml` (`asfm config example`).\n\n" + tunables.markdown_table(DaemonConfig))
