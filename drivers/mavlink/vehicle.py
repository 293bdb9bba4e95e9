"""Async-first MAVLink vehicle driver for PX4 and ArduCopter. asfm speaks ENU; this speaks NED.

Threads and the loop: pymavlink reads in its own thread (``link.Link``), which updates a
lock-guarded snapshot of the vehicle and hands acknowledgements and events to the asyncio
loop with ``call_soon_threadsafe``. Sends are a single non-blocking datagram under a lock,
so ``send_velocity`` / ``send_vision_pose`` may be called from the loop directly.

Typical flows (the runtime orders them; the driver does not guess):

- PX4: ``arm()`` → ``takeoff(h)`` (AUTO.TAKEOFF, then AUTO.LOITER) → stream
  ``send_velocity`` at ≥ 20 Hz for > 1 s → ``start_guided()`` (OFFBOARD) → … → ``land()``.
  PX4 leaves OFFBOARD (failsafe) when the stream stops for COM_OF_LOSS_T (1 s).
- ArduCopter: ``start_guided()`` (GUIDED; it needs a position estimate) → ``arm()`` →
  ``takeoff(h)`` → ``send_velocity`` at ≥ 1 Hz (it stops after GUID_TIMEOUT, 3 s) → ``land()``.
  ``takeoff`` switches to GUIDED itself when needed.
- Both need the vision pose (``send_vision_pose`` at 30–50 Hz) before arming.
- Real autopilots may need ``request_streams()`` for LOCAL_POSITION_NED and friends.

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

from asfm.schemas.messages import VehicleState

from . import frames
from .dialect import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_MODE_FLAG_SAFETY_ARMED, Dialect, detect
from .link import Link, mavutil

log = logging.getLogger(__name__)

# SET_POSITION_TARGET_LOCAL_NED type_mask: set bits are *ignored* fields.
TYPE_MASK_VELOCITY = 3527  # vx, vy, vz used
TYPE_MASK_VELOCITY_YAW = 2503  # + yaw
TYPE_MASK_VELOCITY_YAW_RATE = 1479  # + yaw rate
MAV_FRAME_LOCAL_NED = 1

MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
FORCE_ARM_MAGIC = 21196.0

MSG_ID_HOME_POSITION = 242
STREAMED_MESSAGES = {  # id: name, for request_streams
    1: "SYS_STATUS",
    30: "ATTITUDE",
    32: "LOCAL_POSITION_NED",
    33: "GLOBAL_POSITION_INT",
    242: "HOME_POSITION",
    245: "EXTENDED_SYS_STATE",
}

_LANDED_STATES: dict[int, Literal["unknown", "on_ground", "in_air", "takeoff", "landing"]] = {
    0: "unknown",
    1: "on_ground",
    2: "in_air",
    3: "takeoff",
    4: "landing",
}

EventKind = Literal["connected", "link_lost", "link_restored", "mode_changed", "armed_changed", "statustext"]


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
        stream_rate_hz: float | None = None,
    ) -> None:
        if command_timeout_s <= 0:
            raise ValueError(f"command_timeout_s must be > 0, got {command_timeout_s}")
        if command_retries < 0:
            raise ValueError(f"command_retries must be >= 0, got {command_retries}")
        if vision_rate_hz is not None and vision_rate_hz <= 0:
            raise ValueError(f"vision_rate_hz must be > 0 or None, got {vision_rate_hz}")
        if stream_rate_hz is not None and not stream_rate_hz > 0:
            raise ValueError(f"stream_rate_hz must be > 0 or None, got {stream_rate_hz}")
        self.stream_rate_hz = stream_rate_hz
        self._stream_task: asyncio.Task[dict[str, str]] | None = None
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
        )
        self._t0 = time.monotonic()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._connected_event: asyncio.Event | None = None
        self._cmd_lock: asyncio.Lock | None = None
        self._acks: dict[int, asyncio.Queue[tuple[int, int]]] = {}
        self._callbacks: list[Callable[[VehicleEvent], Any]] = []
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
        ):
            self._counters[k] = 0

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Open the link and start its threads (opening runs in a worker thread)."""
        self._loop = asyncio.get_running_loop()
        self._connected_event = asyncio.Event()
        self._cmd_lock = asyncio.Lock()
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

    def state(self) -> VehicleState:
        """The vehicle as last reported, in ENU (position from LOCAL_POSITION_NED)."""
        now = time.monotonic()
        self._state_seq += 1
        last_hb = self._link.last_heartbeat_s
        p, v, att = self._position_ned, self._velocity_ned, self._attitude_ned
        return VehicleState(
            seq=self._state_seq,
            stamp_s=now,
            connected=self.connected,
            autopilot=self.autopilot,  # type: ignore[arg-type]
            mode=self._mode,
            armed=self._armed,
            landed_state=self._landed_state,
            guided=self.guided,
            position=None if p is None else tuple(frames.ned_to_enu(p).tolist()),
            velocity=None if v is None else tuple(frames.ned_to_enu(v).tolist()),
            attitude_rpy=None if att is None else tuple(frames.euler_ned_to_enu(att).tolist()),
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
            yaw, mask = float(frames.yaw_enu_to_ned(yaw_rad)), TYPE_MASK_VELOCITY_YAW
        elif yaw_rate_radps is not None:
            if not math.isfinite(yaw_rate_radps):
                raise ValueError(f"yaw_rate_radps must be finite, got {yaw_rate_radps}")
            yaw_rate, mask = float(frames.yaw_rate_enu_to_ned(yaw_rate_radps)), TYPE_MASK_VELOCITY_YAW_RATE
        if self._link.target_system is None or self._link._conn is None:
            self._counters["setpoints_dropped_not_connected"] += 1
            return None
        vn, ve, vd = (float(c) for c in frames.enu_to_ned((e, n, u)))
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
        if self._link.target_system is None or self._link._conn is None:
            return False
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
        out: dict[str, str] = {}
        for msg_id, name in STREAMED_MESSAGES.items():
            try:
                await self.command_long(
                    MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / rate_hz), retries=0
                )
                out[name] = "accepted"
            except CommandError as e:
                out[name] = e.result
        return out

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
            if self.stream_rate_hz is not None and self._stream_task is None:
                self._stream_task = asyncio.ensure_future(self.request_streams(self.stream_rate_hz))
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
        self._post(VehicleEvent(kind, time.monotonic(), autopilot=self.autopilot, mode=self._mode))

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
        self._position_ned = (msg.x, msg.y, msg.z)
        self._velocity_ned = (msg.vx, msg.vy, msg.vz)

    def _on_attitude(self, msg: Any) -> None:
        self._attitude_ned = (msg.roll, msg.pitch, msg.yaw)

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
    }


__all__ = [
    "CommandError",
    "Vehicle",
    "VehicleEvent",
    "TYPE_MASK_VELOCITY",
    "TYPE_MASK_VELOCITY_YAW",
    "TYPE_MASK_VELOCITY_YAW_RATE",
    "command_name",
    "result_name",
]
