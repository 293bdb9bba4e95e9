"""The batched crowd and the simulated world: physics a viewer would notice, the neighbour
cutoff, determinism and batch independence, and the World/Scenario API."""

from __future__ import annotations

import numpy as np
import pytest

from asfm.daemon.model import forces as fm
from asfm.sim.crowd import Crowd, CrowdParams, crowd_accel, neighbours_dense, neighbours_kdtree
from asfm.sim.scenario import ScenarioError, load_scenario, scenario_from_dict, shipped_scenarios
from asfm.sim.world import ConstantVelocityPredictor, World


def _two_walkers(offset_y: float = 0.1):
    pos = np.array([[[-4.0, 0.0, 0.0], [4.0, offset_y, 0.0]]])
    goal = np.array([[[8.0, 0.0, 0.0], [-8.0, offset_y, 0.0]]])
    vel = np.array([[[1.2, 0.0, 0.0], [-1.2, 0.0, 0.0]]])
    return Crowd(pos, vel, goal, np.full((1, 2), 1.2), np.ones((1, 2), dtype=bool))


def test_walkers_on_collision_course_pass_each_other():
    c = _two_walkers()
    closest = np.inf
    for _ in range(160):
        c.step(0.05)
        closest = min(closest, float(np.linalg.norm(c.pos[0, 0, :2] - c.pos[0, 1, :2])))
    assert closest > 0.3  # they step aside instead of walking through each other
    assert c.pos[0, 0, 0] > 3.0 and c.pos[0, 1, 0] < -3.0  # and both get past


def test_people_step_aside_from_a_low_drone_not_from_a_high_one():
    def lateral(drone_z: float) -> float:
        c = Crowd(
            np.array([[[-3.0, 0.0, 0.0]]]),
            np.array([[[1.2, 0.0, 0.0]]]),
            np.array([[[6.0, 0.0, 0.0]]]),
            np.full((1, 1), 1.2),
            np.ones((1, 1), dtype=bool),
        )
        drone = np.array([[0.0, 0.15, drone_z]])
        dev = 0.0
        for _ in range(80):
            c.step(0.05, drone_pos=drone)
            dev = max(dev, abs(float(c.pos[0, 0, 1])))
        return dev

    assert lateral(1.5) > 0.2
    assert lateral(4.5) < 0.5 * lateral(1.5)


def test_walkers_go_around_a_pillar():
    c = Crowd(
        np.array([[[-4.0, 0.05, 0.0]]]),
        np.array([[[1.2, 0.0, 0.0]]]),
        np.array([[[4.0, 0.05, 0.0]]]),
        np.full((1, 1), 1.2),
        np.ones((1, 1), dtype=bool),
    )
    cyl = np.array([[[0.0, 0.0, 0.5, 2.0]]])
    worst = np.inf
    for _ in range(200):
        c.step(0.05, cylinders=cyl, cylinders_mask=np.ones((1, 1), dtype=bool))
        worst = min(worst, float(np.hypot(*c.pos[0, 0, :2])) - 0.5)
    assert worst > 0.0  # never inside the pillar
    assert c.pos[0, 0, 0] > 3.0


def test_neighbour_searches_agree_and_respect_the_radius():
    rng = np.random.default_rng(3)
    pos = rng.uniform(-8, 8, size=(3, 120, 2))
    mask = rng.random((3, 120)) > 0.1
    i1, v1 = neighbours_dense(pos, mask, 2.5, 10)
    i2, v2 = neighbours_kdtree(pos, mask, 2.5, 10)
    np.testing.assert_array_equal(v1, v2)
    np.testing.assert_array_equal(np.where(v1, i1, -1), np.where(v2, i2, -1))
    e, a, k = np.nonzero(v1)
    d = np.linalg.norm(pos[e, a] - pos[e, i1[e, a, k]], axis=-1)
    assert np.all(d < 2.5) and np.all(mask[e, i1[e, a, k]]) and np.all(i1[e, a, k] != a)


def test_cutoff_forces_equal_all_pairs_forces_beyond_which_nothing_is_dropped():
    """With room for every neighbour, the cut-off crowd force equals the all-pairs force law
    restricted to pairs inside the cutoff, and what the cutoff drops is below 0.05 m/s²."""
    rng = np.random.default_rng(5)
    E, A = 2, 40
    pos = np.zeros((E, A, 3))
    pos[..., :2] = rng.uniform(-5, 5, size=(E, A, 2))
    vel = np.zeros((E, A, 3))
    vel[..., :2] = rng.normal(0, 1, size=(E, A, 2))
    goal = pos.copy()
    p = CrowdParams(max_neighbours=A)
    mask = np.ones((E, A), dtype=bool)
    idx, valid = neighbours_dense(pos[..., :2], mask, p.person_cutoff_m + p.skin_m, A)
    got = crowd_accel(pos, vel, goal, np.zeros((E, A)), mask, idx, valid, p)
    pair = fm.interaction_forces(
        pos,
        vel,
        pos,
        p.person,
        agent_height=1.8,
        other_height=1.8,
        mask=np.broadcast_to(~np.eye(A, dtype=bool), (E, A, A)),
    )
    dist = np.linalg.norm(pos[:, :, None, :2] - pos[:, None, :, :2], axis=-1)
    inside = (dist < p.person_cutoff_m)[..., None]
    expect = fm.goal_force(pos, vel, goal, p.person.k, 0.0, p.r_slow_m) + np.sum(pair * inside, axis=-2)
    expect[..., 2] = 0
    np.testing.assert_allclose(got, expect, atol=1e-12)
    dropped = np.linalg.norm(pair * ~inside, axis=-1)
    assert dropped.max() < p.negligible_mps2


def _short_run(world: World, steps: int):
    for _ in range(steps):
        world.step()
    return world


def test_batched_world_equals_single_experiment_runs():
    scn = load_scenario("sweep").with_density(0.2)
    seeds = [11, 12, 13]
    batch = _short_run(World(scn, experiments=3, seeds=seeds), 60)
    for i, s in enumerate(seeds):
        one = _short_run(World(scn, experiments=1, seeds=[s]), 60)
        np.testing.assert_allclose(one.drone_pos[0], batch.drone_pos[i], rtol=0, atol=1e-9)
        np.testing.assert_allclose(one.ped_pos[0], batch.ped_pos[i], rtol=0, atol=1e-9)
        np.testing.assert_allclose(one.human_pos[0], batch.human_pos[i], rtol=0, atol=1e-9)


def test_world_is_deterministic_from_the_seed_and_seeds_differ():
    scn = load_scenario("sweep").with_density(0.1)
    a = _short_run(World(scn, experiments=2, seeds=[1, 2]), 20)
    b = _short_run(World(scn, experiments=2, seeds=[1, 2]), 20)
    np.testing.assert_array_equal(a.ped_pos, b.ped_pos)
    np.testing.assert_array_equal(a.drone_pos, b.drone_pos)
    assert not np.allclose(a.ped_pos[0], a.ped_pos[1])


def test_world_arrays_have_the_documented_layout():
    w = World("plaza", experiments=2, drone="external")
    E, N = 2, w.scenario.pedestrians
    assert w.human_pos.shape == (E, 3) and w.ped_pos.shape == (E, N, 3) and w.ped_mask.shape == (E, N)
    assert w.cylinders.shape == (E, 3, 4) and w.boxes.shape == (E, 1, 6) and w.drone_pos.shape == (E, 3)
    sc = w.scene()
    assert sc.human_history.shape == (E, w.predictor.n_history, 2)
    assert sc.people_pos.shape == (E, N, 3) and sc.cylinders_mask.shape == (E, 3)


def test_history_is_resampled_at_the_predictor_step():
    scn = load_scenario("empty")
    w = World(scn, drone="external", predictor=ConstantVelocityPredictor(dt_s=0.4, n_history=6))
    for _ in range(40):
        w.step(drone_pos=[0.0, 8.0, 2.0])
    h = w.human_history()[0]
    steps = np.linalg.norm(np.diff(h, axis=0), axis=-1)
    np.testing.assert_allclose(steps, 0.4 * scn.human_speed_mps, rtol=0.05)
    np.testing.assert_allclose(h[-1], w.human_pos[0, :2])


def test_external_drone_is_taken_from_the_caller_and_people_react_to_it():
    scn = scenario_from_dict({"name": "t", "area": {"x": [-10, 10], "y": [-10, 10]},
                              "human": {"waypoints": [[-5, 0], [5, 0]], "loop": False}})
    w = World(scn, drone="external")
    with pytest.raises(ValueError, match="drone_pos"):
        w.step()
    dev = 0.0
    for _ in range(200):
        w.step(drone_pos=[0.0, 0.1, 1.0], drone_vel=[0.0, 0.0, 0.0])
        dev = max(dev, abs(float(w.human_pos[0, 1])))
    np.testing.assert_allclose(w.drone_pos[0], [0.0, 0.1, 1.0])
    assert dev > 0.1  # the human stepped around the hovering drone (it walks straight otherwise)
    assert w.human_pos[0, 0] > 3.0


@pytest.mark.parametrize("scenario", ["promenade", "plaza"])
def test_internal_drone_accompanies_the_human_in_the_demo_scenario(scenario):
    w = World(scenario, experiments=1)
    err, sep = [], np.inf
    for _ in range(int(30 / 0.05)):
        out = w.step()
        err.append(float(np.linalg.norm(w.drone_pos[0] - w.companion_point()[0])))
        sep = min(sep, float(out.nearest_person_m[0]))
    assert np.median(err[200:]) < 0.5  # 1.2 m to the left at 1.8 m, after take-off from the floor
    assert sep >= 0.5  # the separation floor holds


def test_scenarios_load_by_name_and_bad_keys_are_named():
    assert {"plaza", "crowd", "empty", "sweep"} <= set(shipped_scenarios())
    assert load_scenario("crowd").pedestrians > load_scenario("plaza").pedestrians > 0
    base = {"area": {"x": [0, 10], "y": [0, 10]}, "human": {"waypoints": [[1, 1], [9, 9]]}}
    assert scenario_from_dict(base).area_m2 == 100
    with pytest.raises(ScenarioError, match="obstacles.cylinders\\[0\\].radius"):
        scenario_from_dict(
            {**base, "obstacles": {"cylinders": [{"x": 1, "y": 1, "radius": "big", "height": 2}]}}
        )
    with pytest.raises(ScenarioError, match="^pedestrians.cout: unknown key"):
        scenario_from_dict({**base, "pedestrians": {"cout": 3}})
    with pytest.raises(ScenarioError, match="^colour: unknown key"):
        scenario_from_dict({**base, "colour": "red"})
    with pytest.raises(ScenarioError, match="outside the area"):
        scenario_from_dict({**base, "human": {"waypoints": [[1, 1], [20, 9]]}})
    with pytest.raises(ScenarioError, match="unknown scenario"):
        load_scenario("no-such-place")
    assert load_scenario("sweep").with_density(0.25).pedestrians == 36


def test_the_simulated_feed_puts_people_at_the_models_person_height():
    """The crowd, the feed's markers and the controller all use one person height h_p."""
    from asfm.daemon.model.params import ControllerParams
    from asfm.schemas import Keys
    from asfm.sim.feed import MocapFeed

    class NoVehicle:
        def true_state(self):
            return None

    h_p = ControllerParams().person_height_m
    assert CrowdParams().person_height_m == h_p
    frames = []
    feed = MocapFeed(load_scenario("promenade"), None, Keys(), NoVehicle(), noise_m=0.0, sink=frames.append)
    feed.tick(1 / 120)
    people = [b for b in frames[-1].bodies if b.kind in ("human", "pedestrian")]
    assert len(people) > 1 and {b.position[2] for b in people} == {h_p}


def _walk_past(params: CrowdParams, drone: np.ndarray | None, steps: int = 80) -> np.ndarray:
    """One walker from (−3, 0) to (6, 0) past a hovering drone; its track (steps, 3)."""
    c = Crowd(np.array([[[-3.0, 0.0, 0.0]]]), np.array([[[1.2, 0.0, 0.0]]]), np.array([[[6.0, 0.0, 0.0]]]),
              np.full((1, 1), 1.2), np.ones((1, 1), dtype=bool), params)
    track = []
    for _ in range(steps):
        c.step(0.05, **({} if drone is None else {"drone_pos": drone}))
        track.append(c.pos[0, 0].copy())
    return np.array(track)


def test_the_drone_reactions_are_one_mapping_the_scenario_names():
    from typing import get_args

    from asfm.sim.crowd import DRONE_REACTIONS, DroneReaction

    assert tuple(DRONE_REACTIONS) == get_args(DroneReaction) == ("weak", "attentive", "oblivious")
    assert CrowdParams.for_reaction("weak") == CrowdParams()  # today's default, field for field
    p = CrowdParams.for_reaction("attentive", max_neighbours=5)
    assert p.drone == p.person and p.max_neighbours == 5
    assert CrowdParams.for_reaction("oblivious").drone is None
    with pytest.raises(ValueError, match="unknown drone reaction 'shy'"):
        CrowdParams.for_reaction("shy")


def test_oblivious_pedestrians_walk_the_same_wherever_the_drone_is():
    p = CrowdParams.for_reaction("oblivious")
    alone = _walk_past(p, None)
    for drone in ([0.0, 0.15, 1.5], [-1.0, 0.0, 0.5], [2.0, -0.3, 1.8]):
        np.testing.assert_array_equal(_walk_past(p, np.array([drone])), alone)
    # The weak reaction does notice the same drone (so the comparison above can fail).
    assert not np.array_equal(_walk_past(CrowdParams(), np.array([[0.0, 0.15, 1.5]])), alone)


def test_attentive_pedestrians_step_further_aside_than_weak_ones():
    drone = np.array([[0.0, 0.15, 1.5]])
    weak = np.abs(_walk_past(CrowdParams.for_reaction("weak"), drone)[:, 1]).max()
    attentive = np.abs(_walk_past(CrowdParams.for_reaction("attentive"), drone)[:, 1]).max()
    assert 0.2 < weak < 0.35  # the drone–person set's step aside
    assert attentive > 1.5 * weak


def test_the_world_reacts_as_its_scenario_says_and_explicit_params_win():
    scn = load_scenario("plaza")
    assert scn.drone_reaction == "weak"
    kw = dict(experiments=2, predictor=ConstantVelocityPredictor())
    default, explicit = World(scn, **kw), World(scn, crowd_params=CrowdParams(), **kw)
    assert default.crowd_params == CrowdParams()
    for _ in range(60):
        default.step()
        explicit.step()
    np.testing.assert_array_equal(default.crowd.pos, explicit.crowd.pos)  # weak: bit for bit today's
    np.testing.assert_array_equal(default.drone_pos, explicit.drone_pos)
    assert World(scn.with_drone_reaction("oblivious"), **kw).crowd_params.drone is None
    att = World(scn.with_drone_reaction("attentive"), **kw).crowd_params
    assert att.drone == att.person
    mine = CrowdParams(max_neighbours=4)
    assert World(scn.with_drone_reaction("oblivious"), crowd_params=mine, **kw).crowd_params is mine
