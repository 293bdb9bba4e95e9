"""The pure controller step (daemon/controller.py), closed loop with an ideal vehicle that flies
exactly the command it is sent, and the companion point it steers to."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from asfm.daemon.controller import ControllerState, Scene, empty_scene_arrays, step
from asfm.daemon.model.companion import around_person, companion_point, update_heading
from asfm.daemon.model.params import AnticipationParams, CompanionParams, ControllerParams, GuardParams

# The closed loops here fly an ideal (or first-order) vehicle: nothing to anticipate
# (tests/test_anticipation.py covers the lead).
BASE = ControllerParams(anticipation=AnticipationParams(lead_gain=0.0))

H_P = 1.8
DT_PRED = 0.4  # the stub predictor's step
N_HIST = 6


class ConstantVelocity:
    """Predictor stub: extrapolates the last displacement of the history."""

    dt_s = DT_PRED
    n_history = 2

    def predict(self, history: np.ndarray, steps: int = 10) -> np.ndarray:
        last = history[..., -1, :]
        vel = last - history[..., -2, :]
        k = np.arange(1, steps + 1, dtype=float)
        return last[..., None, :] + k[:, None] * vel[..., None, :]


class FarOff(ConstantVelocity):
    """A badly wrong predictor: the human is forecast 10 m east of wherever they are."""

    def predict(self, history: np.ndarray, steps: int = 10) -> np.ndarray:
        return super().predict(history, steps) + np.array([10.0, 0.0])


def _scene(drone, drone_vel, human_at, human_vel, t, people=None, cylinders=None, boxes=None) -> Scene:
    """One scene; ``human_at(t)`` gives the human's (x, y, z) at time t (for the history)."""
    hist = np.array([human_at(t - DT_PRED * k)[:2] for k in range(N_HIST - 1, -1, -1)])
    extra = empty_scene_arrays()
    if people is not None and len(people):
        extra["people_pos"] = np.asarray(people, float)
        extra["people_mask"] = np.ones(len(people), bool)
    if cylinders is not None and len(cylinders):
        extra["cylinders"] = np.asarray(cylinders, float)
        extra["cylinders_mask"] = np.ones(len(cylinders), bool)
    if boxes is not None and len(boxes):
        extra["boxes"] = np.asarray(boxes, float)
        extra["boxes_mask"] = np.ones(len(boxes), bool)
    return Scene(
        drone_pos=np.asarray(drone, float), drone_vel=np.asarray(drone_vel, float),
        human_pos=np.asarray(human_at(t), float), human_vel=np.asarray(human_vel, float),
        human_history=hist, **extra,
    )


def _walker(u, start=(0.0, 0.0), heading=0.0, stop_at=math.inf):
    """A human walking straight at u m/s from ``start`` until ``stop_at`` seconds, then standing."""

    def at(t):
        s = u * min(max(t, -1e9), stop_at)
        return np.array([start[0] + s * math.cos(heading), start[1] + s * math.sin(heading), 1.7])

    def vel(t):
        w = u if t < stop_at else 0.0
        return np.array([w * math.cos(heading), w * math.sin(heading), 0.0])

    return at, vel


def _fly(params, drone, human_at, human_vel, seconds, predictor=None, people_at=None, people_vel=None,
         vehicle_tau_s=0.0):
    """Closed loop with an ideal vehicle (or, with ``vehicle_tau_s``, a first-order one
    v ← v + (1 − e^(−dt/τ))(v_cmd − v)); ``people_vel`` (P, 3) the people's velocities as the
    scene gives them. Returns the list of step outputs and the drone's position each step saw
    (outs[i] was computed with the drone at track[i])."""
    predictor = predictor or ConstantVelocity()
    dt = params.dt_s
    lag = 1.0 - math.exp(-dt / vehicle_tau_s) if vehicle_tau_s > 0 else 1.0

    def scene_at(drone, dv, t):
        sc = _scene(drone, dv, human_at, human_vel(t), t, people=None if people_at is None else people_at(t))
        return sc if people_vel is None else dataclasses.replace(sc, people_vel=np.asarray(people_vel, float))

    drone, dv, t = np.asarray(drone, float), np.zeros(3), 0.0
    scene = scene_at(drone, dv, t)
    state = ControllerState.initial(scene, params)
    outs, track = [], []
    for _ in range(int(round(seconds / dt))):
        out, state = step(scene, state, params, predictor)
        outs.append(out)
        track.append(drone)
        dv = out.velocity if lag == 1.0 else dv + lag * (out.velocity - dv)
        drone, t = drone + dv * dt, t + dt
        scene = scene_at(drone, dv, t)
    return outs, np.array(track)


def _expected_lag(p: ControllerParams, u: float) -> float:
    """Steady along-track offset e [m] of the drone from g_now (negative: behind) for a human
    walking straight at u: the goal forces balance the damping, both goals on the track,
    g_pred = g_now + u·T_h ahead (T_h the prediction horizon):
        α v0 sat((u T_h − e)/r_slow) + β v0 sat(−e/r_slow) = (α + β) u,  sat = clip to [−1, 1].
    Solved by bisection (the left side falls as e grows)."""

    def excess(e):
        sat = lambda x: max(-1.0, min(1.0, x))  # noqa: E731
        lhs = p.alpha * p.desired_speed_mps * sat((u * p.prediction_horizon_s - e) / p.slow_radius_m)
        lhs += p.beta * p.desired_speed_mps * sat(-e / p.slow_radius_m)
        return lhs - (p.alpha + p.beta) * u

    lo, hi = -5.0, 5.0
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if excess(mid) > 0 else (lo, mid)
    return (lo + hi) / 2


# --------------------------------------------------------------------------- companion point


def test_companion_point_left_of_the_walking_direction():
    cp = CompanionParams()  # 1.2 m at +90°, 1.8 m high
    for heading in (0.0, 0.7, math.pi, -2.0):
        g = companion_point(np.array([3.0, -1.0]), np.array(heading), cp)
        left = heading + math.pi / 2
        want = [3.0 + 1.2 * math.cos(left), -1.0 + 1.2 * math.sin(left), 1.8]
        np.testing.assert_allclose(g, want, atol=1e-12)


def test_heading_is_held_below_the_deadband():
    held = np.array([0.3, 0.3, 0.3])
    vel = np.array([[0.0, 1.0], [0.1, 0.1], [-0.19, 0.0]])  # 1 m/s north, then two below 0.2 m/s
    np.testing.assert_allclose(update_heading(vel, held, 0.2), [math.pi / 2, 0.3, 0.3])


def test_predicted_companion_point_is_at_the_horizon():
    p = BASE
    at, vel = _walker(1.2, start=(1.0, 2.0), heading=0.5)
    scene = _scene([1.0, 3.0, 1.8], [0, 0, 0], at, vel(0.0), 0.0)
    out, _ = step(scene, ControllerState.initial(scene, p), p, ConstantVelocity())
    ahead = 1.2 * p.prediction_horizon_s  # CV forecast: the human 1.44 m further along
    np.testing.assert_allclose(
        out.companion_pred - out.companion, [ahead * math.cos(0.5), ahead * math.sin(0.5), 0.0], atol=1e-9
    )
    left = 0.5 + math.pi / 2
    want = [1 + 1.2 * math.cos(left), 2 + 1.2 * math.sin(left), 1.8]
    np.testing.assert_allclose(out.companion, want, atol=1e-12)


def test_first_companion_point_of_a_standing_human_is_on_the_drone_side():
    p = BASE
    at, vel = _walker(0.0, start=(1.0, 1.0))
    for bearing in (0.0, 2.0, -2.5):
        drone = [1.0 + 3.0 * math.cos(bearing), 1.0 + 3.0 * math.sin(bearing), 1.0]
        scene = _scene(drone, [0, 0, 0], at, vel(0.0), 0.0)
        out, state = step(scene, ControllerState.initial(scene, p), p, ConstantVelocity())
        want = [1.0 + 1.2 * math.cos(bearing), 1.0 + 1.2 * math.sin(bearing), 1.8]
        np.testing.assert_allclose(out.companion, want, atol=1e-12)
        np.testing.assert_allclose(out.companion_pred, want, atol=1e-12)  # nobody walks: same point


# --------------------------------------------------------------------------- closed loop


def _push_out(p) -> float:
    """At rest the goal pull (α+β)·k·v0·y/r_slow balances the human's repulsion
    γ·A·exp((d − 1.2 − y)/B) (w = 1 for a still drone): solve for the outward offset y."""
    k, v0, rs = p.drone_person.k, p.desired_speed_mps, p.slow_radius_m
    A, B, d = p.drone_person.A, p.drone_person.B, p.drone_person.d
    y = 0.0
    for _ in range(200):
        y = p.gamma * A * math.exp((d - 1.2 - y) / B) / (k * v0 / rs * (p.alpha + p.beta))
    return y


def test_drone_converges_beside_a_walking_human():
    p = BASE
    u = 1.0
    at, vel = _walker(u, heading=0.3)
    # start 1.5 m behind and 0.8 m below the companion point, at rest
    outs, track = _fly(p, [-1.5, 1.0, 1.0], at, vel, 20.0)
    err = track - np.array([o.companion for o in outs])
    fwd = np.array([math.cos(0.3), math.sin(0.3), 0.0])
    left = np.array([-math.sin(0.3), math.cos(0.3), 0.0])
    last = err[-250:]  # the last 5 s
    assert np.linalg.norm(last, axis=1).max() < 0.15  # beside the human, not trailing or orbiting
    # the residual is the SFM's steady lag along the track, predicted independently
    np.testing.assert_allclose(last @ fwd, _expected_lag(p, u), atol=0.02)
    # the human's own repulsion pushes it out a little: at most the standing equilibrium (w = 1)
    assert np.abs(last @ left).max() <= _push_out(p) + 0.01
    assert np.abs(last[:, 2]).max() < 1e-3  # at the companion height
    # it walks with the human
    v = np.array([o.velocity for o in outs[-250:]])
    np.testing.assert_allclose(v, np.broadcast_to(u * fwd, v.shape), atol=0.01)
    assert not any(o.floor_active or o.fence_clamped or o.fence_outside for o in outs)


def test_steady_lag_without_prediction_is_larger():
    # "ASFM without prediction" (α = 0) trails by u·r_slow/v0: prediction is what closes the gap.
    u = 1.2
    p0 = dataclasses.replace(BASE, alpha=0.0, beta=1.0)
    p1 = BASE
    at, vel = _walker(u)
    lags = []
    for p in (p0, p1):
        outs, track = _fly(p, [0.0, 1.2, 1.8], at, vel, 12.0)
        lag = (track[-1] - outs[-1].companion)[0]
        np.testing.assert_allclose(lag, _expected_lag(p, u), atol=0.02)
        lags.append(abs(lag))
    np.testing.assert_allclose(_expected_lag(p0, u), -u * p0.slow_radius_m / p0.desired_speed_mps)
    assert lags[1] < lags[0] - 0.1


def test_drone_settles_at_the_companion_point_when_the_human_stops():
    p = BASE
    at, vel = _walker(1.0, stop_at=4.0)
    outs, track = _fly(p, [-1.0, 1.5, 1.2], at, vel, 16.0)
    g = outs[-1].companion
    np.testing.assert_allclose(g, [4.0, 1.2, 1.8], atol=1e-12)  # heading held: still to the left
    np.testing.assert_allclose(track[-1], g + [0.0, _push_out(p), 0.0], atol=2e-3)
    assert np.linalg.norm(outs[-1].velocity) < 1e-3


def test_alpha_zero_makes_the_prediction_irrelevant():
    at, vel = _walker(1.1, heading=-0.4)
    scene = _scene([0.3, 0.5, 1.5], [0.2, 0.1, 0.0], at, vel(0.0), 0.0, people=[[1.5, 1.5, 1.7]])
    totals = {}
    for alpha in (0.0, 0.4):
        p = dataclasses.replace(BASE, alpha=alpha, beta=1.0 - alpha)
        s0 = ControllerState.initial(scene, p)
        a, _ = step(scene, s0, p, ConstantVelocity())
        b, _ = step(scene, s0, p, FarOff())
        assert not np.allclose(a.f_goal_pred, b.f_goal_pred)  # the predictions do differ
        totals[alpha] = (a, b)
    a, b = totals[0.0]
    np.testing.assert_array_equal(a.f_total, b.f_total)
    np.testing.assert_array_equal(a.velocity, b.velocity)
    a, b = totals[0.4]
    assert not np.allclose(a.f_total, b.f_total)


def test_total_force_is_the_weighted_sum_of_the_reported_components():
    p = dataclasses.replace(BASE, alpha=0.3, beta=0.5, gamma=1.3, delta=0.7)
    at, vel = _walker(0.9)
    scene = _scene([0.2, 0.9, 1.4], [0.1, 0.0, 0.2], at, vel(0.0), 0.0,
                   people=[[1.0, 1.8, 1.7]], cylinders=[[0.5, 1.8, 0.3, 2.0]])
    out, _ = step(scene, ControllerState.initial(scene, p), p, ConstantVelocity())
    want = (
        0.3 * out.f_goal_pred + 0.5 * out.f_goal + 1.3 * out.f_people + 0.7 * out.f_obstacles + out.f_height
    )
    np.testing.assert_allclose(out.f_total, want, rtol=1e-12)
    assert np.linalg.norm(out.f_obstacles) > 0 and np.linalg.norm(out.f_people) > 0
    np.testing.assert_allclose(out.yaw, math.atan2(0.0 - 0.9, 0.0 - 0.2), rtol=1e-12)  # facing the human


def _check_limits_on_ordinary_ticks(outs, p, v_start):
    """Speed, acceleration and jerk of the commands, where no guard overrode the shaper."""
    sp, dt = p.shaping, p.dt_s
    v = np.array([v_start] + [o.velocity for o in outs])
    ordinary = np.array([not (o.floor_active or o.fence_clamped or o.fence_outside) for o in outs])
    acc = np.diff(v, axis=0) / dt  # acc[i]: into tick i
    acc_prev = np.concatenate([np.zeros((1, 3)), acc[:-1]])
    # after an override the shaper restarts from the sent command at rest acceleration; after the
    # floor's band (floor_band_keeps_course) it carries on from it with an acceleration of its
    # own (carried_acceleration), not seen in the commands: no jerk check on the tick after
    prev_ok = np.concatenate([[True], ordinary[:-1]])
    acc_prev = np.where(prev_ok[:, None], acc_prev, 0.0)
    band = np.array([o.floor_active and o.nearest_person_m >= p.guards.separation_floor_m for o in outs])
    after_band = np.concatenate([[False], band[:-1]])
    tol = 1e-6
    vel = v[1:][ordinary]
    assert np.all(np.hypot(vel[:, 0], vel[:, 1]) <= sp.max_speed_h_mps + tol)
    assert np.all(np.abs(vel[:, 2]) <= sp.max_speed_v_mps + tol)
    assert np.all(np.linalg.norm(acc[ordinary], axis=1) <= sp.max_accel_mps2 + tol)
    jerk = np.linalg.norm(acc - acc_prev, axis=1) / dt
    assert np.all(jerk[ordinary & ~after_band] <= sp.max_jerk_mps3 * (1 + 1e-6) + tol)
    return ordinary


def test_commands_respect_the_shaping_limits_in_a_crowd():
    p = BASE
    at, vel = _walker(1.3, heading=0.2)
    rng = np.random.default_rng(5)
    starts = rng.uniform([-2, -4], [12, 6], (8, 2))
    vels = rng.normal(0, 1.0, (8, 2))
    fwd, left = np.array([math.cos(0.2), math.sin(0.2)]), np.array([-math.sin(0.2), math.cos(0.2)])

    def people_at(t):
        # eight wanderers and one walking head-on through the companion point at t = 5 s
        oncoming = 1.3 * 5.0 * fwd + 1.2 * left - 1.0 * (t - 5.0) * fwd
        xy = np.vstack([starts + vels * t, oncoming])
        return np.concatenate([xy, np.full((9, 1), 1.7)], axis=1)

    outs, _ = _fly(p, [-2.0, 2.5, 0.8], at, vel, 12.0, people_at=people_at)
    ordinary = _check_limits_on_ordinary_ticks(outs, p, np.zeros(3))
    assert ordinary.mean() > 0.8  # the check covered most of the flight
    # the crowd did push: the force peaks exceed what the shaper lets through in one tick
    raw = np.array([o.raw_velocity for o in outs])
    sent = np.array([o.velocity for o in outs])
    assert np.max(np.linalg.norm(raw - sent, axis=1)) > p.shaping.max_accel_mps2 * p.dt_s


def test_coincident_drone_and_human_is_finite_and_escapes_upwards():
    p = BASE
    at, vel = _walker(0.0)
    scene = _scene([0.0, 0.0, 1.7], [0.0, 0.0, 0.0], at, vel(0.0), 0.0)
    out, state = step(scene, ControllerState.initial(scene, p), p, ConstantVelocity())
    for f in dataclasses.fields(out):
        if getattr(out, f.name) is not None:  # the other drones' outputs: None, there are none
            assert np.all(np.isfinite(getattr(out, f.name))), f.name
    assert out.floor_active
    # Straight up, at the escape speed or at what the fence's braking allows 2 m below its top.
    np.testing.assert_allclose(out.velocity[:2], 0.0, atol=1e-12)
    assert 0.5 < out.velocity[2] <= p.guards.escape_speed_mps


# --------------------------------------------------------------------------- batching


def _pad(rows, n, width):
    arr = np.zeros((n, width))
    mask = np.zeros(n, bool)
    if len(rows):
        arr[: len(rows)] = rows
    mask[: len(rows)] = True
    return arr, mask


def test_batched_step_equals_single_steps():
    fence = GuardParams(fence_min=(-6.0, -6.0, 0.3), fence_max=(6.0, 6.0, 3.0))
    p = dataclasses.replace(BASE, guards=fence)
    worlds = [
        # (drone start, walker, people, cylinders, boxes)
        ([-1.0, 1.0, 1.0], _walker(1.0, heading=0.0), [[2.0, 0.8, 1.7], [3.0, -1.0, 1.6]],
         [[1.5, 1.8, 0.3, 2.5]], []),
        ([0.5, 0.1, 1.8], _walker(0.8, start=(0.5, 0.5), heading=2.0), [], [],
         [[-1.5, 0.5, 0.0, -0.8, 1.5, 1.0]]),
        ([5.9, 0.0, 2.9], _walker(0.0, start=(5.0, -1.0)), [[5.5, 0.5, 1.7]], [], []),  # at the fence
        ([7.0, 3.0, 1.5], _walker(1.4, start=(4.0, 3.0), heading=-1.0), [],
         [[4.0, 4.0, 0.5, 3.0], [6.0, 2.0, 0.2, 1.0]], [[4.5, 1.0, 0.0, 5.0, 1.5, 2.0]]),  # outside
    ]
    E, T = len(worlds), 60
    P = max(len(w[2]) for w in worlds)
    C = max(len(w[3]) for w in worlds)
    K = max(len(w[4]) for w in worlds)
    pred = ConstantVelocity()
    dt = p.dt_s

    singles = []
    for drone, (at, vel), people, cyl, box in worlds:
        drone, dv, t, seq = np.array(drone, float), np.zeros(3), 0.0, []
        scene = _scene(drone, dv, at, vel(t), t, people=people, cylinders=cyl, boxes=box)
        state = ControllerState.initial(scene, p)
        for _ in range(T):
            out, state = step(scene, state, p, pred)
            seq.append(out)
            drone, dv, t = drone + out.velocity * dt, out.velocity, t + dt
            scene = _scene(drone, dv, at, vel(t), t, people=people, cylinders=cyl, boxes=box)
        singles.append(seq)

    def batch_scene(drones, dvs, t):
        parts = [
            _scene(drones[e], dvs[e], worlds[e][1][0], worlds[e][1][1](t), t) for e in range(E)
        ]
        pp = [_pad(w[2], P, 3) for w in worlds]
        cc = [_pad(w[3], C, 4) for w in worlds]
        bb = [_pad(w[4], K, 6) for w in worlds]
        return Scene(
            drone_pos=drones.copy(), drone_vel=dvs.copy(),
            human_pos=np.stack([s.human_pos for s in parts]),
            human_vel=np.stack([s.human_vel for s in parts]),
            human_history=np.stack([s.human_history for s in parts]),
            people_pos=np.stack([x[0] for x in pp]), people_mask=np.stack([x[1] for x in pp]),
            cylinders=np.stack([x[0] for x in cc]), cylinders_mask=np.stack([x[1] for x in cc]),
            boxes=np.stack([x[0] for x in bb]), boxes_mask=np.stack([x[1] for x in bb]),
        )

    drones = np.array([w[0] for w in worlds], float)
    dvs, t = np.zeros((E, 3)), 0.0
    scene = batch_scene(drones, dvs, t)
    state = ControllerState.initial(scene, p)
    seen = set()
    for i in range(T):
        out, state = step(scene, state, p, pred)
        for f in dataclasses.fields(out):
            got = getattr(out, f.name)
            if got is None:  # the other drones' outputs: there are none
                assert all(getattr(singles[e][i], f.name) is None for e in range(E)), f.name
                continue
            assert got.shape[0] == E, f.name
            for e in range(E):
                np.testing.assert_allclose(
                    got[e], getattr(singles[e][i], f.name), rtol=1e-12, atol=1e-12,
                    err_msg=f"{f.name}, scene {e}, tick {i}",
                )
        guards = ("floor_active", "fence_clamped", "fence_outside")
        seen |= {name for name in guards if np.any(getattr(out, name))}
        drones, dvs, t = drones + out.velocity * dt, out.velocity, t + dt
        scene = batch_scene(drones, dvs, t)
    # the comparison went through the guards' branches too
    assert seen == {"floor_active", "fence_clamped", "fence_outside"}


# ----------------------------------------------------------------------------------- give way
def _head_on(give_way_gain: float, seconds: float = 10.0):
    """The human walks north at 1.1 m/s with the drone 1.2 m to their left (west); a pedestrian
    who does not swerve walks south at 1.2 m/s straight down the drone's line. Closed loop with
    a first-order vehicle (τ 0.1 s). Returns companion errors, the drone's distance to the
    pedestrian, its body distance to anyone (the human too), and where the drone was when it
    passed the pedestrian: its x and how far behind the human (None if it never passed)."""
    base = BASE
    p = dataclasses.replace(base, guards=dataclasses.replace(base.guards, give_way_gain=give_way_gain))
    at, vel = _walker(1.1, heading=math.pi / 2)
    ped0, ped_v = np.array([-1.2, 8.0, 0.0]), np.array([0.0, -1.2, 0.0])
    outs, track = _fly(p, [-1.2, 0.0, 1.8], at, vel, seconds, people_at=lambda t: [ped0 + ped_v * t],
                       people_vel=ped_v[None, :], vehicle_tau_s=0.1)
    errs = np.linalg.norm(track - np.array([o.companion for o in outs]), axis=1)
    ts = p.dt_s * np.arange(len(track))
    peds = ped0 + ts[:, None] * ped_v
    seps = np.hypot(*(track[:, :2] - peds[:, :2]).T)
    nearest = np.array([float(o.nearest_person_m) for o in outs])
    passed = np.flatnonzero(track[:, 1] > peds[:, 1])
    if not passed.size:
        return errs, seps, nearest, None
    k = passed[0]
    return errs, seps, nearest, (float(track[k, 0]), float(at(ts[k])[1] - track[k, 1]))


def test_a_walker_heading_straight_at_the_drone_is_passed_not_followed_backwards():
    errs, seps, nearest, passed = _head_on(1.0)
    assert passed is not None
    x, behind = passed
    # round them on the side away from the human, or dropped in behind the human (single file,
    # as a person walking beside a friend does): never alongside, between the two
    assert x < -1.2 - 0.3 or behind > 0.5, passed
    # passing a stranger at the pace near strangers (1.2 m/s within 1.5 m) it falls behind for a
    # while: under 2 s beyond 1 m, against > 3 s for a drone herded back (the test below)
    assert errs.max() < 1.5 and (errs > 1.0).sum() * 0.02 < 2.0
    assert seps.min() >= 0.5 + 0.2 and nearest.min() >= 0.5 + 0.2  # clear of the floor, the human's too
    assert errs[-50:].max() < 0.3  # and back beside the human


def test_without_giving_way_the_same_walker_herds_the_drone_back():
    errs, seps, nearest, passed = _head_on(0.0)
    assert errs.max() > 3.0 and (errs > 1.0).sum() * 0.02 > 3.0
    assert seps.min() >= 0.5  # the envelope and the floor still keep it safe, only far behind


def test_a_drone_over_a_head_escapes_sideways_not_up():
    # 0.6 m above a standing pedestrian's head, 0.3 m to the side: clear by body distance
    # (0.67 m), but an overflight: the floor acts and moves it off the space over their head.
    p = BASE
    at, vel = _walker(0.0, start=(-3.0, 0.0))
    scene = _scene([0.3, 0.0, 2.4], [0.0, 0.0, 0.0], at, vel(0.0), 0.0, people=[[0.0, 0.0, 0.0]])
    out, _ = step(scene, ControllerState.initial(scene, p), p, ConstantVelocity())
    assert out.floor_active and abs(out.nearest_person_m - 0.3) < 1e-9
    np.testing.assert_allclose(out.velocity, [p.guards.escape_speed_mps, 0.0, 0.0], atol=1e-9)


# --------------------------------------------------------------------------- round the human


def test_a_way_through_the_human_is_turned_round_them_and_a_clear_way_is_kept():
    human = np.zeros((1, 2))
    # From 1.2 m north to 1.2 m south (through the human): towards the tangent point of the 0.9 m
    # circle on the side of the shorter turn (the goal is a little east: round the east side).
    pos, goal = np.array([[0.0, 1.2, 1.8]]), np.array([[0.1, -1.2, 1.8]])
    out = around_person(pos, goal, human, 0.9)
    d = out[0, :2] - pos[0, :2]
    assert np.linalg.norm(d) == pytest.approx(np.linalg.norm(goal[0, :2] - pos[0, :2]))  # same distance
    t = 0.9 * np.array([math.sin(math.acos(0.9 / 1.2)), 0.9 / 1.2])  # the east tangent point
    np.testing.assert_allclose(d / np.linalg.norm(d), (t - pos[0, :2]) / np.linalg.norm(t - pos[0, :2]))
    assert out[0, 2] == 1.8
    # The segment from the drone along the new way passes the human no closer than the circle
    s = np.linspace(0.0, 1.0, 101)[:, None] * (t - pos[0, :2]) + pos[0, :2]
    assert np.linalg.norm(s, axis=1).min() >= 0.9 - 1e-9
    # West of the line: round the west side
    assert around_person(pos, np.array([[-0.1, -1.2, 1.8]]), human, 0.9)[0, 0] < 0
    # A way that passes 1.0 m from the human, a goal inside the circle, radius 0: unchanged
    for g, r in (([1.0, -1.0, 1.8], 0.9), ([0.0, -0.5, 1.8], 0.9), ([0.1, -1.2, 1.8], 0.0)):
        p2 = np.array([[1.0, 1.0, 1.8]]) if g[0] == 1.0 else pos
        np.testing.assert_array_equal(around_person(p2, np.array([g]), human, r), [g])
    # From inside the circle: out along a bearing 45° round towards the goal's side
    inside = around_person(np.array([[0.0, 0.5, 1.8]]), goal, human, 0.9)
    assert inside[0, 0] > 0 and np.isfinite(inside).all()


def test_a_late_tick_steps_through_the_slots_it_missed_and_keeps_wall_time():
    """late_step: a tick two periods after the last steps twice on its scene — the shaper's
    command moves as far as two ticks' acceleration allows, not one — and the vehicle model is fed
    the command that was held in the missed slot, not the one computed there and never sent; one
    slot is the plain step, bit for bit."""
    from asfm.daemon.controller import late_step
    from asfm.daemon.model.response import model_step

    params, pred = ControllerParams(), ConstantVelocity()
    at, vel = _walker(1.2)
    scene = _scene([-3.0, -1.0, 1.8], [0.0, 0.0, 0.0], at, vel(0.0), 0.0)
    st0 = ControllerState.initial(scene, params)

    def run(st):
        return step(scene, st, params, pred)

    held = np.zeros(3)
    one_out, one = late_step(run, st0, params, 1, held)
    plain_out, plain = run(st0)
    np.testing.assert_array_equal(one_out.velocity, plain_out.velocity)
    np.testing.assert_array_equal(one.vehicle.lead, plain.vehicle.lead)
    two_out, two = late_step(run, st0, params, 2, held)
    _, mid = run(st0)
    ref_out, ref = run(dataclasses.replace(
        mid, vehicle=model_step(st0.vehicle, held, params.dt_s, params.anticipation.response, st0.accel_ff),
        accel_ff=st0.accel_ff))
    np.testing.assert_array_equal(two_out.velocity, ref_out.velocity)
    np.testing.assert_array_equal(two.vehicle.lead, ref.vehicle.lead)
    # from rest towards a goal metres away, jerk-limited: two ticks' worth (3×), not one tick's
    assert np.linalg.norm(two_out.velocity) > 2.5 * np.linalg.norm(one_out.velocity) > 0.0
    # the held command, not the unsent one, went through the model
    unsent = late_step(run, st0, params, 2, mid.shaping.vel)[1]
    assert not np.array_equal(two.vehicle.lead, unsent.vehicle.lead)
