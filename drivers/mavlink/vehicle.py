"""Async-first MAVLink vehicle driver for PX4 and ArduCopter. asfm speaks ENU; this speaks NED.

Threads and the loop: pymavlink reads in its own thread (``link.Link``), which updates a
snapshot of the vehicle and hands acknowledgements and events to the asyncio loop with
``call_soon_threadsafe``. Sends never block (a non-blocking datagram, or a bounded queue to
the link's writer thread; dropped and counted when the link is down), so ``send_velocity`` /
``send_vision_pose`` may be called from the loop directly. The link reconnects by itself.

Renewal: when the link is lost every piece of vehicle state (mode, armed, landed state,
position, battery, home) goes back to unknown until heard again; on (re)connection the
streams are requested again (``stream_rate_hz``) and the EKF origin re-sent (``ekf_origin``);
a new boot (time_boot_ms of SYSTEM_TIME / ATTITUDE / LOCAL_POSITION_NED going back) is a
``rebooted`` event and renews everything too. Streams that stop while heartbeats continue
(a reboot faster than the heartbeat time-out) are requested again.

Typical flows (the runtime orders them; the driver does not guess):

- PX4: ``arm()`` → ``takeoff(h)`` (AUTO.TAKEOFF, then AUTO.LOITER) → stream
  ``send_velocity`` at ≥ 20 Hz for > 1 s → ``start_guided()`` (OFFBOARD) → … → ``land()``.
  PX4 leaves OFFBOARD (failsafe) when the stream stops for COM_OF_LOSS_T (1 s).
- ArduCopter: ``start_guided()`` (GUIDED; it needs a position estimate) → ``arm()`` →
  ``takeoff(h)`` → ``send_velocity`` at ≥ 1 Hz (it stops after GUID_TIMEOUT, 3 s) → ``land()``.
  ``takeoff`` switches to GUIDED itself when needed.
- Both need the vision pose (``send_vision_pose`` at 30–50 Hz) before arming.
- ArduPilot sends LOCAL_POSITION_NED and friends only when asked: ``stream_rate_hz``.
- The vehicle's own pose (GPS, its VIO, SITL) in the site's ENU frame: :meth:`Vehicle.pose_enu`
  and :meth:`Vehicle.on_pose`, through the configured :class:`LocalFrame` alignment.

If the vehicle leaves OFFBOARD/GUIDED without our asking (a pilot's mode switch or an
autopilot failsafe), a ``mode_changed`` event with ``pilot_takeover=True`` is emitted: the
caller must stop commanding until asked again.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np

from asfm.schemas.messages import VehicleState

from . import frames
from .dialect import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_MODE_FLAG_SAFETY_ARMED, Dialect, detect
from .link import Link, mavutil

log = logging.getLogger(__name__)

_M = mavutil.mavlink
# SET_POSITION_TARGET_LOCAL_NED type_mask: set bits are *ignored* fields.
_IGNORE_POS = _M.POSITION_TARGET_TYPEMASK_X_IGNORE | _M.POSITION_TARGET_TYPEMASK_Y_IGNORE | (
    _M.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
_IGNORE_ACC = _M.POSITION_TARGET_TYPEMASK_AX_IGNORE | _M.POSITION_TARGET_TYPEMASK_AY_IGNORE | (
    _M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
_IGNORE_YAW = _M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_IGNORE_YAW_RATE = _M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
TYPE_MASK_VELOCITY = _IGNORE_POS | _IGNORE_ACC | _IGNORE_YAW | _IGNORE_YAW_RATE  # 3527: vx, vy, vz used
TYPE_MASK_VELOCITY_YAW = _IGNORE_POS | _IGNORE_ACC | _IGNORE_YAW_RATE  # 2503: + yaw
TYPE_MASK_VELOCITY_YAW_RATE = _IGNORE_POS | _IGNORE_ACC | _IGNORE_YAW  # 1479: + yaw rate
MAV_FRAME_LOCAL_NED = _M.MAV_FRAME_LOCAL_NED

MAV_CMD_NAV_LAND = _M.MAV_CMD_NAV_LAND
MAV_CMD_NAV_TAKEOFF = _M.MAV_CMD_NAV_TAKEOFF
MAV_CMD_DO_SET_MODE = _M.MAV_CMD_DO_SET_MODE
MAV_CMD_COMPONENT_ARM_DISARM = _M.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_SET_MESSAGE_INTERVAL = _M.MAV_CMD_SET_MESSAGE_INTERVAL
MAV_CMD_REQUEST_MESSAGE = _M.MAV_CMD_REQUEST_MESSAGE
MAV_RESULT_ACCEPTED = _M.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = _M.MAV_RESULT_IN_PROGRESS
FORCE_ARM_MAGIC = 21196.0  # COMPONENT_ARM_DISARM param 2 "force" (common.xml: a number, no enum)

MSG_ID_HOME_POSITION = _M.MAVLINK_MSG_ID_HOME_POSITION
STREAMED_MESSAGES = {  # id: name, for request_streams
    _M.MAVLINK_MSG_ID_SYS_STATUS: "SYS_STATUS",
    _M.MAVLINK_MSG_ID_SYSTEM_TIME: "SYSTEM_TIME",
    _M.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
    _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
    _M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT",
    _M.MAVLINK_MSG_ID_HOME_POSITION: "HOME_POSITION",
    _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "EXTENDED_SYS_STATE",
}
# REQUEST_DATA_STREAM groups asked when SET_MESSAGE_INTERVAL is not supported (old ArduPilot).
FALLBACK_DATA_STREAMS = (
    _M.MAV_DATA_STREAM_EXTENDED_STATUS,
    _M.MAV_DATA_STREAM_POSITION,
    _M.MAV_DATA_STREAM_EXTRA1,
    _M.MAV_DATA_STREAM_EXTRA3,
)
# A time_boot_ms this much behind the newest one seen is a new boot, not reordering [ms]
# (ATTITUDE and LOCAL_POSITION_NED may stamp samples a few ms apart).
REBOOT_BACKSTEP_MS = 250
# Over a silence longer than this [s], a clock that advanced by less than half the wall time
# restarted (it was up only briefly before): also a new boot.
REBOOT_GAP_S = 2.0
# Streamed telemetry silent this long while heartbeats arrive: request the streams again [s].
STREAM_SILENCE_S = 2.0

_LANDED_STATES: dict[int, Literal["unknown", "on_ground", "in_air", "takeoff", "landing"]] = {
    _M.MAV_LANDED_STATE_UNDEFINED: "unknown",
    _M.MAV_LANDED_STATE_ON_GROUND: "on_ground",
    _M.MAV_LANDED_STATE_IN_AIR: "in_air",
    _M.MAV_LANDED_STATE_TAKEOFF: "takeoff",
    _M.MAV_LANDED_STATE_LANDING: "landing",
}

EventKind = Literal[
    "connected", "link_lost", "link_restored", "rebooted", "mode_changed", "armed_changed", "statustext"
]


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """Where the vehicle's local frame (LOCAL_POSITION_NED, its EKF origin) sits in the site's ENU.

    ``p_site = origin_enu + Rz(yaw_rad) · ned_to_enu(p_local)``, velocities rotated alike,
    ``q_site = q_z(yaw_rad) ⊗ q_local_enu``. ``yaw_rad`` is the angle [rad] from the site's east
    axis to the east axis of the vehicle's local ENU, counter-clockwise seen from above (so a
    vehicle whose local north is the site's east has ``yaw_rad = −π/2``); ``origin_enu`` [m] the
    site position of the vehicle's local origin. The identity (both zero) when the EKF takes the
    mocap pose as its position (VISION_POSITION_ESTIMATE in the site frame).
    """

    origin_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        o = _finite3(self.origin_enu, "LocalFrame.origin_enu")
        object.__setattr__(self, "origin_enu", o)
        if not math.isfinite(self.yaw_rad):
            raise ValueError(f"LocalFrame.yaw_rad must be finite, got {self.yaw_rad}")

    def _rot(self) -> np.ndarray:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def position(self, p_ned: Sequence[float]) -> tuple[float, float, float]:
        p = self._rot() @ frames.ned_to_enu(p_ned) + np.asarray(self.origin_enu)
        return (float(p[0]), float(p[1]), float(p[2]))

    def vector(self, v_ned: Sequence[float]) -> tuple[float, float, float]:
        v = self._rot() @ frames.ned_to_enu(v_ned)
        return (float(v[0]), float(v[1]), float(v[2]))

    def orientation(self, rpy_ned: Sequence[float]) -> tuple[float, float, float, float]:
        """Quaternion (x, y, z, w), site ENU / FLU body, from the vehicle's NED/FRD roll, pitch, yaw."""
        roll, pitch, yaw = frames.euler_ned_to_enu(rpy_ned)
        q = frames.euler_to_quat([roll, pitch, frames.wrap_angle(yaw + self.yaw_rad)])
        return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))

    def euler(self, rpy_ned: Sequence[float]) -> tuple[float, float, float]:
        roll, pitch, yaw = frames.euler_ned_to_enu(rpy_ned)
        return (float(roll), float(pitch), float(frames.wrap_angle(yaw + self.yaw_rad)))

    @property
    def identity(self) -> bool:
        return self.yaw_rad == 0.0 and self.origin_enu == (0.0, 0.0, 0.0)

    def to_local_position(self, p_site: Sequence[float]) -> np.ndarray:
        """Site ENU position → the vehicle's local ENU (the inverse of :meth:`position`, before NED)."""
        return self._rot().T @ (np.asarray(p_site, dtype=float) - np.asarray(self.origin_enu))

    def to_local_vector(self, v_site: Sequence[float]) -> np.ndarray:
        return self._rot().T @ np.asarray(v_site, dtype=float)


@dataclass(frozen=True, slots=True)
class VehiclePose:
    """The vehicle's own pose estimate in the site's ENU (see :class:`LocalFrame`).

    ``stamp_s``: time.monotonic() when the LOCAL_POSITION_NED arrived; ``time_boot_ms`` its own
    stamp on the autopilot's clock; ``orientation`` None until an ATTITUDE was heard.
    """

    stamp_s: float
    time_boot_ms: int
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    orientation: tuple[float, float, float, float] | None


@dataclass(frozen=True, slots=True)
class VehicleEvent:
    """Something the runtime may want to react to, delivered on the asyncio loop."""

    kind: EventKind
    stamp_s: float  # time.monotonic() when the driver saw it
    autopilot: str = ""
    mode: str = ""
    previous_mode: str = ""
    # The vehicle left OFFBOARD/GUIDED not at our request (pilot switch or autopilot failsafe).
    pilot_takeover: bool = False
    armed: bool | None = None
    text: str = ""
    severity: int | None = None  # MAV_SEVERITY: 0 emergency … 7 debug
    # "rebooted": the boot time before and after (ms on the autopilot's clock).
    previous_boot_ms: int | None = None
    boot_ms: int | None = None


class CommandError(Exception):
    """A command the autopilot refused, or never acknowledged.

    ``result`` is the MAV_RESULT name (``"MAV_RESULT_DENIED"`` …) with ``code`` its number, or
    ``"timeout"`` / ``"not_connected"`` with ``code`` None.
    """

    def __init__(self, command: str, result: str, code: int | None = None, detail: str = "") -> None:
        self.command = command
        self.result = result
        self.code = code
        self.detail = detail
        msg = f"{command} failed: {result}" + (f" ({code})" if code is not None else "")
        super().__init__(msg + (f": {detail}" if detail else ""))


def command_name(command: int) -> str:
    entry = mavutil.mavlink.enums["MAV_CMD"].get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else f"COMMAND_{command}"


def result_name(result: int) -> str:
    entry = mavutil.mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT_{result}"


def _finite3(v: Sequence[float], what: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(c) for c in v)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be three numbers, got {v!r}") from None
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{what} must be finite, got {(x, y, z)}")
    return x, y, z


class VehicleFlags(NamedTuple):
    """What the supervisor needs of the vehicle at every tick (see :meth:`Vehicle.flags`)."""

    connected: bool
    guided: bool
    armed: bool
    landed_state: str
    battery_pct: float | None


class Vehicle:
    """One MAVLink vehicle (PX4 or ArduCopter), detected from its HEARTBEAT."""

    def __init__(
        self,
        url: str,
        *,
        source_system: int = 255,
        source_component: int = 190,
        target_system: int | None = None,
        heartbeat_timeout_s: float = 3.0,
        command_timeout_s: float = 1.0,
        command_retries: int = 3,
        gcs_heartbeat_rate_hz: float = 1.0,
        vision_rate_hz: float | None = 50.0,
        vision_message: Literal["vision_position_estimate", "odometry"] = "vision_position_estimate",
        statustext_keep: int = 10,
        event_queue_size: int = 1024,
        stream_rate_hz: float | None = 20.0,
        pose_rate_hz: float | None = None,
        local_frame: LocalFrame | None = None,
        ekf_origin: tuple[float, float, float] | None = None,
        reconnect_min_s: float = 0.5,
        reconnect_max_s: float = 2.0,
    ) -> None:
        """``stream_rate_hz``: SET_MESSAGE_INTERVAL for :data:`STREAMED_MESSAGES` on every
        (re)connection and reboot (None: never ask); ``pose_rate_hz`` the rate asked for
        LOCAL_POSITION_NED and ATTITUDE (default ``stream_rate_hz``; 50 when the drone's pose comes
        from the vehicle). ``local_frame``: the vehicle's local frame
        in the site's ENU (identity by default). ``ekf_origin``: (latitude deg, longitude deg,
        altitude m AMSL) sent as SET_GPS_GLOBAL_ORIGIN on every (re)connection, so an EKF fed
        only vision poses has an origin (ArduPilot needs one to use them). ``reconnect_*``:
        back-off of the link's reconnection."""
        if command_timeout_s <= 0:
            raise ValueError(f"command_timeout_s must be > 0, got {command_timeout_s}")
        if command_retries < 0:
            raise ValueError(f"command_retries must be >= 0, got {command_retries}")
        if vision_rate_hz is not None and vision_rate_hz <= 0:
            raise ValueError(f"vision_rate_hz must be > 0 or None, got {vision_rate_hz}")
        if stream_rate_hz is not None and not stream_rate_hz > 0:
            raise ValueError(f"stream_rate_hz must be > 0 or None, got {stream_rate_hz}")
        if ekf_origin is not None:
            lat, lon, alt = _finite3(ekf_origin, "ekf_origin")
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                raise ValueError(f"ekf_origin latitude/longitude out of range: {ekf_origin}")
            ekf_origin = (lat, lon, alt)
        if pose_rate_hz is not None and not pose_rate_hz > 0:
            raise ValueError(f"pose_rate_hz must be > 0 or None, got {pose_rate_hz}")
        self.stream_rate_hz = stream_rate_hz
        self.pose_rate_hz = pose_rate_hz
        self.local_frame = local_frame or LocalFrame()
        self.ekf_origin = ekf_origin
        self._stream_task: asyncio.Task[dict[str, str]] | None = None
        self._streams_requested_s: float | None = None  # monotonic; None: not (yet) asked
        if vision_message not in ("vision_position_estimate", "odometry"):
            raise ValueError(
                f"vision_message must be 'vision_position_estimate' or 'odometry', got {vision_message!r}"
            )
        self.url = url
        self.command_timeout_s = float(command_timeout_s)
        self.command_retries = int(command_retries)
        self.vision_message = vision_message
        self._vision_min_interval_s = 0.0 if vision_rate_hz is None else 0.9 / vision_rate_hz
        self._link = Link(
            url,
            on_message=self._on_message,
            on_link_state=self._on_link_state,
            source_system=source_system,
            source_component=source_component,
            heartbeat_timeout_s=heartbeat_timeout_s,
            gcs_heartbeat_rate_hz=gcs_heartbeat_rate_hz,
            target_system=target_system,
            reconnect_min_s=reconnect_min_s,
            reconnect_max_s=reconnect_max_s,
        )
        self._t0 = time.monotonic()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._connected_event: asyncio.Event | None = None
        self._cmd_lock: asyncio.Lock | None = None
        self._acks: dict[int, asyncio.Queue[tuple[int, int]]] = {}
        self._callbacks: list[Callable[[VehicleEvent], Any]] = []
        self._pose_callbacks: list[Callable[[VehiclePose], Any]] = []
        self.events: asyncio.Queue[VehicleEvent] = asyncio.Queue(maxsize=event_queue_size)
        # Snapshot written only by the reader thread, read by state(): each field is one
        # assignment of an immutable value, so a reader never sees a half-written one.
        self._dialect: Dialect | None = None
        self._mode = ""
        self._armed = False
        self._landed_state: Literal["unknown", "on_ground", "in_air", "takeoff", "landing"] = "unknown"
        self._position_ned: tuple[float, float, float] | None = None
        self._velocity_ned: tuple[float, float, float] | None = None
        self._attitude_ned: tuple[float, float, float] | None = None
        self._battery_v: float | None = None
        self._battery_pct: float | None = None
        self._home_amsl_m: float | None = None
        self._home_from_home_position = False
        self._local_stamp: tuple[float, int] | None = None  # (monotonic, time_boot_ms) of the position
        self._boot_ms: int | None = None  # newest time_boot_ms heard in this boot
        self._boot_rx_s: float | None = None  # monotonic time it arrived
        self._last_stream_rx_s: float | None = None  # monotonic time of the last streamed message
        self.ekf_origin_confirmed = False  # GPS_GLOBAL_ORIGIN heard since the last (re)connection
        self._statustext: collections.deque[str] = collections.deque(maxlen=statustext_keep)
        self._statustext_log: collections.deque[tuple[float, str]] = collections.deque(maxlen=32)
        # Modes we asked for, with the monotonic time the request stops explaining a change.
        self._expected_modes: dict[str, float] = {}
        self._state_seq = 0
        self._last_vision_s = -math.inf
        self.last_setpoint_handoff_s: float | None = None  # monotonic, after the socket write
        self._counters: dict[str, int] = collections.defaultdict(int)
        for k in (
            "setpoints_sent",
            "setpoint_send_errors",
            "setpoints_dropped_not_connected",
            "vision_sent",
            "vision_rate_limited",
            "vision_send_errors",
            "commands_sent",
            "acks_accepted",
            "acks_rejected",
            "command_timeouts",
            "events_dropped",
            "mode_changes",
            "pilot_takeovers",
            "reboots_detected",
            "stream_requests",
            "ekf_origin_sent",
        ):
            self._counters[k] = 0

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Open the link and start its threads (opening runs in a worker thread)."""
        self._loop = asyncio.get_running_loop()
        self._connected_event = asyncio.Event()
        self._cmd_lock = asyncio.Lock()
        # UDP: bound now, or ConnectionError (the port is taken: a configuration error). TCP and
        # serial: if the autopilot is not there yet (a SITL not listening, no device) that is one
        # log line, and the link keeps trying in its own thread. A malformed url: ValueError.
        if self._link.stream:
            await asyncio.to_thread(self._link.try_open)
        else:
            await asyncio.to_thread(self._link.open)
        self._link.start()

    async def wait_connected(self, timeout_s: float = 10.0) -> str:
        """Wait for the autopilot's first HEARTBEAT; returns ``"px4"`` or ``"ardupilot"``."""
        if self._connected_event is None:
            raise RuntimeError("call start() first")
        try:
            await asyncio.wait_for(self._connected_event.wait(), timeout_s)
        except TimeoutError:
            raise TimeoutError(
                f"no autopilot HEARTBEAT on {self.url} within {timeout_s:.1f} s "
                "(wrong url/port, or the vehicle is not PX4/ArduPilot)"
            ) from None
        if self._dialect is None:
            raise ConnectionError(
                f"vehicle on {self.url} reports autopilot id {self._link.autopilot_id}: "
                "neither PX4 (12) nor ArduPilot (3)"
            )
        return self.autopilot

    async def close(self) -> None:
        if self._stream_task is not None and not self._stream_task.done():
            self._stream_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._stream_task
        await asyncio.to_thread(self._link.close)

    async def __aenter__(self) -> Vehicle:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ properties

    @property
    def autopilot(self) -> str:
        return self._dialect.name if self._dialect is not None else "unknown"

    @property
    def dialect(self) -> Dialect | None:
        return self._dialect

    @property
    def connected(self) -> bool:
        return self._dialect is not None and self._link.connected

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def guided(self) -> bool:
        return self._dialect is not None and self._dialect.is_guided(self._mode)

    @property
    def counters(self) -> dict[str, int]:
        """Driver and link counters (a copy), for telemetry."""
        out = dict(self._counters)
        out.update(self._link.counters)
        return out

    def flags(self) -> VehicleFlags:
        """The few facts a control tick decides on, without :meth:`state`'s frame conversions
        (the tick is on the latency path; :meth:`state` is for telemetry)."""
        return VehicleFlags(self.connected, self.guided, self._armed, self._landed_state, self._battery_pct)

    def set_gcs_healthy(self, healthy: bool) -> None:
        """Send the 1 Hz GCS HEARTBEAT only while ``healthy`` (the vehicle's GCS failsafe sees us go)."""
        self._link.gcs_healthy = bool(healthy)

    def on_event(self, fn: Callable[[VehicleEvent], Any]) -> Callable[[], None]:
        """Call ``fn(event)`` on the loop for every event; returns a function that unregisters it."""
        self._callbacks.append(fn)

        def remove() -> None:
            with contextlib.suppress(ValueError):
                self._callbacks.remove(fn)

        return remove

    def on_pose(self, fn: Callable[[VehiclePose], Any]) -> Callable[[], None]:
        """Call ``fn(pose)`` on the loop for every LOCAL_POSITION_NED (the vehicle's own estimate,
        in the site's ENU through ``local_frame``); returns a function that unregisters it."""
        self._pose_callbacks.append(fn)

        def remove() -> None:
            with contextlib.suppress(ValueError):
                self._pose_callbacks.remove(fn)

        return remove

    def pose_enu(self) -> VehiclePose | None:
        """The latest LOCAL_POSITION_NED (+ ATTITUDE) in the site's ENU, or None (none since the
        link was last lost)."""
        p, v, att, st = self._position_ned, self._velocity_ned, self._attitude_ned, self._local_stamp
        if p is None or v is None or st is None:
            return None
        f = self.local_frame
        q = None if att is None else f.orientation(att)
        return VehiclePose(st[0], st[1], f.position(p), f.vector(v), q)

    def state(self) -> VehicleState:
        """The vehicle as last reported, in the site's ENU (position from LOCAL_POSITION_NED,
        through ``local_frame``)."""
        now = time.monotonic()
        self._state_seq += 1
        last_hb = self._link.last_heartbeat_s
        p, v, att = self._position_ned, self._velocity_ned, self._attitude_ned
        f = self.local_frame
        return VehicleState(
            seq=self._state_seq,
            stamp_s=now,
            connected=self.connected,
            autopilot=self.autopilot,  # type: ignore[arg-type]
            mode=self._mode,
            armed=self._armed,
            landed_state=self._landed_state,
            guided=self.guided,
            position=None if p is None else f.position(p),
            velocity=None if v is None else f.vector(v),
            attitude_rpy=None if att is None else f.euler(att),
            battery_v=self._battery_v,
            battery_pct=self._battery_pct,
            heartbeat_age_s=None if last_hb is None else now - last_hb,
            statustext=list(self._statustext),
        )

    # ------------------------------------------------------------------ streaming (non-blocking)

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000.0) & 0xFFFFFFFF

    def send_velocity(
        self,
        velocity_enu: Sequence[float],
        yaw_rad: float | None = None,
        yaw_rate_radps: float | None = None,
    ) -> float | None:
        """Send one ENU velocity setpoint (m/s), with at most one yaw channel (ENU heading or rate).

        SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED, type_mask 3527 (velocity),
        2503 (+ yaw) or 1479 (+ yaw rate). Returns the monotonic time the datagram was
        handed to the OS, or None when nothing was sent (no vehicle yet, or a write error).
        """
        e, n, u = _finite3(velocity_enu, "velocity_enu")
        if yaw_rad is not None and yaw_rate_radps is not None:
            raise ValueError("send_velocity: give yaw_rad or yaw_rate_radps, not both (one yaw channel)")
        yaw = yaw_rate = 0.0
        mask = TYPE_MASK_VELOCITY
        if yaw_rad is not None:
            if not math.isfinite(yaw_rad):
                raise ValueError(f"yaw_rad must be finite, got {yaw_rad}")
            local_yaw = yaw_rad - self.local_frame.yaw_rad
            yaw, mask = float(frames.yaw_enu_to_ned(local_yaw)), TYPE_MASK_VELOCITY_YAW
        elif yaw_rate_radps is not None:
            if not math.isfinite(yaw_rate_radps):
                raise ValueError(f"yaw_rate_radps must be finite, got {yaw_rate_radps}")
            yaw_rate, mask = float(frames.yaw_rate_enu_to_ned(yaw_rate_radps)), TYPE_MASK_VELOCITY_YAW_RATE
        if self._link.target_system is None or not self._link.is_open:
            self._counters["setpoints_dropped_not_connected"] += 1
            return None
        local = (e, n, u) if self.local_frame.identity else self.local_frame.to_local_vector((e, n, u))
        vn, ve, vd = (float(c) for c in frames.enu_to_ned(local))
        msg = self._link.mav.set_position_target_local_ned_encode(
            self._time_boot_ms(),
            self._link.target_system,
            self._link.target_component,
            MAV_FRAME_LOCAL_NED,
            mask,
            0.0, 0.0, 0.0,
            vn, ve, vd,
            0.0, 0.0, 0.0,
            yaw, yaw_rate,
        )  # fmt: skip
        t = self._link.send(msg)
        if t is None:
            self._counters["setpoint_send_errors"] += 1
            return None
        self._counters["setpoints_sent"] += 1
        self.last_setpoint_handoff_s = t
        return t

    def send_vision_pose(
        self,
        position_enu: Sequence[float],
        quaternion_xyzw_enu: Sequence[float],
        stamp_s: float,
        *,
        reset_counter: int = 0,
    ) -> bool:
        """Forward the drone's mocap pose to the autopilot's estimator, converted to NED/FRD.

        VISION_POSITION_ESTIMATE (roll/pitch/yaw) or ODOMETRY with MAV_ESTIMATOR_TYPE_VISION,
        per ``vision_message``; ``stamp_s`` is the capture time (time.monotonic(), answered
        to PX4's TIMESYNC so it can translate it). Calls faster than ``vision_rate_hz`` are
        dropped (counted). Returns True if a message was sent.
        """
        pos = _finite3(position_enu, "position_enu")
        now = time.monotonic()
        if now - self._last_vision_s < self._vision_min_interval_s:
            self._counters["vision_rate_limited"] += 1
            return False
        if self._link.target_system is None or not self._link.is_open:
            return False
        f = self.local_frame
        if not f.identity:
            pos = f.to_local_position(pos)
            qz = (0.0, 0.0, math.sin(-f.yaw_rad / 2), math.cos(-f.yaw_rad / 2))
            quaternion_xyzw_enu = frames.quat_multiply(qz, quaternion_xyzw_enu)
        x, y, z = (float(c) for c in frames.enu_to_ned(pos))
        q_ned = frames.quat_enu_to_ned(quaternion_xyzw_enu)
        usec = max(int(stamp_s * 1e6), 0)
        # First covariance element NaN = "unknown" (MAVLink common.xml).
        cov = [math.nan] + [0.0] * 20
        mav = self._link.mav
        if self.vision_message == "odometry":
            nan = math.nan
            msg = mav.odometry_encode(
                usec,
                mavutil.mavlink.MAV_FRAME_LOCAL_FRD,
                mavutil.mavlink.MAV_FRAME_BODY_FRD,
                x, y, z,
                [float(c) for c in frames.quat_xyzw_to_wxyz(q_ned)],
                nan, nan, nan, nan, nan, nan,
                cov, cov,
                reset_counter,
                mavutil.mavlink.MAV_ESTIMATOR_TYPE_VISION,
                0,
            )  # fmt: skip
        else:
            roll, pitch, yaw = (float(c) for c in frames.quat_to_euler(q_ned))
            msg = mav.vision_position_estimate_encode(usec, x, y, z, roll, pitch, yaw, cov, reset_counter)
        if self._link.send(msg) is None:
            self._counters["vision_send_errors"] += 1
            return False
        self._last_vision_s = now
        self._counters["vision_sent"] += 1
        return True

    # ------------------------------------------------------------------ commands

    async def command_long(
        self,
        command: int,
        params: Sequence[float] = (),
        *,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> int:
        """COMMAND_LONG with up to 7 params; waits for COMMAND_ACK, resending on silence.

        Each resend increments ``confirmation``. MAV_RESULT_IN_PROGRESS extends the wait
        without resending. Returns MAV_RESULT_ACCEPTED; raises CommandError otherwise.
        """
        name = command_name(command)
        if len(params) > 7:
            raise ValueError(f"{name}: at most 7 params, got {len(params)}")
        if self._cmd_lock is None or self._loop is None:
            raise RuntimeError("call start() first")
        if self._link.target_system is None:
            raise CommandError(name, "not_connected", None, f"no vehicle heard on {self.url}")
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        timeout = self.command_timeout_s if timeout_s is None else float(timeout_s)
        attempts = 1 + (self.command_retries if retries is None else int(retries))
        async with self._cmd_lock:
            started = time.monotonic()
            q: asyncio.Queue[tuple[int, int]] = asyncio.Queue()
            self._acks[command] = q
            try:
                for confirmation in range(attempts):
                    msg = self._link.mav.command_long_encode(
                        self._link.target_system,
                        self._link.target_component,
                        command,
                        confirmation & 0xFF,
                        *p,
                    )
                    self._link.send(msg)
                    self._counters["commands_sent"] += 1
                    deadline = time.monotonic() + timeout
                    while True:
                        remaining = deadline - time.monotonic()
                        if remaining <= 0:
                            break
                        try:
                            result, _progress = await asyncio.wait_for(q.get(), remaining)
                        except TimeoutError:
                            break
                        if result == MAV_RESULT_IN_PROGRESS:
                            deadline = time.monotonic() + timeout
                            continue
                        if result == MAV_RESULT_ACCEPTED:
                            self._counters["acks_accepted"] += 1
                            return result
                        self._counters["acks_rejected"] += 1
                        raise CommandError(name, result_name(result), result, self._statustext_since(started))
                    log.debug(
                        "%s: no COMMAND_ACK within %.2f s (attempt %d)", name, timeout, confirmation + 1
                    )
                self._counters["command_timeouts"] += 1
                raise CommandError(name, "timeout", None, f"no COMMAND_ACK after {attempts} attempt(s)")
            finally:
                self._acks.pop(command, None)

    def _statustext_since(self, t: float) -> str:
        """STATUSTEXTs received since ``t``: the autopilot's reason for a refusal, if it gave one."""
        return "; ".join(text for stamp, text in list(self._statustext_log) if stamp >= t)

    def _require_dialect(self, what: str) -> Dialect:
        if self._dialect is None:
            raise CommandError(what, "not_connected", None, f"autopilot not detected on {self.url}")
        return self._dialect

    async def _mode_command(self, command: int, params: Sequence[float], expect: Sequence[str]) -> None:
        # Recorded before sending: the HEARTBEAT showing the new mode may beat the ACK here.
        until = (
            time.monotonic()
            + self.command_timeout_s * (self.command_retries + 1)
            + 2 * self._link.heartbeat_timeout_s
        )
        for m in expect:
            self._expected_modes[m] = until
        try:
            await self.command_long(command, params)
        except BaseException:
            for m in expect:
                self._expected_modes.pop(m, None)
            raise

    async def arm(self, *, force: bool = False) -> None:
        """Arm (COMPONENT_ARM_DISARM 1). ``force`` skips pre-arm checks (magic 21196): bench use only."""
        await self.command_long(MAV_CMD_COMPONENT_ARM_DISARM, (1.0, FORCE_ARM_MAGIC if force else 0.0))

    async def disarm(self, *, force: bool = False) -> None:
        """Disarm; refused in the air unless ``force`` (which stops the motors: it falls)."""
        await self.command_long(MAV_CMD_COMPONENT_ARM_DISARM, (0.0, FORCE_ARM_MAGIC if force else 0.0))

    async def set_mode(self, mode: str) -> None:
        """Switch to a named mode of this autopilot (``"AUTO.LOITER"``, ``"LOITER"`` …) via DO_SET_MODE."""
        d = self._require_dialect("DO_SET_MODE")
        params = d.set_mode_params(mode)
        await self._mode_command(MAV_CMD_DO_SET_MODE, params, [mode.upper()])

    async def start_guided(self) -> None:
        """Enter the mode that follows our setpoints: PX4 OFFBOARD (main mode 6), ArduCopter GUIDED (4).

        PX4 refuses unless setpoints already stream (> 2 Hz for > 1 s): call ``send_velocity``
        first. Raises CommandError with the autopilot's result otherwise.
        """
        d = self._require_dialect("DO_SET_MODE")
        await self.set_mode(d.guided_mode)

    async def hold(self) -> None:
        """Autopilot-side hold: PX4 AUTO.LOITER, ArduCopter LOITER."""
        d = self._require_dialect("DO_SET_MODE")
        await self.set_mode(d.hold_mode)

    async def request_message(self, message_id: int) -> None:
        await self.command_long(MAV_CMD_REQUEST_MESSAGE, (float(message_id),))

    async def request_streams(self, rate_hz: float = 10.0) -> dict[str, str]:
        """SET_MESSAGE_INTERVAL for the messages ``state()`` uses; the outcome per message.

        ArduPilot streams LOCAL_POSITION_NED & co. only when asked (or per its SRx_ params).
        One attempt each (no retries): an old firmware that never answers costs one timeout
        per message, not four.
        """
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self._counters["stream_requests"] += 1
        self._streams_requested_s = time.monotonic()
        out: dict[str, str] = {}
        pose_ids = (_M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, _M.MAVLINK_MSG_ID_ATTITUDE)
        for msg_id, name in STREAMED_MESSAGES.items():
            rate = self.pose_rate_hz if msg_id in pose_ids and self.pose_rate_hz else rate_hz
            try:
                await self.command_long(
                    MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / rate), retries=0
                )
                out[name] = "accepted"
            except CommandError as e:
                out[name] = e.result
        if "accepted" not in out.values() and self._link.target_system is not None:
            # An autopilot without SET_MESSAGE_INTERVAL (old ArduPilot): the stream groups instead.
            for stream_id in FALLBACK_DATA_STREAMS:
                msg = self._link.mav.request_data_stream_encode(
                    self._link.target_system, self._link.target_component, stream_id,
                    max(1, round(rate_hz)), 1,
                )  # fmt: skip
                self._link.send(msg)
        return out

    def send_ekf_origin(self) -> bool:
        """SET_GPS_GLOBAL_ORIGIN with ``ekf_origin`` (no acknowledgement in MAVLink: the autopilot
        answers GPS_GLOBAL_ORIGIN, which sets ``ekf_origin_confirmed``). True if sent."""
        if self.ekf_origin is None or self._link.target_system is None:
            return False
        lat, lon, alt = self.ekf_origin
        msg = self._link.mav.set_gps_global_origin_encode(
            self._link.target_system, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            time.monotonic_ns() // 1000,
        )  # fmt: skip
        if self._link.send(msg) is None:
            return False
        self._counters["ekf_origin_sent"] += 1
        return True

    def _renew(self, why: str) -> None:
        """On the loop, after a (re)connection or reboot: ask the streams and set the EKF origin again."""
        if self.ekf_origin is not None:
            self.ekf_origin_confirmed = False
            self.send_ekf_origin()
        if self.stream_rate_hz is None:
            return
        if self._stream_task is not None and not self._stream_task.done():
            self._stream_task.cancel()
        log.info("requesting telemetry streams at %g Hz (%s)", self.stream_rate_hz, why)
        self._stream_task = asyncio.ensure_future(self.request_streams(self.stream_rate_hz))
        self._stream_task.add_done_callback(self._stream_task_done)

    @staticmethod
    def _stream_task_done(t: asyncio.Task) -> None:
        if not t.cancelled() and t.exception() is not None:
            log.warning("stream request failed: %s", t.exception())

    async def _home_amsl(self) -> float | None:
        if self._home_amsl_m is None:
            with contextlib.suppress(CommandError):
                await self.request_message(MSG_ID_HOME_POSITION)
            deadline = time.monotonic() + self.command_timeout_s
            while self._home_amsl_m is None and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
        return self._home_amsl_m

    async def takeoff(self, height_m: float) -> None:
        """Take off to ``height_m`` above the take-off point (NAV_TAKEOFF).

        ArduCopter: switches to GUIDED if needed; param 7 is metres above home. PX4: param 7
        is AMSL = home altitude (HOME_POSITION / GLOBAL_POSITION_INT) + height; if the home
        altitude is unknown PX4 gets NaN and climbs to its MIS_TAKEOFF_ALT (logged).
        """
        if not (math.isfinite(height_m) and 0.0 < height_m <= 120.0):
            raise ValueError(f"takeoff height_m must be in (0, 120], got {height_m}")
        d = self._require_dialect("NAV_TAKEOFF")
        if d.name == "ardupilot" and not d.is_guided(self._mode):
            await self.start_guided()
        home = await self._home_amsl() if d.takeoff_altitude_amsl else None
        p7 = d.takeoff_param7(height_m, home)
        if math.isnan(p7):
            log.warning("PX4 home altitude unknown: NAV_TAKEOFF with NaN altitude (MIS_TAKEOFF_ALT)")
        expect = [d.takeoff_mode] if d.takeoff_mode else []
        nan = math.nan
        await self._mode_command(MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, nan, nan, nan, p7), expect)

    async def land(self) -> None:
        """Land where it is (NAV_LAND): PX4 AUTO.LAND, ArduCopter LAND."""
        d = self._require_dialect("NAV_LAND")
        # PX4 reads NaN lat/lon as "here"; ArduCopter reads 0 as "here".
        here = math.nan if d.name == "px4" else 0.0
        await self._mode_command(MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, here, here, 0.0), [d.land_mode])

    # ------------------------------------------------------------------ reader thread side

    def _post(self, event: VehicleEvent) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # loop closed between the check and the call
            loop.call_soon_threadsafe(self._dispatch, event)

    def _dispatch(self, event: VehicleEvent) -> None:
        if event.kind == "connected" and self._connected_event is not None:
            self._connected_event.set()
        if event.kind in ("connected", "link_restored", "rebooted") or event.kind == "_streams_silent":
            self._renew(event.kind)
        if event.kind.startswith("_"):
            return  # internal: not for the runtime
        if self.events.full():
            with contextlib.suppress(asyncio.QueueEmpty):
                self.events.get_nowait()
            self._counters["events_dropped"] += 1
        self.events.put_nowait(event)
        for fn in list(self._callbacks):
            try:
                fn(event)
            except Exception:
                log.exception("vehicle event callback failed for %s", event.kind)

    def _on_link_state(self, state: str) -> None:
        kind: EventKind = {"connected": "connected", "lost": "link_lost", "restored": "link_restored"}[state]  # type: ignore[assignment]
        mode = self._mode
        if state == "lost":
            self._forget_state()
        self._post(VehicleEvent(kind, time.monotonic(), autopilot=self.autopilot, mode=mode))

    def _forget_state(self) -> None:
        """Everything the vehicle told us is unknown until it says it again (reader/watchdog thread)."""
        self._mode = ""
        self._armed = False
        self._landed_state = "unknown"
        self._position_ned = self._velocity_ned = self._attitude_ned = None
        self._local_stamp = None
        self._battery_v = self._battery_pct = None
        self._home_amsl_m = None
        self._home_from_home_position = False
        self._expected_modes.clear()
        self._last_stream_rx_s = None
        self._streams_requested_s = None  # asked again on restore; no "silent" check until then
        self.ekf_origin_confirmed = False

    def _check_boot(self, msg: Any) -> None:
        """A time_boot_ms going back is a new boot of the autopilot: report it, forget its state."""
        if msg.get_srcComponent() != self._link.target_component:
            return
        t = int(msg.time_boot_ms)
        now = time.monotonic()
        prev, prev_rx = self._boot_ms, self._boot_rx_s
        self._last_stream_rx_s = now
        gap_s = 0.0 if prev_rx is None else now - prev_rx
        slow = prev is not None and gap_s > REBOOT_GAP_S and t - prev < 500.0 * gap_s
        if prev is not None and (t + REBOOT_BACKSTEP_MS < prev or slow):
            self._counters["reboots_detected"] += 1
            log.warning("autopilot rebooted (time since boot %.1f s → %.1f s)", prev / 1000, t / 1000)
            mode, armed = self._mode, self._armed
            self._forget_state()
            self._mode, self._armed = mode, armed  # from this boot's heartbeats: still true
            self._boot_ms, self._boot_rx_s = t, now
            self._post(VehicleEvent("rebooted", time.monotonic(), autopilot=self.autopilot, mode=mode,
                                    armed=armed, previous_boot_ms=prev, boot_ms=t))
            return
        if prev is None or t >= prev:
            self._boot_ms, self._boot_rx_s = t, now

    def _from_vehicle(self, msg: Any) -> bool:
        return msg.get_srcSystem() == self._link.target_system

    def _on_message(self, msg: Any) -> None:
        if not self._from_vehicle(msg):
            return
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(self, msg)

    def _on_heartbeat(self, msg: Any) -> None:
        if msg.get_srcComponent() != self._link.target_component:
            return
        d = detect(msg.autopilot)
        if d is None:
            return
        self._dialect = d
        now = time.monotonic()
        mode = d.mode_name(msg.custom_mode) if msg.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else ""
        armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        prev_mode, prev_armed = self._mode, self._armed
        self._mode, self._armed = mode, armed
        if mode != prev_mode and prev_mode:
            self._counters["mode_changes"] += 1
            expected_until = self._expected_modes.pop(mode, None)
            requested = expected_until is not None and now <= expected_until
            takeover = d.is_guided(prev_mode) and not d.is_guided(mode) and not requested
            if takeover:
                self._counters["pilot_takeovers"] += 1
            self._post(
                VehicleEvent(
                    "mode_changed",
                    now,
                    autopilot=d.name,
                    mode=mode,
                    previous_mode=prev_mode,
                    pilot_takeover=takeover,
                )
            )
        if armed != prev_armed:
            self._post(VehicleEvent("armed_changed", now, autopilot=d.name, mode=mode, armed=armed))
        # Heartbeats but no streamed telemetry for a while after asking: the autopilot forgot our
        # request (a reboot quicker than the heartbeat time-out): ask again.
        asked = self._streams_requested_s
        last_rx = self._last_stream_rx_s
        if (asked is not None and now - asked > STREAM_SILENCE_S
                and (last_rx is None or now - last_rx > STREAM_SILENCE_S)):
            self._streams_requested_s = now  # one request per silence period
            self._post(VehicleEvent("_streams_silent", now))  # type: ignore[arg-type]

    def _on_command_ack(self, msg: Any) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        # MAVLink 2 acks name the GCS they answer (0 = anyone): ignore another GCS's.
        if getattr(msg, "target_system", 0) not in (0, self._link.source_system):
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._deliver_ack, msg.command, msg.result, getattr(msg, "progress", 0))

    def _deliver_ack(self, command: int, result: int, progress: int) -> None:
        q = self._acks.get(command)
        if q is not None:
            q.put_nowait((result, progress))

    def _on_local_position(self, msg: Any) -> None:
        self._check_boot(msg)
        self._position_ned = (msg.x, msg.y, msg.z)
        self._velocity_ned = (msg.vx, msg.vy, msg.vz)
        self._local_stamp = (time.monotonic(), int(msg.time_boot_ms))
        if self._pose_callbacks:
            pose = self.pose_enu()
            loop = self._loop
            if pose is not None and loop is not None and not loop.is_closed():
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._deliver_pose, pose)

    def _deliver_pose(self, pose: VehiclePose) -> None:
        for fn in list(self._pose_callbacks):
            try:
                fn(pose)
            except Exception:
                log.exception("vehicle pose callback failed")

    def _on_attitude(self, msg: Any) -> None:
        self._check_boot(msg)
        self._attitude_ned = (msg.roll, msg.pitch, msg.yaw)

    def _on_system_time(self, msg: Any) -> None:
        self._check_boot(msg)

    def _on_gps_global_origin(self, msg: Any) -> None:
        if self.ekf_origin is None:
            return
        lat, lon, _ = self.ekf_origin
        if abs(msg.latitude - lat * 1e7) <= 1 and abs(msg.longitude - lon * 1e7) <= 1:
            self.ekf_origin_confirmed = True

    def _on_sys_status(self, msg: Any) -> None:
        self._battery_v = None if msg.voltage_battery == 0xFFFF else msg.voltage_battery / 1000.0
        self._battery_pct = None if msg.battery_remaining < 0 else float(msg.battery_remaining)

    def _on_extended_sys_state(self, msg: Any) -> None:
        self._landed_state = _LANDED_STATES.get(msg.landed_state, "unknown")

    def _on_statustext(self, msg: Any) -> None:
        text = (
            msg.text.rstrip("\x00") if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
        )
        self._statustext.append(text)
        self._statustext_log.append((time.monotonic(), text))
        self._post(
            VehicleEvent(
                "statustext", time.monotonic(), autopilot=self.autopilot, text=text, severity=msg.severity
            )
        )

    def _on_home_position(self, msg: Any) -> None:
        self._home_amsl_m = msg.altitude / 1000.0
        self._home_from_home_position = True

    def _on_global_position(self, msg: Any) -> None:
        if not self._home_from_home_position:
            self._home_amsl_m = (msg.alt - msg.relative_alt) / 1000.0

    def _on_timesync(self, msg: Any) -> None:
        # PX4 asks (tc1 == 0) so that it can translate our vision timestamps into its clock.
        if msg.tc1 == 0:
            self._link.send(self._link.mav.timesync_encode(time.monotonic_ns(), msg.ts1))

    _handlers: dict[str, Callable[[Vehicle, Any], None]] = {
        "HEARTBEAT": _on_heartbeat,
        "COMMAND_ACK": _on_command_ack,
        "LOCAL_POSITION_NED": _on_local_position,
        "ATTITUDE": _on_attitude,
        "SYS_STATUS": _on_sys_status,
        "EXTENDED_SYS_STATE": _on_extended_sys_state,
        "STATUSTEXT": _on_statustext,
        "HOME_POSITION": _on_home_position,
        "GLOBAL_POSITION_INT": _on_global_position,
        "TIMESYNC": _on_timesync,
        "SYSTEM_TIME": _on_system_time,
        "GPS_GLOBAL_ORIGIN": _on_gps_global_origin,
    }


__all__ = [
    "CommandError",
    "LocalFrame",
    "Vehicle",
    "VehicleEvent",
    "VehiclePose",
    "TYPE_MASK_VELOCITY",
    "TYPE_MASK_VELOCITY_YAW",
    "TYPE_MASK_VELOCITY_YAW_RATE",
    "command_name",
    "result_name",
]
