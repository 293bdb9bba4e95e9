"""The companion performance metric against analytic cases, and the per-experiment figures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from asfm.sim.metrics import MetricAccumulator, MetricParams, companion_score, footprint_samples

FINE = MetricParams(samples=4000)
LEFT = math.pi / 2  # companion angle: the human's left


def _rho(drone, people=(), heading=0.0, params=FINE):
    ppl = np.array(people, dtype=float).reshape(-1, 3)
    return float(
        companion_score(
            np.array(drone, dtype=float),
            np.zeros(3),
            np.array(heading),
            ppl,
            np.ones(len(ppl), dtype=bool),
            LEFT,
            params,
        )
    )


def _lens_fraction(R: float, r: float, d: float) -> float:
    """Area of the intersection of circles of radii R and r at distance d, over π r²."""
    a = r * r * math.acos((d * d + r * r - R * R) / (2 * d * r))
    b = R * R * math.acos((d * d + R * R - r * r) / (2 * d * R))
    c = 0.5 * math.sqrt((-d + r + R) * (d + r - R) * (d - r + R) * (d + r + R))
    return (a + b - c) / (math.pi * r * r)


def test_samples_fill_the_footprint_evenly():
    pts = footprint_samples(2000, 0.25)
    r = np.hypot(pts[:, 0], pts[:, 1])
    assert r.max() <= 0.25
    assert abs(np.mean(r < 0.25 / math.sqrt(2)) - 0.5) < 0.01  # half the area inside r/√2


def test_drone_centred_in_the_companion_zone_scores_one():
    assert _rho([0.0, 1.3, 1.8]) == 1.0
    # Heading north: the companion side is west.
    assert _rho([-1.3, 0.0, 1.8], heading=math.pi / 2) == 1.0


def test_drone_straddling_the_humans_personal_space_loses_the_covered_part():
    expect = 1.0 - _lens_fraction(0.6, 0.25, 0.6)
    assert _rho([0.0, 0.6, 1.8]) == pytest.approx(expect, abs=0.01)
    assert 0.3 < expect < 0.7  # a real straddle, not a trivial case


def test_drone_outside_the_social_zone_scores_zero():
    assert _rho([4.0, 0.0, 1.8]) == 0.0
    assert _rho([0.0, 3.3, 1.8]) == 0.0


def test_out_of_the_height_band_the_companion_zone_counts_only_as_social_zone():
    assert _rho([0.0, 1.3, 3.0]) == 0.5
    assert _rho([0.0, 1.3, 0.5]) == 0.5


def test_wrong_side_counts_as_social_zone_and_other_peoples_space_as_nothing():
    assert _rho([0.0, -1.3, 1.8]) == 0.5  # the human's right
    assert _rho([0.0, 1.3, 1.8], people=[[0.0, 1.3, 0.0]]) == 0.0  # inside a pedestrian's space
    half = _rho([0.0, 1.3, 1.8], people=[[0.6, 1.3, 0.0]])
    assert half == pytest.approx(1.0 - _lens_fraction(0.6, 0.25, 0.6), abs=0.01)


def test_only_nearby_people_matter_and_far_crowds_do_not_change_the_score():
    far = [[10.0 + i, 10.0, 0.0] for i in range(30)]
    near = [[0.6, 1.3, 0.0]]
    assert _rho([0.0, 1.3, 1.8], people=near + far) == _rho([0.0, 1.3, 1.8], people=near)


def test_batched_scores_match_one_by_one():
    rng = np.random.default_rng(0)
    drones = np.concatenate([rng.uniform(-3, 3, (20, 2)), rng.uniform(0.5, 3, (20, 1))], axis=1)
    people = np.zeros((20, 12, 3))
    people[..., :2] = rng.uniform(-3, 3, (20, 12, 2))
    mask = rng.random((20, 12)) > 0.3
    heading = rng.uniform(-3, 3, 20)
    batch = companion_score(drones, np.zeros((20, 3)), heading, people, mask, LEFT, MetricParams())
    for i in range(20):
        one = companion_score(drones[i], np.zeros(3), heading[i], people[i], mask[i], LEFT, MetricParams())
        assert one == batch[i]


def test_accumulator_counts_episodes_time_and_separation():
    fence = ((-5.0, -5.0, 0.3), (5.0, 5.0, 4.0))
    acc = MetricAccumulator(1, fence, LEFT, MetricParams(settle_s=0.0))
    human = np.zeros((1, 3))
    none = np.zeros((1, 0, 3))
    none_mask = np.zeros((1, 0), dtype=bool)
    track = [0.45, 0.48, 0.55, 0.65, 0.4, 1.3, 1.3, 1.3]  # distance east of the human, at 1.8 m
    for i, x in enumerate(track):
        acc.update(
            0.1 * (i + 1), 0.1, np.array([[x, 0.0, 1.8]]), human, np.array([math.pi / 2]), none, none_mask
        )
    acc.update(1.0, 0.1, np.array([[6.0, 0.0, 1.8]]), human, np.array([math.pi / 2]), none, none_mask)
    acc.update(1.1, 0.1, np.array([[6.2, 0.0, 1.8]]), human, np.array([math.pi / 2]), none, none_mask)
    acc.update(1.2, 0.1, np.array([[4.0, 0.0, 1.8]]), human, np.array([math.pi / 2]), none, none_mask)
    acc.update(1.3, 0.1, np.array([[6.0, 0.0, 1.8]]), human, np.array([math.pi / 2]), none, none_mask)
    r = acc.results()
    assert r["floor_breaches"][0] == 2  # 0.45→0.55 is one episode (hysteresis), 0.4 a second
    assert r["geofence_exits"][0] == 2
    assert r["min_separation_m"][0] == pytest.approx(0.4)
    assert r["personal_space_time_s"][0] == pytest.approx(0.4)  # four samples closer than 0.6 m
    assert 0.0 < r["performance"][0] < 1.0


SETTLED = MetricParams(settle_s=0.0)


def _episodes(track, params=SETTLED):
    """Feed drone positions (x, y, z) beside a human standing at the origin; the figures."""
    acc = MetricAccumulator(1, ((-5.0, -5.0, 0.3), (5.0, 5.0, 4.0)), LEFT, params)
    none, none_mask = np.zeros((1, 0, 3)), np.zeros((1, 0), dtype=bool)
    for i, d in enumerate(track):
        acc.update(0.1 * (i + 1), 0.1, np.array([d], dtype=float), np.zeros((1, 3)), np.array([0.0]),
                   none, none_mask)
    return acc.results()


def test_a_drone_over_a_head_is_a_breach_and_an_overflight():
    # 0.3 m beside the human's axis, 0.6 m above the top of the 1.8 m segment: body distance
    # √(0.3² + 0.6²) = 0.67 m is above the 0.5 m floor, but the drone is over the head.
    r = _episodes([(0.3, 0.0, 2.4)] * 5 + [(1.5, 0.0, 2.4)] * 3)
    assert r["min_separation_m"][0] > MetricParams().separation_floor_m
    assert r["overflights"][0] == 1 and r["floor_breaches"][0] == 1
    # Without the overflight rule (radius 0) the same flight had no breach at all.
    r0 = _episodes([(0.3, 0.0, 2.4)] * 5, MetricParams(settle_s=0.0, overflight_radius_m=0.0))
    assert r0["overflights"][0] == 0 and r0["floor_breaches"][0] == 0


def test_a_drone_beside_a_person_at_the_same_distance_is_a_breach_not_an_overflight():
    r = _episodes([(0.3, 0.0, 1.5)] * 5 + [(1.5, 0.0, 1.5)] * 3)  # beside the segment, 0.3 m away
    assert r["floor_breaches"][0] == 1 and r["overflights"][0] == 0


def test_overflight_jitter_at_the_radius_or_the_head_counts_one_episode():
    # Horizontal jitter across 0.5 m at 2.4 m (body distance > floor + hysteresis throughout) and
    # height jitter across the 1.8 m top at 0.45 m: one episode each, then a second one.
    wobble = [(0.45, 0.0, 2.4), (0.55, 0.0, 2.4), (0.48, 0.0, 2.4), (0.58, 0.0, 2.4), (0.45, 0.0, 2.4)]
    r = _episodes(wobble + [(1.5, 0.0, 2.4)] + wobble)
    assert r["min_separation_m"][0] > 0.6
    assert r["overflights"][0] == 2 and r["floor_breaches"][0] == 2
    bob = [(0.2, 0.0, 1.85), (0.2, 0.0, 1.75), (0.2, 0.0, 1.82), (0.2, 0.0, 1.76)]
    r = _episodes(bob + [(0.2, 0.0, 1.5)] + bob)
    assert r["overflights"][0] == 2  # back to 1.5 m (below the top − 0.1 m) ends the first
    assert r["floor_breaches"][0] == 1  # the body distance stays below the floor: one breach


def _approach(drone_x, person_x, params=SETTLED):
    """The drone at (drone_x[i], 0, 1.5) and one pedestrian at (person_x[i], 0, 0), the human far
    away; 0.1 s apart. The figures."""
    acc = MetricAccumulator(1, ((-50.0, -50.0, 0.3), (50.0, 50.0, 4.0)), LEFT, params)
    human = np.array([[-20.0, 0.0, 0.0]])
    for i, (xd, xp) in enumerate(zip(drone_x, person_x, strict=True)):
        acc.update(0.1 * (i + 1), 0.1, np.array([[xd, 0.0, 1.5]]), human, np.array([0.0]),
                   np.array([[[xp, 0.0, 0.0]]]), np.ones((1, 1), dtype=bool))
    return acc.results()


def test_contacts_are_episodes_below_0_3_m_with_the_hysteresis():
    # 0.6 → 0.25 (a contact) → 0.35 (still within 0.3 + 0.1) → 0.2 → 0.45 (out) → 0.25 (a second)
    r = _approach([0.6, 0.25, 0.35, 0.2, 0.45, 0.25, 1.0], [0.0] * 7)
    assert r["contacts"][0] == 2
    assert r["floor_breaches"][0] == 1  # all of it inside floor + hysteresis: one breach
    r = _approach([1.0, 0.45, 0.4, 1.0], [0.0] * 4)
    assert r["contacts"][0] == 0 and r["floor_breaches"][0] == 1


def test_a_breach_is_the_drones_when_it_closed_the_gap_and_the_persons_when_they_did():
    # The drone flies at the standing person at 1 m/s: the drone closed it.
    r = _approach([1.0, 0.9, 0.8, 0.7, 0.6, 0.45, 0.45], [0.0] * 7)
    assert r["floor_breaches"][0] == 1 and r["breaches_drone_closed"][0] == 1
    # The person walks into the hovering drone: theirs.
    r = _approach([1.0] * 7, [0.0, 0.1, 0.2, 0.3, 0.4, 0.55, 0.55])
    assert r["floor_breaches"][0] == 1 and r["breaches_drone_closed"][0] == 0
    # Both move: the drone retreats at 0.2 m/s while the person comes at 1.5 m/s: theirs; the
    # drone at 1.5 m/s towards a person backing off at 0.2 m/s: the drone's.
    r = _approach([1.0 + 0.02 * i for i in range(7)], [0.15 * i for i in range(7)])
    assert r["floor_breaches"][0] == 1 and r["breaches_drone_closed"][0] == 0
    r = _approach([1.5 - 0.2 * i for i in range(7)], [-0.02 * i for i in range(7)])
    assert r["floor_breaches"][0] == 1 and r["breaches_drone_closed"][0] == 1


def _random_walk_run(jit: bool, seed: int = 7, E: int = 48, P: int = 9, steps: int = 160):
    """A batch of drones wandering among walking people, some masked, some flights over heads and
    out of the fence: every counter of the metric gets exercised."""
    rng = np.random.default_rng(seed)
    fence = ((-3.0, -3.0, 0.3), (3.0, 3.0, 2.4))
    acc = MetricAccumulator(E, fence, LEFT, MetricParams(settle_s=1.0), jit=jit)
    human = rng.uniform(-2, 2, (E, 3)) * [1, 1, 0] + [0, 0, 1.75]
    people = rng.uniform(-2.5, 2.5, (E, P, 3)) * [1, 1, 0] + [0, 0, 1.75]
    drone = human + rng.uniform(-1.5, 1.5, (E, 3)) * [1, 1, 0] + [0, 0, 1.5]
    mask = rng.random((E, P)) < 0.8
    heading = rng.uniform(-np.pi, np.pi, E)
    for i in range(steps):
        drone = drone + rng.normal(0, 0.12, (E, 3)) * [1, 1, 0.6]
        drone[:, 2] = np.clip(drone[:, 2], 0.2, 2.8)
        human = human + rng.normal(0, 0.05, (E, 3)) * [1, 1, 0]
        people = people + rng.normal(0, 0.06, (E, P, 3)) * [1, 1, 0]
        if i % 40 == 0:
            mask = rng.random((E, P)) < 0.8
        if i == 50:  # a drone on top of its human and one on a pedestrian: coincident bodies
            drone[0, :2] = human[0, :2]
            drone[1] = people[1, 0]
        heading = heading + rng.normal(0, 0.1, E)
        acc.update(0.05 * (i + 1), 0.05, drone, human, heading, people, mask)
    return acc.results()


@pytest.mark.skipif(not __import__("asfm.sim.crowd_kernels", fromlist=["ENABLED"]).ENABLED,
                    reason="numba off (ASFM_NO_JIT or not installed)")
@pytest.mark.parametrize("seed", [1, 7, 13])
def test_compiled_metric_matches_the_numpy_path(seed):
    ref = _random_walk_run(False, seed)
    got = _random_walk_run(True, seed)
    assert ref["floor_breaches"].sum() > 0 and ref["contacts"].sum() > 0  # the scene does exercise them
    assert ref["overflights"].sum() > 0 and ref["geofence_exits"].sum() > 0
    assert ref["breaches_drone_closed"].sum() > 0
    for key, want in ref.items():
        if want.dtype.kind == "f":
            np.testing.assert_allclose(got[key], want, rtol=0, atol=1e-12, err_msg=key)
        else:
            np.testing.assert_array_equal(got[key], want, err_msg=key)
