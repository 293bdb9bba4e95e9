"""Where the vehicle's local frame sits in the site's ENU, and the vehicle's own pose in it.

No pymavlink here: importable with ``frames`` alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import frames


def finite3(v: Sequence[float], what: str) -> tuple[float, float, float]:
    """Three finite floats, or ValueError naming ``what``."""
    try:
        x, y, z = (float(c) for c in v)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be three numbers, got {v!r}") from None
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{what} must be finite, got {(x, y, z)}")
    return x, y, z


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
        o = finite3(self.origin_enu, "LocalFrame.origin_enu")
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


__all__ = ["LocalFrame", "VehiclePose", "finite3"]
