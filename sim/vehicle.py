"""A simulated MAVLink multicopter that behaves like PX4 or ArduCopter, over real MAVLink on UDP.

Close enough to exercise every driver path, not a flight model:

- HEARTBEAT with the autopilot's id, MAV_TYPE_QUADROTOR and its custom modes (PX4
  ``main << 16 | sub << 24``; ArduCopter mode numbers).
- Pre-arm check: refuses to arm (and to enter OFFBOARD/GUIDED) without a position estimate,
  which comes from the vision pose the driver forwards (VISION_POSITION_ESTIMATE, or ODOMETRY
  with estimator type VISION for PX4, any estimator type for ArduPilot), unless
  ``own_position_estimate``.
- COMMAND_LONG: arm/disarm, NAV_TAKEOFF (PX4: param 7 AMSL, NaN = default height; ArduCopter:
  metres above home, GUIDED only), NAV_LAND, DO_SET_MODE, REQUEST_MESSAGE,
  SET_MESSAGE_INTERVAL; anything else MAV_RESULT_UNSUPPORTED. Refusals come with a STATUSTEXT.
- SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED with its type_mask honoured
  (position and/or velocity, yaw or yaw rate).
- PX4: OFFBOARD only after setpoints streamed > ``offboard_stream_min_rate_hz`` for
  > ``offboard_stream_min_s``; leaves OFFBOARD for AUTO.LOITER when they stop for
  ``offboard_loss_timeout_s`` (COM_OF_LOSS_T). ArduCopter: stops after ``guided_timeout_s``
  without a setpoint (GUID_TIMEOUT).
- First-order velocity response (time constant ``velocity_tau_s``) with an acceleration
  limit; ground contact; auto-disarm after landing.
- LOCAL_POSITION_NED and ATTITUDE at ``telemetry_rate_hz``; SYS_STATUS (draining battery),
  EXTENDED_SYS_STATE, GLOBAL_POSITION_INT, HOME_POSITION at ``status_rate_hz``.

The local frame is the mocap frame: LOCAL_POSITION_NED is ``enu_to_ned(true position)``.
Test hooks: ``pilot_set_mode`` (a pilot's mode switch), ``pause_link`` / ``resume_link``,
``set_battery_pct``, ``set_own_position_estimate``; ``true_state`` for the mocap feed.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from asfm.drivers.mavlink import dialect as dl
from asfm.drivers.mavlink import frames
from asfm.drivers.mavlink.link import open_connection

log = logging.getLogger(__name__)

MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_FRAME_LOCAL_NED = 1
MAV_ESTIMATOR_TYPE_VISION = 2
MAV_ESTIMATOR_TYPE_VIO = 3

ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
SEV_CRITICAL, SEV_WARNING, SEV_INFO = 2, 4, 6

CMD_CONDITION_YAW = 115
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_ARM_DISARM = 400
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
FORCE_MAGIC = 21196

_M_POS = 0b111
_M_VEL = 0b111 << 3
_M_YAW = 1 << 10
_M_YAW_RATE = 1 << 11

LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
GRAVITY = 9.81
EARTH_RADIUS_M = 6_378_137.0


@dataclass(frozen=True, slots=True)
class SimTrueState:
    """Ground truth of the simulated vehicle (ENU world, FLU body)."""

    stamp_s: float  # time.monotonic()
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    yaw_rad: float
    orientation: tuple[float, float, float, float]  # (x, y, z, w), ENU/FLU
    mode: str
    armed: bool
    on_ground: bool


@dataclass(frozen=True, slots=True)
class SimSetpoint:
    """The last SET_POSITION_TARGET_LOCAL_NED the sim accepted, as received (NED)."""

    stamp_s: float
    type_mask: int
    frame: int
    position_ned: tuple[float, float, float] | None
    velocity_ned: tuple[float, float, float] | None
    yaw_ned: float | None
    yaw_rate_ned: float | None


class SimVehicle:
    """A PX4-like or ArduCopter-like MAVLink vehicle in its own thread."""

    def __init__(
        self,
        url: str = "udpout:127.0.0.1:14540",
        *,
        autopilot: Literal["px4", "ardupilot"] = "px4",
        home_enu: Sequence[float] = (0.0, 0.0, 0.0),
        home_yaw_rad: float = 0.0,
        rate_hz: float = 100.0,
        system_id: int = 1,
        component_id: int = 1,
        home_amsl_m: float = 488.0,
        home_lat_deg: float = 47.397742,
        home_lon_deg: float = 8.545594,
        own_position_estimate: bool = False,
        vision_timeout_s: float = 0.5,
        velocity_tau_s: float = 0.25,
        max_accel_mps2: float = 4.0,
        max_speed_mps: float = 8.0,
        max_yaw_rate_radps: float = 2.0,
        position_gain_per_s: float = 1.5,
        yaw_gain_per_s: float = 2.5,
        takeoff_speed_mps: float = 1.5,
        land_speed_mps: float = 0.8,
        default_takeoff_height_m: float = 2.5,
        heartbeat_rate_hz: float = 1.0,
        telemetry_rate_hz: float = 30.0,
        status_rate_hz: float = 2.0,
        offboard_stream_min_s: float = 1.0,
        offboard_stream_min_rate_hz: float = 2.0,
        offboard_loss_timeout_s: float = 1.0,
        guided_timeout_s: float = 3.0,
        battery_pct: float = 100.0,
        battery_drain_pct_per_s: float = 0.05,
        battery_cells: int = 4,
    ) -> None:
        if autopilot not in dl.DIALECTS:
            raise ValueError(f"autopilot must be 'px4' or 'ardupilot', got {autopilot!r}")
        for name, value in (
            ("rate_hz", rate_hz),
            ("velocity_tau_s", velocity_tau_s),
            ("max_accel_mps2", max_accel_mps2),
            ("heartbeat_rate_hz", heartbeat_rate_hz),
            ("telemetry_rate_hz", telemetry_rate_hz),
            ("status_rate_hz", status_rate_hz),
            ("offboard_stream_min_rate_hz", offboard_stream_min_rate_hz),
        ):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        self.url = url
        self.autopilot = autopilot
        self.dialect = dl.DIALECTS[autopilot]
        self.rate_hz = float(rate_hz)
        self.system_id = system_id
        self.component_id = component_id
        self.home_enu = np.asarray(home_enu, dtype=float).reshape(3)
        self.home_amsl_m = float(home_amsl_m)
        self.home_lat_deg = float(home_lat_deg)
        self.home_lon_deg = float(home_lon_deg)
        self.vision_timeout_s = float(vision_timeout_s)
        self.velocity_tau_s = float(velocity_tau_s)
        self.max_accel_mps2 = float(max_accel_mps2)
        self.max_speed_mps = float(max_speed_mps)
        self.max_yaw_rate_radps = float(max_yaw_rate_radps)
        self.position_gain_per_s = float(position_gain_per_s)
        self.yaw_gain_per_s = float(yaw_gain_per_s)
        self.takeoff_speed_mps = float(takeoff_speed_mps)
        self.land_speed_mps = float(land_speed_mps)
        self.default_takeoff_height_m = float(default_takeoff_height_m)
        self.heartbeat_period_s = 1.0 / heartbeat_rate_hz
        self.telemetry_period_s = 1.0 / telemetry_rate_hz
        self.status_period_s = 1.0 / status_rate_hz
        self.offboard_stream_min_s = float(offboard_stream_min_s)
        self.offboard_stream_max_gap_s = 1.0 / offboard_stream_min_rate_hz
        self.offboard_loss_timeout_s = float(offboard_loss_timeout_s)
        self.guided_timeout_s = float(guided_timeout_s)
        self.battery_drain_pct_per_s = float(battery_drain_pct_per_s)
        self.battery_cells = int(battery_cells)

        # Re-entrant: message handlers run under it and some answer with telemetry that takes it too.
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: Any = None
        self._t0 = time.monotonic()
        self._paused = False
        # Vehicle state (guarded by _lock).
        self._p = self.home_enu.copy()
        self._v = np.zeros(3)
        self._a = np.zeros(3)
        self._yaw = float(home_yaw_rad)
        self._home_yaw = float(home_yaw_rad)
        self._yaw_rate = 0.0
        self._armed = False
        self._mode = "AUTO.LOITER" if autopilot == "px4" else "STABILIZE"
        self._hold_p = self._p.copy()
        self._hold_yaw = self._yaw
        self._takeoff_z: float | None = None  # climbing to this height (ENU z) while set
        self._takeoff_target_z = 0.0
        self._landed_state = LANDED_ON_GROUND
        self._own_estimate = bool(own_position_estimate)
        self._last_vision_s: float | None = None
        self._last_vision: tuple[tuple[float, float, float], float] | None = None
        self._setpoint: SimSetpoint | None = None
        self._sp_stream_start_s: float | None = None
        self._battery_pct = float(battery_pct)
        # Observations for tests.
        self.counters: dict[str, int] = {
            "gcs_heartbeats": 0,
            "setpoints": 0,
            "setpoints_rejected": 0,
            "vision_poses": 0,
            "commands": 0,
            "condition_yaw": 0,
            "offboard_failsafes": 0,
            "guided_timeouts": 0,
        }
        self._last_gcs_heartbeat_s: float | None = None
        self._ack_target = (0, 0)
        self._guided_timed_out = False
        self._statustexts: list[str] = []

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> SimVehicle:
        if self._thread is not None:
            raise RuntimeError("SimVehicle already started")
        self._conn = open_connection(
            self.url, source_system=self.system_id, source_component=self.component_id
        )
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"sim-vehicle:{self.url}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> SimVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ observation and test hooks

    def true_state(self) -> SimTrueState:
        with self._lock:
            roll, pitch = self._tilt_enu()
            q = frames.euler_to_quat([roll, pitch, self._yaw])
            return SimTrueState(
                stamp_s=time.monotonic(),
                position=(float(self._p[0]), float(self._p[1]), float(self._p[2])),
                velocity=(float(self._v[0]), float(self._v[1]), float(self._v[2])),
                yaw_rad=self._yaw,
                orientation=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                mode=self._mode,
                armed=self._armed,
                on_ground=self._landed_state == LANDED_ON_GROUND,
            )

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def battery_pct(self) -> float:
        return self._battery_pct

    @property
    def statustexts(self) -> list[str]:
        with self._lock:
            return list(self._statustexts)

    def last_setpoint(self) -> SimSetpoint | None:
        return self._setpoint

    def last_vision_pose(self) -> tuple[tuple[float, float, float], float] | None:
        """The last vision pose received, converted back to ENU: (position, yaw)."""
        return self._last_vision

    def gcs_heartbeat_age_s(self) -> float | None:
        t = self._last_gcs_heartbeat_s
        return None if t is None else time.monotonic() - t

    def pilot_set_mode(self, mode: str) -> None:
        """Simulate the pilot's RC mode switch: takes effect whatever the driver is doing."""
        self.dialect.custom_mode(mode)  # validates the name
        with self._lock:
            self._set_mode(mode.upper(), time.monotonic())

    def pause_link(self) -> None:
        """Simulate link loss: nothing is sent, everything received is dropped."""
        self._paused = True

    def resume_link(self) -> None:
        self._paused = False

    def set_battery_pct(self, pct: float) -> None:
        if not 0.0 <= pct <= 100.0:
            raise ValueError(f"battery pct must be in [0, 100], got {pct}")
        with self._lock:
            self._battery_pct = float(pct)

    def set_own_position_estimate(self, available: bool) -> None:
        with self._lock:
            self._own_estimate = bool(available)

    # ------------------------------------------------------------------ the thread

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        now = time.monotonic()
        next_tick = now
        last = now
        next_hb = next_tel = next_status = now
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                self._drain(now)
                with self._lock:
                    self._step(now, min(now - last, 0.1))
                last = now
                if now >= next_hb:
                    self._send_heartbeat()
                    next_hb = max(next_hb + self.heartbeat_period_s, now)
                if now >= next_tel:
                    self._send_telemetry(now)
                    next_tel = max(next_tel + self.telemetry_period_s, now)
                if now >= next_status:
                    self._send_status(now)
                    next_status = max(next_status + self.status_period_s, now)
            except Exception:
                log.exception("sim vehicle tick failed")
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:
                next_tick = time.monotonic()  # stalled (noisy machine): do not burst to catch up
            elif delay > 0:
                self._stop.wait(delay)

    def _send(self, msg: Any) -> None:
        if self._paused or self._conn is None:
            return
        self._conn.mav.send(msg)

    def _statustext(self, severity: int, text: str) -> None:
        self._statustexts.append(text)
        del self._statustexts[:-50]
        if self._conn is not None:
            self._send(self._conn.mav.statustext_encode(severity, text.encode()[:50]))

    def _ack(self, command: int, result: int) -> None:
        # Addressed to the sender, as both autopilots do (MAVLink 2 extension fields).
        ts, tc = self._ack_target
        self._send(self._conn.mav.command_ack_encode(command, result, 0, 0, ts, tc))

    def _time_boot_ms(self, now: float) -> int:
        return int((now - self._t0) * 1000) & 0xFFFFFFFF

    # ------------------------------------------------------------------ receiving

    def _drain(self, now: float) -> None:
        conn = self._conn
        for _ in range(1000):
            msg = conn.recv_msg()
            if msg is None:
                return
            if self._paused or msg.get_type() == "BAD_DATA":
                continue
            with self._lock:
                self._handle(msg, now)

    def _for_us(self, msg: Any) -> bool:
        return getattr(msg, "target_system", self.system_id) in (0, self.system_id)

    def _handle(self, msg: Any, now: float) -> None:
        t = msg.get_type()
        self._ack_target = (msg.get_srcSystem(), msg.get_srcComponent())
        if t == "HEARTBEAT":
            if msg.type == MAV_TYPE_GCS:
                self.counters["gcs_heartbeats"] += 1
                self._last_gcs_heartbeat_s = now
        elif t == "COMMAND_LONG" and self._for_us(msg):
            self.counters["commands"] += 1
            self._command(msg, now)
        elif t == "SET_POSITION_TARGET_LOCAL_NED" and self._for_us(msg):
            self._on_setpoint(msg, now)
        elif t == "SET_MODE" and self._for_us(msg):
            name = self._decode_mode(msg.custom_mode)
            ack_cmd = CMD_DO_SET_MODE if self.autopilot == "px4" else 11
            self._ack(ack_cmd, self._request_mode(name, now))
        elif t == "VISION_POSITION_ESTIMATE":
            q = frames.euler_to_quat([msg.roll, msg.pitch, msg.yaw])
            self._on_vision((msg.x, msg.y, msg.z), q, now)
        elif t == "ODOMETRY":
            if self.autopilot == "px4" and msg.estimator_type not in (
                MAV_ESTIMATOR_TYPE_VISION,
                MAV_ESTIMATOR_TYPE_VIO,
            ):
                return  # EKF2 ignores other estimator types (e.g. MOCAP)
            w, x, y, z = msg.q
            self._on_vision((msg.x, msg.y, msg.z), (x, y, z, w), now)
        elif t == "ATT_POS_MOCAP" and self.autopilot == "ardupilot":
            w, x, y, z = msg.q
            self._on_vision((msg.x, msg.y, msg.z), (x, y, z, w), now)

    def _on_vision(self, pos_ned: Sequence[float], q_ned_xyzw: Sequence[float], now: float) -> None:
        if not all(math.isfinite(c) for c in pos_ned):
            return
        self.counters["vision_poses"] += 1
        self._last_vision_s = now
        p = frames.ned_to_enu(pos_ned)
        _, _, yaw = frames.quat_to_euler(frames.quat_ned_to_enu(q_ned_xyzw))
        self._last_vision = ((float(p[0]), float(p[1]), float(p[2])), float(yaw))

    def _has_estimate(self, now: float) -> bool:
        return self._own_estimate or (
            self._last_vision_s is not None and now - self._last_vision_s < self.vision_timeout_s
        )

    def _on_setpoint(self, msg: Any, now: float) -> None:
        mask = msg.type_mask
        use_pos = not mask & _M_POS
        use_vel = not mask & _M_VEL
        if msg.coordinate_frame != MAV_FRAME_LOCAL_NED or not (use_pos or use_vel):
            self.counters["setpoints_rejected"] += 1
            return
        self.counters["setpoints"] += 1
        prev = self._setpoint
        if prev is None or now - prev.stamp_s > self.offboard_stream_max_gap_s:
            self._sp_stream_start_s = now
        self._setpoint = SimSetpoint(
            stamp_s=now,
            type_mask=mask,
            frame=msg.coordinate_frame,
            position_ned=(msg.x, msg.y, msg.z) if use_pos else None,
            velocity_ned=(msg.vx, msg.vy, msg.vz) if use_vel else None,
            yaw_ned=None if mask & _M_YAW else msg.yaw,
            yaw_rate_ned=None if mask & _M_YAW_RATE else msg.yaw_rate,
        )
        self._guided_timed_out = False

    def _stream_ok(self, now: float) -> bool:
        sp = self._setpoint
        return (
            sp is not None
            and self._sp_stream_start_s is not None
            and now - sp.stamp_s <= self.offboard_stream_max_gap_s
            and now - self._sp_stream_start_s >= self.offboard_stream_min_s
        )

    # ------------------------------------------------------------------ commands

    def _refuse(self, command: int, result: int, text: str) -> None:
        self._statustext(SEV_CRITICAL, text)
        self._ack(command, result)

    @property
    def _fail(self) -> int:
        # ArduPilot reports failed checks as FAILED, PX4 as DENIED.
        return FAILED if self.autopilot == "ardupilot" else DENIED

    def _in_air(self) -> bool:
        return self._landed_state != LANDED_ON_GROUND

    def _command(self, msg: Any, now: float) -> None:
        c = msg.command
        px4 = self.autopilot == "px4"
        if c == CMD_ARM_DISARM:
            force = int(round(msg.param2)) == FORCE_MAGIC
            if msg.param1 >= 0.5:
                if not self._armed and not force and not self._has_estimate(now):
                    text = (
                        "Preflight Fail: No valid position estimate"
                        if px4
                        else "PreArm: Need Position Estimate"
                    )
                    return self._refuse(c, self._fail, text)
                if not self._armed:
                    self._armed = True
                    self._hold_p = self._p.copy()
                    self._statustext(SEV_INFO, "Armed by external command" if px4 else "Arming motors")
                return self._ack(c, ACCEPTED)
            if self._armed and self._in_air() and not force:
                return self._refuse(c, self._fail, "Disarming denied: not landed")
            self._armed = False
            return self._ack(c, ACCEPTED)
        if c == CMD_NAV_TAKEOFF:
            if not self._armed:
                return self._refuse(c, self._fail, "Takeoff denied: disarmed")
            if self._in_air():
                return self._refuse(c, self._fail, "Takeoff denied: already flying")
            if px4:
                h = (
                    msg.param7 - self.home_amsl_m
                    if math.isfinite(msg.param7)
                    else self.default_takeoff_height_m
                )
            else:
                if self._mode != "GUIDED":
                    return self._refuse(c, FAILED, "Takeoff: mode must be GUIDED")
                h = msg.param7
            if not (math.isfinite(h) and h > 0.1):
                return self._refuse(c, self._fail, f"Takeoff denied: bad altitude {msg.param7:.1f}")
            self._takeoff_z = float(self._p[2] + h)
            self._landed_state = LANDED_TAKEOFF
            if px4:
                self._set_mode("AUTO.TAKEOFF", now)
            return self._ack(c, ACCEPTED)
        if c == CMD_NAV_LAND:
            self._set_mode(self.dialect.land_mode, now)
            return self._ack(c, ACCEPTED)
        if c == CMD_DO_SET_MODE:
            if px4:
                cm = dl.px4_custom_mode(int(msg.param2), int(msg.param3))
            else:
                cm = int(msg.param2)
            return self._ack(c, self._request_mode(self._decode_mode(cm), now))
        if c == CMD_REQUEST_MESSAGE:
            sent = self._send_requested(int(msg.param1), now)
            return self._ack(c, ACCEPTED if sent else DENIED)
        if c == CMD_SET_MESSAGE_INTERVAL:
            return self._ack(c, ACCEPTED)
        if c == CMD_CONDITION_YAW:
            self.counters["condition_yaw"] += 1
            return self._ack(c, UNSUPPORTED if px4 else ACCEPTED)
        self._ack(c, UNSUPPORTED)

    def _decode_mode(self, custom_mode: int) -> str:
        return self.dialect.mode_name(custom_mode)

    def _request_mode(self, name: str, now: float) -> int:
        """A mode change asked over MAVLink: the autopilot's rules apply. Returns the MAV_RESULT."""
        if name not in self.dialect.modes:
            self._statustext(SEV_CRITICAL, f"Unsupported mode {name}")
            return DENIED if self.autopilot == "px4" else UNSUPPORTED
        if name == self.dialect.guided_mode:
            if self.autopilot == "px4" and not self._stream_ok(now):
                self._statustext(SEV_CRITICAL, "Switching to Offboard is currently not available")
                return TEMPORARILY_REJECTED
            if not self._has_estimate(now):
                self._statustext(SEV_CRITICAL, f"Mode change failed: {name} requires position")
                return self._fail
        self._set_mode(name, now)
        return ACCEPTED

    def _set_mode(self, name: str, now: float) -> None:
        if name == self._mode:
            return
        self._mode = name
        self._hold_p = self._p.copy()
        self._hold_yaw = self._yaw
        if name != self.dialect.takeoff_mode:
            self._takeoff_z = None
            if self._landed_state == LANDED_TAKEOFF:
                self._landed_state = LANDED_IN_AIR
        if name == self.dialect.guided_mode:
            self._guided_timed_out = False

    def _send_requested(self, msg_id: int, now: float) -> bool:
        if msg_id == 242:
            self._send_home()
        elif msg_id == 0:
            self._send_heartbeat()
        elif msg_id in (1, 245, 33):
            self._send_status(now)
        elif msg_id in (30, 32):
            self._send_telemetry(now)
        else:
            return False
        return True

    # ------------------------------------------------------------------ physics

    def _tilt_enu(self) -> tuple[float, float]:
        """Roll and pitch (FLU, ENU) that would produce the current horizontal acceleration."""
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        a_fwd = c * self._a[0] + s * self._a[1]
        a_left = -s * self._a[0] + c * self._a[1]
        # Accelerating forward needs nose down (positive FLU pitch); leftward needs left wing down.
        return -math.atan2(a_left, GRAVITY), math.atan2(a_fwd, GRAVITY)

    def _desired(self, now: float) -> tuple[np.ndarray, float]:
        """Desired ENU velocity and yaw rate in the current mode."""
        d = self.dialect
        zero = np.zeros(3)
        hold_v = np.clip(
            self.position_gain_per_s * (self._hold_p - self._p), -self.max_speed_mps, self.max_speed_mps
        )
        hold_yaw_rate = self.yaw_gain_per_s * frames.wrap_angle(self._hold_yaw - self._yaw)
        if self.autopilot == "px4" and self._mode == d.guided_mode:
            sp = self._setpoint
            if sp is None or now - sp.stamp_s > self.offboard_loss_timeout_s:
                # COM_OF_LOSS_T expired: PX4 fails safe out of OFFBOARD, armed or not.
                self.counters["offboard_failsafes"] += 1
                self._statustext(SEV_CRITICAL, "Failsafe: offboard signal lost, holding")
                self._set_mode(d.hold_mode, now)
        if not self._armed:
            return zero, 0.0
        if self._takeoff_z is not None:
            dz = self._takeoff_z - self._p[2]
            if abs(dz) < 0.05:
                self._takeoff_target_z = self._takeoff_z
                self._takeoff_z = None
                self._landed_state = LANDED_IN_AIR
                if self.autopilot == "px4":
                    self._set_mode(d.hold_mode, now)  # PX4 loiters after AUTO.TAKEOFF
                self._hold_p = np.array([self._p[0], self._p[1], self._takeoff_target_z])
                return hold_v, hold_yaw_rate
            vz = float(np.clip(3.0 * dz, -self.takeoff_speed_mps, self.takeoff_speed_mps))
            return np.array([hold_v[0], hold_v[1], vz]), hold_yaw_rate
        if self._mode == d.land_mode:
            return np.array([hold_v[0], hold_v[1], -self.land_speed_mps]), hold_yaw_rate
        if self._mode == d.guided_mode:
            return self._follow_setpoint(now, hold_v, hold_yaw_rate)
        return hold_v, hold_yaw_rate

    def _follow_setpoint(
        self, now: float, hold_v: np.ndarray, hold_yaw_rate: float
    ) -> tuple[np.ndarray, float]:
        sp = self._setpoint
        age = math.inf if sp is None else now - sp.stamp_s
        if self.autopilot != "px4":
            if not self._in_air():
                return np.zeros(3), 0.0  # ArduCopter needs NAV_TAKEOFF before it flies in GUIDED
            if sp is None:
                return hold_v, hold_yaw_rate
            if age > self.guided_timeout_s:
                if not self._guided_timed_out:
                    self._guided_timed_out = True
                    self.counters["guided_timeouts"] += 1
                    self._hold_p = self._p.copy()
                    self._hold_yaw = self._yaw
                return hold_v, hold_yaw_rate
        assert sp is not None
        v = np.zeros(3)
        if sp.velocity_ned is not None:
            v = v + frames.ned_to_enu(sp.velocity_ned)
        if sp.position_ned is not None:
            v = v + self.position_gain_per_s * (frames.ned_to_enu(sp.position_ned) - self._p)
        if sp.yaw_ned is not None:
            yaw_rate = self.yaw_gain_per_s * float(
                frames.wrap_angle(frames.yaw_ned_to_enu(sp.yaw_ned) - self._yaw)
            )
        elif sp.yaw_rate_ned is not None:
            yaw_rate = float(frames.yaw_rate_ned_to_enu(sp.yaw_rate_ned))
        else:
            yaw_rate = 0.0
        # Between setpoints the vehicle holds the last one; its hold point follows it.
        self._hold_p = self._p.copy()
        self._hold_yaw = self._yaw
        return v, yaw_rate

    def _step(self, now: float, dt: float) -> None:
        if dt <= 0:
            return
        v_des, yaw_rate = self._desired(now)
        speed = float(np.linalg.norm(v_des))
        if speed > self.max_speed_mps:
            v_des = v_des * (self.max_speed_mps / speed)
        # First-order response, acceleration-limited: a = (v_des - v) / tau, |a| <= a_max.
        a = (v_des - self._v) / self.velocity_tau_s
        an = float(np.linalg.norm(a))
        if an > self.max_accel_mps2:
            a = a * (self.max_accel_mps2 / an)
        # Never overshoot the target within one step.
        if an * dt > 0 and np.linalg.norm(a * dt) > np.linalg.norm(v_des - self._v):
            a = (v_des - self._v) / dt
        self._a = a
        self._v = self._v + a * dt
        self._p = self._p + self._v * dt
        self._yaw_rate = float(np.clip(yaw_rate, -self.max_yaw_rate_radps, self.max_yaw_rate_radps))
        self._yaw = float(frames.wrap_angle(self._yaw + self._yaw_rate * dt))
        ground = self.home_enu[2]
        if self._p[2] <= ground:
            self._p[2] = ground
            self._v[2] = max(self._v[2], 0.0)
            if self._landed_state != LANDED_TAKEOFF and v_des[2] <= 0.0:
                self._v[:2] = 0.0  # on the ground only a climb moves it
                if self._landed_state != LANDED_ON_GROUND:
                    self._landed_state = LANDED_ON_GROUND
                    if self._mode == self.dialect.land_mode and self._armed:
                        self._armed = False  # both autopilots disarm on their own after landing
                        self._statustext(
                            SEV_INFO, "Landing detected" if self.autopilot == "px4" else "Land complete"
                        )
        elif self._p[2] > ground + 0.05 and self._landed_state == LANDED_ON_GROUND:
            self._landed_state = LANDED_IN_AIR
        if self._landed_state == LANDED_IN_AIR and self._mode == self.dialect.land_mode:
            self._landed_state = LANDED_LANDING
        if self._armed:
            self._battery_pct = max(0.0, self._battery_pct - self.battery_drain_pct_per_s * dt)

    # ------------------------------------------------------------------ telemetry

    def _send_heartbeat(self) -> None:
        with self._lock:
            base = dl.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                dl.MAV_MODE_FLAG_SAFETY_ARMED if self._armed else 0
            )
            custom = self.dialect.custom_mode(self._mode)
            status = MAV_STATE_ACTIVE if self._armed else MAV_STATE_STANDBY
        self._send(
            self._conn.mav.heartbeat_encode(
                MAV_TYPE_QUADROTOR, self.dialect.autopilot_id, base, custom, status
            )
        )

    def _send_telemetry(self, now: float) -> None:
        with self._lock:
            pos = frames.enu_to_ned(self._p)
            vel = frames.enu_to_ned(self._v)
            roll, pitch = self._tilt_enu()
            rpy_ned = frames.euler_enu_to_ned([roll, pitch, self._yaw])
            yaw_rate_ned = float(frames.yaw_rate_enu_to_ned(self._yaw_rate))
        t = self._time_boot_ms(now)
        mav = self._conn.mav
        self._send(mav.local_position_ned_encode(t, *(float(c) for c in pos), *(float(c) for c in vel)))
        self._send(mav.attitude_encode(t, *(float(c) for c in rpy_ned), 0.0, 0.0, yaw_rate_ned))

    def _send_home(self) -> None:
        h = frames.enu_to_ned(self.home_enu)
        q = frames.quat_xyzw_to_wxyz(frames.quat_enu_to_ned(frames.euler_to_quat([0.0, 0.0, self._home_yaw])))
        self._send(
            self._conn.mav.home_position_encode(
                int(self.home_lat_deg * 1e7),
                int(self.home_lon_deg * 1e7),
                int(round(self.home_amsl_m * 1000)),
                *(float(c) for c in h),
                [float(c) for c in q],
                0.0,
                0.0,
                0.0,
            )  # fmt: skip
        )

    def _send_status(self, now: float) -> None:
        with self._lock:
            pct = self._battery_pct
            landed = self._landed_state
            p = self._p.copy()
            v = self._v.copy()
            yaw = self._yaw
        mav = self._conn.mav
        voltage_mv = int(self.battery_cells * (3.3 + 0.9 * pct / 100.0) * 1000)
        current_ca = 1500 if self._armed else 50
        self._send(
            mav.sys_status_encode(0, 0, 0, 200, voltage_mv, current_ca, int(round(pct)), 0, 0, 0, 0, 0, 0)
        )
        self._send(mav.extended_sys_state_encode(0, landed))
        rel = p - self.home_enu
        lat = self.home_lat_deg + math.degrees(rel[1] / EARTH_RADIUS_M)
        lon = self.home_lon_deg + math.degrees(
            rel[0] / (EARTH_RADIUS_M * math.cos(math.radians(self.home_lat_deg)))
        )
        hdg = int(round(math.degrees(float(frames.yaw_enu_to_ned(yaw))) % 360 * 100)) % 36000
        self._send(
            mav.global_position_int_encode(
                self._time_boot_ms(now),
                int(lat * 1e7),
                int(lon * 1e7),
                int(round((self.home_amsl_m + rel[2]) * 1000)),
                int(round(rel[2] * 1000)),
                int(round(v[1] * 100)),
                int(round(v[0] * 100)),
                int(round(-v[2] * 100)),
                hdg,
            )
        )
        self._send_home()


def main(argv: Sequence[str] | None = None) -> int:
    """Run a simulated vehicle as its own process: ``python -m asfm.sim.vehicle --autopilot px4``."""
    import argparse
    import signal

    ap = argparse.ArgumentParser(prog="python -m asfm.sim.vehicle", description=__doc__.split("\n")[0])
    ap.add_argument("--url", default="udpout:127.0.0.1:14540", help="pymavlink connection string")
    ap.add_argument("--autopilot", choices=sorted(dl.DIALECTS), default="px4")
    ap.add_argument("--home", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("E", "N", "U"))
    ap.add_argument(
        "--own-position-estimate", action="store_true", help="arm without vision poses (as with GPS)"
    )
    args = ap.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with SimVehicle(
        args.url,
        autopilot=args.autopilot,
        home_enu=args.home,
        own_position_estimate=args.own_position_estimate,
    ):
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["SimVehicle", "SimTrueState", "SimSetpoint", "main"]
