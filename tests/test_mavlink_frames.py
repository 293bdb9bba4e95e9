"""ENU <-> NED conversions of vectors, headings and attitudes (drivers/mavlink/frames.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from asfm.drivers.mavlink import frames

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
angle = st.floats(min_value=-3 * math.pi, max_value=3 * math.pi, allow_nan=False)
vec3 = arrays(np.float64, (3,), elements=finite)
quat = arrays(np.float64, (4,), elements=st.floats(-1, 1, allow_nan=False)).filter(
    lambda q: np.linalg.norm(q) > 0.1
)

# Independent reference: the frame change as matrices, written out by hand.
M_ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B_FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


def rotmat(q_xyzw):
    x, y, z, w = np.asarray(q_xyzw) / np.linalg.norm(q_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def same_angle(a, b, tol=1e-9):
    return abs(math.remainder(a - b, 2 * math.pi)) < tol


def test_east_is_ned_y_north_is_ned_x_up_is_negative_down():
    assert frames.enu_to_ned([1.0, 0.0, 0.0]).tolist() == [0.0, 1.0, 0.0]
    assert frames.enu_to_ned([0.0, 1.0, 0.0]).tolist() == [1.0, 0.0, 0.0]
    assert frames.enu_to_ned([0.0, 0.0, 1.0]).tolist() == [0.0, 0.0, -1.0]
    assert frames.ned_to_enu([0.0, 0.0, -2.5]).tolist() == [0.0, 0.0, 2.5]


@given(vec3)
def test_vector_round_trip_and_matches_matrix(v):
    ned = frames.enu_to_ned(v)
    np.testing.assert_allclose(ned, M_ENU_TO_NED @ v)
    np.testing.assert_array_equal(frames.ned_to_enu(ned), v)


def test_vectors_are_batched_over_leading_dims():
    v = np.arange(24.0).reshape(2, 4, 3)
    out = frames.enu_to_ned(v)
    assert out.shape == v.shape
    np.testing.assert_array_equal(out[1, 2], frames.enu_to_ned(v[1, 2]))


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="3-vector"):
        frames.enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError, match="quaternion"):
        frames.quat_enu_to_ned([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="non-zero"):
        frames.quat_enu_to_ned([0.0, 0.0, 0.0, 0.0])


def test_compass_headings():
    # Facing east: ENU yaw 0, NED yaw +π/2; facing north: ENU +π/2, NED 0; facing west: NED -π/2.
    assert same_angle(frames.yaw_enu_to_ned(0.0), math.pi / 2)
    assert same_angle(frames.yaw_enu_to_ned(math.pi / 2), 0.0)
    assert same_angle(frames.yaw_enu_to_ned(math.pi), -math.pi / 2)
    assert frames.yaw_rate_enu_to_ned(0.3) == pytest.approx(-0.3)


@given(angle)
def test_yaw_round_trip_is_wrapped(yaw):
    ned = frames.yaw_enu_to_ned(yaw)
    assert -math.pi <= ned < math.pi
    assert same_angle(frames.yaw_ned_to_enu(ned), yaw, 1e-9)


@given(quat)
@settings(max_examples=200)
def test_quaternion_matches_matrix_sandwich(q):
    q_ned = frames.quat_enu_to_ned(q)
    np.testing.assert_allclose(rotmat(q_ned), M_ENU_TO_NED @ rotmat(q) @ B_FLU_TO_FRD, atol=1e-9)
    # The nose (body x, forward in both FLU and FRD) points the same way in the world.
    nose_enu = rotmat(q) @ [1.0, 0.0, 0.0]
    nose_ned = rotmat(q_ned) @ [1.0, 0.0, 0.0]
    np.testing.assert_allclose(nose_ned, frames.enu_to_ned(nose_enu), atol=1e-9)


@given(quat)
def test_quaternion_round_trip(q):
    back = frames.quat_ned_to_enu(frames.quat_enu_to_ned(q))
    qn = q / np.linalg.norm(q)
    # q and -q are the same rotation.
    assert min(np.abs(back - qn).max(), np.abs(back + qn).max()) < 1e-9


@given(angle)
def test_yaw_only_quaternion_gives_the_converted_heading_level(yaw):
    q_enu = frames.euler_to_quat([0.0, 0.0, yaw])
    roll, pitch, yaw_ned = frames.quat_to_euler(frames.quat_enu_to_ned(q_enu))
    assert abs(roll) < 1e-9 and abs(pitch) < 1e-9
    assert same_angle(yaw_ned, frames.yaw_enu_to_ned(yaw), 1e-9)


def test_nose_up_in_ned_is_nose_up_in_enu():
    roll, pitch, yaw = frames.euler_ned_to_enu([0.0, 0.3, 0.0])  # FRD pitch up, facing north
    assert same_angle(yaw, math.pi / 2)
    q = frames.euler_to_quat([roll, pitch, yaw])
    nose = rotmat(q) @ [1.0, 0.0, 0.0]
    assert nose[2] == pytest.approx(math.sin(0.3))  # climbing
    assert nose[1] == pytest.approx(math.cos(0.3))  # northward


def test_right_wing_down_is_the_same_roll_sign():
    roll_enu, _, _ = frames.euler_ned_to_enu([0.2, 0.0, 0.0])
    assert roll_enu == pytest.approx(0.2)


@given(arrays(np.float64, (3,), elements=st.floats(-1.4, 1.4, allow_nan=False)))
def test_euler_round_trip(rpy):
    back = frames.euler_enu_to_ned(frames.euler_ned_to_enu(rpy))
    for a, b in zip(back, rpy, strict=True):
        assert same_angle(a, b, 1e-7)


def test_wxyz_reorder():
    assert frames.quat_xyzw_to_wxyz([1.0, 2.0, 3.0, 4.0]).tolist() == [4.0, 1.0, 2.0, 3.0]


@given(arrays(np.float64, (5, 3), elements=st.floats(-3.0, 3.0, allow_nan=False)))
def test_batched_and_single_attitudes_agree(rpy):
    # Single poses take a scalar fast path; batches the numpy one: both must give the same answers.
    qs = frames.euler_to_quat(rpy)
    assert qs.shape == (5, 4)
    ned = frames.quat_enu_to_ned(qs)
    eul = frames.quat_to_euler(qs)
    for i in range(5):
        np.testing.assert_allclose(qs[i], frames.euler_to_quat(rpy[i]), atol=1e-12)
        np.testing.assert_allclose(ned[i], frames.quat_enu_to_ned(qs[i]), atol=1e-12)
        np.testing.assert_allclose(eul[i], frames.quat_to_euler(qs[i]), atol=1e-9)


def test_expanded_form_is_the_sandwich_product():
    q = frames.euler_to_quat([0.3, -0.2, 1.1])
    r = frames.quat_multiply(frames.quat_multiply(frames.Q_ENU_TO_NED, q), frames.Q_FLU_TO_FRD)
    r = -r if r[3] < 0 else r
    np.testing.assert_allclose(frames.quat_enu_to_ned(q), r, atol=1e-12)
