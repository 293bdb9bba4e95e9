"""One safety path: the ASFM step, the APF step (with the daemon's guards) and HOLD all go
through ``controller.shape_and_guard``, so on any scene where a guard decides, they decide the
same. Random scenes, seeded."""

import dataclasses

import numpy as np
import pytest

from asfm.daemon.controller import ControllerState, Scene, hold_step, step
from asfm.daemon.model.params import ControllerParams
from asfm.sim.apf import ApfParams
from asfm.sim.apf import step as apf_step
from asfm.sim.world import default_predictor

PRED = default_predictor()
PARAMS = ControllerParams()
APF = ApfParams(guards=True)


def scene(rng, drone, people, human=None):
    human = np.array([0.0, 0.0, 0.0]) if human is None else human
    hist = human[:2] + np.zeros((8, 2))
    people = np.asarray(people, dtype=float).reshape(-1, 3)
    return Scene(
        drone_pos=np.asarray(drone, dtype=float), drone_vel=rng.normal(0, 0.5, 3), human_pos=human,
        human_vel=np.r_[rng.normal(0, 0.5, 2), 0.0], human_history=hist, people_pos=people,
        people_mask=np.ones(len(people), dtype=bool), cylinders=np.zeros((0, 4)),
        cylinders_mask=np.zeros(0, dtype=bool), boxes=np.zeros((0, 6)), boxes_mask=np.zeros(0, dtype=bool),
        people_vel=np.c_[rng.normal(0, 1.0, (len(people), 2)), np.zeros(len(people))],
    )


def three(sc, params=PARAMS):
    st = ControllerState.initial(sc, params)
    st = dataclasses.replace(st, shaping=dataclasses.replace(st.shaping, vel=np.asarray(sc.drone_vel)))
    a, _ = step(sc, st, params, PRED)
    p, _ = apf_step(sc, st, params, APF, PRED)
    h, _ = hold_step(sc, st, params)
    return a, p, h


@pytest.mark.parametrize("seed", range(60))
def test_inside_the_floor_all_three_escape_the_same_way(seed):
    rng = np.random.default_rng(seed)
    drone = np.r_[rng.uniform(-5, 5, 2) + 10.0, rng.uniform(0.5, 1.7)]  # below head height: r is horizontal
    n = rng.integers(1, 4)
    ang = rng.uniform(0, 2 * np.pi, n)
    reach = PARAMS.guards.separation_floor_m + PARAMS.guards.floor_reaction_m
    r = rng.uniform(0.1, reach - 0.05, n)
    people = np.c_[drone[0] + r * np.cos(ang), drone[1] + r * np.sin(ang), np.zeros(n)]
    a, p, h = three(scene(rng, drone, people))
    assert a.floor_active and p.floor_active and h.floor_active
    np.testing.assert_allclose(p.velocity, a.velocity, atol=1e-12)
    np.testing.assert_allclose(h.velocity, a.velocity, atol=1e-12)
    assert np.linalg.norm(a.velocity) == pytest.approx(PARAMS.guards.escape_speed_mps)


def test_hold_escapes_from_everyone_close_not_only_the_nearest():
    """Two people either side inside the floor's reach: escaping from the nearest alone would
    drive the drone into the other; HOLD escapes as FOLLOW does (the escape_from_all rule)."""
    rng = np.random.default_rng(0)
    drone = np.array([10.0, 10.0, 1.5])
    people = [[10.35, 10.0, 0.0], [9.6, 10.1, 0.0]]
    a, p, h = three(scene(rng, drone, people))
    np.testing.assert_allclose(h.velocity, a.velocity, atol=1e-12)
    nearest_only = np.array([-1.0, 0.0, 0.0])  # straight away from the nearest: into the other
    assert float(np.dot(h.velocity[:2], nearest_only[:2])) < 0.9 * PARAMS.guards.escape_speed_mps


@pytest.mark.parametrize("seed", range(30))
def test_outside_the_fence_all_three_return_inward_on_the_outside_axes(seed):
    rng = np.random.default_rng(100 + seed)
    g = dataclasses.replace(PARAMS.guards, fence_min=(-5.0, -5.0, 0.3), fence_max=(5.0, 5.0, 4.0))
    params = dataclasses.replace(PARAMS, guards=g)
    axis, side = rng.integers(0, 2), rng.choice([-1.0, 1.0])
    drone = np.r_[rng.uniform(-3, 3, 2), 1.5]
    drone[axis] = side * rng.uniform(5.2, 7.0)
    a, p, h = three(scene(rng, drone, np.zeros((0, 3)), human=np.r_[rng.uniform(-2, 2, 2), 0.0]), params)
    for out in (a, p, h):
        assert out.fence_outside
        assert out.velocity[axis] == pytest.approx(-side * g.return_speed_mps)


@pytest.mark.parametrize("seed", range(30))
def test_random_scenes_give_the_same_guard_flags_to_hold_and_to_a_zero_target(seed):
    """HOLD is exactly a zero target through the shared path (no copy of the guards left)."""
    from asfm.daemon.controller import people_with_human, shape_and_guard
    from asfm.daemon.model import forces as fm

    rng = np.random.default_rng(200 + seed)
    drone = np.r_[rng.uniform(-8, 8, 2), rng.uniform(0.5, 3.0)]
    people = np.c_[drone[:2] + rng.uniform(-2, 2, (4, 2)), np.zeros(4)]
    sc = scene(rng, drone, people)
    st = ControllerState.initial(sc, PARAMS)
    h, _ = hold_step(sc, st, PARAMS)
    ppl, mask = people_with_human(sc)
    n, d = fm.pair_geometry(drone[None, :], 0.0, ppl, PARAMS.person_height_m, st.shaping.vel[None, :])
    ref = shape_and_guard(np.zeros(3), sc, st.shaping, PARAMS, n[0], d[0], mask)
    np.testing.assert_array_equal(h.velocity, ref.velocity)
    assert (h.floor_active, h.approach_limited, h.fence_clamped) == (
        ref.floor_active, ref.approach_limited, ref.fence_clamped)
