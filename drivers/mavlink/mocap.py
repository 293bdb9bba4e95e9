"""Mocap: the drone's external pose to the autopilot's estimator, its EKF origin, and TIMESYNC.

VISION_POSITION_ESTIMATE (roll/pitch/yaw) or ODOMETRY with MAV_ESTIMATOR_TYPE_VISION, in NED/FRD
through the :class:`LocalFrame`; SET_GPS_GLOBAL_ORIGIN so an EKF fed only vision poses has an
origin (ArduPilot needs one to use them); TIMESYNC answers so PX4 can translate the vision stamps
into its clock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

from . import frames
from .core import Core
from .link import mavutil
from .local_frame import LocalFrame, finite3

_M = mavutil.mavlink
VisionMessage = Literal["vision_position_estimate", "odometry"]
# The rate limit lets a call through this fraction of a period early (a jittery caller at the
# rate is not thinned out).
_RATE_SLACK = 0.9


class Mocap:
    """Forwarding of the drone's mocap pose; the EKF origin; TIMESYNC replies."""

    def __init__(
        self,
        core: Core,
        *,
        local_frame: LocalFrame,
        vision_rate_hz: float | None,
        vision_message: VisionMessage,
        ekf_origin: tuple[float, float, float] | None,
    ) -> None:
        if vision_rate_hz is not None and vision_rate_hz <= 0:
            raise ValueError(f"vision_rate_hz must be > 0 or None, got {vision_rate_hz}")
        if vision_message not in ("vision_position_estimate", "odometry"):
            raise ValueError(
                f"vision_message must be 'vision_position_estimate' or 'odometry', got {vision_message!r}"
            )
        if ekf_origin is not None:
            lat, lon, alt = finite3(ekf_origin, "ekf_origin")
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                raise ValueError(f"ekf_origin latitude/longitude out of range: {ekf_origin}")
            ekf_origin = (lat, lon, alt)
        self.core = core
        self.local_frame = local_frame
        self.vision_message = vision_message
        self.ekf_origin = ekf_origin
        self.ekf_origin_confirmed = False  # GPS_GLOBAL_ORIGIN heard since the last (re)connection
        self._vision_min_interval_s = 0.0 if vision_rate_hz is None else _RATE_SLACK / vision_rate_hz
        self._last_vision_s = -math.inf
        core.declare(("vision_sent", "vision_rate_limited", "vision_send_errors", "ekf_origin_sent"))

    def send_vision_pose(
        self,
        position_enu: Sequence[float],
        quaternion_xyzw_enu: Sequence[float],
        stamp_s: float,
        *,
        reset_counter: int = 0,
    ) -> bool:
        """Forward the drone's mocap pose to the autopilot's estimator, converted to NED/FRD.

        ``stamp_s`` is the capture time (time.monotonic(), answered to PX4's TIMESYNC so it can
        translate it). Calls faster than ``vision_rate_hz`` are dropped (counted). Returns True
        if a message was sent.
        """
        pos = finite3(position_enu, "position_enu")
        now = time.monotonic()
        counters = self.core.counters
        if now - self._last_vision_s < self._vision_min_interval_s:
            counters["vision_rate_limited"] += 1
            return False
        if not self.core.can_send:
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
        mav = self.core.link.mav
        if self.vision_message == "odometry":
            nan = math.nan
            msg = mav.odometry_encode(
                usec,
                _M.MAV_FRAME_LOCAL_FRD,
                _M.MAV_FRAME_BODY_FRD,
                x, y, z,
                [float(c) for c in frames.quat_xyzw_to_wxyz(q_ned)],
                nan, nan, nan, nan, nan, nan,
                cov, cov,
                reset_counter,
                _M.MAV_ESTIMATOR_TYPE_VISION,
                0,
            )  # fmt: skip
        else:
            roll, pitch, yaw = (float(c) for c in frames.quat_to_euler(q_ned))
            msg = mav.vision_position_estimate_encode(usec, x, y, z, roll, pitch, yaw, cov, reset_counter)
        if self.core.link.send(msg) is None:
            counters["vision_send_errors"] += 1
            return False
        self._last_vision_s = now
        counters["vision_sent"] += 1
        return True

    def send_ekf_origin(self) -> bool:
        """SET_GPS_GLOBAL_ORIGIN with ``ekf_origin`` (no acknowledgement in MAVLink: the autopilot
        answers GPS_GLOBAL_ORIGIN, which sets ``ekf_origin_confirmed``). True if sent."""
        link = self.core.link
        if self.ekf_origin is None or link.target_system is None:
            return False
        lat, lon, alt = self.ekf_origin
        msg = link.mav.set_gps_global_origin_encode(
            link.target_system, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            time.monotonic_ns() // 1000,
        )  # fmt: skip
        if link.send(msg) is None:
            return False
        self.core.counters["ekf_origin_sent"] += 1
        return True

    def renew(self) -> None:
        """After a (re)connection or reboot: the origin is unconfirmed; send it again."""
        if self.ekf_origin is not None:
            self.ekf_origin_confirmed = False
            self.send_ekf_origin()

    def forget(self) -> None:
        """The link is lost: the autopilot's origin is unknown until it answers again."""
        self.ekf_origin_confirmed = False

    # ------------------------------------------------------------------ reader thread side

    def _on_gps_global_origin(self, msg: Any) -> None:
        if self.ekf_origin is None:
            return
        lat, lon, _ = self.ekf_origin
        if abs(msg.latitude - lat * 1e7) <= 1 and abs(msg.longitude - lon * 1e7) <= 1:
            self.ekf_origin_confirmed = True

    def _on_timesync(self, msg: Any) -> None:
        # PX4 asks (tc1 == 0) so that it can translate our vision timestamps into its clock.
        if msg.tc1 == 0:
            link = self.core.link
            link.send(link.mav.timesync_encode(time.monotonic_ns(), msg.ts1))

    @property
    def handlers(self) -> dict[str, Callable[[Any], None]]:
        return {"GPS_GLOBAL_ORIGIN": self._on_gps_global_origin, "TIMESYNC": self._on_timesync}


__all__ = ["Mocap", "VisionMessage"]
