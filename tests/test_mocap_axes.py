"""Frame conventions → ENU: positions and quaternions agree (a rotated vector maps like a vector)."""

import math

import numpy as np
import pytest

from asfm.drivers.mocap.axes import CONVENTIONS, converter, enu_to_yup, yup_to_enu, zup_to_enu


def rot(q):
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def yaw(q):
    x, y, z, w = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def test_yup_axes():
    # Motive Y-up: x along the room's x, y up, z towards the viewer (x × y).
    p, _ = yup_to_enu((1.0, 0.0, 0.0), (0, 0, 0, 1))
    assert p == (1.0, 0.0, 0.0)  # walking along the room's x: ENU x grows
    p, _ = yup_to_enu((0.0, 1.7, 0.0), (0, 0, 0, 1))
    assert p == (0.0, 0.0, 1.7)  # Motive's up is ENU z
    p, _ = yup_to_enu((0.0, 0.0, 2.0), (0, 0, 0, 1))
    assert p == (0.0, -2.0, 0.0)  # Motive's +z (towards the viewer) is ENU −y
    # a body turned 90° counter-clockwise seen from above (about Motive's +y) has ENU yaw +90°
    s = math.sqrt(0.5)
    _, q = yup_to_enu((0, 0, 0), (0.0, s, 0.0, s))
    assert yaw(q) == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("name", sorted(CONVENTIONS))
def test_quaternion_maps_like_the_position(name):
    """For random poses: rotating a body-frame vector then converting == converting then rotating."""
    f = converter(name)
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        v = rng.normal(size=3)
        p = rng.normal(size=3)
        world = rot(q) @ v + p  # a marker of the body in the system's frame
        p2, q2 = f(tuple(p), tuple(q))
        w2, _ = f(tuple(world), (0, 0, 0, 1))
        v2, _ = f(tuple(v), (0, 0, 0, 1))  # the body frame's axes are converted the same way
        assert np.allclose(rot(q2) @ np.array(v2) + np.array(p2), w2, atol=1e-9)
        assert np.linalg.norm(q2) == pytest.approx(1.0)


def test_enu_to_yup_inverts_yup_to_enu():
    p, q = (1.0, 2.0, 3.0), (0.1, 0.2, 0.3, math.sqrt(1 - 0.14))
    assert enu_to_yup(*yup_to_enu(p, q)) == (p, q)  # sign changes only: exact
    assert yup_to_enu(*enu_to_yup(p, q)) == (p, q)


def test_zup_is_identity_and_unknown_names_are_refused():
    assert zup_to_enu((1, 2, 3), (0, 0, 0, 1)) == ((1, 2, 3), (0, 0, 0, 1))
    with pytest.raises(ValueError, match="not one of y-up, z-up"):
        converter("x-up")
