"""Crowd statistics (asfm.sim.crowd_stats): the episode counter, the density estimator, speed and
resampling on synthetic tracks with known answers; one ETH/UCY file; a short simulated crowd
through the same code."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from asfm.sim import crowd_stats as cs

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "ethucy"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"ETH/UCY data not found at {DATA}")


def _pair(distances, dt=0.4) -> cs.Trajectories:
    """Person 0 stands at the origin, person 1 stands at x = distance each frame (NaN: absent)."""
    t, ids, x = [], [], []
    for k, d in enumerate(distances):
        t.append(k * dt), ids.append(0), x.append(0.0)
        if np.isfinite(d):
            t.append(k * dt), ids.append(1), x.append(float(d))
    t, ids, x = np.array(t), np.array(ids), np.array(x)
    return cs.Trajectories(t, ids, x, np.zeros_like(x), name="pair")


# -- episodes ---------------------------------------------------------------------------------


def test_an_episode_starts_below_the_threshold_and_ends_only_past_the_hysteresis():
    d = [1.0, 0.45, 0.55, 0.58, 0.45, 0.65, 0.45, np.nan, 0.45, 0.7]
    # in at 1; 0.55, 0.58, 0.45 stay inside 0.6; out at 0.65; in at 6; absent at 7 ends it; in at 8
    assert cs.episode_starts(np.array(d)).tolist() == [1, 6, 8]


def test_jitter_across_the_threshold_is_one_episode_and_a_near_miss_is_none():
    assert cs.episode_starts(np.array([0.49, 0.51, 0.49, 0.59, 0.49, 0.51] * 5)).tolist() == [0]
    assert cs.episode_starts(np.array([0.55, 0.52, 0.501, 0.6, 0.52])).size == 0  # never below 0.5
    assert cs.episode_starts(np.array([0.45, 0.61, 0.45, 0.61, 0.45])).tolist() == [0, 2, 4]


def test_the_trajectory_pipeline_counts_the_same_episodes_and_rates_them_per_person_minute():
    # person 1 is away for 1.6 s at frames 7–9 (resampling bridges gaps up to 1 s only)
    d = [1.0, 0.45, 0.55, 0.58, 0.45, 0.65, 0.45] + [np.nan] * 3 + [0.45, 0.7, 2.0, 0.3, 0.2, 0.3, 0.8]
    g = cs.resample(_pair(d))
    ep = cs.encounters(g)
    assert ep[:, 0].tolist() == [1, 6, 10, 13] and np.all(ep[:, 1:] == [0, 1])
    s = cs.measure(g)
    row = cs.summarize(s, bins=None)[0]
    person_min = (len(d) + np.isfinite(d).sum()) * 0.4 / 60.0
    assert row["episodes"] == 2 * 4  # once for each of the two people
    assert row["rate_per_person_min"] == pytest.approx(8 / person_min)
    # contact (< 0.3 m): frame 14 only, for both people; frames 13 and 15 are at 0.3 exactly
    assert row["contact_frac"] == pytest.approx(2 / (len(d) + np.isfinite(d).sum()))


def test_episodes_of_many_pairs_are_kept_apart():
    # three people on a line; 1 and 2 close twice, 0 and 1 once, 0 and 2 never
    x1 = [0.4, 3.0, 3.0, 0.45, 3.0]
    x2 = [5.0, 3.4, 5.0, 5.0, 3.45]
    t = np.repeat(np.arange(5) * 0.4, 3)
    ids = np.tile([0, 1, 2], 5)
    x = np.ravel(np.column_stack([np.zeros(5), x1, x2]))
    g = cs.resample(cs.Trajectories(t, ids, x, np.zeros_like(x)))
    ep = {tuple(r) for r in cs.encounters(g).tolist()}
    assert ep == {(0, 0, 1), (3, 0, 1), (1, 1, 2), (4, 1, 2)}


# -- density ----------------------------------------------------------------------------------


def _uniform_crowd(n: int, side: float, frames: int, seed: int = 0) -> cs.Trajectories:
    """n people uniform in a side × side square, each at a constant 1.2 m/s in a random direction,
    bouncing off the walls (which keeps the crowd uniform)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, side, (n, 2))
    a = rng.uniform(0, 2 * np.pi, n)
    v = 1.2 * np.column_stack([np.cos(a), np.sin(a)])
    t, ids, xy = [], [], []
    for k in range(frames):
        t.append(np.full(n, k * 0.4)), ids.append(np.arange(n)), xy.append(p.copy())
        p = p + v * 0.4
        for c in range(2):
            lo, hi = p[:, c] < 0, p[:, c] > side
            p[lo, c], p[hi, c] = -p[lo, c], 2 * side - p[hi, c]
            v[lo | hi, c] *= -1
    xy = np.concatenate(xy)
    return cs.Trajectories(np.concatenate(t), np.concatenate(ids), xy[:, 0], xy[:, 1])


@pytest.mark.parametrize("density", [0.07, 0.25])
def test_the_local_density_of_a_uniform_crowd_is_the_density_it_was_built_with(density):
    # 40 m × 40 m: over a hundred people even at 0.07 /m² (with a few dozen, one draw's
    # configuration alone moves the mean by ±6 %)
    side = 40.0
    n = int(round(density * side * side))
    g = cs.resample(_uniform_crowd(n, side, frames=200))
    w = cs.walkable_area(g)
    assert w.area_m2 == pytest.approx(side * side, rel=0.08)  # the square, found from the tracks
    rho = cs.local_density(g, w)
    built = (n - 1) / (side * side)  # others per m² as seen by one of them
    assert np.nanmean(rho) == pytest.approx(built, rel=0.06)
    # the walkable-area correction: no deficit at the walls, where half the disk is off the floor
    edge = np.any((g.pos < 1.0) | (g.pos > side - 1.0), axis=-1) & g.present
    assert np.nanmean(rho[edge]) == pytest.approx(built, rel=0.12)


def test_walkable_area_follows_the_floor_people_use_not_a_bounding_box():
    # an L of two 10 m × 3 m corridors: the bounding box is 100 m², the floor 51 m²
    rng = np.random.default_rng(3)
    t, ids, x, y = [], [], [], []
    for i in range(120):
        if i % 2:
            x0, y0 = rng.uniform(0, 10), rng.uniform(0, 3)
            path = np.column_stack([np.linspace(0, 10, 30), np.full(30, y0)])
        else:
            x0 = rng.uniform(0, 3)
            path = np.column_stack([np.full(30, x0), np.linspace(0, 10, 30)])
        t.append(np.arange(30) * 0.4), ids.append(np.full(30, i)), x.append(path[:, 0]), y.append(path[:, 1])
    g = cs.resample(cs.Trajectories(*(np.concatenate(a) for a in (t, ids, x, y))))
    assert cs.walkable_area(g).area_m2 == pytest.approx(51.0, rel=0.15)


# -- speed and resampling ------------------------------------------------------------------------


def test_speed_of_a_constant_velocity_track_is_its_speed_whatever_the_sampling():
    v = 1.3 * np.array([np.cos(0.5), np.sin(0.5)])
    for dt in (0.4, 0.05, 0.13):
        t = 0.07 + np.arange(int(20 / dt)) * dt
        p = np.array([2.0, -1.0]) + t[:, None] * v
        g = cs.resample(cs.Trajectories(t, np.zeros(t.size, dtype=int), p[:, 0], p[:, 1]))
        s = cs.speed(g)[:, 0]
        assert np.isnan(s[0]) and np.isnan(s[-1])  # no central difference at the ends
        assert np.allclose(s[1:-1], 1.3)


def _corner(radius_m: float, speed_mps: float = 1.2, dt: float = 0.05):
    """A walker along +x that turns 90° left on an arc of ``radius_m`` and walks on along +y."""
    s = np.arange(0.0, 20.0, speed_mps * dt)  # arc length: 8 m straight, the arc, then straight
    arc = 0.5 * np.pi * radius_m
    x = np.where(s < 8, s, np.where(s < 8 + arc, 8 + radius_m * np.sin((s - 8) / radius_m), 8 + radius_m))
    y = np.where(s < 8, 0.0, np.where(s < 8 + arc, radius_m * (1 - np.cos((s - 8) / radius_m)),
                                      radius_m + (s - 8 - arc)))
    t = s / speed_mps
    return cs.resample(cs.Trajectories(t, np.zeros(t.size, dtype=int), x, y))


def test_a_sharp_turn_is_found_once_with_its_size_and_a_peak_that_grows_as_the_corner_tightens():
    wide, tight = cs.turn_peaks(_corner(2.0)), cs.turn_peaks(_corner(0.8))
    assert wide.shape == tight.shape == (1, 2)
    assert np.isclose(tight[0, 1], np.pi / 2, atol=0.05) and np.isclose(wide[0, 1], np.pi / 2, atol=0.05)
    # v²/R = 0.72 m/s² on the wide arc, read within 5 %; the 1.6 s differences blur the tight
    # one (1.8 m/s²) but keep the order
    assert abs(wide[0, 0] / 0.72 - 1) < 0.05 and tight[0, 0] > 1.5 * wide[0, 0]
    # a corner too gentle for 60° within 3.2 s is no sharp turn
    assert cs.turn_peaks(_corner(4.0)).shape == (0, 2)
    straight = cs.resample(cs.Trajectories(np.arange(50) * 0.4, np.zeros(50, dtype=int),
                                           np.arange(50) * 0.5, np.zeros(50)))
    assert cs.turn_peaks(straight).shape == (0, 2)
    a = cs.acceleration(straight)[:, 0]
    assert np.allclose(a[np.isfinite(a)], 0.0) and np.isnan(a[:2]).all()


def test_resampling_puts_every_track_on_multiples_of_the_step_by_linear_interpolation():
    t = 0.13 + np.arange(200) * 0.05  # 0.13 … 10.08 s
    x, y = np.sin(t), 0.5 * t
    g = cs.resample(cs.Trajectories(t, np.full(t.size, 7), x, y))
    assert g.ids.tolist() == [7] and g.dt_s == 0.4
    assert np.allclose(g.t, np.arange(1, 26) * 0.4)  # 0.4 … 10.0: inside the track's span only
    assert np.allclose(g.pos[:, 0, 0], np.interp(g.t, t, x)) and np.allclose(g.pos[:, 0, 1], 0.5 * g.t)


def test_resampling_leaves_a_track_on_the_grid_unchanged_and_invents_nothing_across_a_gap():
    t = np.r_[np.arange(10), np.arange(20, 25)] * 0.4  # a 4 s hole
    x = np.arange(t.size, dtype=float)
    g = cs.resample(cs.Trajectories(t, np.zeros(t.size, dtype=int), x, -x))
    assert np.allclose(g.t, t) and np.array_equal(g.pos[:, 0, 0], x)  # frames nobody is in are dropped
    assert np.isnan(cs.speed(g)[9, 0]) and np.isnan(cs.speed(g)[10, 0])  # no difference across the hole


def test_smoothing_the_density_stays_inside_each_persons_track():
    g = cs.resample(_pair([1.0] * 6 + [np.nan] * 4 + [1.0] * 6))
    vals = np.where(g.present, 1.0, np.nan)
    vals[:, 1] = np.where(g.present[:, 1], np.arange(g.t.size, dtype=float), np.nan)
    out = cs.track_smooth(vals, g, 4.0)
    assert np.allclose(out[:, 0], 1.0)
    # person 1's two tracks are averaged apart: the first ends at frame 5, the second starts at 10
    assert out[5, 1] == pytest.approx(np.mean(np.arange(0, 6)))
    assert out[10, 1] == pytest.approx(np.mean(np.arange(10, 16)))


# -- real and simulated ------------------------------------------------------------------------


@pytest.mark.data
@needs_data
def test_an_ethucy_file_gives_walking_speeds_and_a_plausible_encounter_rate():
    tr = cs.read_ethucy(DATA / cs.ETHUCY_TEST["zara1"])
    g = cs.resample(tr)
    # already on the 0.4 s grid: resampling keeps every annotated position and adds none
    assert g.present.sum() == tr.t.size and np.isin(np.round(g.pos[g.present], 6), np.round(
        np.column_stack([tr.x, tr.y]), 6)).all()
    row = cs.summarize(cs.measure(g), bins=None)[0]
    assert 0.8 <= row["speed_median_mps"] <= 1.6
    assert 0.05 <= row["density_mean"] <= 0.2
    # The rate must be above zero (couples walk side by side on this pavement) and far below the
    # rate of walkers who did not avoid each other at all, 2·r·ρ·v_rel = 2 · 0.5 m · 0.1 /m² ·
    # 1.3 m/s ≈ 7.8 per minute: real people avoid most close passes.
    assert 0.5 <= row["rate_per_person_min"] <= 5.0
    assert row["contact_frac"] < 0.01  # people rarely come within 0.3 m
    assert 0.5 <= row["nn_median_m"] <= 2.0


@pytest.mark.data
@needs_data
def test_biwi_eth_walks_at_a_walking_pace_only_at_its_true_step():
    row = cs.summarize(cs.measure(cs.resample(cs.read_ethucy(DATA / cs.ETHUCY_TEST["eth"]))), None)[0]
    assert 1.1 <= row["speed_moving_median_mps"] <= 1.7
    nominal = cs.read_ethucy(DATA / cs.ETHUCY_TEST["eth"], step_s=0.4)
    row = cs.summarize(cs.measure(cs.resample(nominal)), None)[0]
    assert row["speed_moving_median_mps"] > 2.0  # at the nominal 0.4 s nobody walks that fast


def test_a_short_simulated_crowd_goes_through_the_same_analysis():
    seeds = [3, 4]
    trs = cs.simulate_crowd(0.14, seeds, duration_s=20.0)
    assert len(trs) == 2 and trs[0].ids.max() == 20  # 20 pedestrians and the human
    grids = [cs.resample(t) for t in trs]
    assert np.allclose(grids[0].t, np.arange(13, 51) * 0.4)  # 5 s warm-up dropped, 0.4 s steps
    w = cs.walkable_area(grids)
    assert 80.0 < w.area_m2 < 170.0  # the 12 m × 12 m arena, as far as 40 s of walking covers it
    row = cs.summarize(cs.pool([cs.measure(g, w) for g in grids]), bins=None)[0]
    assert 0.9 <= row["speed_median_mps"] <= 1.3  # desired speeds 1.2 ± 0.15 m/s, the human 1.1
    assert 0.1 <= row["density_mean"] <= 0.35
    assert row["episodes"] > 0 and row["nn_p10_m"] > 0.3
    # the same seeds walk the same crowd
    again = cs.resample(cs.simulate_crowd(0.14, seeds[:1], duration_s=20.0)[0])
    assert np.array_equal(again.pos, grids[0].pos, equal_nan=True)


def test_the_simulated_crowd_has_no_drone_to_react_to():
    from asfm.sim.crowd import CrowdParams

    a = cs.simulate_crowd(0.07, [5], duration_s=8.0)[0]  # the oblivious reaction: no drone force
    # the scenario's own reaction ("weak"), with the drone kept 100 km away: the same crowd
    b = cs.simulate_crowd(0.07, [5], duration_s=8.0, crowd_params=CrowdParams.for_reaction("weak"))[0]
    assert np.array_equal(a.x, b.x) and np.array_equal(a.y, b.y)


def test_every_sweep_level_on_the_sweeps_own_seeds_goes_through_one_walkable_area():
    levels, w = cs.simulated_levels((0.0, 0.07), lambda d: 2 if d else 1, duration_s=12.0)
    assert set(levels) == {0.0, 0.07}
    alone = cs.summarize(levels[0.0], bins=None)[0]  # density 0: the accompanied human alone
    assert alone["episodes"] == 0 and alone["density_mean"] == 0.0
    assert cs.sweep_seeds(1, 2) == [1_000_000, 1_000_001]  # level 1's seeds, as the sweep plans them
    # level 1 is the sweep's two experiments of that density, measured with the shared floor
    by_hand = cs.pool([cs.measure(cs.resample(t), w)
                       for t in cs.simulate_crowd(0.07, cs.sweep_seeds(1, 2), duration_s=12.0)])
    assert np.array_equal(levels[0.07].density, by_hand.density, equal_nan=True)
    assert np.array_equal(levels[0.07].episode_density, by_hand.episode_density)
    assert cs.balanced_experiments(0.07) == 22 and cs.balanced_experiments(0.35) == 5  # 240 / (N + 1)


def test_the_default_walkers_slow_down_with_local_density_as_real_people_do():
    """The speed–density relation on (the default) against off (the thesis's walkers), same seeds:
    the moving speed falls from the sparse to the dense level by much more with it."""
    from asfm.sim.crowd import CrowdParams

    def fall(params):
        v = []
        for d in (0.07, 0.35):
            trs = cs.simulate_crowd(d, [21, 22], duration_s=20.0, crowd_params=params)
            row = cs.summarize(cs.pool([cs.measure(cs.resample(t)) for t in trs]), None)[0]
            v.append(row["speed_moving_median_mps"])
        return v[1] / v[0]

    with_relation = fall(CrowdParams.for_reaction("oblivious"))
    without = fall(CrowdParams.for_reaction("oblivious", speed_density=False))
    assert with_relation < 0.85 and with_relation < without - 0.1
