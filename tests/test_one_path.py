"""One safety path: the ASFM step, the APF step (with the daemon's guards) and HOLD all go
through ``controller.shape_and_guard``, so on any scene where a guard decides, they decide the
same. Random scenes, seeded."""

import dataclasses
import math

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
    r[0] = rng.uniform(0.1, PARAMS.guards.separation_floor_m - 0.02)  # inside the floor itself
    people = np.c_[drone[0] + r * np.cos(ang), drone[1] + r * np.sin(ang), np.zeros(n)]
    sc = scene(rng, drone, people)
    a, p, h = three(sc)
    assert a.floor_active and p.floor_active and h.floor_active
    np.testing.assert_allclose(p.velocity, a.velocity, atol=1e-12)
    np.testing.assert_allclose(h.velocity, a.velocity, atol=1e-12)
    # at escape_speed_mps, or as fast as the fastest of them walking its way (all are inside the
    # reach) within the command's speed limit
    g, speed = PARAMS.guards, np.linalg.norm(a.velocity)
    chase = max(0.0, float((sc.people_vel @ (a.velocity / speed)).max()))
    assert speed == pytest.approx(max(g.escape_speed_mps, min(chase, PARAMS.shaping.max_speed_h_mps)))


@pytest.mark.parametrize("seed", range(30))
def test_in_the_floors_band_each_keeps_part_of_its_way_and_all_move_out(seed):
    """One person between the floor and its reach, at depth δ: the ASFM, the APF and HOLD each
    keep (1 − δ) of their own command (floor_band_keeps_course) and all move out at least at
    escape_speed_mps·δ, or as fast as the person follows."""
    rng = np.random.default_rng(100 + seed)
    g = PARAMS.guards
    drone = np.r_[rng.uniform(-5, 5, 2) + 10.0, rng.uniform(0.5, 1.7)]
    ang, r = rng.uniform(0, 2 * np.pi), rng.uniform(g.separation_floor_m + 0.02, g.floor_reach_m - 0.02)
    people = [[drone[0] + r * np.cos(ang), drone[1] + r * np.sin(ang), 0.0]]
    sc = scene(rng, drone, people)
    depth = (g.floor_reach_m - r) / (g.floor_reach_m - g.separation_floor_m)
    out_dir = np.array([-np.cos(ang), -np.sin(ang), 0.0])
    chase = max(0.0, float(sc.people_vel[0] @ out_dir))
    for o in three(sc):
        assert o.floor_active
        assert o.velocity @ out_dir >= max(g.escape_speed_mps * depth, chase) - 1e-9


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
    ref = shape_and_guard(np.zeros(3), sc, st.shaping, PARAMS, ppl, n[0], d[0], mask)
    np.testing.assert_array_equal(h.velocity, ref.velocity)
    assert (h.floor_active, h.approach_limited, h.fence_clamped) == (
        ref.floor_active, ref.approach_limited, ref.fence_clamped)


# -- one scene: the daemon's tracker and the simulated world build the same Scene ---------------


def _frames_of(world, obstacles, i):
    """The world's ground truth now as the mocap frame the daemon would receive (no noise)."""
    from asfm.schemas import Body, MocapFrame

    def pose(p):
        return tuple(float(c) for c in p)

    bodies = [Body(name="human", kind="human", position=pose(world.human_pos[0])),
              Body(name="drone1", kind="drone", position=pose(world.drone_pos[0]))]
    bodies += [Body(name=f"ped{j}", kind="pedestrian", position=pose(p))
               for j, p in enumerate(world.ped_pos[0]) if world.ped_mask[0, j]]
    return MocapFrame(seq=i, stamp_s=world.t, source="sim", bodies=bodies + obstacles)


def test_tracker_and_world_build_the_same_scene_from_the_same_trajectories():
    """The world (drone flown by the controller) steps at a mocap rate; every step its truth goes
    through the live Tracker as a frame. Once the history span is filled, both scenes agree:
    positions and obstacles exactly, the resampled history within the tracker's store spacing
    (a sample every dt_p/8: linear-interpolation error ≤ a·s²/8 for s ≤ dt_p/4), velocities
    within the tracker's low-pass lag (≤ (τ + dt)·a for accelerations up to a)."""
    from asfm.daemon.model.scene import history_span_s
    from asfm.daemon.tracker import Tracker
    from asfm.sim.feed import obstacle_bodies
    from asfm.sim.world import World

    dt = 0.01
    w = World("plaza", 1, seeds=[3], dt_s=dt)
    p = w.predictor
    tr = Tracker(history_dt_s=p.dt_s, history_len=max(p.n_history, 2))
    obstacles = obstacle_bodies(w.scenario)
    span = history_span_s(p.dt_s, p.n_history)
    err: dict[str, float] = {}
    a_max, a_human, prev = 0.0, 0.0, None
    for i in range(int(round((span + 3.0) / dt))):
        tr.ingest(_frames_of(w, obstacles, i), w.t)
        a, b = tr.scene(w.t), w.scene()
        v = np.concatenate([w.human_vel[0][None], w.ped_vel[0][w.ped_mask[0]], w.drone_vel[0][None]])
        if prev is not None:
            acc = np.linalg.norm(v - prev, axis=-1) / dt
            a_max, a_human = max(a_max, float(acc.max())), max(a_human, float(acc[0]))
        prev = v
        if w.t > span + 0.2:
            for k in ("drone_pos", "human_pos", "people_pos", "cylinders", "boxes", "human_history",
                      "human_vel", "people_vel", "drone_vel"):
                mine = getattr(b, k)[0]
                if k.startswith("people"):
                    mine = mine[w.ped_mask[0]]
                assert getattr(a, k).shape == mine.shape, k
                err[k] = max(err.get(k, 0.0), float(np.abs(getattr(a, k) - mine).max(initial=0.0)))
        w.step()
    assert w.N > 0 and len(w.scenario.cylinders) > 0 and len(w.scenario.boxes) > 0  # all kinds compared
    for k in ("drone_pos", "human_pos", "people_pos", "cylinders", "boxes"):
        assert err[k] <= 1e-12, (k, err[k])
    s = p.dt_s / 4
    assert err["human_history"] <= a_human * s * s / 8 + 1e-9, err["human_history"]
    tol_v = (tr.velocity_tau_s + dt) * a_max
    for k in ("human_vel", "people_vel", "drone_vel"):
        assert err[k] <= tol_v, (k, err[k], tol_v)


def test_world_history_is_the_tracker_resampler_on_its_ring():
    """The world's history is resample_history of its ring (oldest first, ending now); the
    batched resampler is np.interp of each track, as the one-track path the tracker takes."""
    from asfm.daemon.model.scene import resample_history
    from asfm.sim.world import World

    rng = np.random.default_rng(5)
    times = np.cumsum(rng.uniform(0.01, 0.2, 40))
    xy = rng.normal(0.0, 2.0, (3, 40, 2))
    h = resample_history(times, xy, 0.4, 8)
    tq = times[-1] - 0.4 * np.arange(7, -1, -1)
    for e in range(3):
        ref = np.c_[np.interp(tq, times, xy[e, :, 0]), np.interp(tq, times, xy[e, :, 1])]
        np.testing.assert_allclose(h[e], ref, atol=1e-12)
        np.testing.assert_allclose(resample_history(times, xy[e], 0.4, 8), h[e], atol=1e-12)  # 1 track
    # before the first sample: the oldest position held (a standing start)
    young = resample_history(times[-3:], xy[:, -3:], 0.4, 8)
    np.testing.assert_array_equal(young[:, :-2], np.repeat(xy[:, -3:-2], 6, axis=1))
    one = resample_history(times[:1], xy[:, :1], 0.4, 8)
    np.testing.assert_allclose(one, np.repeat(xy[:, :1], 8, axis=1))

    w = World("promenade", 2, drone="external")
    for _ in range(90):
        w.step(drone_pos=[0.0, 0.0, 5.0])
    hist = w.human_history()
    assert hist.shape == (2, w.predictor.n_history, 2)
    np.testing.assert_array_equal(hist[:, -1], w.human_pos[:, :2])  # ends now


def test_world_flies_to_the_controllers_own_companion_point_and_heading():
    """No second heading in the world: it is the controller's state; the drone starts on the
    companion point of the controller's formula."""
    from asfm.daemon.model.companion import companion_point
    from asfm.sim.world import World

    w = World("sweep", 3)  # no fixed drone start: the drone is placed on its post
    cp = w.params.companion
    start = companion_point(w.human_pos[:, :2], w.human_heading, cp)
    np.testing.assert_allclose(w.drone_pos[:, :2], start[:, :2], atol=1e-12)
    for _ in range(20):
        before = w.human_pos[:, :2].copy()
        out = w.step()
        assert w.human_heading is w.ctrl_state.heading
        np.testing.assert_array_equal(companion_point(before, w.human_heading, cp), out.companion)
    # external drone (no controller): the same rule, so the heading turns at most ω_max·dt per step
    w = World("plaza", 2, drone="external")
    turn = 0.0
    for _ in range(400):
        h0 = w.human_heading.copy()
        w.step(drone_pos=[0.0, 0.0, 5.0])
        turn = max(turn, float(np.abs(np.remainder(w.human_heading - h0 + np.pi, 2 * np.pi) - np.pi).max()))
    assert 0.0 < turn <= cp.heading_rate_max_radps * w.dt_s + 1e-12


# -- the approach envelope on the command sent (guards.approach_hard_brake_mps2) ----------------


def _fast_towards_a_person(rng, hard_brake):
    """A drone flying 2 m/s east at head height with its shaper at that speed; a walker 1.3 m
    ahead, standing. Returns the guarded output of one tick with the target still 2 m/s east."""
    from asfm.daemon.controller import people_with_human, shape_and_guard
    from asfm.daemon.model import forces as fm

    params = dataclasses.replace(PARAMS, guards=dataclasses.replace(PARAMS.guards,
                                                                    approach_hard_brake_mps2=hard_brake))
    drone = np.array([10.0, 0.0, 1.8])
    sc = scene(rng, drone, [[11.3, 0.0, 0.0]], human=np.array([8.0, 3.0, 0.0]))
    sc = dataclasses.replace(sc, drone_vel=np.array([2.0, 0.0, 0.0]), people_vel=np.zeros((1, 3)),
                             human_vel=np.zeros(3))
    st = ControllerState.initial(sc, params)
    shaping = dataclasses.replace(st.shaping, vel=np.array([2.0, 0.0, 0.0]), acc=np.zeros(3))
    ppl, mask = people_with_human(sc)
    n, d = fm.pair_geometry(drone[None, :], 0.0, ppl, params.person_height_m, shaping.vel[None, :])
    g = shape_and_guard(np.array([2.0, 0.0, 0.0]), sc, shaping, params, ppl, n[0], d[0], mask)
    return g, params, float(d[0, 1])


def test_the_command_sent_closes_no_faster_than_the_envelope_at_the_vehicles_braking():
    """The first envelope cuts the shaper's target, but the shaper slows down at its acceleration
    and jerk limits: one tick later the command still closes at almost 2 m/s. The envelope on the
    command sent holds it to the stopping speed at approach_hard_brake_mps2, the cut given back
    sideways (the closing speed limit holds: the push is ⟂ to the line)."""
    g_off, p, r = _fast_towards_a_person(np.random.default_rng(0), 0.0)
    gp = p.guards
    room = r - gp.separation_floor_m - gp.approach_buffer_m
    assert 0.0 < room < 1.0
    u_hard = math.sqrt(2 * 1.2 * room)
    assert g_off.velocity[0] > u_hard + 0.5  # the shaper alone: still ≈ 1.9 m/s at the walker
    g_on, _, _ = _fast_towards_a_person(np.random.default_rng(0), 1.2)
    assert g_on.velocity[0] == pytest.approx(u_hard, abs=1e-9)
    assert abs(g_on.velocity[1]) > 0.5  # the cut, sideways (give way)
    assert g_on.approach_limited and not g_on.floor_active
    # the shaper carries on from the cut command (no restart at rest)
    np.testing.assert_allclose(g_on.shaper_vel, g_on.velocity, atol=1e-12)


def test_the_envelope_on_the_command_leaves_a_steady_command_inside_the_first_curve_alone():
    """A drone already flying a command the first envelope allows (the shaper at it, at rest
    acceleration) near one walker: the second envelope, at a harder braking, never acts — the
    command is the same to the bit with it on or off."""
    from asfm.daemon.controller import _others, people_with_human, shape_and_guard
    from asfm.daemon.model import forces as fm
    from asfm.daemon.model.guards import approach_limit

    off = dataclasses.replace(PARAMS, guards=dataclasses.replace(PARAMS.guards, approach_hard_brake_mps2=0.0))
    cut = 0
    for seed in range(40):
        rng = np.random.default_rng(900 + seed)
        drone = np.r_[rng.uniform(-8, 8, 2), 1.5]
        walker = np.r_[drone[:2] + rng.uniform(-2.5, 2.5, 2), 0.0]
        sc = scene(rng, drone, [walker], human=np.r_[drone[:2] + [6.0, 6.0], 0.0])
        ppl, mask = people_with_human(sc)
        st = ControllerState.initial(sc, PARAMS)
        n, d = fm.pair_geometry(drone[None, :], 0.0, ppl, PARAMS.person_height_m, st.shaping.vel[None, :])
        pv = np.concatenate([sc.human_vel[None, :], sc.people_vel])
        wanted = np.r_[rng.uniform(-2, 2, 2), 0.0]
        target, braked = approach_limit(wanted, n[0], d[0], mask, PARAMS.guards, pv,
                                        drone[:2] - sc.human_pos[:2], _others(mask))
        cut += bool(braked)
        shaping = dataclasses.replace(st.shaping, vel=target, acc=np.zeros(3))
        a = shape_and_guard(target, sc, shaping, PARAMS, ppl, n[0], d[0], mask)
        b = shape_and_guard(target, sc, shaping, off, ppl, n[0], d[0], mask)
        np.testing.assert_array_equal(a.velocity, b.velocity)
        np.testing.assert_array_equal(a.shaper_acc, b.shaper_acc)
    assert cut >= 5  # the first envelope did cut in some of them


def test_past_a_stranger_the_target_is_slowed_on_the_ramp_and_its_own_human_does_not_count():
    """v_cap(d) = v_s + (v_h − v_s)·clip((d − R)/R, 0, 1): within R of a pedestrian's body the
    target flies at most v_s horizontally, from 2R on it is left alone (to the bit), the direction
    and the vertical kept; the accompanied human (person 0) does not slow the drone."""
    from asfm.daemon.controller import _others, people_with_human, shape_and_guard
    from asfm.daemon.model import forces as fm
    from asfm.daemon.model.guards import stranger_speed_cap

    gp = PARAMS.guards
    vs, R, vh = gp.stranger_speed_mps, gp.stranger_radius_m, PARAMS.shaping.max_speed_h_mps
    assert 0 < vs < vh
    v = np.array([[2.4, 0.0, 0.3], [0.0, -2.4, 0.0], [0.8, 0.8, 0.0], [2.4, 0.0, 0.0]])
    d = np.array([0.5 * R, 1.5 * R, 0.2 * R, 2.0 * R])
    out, capped = stranger_speed_cap(v, d, gp, vh)
    assert capped.tolist() == [True, True, False, False]
    np.testing.assert_allclose(out[0], [vs, 0.0, 0.3])  # inside R: v_s, the climb kept
    np.testing.assert_allclose(out[1], [0.0, -(vs + 0.5 * (vh - vs)), 0.0])  # half-way up the ramp
    np.testing.assert_array_equal(out[2], v[2])  # already slower than v_s
    np.testing.assert_array_equal(out[3], v[3])  # at 2R: no cap
    slow = v[2:]
    assert stranger_speed_cap(slow, d[2:], gp, vh)[0] is slow  # nothing capped: the input itself

    # In the step: a stranger 0.5 m from the drone slows a fast target; the same person as the
    # accompanied human does not (the companion goal places the drone beside them).
    rng = np.random.default_rng(5)
    drone = np.array([0.0, 0.0, 1.5])
    near = np.array([0.0, 0.9, 0.0])  # body distance ≈ 0.9 − 0.25 < R
    far_human = np.array([8.0, 8.0, 0.0])
    off = dataclasses.replace(PARAMS, guards=dataclasses.replace(gp, stranger_speed_mps=0.0))
    target = np.array([2.2, 0.0, 0.0])  # along x: not closing on the walker at +y
    for human, people, capped in ((far_human, [near], True), (near, [], False)):
        sc = scene(rng, drone, people, human=human)
        ppl, mask = people_with_human(sc)
        st = ControllerState.initial(sc, PARAMS)
        shaping = dataclasses.replace(st.shaping, vel=target.copy(), acc=np.zeros(3))
        n, d_ = fm.pair_geometry(drone[None, :], 0.0, ppl, PARAMS.person_height_m, shaping.vel[None, :])
        a = shape_and_guard(target, sc, shaping, PARAMS, ppl, n[0], d_[0], mask)
        b = shape_and_guard(target, sc, shaping, off, ppl, n[0], d_[0], mask)
        assert bool(_others(mask)[1:].all())
        if capped:
            # the shaper turns down towards the cap at its acceleration limit; off, it holds 2.2 m/s
            assert a.shaper_acc[0] < -0.1 and a.shaper_vel[0] < b.shaper_vel[0] - 0.005
            assert a.approach_limited and not b.approach_limited  # reported as the approach guard
            np.testing.assert_allclose(b.shaper_vel, target)
        else:
            np.testing.assert_array_equal(a.velocity, b.velocity)
