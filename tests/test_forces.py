"""Social forces of the ASFM (daemon/model/forces.py) against values computed here.

Every expectation is written out in this file from the equations of issue 2 (scalar Python,
``math`` only); the model's own helpers are never used to compute what it should return.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from asfm.daemon.model import forces as fm
from asfm.daemon.model.params import (
    DRONE_PERSON,
    PER_PER_ZANLUNGO,
    PRESETS,
    ROBOT_PERSON_FERRER,
    ControllerParams,
    ObstacleParams,
    SocialParams,
)

H_P = 1.8  # person height [m]
STILL = 0.05  # m/s, below it the anisotropy angle is 0
OBST = ObstacleParams(A=4.0, B=0.4, d=0.3)


# --------------------------------------------------------------------------- references


def _sub(a, b):
    return [a[i] - b[i] for i in range(len(a))]


def _len(v):
    return math.sqrt(sum(x * x for x in v))


def ref_person_force(drone, vel, person_xy, p: SocialParams, h=H_P, still=STILL):
    """Force on a point drone from one person (vertical segment z ∈ [0, h] at person_xy)."""
    z_near = min(max(drone[2], 0.0), h)
    off = [drone[0] - person_xy[0], drone[1] - person_xy[1], drone[2] - z_near]
    r = _len(off)
    n = [x / r for x in off]
    speed = _len(vel)
    cos_phi = -sum(n[i] * vel[i] for i in range(3)) / speed if speed > still else 1.0
    w = p.lam + (1.0 - p.lam) * (1.0 + cos_phi) / 2.0
    mag = p.A * math.exp((p.d - r) / p.B) * w
    return [mag * x for x in n]


def ref_goal_force(pos, vel, goal, k, v0, r_slow):
    off = _sub(goal, pos)
    dist = _len(off)
    s = min(1.0, dist / r_slow)
    return [k * (v0 * s * off[i] / dist - vel[i]) for i in range(3)]


def ref_cylinder(p, cyl):
    """(r_o, n̂_o) of a point and a solid vertical cylinder [x, y, R, H] on the floor."""
    x, y, radius, height = cyl
    rel = [p[0] - x, p[1] - y]
    rho = math.hypot(*rel)
    if rho < radius and 0.0 <= p[2] <= height:
        return rho - radius, [rel[0] / rho, rel[1] / rho, 0.0]
    if rho > radius:
        near = [x + rel[0] * radius / rho, y + rel[1] * radius / rho]
    else:
        near = [p[0], p[1]]
    near.append(min(max(p[2], 0.0), height))
    off = _sub(p, near)
    r = _len(off)
    return r, [v / r for v in off]


_FACES = [(0, -1.0), (1, -1.0), (0, 1.0), (1, 1.0), (2, 1.0)]  # (axis, sign); never the floor


def ref_box(p, box):
    lo, hi = box[:3], box[3:]
    if all(lo[i] <= p[i] <= hi[i] for i in range(3)):
        depths = [(p[a] - lo[a]) if s < 0 else (hi[a] - p[a]) for a, s in _FACES]
        j = depths.index(min(depths))
        n = [0.0, 0.0, 0.0]
        n[_FACES[j][0]] = _FACES[j][1]
        return -depths[j], n
    near = [min(max(p[i], lo[i]), hi[i]) for i in range(3)]
    off = _sub(p, near)
    r = _len(off)
    return r, [v / r for v in off]


def ref_obstacle_force(p, r_o, n, o: ObstacleParams = OBST):
    mag = o.A * math.exp((o.d - r_o) / o.B)
    return [mag * x for x in n]


# --------------------------------------------------------------------------- presets


def test_presets_are_table_6_1():
    rows = {
        "per_per_zanlungo": (4.9, 10, 0.34, 0.16, 1.0),
        "per_per_luber": (2, 1.25, 0.1, 0.2, 0.5),
        "robot_person_ferrer": (2.3, 2.66, 0.79, 0.4, 0.59),
        "drone_person": (5, 2.75, 0.565, 0.295, 0.55),
    }
    assert set(PRESETS) == set(rows)
    for name, (k, A, B, d, lam) in rows.items():
        p = PRESETS[name]
        assert (p.k, p.A, p.B, p.d, p.lam) == (k, A, B, d, lam)


# --------------------------------------------------------------------------- person force


def _person_force(drone, vel, people, p=DRONE_PERSON, mask=None):
    return fm.person_force_sum(
        np.asarray(drone, float), np.asarray(vel, float), np.asarray(people, float), p,
        person_height=H_P, mask=mask, still_speed=STILL,
    )


@pytest.mark.parametrize("bearing_deg", [0.0, 37.0, 135.0, -100.0])
@pytest.mark.parametrize("drone_z", [0.0, 1.2, H_P])
def test_person_beside_at_body_height(bearing_deg, drone_z):
    # Within the person's height the body distance is horizontal: r = 1.3 m exactly.
    p = DRONE_PERSON
    b = math.radians(bearing_deg)
    person = [2.0, -1.0, 1.75]  # mocap marker on the head: its z says nothing about the body
    drone = [2.0 + 1.3 * math.cos(b), -1.0 + 1.3 * math.sin(b), drone_z]
    f = _person_force(drone, [0.0, 0.0, 0.0], [person])
    mag = p.A * math.exp((p.d - 1.3) / p.B)  # still drone: w = 1
    np.testing.assert_allclose(f, [mag * math.cos(b), mag * math.sin(b), 0.0], rtol=1e-12, atol=1e-15)


def test_person_below_drone_uses_the_head_not_the_marker():
    # Drone 0.9 m above a 1.8 m person, 1.2 m to the side: r = hypot(1.2, 0.9) = 1.5 m to the
    # top of the segment, pointing up and out.
    p = DRONE_PERSON
    drone = [1.2, 0.0, H_P + 0.9]
    for marker_z in (0.0, 1.0, 1.75):
        f = _person_force(drone, [0.0, 0.0, 0.0], [[0.0, 0.0, marker_z]])
        mag = p.A * math.exp((p.d - 1.5) / p.B)
        np.testing.assert_allclose(f, [mag * 0.8, 0.0, mag * 0.6], rtol=1e-12)


def test_person_straight_below_pushes_straight_up():
    p = DRONE_PERSON
    f = _person_force([3.0, 4.0, H_P + 0.7], [0.0, 0.0, 0.0], [[3.0, 4.0, 1.7]])
    np.testing.assert_allclose(f, [0.0, 0.0, p.A * math.exp((p.d - 0.7) / p.B)], rtol=1e-12, atol=1e-15)


def test_force_decays_with_distance():
    person = [[0.0, 0.0, 1.7]]
    mags = [np.linalg.norm(_person_force([r, 0.0, 1.0], [0.0] * 3, person)) for r in (0.5, 1, 2, 4)]
    assert all(a > b for a, b in zip(mags, mags[1:], strict=False))
    # at r = d the magnitude is A (still drone, w = 1)
    at_d = _person_force([DRONE_PERSON.d, 0.0, 1.0], [0.0] * 3, [[0.0, 0.0, 1.7]])
    np.testing.assert_allclose(np.linalg.norm(at_d), DRONE_PERSON.A, rtol=1e-12)


def test_anisotropy_front_behind_side_still():
    p = DRONE_PERSON  # λ = 0.55
    lam = p.lam
    base = p.A * math.exp((p.d - 1.0) / p.B)
    person = [[0.0, 0.0, 1.7]]
    drone = [-1.0, 0.0, 1.0]  # the person is 1 m east of the drone
    cases = {
        "walking towards (in front)": ([1.0, 0.0, 0.0], 1.0),
        "walking away (behind)": ([-1.0, 0.0, 0.0], lam),
        "passing (beside)": ([0.0, 1.0, 0.0], lam + (1 - lam) / 2),
        "still": ([0.0, 0.0, 0.0], 1.0),
        "creeping below the still speed, away": ([-0.04, 0.0, 0.0], 1.0),
    }
    for name, (vel, w) in cases.items():
        f = _person_force(drone, vel, person)
        np.testing.assert_allclose(f, [-base * w, 0.0, 0.0], rtol=1e-12, atol=1e-15, err_msg=name)


def test_anisotropy_at_45_degrees():
    p = ROBOT_PERSON_FERRER
    drone, vel, person = [0.0, 0.0, 1.0], [0.5, 0.5, 0.0], [[1.0, 0.0, 1.7]]
    # n̂ = (−1, 0, 0), ê = (1, 1, 0)/√2 → cos φ = 1/√2
    w = p.lam + (1 - p.lam) * (1 + 1 / math.sqrt(2)) / 2
    f = _person_force(drone, vel, person, p=p)
    np.testing.assert_allclose(f, [-p.A * math.exp((p.d - 1.0) / p.B) * w, 0, 0], rtol=1e-12)
    np.testing.assert_allclose(f, ref_person_force(drone, vel, [1.0, 0.0], p), rtol=1e-12)


def test_several_people_add_up_and_mask_removes():
    p = DRONE_PERSON
    drone, vel = [0.3, -0.2, 1.5], [0.7, -0.2, 0.1]
    people = [[1.5, 0.5, 1.7], [-1.0, -1.0, 1.6], [0.2, 2.0, 1.8]]
    mask = np.array([True, False, True])
    f = _person_force(drone, vel, people, mask=mask)
    want = np.add(
        ref_person_force(drone, vel, people[0][:2], p), ref_person_force(drone, vel, people[2][:2], p)
    )
    np.testing.assert_allclose(f, want, rtol=1e-12)


def test_coincident_drone_backs_off_along_minus_velocity():
    p = DRONE_PERSON
    # drone on the person's axis, inside the body: r = 0, n̂ = −ê, so cos φ = 1 and w = 1
    f = _person_force([1.0, 1.0, 1.0], [0.0, 0.6, 0.0], [[1.0, 1.0, 1.7]])
    np.testing.assert_allclose(f, [0.0, -p.A * math.exp(p.d / p.B), 0.0], rtol=1e-12, atol=1e-12)
    still = _person_force([1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [[1.0, 1.0, 1.7]])
    assert np.all(np.isfinite(still))
    np.testing.assert_allclose(np.linalg.norm(still), p.A * math.exp(p.d / p.B), rtol=1e-12)


def test_pedestrians_among_themselves_are_horizontal():
    # Two people (both segments on the floor): distance horizontal whatever their marker heights.
    p = PER_PER_ZANLUNGO
    agents = np.array([[0.0, 0.0, 1.6], [0.6, 0.8, 1.8]])
    vel = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    f = fm.interaction_forces(
        agents, vel, agents, p, agent_height=H_P, other_height=H_P,
        mask=~np.eye(2, dtype=bool), still_speed=STILL,
    )
    mag = p.A * math.exp((p.d - 1.0) / p.B)  # λ = 1: isotropic
    np.testing.assert_allclose(f[0, 1], [-0.6 * mag, -0.8 * mag, 0.0], rtol=1e-12)
    np.testing.assert_allclose(f[1, 0], [0.6 * mag, 0.8 * mag, 0.0], rtol=1e-12)
    np.testing.assert_array_equal(f[0, 0], 0.0)
    np.testing.assert_array_equal(f[1, 1], 0.0)


def test_person_feels_a_drone_above_pushing_down_and_out():
    p = ROBOT_PERSON_FERRER
    person = np.array([[0.0, 0.0, 1.7]])
    drone = np.array([[1.2, 0.0, H_P + 0.9]])
    f = fm.interaction_forces(
        person, np.zeros((1, 3)), drone, p, agent_height=H_P, other_height=0.0, still_speed=STILL
    )
    mag = p.A * math.exp((p.d - 1.5) / p.B)
    np.testing.assert_allclose(f[0, 0], [-0.8 * mag, 0.0, -0.6 * mag], rtol=1e-12)


# --------------------------------------------------------------------------- goal force


def test_goal_far_away_drives_at_desired_speed():
    k, v0, rs = 5.0, 2.0, 0.6
    pos, vel, goal = [1.0, 1.0, 1.0], [0.5, -0.2, 0.1], [4.0, 5.0, 1.0]
    f = fm.goal_force(np.array(pos), np.array(vel), np.array(goal), k, v0, rs)
    # |g − r| = 5: ê = (0.6, 0.8, 0), s = 1
    np.testing.assert_allclose(f, [k * (v0 * 0.6 - 0.5), k * (v0 * 0.8 + 0.2), k * (0 - 0.1)], rtol=1e-12)


def test_goal_inside_slow_radius_slows_linearly():
    k, v0, rs = 5.0, 2.0, 0.6
    pos, vel, goal = [0.0, 0.0, 1.5], [0.1, 0.0, 0.0], [0.0, 0.24, 1.5 + 0.32]
    # |g − r| = 0.4 < r_slow: desired velocity v0 · (0.4/0.6) · ê = v0 (g − r)/r_slow
    f = fm.goal_force(np.array(pos), np.array(vel), np.array(goal), k, v0, rs)
    np.testing.assert_allclose(f, [k * (0 - 0.1), k * v0 * 0.24 / rs, k * v0 * 0.32 / rs], rtol=1e-12)


def test_goal_reached_only_damps():
    f = fm.goal_force(np.ones(3), np.array([0.3, -0.4, 0.2]), np.ones(3), 5.0, 2.0, 0.6)
    np.testing.assert_allclose(f, [-1.5, 2.0, -1.0], rtol=1e-12)


# --------------------------------------------------------------------------- obstacles


CYL = [1.0, 2.0, 0.5, 2.0]  # x, y, radius, height


def _cyl(p):
    r_o, n = fm.cylinder_offset(np.array([p], float), np.array([CYL]))
    return r_o[0, 0], n[0, 0]


@pytest.mark.parametrize(
    ("name", "pos", "r_want", "n_want"),
    [
        ("side", [1 + 1.5 * math.cos(0.5), 2 + 1.5 * math.sin(0.5), 1.0], 1.0,
         [math.cos(0.5), math.sin(0.5), 0]),
        ("above the top", [1.1, 2.1, 2.7], 0.7, [0.0, 0.0, 1.0]),
        ("above the rim", [1 + 0.8 * math.cos(2.0), 2 + 0.8 * math.sin(2.0), 2.4], 0.5,
         [0.6 * math.cos(2.0), 0.6 * math.sin(2.0), 0.8]),
        ("inside", [1 + 0.2 * math.cos(-1.0), 2 + 0.2 * math.sin(-1.0), 1.0], -0.3,
         [math.cos(-1.0), math.sin(-1.0), 0.0]),
        ("on the side wall", [1.5, 2.0, 0.5], 0.0, [1.0, 0.0, 0.0]),
    ],
)
def test_cylinder_surface_distance(name, pos, r_want, n_want):
    r_o, n = _cyl(pos)
    np.testing.assert_allclose(r_o, r_want, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(n, n_want, atol=1e-12, err_msg=name)
    f = fm.obstacle_forces(np.array([pos]), OBST, cylinders=np.array([CYL]))[0]
    np.testing.assert_allclose(f, ref_obstacle_force(pos, r_want, n_want), rtol=1e-12, atol=1e-12)


def test_cylinder_inside_is_stronger_than_at_the_wall():
    wall = np.linalg.norm(fm.obstacle_forces(np.array([[1.5, 2.0, 1.0]]), OBST, cylinders=np.array([CYL])))
    deep = np.linalg.norm(fm.obstacle_forces(np.array([[1.2, 2.0, 1.0]]), OBST, cylinders=np.array([CYL])))
    np.testing.assert_allclose(wall, OBST.A * math.exp(OBST.d / OBST.B), rtol=1e-12)
    np.testing.assert_allclose(deep, OBST.A * math.exp((OBST.d + 0.3) / OBST.B), rtol=1e-12)


def test_cylinder_on_its_axis_is_finite_and_horizontal():
    r_o, n = _cyl([1.0, 2.0, 1.0])
    np.testing.assert_allclose(r_o, -0.5)
    np.testing.assert_allclose(np.linalg.norm(n), 1.0)
    assert n[2] == 0.0


BOX = [0.0, 0.0, 0.0, 2.0, 1.0, 3.0]  # min xyz, max xyz


def _box(p):
    r_o, n = fm.box_offset(np.array([p], float), np.array([BOX]))
    return r_o[0, 0], n[0, 0]


@pytest.mark.parametrize(
    ("name", "pos", "r_want", "n_want"),
    [
        ("+x face", [2.5, 0.5, 1.0], 0.5, [1, 0, 0]),
        ("-x face", [-0.4, 0.2, 2.0], 0.4, [-1, 0, 0]),
        ("+y face", [1.0, 1.7, 0.5], 0.7, [0, 1, 0]),
        ("-y face", [0.3, -0.2, 2.9], 0.2, [0, -1, 0]),
        ("top", [1.9, 0.1, 3.6], 0.6, [0, 0, 1]),
        ("top corner, diagonal", [2.5, 1.5, 3.5], 0.5 * math.sqrt(3), [1 / math.sqrt(3)] * 3),
        ("top corner", [2.3, 1.4, 4.2], 1.3, [0.3 / 1.3, 0.4 / 1.3, 1.2 / 1.3]),
        ("vertical edge", [-0.3, -0.4, 1.0], 0.5, [-0.6, -0.8, 0.0]),
        ("top edge", [1.0, 1.3, 3.4], 0.5, [0.0, 0.6, 0.8]),
        ("inside, nearest +x", [1.8, 0.5, 1.0], -0.2, [1, 0, 0]),
        ("inside, nearest top", [1.0, 0.5, 2.9], -0.1, [0, 0, 1]),
        ("inside, near the floor: not the bottom", [0.6, 0.7, 0.05], -0.3, [0, 1, 0]),
    ],
)
def test_box_faces_and_corners(name, pos, r_want, n_want):
    r_o, n = _box(pos)
    np.testing.assert_allclose(r_o, r_want, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(n, n_want, atol=1e-12, err_msg=name)
    f = fm.obstacle_forces(np.array([pos]), OBST, boxes=np.array([BOX]))[0]
    np.testing.assert_allclose(f, ref_obstacle_force(pos, r_want, n_want), rtol=1e-12, atol=1e-12)


def test_box_exact_corner_is_finite():
    r_o, n = _box([2.0, 1.0, 3.0])
    assert r_o == pytest.approx(0.0)
    assert np.all(np.isfinite(n))
    np.testing.assert_allclose(np.linalg.norm(n), 1.0)


def test_obstacles_sum_mask_and_horizontal_only():
    pos = [3.0, 0.5, 2.5]
    cyls = np.array([CYL, [5.0, 0.0, 0.3, 1.0]])
    boxes = np.array([BOX, [10.0, 10.0, 0.0, 11.0, 11.0, 1.0]])
    f = fm.obstacle_forces(
        np.array([pos]), OBST, cylinders=cyls, cylinders_mask=np.array([True, True]),
        boxes=boxes, boxes_mask=np.array([True, False]),
    )[0]
    want = np.zeros(3)
    for c in cyls:
        want += ref_obstacle_force(pos, *ref_cylinder(pos, list(c)))
    want += ref_obstacle_force(pos, *ref_box(pos, BOX))
    np.testing.assert_allclose(f, want, rtol=1e-12)
    flat = fm.obstacle_forces(
        np.array([pos]), OBST, cylinders=cyls, boxes=boxes, boxes_mask=np.array([True, False]),
        horizontal_only=True,
    )[0]
    np.testing.assert_allclose(flat, [want[0], want[1], 0.0], rtol=1e-12)


# --------------------------------------------------------------------------- height, total, integration


def test_height_force():
    f = fm.height_force(np.array([2.5, 1.0]), np.array([0.4, -0.2]), 1.8, k_h=2.0, c_h=1.0)
    np.testing.assert_allclose(f, [[0, 0, -2.0 * 0.7 - 0.4], [0, 0, 2.0 * 0.8 + 0.2]], rtol=1e-12)


def test_asfm_total_weights():
    p = ControllerParams(alpha=0.3, beta=0.7, gamma=1.5, delta=0.25)
    comps = [np.array(v, float) for v in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [2, 2, 0], [0, 0, -3])]
    f = fm.asfm_total(*comps, p)
    np.testing.assert_allclose(f, [0.3 + 1.5 * 0 + 0.25 * 2, 0.7 + 0.25 * 2, 1.5 - 3], rtol=1e-12)


def test_integrate_semi_implicit_with_separate_limits():
    pos, vel, acc = np.zeros(3), np.array([1.0, 0.0, 0.5]), np.array([10.0, 10.0, 10.0])
    r, v = fm.integrate(pos, vel, acc, 0.1, max_speed_h=1.5, max_speed_v=0.8)
    # v + a dt = (2, 1, 1.5): horizontal speed √5 → 1.5 along (2, 1)/√5; vertical 0.8
    v_want = [1.5 * 2 / math.sqrt(5), 1.5 / math.sqrt(5), 0.8]
    np.testing.assert_allclose(v, v_want, rtol=1e-12)
    np.testing.assert_allclose(r, np.array(v_want) * 0.1, rtol=1e-12)


# --------------------------------------------------------------------------- batching


@pytest.mark.parametrize("batch", [(5,), (3, 4)])
def test_person_forces_batched_equal_a_loop(batch):
    rng = np.random.default_rng(7)
    P = 4
    drone = rng.uniform(-3, 3, batch + (3,))
    drone[..., 2] = rng.uniform(0, 3.5, batch)
    vel = rng.normal(0, 1, batch + (3,))
    vel.reshape(-1, 3)[::3] *= 0.01  # some nearly still drones
    people = rng.uniform(-3, 3, batch + (P, 3))
    mask = rng.random(batch + (P,)) < 0.7
    f = _person_force(drone, vel, people, mask=mask)
    assert f.shape == batch + (3,)
    for idx in np.ndindex(*batch):
        want = np.zeros(3)
        for j in range(P):
            if mask[idx][j]:
                want += ref_person_force(
                    list(drone[idx]), list(vel[idx]), list(people[idx][j][:2]), DRONE_PERSON
                )
        np.testing.assert_allclose(f[idx], want, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("batch", [(4,), (2, 3)])
def test_pedestrian_interactions_batched_equal_a_loop(batch):
    rng = np.random.default_rng(8)
    A, P = 3, 5
    agents = rng.uniform(-2, 2, batch + (A, 3))
    vel = rng.normal(0, 1, batch + (A, 3))
    others = rng.uniform(-2, 2, batch + (P, 3))
    others[..., 2] = rng.uniform(0, 3, batch + (P,))  # drones at any height
    mask = rng.random(batch + (A, P)) < 0.8
    p = ROBOT_PERSON_FERRER
    f = fm.interaction_forces(
        agents, vel, others, p, agent_height=H_P, other_height=0.0, mask=mask, still_speed=STILL
    )
    assert f.shape == batch + (A, P, 3)
    for idx in np.ndindex(*batch):
        for a in range(A):
            for j in range(P):
                # a point at height z seen from a segment [0, h]: the mirror of the drone case
                o, ag = others[idx][j], agents[idx][a]
                z_near = min(max(o[2], 0.0), H_P)
                off = [ag[0] - o[0], ag[1] - o[1], z_near - o[2]]
                r = _len(off)
                n = [x / r for x in off]
                v = vel[idx][a]
                cos_phi = -sum(n[i] * v[i] for i in range(3)) / _len(v)
                w = p.lam + (1 - p.lam) * (1 + cos_phi) / 2
                want = [p.A * math.exp((p.d - r) / p.B) * w * x for x in n] if mask[idx][a, j] else [0.0] * 3
                np.testing.assert_allclose(f[idx][a, j], want, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("batch", [(6,), (2, 3)])
def test_obstacle_forces_batched_equal_a_loop(batch):
    rng = np.random.default_rng(9)
    A, C, K = 2, 3, 2
    pos = rng.uniform(-3, 3, batch + (A, 3))
    pos[..., 2] = rng.uniform(0, 4, batch + (A,))
    cyl = np.concatenate(
        [rng.uniform(-3, 3, batch + (C, 2)), rng.uniform(0.2, 1.0, batch + (C, 1)),
         rng.uniform(0.5, 3.0, batch + (C, 1))], axis=-1,
    )
    lo = rng.uniform(-3, 2, batch + (K, 3))
    lo[..., 2] = 0.0
    boxes = np.concatenate([lo, lo + rng.uniform(0.3, 2.0, batch + (K, 3))], axis=-1)
    cmask = rng.random(batch + (C,)) < 0.7
    kmask = rng.random(batch + (K,)) < 0.7
    f = fm.obstacle_forces(pos, OBST, cylinders=cyl, cylinders_mask=cmask, boxes=boxes, boxes_mask=kmask)
    assert f.shape == batch + (A, 3)
    for idx in np.ndindex(*batch):
        for a in range(A):
            p = list(pos[idx][a])
            want = np.zeros(3)
            for c in range(C):
                if cmask[idx][c]:
                    want += ref_obstacle_force(p, *ref_cylinder(p, list(cyl[idx][c])))
            for k in range(K):
                if kmask[idx][k]:
                    want += ref_obstacle_force(p, *ref_box(p, list(boxes[idx][k])))
            np.testing.assert_allclose(f[idx][a], want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("batch", [(5,), (2, 4)])
def test_goal_and_height_batched_equal_a_loop(batch):
    rng = np.random.default_rng(10)
    pos, vel, goal = (rng.normal(0, 1, batch + (3,)) for _ in range(3))
    goal[..., :1] *= 0.1  # some goals inside r_slow
    f = fm.goal_force(pos, vel, goal, 5.0, 2.0, 0.6)
    h = fm.height_force(pos[..., 2], vel[..., 2], 1.8, 2.0, 1.0)
    for idx in np.ndindex(*batch):
        np.testing.assert_allclose(
            f[idx], ref_goal_force(list(pos[idx]), list(vel[idx]), list(goal[idx]), 5.0, 2.0, 0.6), rtol=1e-12
        )
        np.testing.assert_allclose(h[idx], [0, 0, -2.0 * (pos[idx][2] - 1.8) - vel[idx][2]], rtol=1e-12)


# --------------------------------------------------------------------------- finiteness (hypothesis)

coord = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False) | st.sampled_from([0.0, 1.8, -0.0])
speed = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False) | st.just(0.0)
vec = st.tuples(coord, coord, coord)


@st.composite
def scenes(draw):
    """A drone among people and obstacles, with deliberate coincidences: people on the drone's
    axis, the drone inside a cylinder or on its axis, at a box's corner or inside it."""
    drone = np.array(draw(vec))
    vel = np.array(draw(st.tuples(speed, speed, speed)))
    people = []
    for _ in range(draw(st.integers(0, 4))):
        where = draw(st.sampled_from(["random", "on the drone", "on the drone's axis"]))
        if where == "random":
            people.append(draw(vec))
        elif where == "on the drone":
            people.append(tuple(drone))
        else:
            people.append((drone[0], drone[1], draw(coord)))
    cyls, boxes = [], []
    for _ in range(draw(st.integers(0, 3))):
        radius = draw(st.floats(0.01, 10))
        height = draw(st.floats(0.01, 10))
        where = draw(st.sampled_from(["random", "axis", "inside"]))
        xy = (drone[0], drone[1]) if where == "axis" else (
            (drone[0] + radius / 3, drone[1]) if where == "inside" else (draw(coord), draw(coord))
        )
        cyls.append((*xy, radius, height))
    for _ in range(draw(st.integers(0, 3))):
        size = np.array(draw(st.tuples(*[st.floats(0.01, 10)] * 3)))
        where = draw(st.sampled_from(["random", "max corner", "min corner", "inside"]))
        if where == "max corner":
            lo = drone - size
        elif where == "min corner":
            lo = drone.copy()
        elif where == "inside":
            lo = drone - size / 2
        else:
            lo = np.array(draw(vec))
        boxes.append((*lo, *(lo + size)))
    return (
        drone, vel, np.array(people, float).reshape(-1, 3),
        np.array(cyls, float).reshape(-1, 4), np.array(boxes, float).reshape(-1, 6),
    )


@settings(max_examples=200, deadline=None)
@given(scenes())
def test_forces_finite_for_any_finite_scene(scene):
    drone, vel, people, cyls, boxes = scene
    f_p = _person_force(drone, vel, people)
    f_o = fm.obstacle_forces(drone[None], OBST, cylinders=cyls, boxes=boxes)
    f_g = fm.goal_force(drone, vel, drone, 5.0, 2.0, 0.6)  # goal exactly at the drone
    f_g2 = fm.goal_force(drone, vel, people[0] if len(people) else np.zeros(3), 5.0, 2.0, 0.6)
    f_h = fm.height_force(drone[2], vel[2], 1.8, 2.0, 1.0)
    peds = np.concatenate([people, drone[None]], axis=0)
    f_pp = fm.interaction_forces(
        peds, np.broadcast_to(vel, peds.shape), peds, PER_PER_ZANLUNGO,
        agent_height=H_P, other_height=H_P, still_speed=STILL,
    )
    for f in (f_p, f_o, f_g, f_g2, f_h, f_pp):
        assert np.all(np.isfinite(f))
    if len(cyls):
        r_o, n = fm.cylinder_offset(drone[None], cyls)
        assert np.all(np.isfinite(r_o))
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, rtol=1e-9)
    if len(boxes):
        r_o, n = fm.box_offset(drone[None], boxes)
        assert np.all(np.isfinite(r_o))
        np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, rtol=1e-9)
