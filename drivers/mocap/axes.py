"""Motion-capture frame conventions → the world frame ENU (x east, y north, z up).

One function per convention, chosen by name (``frame = "y-up" | "z-up"`` in the bridges'
options). Each maps a position (metres) and a unit quaternion (x, y, z, w) from the
system's frame to ENU. A change of basis C applied to a rotation R is C·R·Cᵀ; for a proper
C (det = +1) that is the quaternion whose vector part is C·v and whose scalar part is
unchanged, so each function applies the same C to the position and to (qx, qy, qz).

- ``y-up`` (OptiTrack Motive's default): Motive's x is the room's x, y points up, z points
  towards the viewer, so ENU = (x, −z, y); C = [[1,0,0],[0,0,−1],[0,1,0]].
- ``z-up`` (Motive's "Up Axis: Z" option, Vicon, Qualisys, VRPN servers set up Z-up): already
  x, y, z with z up and right-handed, so ENU = (x, y, z).

Checking the axes in the lab with one rigid body: stand it on the floor at the origin and
read ``asfm mocap ... --print`` (or the Zenoh frame): z must be the height above the floor
(≈ 0 for a body on the floor, growing when lifted). Walk it along the room's x wall: only
x must grow. Walk it to the left of that direction (90° counter-clockwise, seen from
above): y must grow. If y shrinks, the system's frame is left-handed or mirrored relative to
this convention: fix the ground plane in the mocap software rather than here. Then turn the
body 90° counter-clockwise about the vertical: its yaw (atan2(2(wz + xy), 1 − 2(y² + z²)))
must grow by π/2.
"""

from __future__ import annotations

from collections.abc import Callable

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def yup_to_enu(p: Vec3, q: Quat) -> tuple[Vec3, Quat]:
    """Motive Y-up (x, y, z) → ENU (x, −z, y); quaternion (x, y, z, w) → (x, −z, y, w)."""
    return (p[0], -p[2], p[1]), (q[0], -q[2], q[1], q[3])


def enu_to_yup(p: Vec3, q: Quat) -> tuple[Vec3, Quat]:
    """Inverse of :func:`yup_to_enu` (what a simulated Motive streams): (x, y, z) → (x, z, −y)."""
    return (p[0], p[2], -p[1]), (q[0], q[2], -q[1], q[3])


def zup_to_enu(p: Vec3, q: Quat) -> tuple[Vec3, Quat]:
    """Z-up right-handed (x, y, z) → ENU unchanged."""
    return (p[0], p[1], p[2]), (q[0], q[1], q[2], q[3])


CONVENTIONS: dict[str, Callable[[Vec3, Quat], tuple[Vec3, Quat]]] = {
    "y-up": yup_to_enu,
    "z-up": zup_to_enu,
}


def converter(name: str) -> Callable[[Vec3, Quat], tuple[Vec3, Quat]]:
    """The function of one convention; ValueError naming the choices otherwise."""
    try:
        return CONVENTIONS[name]
    except KeyError:
        raise ValueError(f"frame convention {name!r} is not one of {', '.join(CONVENTIONS)}") from None
