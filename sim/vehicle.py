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
  > ``offboard_stream_min_s``; leaves OFFBOARD when they stop for COM_OF_LOSS_T
  (``offboard_loss_timeout_s``) into COM_OBL_RC_ACT's mode (default: Hold, AUTO.LOITER, as without
  RC; 4: AUTO.LAND). ArduCopter: flies the last velocity setpoint for GUID_TIMEOUT
  (``guided_timeout_s``) after it, then stops; with FS_GCS_ENABLE set, our heartbeat lost for
  FS_GCS_TIMEOUT while armed → its action (5 LAND, 7 BRAKE, …).
- Parameters: PARAM_REQUEST_READ / PARAM_SET (echoed) / PARAM_REQUEST_LIST for the ones those rules
  read, with the real autopilots' defaults and types (``params`` overrides them at power-on; they
  survive reboots); an unknown name is not answered. ArduPilot casts integers into the float
  field, PX4 copies their bytes.
- Velocity response: :mod:`asfm.daemon.model.response` (the one model the sweep's vehicle and
  the controller's anticipation use too), the wanted velocity reaching it ``delay_s`` late on
  this vehicle's own clock; in the air, a random horizontal acceleration of the autopilot's fitted
  size (``disturbance``, :class:`asfm.sim.vehicle_flight.Disturbance`). Without a ``response``
  given, the autopilot's preset with the vehicle's own dead time
  (:data:`asfm.sim.vehicle_flight.DEAD_TIMES_S`) and its disturbance; with one, that response and
  no disturbance. Ground contact; auto-disarm after landing.
- LOCAL_POSITION_NED and ATTITUDE at ``telemetry_rate_hz``; SYS_STATUS (draining battery),
  EXTENDED_SYS_STATE, GLOBAL_POSITION_INT, HOME_POSITION, SYSTEM_TIME at ``status_rate_hz``.

The local frame is the mocap frame: LOCAL_POSITION_NED is ``enu_to_ned(true position)``, and
HOME_POSITION the home's, both ``home_offset_z_m`` higher (0 by default): the height an estimator
that drifts (PX4 in SITL) puts the ground at. Vision poses and position setpoints are taken in the
true frame.
Test hooks: ``pilot_set_mode`` (a pilot's mode switch), ``pause_link`` / ``resume_link``,
``set_heartbeats`` (heartbeats lost and back), ``set_command_fault`` (a command denied or never
acknowledged), ``reboot`` (link drops, the vehicle comes back disarmed on the ground with a new
boot time), ``kill`` / ``revive`` (the process dies: a TCP port stops listening),
``set_battery_pct``, ``set_own_position_estimate``, ``set_param_readonly`` (a PARAM_SET that does not
take), ``param``; ``true_state`` for the mocap feed.

This module holds :class:`SimVehicle` (settings, state, lifecycle, test hooks, its thread),
:class:`SimTrueState` and the ``python -m asfm.sim.vehicle`` entry point; the rest is in:

- :mod:`asfm.sim.vehicle_transport`: the UDP link and the SITL-like TCP server;
- :mod:`asfm.sim.vehicle_mavlink`: the MAVLink side (streams, received messages, commands and
  modes with each autopilot's rules, telemetry), :class:`SimSetpoint`;
- :mod:`asfm.sim.vehicle_flight`: the flight model (wanted velocity per mode, dead time,
  response model, ground contact, battery).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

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
from asfm.schemas import defaults

from .vehicle_flight import DEAD_TIMES_S, DISTURBANCES, NO_DISTURBANCE, Disturbance, FlightModel
from .vehicle_mavlink import (  # noqa: F401  (LANDED_* re-exported: tests set the landed state)
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    CommandFault,
    MavlinkSide,
    SimSetpoint,
)
from .vehicle_transport import TcpServerTransport, UdpTransport

log = logging.getLogger(__name__)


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


class SimVehicle(MavlinkSide, FlightModel):
    """A PX4-like or ArduCopter-like MAVLink vehicle in its own thread."""

    def __init__(
        self,
        url: str = defaults.SIM_MAVLINK_URL,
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
        disturbance: Disturbance | None = None,
        seed: int = 0,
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
        home_offset_z_m: float = 0.0,
        px4_text_lag_s: float = 0.1,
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
        params: dict[str, float] | None = None,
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
                # the autopilot as a whole, as hard as the real one: its own dead time (the
                # preset's less what the measurement path adds) and its fitted disturbance
                response = dataclasses.replace(RESPONSES[autopilot], delay_s=DEAD_TIMES_S[autopilot])
                disturbance = DISTURBANCES[autopilot] if disturbance is None else disturbance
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
        self.disturbance = NO_DISTURBANCE if disturbance is None else disturbance
        self._rng = np.random.default_rng(seed)  # the disturbance's: the same flight for a seed
        self._w = np.zeros(2)  # the disturbance's acceleration now [m/s²]
        self.streams = streams
        self.max_speed_mps = float(max_speed_mps)
        self.max_yaw_rate_radps = float(max_yaw_rate_radps)
        self.position_gain_per_s = float(position_gain_per_s)
        self.yaw_gain_per_s = float(yaw_gain_per_s)
        self.takeoff_speed_mps = float(takeoff_speed_mps)
        self.land_speed_mps = float(land_speed_mps)
        self.default_takeoff_height_m = float(default_takeoff_height_m)
        # The height the vehicle's local frame puts the ground (its home) at: PX4 v1.15.2's in SITL
        # drifted between −1.36 and +0.13 m. NAV_TAKEOFF still climbs its height above home.
        self.home_offset_z_m = float(home_offset_z_m)
        if not math.isfinite(self.home_offset_z_m):
            raise ValueError(f"home_offset_z_m must be finite, got {home_offset_z_m}")
        # How long after a refused arming's COMMAND_ACK the PX4 sim's texts about it go out [s].
        self.px4_text_lag_s = float(px4_text_lag_s)
        self.heartbeat_period_s = 1.0 / heartbeat_rate_hz
        self.telemetry_period_s = 1.0 / telemetry_rate_hz
        self.status_period_s = 1.0 / status_rate_hz
        self.offboard_stream_min_s = float(offboard_stream_min_s)
        self.offboard_stream_max_gap_s = 1.0 / offboard_stream_min_rate_hz
        self.battery_drain_pct_per_s = float(battery_drain_pct_per_s)
        self.battery_cells = int(battery_cells)

        # Re-entrant: message handlers run under it and some answer with telemetry that takes it too.
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: UdpTransport | TcpServerTransport | None = None  # the transport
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
        self._v_int: np.ndarray | None = None  # the velocity loop's integral (response_step)
        self._ff_enu: np.ndarray | None = None  # the followed setpoint's acceleration feed-forward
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
        # GUID_TIMEOUT / COM_OF_LOSS_T live in the parameter table (guided_timeout_s and
        # offboard_loss_timeout_s read it), as do the GCS failsafe's.
        self._init_params(float(guided_timeout_s), float(offboard_loss_timeout_s), params)
        self._ack_target = (0, 0)
        self.ekf_origin: tuple[float, float, float] | None = None  # as set by SET_GPS_GLOBAL_ORIGIN
        self._guided_timed_out = False
        self._statustexts: list[str] = []
        self._text_id = 0  # the last chunked STATUSTEXT's id
        self._pending_texts: list[tuple[float, int, str]] = []  # (due, severity, text)
        self._mode_after_disarm = self._mode  # PX4: the user's last mode that allows arming

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> SimVehicle:
        if self._thread is not None:
            raise RuntimeError("SimVehicle already started")
        if self.url.startswith("tcpin:"):
            self._conn = TcpServerTransport(self.url, self.system_id, self.component_id)
        else:
            self._conn = UdpTransport(self.url, self.system_id, self.component_id)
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
            self._user_chose_mode(mode.upper())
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
        self._v_int = None
        self._v_hist.clear()
        self._yaw_rate = 0.0
        self._armed = False
        self._mode = "AUTO.LOITER" if self.autopilot == "px4" else "STABILIZE"
        self._mode_after_disarm = self._mode
        self._pending_texts = []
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
                    self._own_failsafes(now)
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



def main(argv: Sequence[str] | None = None) -> int:
    """Run a simulated vehicle as its own process: ``python -m asfm.sim.vehicle --autopilot px4``."""
    import argparse
    import signal

    ap = argparse.ArgumentParser(prog="python -m asfm.sim.vehicle", description=__doc__.split("\n")[0])
    ap.add_argument("--url", default=defaults.SIM_MAVLINK_URL,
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
        while not stop.wait(0.2):  # timed: SIGTERM may land on another thread (see cli.common)
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["SimVehicle", "SimTrueState", "SimSetpoint", "main"]
