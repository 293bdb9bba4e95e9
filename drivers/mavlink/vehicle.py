"""Async-first MAVLink vehicle driver for PX4 and ArduCopter. asfm speaks ENU; this speaks NED.

:class:`Vehicle` is one link with one part per concern, as MAVSDK has one plugin each:

- ``vehicle.telemetry`` (:mod:`.telemetry`): the typed state snapshot (:meth:`Vehicle.state`),
  the vehicle's own pose, typed events (:class:`VehicleEvent`, :class:`EventKind`), streams;
- ``vehicle.action`` (:mod:`.action`): arm, disarm, take-off, land, hold, set_mode;
- ``vehicle.offboard`` (:mod:`.offboard`): velocity setpoints and the guided mode, with PX4's
  stream-before-OFFBOARD rule as its own precondition;
- ``vehicle.mocap`` (:mod:`.mocap`): the drone's mocap pose to the estimator, EKF origin, TIMESYNC;
- ``vehicle.params`` (:mod:`.params`): read and set named parameters (PARAM_REQUEST_READ / PARAM_SET
  → PARAM_VALUE, typed, checked back); ``vehicle.failsafe`` reads the parameters that decide the
  autopilot's own link-loss failsafe at every (re)connection and reboot, and with
  :attr:`FailsafePolicy.enforce` sets them and checks them back (:meth:`Vehicle.failsafe_status`);
- under them ``command`` (COMMAND_LONG + ACK), ``link`` (threads), ``dialect`` (PX4/ArduCopter).

The methods of the parts are also the Vehicle's own (``vehicle.arm()``, ``vehicle.send_velocity``).

Threads and the loop: pymavlink reads in its own thread (``link.Link``), which updates the
snapshot and hands acknowledgements and events to the asyncio loop with
``call_soon_threadsafe``. Sends never block (a non-blocking datagram, or a bounded queue to
the link's writer thread; dropped and counted when the link is down), so ``send_velocity`` /
``send_vision_pose`` may be called from the loop directly. The link reconnects by itself; on
(re)connection and reboot the streams are requested again (``stream_rate_hz``), the EKF origin
re-sent (``ekf_origin``), the setpoint count for PX4's rule restarts and the failsafe parameters
are read (and enforced) again.

Typical flows (the runtime orders them; the driver does not guess):

- PX4: ``action.prepare_takeoff()`` (AUTO.LOITER: after a landing PX4 is back in OFFBOARD, where
  it will not arm without a live stream) → ``arm()`` → ``takeoff(h)`` (AUTO.TAKEOFF, then
  AUTO.LOITER) → stream ``send_velocity``
  → ``start_guided()`` (OFFBOARD once the stream qualifies; it waits for that) → … → ``land()``.
  PX4 leaves OFFBOARD (failsafe) when the stream stops for COM_OF_LOSS_T (1 s).
- ArduCopter: ``start_guided()`` or ``action.prepare_takeoff()`` (GUIDED; it needs a position
  estimate) → ``arm()`` →
  ``takeoff(h)`` → ``send_velocity`` at ≥ 1 Hz (it stops after GUID_TIMEOUT, 3 s) → ``land()``.
  ``takeoff`` switches to GUIDED itself when needed.
- Both need the vision pose (``send_vision_pose`` at 30–50 Hz) before arming.
- ArduPilot sends LOCAL_POSITION_NED and friends only when asked: ``stream_rate_hz``.
- The vehicle's own pose (GPS, its VIO, SITL) in the site's ENU frame: :meth:`Vehicle.pose_enu`
  and :meth:`Vehicle.on_pose`, through the configured :class:`LocalFrame` alignment.

If the vehicle leaves OFFBOARD/GUIDED without our asking (a pilot's mode switch or an
autopilot failsafe), an ``EventKind.MODE_CHANGED`` event with ``pilot_takeover=True`` is emitted:
the caller must stop commanding until asked again.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Sequence
from typing import Any

from asfm.schemas.messages import VehicleFailsafe, VehicleState

from .action import FORCE_ARM_MAGIC, Action
from .command import Commands
from .core import Core
from .dialect import Dialect, detect
from .events import CommandError, EventKind, VehicleEvent, command_name, result_name
from .link import Link, mavutil
from .local_frame import LocalFrame, VehiclePose
from .mocap import Mocap, VisionMessage
from .offboard import (
    OFFBOARD_START_EXTRA_S,
    OFFBOARD_STREAM_MARGIN_S,
    TYPE_MASK_VELOCITY,
    TYPE_MASK_VELOCITY_YAW,
    TYPE_MASK_VELOCITY_YAW_RATE,
    Offboard,
)
from .params import FailsafeCheck, FailsafePolicy, ParamError, Params, ParamValue
from .telemetry import FALLBACK_DATA_STREAMS, STREAMED_MESSAGES, LandedState, Telemetry

log = logging.getLogger(__name__)

_M = mavutil.mavlink
GCS_SYSTEM_ID = 255  # MAVLink's convention for a ground station's system id
DEFAULT_STREAM_RATE_HZ = 20.0  # telemetry streams asked on every (re)connection [Hz]


class Vehicle:
    """One MAVLink vehicle (PX4 or ArduCopter), detected from its HEARTBEAT."""

    def __init__(
        self,
        url: str,
        *,
        source_system: int = GCS_SYSTEM_ID,
        source_component: int = _M.MAV_COMP_ID_MISSIONPLANNER,
        target_system: int | None = None,
        heartbeat_timeout_s: float = 3.0,
        command_timeout_s: float = 1.0,
        command_retries: int = 3,
        stream_silence_s: float = 0.0,
        gcs_heartbeat_rate_hz: float = 1.0,
        vision_rate_hz: float | None = 50.0,
        vision_message: VisionMessage = "vision_position_estimate",
        statustext_keep: int = 10,
        event_queue_size: int = 1024,
        stream_rate_hz: float | None = DEFAULT_STREAM_RATE_HZ,
        pose_rate_hz: float | None = None,
        local_frame: LocalFrame | None = None,
        ekf_origin: tuple[float, float, float] | None = None,
        reconnect_min_s: float = 0.5,
        reconnect_max_s: float = 2.0,
        offboard_stream_margin_s: float = OFFBOARD_STREAM_MARGIN_S,
        offboard_start_extra_s: float = OFFBOARD_START_EXTRA_S,
        failsafe: FailsafePolicy | None = None,
    ) -> None:
        """``stream_rate_hz``: SET_MESSAGE_INTERVAL for :data:`STREAMED_MESSAGES` on every
        (re)connection and reboot (None: never ask); ``pose_rate_hz`` the rate asked for
        LOCAL_POSITION_NED and ATTITUDE (default ``stream_rate_hz``; 50 when the drone's pose comes
        from the vehicle). ``local_frame``: the vehicle's local frame in the site's ENU (identity by
        default; fixed for the driver's life). ``ekf_origin``: (latitude deg, longitude deg,
        altitude m AMSL) sent as SET_GPS_GLOBAL_ORIGIN on every (re)connection, so an EKF fed
        only vision poses has an origin (ArduPilot needs one to use them). ``reconnect_*``:
        back-off of the link's reconnection. ``stream_silence_s`` [s]: a streaming vehicle silent
        this long is lost before the heartbeat time-out (:class:`~.link.Link`; 0: heartbeats only).
        ``offboard_stream_margin_s`` [s]: setpoints stream this much longer than PX4's own window
        before OFFBOARD is asked; ``offboard_start_extra_s``
        [s]: how much longer than that :meth:`start_guided` waits for the stream (:mod:`.offboard`).
        ``failsafe``: what to make of the autopilot's link-loss failsafe parameters (default: read
        and report them only); parameter reads and sets use the command time-out and retries."""
        self.url = url
        self.local_frame = local_frame or LocalFrame()
        self._link = Link(
            url,
            on_message=self._on_message,
            on_link_state=self._on_link_state,
            source_system=source_system,
            source_component=source_component,
            heartbeat_timeout_s=heartbeat_timeout_s,
            stream_silence_s=stream_silence_s,
            gcs_heartbeat_rate_hz=gcs_heartbeat_rate_hz,
            target_system=target_system,
            reconnect_min_s=reconnect_min_s,
            reconnect_max_s=reconnect_max_s,
        )
        self._core = core = Core(self._link, url)
        self.mocap = Mocap(core, local_frame=self.local_frame, vision_rate_hz=vision_rate_hz,
                           vision_message=vision_message, ekf_origin=ekf_origin)
        self._commands = Commands(core, timeout_s=command_timeout_s, retries=command_retries,
                                  refusal_reason=lambda t, c, w: self.telemetry.refusal_reason(t, c, w))
        self.telemetry = Telemetry(core, self._commands, local_frame=self.local_frame,
                                   stream_rate_hz=stream_rate_hz, pose_rate_hz=pose_rate_hz,
                                   statustext_keep=statustext_keep, event_queue_size=event_queue_size,
                                   on_renew=self._renew)
        self.action = Action(core, self._commands, self.telemetry)
        self.offboard = Offboard(core, self.telemetry, self.action, local_frame=self.local_frame,
                                 stream_margin_s=offboard_stream_margin_s,
                                 start_extra_s=offboard_start_extra_s)
        self.params = Params(core, self.telemetry, timeout_s=command_timeout_s, retries=command_retries)
        self.failsafe = FailsafeCheck(self.params, self.telemetry, failsafe)
        self._handlers: dict[str, Callable[[Any], None]] = {
            **self.telemetry.handlers, **self._commands.handlers, **self.mocap.handlers,
            **self.params.handlers}
        self.events: asyncio.Queue[VehicleEvent] = self.telemetry.events

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Open the link and start its threads (opening runs in a worker thread)."""
        self._core.bind(asyncio.get_running_loop())
        self.telemetry.start()
        self._commands.start()
        self.params.start()
        self.failsafe.start()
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
        try:
            await self.telemetry.wait_connected(timeout_s)
        except TimeoutError:
            raise TimeoutError(
                f"no autopilot HEARTBEAT on {self.url} within {timeout_s:.1f} s "
                "(wrong url/port, or the vehicle is not PX4/ArduPilot)"
            ) from None
        if self.telemetry.dialect is None:
            raise ConnectionError(
                f"vehicle on {self.url} reports autopilot id {self._link.autopilot_id}: neither PX4 "
                f"({_M.MAV_AUTOPILOT_PX4}) nor ArduPilot ({_M.MAV_AUTOPILOT_ARDUPILOTMEGA})"
            )
        return self.autopilot

    async def close(self) -> None:
        await self.failsafe.close()
        await self.telemetry.close()
        await asyncio.to_thread(self._link.close)

    async def __aenter__(self) -> Vehicle:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ state (telemetry)

    @property
    def autopilot(self) -> str:
        return self.telemetry.autopilot

    @property
    def dialect(self) -> Dialect | None:
        return self.telemetry.dialect

    @property
    def connected(self) -> bool:
        return self.telemetry.connected

    @property
    def mode(self) -> str:
        return self.telemetry.mode

    @property
    def guided(self) -> bool:
        return self.telemetry.guided

    @property
    def stream_rate_hz(self) -> float | None:
        return self.telemetry.stream_rate_hz

    @property
    def pose_rate_hz(self) -> float | None:
        return self.telemetry.pose_rate_hz

    @property
    def counters(self) -> dict[str, int]:
        """Driver and link counters (a copy), for telemetry."""
        out = dict(self._core.counters)
        out.update(self._link.counters)
        return out

    def state(self) -> VehicleState:
        """The vehicle as last reported, in the site's ENU: the one typed snapshot (cheap: the
        reader thread converts on receipt), for the control tick and for telemetry alike."""
        return self.telemetry.state()

    @property
    def last_heard_s(self) -> float | None:
        """Monotonic time of the vehicle's last message of any kind (None: never)."""
        return self.telemetry.last_heard_s

    def pose_enu(self) -> VehiclePose | None:
        return self.telemetry.pose_enu()

    def on_event(self, fn: Callable[[VehicleEvent], Any]) -> Callable[[], None]:
        return self.telemetry.on_event(fn)

    def on_pose(self, fn: Callable[[VehiclePose], Any]) -> Callable[[], None]:
        return self.telemetry.on_pose(fn)

    async def request_streams(self, rate_hz: float = 10.0) -> dict[str, str]:
        return await self.telemetry.request_streams(rate_hz)

    async def request_message(self, message_id: int) -> None:
        await self.telemetry.request_message(message_id)

    def set_gcs_healthy(self, healthy: bool) -> None:
        """Send the 1 Hz GCS HEARTBEAT only while ``healthy`` (the vehicle's GCS failsafe sees us go)."""
        self._link.gcs_healthy = bool(healthy)

    # ------------------------------------------------------------------ commands (action)

    @property
    def command_timeout_s(self) -> float:
        return self._commands.timeout_s

    @property
    def command_retries(self) -> int:
        return self._commands.retries

    async def command_long(
        self, command: int, params: Sequence[float] = (), *, timeout_s: float | None = None,
        retries: int | None = None,
    ) -> int:
        return await self._commands.command_long(command, params, timeout_s=timeout_s, retries=retries)

    async def arm(self, *, force: bool = False) -> None:
        await self.action.arm(force=force)

    async def disarm(self, *, force: bool = False) -> None:
        await self.action.disarm(force=force)

    async def set_mode(self, mode: str) -> None:
        await self.action.set_mode(mode)

    async def hold(self) -> None:
        await self.action.hold()

    async def takeoff(self, height_m: float) -> None:
        await self.action.takeoff(height_m)

    async def land(self) -> None:
        await self.action.land()

    # ------------------------------------------------------------------ setpoints (offboard)

    def send_velocity(
        self,
        velocity_enu: Sequence[float],
        yaw_rad: float | None = None,
        yaw_rate_radps: float | None = None,
        accel_enu: Sequence[float] | None = None,
    ) -> float | None:
        return self.offboard.send_velocity(velocity_enu, yaw_rad, yaw_rate_radps, accel_enu)

    @property
    def last_setpoint_handoff_s(self) -> float | None:
        return self.offboard.last_setpoint_handoff_s

    @property
    def can_start_guided(self) -> bool:
        """:meth:`start_guided` would ask now: the autopilot's precondition is met (PX4: this
        driver's setpoint stream is long enough; ArduCopter: always, once connected)."""
        return self.offboard.ready

    async def start_guided(self, *, wait_s: float | None = None) -> None:
        """Enter the mode that follows our setpoints (PX4 OFFBOARD, ArduCopter GUIDED): see
        :meth:`Offboard.start` (PX4 waits for the setpoint stream to satisfy its rule)."""
        await self.offboard.start(wait_s=wait_s)

    # ------------------------------------------------------------------ parameters (params)

    async def get_param(self, name: str) -> ParamValue:
        return await self.params.get(name)

    async def set_param(self, name: str, value: float) -> ParamValue:
        return await self.params.set(name, value)

    def failsafe_status(self) -> VehicleFailsafe:
        """The autopilot's own link-loss failsafe as last read (and enforced): :mod:`.params`."""
        return self.failsafe.status

    def failsafe_refusal(self) -> str:
        """Why a take-off must wait for the failsafe parameters ("" when it need not): with
        ``FailsafePolicy.enforce``, one that does not hold, or the check not done yet."""
        return self.failsafe.refusal()

    # ------------------------------------------------------------------ mocap

    @property
    def vision_message(self) -> VisionMessage:
        return self.mocap.vision_message

    @property
    def ekf_origin(self) -> tuple[float, float, float] | None:
        return self.mocap.ekf_origin

    @property
    def ekf_origin_confirmed(self) -> bool:
        return self.mocap.ekf_origin_confirmed

    def send_vision_pose(
        self, position_enu: Sequence[float], quaternion_xyzw_enu: Sequence[float], stamp_s: float, *,
        reset_counter: int = 0,
    ) -> bool:
        return self.mocap.send_vision_pose(position_enu, quaternion_xyzw_enu, stamp_s,
                                           reset_counter=reset_counter)

    def send_ekf_origin(self) -> bool:
        return self.mocap.send_ekf_origin()

    # ------------------------------------------------------------------ wiring

    def _renew(self, why: str) -> None:
        """On the loop, after a (re)connection, a reboot or silent streams: the EKF origin and the
        streams again; the autopilot's count of our setpoints starts over."""
        self.mocap.renew()
        self.offboard.reset()
        self.telemetry.renew_streams(why)
        if why != "streams silent":  # a new connection or boot; silent streams alone change no parameter
            self.failsafe.renew(why)

    def _on_link_state(self, state: str) -> None:
        if state == "lost":
            self.mocap.forget()
            self.offboard.reset()
            self._core.call_soon(self.failsafe.forget)
        self.telemetry.on_link_state(state)

    def _on_message(self, msg: Any) -> None:
        if msg.get_srcSystem() != self._link.target_system:
            return
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(msg)


__all__ = [
    "CommandError",
    "Dialect",
    "EventKind",
    "FALLBACK_DATA_STREAMS",
    "FORCE_ARM_MAGIC",
    "FailsafePolicy",
    "LandedState",
    "LocalFrame",
    "ParamError",
    "ParamValue",
    "STREAMED_MESSAGES",
    "TYPE_MASK_VELOCITY",
    "TYPE_MASK_VELOCITY_YAW",
    "TYPE_MASK_VELOCITY_YAW_RATE",
    "Vehicle",
    "VehicleEvent",
    "VehiclePose",
    "command_name",
    "detect",
    "result_name",
]
