"""A simulated MAVLink multicopter that behaves like PX4 or ArduCopter, over real MAVLink.

Close enough to exercise every driver path, and as hard to fly as the real autopilots:

- Transport: pymavlink's UDP (``udpout:HOST:PORT`` / ``udpin:…``), or a TCP server as ArduPilot's
  SITL serves it (``tcpin:127.0.0.1:5760``; port 0 picks a free one, see :attr:`SimVehicle.url_for_gcs`):
  one GCS at a time, a new connection replaces the old, the port stops listening while rebooting.
- HEARTBEAT with the autopilot's id, MAV_TYPE_QUADROTOR and its custom modes (PX4
  ``main << 16 | sub << 24``; ArduCopter mode numbers).
- Pre-arm check: refuses to arm (and to enter OFFBOARD/GUIDED) without a position estimate,
  which comes from the vision pose the driver forwards (VISION_POSITION_ESTIMATE, or ODOMETRY
  with estimator type VISION for PX4, any estimator type for ArduPilot), unless
  ``own_position_estimate`` ("PreArm: Need Position Estimate" as ArduCopter says it).
- COMMAND_LONG: arm/disarm, NAV_TAKEOFF (PX4: param 7 AMSL, NaN = default height; ArduCopter:
  metres above home, GUIDED only), NAV_LAND, DO_SET_MODE, REQUEST_MESSAGE,
  SET_MESSAGE_INTERVAL, PREFLIGHT_REBOOT_SHUTDOWN (param 1 = 1: reboot); anything else
  MAV_RESULT_UNSUPPORTED. Refusals come with a STATUSTEXT. REQUEST_DATA_STREAM too.
- Streams: ``streams="always"`` sends telemetry at its configured rates from boot (PX4's
  mavlink instance does); ``"on_request"`` (ArduPilot's default here) sends only HEARTBEAT,
  STATUSTEXT and acknowledgements until SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM asks,
  and forgets every request on reboot, as ArduCopter does with SRx_ rates of 0.
- SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED with its type_mask honoured
  (position and/or velocity, yaw or yaw rate).
- PX4: OFFBOARD only after setpoints streamed > ``offboard_stream_min_rate_hz`` for
  > ``offboard_stream_min_s``; leaves OFFBOARD for AUTO.LOITER when they stop for
  ``offboard_loss_timeout_s`` (COM_OF_LOSS_T). ArduCopter: stops after ``guided_timeout_s``
  without a setpoint (GUID_TIMEOUT).
- Velocity response: :mod:`asfm.daemon.model.response` (the one model the sweep's vehicle and
  the controller's anticipation use too), the wanted velocity reaching it ``delay_s`` late on
  this vehicle's own clock. Ground contact; auto-disarm after landing.
- LOCAL_POSITION_NED and ATTITUDE at ``telemetry_rate_hz``; SYS_STATUS (draining battery),
  EXTENDED_SYS_STATE, GLOBAL_POSITION_INT, HOME_POSITION, SYSTEM_TIME at ``status_rate_hz``.

The local frame is the mocap frame: LOCAL_POSITION_NED is ``enu_to_ned(true position)``.
Test hooks: ``pilot_set_mode`` (a pilot's mode switch), ``pause_link`` / ``resume_link``,
``set_heartbeats`` (heartbeats lost and back), ``set_command_fault`` (a command denied or never
acknowledged), ``reboot`` (link drops, the vehicle comes back disarmed on the ground with a new
boot time), ``kill`` / ``revive`` (the process dies: a TCP port stops listening),
``set_battery_pct``, ``set_own_position_estimate``; ``true_state`` for the mocap feed.
"""

from __future__ import annotations

import collections
import errno
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from asfm.daemon.model.response import (  # noqa: F401  (re-exported: the sim vehicle's presets)
    ARDUCOPTER_RESPONSE,
    PX4_RESPONSE,
    RESPONSES,
    VehicleResponse,
    first_order,
    response_step,
)
from asfm.drivers.mavlink import dialect as dl
from asfm.drivers.mavlink import frames
from asfm.drivers.mavlink.link import mavutil, open_connection

log = logging.getLogger(__name__)

_M = mavutil.mavlink
MAV_TYPE_QUADROTOR = _M.MAV_TYPE_QUADROTOR
MAV_TYPE_GCS = _M.MAV_TYPE_GCS
MAV_STATE_STANDBY = _M.MAV_STATE_STANDBY
MAV_STATE_ACTIVE = _M.MAV_STATE_ACTIVE
MAV_FRAME_LOCAL_NED = _M.MAV_FRAME_LOCAL_NED
MAV_ESTIMATOR_TYPE_VISION = _M.MAV_ESTIMATOR_TYPE_VISION
MAV_ESTIMATOR_TYPE_VIO = _M.MAV_ESTIMATOR_TYPE_VIO

ACCEPTED = _M.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = _M.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = _M.MAV_RESULT_DENIED
UNSUPPORTED = _M.MAV_RESULT_UNSUPPORTED
FAILED = _M.MAV_RESULT_FAILED
SEV_CRITICAL, SEV_WARNING, SEV_INFO = _M.MAV_SEVERITY_CRITICAL, _M.MAV_SEVERITY_WARNING, _M.MAV_SEVERITY_INFO

CMD_CONDITION_YAW = _M.MAV_CMD_CONDITION_YAW
CMD_NAV_LAND = _M.MAV_CMD_NAV_LAND
CMD_NAV_TAKEOFF = _M.MAV_CMD_NAV_TAKEOFF
CMD_DO_SET_MODE = _M.MAV_CMD_DO_SET_MODE
CMD_ARM_DISARM = _M.MAV_CMD_COMPONENT_ARM_DISARM
CMD_SET_MESSAGE_INTERVAL = _M.MAV_CMD_SET_MESSAGE_INTERVAL
CMD_REQUEST_MESSAGE = _M.MAV_CMD_REQUEST_MESSAGE
CMD_REBOOT = _M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param 2 "force" (common.xml), no enum for it

_M_POS = (_M.POSITION_TARGET_TYPEMASK_X_IGNORE | _M.POSITION_TARGET_TYPEMASK_Y_IGNORE
          | _M.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_M_VEL = (_M.POSITION_TARGET_TYPEMASK_VX_IGNORE | _M.POSITION_TARGET_TYPEMASK_VY_IGNORE
          | _M.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_M_YAW = _M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_M_YAW_RATE = _M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

LANDED_ON_GROUND = _M.MAV_LANDED_STATE_ON_GROUND
LANDED_IN_AIR = _M.MAV_LANDED_STATE_IN_AIR
LANDED_TAKEOFF = _M.MAV_LANDED_STATE_TAKEOFF
LANDED_LANDING = _M.MAV_LANDED_STATE_LANDING
GRAVITY = 9.81
EARTH_RADIUS_M = 6_378_137.0

# The streamed messages, and which REQUEST_DATA_STREAM group turns each on (ArduPilot's
# GCS_MAVLink stream groups; EXTENDED_SYS_STATE is put in EXTRA3 here).
ID_SYS_STATUS = _M.MAVLINK_MSG_ID_SYS_STATUS
ID_SYSTEM_TIME = _M.MAVLINK_MSG_ID_SYSTEM_TIME
ID_ATTITUDE = _M.MAVLINK_MSG_ID_ATTITUDE
ID_LOCAL_POSITION_NED = _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
ID_GLOBAL_POSITION_INT = _M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
ID_HOME_POSITION = _M.MAVLINK_MSG_ID_HOME_POSITION
ID_EXTENDED_SYS_STATE = _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
STREAMED_IDS = (ID_SYS_STATUS, ID_SYSTEM_TIME, ID_ATTITUDE, ID_LOCAL_POSITION_NED, ID_GLOBAL_POSITION_INT,
                ID_HOME_POSITION, ID_EXTENDED_SYS_STATE)
DATA_STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    _M.MAV_DATA_STREAM_EXTENDED_STATUS: (ID_SYS_STATUS, ID_SYSTEM_TIME),
    _M.MAV_DATA_STREAM_POSITION: (ID_LOCAL_POSITION_NED, ID_GLOBAL_POSITION_INT),
    _M.MAV_DATA_STREAM_EXTRA1: (ID_ATTITUDE,),
    _M.MAV_DATA_STREAM_EXTRA3: (ID_EXTENDED_SYS_STATE, ID_HOME_POSITION),
}
DATA_STREAM_GROUPS[_M.MAV_DATA_STREAM_ALL] = tuple(i for g in list(DATA_STREAM_GROUPS.values()) for i in g)

CommandFault = Literal["deny", "ignore"]


class _UdpTransport:
    """pymavlink's own UDP connection."""

    def __init__(self, url: str, system_id: int, component_id: int) -> None:
        self.conn = open_connection(url, source_system=system_id, source_component=component_id)
        self.mav = self.conn.mav
        self.url_for_gcs = url

    def recv(self) -> list[Any]:
        out = []
        for _ in range(1000):
            msg = self.conn.recv_msg()
            if msg is None:
                break
            out.append(msg)
        return out

    def close(self) -> None:
        self.conn.close()

    def drop_peer(self) -> None:
        pass

    def listen(self) -> None:
        pass

    def stop_listening(self) -> None:
        pass


class _TcpServerTransport:
    """A TCP server as ArduPilot SITL's serial0 (``tcpin:HOST:PORT``): one GCS at a time.

    Writes go to the connected GCS (blocking up to 0.5 s, then it is dropped as ArduPilot's
    TCP port does with a client that does not read); with none connected they are discarded.
    """

    def __init__(self, url: str, system_id: int, component_id: int) -> None:
        host, _, port_s = url.removeprefix("tcpin:").rpartition(":")
        try:
            self.addr = (host or "127.0.0.1", int(port_s))
        except ValueError:
            raise ValueError(f"TCP server url must be tcpin:HOST:PORT, got {url!r}") from None
        self.mav = _M.MAVLink(self, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self._parser = _M.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parser.robust_parsing = True
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self.connections = 0
        self.listen()
        self.port = self.addr[1]
        self.url_for_gcs = f"tcp:{self.addr[0]}:{self.port}"

    def listen(self) -> None:
        if self._listener is not None:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(self.addr)
        s.listen(4)
        s.setblocking(False)
        self.addr = s.getsockname()[:2]  # port 0 → the one picked, kept across reboots
        self._listener = s

    def stop_listening(self) -> None:
        """The process is gone: nobody listens, the connected GCS sees the connection closed."""
        self.drop_peer()
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def drop_peer(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            except OSError:
                pass
            self._client = None
            self._parser = _M.MAVLink(None, srcSystem=self.mav.srcSystem, srcComponent=self.mav.srcComponent)
            self._parser.robust_parsing = True

    def write(self, buf: bytes) -> None:  # the MAVLink encoder's file
        c = self._client
        if c is None:
            return
        try:
            c.settimeout(0.5)
            c.sendall(buf)
        except OSError:
            self.drop_peer()

    def recv(self) -> list[Any]:
        if self._listener is not None:
            try:
                conn, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                conn = None
            except OSError:
                conn = None
            if conn is not None:
                self.drop_peer()  # a new GCS replaces the old one
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._client = conn
                self.connections += 1
        c = self._client
        out: list[Any] = []
        if c is None:
            return out
        for _ in range(64):
            try:
                r, _, _ = select.select([c], [], [], 0)
                if not r:
                    break
                data = c.recv(65536)
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                self.drop_peer()
                break
            if not data:
                self.drop_peer()
                break
            msgs = self._parser.parse_buffer(data)
            if msgs:
                out.extend(msgs)
        return out

    def close(self) -> None:
        self.stop_listening()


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
        response: VehicleResponse | None = None,
        velocity_tau_s: float | None = None,
        max_accel_mps2: float | None = None,
        streams: Literal["always", "on_request"] | None = None,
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
        if streams is None:
            streams = "on_request" if autopilot == "ardupilot" else "always"
        if streams not in ("always", "on_request"):
            raise ValueError(f"streams must be 'always' or 'on_request', got {streams!r}")
        if response is None:
            # velocity_tau_s / max_accel_mps2 alone: the plain first-order response.
            if velocity_tau_s is not None or max_accel_mps2 is not None:
                response = first_order(0.25 if velocity_tau_s is None else velocity_tau_s,
                                       4.0 if max_accel_mps2 is None else max_accel_mps2)
            else:
                response = RESPONSES[autopilot]
        elif velocity_tau_s is not None or max_accel_mps2 is not None:
            raise ValueError("give response or velocity_tau_s/max_accel_mps2, not both")
        for name, value in (
            ("rate_hz", rate_hz),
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
        self.response = response
        self.streams = streams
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
        self._conn: Any = None  # the transport (_UdpTransport or _TcpServerTransport)
        self._t0 = time.monotonic()
        self._paused = False
        self._heartbeats_on = True
        self._dead_until: float | None = None  # killed/rebooting: silent, TCP not listening, until then
        self._command_faults: dict[int, CommandFault] = {}
        # Stream intervals [s] per message id; "always" starts with the configured rates.
        self._intervals: dict[int, float] = {}
        self._next_send: dict[int, float] = {}
        self.boots = 1
        # Velocity dead time: (stamp, wanted ENU velocity) history.
        self._v_hist: collections.deque[tuple[float, np.ndarray]] = collections.deque()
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
            "stream_requests": 0,
            "reboots": 0,
            "commands_ignored": 0,
        }
        self._last_gcs_heartbeat_s: float | None = None
        self._ack_target = (0, 0)
        self.ekf_origin: tuple[float, float, float] | None = None  # as set by SET_GPS_GLOBAL_ORIGIN
        self._guided_timed_out = False
        self._statustexts: list[str] = []

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> SimVehicle:
        if self._thread is not None:
            raise RuntimeError("SimVehicle already started")
        if self.url.startswith("tcpin:"):
            self._conn = _TcpServerTransport(self.url, self.system_id, self.component_id)
        else:
            self._conn = _UdpTransport(self.url, self.system_id, self.component_id)
        self._reset_streams()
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

    @property
    def url_for_gcs(self) -> str:
        """Where a GCS connects: ``tcp:HOST:PORT`` for the TCP server (its real port), else ``url``."""
        if self._conn is None:
            raise RuntimeError("SimVehicle not started")
        return self._conn.url_for_gcs

    @property
    def tcp_connections(self) -> int:
        """GCS connections the TCP server accepted so far (0 for UDP)."""
        return getattr(self._conn, "connections", 0)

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

    def set_heartbeats(self, enabled: bool) -> None:
        """Stop (False) or resume sending HEARTBEAT; everything else keeps flowing."""
        self._heartbeats_on = bool(enabled)

    def set_command_fault(self, command: int, fault: CommandFault | None) -> None:
        """Make a MAV_CMD fail: ``"deny"`` answers MAV_RESULT_DENIED, ``"ignore"`` never acknowledges;
        None restores normal handling."""
        if fault not in (None, "deny", "ignore"):
            raise ValueError(f"fault must be 'deny', 'ignore' or None, got {fault!r}")
        with self._lock:
            if fault is None:
                self._command_faults.pop(int(command), None)
            else:
                self._command_faults[int(command)] = fault

    def reboot(self, downtime_s: float = 1.0) -> None:
        """The autopilot restarts: silent for ``downtime_s`` (a TCP port stops listening and the GCS
        connection is closed), then back with a new boot time, disarmed on the ground, in its boot
        mode, every stream request forgotten."""
        if not (math.isfinite(downtime_s) and downtime_s >= 0):
            raise ValueError(f"downtime_s must be finite and >= 0, got {downtime_s}")
        self._go_down(time.monotonic() + downtime_s)

    def kill(self) -> None:
        """The autopilot's process dies (until :meth:`revive`, which boots it afresh)."""
        self._go_down(math.inf)

    def revive(self) -> None:
        with self._lock:
            if self._dead_until is not None:
                self._dead_until = time.monotonic()

    @property
    def alive(self) -> bool:
        return self._dead_until is None

    def _go_down(self, until: float) -> None:
        with self._lock:
            self._dead_until = until
            if self._conn is not None:
                self._conn.stop_listening()

    def _boot(self, now: float) -> None:
        """Power-on state (called with the lock held)."""
        self._t0 = now
        self.boots += 1
        self.counters["reboots"] += 1
        self._p = np.array([self._p[0], self._p[1], self.home_enu[2]])
        self._v = np.zeros(3)
        self._a = np.zeros(3)
        self._v_hist.clear()
        self._yaw_rate = 0.0
        self._armed = False
        self._mode = "AUTO.LOITER" if self.autopilot == "px4" else "STABILIZE"
        self._hold_p = self._p.copy()
        self._hold_yaw = self._yaw
        self._takeoff_z = None
        self._landed_state = LANDED_ON_GROUND
        self._last_vision_s = None
        self._setpoint = None
        self._sp_stream_start_s = None
        self._guided_timed_out = False
        self._reset_streams()
        self.ekf_origin = None
        self._dead_until = None
        if self._conn is not None:
            self._conn.listen()

    def _reset_streams(self) -> None:
        self._intervals = {}
        if self.streams == "always":
            for i in (ID_ATTITUDE, ID_LOCAL_POSITION_NED):
                self._intervals[i] = self.telemetry_period_s
            for i in (ID_SYS_STATUS, ID_SYSTEM_TIME, ID_GLOBAL_POSITION_INT, ID_HOME_POSITION,
                      ID_EXTENDED_SYS_STATE):
                self._intervals[i] = self.status_period_s
        self._next_send = {}

    def _default_interval_s(self, msg_id: int) -> float:
        fast = (ID_ATTITUDE, ID_LOCAL_POSITION_NED)
        return self.telemetry_period_s if msg_id in fast else self.status_period_s

    def _set_interval(self, msg_id: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL: −1 stops, 0 = the default rate, else the interval in µs."""
        if msg_id not in STREAMED_IDS:
            return False
        self.counters["stream_requests"] += 1
        if interval_us < 0:
            self._intervals.pop(msg_id, None)
        else:
            default = self._default_interval_s(msg_id)
            self._intervals[msg_id] = default if interval_us == 0 else interval_us / 1e6
        self._next_send.pop(msg_id, None)
        return True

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
        next_hb = now
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                dead = self._dead_until
                if dead is not None:
                    if now >= dead:
                        with self._lock:
                            self._boot(now)
                        next_hb = now
                    else:
                        self._conn.recv()  # a dead process reads nothing: drop what arrives
                        last = now
                        self._stop.wait(period)
                        continue
                self._drain(now)
                with self._lock:
                    self._step(now, min(now - last, 0.1))
                last = now
                if now >= next_hb:
                    if self._heartbeats_on:
                        self._send_heartbeat()
                    next_hb = max(next_hb + self.heartbeat_period_s, now)
                self._send_streams(now)
            except Exception:
                log.exception("sim vehicle tick failed")
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:
                next_tick = time.monotonic()  # stalled (noisy machine): do not burst to catch up
            elif delay > 0:
                self._stop.wait(delay)

    def _send_streams(self, now: float) -> None:
        due = []
        with self._lock:
            for msg_id, interval in self._intervals.items():
                nxt = self._next_send.get(msg_id, now)
                if now >= nxt:
                    due.append(msg_id)
                    self._next_send[msg_id] = max(nxt + interval, now)
        if due:
            self._send_messages(due, now)

    def _send_messages(self, ids: Sequence[int], now: float) -> None:
        ids = set(ids)
        if ids & {ID_LOCAL_POSITION_NED, ID_ATTITUDE}:
            self._send_telemetry(now, ids)
        if ids & {ID_SYS_STATUS, ID_SYSTEM_TIME, ID_GLOBAL_POSITION_INT, ID_EXTENDED_SYS_STATE}:
            self._send_status(now, ids)
        if ID_HOME_POSITION in ids:
            self._send_home()

    def _send(self, msg: Any) -> None:
        if self._paused or self._conn is None or self._dead_until is not None:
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
        for msg in self._conn.recv():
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
            ack_cmd = CMD_DO_SET_MODE if self.autopilot == "px4" else _M.MAVLINK_MSG_ID_SET_MODE
            self._ack(ack_cmd, self._request_mode(name, now))
        elif t == "REQUEST_DATA_STREAM" and self._for_us(msg):
            # ArduPilot's older stream control: a group at req_message_rate Hz (0 or stop: off).
            for msg_id in DATA_STREAM_GROUPS.get(msg.req_stream_id, ()):
                on = msg.start_stop and msg.req_message_rate > 0
                self._set_interval(msg_id, 1e6 / msg.req_message_rate if on else -1)
        elif t == "SET_GPS_GLOBAL_ORIGIN" and self._for_us(msg):
            # Both autopilots answer with GPS_GLOBAL_ORIGIN once the EKF origin is set.
            self.ekf_origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
            self._send(self._conn.mav.gps_global_origin_encode(msg.latitude, msg.longitude, msg.altitude,
                                                                 int(time.time() * 1e6)))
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
        fault = self._command_faults.get(c)
        if fault == "ignore":
            self.counters["commands_ignored"] += 1
            return
        if fault == "deny":
            return self._refuse(c, DENIED, f"{c}: denied (simulated fault)")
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
            return self._ack(c, ACCEPTED if self._set_interval(int(msg.param1), msg.param2) else DENIED)
        if c == CMD_REBOOT:
            if int(round(msg.param1)) != 1:
                return self._ack(c, UNSUPPORTED)
            if self._armed:
                return self._refuse(c, self._fail, "Reboot denied: armed")
            self._ack(c, ACCEPTED)
            self._go_down(now + 1.0)
            return None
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
        if msg_id == _M.MAVLINK_MSG_ID_HEARTBEAT:
            self._send_heartbeat()
        elif msg_id in STREAMED_IDS:
            self._send_messages([msg_id], now)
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

    def _delayed(self, now: float, v_des: np.ndarray) -> np.ndarray:
        """The wanted velocity as the controller sees it, ``response.delay_s`` late."""
        delay = self.response.delay_s
        if delay <= 0:
            return v_des
        h = self._v_hist
        h.append((now, v_des))
        while len(h) > 1 and h[1][0] <= now - delay:
            h.popleft()
        # The newest wanted velocity at least delay_s old; none yet (just booted): standing still.
        return h[0][1] if h[0][0] <= now - delay else np.zeros(3)

    def _step(self, now: float, dt: float) -> None:
        if dt <= 0:
            return
        v_des, yaw_rate = self._desired(now)
        speed = float(np.linalg.norm(v_des))
        if speed > self.max_speed_mps:
            v_des = v_des * (self.max_speed_mps / speed)
        v_des = self._delayed(now, v_des)
        self._v, self._a = response_step(self._v, self._a, v_des, dt, self.response)
        self._p = self._p + self._v * dt
        self._yaw_rate = float(np.clip(yaw_rate, -self.max_yaw_rate_radps, self.max_yaw_rate_radps))
        self._yaw = float(frames.wrap_angle(self._yaw + self._yaw_rate * dt))
        ground = self.home_enu[2]
        if self._p[2] <= ground:
            self._p[2] = ground
            self._v[2] = max(self._v[2], 0.0)
            if self._landed_state != LANDED_TAKEOFF and v_des[2] <= 0.0:
                self._v[:2] = 0.0  # on the ground only a climb moves it
                self._a = np.zeros(3)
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

    def _send_telemetry(self, now: float, ids: set[int]) -> None:
        with self._lock:
            pos = frames.enu_to_ned(self._p)
            vel = frames.enu_to_ned(self._v)
            roll, pitch = self._tilt_enu()
            rpy_ned = frames.euler_enu_to_ned([roll, pitch, self._yaw])
            yaw_rate_ned = float(frames.yaw_rate_enu_to_ned(self._yaw_rate))
        t = self._time_boot_ms(now)
        mav = self._conn.mav
        if ID_LOCAL_POSITION_NED in ids:
            self._send(mav.local_position_ned_encode(t, *(float(c) for c in pos), *(float(c) for c in vel)))
        if ID_ATTITUDE in ids:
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

    def _send_status(self, now: float, ids: set[int]) -> None:
        with self._lock:
            pct = self._battery_pct
            landed = self._landed_state
            p = self._p.copy()
            v = self._v.copy()
            yaw = self._yaw
        mav = self._conn.mav
        voltage_mv = int(self.battery_cells * (3.3 + 0.9 * pct / 100.0) * 1000)
        current_ca = 1500 if self._armed else 50
        if ID_SYS_STATUS in ids:
            self._send(
                mav.sys_status_encode(0, 0, 0, 200, voltage_mv, current_ca, int(round(pct)), 0, 0, 0, 0, 0, 0)
            )
        if ID_SYSTEM_TIME in ids:
            self._send(mav.system_time_encode(int(time.time() * 1e6), self._time_boot_ms(now)))
        if ID_EXTENDED_SYS_STATE in ids:
            self._send(mav.extended_sys_state_encode(0, landed))
        if ID_GLOBAL_POSITION_INT not in ids:
            return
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


def main(argv: Sequence[str] | None = None) -> int:
    """Run a simulated vehicle as its own process: ``python -m asfm.sim.vehicle --autopilot px4``."""
    import argparse
    import signal

    ap = argparse.ArgumentParser(prog="python -m asfm.sim.vehicle", description=__doc__.split("\n")[0])
    ap.add_argument("--url", default="udpout:127.0.0.1:14540",
                    help="udpout:HOST:PORT / udpin:… (pymavlink), or tcpin:HOST:PORT (serve TCP as SITL)")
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
    ) as sim:
        print(f"simulated {args.autopilot} on {args.url}: connect to {sim.url_for_gcs}", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["SimVehicle", "SimTrueState", "SimSetpoint", "main"]
