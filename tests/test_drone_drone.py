"""Drones as agents to each other (daemon/model/drones.py, the drone guards of
daemon/model/guards.py, their place in controller.step / shape_and_guard).

The flights fly every drone with the same controller step, each seeing the others as drones (and
the others' humans as people), the other drones' intended velocities one tick late as their
telemetry would bring them, through the project's vehicle response model
(asfm.daemon.model.response, the presets the controller anticipates)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from asfm.daemon.config import ConfigError, load_config
from asfm.daemon.controller import ControllerState, Scene, hold_step, step
from asfm.daemon.model.drones import drone_force, drone_pairs
from asfm.daemon.model.guards import drone_limit
from asfm.daemon.model.params import (
    AnticipationParams,
    CompanionParams,
    ControllerParams,
    GuardParams,
)
from asfm.daemon.model.response import RESPONSES, ResponseModel, model_step
from asfm.daemon.model.scene import build_scene
from asfm.sim.world import default_predictor

PARAMS = ControllerParams()
G = PARAMS.guards
DT = PARAMS.dt_s


class Standing:
    """Predictor stub: extrapolates the last displacement (the humans here stand)."""

    dt_s = 0.4
    n_history = 2

    def predict(self, history: np.ndarray, steps: int = 10) -> np.ndarray:
        last = history[..., -1, :]
        vel = last - history[..., -2, :]
        k = np.arange(1, steps + 1, dtype=float)
        return last[..., None, :] + k[:, None] * vel[..., None, :]


def _empty(batch=()):
    """No people, no obstacles."""
    return dict(people_pos=np.zeros(batch + (0, 3)), people_mask=np.zeros(batch + (0,), bool),
                cylinders=np.zeros(batch + (0, 4)), cylinders_mask=np.zeros(batch + (0,), bool),
                boxes=np.zeros(batch + (0, 6)), boxes_mask=np.zeros(batch + (0,), bool))


def _humans_for(starts, goals):
    """Where each drone's human stands so that its companion point is ``goals[i]``: 1.2 m
    (the companion distance) beyond it on the line from the start (a standing human's first
    companion point is on the drone's side); 1.2 m south of it for a drone that starts there."""
    s, g = np.asarray(starts, float), np.asarray(goals, float)
    span = np.linalg.norm((g - s)[:, :2], axis=1, keepdims=True)
    u = np.where(span > 0, (g - s)[:, :2] / np.where(span > 0, span, 1.0), [0.0, -1.0])
    return np.c_[g[:, :2] + PARAMS.companion.distance_m * u, np.zeros(len(s))]


def _world_scene(pos, vel, humans, human_vel, sent, share, i=None):
    """The scene of every drone (batched over N), or of drone ``i`` alone: the others as
    drones (their last commands ``sent`` as their telemetry gives them), their humans as
    people; ranks = the drones' indices."""
    N = len(pos)
    others = np.array([[j for j in range(N) if j != k] for k in range(N)])
    pick = (lambda a: a) if i is None else (lambda a: a[i])
    hist = np.stack([humans[:, :2] - human_vel[:, :2] * Standing.dt_s, humans[:, :2]], axis=1)
    return Scene(
        drone_pos=pick(pos).copy(), drone_vel=pick(vel).copy(), human_pos=pick(humans),
        human_vel=pick(human_vel), human_history=pick(hist), people_pos=pick(humans[others]),
        people_mask=pick(np.ones((N, N - 1), bool)), people_vel=pick(human_vel[others]),
        cylinders=pick(np.zeros((N, 0, 4))), cylinders_mask=pick(np.zeros((N, 0), bool)),
        boxes=pick(np.zeros((N, 0, 6))), boxes_mask=pick(np.zeros((N, 0), bool)),
        drones_pos=pick(pos[others]), drones_vel=pick(vel[others]),
        drones_setpoint=pick(sent[others]) if share else None,
        own_rank=pick(np.arange(N)), drones_rank=pick(others),
    )


def fly(starts, goals, seconds, *, params=PARAMS, heights=None, response="ardupilot", share=True,
        humans=None, human_vel=None):
    """Every drone flown by ``step`` for ``seconds``: batched over the drones when they share
    ``params``, one step each when ``heights`` gives each its own companion height. Each drone's
    human stands where its companion point is ``goals`` (or starts at ``humans`` and walks at
    ``human_vel``). Returns the track (T, N, 3) of the true positions after each tick."""
    r = RESPONSES[response]
    params = dataclasses.replace(params, anticipation=AnticipationParams(response=r))
    pos = np.asarray(starts, float).copy()
    N = len(pos)
    h0 = _humans_for(starts, goals) if humans is None else np.asarray(humans, float)
    hv = np.zeros((N, 3)) if human_vel is None else np.asarray(human_vel, float)
    sent = np.zeros((N, 3))
    track = []
    ticks = int(round(seconds / DT))
    if heights is None:
        veh = ResponseModel.at_rest_with(np.zeros((N, 3)), r, DT)
        state = ControllerState.initial(_world_scene(pos, veh.vel, h0, hv, sent, share), params)
        for k in range(ticks):
            scene = _world_scene(pos, veh.vel, h0 + hv * k * DT, hv, sent, share)
            out, state = step(scene, state, params, Standing())
            sent = out.velocity  # what the others learn from this drone's telemetry, a tick late
            veh = model_step(veh, out.velocity, DT, r, state.accel_ff)
            pos = pos + veh.vel * DT
            track.append(pos.copy())
        return np.array(track)
    ps = [dataclasses.replace(params, companion=CompanionParams(height_m=h)) for h in heights]
    vehs = [ResponseModel.at_rest_with(np.zeros(3), r, DT) for _ in range(N)]
    vel = np.zeros((N, 3))
    states = [ControllerState.initial(_world_scene(pos, vel, h0, hv, sent, share, i), ps[i])
              for i in range(N)]
    for k in range(ticks):
        scenes = [_world_scene(pos, vel, h0 + hv * k * DT, hv, sent, share, i) for i in range(N)]
        new_sent = sent.copy()
        for i in range(N):
            out, states[i] = step(scenes[i], states[i], ps[i], Standing())
            new_sent[i] = out.velocity
            vehs[i] = model_step(vehs[i], out.velocity, DT, r, states[i].accel_ff)
        sent, vel = new_sent, np.array([v.vel for v in vehs])
        pos = pos + vel * DT
        track.append(pos.copy())
    return np.array(track)


def _separation(track):
    """(T,) the smallest centre distance between any two drones at each tick."""
    d = np.linalg.norm(track[:, :, None] - track[:, None], axis=-1)
    n = track.shape[1]
    return (d + np.eye(n) * 1e9).min(axis=(1, 2))


# --------------------------------------------------------------------------- the single-drone path


def _random_scenes(rng, E, D, present):
    human = np.c_[rng.uniform(-5, 5, (E, 2)), np.zeros(E)]
    hist = human[:, None, :2] + np.cumsum(rng.normal(0, 0.3, (E, 8, 2)), axis=1)[:, ::-1]
    drone = np.c_[human[:, :2] + rng.uniform(-3, 3, (E, 2)), rng.uniform(0.5, 3.0, E)]
    P = 4
    people = np.concatenate([drone[:, None, :2] + rng.uniform(-2, 2, (E, P, 2)), np.zeros((E, P, 1))],
                            axis=-1)
    base = dict(
        drone_pos=drone, drone_vel=np.c_[rng.normal(0, 1, (E, 2)), rng.normal(0, 0.3, E)], human_pos=human,
        human_vel=np.c_[rng.normal(0, 1, (E, 2)), np.zeros(E)], human_history=hist, people_pos=people,
        people_mask=rng.random((E, P)) < 0.8,
        people_vel=np.concatenate([rng.normal(0, 1, (E, P, 2)), np.zeros((E, P, 1))], axis=-1),
        cylinders=np.zeros((E, 0, 4)), cylinders_mask=np.zeros((E, 0), bool),
        boxes=np.zeros((E, 0, 6)), boxes_mask=np.zeros((E, 0), bool),
    )
    drones = dict(
        drones_pos=drone[:, None, :] + rng.uniform(-1.5, 1.5, (E, D, 3)),
        drones_vel=rng.normal(0, 1, (E, D, 3)), drones_mask=present,
        drones_setpoint=rng.normal(0, 1, (E, D, 3)), own_rank=np.zeros(E, int),
        drones_rank=np.tile(np.arange(1, D + 1), (E, 1)),
    )
    return Scene(**base), Scene(**base, **drones)


def _same_bits(a, b, rows=slice(None)):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x is None or y is None:
            continue
        assert np.asarray(x)[rows].tobytes() == np.asarray(y)[rows].tobytes(), f.name


@pytest.mark.parametrize("seed", range(4))
def test_without_drones_the_step_is_bit_identical(seed):
    """No other drone (None), an all-False drones mask, and the rows without one in a batch where
    others have one: the same bits as the single-drone step, tick after tick (ASFM and HOLD)."""
    rng = np.random.default_rng(seed)
    E, D = 12, 2
    present = np.zeros((E, D), bool)
    alone, masked = _random_scenes(rng, E, D, present)
    mixed_present = present.copy()
    mixed_present[: E // 2, 0] = True  # the first half has another drone within 1.5 m
    _, mixed = _random_scenes(np.random.default_rng(seed), E, D, mixed_present)
    rows = slice(E // 2, None)
    pred = default_predictor()
    states = [ControllerState.initial(s, PARAMS) for s in (alone, masked, mixed)]
    scenes = [alone, masked, mixed]
    acted = np.zeros(E, bool)
    for _ in range(6):
        outs = []
        for k in range(3):
            out, states[k] = step(scenes[k], states[k], PARAMS, pred)
            outs.append(out)
        _same_bits(outs[0], outs[1])
        _same_bits(outs[0], outs[2], rows)
        for k in range(3):
            _same_bits(states[0].shaping, states[k].shaping, slice(None) if k < 2 else rows)
        assert outs[0].f_drones is None and outs[1].f_drones is None
        acted |= outs[2].drone_limited | outs[2].drone_escape
        # fly on: each scene's drone where its command takes it
        scenes = [dataclasses.replace(s, drone_pos=s.drone_pos + o.velocity * DT, drone_vel=o.velocity)
                  for s, o in zip(scenes, outs, strict=True)]
    assert acted[: E // 2].any() and not acted[rows].any()  # the drone rows did differ
    h = [hold_step(s, st, PARAMS)[0] for s, st in zip(scenes, states, strict=True)]
    _same_bits(h[0], h[1])
    _same_bits(h[0], h[2], rows)


def test_build_scene_carries_the_other_drones_or_none():
    base = dict(drone_pos=np.zeros((3, 3)), drone_vel=np.zeros((3, 3)), human_pos=np.ones((3, 3)),
                human_vel=np.zeros((3, 3)), human_history=np.zeros((3, 2, 2)), people_pos=np.zeros((3, 0, 3)),
                people_vel=None)
    s = build_scene(**base)
    drone_fields = [f.name for f in dataclasses.fields(s) if f.name.startswith(("drones_", "own_"))]
    assert len(drone_fields) == 8 and all(getattr(s, name) is None for name in drone_fields)
    s = build_scene(**base, drones_pos=np.ones((3, 2, 3)), drones_vel=np.zeros((3, 2, 3)))
    assert s.drones_mask.shape == (3, 2) and s.drones_mask.all() and s.drones_setpoint is None


# --------------------------------------------------------------------------- the force


def test_the_drone_force_is_equal_and_opposite_and_its_stated_size():
    """f_k = A·exp((d − r)/B)·n̂ (λ = 1): at the 1.0 m separation 4/e m/s², from each on the other
    equal and opposite."""
    pos = np.array([[0.0, 0.0, 1.8], [0.6, 0.8, 1.8]])  # 1.0 m apart
    vel = np.array([[1.0, 0.0, 0.0], [0.0, -2.0, 0.0]])  # isotropic: the headings do not matter
    others = np.array([[1], [0]])
    sc = Scene(drone_pos=pos, drone_vel=vel, human_pos=pos, human_vel=vel, human_history=np.zeros((2, 2, 2)),
               **_empty((2,)), drones_pos=pos[others])
    f = drone_force(sc, vel, PARAMS)
    np.testing.assert_allclose(f[0], -f[1], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(f[0]), 4.0 / math.e, rtol=1e-12)
    np.testing.assert_allclose(f[0] / np.linalg.norm(f[0]), [-0.6, -0.8, 0.0], atol=1e-12)


# --------------------------------------------------------------------------- the shared correction


def _pair(pos_i, pos_j, last_i, last_j, share=True, rank=(0, 1)):
    """Each drone's view of the pair: (scene of i, scene of j), flying at their last commands,
    which each knows of the other (its telemetry); their human well away (at (8, 8))."""
    human = np.array([8.0, 8.0, 0.0])

    def one(p, q, v, w, own, theirs):
        return Scene(drone_pos=np.asarray(p, float), drone_vel=np.asarray(v, float), human_pos=human,
                     human_vel=np.zeros(3), human_history=np.stack([human[:2], human[:2]]), **_empty(),
                     drones_pos=np.asarray([q], float), drones_vel=np.asarray([w], float),
                     drones_setpoint=np.asarray([w], float) if share else None,
                     own_rank=np.array(own), drones_rank=np.array([theirs]))
    return one(pos_i, pos_j, last_i, last_j, *rank), one(pos_j, pos_i, last_j, last_i, rank[1], rank[0])


def _stop(room, a, T):
    return math.sqrt((a * T) ** 2 + 2 * a * max(room, 0.0)) - a * T


@pytest.mark.parametrize("seed", range(40))
def test_each_takes_half_and_together_they_remove_the_excess(seed):
    """ORCA along the pair's line: from their last commands each gives up half of the pair's
    closing speed above the stopping speed; whatever new targets they ask for, the two commands
    together close at exactly the stopping speed; against a drone that does not share, this one
    takes all of it, braking alone."""
    rng = np.random.default_rng(seed)
    g = dataclasses.replace(G, drone_give_way_gain=0.0, downwash_radius_m=0.0)  # the braking alone
    pi = np.r_[rng.uniform(-1, 1, 2), 1.8]
    way = np.r_[rng.normal(0, 1, 2), rng.normal(0, 0.3)]
    pj = pi + way / np.linalg.norm(way) * rng.uniform(1.4, 2.2)  # room ≤ 0.7 m: u_max ≤ 0.53 m/s
    n = (pi - pj) / np.linalg.norm(pi - pj)
    li = -n * rng.uniform(0.8, 2.0) + rng.normal(0, 0.1, 3)  # last commands: closing
    lj = n * rng.uniform(0.8, 2.0) + rng.normal(0, 0.1, 3)
    room = np.linalg.norm(pi - pj) - g.drone_separation_m - g.drone_buffer_m
    T, a = g.drone_reaction_s, g.drone_brake_mps2
    si, sj = _pair(pi, pj, li, lj)
    pairs_i, pairs_j = drone_pairs(si, g), drone_pairs(sj, g)
    # the same motion asked for again: half of the excess each, opposite
    ci, act_i = drone_limit(li, li, pairs_i, g, hard=False)
    cj, act_j = drone_limit(lj, lj, pairs_j, g, hard=False)
    assert act_i and act_j
    half = 0.5 * (-(li - lj) @ n - _stop(room, 2 * a, T))
    np.testing.assert_allclose(ci - li, half * n, atol=1e-12)
    np.testing.assert_allclose(cj - lj, -half * n, atol=1e-12)
    # new targets: together they close at exactly the stopping speed of both braking
    ti, tj = li + rng.normal(0, 0.5, 3) - 0.5 * n, lj + rng.normal(0, 0.5, 3) + 0.5 * n
    ci, act_i = drone_limit(ti, li, pairs_i, g, hard=False)
    cj, act_j = drone_limit(tj, lj, pairs_j, g, hard=False)
    assert act_i and act_j
    assert -(ci - cj) @ n == pytest.approx(_stop(room, 2 * a, T), abs=1e-12)
    np.testing.assert_allclose(np.cross(ci - ti, n), 0.0, atol=1e-12)  # along the pair's line
    # a drone that does not share: all of it against its measured velocity, braking alone
    si, _ = _pair(pi, pj, li, lj, share=False)
    alone, act = drone_limit(ti, li, drone_pairs(si, g), g, hard=False)
    assert act
    assert -(alone - lj) @ n == pytest.approx(_stop(room, a, T), abs=1e-12)


def test_head_on_each_sidesteps_to_its_own_right_whatever_the_order():
    """Met exactly head-on, no side is already taken: each steps to its right of the line to the
    other, so the two move apart sideways (not the same way, not a mirror standoff); the same
    on every call, and with the ranks swapped or the pair computed in one batch."""
    vi, vj = np.array([1.5, 0.0, 0.0]), np.array([-1.5, 0.0, 0.0])
    si, sj = _pair([-1.5, 0.0, 1.8], [1.5, 0.0, 1.8], vi, vj)
    ci, _ = drone_limit(vi, vi, drone_pairs(si, G), G, hard=False)
    cj, _ = drone_limit(vj, vj, drone_pairs(sj, G), G, hard=False)
    assert ci[1] < -0.1 and cj[1] > 0.1  # east-bound to the south, west-bound to the north: its right
    assert ci[1] == pytest.approx(-cj[1], abs=1e-12)
    si2, _ = _pair([-1.5, 0.0, 1.8], [1.5, 0.0, 1.8], vi, vj, rank=(1, 0))
    swapped, _ = drone_limit(vi, vi, drone_pairs(si2, G), G, hard=False)
    assert swapped.tobytes() == ci.tobytes()
    both = Scene(**{f.name: (None if getattr(si, f.name) is None else
                             np.stack([getattr(si, f.name), getattr(sj, f.name)]))
                    for f in dataclasses.fields(si)})
    v2 = np.stack([vi, vj])
    cb, _ = drone_limit(v2, v2, drone_pairs(both, G), G, hard=False)
    assert cb[0].tobytes() == ci.tobytes() and cb[1].tobytes() == cj.tobytes()


def test_straight_above_each_other_the_ranks_split_them():
    """No horizontal direction between them: the lower rank leaves along −x, the higher along +x;
    swapping the ranks swaps the ways (deterministic, never the same way)."""
    for rank, sign in (((0, 1), -1.0), ((1, 0), 1.0)):
        si, sj = _pair([0.0, 0.0, 1.0], [0.0, 0.0, 2.5], np.zeros(3), np.zeros(3), rank=rank)
        out = [step(s, ControllerState.initial(s, PARAMS), PARAMS, Standing())[0] for s in (si, sj)]
        assert out[0].drone_escape and out[1].drone_escape
        assert np.sign(out[0].velocity[0]) == sign and np.sign(out[1].velocity[0]) == -sign
        assert out[0].velocity[2] <= 1e-12  # the lower one does not climb into the upper
        np.testing.assert_allclose(out[0].velocity[:2], -out[1].velocity[:2], atol=1e-12)


# --------------------------------------------------------------------------- flights


@pytest.mark.parametrize("response", ["ardupilot", "px4"])
@pytest.mark.parametrize("share", [True, False])
def test_head_on_pair_keeps_its_separation_and_passes(response, share):
    """Two drones whose companion points lie past each other, on one line: never within 1.0 m,
    no standoff: both past each other within 6 s, at their points within 10 s."""
    starts, goals = [[-5.0, 0.0, 1.8], [5.0, 0.0, 1.8]], [[5.0, 0.0, 1.8], [-5.0, 0.0, 1.8]]
    track = fly(starts, goals, 10.0, response=response, share=share)
    assert _separation(track).min() >= G.drone_separation_m  # measured 1.41 m (ardupilot, shared)
    passed = np.nonzero(track[:, 0, 0] > track[:, 1, 0])[0]
    assert len(passed) and passed[0] * DT < 6.0  # measured 3.6 s
    assert np.all(track[passed[0]:, 0, 0] > track[passed[0]:, 1, 0])  # and stay passed
    np.testing.assert_allclose(track[-1], goals, atol=0.2)


@pytest.mark.parametrize("response", ["ardupilot", "px4"])
def test_braking_alone_keeps_the_separation(response):
    """No sidestep (drone_give_way_gain 0), head-on at full speed: the shared braking curve alone
    stops the pair outside 1.0 m, the vehicles' lag included (they then stand off: the sidestep
    is what passes)."""
    g = dataclasses.replace(G, drone_give_way_gain=0.0)
    starts, goals = [[-5.0, 0.0, 1.8], [5.0, 0.0, 1.8]], [[5.0, 0.0, 1.8], [-5.0, 0.0, 1.8]]
    track = fly(starts, goals, 8.0, params=dataclasses.replace(PARAMS, guards=g), response=response)
    assert _separation(track).min() >= G.drone_separation_m  # measured 1.12 m (ardupilot), 1.27 m (px4)
    assert np.all(track[:, 0, 0] < track[:, 1, 0])


def test_head_on_from_close_at_rest_passes_too():
    """Starting 1.6 m apart at rest, nose to nose: nothing is closing yet, the pair still passes."""
    starts, goals = [[-0.8, 0.0, 1.8], [0.8, 0.0, 1.8]], [[5.0, 0.0, 1.8], [-5.0, 0.0, 1.8]]
    track = fly(starts, goals, 10.0)
    assert _separation(track).min() >= G.drone_separation_m  # measured 1.42 m
    np.testing.assert_allclose(track[-1], goals, atol=0.2)


def test_crossing_at_right_angles_keeps_its_separation_and_both_arrive():
    starts, goals = [[-5.0, 0.0, 1.8], [0.0, -5.0, 1.8]], [[5.0, 0.0, 1.8], [0.0, 5.0, 1.8]]
    track = fly(starts, goals, 10.0)
    assert _separation(track).min() >= G.drone_separation_m  # measured 1.40 m
    np.testing.assert_allclose(track[-1], goals, atol=0.2)


def test_companion_points_closer_than_the_separation_settle_apart():
    """Two companion points 0.5 m apart cannot both be reached: the pair stops at the separation
    instead of circling each other."""
    starts, goals = [[-0.3, -4.0, 1.8], [0.8, 4.0, 1.8]], [[0.0, 0.0, 1.8], [0.5, 0.0, 1.8]]
    track = fly(starts, goals, 20.0)
    sep = _separation(track)
    assert sep.min() >= G.drone_separation_m  # measured 1.30 m
    speed = np.linalg.norm(np.diff(track[-100:], axis=0), axis=-1) / DT
    assert speed.max() < 0.05  # at rest over the last 2 s


def test_walkers_passing_each_other_with_their_drones_between_them():
    """Two people walk at each other 2.4 m apart, each drone on its person's left: the drones meet
    head-on on one line between the two walkers. They keep apart and do not stand off: each is
    back within 0.5 m of its companion point 4 s after the walkers have passed."""
    humans, hv = [[-8.0, 0.0, 0.0], [8.0, 2.4, 0.0]], np.array([[1.2, 0.0, 0.0], [-1.2, 0.0, 0.0]])
    starts = [[-8.0, 1.2, 1.8], [8.0, 1.2, 1.8]]
    track = fly(starts, None, 15.0, humans=humans, human_vel=hv)
    assert _separation(track).min() >= G.drone_separation_m  # measured 1.48 m
    t = (np.arange(len(track)) + 1) * DT
    point = np.asarray(starts)[None] + hv[None] * t[:, None, None]
    err = np.linalg.norm(track - point, axis=-1)
    meet = 8.0 / 1.2  # the walkers pass each other
    assert err[t > meet + 4.0].max() < 0.5  # measured: back at 8.8 s


def test_a_drone_that_does_not_share_is_given_way_to_alone():
    """An unguarded drone flying straight at 1 m/s at one holding its companion point: the held
    one takes the whole correction and keeps the separation."""
    params, r = PARAMS, RESPONSES["ardupilot"]
    pos, intruder, iv = np.array([0.0, 0.0, 1.8]), np.array([-6.0, 0.05, 1.8]), np.array([1.0, 0.0, 0.0])
    human = np.array([0.0, -1.2, 0.0])
    veh = ResponseModel.at_rest_with(np.zeros(3), r, DT)

    def scene():
        return Scene(drone_pos=pos.copy(), drone_vel=veh.vel.copy(), human_pos=human, human_vel=np.zeros(3),
                     human_history=np.stack([human[:2], human[:2]]), **_empty(),
                     drones_pos=intruder[None].copy(), drones_vel=iv[None].copy())

    state, closest = ControllerState.initial(scene(), params), math.inf
    for _ in range(int(12.0 / DT)):
        out, state = step(scene(), state, params, Standing())
        veh = model_step(veh, out.velocity, DT, r, state.accel_ff)
        pos, intruder = pos + veh.vel * DT, intruder + iv * DT
        closest = min(closest, float(np.linalg.norm(pos - intruder)))
    assert closest >= G.drone_separation_m  # measured 1.44 m


def _wash(track, g=G):
    d = track[:, 0] - track[:, 1]
    rho, dz = np.hypot(d[:, 0], d[:, 1]), np.abs(d[:, 2])
    return rho, (rho < g.downwash_radius_m) & (dz <= g.downwash_depth_m)


def test_a_drone_outside_never_enters_the_wash_below_another():
    """The lower drone's companion point is straight below the upper one (1.8 m down): it stops at
    the cylinder's wall (the upper gives way its half), never inside."""
    starts, goals = [[0.0, 0.0, 3.0], [3.0, 0.0, 1.2]], [[0.0, 0.0, 3.0], [0.0, 0.0, 1.2]]
    track = fly(starts, goals, 15.0, heights=[3.0, 1.2])
    rho, inside = _wash(track)
    assert not inside.any() and rho.min() >= G.downwash_radius_m  # measured ρ ≥ 0.80 m
    assert rho[-1] < 1.2  # it did come to the wall (its buffer 0.3 m off: measured 0.96 m)


def test_a_drone_inside_the_wash_leaves_it_sideways_and_stays_out():
    starts, goals = [[0.0, 0.0, 3.0], [0.1, 0.05, 1.2]], [[0.0, 0.0, 3.0], [0.1, 0.05, 1.2]]
    track = fly(starts, goals, 10.0, heights=[3.0, 1.2])
    rho, inside = _wash(track)
    out = int(np.argmin(inside))
    assert inside[0] and 0 < out * DT < 2.0  # measured 0.84 s
    assert not inside[out:].any()
    low = track[: out + 1, 1]
    assert low[:, 2].max() <= 1.2 + 0.02  # never climbing into the other: sideways
    assert np.ptp(low[:, 2]) < 0.05 < np.hypot(*(low[-1, :2] - low[0, :2]))


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"model": {"guards": {"drone_separation_m": -1}}},
         "model.guards.drone_separation_m: must be in [0, 10] m, got -1"),
        ({"model": {"guards": {"downwash_radius_m": 11}}},
         "model.guards.downwash_radius_m: must be in [0, 10] m"),
        ({"model": {"guards": {"downwash_depth_m": -0.5}}},
         "model.guards.downwash_depth_m: must be in [0, 100] m"),
        ({"model": {"guards": {"drone_reaction_s": 6}}},
         "model.guards.drone_reaction_s: must be in [0, 5] s"),
        ({"model": {"guards": {"drone_brake_mps2": "hard"}}},
         "model.guards.drone_brake_mps2: expected a number"),
        ({"model": {"guards": {"drone_buffer_m": float("nan")}}}, "model.guards.drone_buffer_m: must be"),
        ({"model": {"guards": {"drone_give_way_gain": -1}}},
         "model.guards.drone_give_way_gain: must be in [0, 10]"),
        ({"model": {"epsilon": -1}}, "model.epsilon: must be in [0, 100], got -1"),
        ({"model": {"drone_drone": {"k": 0, "A": 4.0, "B": 0.0, "d": 0.5, "lam": 1.0}}},
         "model.drone_drone.B: must be in (0, 100] m"),
        ({"model": {"drone_drone": {"A": 4.0}}}, "model.drone_drone.k: missing (required)"),
    ],
)
def test_bad_drone_keys_name_the_key(override, message):
    with pytest.raises(ConfigError) as exc:
        load_config(overrides=override)
    assert str(exc.value).startswith(message), str(exc.value)


def test_the_drone_keys_load():
    dd = {"k": 0, "A": 2.0, "B": 0.4, "d": 0.5, "lam": 1.0}
    cfg = load_config(overrides={"model": {"guards": {"drone_separation_m": 1.5, "downwash_depth_m": 2.0},
                                           "drone_drone": dd}})
    assert cfg.model.guards.drone_separation_m == 1.5 and cfg.model.guards.downwash_depth_m == 2.0
    assert cfg.model.drone_drone.A == 2.0
    assert GuardParams().drone_separation_m == 1.0  # the default


def test_takes_its_half_only_braking_for_a_drone_and_not_held_by_the_floor():
    """The one sharing rule of the tracker and the world, on bools and on arrays alike."""
    from asfm.daemon.model.drones import takes_its_half

    assert takes_its_half(False, True) and not takes_its_half(True, True)
    assert not takes_its_half(False, False) and not takes_its_half(True, False)
    held, braking = np.array([False, True, False, True]), np.array([True, True, False, False])
    np.testing.assert_array_equal(takes_its_half(held, braking), [True, False, False, False])


@pytest.mark.parametrize("hard", [False, True])
def test_a_near_pass_faster_than_the_curve_counts_as_a_collision_course(hard):
    """A pair whose straight paths pass 1.4 m apart (beyond the 1.3 m the envelope keeps) but
    closing at 1.27 m/s, far above its stopping speed at 2.1 m: one sideways nudge from a course
    it can no longer brake for, so it is braked now (drone_course_margin_s); the bare miss let it
    through; a pass wide enough for its excess speed is left alone."""
    g = dataclasses.replace(G, downwash_radius_m=0.0)
    v = np.array([-0.85, 0.0, 0.0])

    def cut(miss, params):
        d = 2.1
        pi = np.array([math.sqrt(d * d - miss * miss), miss, 1.8])
        si, _ = _pair(pi, np.array([0.0, 0.0, 1.8]), v, -v)
        return drone_limit(v, v, drone_pairs(si, params), params, hard=hard)

    out, active = cut(1.4 if not hard else 1.05, g)
    assert active
    assert np.linalg.norm(out - v) > 0.05
    out, active = cut(1.4 if not hard else 1.05, dataclasses.replace(g, drone_course_margin_s=0.0))
    assert not active and np.array_equal(out, v)
    out, active = cut(2.05, g)
    assert not active and np.array_equal(out, v)
