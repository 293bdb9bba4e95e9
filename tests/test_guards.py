"""Safety guards (daemon/model/guards.py): separation floor, geofence and approach envelope."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from asfm.daemon.model.guards import (
    approach_limit,
    escape_chase,
    escape_direction,
    geofence_clamp,
    give_way_sides,
    nearest_person,
    separation_floor,
)
from asfm.daemon.model.params import GuardParams

H_P = 1.8
G = GuardParams(
    separation_floor_m=0.5, floor_reaction_m=0.0, escape_speed_mps=0.8,
    fence_min=(-5.0, -4.0, 0.3), fence_max=(5.0, 4.0, 4.0),
    fence_margin_m=0.3, fence_brake_mps2=2.0, return_speed_mps=0.5,
)


def _guarded(drone, cmd, people, mask=None):
    people = np.asarray(people, float)
    mask = np.ones(people.shape[:-1], bool) if mask is None else np.asarray(mask)
    dist, away = nearest_person(np.asarray(drone, float), people, mask, H_P)
    v, active = separation_floor(np.asarray(cmd, float), dist, away, G)
    return v, active, dist


# --------------------------------------------------------------------------- nearest person


def test_nearest_person_distance_and_direction():
    drone = [0.0, 0.0, 1.0]
    people = [[3.0, 4.0, 1.7], [0.6, -0.8, 1.6], [0.1, 0.1, 1.7]]
    mask = [True, True, False]  # the closest one is padding
    dist, away = nearest_person(np.array(drone), np.array(people), np.array(mask), H_P)
    np.testing.assert_allclose(dist, 1.0)
    np.testing.assert_allclose(away, [-0.6, 0.8, 0.0], atol=1e-12)


def test_nearest_person_above_the_head():
    dist, away = nearest_person(np.array([1.0, 0.0, H_P + 0.4]), np.zeros((1, 3)), np.ones(1, bool), H_P)
    np.testing.assert_allclose(dist, math.hypot(1.0, 0.4))
    np.testing.assert_allclose(away, np.array([1.0, 0.0, 0.4]) / math.hypot(1.0, 0.4))


def test_nearest_person_none_present():
    dist, away = nearest_person(np.zeros((2, 3)), np.zeros((2, 0, 3)), np.zeros((2, 0), bool), H_P)
    assert np.all(np.isinf(dist))
    dist, _ = nearest_person(np.zeros(3), np.ones((2, 3)), np.zeros(2, bool), H_P)
    assert np.isinf(dist)


# --------------------------------------------------------------------------- separation floor


def test_floor_inside_commands_escape_straight_away():
    # 0.3 m from the person's body, beside it: away is horizontal, at escape speed, whatever
    # the shaped command wanted (here: straight into the person).
    drone = [1.0 + 0.3 * 0.6, 2.0 + 0.3 * 0.8, 1.2]
    v, active, dist = _guarded(drone, [-2.0, -2.0, 0.0], [[1.0, 2.0, 1.7]])
    assert active
    np.testing.assert_allclose(dist, 0.3)
    np.testing.assert_allclose(v, [0.8 * 0.6, 0.8 * 0.8, 0.0], atol=1e-12)


def test_floor_above_the_head_climbs():
    v, active, _ = _guarded([0.0, 0.0, H_P + 0.2], [0.0, 0.0, -1.0], [[0.0, 0.0, 1.7]])
    assert active
    np.testing.assert_allclose(v, [0.0, 0.0, 0.8], atol=1e-12)


def test_floor_drone_inside_the_body_climbs():
    v, active, _ = _guarded([2.0, 2.0, 1.0], [1.0, 0.0, 0.0], [[2.0, 2.0, 1.7]])
    assert active
    np.testing.assert_allclose(v, [0.0, 0.0, 0.8], atol=1e-12)


def test_floor_outside_leaves_the_command_alone():
    cmd = [-1.3, 0.4, 0.2]
    v, active, _ = _guarded([0.6, 0.0, 1.0], cmd, [[0.0, 0.0, 1.7], [-2.0, 0.0, 1.7]])
    assert not active
    np.testing.assert_array_equal(v, cmd)


def test_floor_batched():
    drones = np.array([[0.2, 0.0, 1.0], [2.0, 0.0, 1.0], [0.0, -0.45, 1.0]])
    cmds = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [0.0, 1.0, 0.0]])
    people = np.zeros((3, 1, 3))
    v, active, _ = _guarded(drones, cmds, people)
    np.testing.assert_array_equal(active, [True, False, True])
    np.testing.assert_allclose(v, [[0.8, 0, 0], [1.0, 1.0, 1.0], [0, -0.8, 0]], atol=1e-12)


# --------------------------------------------------------------------------- geofence


def test_geofence_far_from_walls_leaves_the_command_alone():
    cmd = np.array([1.5, -1.0, 0.5])
    v, clamped, outside = geofence_clamp(np.array([0.0, 0.0, 2.0]), cmd, G)
    np.testing.assert_array_equal(v, cmd)
    assert not clamped and not outside


def test_geofence_removes_outward_motion_at_the_wall_keeps_the_rest():
    pos = np.array([4.8, 0.0, 2.0])  # 0.2 m from the +x wall: inside the 0.3 m margin
    v, clamped, outside = geofence_clamp(pos, np.array([1.0, 0.7, -0.3]), G)
    np.testing.assert_allclose(v, [0.0, 0.7, -0.3])  # tangential motion kept
    assert clamped and not outside
    v, clamped, _ = geofence_clamp(pos, np.array([-1.0, 0.7, -0.3]), G)
    np.testing.assert_allclose(v, [-1.0, 0.7, -0.3])  # moving back in is fine
    assert not clamped


def test_geofence_brakes_on_the_approach():
    # 1.0 m from the -y wall: v_out ≤ √(2 · a_b · (s − m)) = √(2 · 2 · 0.7)
    pos = np.array([0.0, -3.0, 2.0])
    v, clamped, _ = geofence_clamp(pos, np.array([0.0, -3.0, 0.0]), G)
    np.testing.assert_allclose(v, [0.0, -math.sqrt(2.8), 0.0])
    assert clamped
    v, clamped, _ = geofence_clamp(pos, np.array([0.0, -1.0, 0.0]), G)
    np.testing.assert_allclose(v, [0.0, -1.0, 0.0])  # slow enough to stop before the margin
    assert not clamped


def test_geofence_floor_and_ceiling():
    v, _, _ = geofence_clamp(np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, -1.0]), G)
    assert v[2] == 0.0  # 0.2 m above the fence floor: no lower
    v, _, _ = geofence_clamp(np.array([0.0, 0.0, 3.9]), np.array([0.0, 0.0, 1.0]), G)
    assert v[2] == 0.0


def test_geofence_outside_returns_inward():
    v, clamped, outside = geofence_clamp(np.array([5.5, 0.0, 2.0]), np.array([2.0, 0.3, 0.0]), G)
    assert outside
    np.testing.assert_allclose(v, [-0.5, 0.3, 0.0])
    v, _, outside = geofence_clamp(np.array([-6.0, 4.5, 0.1]), np.zeros(3), G)
    assert outside
    np.testing.assert_allclose(v, [0.5, -0.5, 0.5])


def test_geofence_batched_equals_single():
    rng = np.random.default_rng(3)
    pos = rng.uniform(-6, 6, (4, 5, 3))
    cmd = rng.normal(0, 2, (4, 5, 3))
    v, clamped, outside = geofence_clamp(pos, cmd, G)
    for idx in np.ndindex(4, 5):
        v1, c1, o1 = geofence_clamp(pos[idx], cmd[idx], G)
        np.testing.assert_array_equal(v[idx], v1)
        assert clamped[idx] == c1 and outside[idx] == o1


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, (3,), elements=st.floats(0.0, 1.0)),
    arrays(np.float64, (150, 3), elements=st.floats(-5.0, 5.0)),
    st.floats(0.005, 0.05),
)
def test_a_drone_flying_the_clamped_command_never_leaves_the_fence(start_frac, cmds, dt):
    # ideal vehicle: flies the command exactly. The braking curve stops it before the wall
    # (overshoot of the margin ≤ 2 a_b dt² = 0.02 m < 0.3 m margin).
    lo, hi = np.array(G.fence_min), np.array(G.fence_max)
    pos = lo + G.fence_margin_m + start_frac * (hi - lo - 2 * G.fence_margin_m)
    for c in cmds:
        v, _, outside = geofence_clamp(pos, c, G)
        assert not outside
        pos = pos + v * dt
        assert np.all(pos >= lo) and np.all(pos <= hi)


def test_floor_acts_a_reaction_distance_early():
    g = GuardParams(separation_floor_m=0.5, floor_reaction_m=0.3, escape_speed_mps=1.5,
                    floor_band_keeps_course=False)
    away = np.array([0.0, 1.0, 0.0])
    v, active = separation_floor(np.array([0.0, -1.0, 0.0]), np.array(0.75), away, g)
    assert active and np.allclose(v, [0.0, 1.5, 0.0])
    v, active = separation_floor(np.array([0.0, -1.0, 0.0]), np.array(0.85), away, g)
    assert not active and np.allclose(v, [0.0, -1.0, 0.0])


def test_in_the_floors_band_the_command_fades_into_the_escape():
    """floor_band_keeps_course: between the floor (0.5 m) and its reach (0.8 m) of depth δ the
    command keeps (1 − δ) of itself and moves out at least at s·δ (or as fast as a walker follows);
    at the reach its way past as it came, the whole escape inside the floor."""
    g = GuardParams(separation_floor_m=0.5, floor_reaction_m=0.3, escape_speed_mps=0.8)
    assert g.floor_band_keeps_course  # the default
    away = np.array([0.0, 1.0, 0.0])
    passing = np.array([1.2, -0.3, 0.0])  # on its way past, a little towards the person
    dist = np.array([0.85, 0.8 - 1e-9, 0.65, 0.5 + 1e-9, 0.45])
    v, active = separation_floor(np.broadcast_to(passing, (5, 3)), dist, np.broadcast_to(away, (5, 3)), g)
    np.testing.assert_array_equal(active, [False, True, True, True, True])
    np.testing.assert_allclose(v[0], passing)
    # at the reach: its way past kept, its closing on the person (which the approach envelopes
    # already hold to a few tenths of a m/s there) dropped
    np.testing.assert_allclose(v[1], [1.2, 0.0, 0.0], atol=1e-6)
    depth = (0.8 - 0.65) / 0.3
    np.testing.assert_allclose(v[2], [(1 - depth) * 1.2, 0.8 * depth, 0.0])  # half its way, out at s/2
    np.testing.assert_allclose(v[3], [0.0, 0.8, 0.0], atol=1e-6)  # continuous at the floor
    np.testing.assert_allclose(v[4], [0.0, 0.8, 0.0])  # inside: the escape
    # already moving out faster than needed: kept as it is (scaled)
    out_fast = np.array([0.5, 1.0, 0.0])
    v, _ = separation_floor(out_fast, np.array(0.65), away, g)
    np.testing.assert_allclose(v, (1 - depth) * out_fast)
    # a walker following the escape at 1.2 m/s: out at least that fast anywhere in the band
    v, _ = separation_floor(passing, np.array(0.75), away, g, np.array(1.2))
    assert v[1] == pytest.approx(1.2) and v[0] == pytest.approx((1 - 0.05 / 0.3) * 1.2)
    # the classic rule: the whole escape from the reach on
    classic = GuardParams(separation_floor_m=0.5, floor_reaction_m=0.3, escape_speed_mps=0.8,
                          floor_band_keeps_course=False)
    np.testing.assert_allclose(separation_floor(passing, np.array(0.65), away, classic)[0], [0.0, 0.8, 0.0])


# ----------------------------------------------------------------------------- approach envelope
A = GuardParams(separation_floor_m=0.5, approach_buffer_m=0.2, approach_brake_mps2=1.5)


def _approach(cmd, person_xy, person_vel=None, params=A):
    drone = np.array([0.0, 0.0, 1.8])
    person = np.array([[person_xy[0], person_xy[1], 0.0]])
    off = drone[None, :2] - person[:, :2]
    r = np.hypot(off[:, 0], off[:, 1])
    n = np.c_[off / r[:, None], np.zeros(1)]
    pv = None if person_vel is None else np.array([person_vel], float)
    return approach_limit(np.asarray(cmd, float), n, r, np.ones(1, bool), params, pv)


def test_approach_speed_is_cut_to_the_braking_curve_and_only_along_the_line():
    # person 1.5 m east, drone flying at them at 2 m/s and 0.5 m/s north
    u_max = math.sqrt(2 * 1.5 * (1.5 - 0.5 - 0.2))
    v, active = _approach([2.0, 0.5, 0.0], (1.5, 0.0))
    assert active
    np.testing.assert_allclose(v, [u_max, 0.5, 0.0])
    v, active = _approach([0.5, 0.5, 0.0], (1.5, 0.0))  # slow enough: untouched
    assert not active and np.allclose(v, [0.5, 0.5, 0.0])


def test_with_a_reaction_time_the_approach_stops_within_the_room_after_it():
    import dataclasses

    T, a_b, room = 0.65, A.approach_brake_mps2, 1.5 - 0.5 - 0.2
    v, active = _approach([2.0, 0.0, 0.0], (1.5, 0.0), params=dataclasses.replace(A, approach_reaction_s=T))
    u = v[0]
    assert active and 0 < u < math.sqrt(2 * a_b * room)
    assert u * T + u * u / (2 * a_b) == pytest.approx(room)  # full speed for T, then braking at a_b


def test_a_walker_closing_in_makes_the_drone_give_way():
    # the drone hovers, a walker 1.2 m east walks at it at 1.3 m/s: the closing speed counts
    # the walker's own, and the drone backs away by the excess over the braking curve
    u_max = math.sqrt(2 * 1.5 * (1.2 - 0.5 - 0.2))
    v, active = _approach([0.0, 0.1, 0.0], (1.2, 0.0), (-1.3, 0.0, 0.0))
    assert active
    np.testing.assert_allclose(v, [-(1.3 - u_max), 0.1, 0.0], atol=1e-12)
    v, active = _approach([0.0, 0.1, 0.0], (1.2, 0.0))  # the same walker, velocity unknown
    assert not active and np.allclose(v, [0.0, 0.1, 0.0])


def test_a_receding_walkers_speed_counts_as_room_only_by_its_credit():
    import dataclasses

    # a walker 1.5 m east going away at 1.0 m/s; the drone chases at 2.5 m/s
    u_max = math.sqrt(2 * 1.5 * (1.5 - 0.5 - 0.2))
    v, _ = _approach([3.0, 0.0, 0.0], (1.5, 0.0), (1.0, 0.0, 0.0))  # full credit: relative speed
    np.testing.assert_allclose(v, [u_max + 1.0, 0.0, 0.0])
    for c in (0.0, 0.5):
        v, active = _approach([2.5, 0.0, 0.0], (1.5, 0.0), (1.0, 0.0, 0.0),
                              params=dataclasses.replace(A, approach_receding_credit=c))
        assert active
        np.testing.assert_allclose(v, [u_max + c * 1.0, 0.0, 0.0])
    # a walker coming at the drone counts whole whatever the credit
    v, _ = _approach([0.0, 0.0, 0.0], (1.2, 0.0), (-1.3, 0.0, 0.0),
                     params=dataclasses.replace(A, approach_receding_credit=0.0))
    np.testing.assert_allclose(v[0], -(1.3 - math.sqrt(2 * 1.5 * (1.2 - 0.5 - 0.2))), atol=1e-12)


# ----------------------------------------------------------------------------------- give way
def test_give_way_side_follows_the_drones_motion_round_the_person():
    n = np.array([[0.0, -1.0, 0.0]])  # the person is north of the drone
    away = np.array([-1.2, 0.0])  # the accompanied human is 1.2 m east of the drone
    # already drifting east (relative to the person) faster than the threshold: keep going east
    t = give_way_sides(n, np.array([[0.3, 1.0, 0.0]]), away, 0.1)
    np.testing.assert_allclose(t, [[1.0, 0.0, 0.0]])
    t = give_way_sides(n, np.array([[-0.3, 1.0, 0.0]]), away, 0.1)
    np.testing.assert_allclose(t, [[-1.0, 0.0, 0.0]])


def test_give_way_head_on_steps_away_from_the_accompanied_human():
    n = np.array([[0.0, -1.0, 0.0]])
    rel = np.array([[0.05, 2.0, 0.0]])  # head-on: the tangential drift is mere noise
    np.testing.assert_allclose(give_way_sides(n, rel, np.array([-1.2, 0.0]), 0.1), [[-1.0, 0.0, 0.0]])
    np.testing.assert_allclose(give_way_sides(n, rel, np.array([1.2, 0.0]), 0.1), [[1.0, 0.0, 0.0]])


def test_give_way_sides_are_horizontal_unit_vectors_across_the_line():
    rng = np.random.default_rng(3)
    n = rng.normal(size=(5, 7, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    t = give_way_sides(n, rng.normal(size=(5, 7, 3)), rng.normal(size=(5, 1, 2)), 0.1)
    np.testing.assert_allclose(np.linalg.norm(t, axis=-1), 1.0)
    np.testing.assert_allclose(t[..., 2], 0.0)
    np.testing.assert_allclose((t * n).sum(axis=-1), 0.0, atol=1e-12)


def test_giving_way_turns_the_cut_closing_speed_sideways_and_keeps_the_braking_curve():
    g = GuardParams(separation_floor_m=0.5, approach_buffer_m=0.2, approach_brake_mps2=1.5,
                    give_way_gain=1.0, approach_reaction_human_s=0.0)
    u_max = math.sqrt(2 * 1.5 * (1.2 - 0.5 - 0.2))
    away = np.array([0.0, 1.2])  # the accompanied human is 1.2 m south: step north, away
    drone, person = np.array([0.0, 0.0, 1.8]), np.array([[1.2, 0.0, 0.0]])
    n = np.c_[(drone[None, :2] - person[:, :2]) / 1.2, np.zeros(1)]
    walker = np.array([[-1.3, 0.0, 0.0]])  # head-on, 1.3 m/s
    v, active = approach_limit(np.array([0.0, 0.0, 0.0]), n, np.array([1.2]), np.ones(1, bool), g,
                               walker, away)
    excess = 1.3 - u_max
    assert active
    np.testing.assert_allclose(v, [-excess, excess, 0.0], atol=1e-12)
    assert -((v - walker[0]) @ n[0]) <= u_max + 1e-12  # still no faster at them than the curve
    for kwargs in ({"params": GuardParams(separation_floor_m=0.5, approach_buffer_m=0.2,
                                          approach_brake_mps2=1.5, give_way_gain=0.0,
                                          approach_reaction_human_s=0.0)},
                   {"params": g, "give_way_mask": np.zeros(1, bool)}):
        kwargs.setdefault("give_way_mask", None)
        off = approach_limit(np.zeros(3), n, np.array([1.2]), np.ones(1, bool), kwargs["params"],
                             walker, away, kwargs["give_way_mask"])[0]
        np.testing.assert_allclose(off, [-excess, 0.0, 0.0], atol=1e-12)



def test_towards_the_accompanied_human_the_braking_allows_for_the_vehicles_reaction():
    """The person outside the give-way mask (the accompanied human) gets the stopping speed after
    approach_reaction_human_s at full speed, v·T + v²/(2a) = room; the others keep the curve."""
    g = GuardParams(separation_floor_m=0.5, approach_buffer_m=0.2, approach_brake_mps2=0.8,
                    approach_reaction_human_s=0.65)
    drone = np.array([0.0, 0.0, 1.8])
    people = np.array([[1.2, 0.0, 0.0], [-1.2, 0.0, 0.0]])  # the human east, a pedestrian west
    n = np.c_[(drone[None, :2] - people[:, :2]) / 1.2, np.zeros(2)]
    others = np.array([False, True])
    room = 1.2 - 0.5 - 0.2
    t = 0.65 * 0.8
    v_human = math.sqrt(t * t + 2 * 0.8 * room) - t
    v_ped = math.sqrt(2 * 0.8 * room)
    assert v_human * 0.65 + v_human**2 / (2 * 0.8) == pytest.approx(room)
    for target, bound in (([2.0, 0.0, 0.0], v_human), ([-2.0, 0.0, 0.0], v_ped)):
        v, active = approach_limit(np.array(target), n, np.array([1.2, 1.2]), np.ones(2, bool), g,
                                   None, None, others)
        assert active and abs(v[0]) == pytest.approx(bound)
    assert v_human < v_ped - 0.3
    # 0 (or below approach_reaction_s) changes nothing
    g0 = GuardParams(separation_floor_m=0.5, approach_buffer_m=0.2, approach_brake_mps2=0.8,
                     approach_reaction_human_s=0.0)
    v, _ = approach_limit(np.array([2.0, 0.0, 0.0]), n, np.array([1.2, 1.2]), np.ones(2, bool), g0,
                          None, None, others)
    assert v[0] == pytest.approx(v_ped)

# ------------------------------------------------------------------------------ floor escape
def _geometry(drone_xy, people_xy):
    off = np.asarray(drone_xy, float)[None, :] - np.asarray(people_xy, float)
    r = np.hypot(off[:, 0], off[:, 1])
    return np.c_[off / r[:, None], np.zeros(len(r))], r


def test_escape_is_straight_away_from_a_lone_intruder():
    g = GuardParams(separation_floor_m=0.5, floor_reaction_m=0.3)
    n, r = _geometry((0.0, 0.0), [(0.6, 0.0), (0.0, 2.0)])  # the second is outside the reach
    e = escape_direction(n, r, np.ones(2, bool), r.min(), n[0], g)
    np.testing.assert_allclose(e, [-1.0, 0.0, 0.0])


def test_escape_leaves_everyone_inside_the_reach_weighted_by_depth():
    g = GuardParams(separation_floor_m=0.5, floor_reaction_m=0.3)
    n, r = _geometry((0.0, 0.0), [(0.6, 0.0), (0.0, 0.7)])  # 0.2 m and 0.1 m inside R = 0.8 m
    e = escape_direction(n, r, np.ones(2, bool), r.min(), n[0], g)
    np.testing.assert_allclose(e, np.array([-0.2, -0.1, 0.0]) / math.hypot(0.2, 0.1))
    # masked out: as if alone
    e = escape_direction(n, r, np.array([True, False]), r[0], n[0], g)
    np.testing.assert_allclose(e, [-1.0, 0.0, 0.0])
    # the old rule, straight away from the nearest whoever else is close
    e = escape_direction(n, r, np.ones(2, bool), r.min(), n[0], GuardParams(escape_from_all=False))
    np.testing.assert_allclose(e, [-1.0, 0.0, 0.0])


def test_escape_between_two_equally_close_people_falls_back_to_the_nearest():
    g = GuardParams(separation_floor_m=0.5, floor_reaction_m=0.3)
    n, r = _geometry((0.0, 0.0), [(0.6, 0.0), (-0.6, 0.0)])
    e = escape_direction(n, r, np.ones(2, bool), r.min(), n[0], g)
    np.testing.assert_allclose(e, n[0])


def test_over_a_head_is_as_close_as_beside_it():
    from asfm.daemon.model.forces import pair_geometry
    from asfm.daemon.model.guards import no_way_over_heads

    people = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    human_side = np.array([0.0, 1.0])

    def both(drone):
        n_b, d_b = pair_geometry(drone[None, :], 0.0, people, H_P, np.zeros((1, 3)))
        return (n_b[0], d_b[0]), no_way_over_heads(n_b[0], d_b[0], drone, people, H_P, human_side)

    # 0.6 m above the first head and 0.3 m to its side: clear of the floor by body distance …
    (n_b, d_b), (n_c, d_c) = both(np.array([0.3, 0.0, 2.4]))
    assert d_b[0] > G.separation_floor_m
    assert d_c[0] == pytest.approx(0.3) and n_c[0] == pytest.approx([1.0, 0.0, 0.0])  # … not for the guards
    assert d_c[1] == pytest.approx(2.7)  # above everyone's top: horizontal distances
    # Straight over a head: sideways, away from the accompanied human, not up.
    (_, _), (n_c, d_c) = both(np.array([0.0, 0.0, 2.4]))
    assert d_c[0] == 0.0 and n_c[0] == pytest.approx([0.0, 1.0, 0.0])
    # Beside the body (below the top): the body geometry, untouched.
    (n_b, d_b), (n_c, d_c) = both(np.array([0.3, 0.0, 1.5]))
    assert (d_c == d_b).all() and (n_c == n_b).all()


# ------------------------------------------------------------------------------ escape chase
def test_the_escape_outruns_a_walker_who_keeps_coming():
    g = GuardParams(separation_floor_m=0.5, floor_reaction_m=0.3, escape_speed_mps=0.8,
                    floor_band_keeps_course=False)
    away = np.array([-1.0, 0.0, 0.0])  # escaping west from a walker 0.6 m east
    dist, mask = np.array([0.6, 0.7, 3.0]), np.ones(3, bool)
    vel = np.array([[-1.2, 0.0, 0.0],  # walking on at the drone, along the escape
                    [0.0, 1.0, 0.0],  # crossing: no part of it follows the escape
                    [-2.0, 0.0, 0.0]])  # faster, but outside the floor's reach
    chase = escape_chase(vel, dist, mask, away, g)
    np.testing.assert_allclose(chase, 1.2)
    v, active = separation_floor(np.zeros(3), np.array(0.6), away, g, chase)
    assert active
    np.testing.assert_allclose(v, [-1.2, 0.0, 0.0])  # as fast as they come: they close in no further
    # walking away from the drone, or velocities unknown: the plain escape
    np.testing.assert_allclose(escape_chase(-vel, dist, mask, away, g), 0.0)
    assert escape_chase(None, dist, mask, away, g) is None
    np.testing.assert_allclose(separation_floor(np.zeros(3), np.array(0.6), away, g)[0], [-0.8, 0.0, 0.0])
    # nobody inside the reach: nothing to outrun
    assert escape_chase(vel, dist + 1.0, mask, away, g) is None
    # never faster than the command's speed limit allows
    np.testing.assert_allclose(escape_chase(vel, dist, mask, away, g, max_speed_mps=1.0), 1.0)
    # a walker slower than the escape changes nothing
    slow = escape_chase(0.5 * vel, dist, mask, away, g)
    v, _ = separation_floor(np.zeros(3), np.array(0.6), away, g, slow)
    np.testing.assert_allclose(v, [-0.8, 0.0, 0.0])
