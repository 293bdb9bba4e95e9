"""Tracker: drops bad frames without crashing, robust velocity, resampled human history."""

import math

import numpy as np

from asfm.daemon.tracker import Tracker
from asfm.schemas import Body, Box, Cylinder, MocapFrame


def frame(seq, t, human=(0.0, 0.0, 1.7), drone=(1.0, 1.0, 1.8), extra=()):
    bodies = [Body(name="human", kind="human", position=human),
              Body(name="drone1", kind="drone", position=drone), *extra]
    return MocapFrame(seq=seq, stamp_s=t, bodies=bodies)


def test_old_repeated_and_nonfinite_frames_are_dropped_and_counted():
    tr = Tracker()
    assert tr.ingest(frame(5, 1.0), 1.0)
    assert not tr.ingest(frame(5, 1.01), 1.01)  # repeated
    assert not tr.ingest(frame(3, 1.02), 1.02)  # older
    # a non-finite body is left out of its frame; the rest of the frame is used
    assert tr.ingest(frame(6, 1.03, human=(math.nan, 0.0, 1.7), drone=(1.1, 1.0, 1.8)), 1.03)
    assert tr.ingest(frame(7, 1.04, drone=(0.0, math.inf, 1.0)), 1.04)
    assert not tr.ingest(MocapFrame(seq=8, stamp_s=math.nan, bodies=[]), 1.05)  # no usable stamp
    bad = [Body(name="human", kind="human", position=(math.nan, 0.0, 1.7)),
           Body(name="drone1", kind="drone", position=(1.0, 1.0, 1e9))]
    assert not tr.ingest(MocapFrame(seq=9, stamp_s=1.06, bodies=bad), 1.06)  # nothing usable
    c = tr.counters
    assert (c.frames, c.accepted, c.dropped_old, c.dropped_nonfinite, c.dropped_empty) == (7, 3, 2, 1, 1)
    assert c.bad_bodies == 4
    np.testing.assert_allclose(tr.human.pos, [0.0, 0.0, 1.7])  # the bad values never got in
    np.testing.assert_allclose(tr.drone.pos, [1.1, 1.0, 1.8])


def test_velocity_estimate_is_robust_to_noise_and_glitches():
    rng = np.random.default_rng(1)
    tr = Tracker(velocity_tau_s=0.08)
    rate = 120.0
    for i in range(360):
        t = i / rate
        p = np.array([1.2 * t, 0.3 * t, 1.7]) + rng.normal(0, 0.003, 3)
        if i == 200:
            p = p + np.array([5.0, 0.0, 0.0])  # a marker swap for one frame
        tr.ingest(frame(i, t, human=tuple(p)), t)
    v = tr.human.vel
    assert abs(v[0] - 1.2) < 0.15 and abs(v[1] - 0.3) < 0.15
    assert tr.counters.glitches == 1


def test_human_history_resampled_at_predictor_step():
    tr = Tracker(history_dt_s=0.4, history_len=6)
    for i in range(0, 400):
        t = i / 100.0
        tr.ingest(frame(i, t, human=(2.0 * t, -1.0, 1.7)), t)
    h = tr.human_history()
    assert h.shape == (6, 2)
    t_end = 3.99
    expected_x = 2.0 * (t_end - 0.4 * np.arange(5, -1, -1))
    np.testing.assert_allclose(h[:, 0], expected_x, atol=0.03)
    np.testing.assert_allclose(h[:, 1], -1.0)


def test_young_track_history_is_a_standing_start():
    tr = Tracker(history_dt_s=0.4, history_len=6)
    tr.ingest(frame(0, 0.0, human=(3.0, 4.0, 1.7)), 0.0)
    np.testing.assert_allclose(tr.human_history(), np.tile([3.0, 4.0], (6, 1)))


def test_scene_holds_people_and_obstacles_and_ages():
    tr = Tracker()
    extra = [Body(name="ped0", kind="pedestrian", position=(3.0, 0.0, 1.7)),
             Body(name="post", kind="obstacle", position=(5.0, 5.0, 0.0), shape=Cylinder(radius_m=0.4)),
             Body(name="ghost", kind="pedestrian", position=(9.0, 9.0, 1.7), valid=False)]
    tr.ingest(frame(1, 10.0, extra=extra), 10.0)
    sc = tr.scene(10.1)
    assert sc.people_pos.shape == (1, 3) and sc.cylinders.tolist() == [[5.0, 5.0, 0.4, 3.0]]
    assert tr.counters.invalid_bodies == 1
    assert math.isclose(tr.age_s("human", 10.25), 0.25)
    assert tr.age_s("nobody", 10.0) == math.inf
    assert tr.scene(12.0).people_pos.shape == (0, 3)  # unseen for > 1 s: forgotten


def test_obstacle_geometry_follows_the_obstacle_when_it_moves():
    tr = Tracker()
    for i, x in enumerate((5.0, 5.5, 6.0)):
        post = Body(name="post", kind="obstacle", position=(x, 2.0, 0.0), shape=Cylinder(radius_m=0.4))
        crate = Body(name="crate", kind="obstacle", position=(0.0, x, 0.0), shape=Box(size_m=(1.0, 2.0, 0.5)))
        tr.ingest(frame(i + 1, 10.0 + i, extra=[post, crate]), 10.0 + i)
    sc = tr.scene(12.0)
    assert sc.cylinders.tolist() == [[6.0, 2.0, 0.4, 3.0]]
    assert sc.boxes.tolist() == [[-0.5, 5.0, 0.0, 0.5, 7.0, 0.5]]


def test_a_scenarios_obstacles_reach_the_scene_as_the_scenario_has_them():
    """The simulated feed's obstacle bodies, through the wire, give the tracker's scene exactly
    the scenario's rows, a raised box (a beam people walk under) included: its bottom height once
    got lost on the way."""
    from asfm.schemas import decode, encode
    from asfm.sim.feed import obstacle_bodies
    from asfm.sim.scenario import load_scenario, scenario_from_dict

    base = load_scenario("plaza")
    raw = {"area": {"x": list(base.x_bounds), "y": list(base.y_bounds)},
           "human": {"waypoints": [[2.0, 2.0], [8.0, 8.0]]},
           "obstacles": {"boxes": [{"min": [3.0, 3.0, 2.1], "max": [4.0, 5.0, 2.6]},
                                   {"min": [6.0, 1.0, 0.0], "max": [7.0, 2.0, 1.0]}],
                         "cylinders": [{"x": 5.0, "y": 8.0, "radius": 0.3, "height": 2.0}]}}
    scn = scenario_from_dict(raw)
    bodies = decode(MocapFrame, encode(MocapFrame(seq=1, stamp_s=1.0, bodies=obstacle_bodies(scn)))).bodies
    tr = Tracker()
    tr.ingest(frame(1, 1.0, extra=bodies), 1.0)
    sc = tr.scene(1.0)
    np.testing.assert_allclose(sc.boxes, scn.box_array())
    np.testing.assert_allclose(sc.cylinders, scn.cylinder_array())
    assert sc.boxes[0, 2] == 2.1


def test_bodies_joining_leaving_and_turning_invalid_between_frames():
    """The slot map is cached per list of bodies; every change of that list must show."""
    tr = Tracker()
    ped = [Body(name=f"p{i}", kind="pedestrian", position=(float(i), 3.0, 1.7)) for i in range(3)]
    tr.ingest(frame(1, 1.0, extra=ped), 1.0)
    assert tr.scene(1.0).people_pos[:, 0].tolist() == [0.0, 1.0, 2.0]
    # p1 leaves, p3 joins in front (a new order), p0 is flagged invalid with a wild position
    moved = [Body(name="p3", kind="pedestrian", position=(7.0, 3.0, 1.7)),
             Body(name="p0", kind="pedestrian", position=(99.0, 3.0, 1.7), valid=False),
             Body(name="p2", kind="pedestrian", position=(2.5, 3.0, 1.7))]
    tr.ingest(frame(2, 1.1, extra=moved), 1.1)
    assert sorted(tr.scene(1.1).people_pos[:, 0].tolist()) == [0.0, 1.0, 2.5, 7.0]  # p0, p1 still recent
    assert sorted(tr.scene(2.05).people_pos[:, 0].tolist()) == [2.5, 7.0]  # p0, p1 unseen for > 1 s
    assert tr.counters.invalid_bodies == 1
    # p2 kept its own track through the reordering: 0.5 m in 0.1 s, low-passed from rest
    np.testing.assert_allclose(tr.tracks["p2"].vel, [(1 - math.exp(-0.1 / 0.08)) * 5.0, 0.0, 0.0])
    np.testing.assert_allclose(tr.tracks["p3"].vel, 0.0)  # new: no velocity yet


def test_history_survives_many_buffer_wraps_and_restarts_after_a_gap():
    tr = Tracker(history_dt_s=0.4, history_len=6)
    for i in range(6000):  # 60 s at 100 Hz: the history buffer wraps many times
        t = i / 100.0
        tr.ingest(frame(i, t, human=(1.5 * t, 0.5 * t, 1.7)), t)
    h = tr.human_history()
    t_end = 59.99
    ts = t_end - 0.4 * np.arange(5, -1, -1)
    np.testing.assert_allclose(h, np.c_[1.5 * ts, 0.5 * ts], atol=1e-9)
    tr.ingest(frame(7000, 70.0, human=(0.0, 0.0, 1.7)), 70.0)  # seen again after a 10 s gap
    np.testing.assert_allclose(tr.human_history(), np.zeros((6, 2)))  # a fresh standing start
