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


def _walk_past(params: CrowdParams, drone: np.ndarray | None, steps: int = 80,
               human: bool = False) -> np.ndarray:
    """One walker from (−3, 0) to (6, 0) past a hovering drone; its track (steps, 3). A pedestrian
    (agent 1, agent 0 masked out) unless ``human`` (agent 0, the accompanied human)."""
    i = 0 if human else 1
    pos = np.zeros((1, 2, 3))
    pos[0, :, 0] = -3.0
    vel = np.zeros((1, 2, 3))
    vel[0, :, 0] = 1.2
    goal = np.zeros((1, 2, 3))
    goal[0, :, 0] = 6.0
    mask = np.zeros((1, 2), dtype=bool)
    mask[0, i] = True
    c = Crowd(pos, vel, goal, np.full((1, 2), 1.2), mask, params)
    track = []
    for _ in range(steps):
        c.step(0.05, **({} if drone is None else {"drone_pos": drone}))
        track.append(c.pos[0, i].copy())
    return np.array(track)


def test_the_drone_reactions_are_one_mapping_the_scenario_names():
    from typing import get_args

    from asfm.daemon.model.params import DRONE_PERSON
    from asfm.sim.crowd import DRONE_REACTIONS, DroneReaction

    assert tuple(DRONE_REACTIONS) == get_args(DroneReaction) == ("weak", "attentive", "oblivious")
    assert CrowdParams.for_reaction("attentive") == CrowdParams()  # the default, field for field
    p = CrowdParams.for_reaction("attentive", max_neighbours=20)
    assert p.drone == p.person and p.max_neighbours == 20
    assert CrowdParams.for_reaction("weak").drone == DRONE_PERSON
    assert CrowdParams.for_reaction("oblivious").drone is None
    for name in DRONE_REACTIONS:  # the reaction is the pedestrians'; the human keeps its own
        assert CrowdParams.for_reaction(name).human_drone == DRONE_PERSON
    with pytest.raises(ValueError, match="unknown drone reaction 'shy'"):
        CrowdParams.for_reaction("shy")


def test_the_default_crowd_is_the_calibrated_one():
    from asfm.daemon.model.params import DRONE_PERSON, PER_PER_ZANLUNGO
    from asfm.sim.crowd import PEDESTRIAN_FREE_SPEED_MPS, PER_PER_ETHUCY
    from asfm.sim.scenario import Pedestrians

    p = CrowdParams()
    assert p.person == PER_PER_ETHUCY != PER_PER_ZANLUNGO
    assert p.drone == p.person and p.human_drone == DRONE_PERSON  # attentive pedestrians
    assert p.speed_density and 0 < p.speed_floor < 1
    assert Pedestrians().drone_reaction == "attentive"
    assert Pedestrians().speed_mps == PEDESTRIAN_FREE_SPEED_MPS
    for name in shipped_scenarios():
        scn = load_scenario(name)
        assert scn.drone_reaction == "attentive", name
        assert scn.crowd.speed_mps == PEDESTRIAN_FREE_SPEED_MPS, name


def test_oblivious_pedestrians_walk_the_same_wherever_the_drone_is():
    p = CrowdParams.for_reaction("oblivious")
    alone = _walk_past(p, None)
    for drone in ([0.0, 0.15, 1.5], [-1.0, 0.0, 0.5], [2.0, -0.3, 1.8]):
        np.testing.assert_array_equal(_walk_past(p, np.array([drone])), alone)
    # The weak reaction does notice the same drone (so the comparison above can fail).
    drone = np.array([[0.0, 0.15, 1.5]])
    assert not np.array_equal(_walk_past(CrowdParams.for_reaction("weak"), drone), alone)
    # ... and so does the accompanied human among oblivious pedestrians: its own reaction
    assert not np.array_equal(_walk_past(p, drone, human=True),
                              _walk_past(p, None, human=True))


def test_attentive_pedestrians_step_further_aside_than_weak_ones():
    drone = np.array([[0.0, 0.15, 1.5]])
    weak = np.abs(_walk_past(CrowdParams.for_reaction("weak"), drone)[:, 1]).max()
    attentive = np.abs(_walk_past(CrowdParams.for_reaction("attentive"), drone)[:, 1]).max()
    assert 0.2 < weak < 0.35  # the drone–person set's step aside
    assert attentive > 1.5 * weak
    # the accompanied human steps aside as a weak pedestrian would, whatever the pedestrians do
    human = np.abs(_walk_past(CrowdParams.for_reaction("attentive"), drone, human=True)[:, 1]).max()
    assert human == pytest.approx(weak, abs=1e-9)


def test_the_human_and_a_pedestrian_at_one_spot_feel_their_own_drone_force():
    """Agent 0 (the human) uses ``human_drone``, the others the reaction's set: with the
    attentive reaction the two feel different drone forces at the same spot and velocity."""
    from asfm.daemon.model.params import DRONE_PERSON

    pos = np.zeros((1, 2, 3))
    pos[0, :, :2] = [1.0, 0.3]
    vel = np.zeros((1, 2, 3))
    vel[0, :, 0] = -1.0
    goal = pos.copy()
    goal[0, :, 0] = -5.0
    mask = np.ones((1, 2), dtype=bool)
    none = np.zeros((1, 2, 0), dtype=np.intp)  # no neighbour list: the drone's force alone differs

    def accel(p, drone=(0.0, 0.0, 1.6)):
        return crowd_accel(pos, vel, goal, np.full((1, 2), 1.2), mask, none, none.astype(bool), p,
                           drone_pos=np.array([drone]))[0]

    att = accel(CrowdParams.for_reaction("attentive"))
    assert np.linalg.norm(att[1] - att[0]) > 0.5  # the pedestrian is pushed more than the human
    same = accel(CrowdParams.for_reaction("attentive", human_drone=CrowdParams().person))
    np.testing.assert_array_equal(same[0], same[1])  # ... and only because of its own set
    np.testing.assert_array_equal(same[0], att[1])
    weak = accel(CrowdParams.for_reaction("weak"))
    np.testing.assert_array_equal(weak[0], weak[1])  # weak pedestrians react as the human does
    obl = accel(CrowdParams.for_reaction("oblivious"))
    far = accel(CrowdParams.for_reaction("oblivious"), drone=(1e5, 1e5, 1.6))
    np.testing.assert_array_equal(obl[1], far[1])  # no drone force on the pedestrian
    np.testing.assert_array_equal(obl[0], weak[0])  # the human's is the drone–person set
    assert not np.array_equal(obl[0], far[0])
    no_human = accel(CrowdParams.for_reaction("oblivious", human_drone=None))
    np.testing.assert_array_equal(no_human, far)
    assert CrowdParams().human_drone == DRONE_PERSON


def test_the_world_reacts_as_its_scenario_says_and_explicit_params_win():
    scn = load_scenario("plaza")
    assert scn.drone_reaction == "attentive"
    kw = dict(experiments=2, predictor=ConstantVelocityPredictor())
    default, explicit = World(scn, **kw), World(scn, crowd_params=CrowdParams(), **kw)
    assert default.crowd_params == CrowdParams()
    for _ in range(60):
        default.step()
        explicit.step()
    np.testing.assert_array_equal(default.crowd.pos, explicit.crowd.pos)  # attentive: the defaults
    np.testing.assert_array_equal(default.drone_pos, explicit.drone_pos)
    assert World(scn.with_drone_reaction("oblivious"), **kw).crowd_params.drone is None
    weak = World(scn.with_drone_reaction("weak"), **kw).crowd_params
    assert weak.drone == weak.human_drone
    mine = CrowdParams(max_neighbours=14)
    assert World(scn.with_drone_reaction("oblivious"), crowd_params=mine, **kw).crowd_params is mine


# -- the speed–density relation ------------------------------------------------------------------


def test_the_speed_factor_is_one_when_alone_falls_with_density_and_has_a_floor():
    p = CrowdParams()
    g = p.speed_factor(np.array([0.0, 0.05, 0.2, 0.4, 10.0]))
    assert g[0] == 1.0 and np.all(np.diff(g) <= 0) and g[2] < g[1] < 1.0
    assert g[-1] == p.speed_floor
    near_floor = p.speed_factor(p.speed_floor_density_per_m2 + 1e-9)  # within 1 % of (1 − g_min)
    assert p.speed_floor < near_floor <= p.speed_floor + 0.01 * (1 - p.speed_floor)
    np.testing.assert_array_equal(CrowdParams(speed_density=False).speed_factor(np.array([0.0, 2.0])), 1.0)
    # the neighbour list must not cap the perceived density below where g reaches its floor
    with pytest.raises(ValueError, match="max_neighbours"):
        CrowdParams(max_neighbours=2)


def _platoon(params: CrowdParams, steps: int = 120) -> tuple[float, float, Crowd]:
    """12 walkers in a 3 × 4 block 0.8 m apart, all heading east at 1.3 m/s to far goals; after
    ``steps`` of 0.05 s: (mean speed of the block [m/s], a lone walker's speed, the crowd). The
    lone walker (experiment 1, the same place, nobody else) is the empty crowd."""
    xy = np.array([(0.8 * i, 0.8 * j) for i in range(4) for j in range(3)])
    E, A = 2, len(xy)
    pos = np.zeros((E, A, 3))
    pos[:, :, :2] = xy
    vel = np.zeros((E, A, 3))
    vel[..., 0] = 1.3
    goal = pos.copy()
    goal[..., 0] += 100.0
    mask = np.ones((E, A), dtype=bool)
    mask[1, 1:] = False
    c = Crowd(pos, vel, goal, np.full((E, A), 1.3), mask, params)
    for _ in range(steps):
        c.step(0.05)
    v = np.linalg.norm(c.vel[..., :2], axis=-1)
    return float(v[0].mean()), float(v[1, 0]), c


def test_walkers_slow_down_in_a_dense_crowd_and_not_in_an_empty_one():
    from dataclasses import replace

    # Person forces made negligible so the block stays packed: the speed relation alone.
    soft = replace(CrowdParams().person, A=1e-3)
    block, lone, c = _platoon(CrowdParams(person=soft))
    free_block, free_lone, _ = _platoon(CrowdParams(person=soft, speed_density=False))
    assert lone == pytest.approx(1.3, abs=0.01)  # alone: the own desired speed
    assert free_lone == pytest.approx(lone, abs=1e-9)
    assert free_block == pytest.approx(1.3, abs=0.02)  # without the relation a block walks on at v0
    assert block < 0.7 * free_block  # with it, people packed 0.8 m apart slow down
    assert c.density[1, 0] == 0.0 and np.all(c.density[0] > 0.3)
    np.testing.assert_allclose(np.linalg.norm(c.vel[0, :, :2], axis=-1), c.desired_speed()[0], rtol=0.02)
    np.testing.assert_allclose(c.desired_speed()[0], 1.3 * CrowdParams().speed_factor(c.density[0]))
    # with the default forces too (the block spreads out a little as it walks)
    block, lone, _ = _platoon(CrowdParams())
    assert block < 0.95 * lone


def test_the_perceived_density_is_low_passed_in_time():
    """People appear around a walker: its perceived density follows with the time constant τ
    (63 % after τ, 99 % after 5τ); the first step starts it at the instantaneous value."""
    p = CrowdParams()
    n = 6
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=-1)  # at 1 m
    pos = np.zeros((1, n + 1, 3))
    pos[0, 1:, :2] = ring + 50.0  # far away at first
    c = Crowd(pos, np.zeros_like(pos), pos.copy(), np.zeros((1, n + 1)), np.ones((1, n + 1), dtype=bool), p)
    c.step(0.05)
    assert c.density[0, 0] == 0.0
    c.pos[0, 1:, :2] = ring  # they are here now
    c.goal = c.pos.copy()
    c._since_rebuild_s = np.inf  # (a Verlet rebuild at once: the test is the filter, not the list)
    rho = n / (np.pi * p.density_radius_m**2)
    steps_tau = round(p.density_tau_s / 0.05)

    def stay(steps):  # the others stand where they are (held: the repulsion would push them out)
        for _ in range(steps):
            c.step(0.05)
            c.pos[0, 1:, :2] = ring
            c.vel[:] = 0.0

    stay(steps_tau)
    assert c.density[0, 0] == pytest.approx(rho * (1 - np.exp(-1)), rel=0.02)
    stay(4 * steps_tau)
    assert c.density[0, 0] == pytest.approx(rho, rel=0.02)
    fresh = Crowd(c.pos, np.zeros_like(c.pos), c.pos.copy(), np.zeros((1, n + 1)), c.mask, p)
    fresh.step(0.05)
    assert fresh.density[0, 0] == pytest.approx(rho)  # no history: the instantaneous density


def test_slowed_walkers_feel_the_person_forces_scaled_by_their_speed_factor():
    """crowd_accel's person_scale multiplies the person–person force on each agent (not the goal
    or drone force); the crowd passes g(ρ̄)^p (repulsion_speed_exponent p)."""
    pos = np.zeros((1, 2, 3))
    pos[0, 1, 0] = 0.8
    vel = np.zeros((1, 2, 3))
    p = CrowdParams()
    mask = np.ones((1, 2), dtype=bool)
    idx, valid = neighbours_dense(pos[..., :2], mask, p.neighbour_radius_m, 4)
    drone = np.array([[0.0, 1.0, 1.5]])

    def acc(scale):
        return crowd_accel(pos, vel, pos.copy(), np.zeros((1, 2)), mask, idx, valid, p, drone_pos=drone,
                           person_scale=scale)

    full, half = acc(None), acc(np.full((1, 2), 0.5))
    no_drone = crowd_accel(pos, vel, pos.copy(), np.zeros((1, 2)), mask, idx, valid, p)
    alone = crowd_accel(pos[:, :1], vel[:, :1], pos[:, :1].copy(), np.zeros((1, 1)), mask[:, :1],
                        idx[:, :1, :0], valid[:, :1, :0], p, drone_pos=drone)
    person_force = full[0, 0] - alone[0, 0]  # agent 0's push from agent 1
    assert np.linalg.norm(person_force) > 0.5 and no_drone[0, 0, 0] < 0  # pushed away from x = 0.8
    np.testing.assert_allclose(half[0, 0], alone[0, 0] + 0.5 * person_force, atol=1e-12)


def _turner(desired_accel: float):
    """One walker at 1.2 m/s along +x whose goal is suddenly straight behind it."""
    params = CrowdParams(human_desired_accel_mps2=desired_accel)  # agent 0: the accompanied human
    return Crowd(np.array([[[0.0, 0.0, 0.0]]]), np.array([[[1.2, 0.0, 0.0]]]),
                 np.array([[[-8.0, 0.1, 0.0]]]), np.full((1, 1), 1.2), np.ones((1, 1), dtype=bool), params)


def test_a_walker_with_a_limited_desired_velocity_turns_back_gently():
    """CrowdParams' a_w (here the human's): the desired velocity moves at most a_w·dt a step, so a
    goal jumping behind the walker is a stop and a walk back at about a_w, not the classic
    walker's k·|Δv| (≈ 12 m/s² here)."""
    dt, a_w = 0.05, 0.8
    classic, gentle = _turner(0.0), _turner(a_w)
    a_classic = max(float(np.linalg.norm(classic.step(dt)[0, 0])) for _ in range(40))
    vd, acc = [], []
    for _ in range(200):
        acc.append(float(np.linalg.norm(gentle.step(dt)[0, 0])))
        vd.append(gentle.desired_vel[0, 0].copy())
    assert a_classic > 5.0
    steps = [float(np.linalg.norm(b - a)) for a, b in zip(vd, vd[1:], strict=False)]
    assert max(steps) <= a_w * dt + 1e-12
    # the walker's own acceleration lags its intention (relaxation k) and never exceeds it by much
    assert max(acc) <= 1.05 * a_w, max(acc)
    assert gentle.pos[0, 0, 0] < -2.0  # and it got there: walking back towards its goal
    assert gentle.vel[0, 0, 0] < -0.5


def test_the_classic_walker_is_unchanged_to_the_bit_and_keeps_no_desired_velocity():
    a = _turner(0.0)
    # the pedestrians' limit does not touch the accompanied human (agent 0)
    b = Crowd(a.pos, a.vel, a.goal, a.v0, a.mask,
              CrowdParams(desired_accel_mps2=0.5, human_desired_accel_mps2=0.0))
    c = Crowd(a.pos, a.vel, a.goal, a.v0, a.mask, CrowdParams(human_desired_accel_mps2=0.0))
    for _ in range(20):
        a.step(0.05)
        b.step(0.05)
        c.step(0.05)
    np.testing.assert_array_equal(a.pos, c.pos)
    np.testing.assert_array_equal(a.pos, b.pos)
    assert np.isnan(a.desired_vel).all()


def test_the_limited_desired_velocity_walks_the_same_on_both_paths():
    from asfm.sim import crowd_kernels

    if not crowd_kernels.ENABLED:
        pytest.skip("numba absent or ASFM_NO_JIT set: one path only")
    rng = np.random.default_rng(4)
    E, A = 2, 30
    pos = np.zeros((E, A, 3))
    pos[..., :2] = rng.uniform(-5, 5, (E, A, 2))
    vel = np.zeros((E, A, 3))
    vel[..., :2] = rng.normal(0, 0.8, (E, A, 2))
    goal = np.zeros((E, A, 3))
    goal[..., :2] = rng.uniform(-6, 6, (E, A, 2))
    mask = np.ones((E, A), dtype=bool)
    mask[1, -3:] = False
    p = CrowdParams(desired_accel_mps2=1.0, human_desired_accel_mps2=0.5)

    def walk(use_jit, humans=2):
        c = Crowd(pos, vel, goal, np.full((E, A), 1.3), mask, p, humans=humans)
        for _ in range(40):
            c.step(0.05, jit=use_jit)
        return c

    ref, other = walk(False), walk(True)
    np.testing.assert_allclose(other.pos, ref.pos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(other.desired_vel, ref.desired_vel, rtol=0, atol=1e-9)
    assert np.abs(ref.pos - pos)[mask].max() > 1.0
    # the pedestrians' and the humans' limits are their own: other humans, another walk
    assert np.abs(walk(True, humans=0).pos - other.pos).max() > 1e-3
    # and the forces alone (crowd_accel with the desired velocity given) agree too
    idx, valid = ref.nb_idx, ref.nb_valid
    args = (ref.pos, ref.vel, ref.goal, np.full((E, A), 1.3), mask, idx, valid, p)
    np.testing.assert_allclose(crowd_accel(*args, desired_vel=ref.desired_vel, jit=True),
                               crowd_accel(*args, desired_vel=ref.desired_vel, jit=False), rtol=0, atol=1e-12)
