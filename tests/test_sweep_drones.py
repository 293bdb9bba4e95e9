"""Several companions in the batched world and the sweep (issue #27): N drones flown by the
daemon's one controller step, each seeing the others; the crossing layouts; the drone–drone
figures; reproducibility; the single-drone path untouched."""

from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np
import pytest

from asfm.cli.main import main
from asfm.daemon.model.params import CompanionParams, ControllerParams
from asfm.sim.crowd import Crowd, CrowdParams, crowd_accel, find_neighbours
from asfm.sim.metrics import DroneMetricAccumulator, MetricParams
from asfm.sim.scenario import load_scenario
from asfm.sim.sweep import DRONE_RESULT_FIELDS, RESULT_FIELDS, BatchSpec, run_batch, run_sweep
from asfm.sim.world import World, crossing_routes

PARAMS = ControllerParams()
SEP = PARAMS.guards.drone_separation_m


def _read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _unguarded(c: ControllerParams = PARAMS) -> ControllerParams:
    """The drones blind to each other: no drone force, no drone envelope, separation or wash, and
    no give-way to people either (which alone keeps a head-on pair ~1.5 m apart, each giving way
    to the other's human)."""
    g = dataclasses.replace(c.guards, drone_separation_m=0.0, drone_buffer_m=0.0, downwash_radius_m=0.0,
                            drone_give_way_gain=0.0, give_way_gain=0.0)
    return dataclasses.replace(c, epsilon=0.0, guards=g)


# --------------------------------------------------------------------------- one drone: as before


def test_one_drone_is_the_single_drone_path():
    """drones=1 builds the single-drone scene (no drones_*: the controller's single-drone step)
    and the plain crowd; the several-drone batch code run on one drone gives the single-drone
    rows to the byte (common columns), so the rows of N = 1 are what they were."""
    w = World("sweep", 2, seeds=[1, 2])
    s = w.scene()
    assert s.drones_pos is None and s.own_rank is None and type(w.crowd) is Crowd
    assert w.drone_pos.shape == (2, 3) and w.human_pos.shape == (2, 3)
    assert w.others_pos.shape == w.ped_pos.shape
    scn = load_scenario("sweep")
    one = BatchSpec("asfm_pred", 0.14, (5, 6, 7), scn, 6.0, 0.05, PARAMS)
    several = dataclasses.replace(one, fly=(0,))  # the several-drone rows, one drone flying
    assert not one.several and several.several
    a, b = run_batch(one), run_batch(several)
    assert list(a[0]) == list(RESULT_FIELDS) and list(b[0]) == list(DRONE_RESULT_FIELDS)
    for ra, rb in zip(a, b, strict=True):
        assert {k: repr(ra[k]) for k in RESULT_FIELDS} == {k: repr(rb[k]) for k in RESULT_FIELDS}
        assert rb["drones"] == rb["flying"] == 1 and rb["drone"] == 0 and rb["nearest_drone_m"] == math.inf


# --------------------------------------------------------------------------- the crowd with several drones


def _crowd(E=3, A=7, seed=0):
    rng = np.random.default_rng(seed)
    pos = np.concatenate([rng.uniform(-3, 3, (E, A, 2)), np.zeros((E, A, 1))], axis=-1)
    vel = np.concatenate([rng.normal(0, 1, (E, A, 2)), np.zeros((E, A, 1))], axis=-1)
    goal = np.concatenate([rng.uniform(-3, 3, (E, A, 2)), np.zeros((E, A, 1))], axis=-1)
    return pos, vel, goal, np.full((E, A), 1.3), np.ones((E, A), bool)


@pytest.mark.parametrize("jit", [False, True])
def test_the_crowd_feels_every_drone_with_its_own_human_reacting_as_a_companion(jit):
    """A drone owned by agent 0 is the one-drone term; owned by agent 1 it acts on agent 1 with
    human_drone and on agent 0 as on a pedestrian; two drones add up; a step with one drone as
    (E, 1, 3) is the step with (E, 3)."""
    p = CrowdParams.for_reaction("weak")  # pedestrians and humans on different sets
    pos, vel, goal, v0, mask = _crowd()
    E = pos.shape[0]
    nb = find_neighbours(pos[..., :2], mask, p)
    rng = np.random.default_rng(1)
    drones = np.concatenate([pos[:, :2, :2] + rng.uniform(-0.8, 0.8, (E, 2, 2)), np.full((E, 2, 1), 1.2)], -1)

    def acc(params=p, **kw):
        return crowd_accel(pos, vel, goal, v0, mask, *nb, params, jit=jit, **kw)

    base = acc()
    ref = acc(drone_pos=drones[:, 0]) - base
    mine = acc(drone_pos=drones[:, :1], drone_owner=[0]) - base
    np.testing.assert_allclose(mine, ref, atol=1e-12)
    assert np.abs(ref[:, 0]).max() > 0.05 and np.abs(ref[:, 1:]).max() > 0.05  # it did act
    # owned by agent 1: the sets swap between agents 0 and 1
    one = acc(drone_pos=drones[:, :1], drone_owner=[1]) - base
    swapped = dataclasses.replace(p, drone=p.human_drone, human_drone=p.drone)
    ref_sw = acc(swapped, drone_pos=drones[:, 0]) - acc(swapped)
    np.testing.assert_allclose(one[:, :2], ref_sw[:, :2], atol=1e-12)
    np.testing.assert_allclose(one[:, 2:], ref[:, 2:], atol=1e-12)
    both = acc(drone_pos=drones, drone_owner=[0, 1]) - base
    second = acc(drone_pos=drones[:, 1:], drone_owner=[1]) - base
    np.testing.assert_allclose(both, mine + second, atol=1e-12)
    a, b = Crowd(pos, vel, goal, v0, mask, p), Crowd(pos, vel, goal, v0, mask, p)
    for _ in range(10):
        a.step(0.05, jit=jit, drone_pos=drones[:, 0])
        b.step(0.05, jit=jit, drone_pos=drones[:, :1], drone_owner=[0])
    np.testing.assert_array_equal(b.pos, a.pos)
    np.testing.assert_array_equal(b.vel, a.vel)


# --------------------------------------------------------------------------- the crossing layouts


@pytest.mark.parametrize("left", [True, False])
def test_crossing_loops_put_the_drones_on_lines_through_the_centre(left):
    """Every loop turns away from its companion (the drone flies outside); on each near side the
    companion point lies on a line through the centre: loops 0/1 on one line walked opposite ways
    (head-on), loops 2/3 on the line across it; walked at one speed all reach the centre at once."""
    cp = CompanionParams(angle_rad=(1 if left else -1) * math.pi / 2)
    L, D, w = 4.0, 2.4, cp.distance_m
    routes = crossing_routes("head_on", 4, L, D, cp, np.zeros(2), 0.0)
    for r in routes:
        legs = np.diff(np.concatenate([r, r[:1]]), axis=0)
        cross = legs[:-1, 0] * legs[1:, 1] - legs[:-1, 1] * legs[1:, 0]
        turns = np.sign(cross[np.abs(cross) > 1e-9])
        assert np.all(turns == (-1 if left else 1)), turns  # right turns for a companion on the left
    heading = {0: (1.0, 0.0), 1: (-1.0, 0.0), 2: (0.0, 1.0), 3: (0.0, -1.0)}  # along the near sides
    for k, r in enumerate(routes):
        # the near side: the leg whose middle is nearest the centre
        i = int(np.argmin([np.linalg.norm((r[j] + r[(j + 1) % 5]) / 2) for j in range(5)]))
        a, b = r[i], r[(i + 1) % 5]
        u = (b - a) / np.linalg.norm(b - a)
        np.testing.assert_allclose(u, heading[k], atol=1e-12)  # (mirrored: the near sides on the other side)
        to_companion = np.array([-u[1], u[0]]) * (1.0 if left else -1.0)
        np.testing.assert_allclose((a + b) / 2 + w * to_companion, 0.0, atol=1e-12)  # the drone at the centre
        assert np.linalg.norm(b - a) == pytest.approx(2 * L)
        # from the start (the far side's middle) to the near side's middle: L + D + L
        legs = np.diff(np.concatenate([r[: i + 1], ((a + b) / 2)[None]]), axis=0)
        path = np.linalg.norm(legs, axis=1).sum()
        assert path == pytest.approx(2 * L + D)
    head, right = crossing_routes("head_on", 2, L, D, cp, np.zeros(2), 0.0), \
        crossing_routes("right_angle", 2, L, D, cp, np.zeros(2), 0.0)
    np.testing.assert_array_equal(head, routes[:2])
    np.testing.assert_array_equal(right, routes[[0, 2]])
    with pytest.raises(ValueError, match="beside the human"):
        crossing_routes("head_on", 2, L, D, CompanionParams(angle_rad=0.0), np.zeros(2), 0.0)


def test_the_crossing_scenario_alternates_and_fits_the_area():
    scn = load_scenario("crossing")
    w = World(scn, 4, seeds=[10, 11, 12, 13], drones=2)
    assert w.layout == ["head_on", "right_angle", "head_on", "right_angle"]
    assert w.R == 8 and w.drones_pos.shape == (4, 2, 3) and w.others_pos.shape == (8, 1, 3)
    assert np.all(np.abs(w.route) <= 6.0)
    s = w.scene()
    assert s.drones_pos.shape == (8, 1, 3) and s.drones_setpoint.shape == (8, 1, 3)
    np.testing.assert_array_equal(s.own_rank, np.tile([0.0, 1.0], 4))
    np.testing.assert_array_equal(s.drones_rank[:, 0], np.tile([1.0, 0.0], 4))
    np.testing.assert_array_equal(s.drones_pos[0, 0], w.drone_pos[1])  # drone 0 sees drone 1
    np.testing.assert_array_equal(s.people_pos[0, 0], w.crowd.pos[0, 1])  # … and human 1 as a person
    assert not s.drones_sharing.any()  # no drone has braked for another yet: none takes its half
    w._not_sharing[:] = False
    w._not_sharing[3] = True  # drone 1 of experiment 1 held by its person floor: drone 0 there takes it all
    sharing = w.scene().drones_sharing[:, 0]
    assert sharing.tolist() == [True, True, False, True, True, True, True, True]
    assert World(load_scenario("crossing-head-on"), 2, seeds=[1, 2], drones=2).layout == ["head_on"] * 2
    assert World(scn, 1, seeds=[1], drones=3).layout == ["head_on+right_angle"]
    with pytest.raises(ValueError, match="one fixed route"):
        World("promenade", 1, drones=2)
    with pytest.raises(ValueError, match="fly must name"):
        World(scn, 1, drones=2, fly=(2,))


# --------------------------------------------------------------------------- flights


def _flights(scenario, drones, params=PARAMS, seeds=(0, 1, 2, 3), density=0.14, duration=30.0, metric=None):
    spec = BatchSpec("asfm_pred", density, tuple(seeds), load_scenario(scenario), duration, 0.05, params,
                     drones=drones, **({} if metric is None else {"metric": metric}))
    return run_batch(spec)


@pytest.mark.parametrize("drones", [2, 3])
def test_crossing_pairs_keep_their_separation_and_stay_out_of_the_wash(drones):
    """Head-on and at right angles (3: both at once) in a crowd of 0.14 /m², 30 s (the meetings
    at about 9.5 and 28 s): the drones of most experiments come within 2.5 m of each other (the
    crowd holds some humans back: their drones miss the meeting), never within 1.0 m, none ever
    in another's downwash."""
    rows = _flights("crossing", drones)
    assert len(rows) == 4 * drones and {r["drone"] for r in rows} == set(range(drones))
    if drones == 2:
        assert {r["layout"] for r in rows} == {"head_on", "right_angle"}
    nearest = [r["nearest_drone_m"] for r in rows]
    assert np.median(nearest) < 2.5, nearest  # they did meet
    assert min(nearest) >= SEP, nearest  # measured ≥ 1.38 m
    assert sum(r["drone_separations"] + r["downwash_incursions"] + r["drone_contacts"] for r in rows) == 0


def test_the_figures_count_what_the_guards_prevent():
    """The same flights with the drones blind to each other (_unguarded): they pass closer than
    1.0 m, and the rows count it; with a 1.2 m wash radius for the metric (its own threshold, not
    the guard's) the unguarded pairs are counted in the wash and the guarded ones are not."""
    wide = MetricParams(downwash_radius_m=1.2)
    guarded = _flights("crossing", 2, seeds=(0, 1), density=0.0, duration=15.0, metric=wide)
    blind = _flights("crossing", 2, _unguarded(), seeds=(0, 1), density=0.0, duration=15.0, metric=wide)
    assert min(r["nearest_drone_m"] for r in guarded) >= 1.2
    assert sum(r["downwash_incursions"] + r["drone_separations"] for r in guarded) == 0
    assert all(r["nearest_drone_m"] < SEP for r in blind), [r["nearest_drone_m"] for r in blind]  # ~0.8-0.9 m
    assert all(r["drone_separations"] >= 1 and r["drone_separation_time_s"] > 0 for r in blind)
    assert sum(r["downwash_incursions"] for r in blind) >= 1


def test_drone_metric_counts_episodes_once_and_the_wash_below_only():
    """Drone 1 flies under drone 0, 1 m lower, along x through it: a wash incursion for the lower
    drone only, no separation (the centres stay 1.005 m apart). Then level: jitter at 1.0 m within
    the hysteresis is one separation episode, out beyond it and back a second; at 0.3 m a
    contact for both and, level, each in the other's wash."""
    m = DroneMetricAccumulator(1, 2)
    for x in np.linspace(-3.0, 3.0, 121):
        m.update(0.05, np.array([[[0.0, 0.0, 2.0], [x, 0.1, 1.0]]]))
    r = m.results()
    assert r["downwash_incursions"].tolist() == [0, 1] and r["drone_separations"].tolist() == [0, 0]
    np.testing.assert_allclose(r["nearest_drone_m"], math.hypot(1.0, 0.1), atol=1e-9)
    assert r["downwash_time_s"][0] == 0 and r["downwash_time_s"][1] == pytest.approx(0.05 * 19)  # |x| < 0.49
    for d in (0.99, 1.05, 0.99, 1.05, 1.2, 0.95):
        m.update(0.05, np.array([[[0.0, 0.0, 1.0], [d, 0.0, 1.0]]]))
    r = m.results()
    assert r["drone_separations"].tolist() == [2, 2] and r["drone_contacts"].tolist() == [0, 0]
    assert r["drone_separation_time_s"] == pytest.approx([0.15, 0.15])
    m.update(0.05, np.array([[[0.0, 0.0, 1.0], [0.3, 0.0, 1.0]]]))
    r = m.results()
    assert r["drone_contacts"].tolist() == [1, 1] and r["downwash_incursions"].tolist() == [1, 2]
    m = DroneMetricAccumulator(1, 3)  # three drones: each row its nearest other
    m.update(0.05, np.array([[[0.0, 0.0, 1.8], [0.2, 0.0, 1.8], [5.0, 0.0, 1.8]]]))
    r = m.results()
    assert r["drone_contacts"].tolist() == [1, 1, 0] and r["nearest_drone_m"][2] == pytest.approx(4.8)


# --------------------------------------------------------------------------- the sweep


SMALL = dict(densities=(0.0, 0.2), duration_s=6.0, methods=("asfm_pred",), scenario="crossing", drones=2)


@pytest.fixture(scope="module")
def two_drones(tmp_path_factory):
    out = tmp_path_factory.mktemp("d2")
    run_sweep(out, 4, workers=1, progress=False, batch_size=2, **SMALL)
    return out


def test_the_sweep_writes_a_row_per_drone(two_drones):
    rows = _read(two_drones / "results.csv")
    assert list(rows[0]) == list(DRONE_RESULT_FIELDS) and len(rows) == 2 * 2 * 2
    assert [(r["seed"], r["drone"]) for r in rows[:4]] == [("0", "0"), ("0", "1"), ("1", "0"), ("1", "1")]
    summary = _read(two_drones / "summary.csv")
    assert len(summary) == 2 and {(s["experiments"], s["n"]) for s in summary} == {("2", "4")}
    by_layout = _read(two_drones / "summary_by_layout.csv")
    assert {s["layout"] for s in by_layout} == {"head_on", "right_angle"}


def test_the_several_drone_sweep_is_the_same_for_any_worker_count_and_batch_size(two_drones, tmp_path):
    run_sweep(tmp_path / "w2", 4, workers=2, progress=False, batch_size=2, **SMALL)
    assert (tmp_path / "w2" / "results.csv").read_text() == (two_drones / "results.csv").read_text()
    run_sweep(tmp_path / "b1", 4, workers=1, progress=False, batch_size=1, **SMALL)
    a, b = _read(tmp_path / "b1" / "results.csv"), _read(two_drones / "results.csv")
    assert [(r["seed"], r["drone"]) for r in a] == [(r["seed"], r["drone"]) for r in b]
    for ra, rb in zip(a, b, strict=True):
        for k in ("performance", "min_separation_m", "nearest_drone_m", "personal_space_time_s"):
            assert float(ra[k]) == pytest.approx(float(rb[k]), rel=1e-6, abs=1e-9)


def test_cli_sweep_with_two_drones_prints_the_drone_figures(tmp_path, capsys):
    args = ["sweep", "--drones", "2", "--experiments", "2", "--densities", "0.1", "--duration", "5",
            "--out", str(tmp_path), "--quiet"]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "of 2 drones = 1 methods x 1 densities x 2 seeds" in captured.err
    head = captured.out.splitlines()[0].split()
    assert {"dd-min", "<1m", "wash", "dd-con", "contact", "perf"} <= set(head)
    assert "by layout:" in captured.out
    rows = _read(tmp_path / "results.csv")
    assert {r["method"] for r in rows} == {"asfm_pred"} and len(rows) == 4
    assert main(["sweep", "--drones", "2", "--scenario", "promenade", "--experiments", "1",
                 "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "one fixed route" in capsys.readouterr().err
