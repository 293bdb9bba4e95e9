"""ENU <-> NED conversions: the one place in asfm that knows MAVLink's frames.

asfm works in ENU (x east, y north, z up) with FLU bodies (x forward, y left, z up), the ROS
convention (REP 103). MAVLink's local frame ``MAV_FRAME_LOCAL_NED`` is NED (x north, y east,
z down) with FRD bodies (x forward, y right, z down).

Every function here is its own inverse (applying it twice gives the input back), accepts
array-likes batched over leading dimensions (``(..., 3)`` vectors, ``(..., 4)`` quaternions,
scalar or array angles) and returns numpy arrays (or floats for scalar angles).

Quaternions are (x, y, z, w) everywhere in asfm; ``quat_xyzw_to_wxyz`` gives MAVLink's
(w, x, y, z) order for messages such as ODOMETRY.

Source: REP 103 / REP 105 and the PX4 "ROS with MAVROS" frame notes (q_NED_FRD =
q_ENU→NED ⊗ q_ENU_FLU ⊗ q_FLU→FRD).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

_SQRT_HALF = math.sqrt(0.5)
# World rotation ENU -> NED: π about the axis (1, 1, 0)/√2 (swaps x/y and flips z).
Q_ENU_TO_NED = np.array([_SQRT_HALF, _SQRT_HALF, 0.0, 0.0])
# Body rotation FLU -> FRD: π about x (flips y and z).
Q_FLU_TO_FRD = np.array([1.0, 0.0, 0.0, 0.0])


def _vec3(v: ArrayLike, what: str) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 3:
        raise ValueError(f"{what}: expected a 3-vector (shape (..., 3)), got shape {a.shape}")
    return a


def _quat(q: ArrayLike, what: str) -> NDArray[np.float64]:
    a = np.asarray(q, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 4:
        raise ValueError(f"{what}: expected an (x, y, z, w) quaternion (shape (..., 4)), got shape {a.shape}")
    return a


def _swap(a: NDArray[np.float64]) -> NDArray[np.float64]:
    if a.ndim == 1:  # one vector: indexing beats np.stack by ~10x, and this runs per setpoint
        return np.array((a[1], a[0], -a[2]))
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def enu_to_ned(v: ArrayLike) -> NDArray[np.float64]:
    """Vector (position, velocity, acceleration) ENU -> NED: (e, n, u) -> (n, e, -u)."""
    return _swap(_vec3(v, "enu_to_ned"))


def ned_to_enu(v: ArrayLike) -> NDArray[np.float64]:
    """Vector NED -> ENU: (n, e, d) -> (e, n, -d). The same permutation as ``enu_to_ned``."""
    return _swap(_vec3(v, "ned_to_enu"))


def wrap_angle(angle: ArrayLike) -> NDArray[np.float64] | float:
    """Wrap radians into [-π, π)."""
    a = np.asarray(angle, dtype=np.float64)
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    return float(w) if w.ndim == 0 else w


def yaw_enu_to_ned(yaw_rad: ArrayLike) -> NDArray[np.float64] | float:
    """Heading ENU (from east, counter-clockwise) -> NED (from north, clockwise): ψ_ned = π/2 - ψ_enu."""
    return wrap_angle(math.pi / 2.0 - np.asarray(yaw_rad, dtype=np.float64))


def yaw_ned_to_enu(yaw_rad: ArrayLike) -> NDArray[np.float64] | float:
    """Heading NED -> ENU: ψ_enu = π/2 - ψ_ned (the same reflection)."""
    return wrap_angle(math.pi / 2.0 - np.asarray(yaw_rad, dtype=np.float64))


def yaw_rate_enu_to_ned(rate_radps: ArrayLike) -> NDArray[np.float64] | float:
    """Yaw rate about up (ENU) -> about down (NED): the sign flips."""
    r = -np.asarray(rate_radps, dtype=np.float64)
    return float(r) if r.ndim == 0 else r


yaw_rate_ned_to_enu = yaw_rate_enu_to_ned


def quat_multiply(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Hamilton product a ⊗ b of (x, y, z, w) quaternions (rotation b first, then a)."""
    p = _quat(a, "quat_multiply a")
    q = _quat(b, "quat_multiply b")
    x1, y1, z1, w1 = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    x2, y2, z2, w2 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def _normalise(q: NDArray[np.float64], what: str) -> NDArray[np.float64]:
    if q.ndim == 1:
        n1 = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        if not (math.isfinite(n1) and n1 >= 1e-9):
            raise ValueError(f"{what}: quaternion must be finite and non-zero, got {q.tolist()}")
        return q / n1
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n < 1e-9):
        raise ValueError(f"{what}: quaternion must be finite and non-zero, got {q.tolist()}")
    return q / n


def quat_enu_to_ned(q_xyzw: ArrayLike) -> NDArray[np.float64]:
    """Attitude ENU/FLU -> NED/FRD: q_ned = q_ENU→NED ⊗ q_enu ⊗ q_FLU→FRD (normalised, w ≥ 0).

    Expanded, with s = √½: (x, y, z, w) -> ±s·(x + y, x − y, w − z, w + z).
    """
    q = _normalise(_quat(q_xyzw, "quat_enu_to_ned"), "quat_enu_to_ned")
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    if q.ndim == 1:
        r = np.array((x + y, x - y, w - z, w + z)) * _SQRT_HALF
        return -r if r[3] < 0.0 else r
    r = np.stack([x + y, x - y, w - z, w + z], axis=-1) * _SQRT_HALF
    # q and -q are the same rotation; a canonical sign keeps round trips comparable.
    return np.where(r[..., 3:4] < 0.0, -r, r)


def quat_ned_to_enu(q_xyzw: ArrayLike) -> NDArray[np.float64]:
    """Attitude NED/FRD -> ENU/FLU (the same sandwich: both rotations are their own inverse)."""
    return quat_enu_to_ned(q_xyzw)


def quat_xyzw_to_wxyz(q_xyzw: ArrayLike) -> NDArray[np.float64]:
    """Reorder to MAVLink's (w, x, y, z)."""
    q = _quat(q_xyzw, "quat_xyzw_to_wxyz")
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def quat_to_euler(q_xyzw: ArrayLike) -> NDArray[np.float64]:
    """(x, y, z, w) -> (roll, pitch, yaw), intrinsic Z-Y-X (yaw, then pitch, then roll), radians."""
    q = _normalise(_quat(q_xyzw, "quat_to_euler"), "quat_to_euler")
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    if q.ndim == 1:
        x, y, z, w = float(x), float(y), float(z), float(w)
        return np.array(
            (
                math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
                math.asin(min(1.0, max(-1.0, 2.0 * (w * y - z * x)))),
                math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
            )
        )
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_to_quat(rpy: ArrayLike) -> NDArray[np.float64]:
    """(roll, pitch, yaw), intrinsic Z-Y-X, radians -> (x, y, z, w)."""
    a = _vec3(rpy, "euler_to_quat")
    if a.ndim == 1:
        r, p, y = float(a[0]) / 2, float(a[1]) / 2, float(a[2]) / 2
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        return np.array(
            (
                sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy,
                cr * cp * cy + sr * sp * sy,
            )
        )
    cr, sr = np.cos(a[..., 0] / 2), np.sin(a[..., 0] / 2)
    cp, sp = np.cos(a[..., 1] / 2), np.sin(a[..., 1] / 2)
    cy, sy = np.cos(a[..., 2] / 2), np.sin(a[..., 2] / 2)
    return np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )


def euler_ned_to_enu(rpy_ned: ArrayLike) -> NDArray[np.float64]:
    """Roll/pitch/yaw of an FRD body in NED (MAVLink ATTITUDE) -> of the FLU body in ENU."""
    return quat_to_euler(quat_ned_to_enu(euler_to_quat(rpy_ned)))


def euler_enu_to_ned(rpy_enu: ArrayLike) -> NDArray[np.float64]:
    """Roll/pitch/yaw of an FLU body in ENU -> of the FRD body in NED."""
    return quat_to_euler(quat_enu_to_ned(euler_to_quat(rpy_enu)))


__all__ = [
    "enu_to_ned",
    "ned_to_enu",
    "wrap_angle",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "yaw_rate_enu_to_ned",
    "yaw_rate_ned_to_enu",
    "quat_multiply",
    "quat_enu_to_ned",
    "quat_ned_to_enu",
    "quat_xyzw_to_wxyz",
    "quat_to_euler",
    "euler_to_quat",
    "euler_ned_to_enu",
    "euler_enu_to_ned",
]
