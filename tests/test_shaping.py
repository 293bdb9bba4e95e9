"""Command shaping (daemon/model/shaping.py): the low-pass, and the velocity limiter whose every
command must respect the speed, acceleration and jerk limits at every tick."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from asfm.daemon.model.params import ShapingParams
from asfm.daemon.model.shaping import ShapingState, limit_velocity, lowpass

B = 3  # shapers run side by side in one batch
REL, ABS = 1e-7, 1e-9  # float tolerance on every limit

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


def _log_uniform(lo: float, hi: float):
    return st.floats(math.log(lo), math.log(hi)).map(math.exp)


@st.composite
def limits(draw, *, dt=(0.001, 0.5), accel=(0.05, 50.0), jerk=(0.1, 1000.0), allow_inf=True):
    def maybe_inf(s):
        return (s | st.just(math.inf)) if allow_inf else s

    p = ShapingParams(
        force_tau_s=0.0,
        max_speed_h_mps=draw(_log_uniform(0.05, 20.0)),
        max_speed_v_mps=draw(_log_uniform(0.05, 10.0)),
        max_accel_mps2=draw(maybe_inf(_log_uniform(*accel))),
        max_jerk_mps3=draw(maybe_inf(_log_uniform(*jerk))),
    )
    return p, draw(_log_uniform(*dt))


def _clip_target(t, p):
    """The nearest velocity inside the speed limits (horizontal and vertical separately)."""
    out = np.array(t, dtype=float)
    h = np.hypot(out[..., 0], out[..., 1])
    scale = np.where(h > p.max_speed_h_mps, p.max_speed_h_mps / np.maximum(h, 1e-300), 1.0)
    out[..., :2] *= scale[..., None]
    out[..., 2] = np.clip(out[..., 2], -p.max_speed_v_mps, p.max_speed_v_mps)
    return out


def _run(state, targets, dt, p):
    """Feed one target per tick; return the commands (T+1, B, 3) including the start."""
    cmds = [state.vel]
    for t in targets:
        v, a = limit_velocity(state, t, dt, p)
        state = ShapingState(state.force_lp, v, a)
        cmds.append(v)
    return np.array(cmds), state


def _assert_within_limits(cmds, dt, p, acc0=None):
    """Speed, acceleration and jerk measured from the commands themselves (what the vehicle sees),
    the acceleration before the first command being ``acc0`` (default: at rest)."""
    h = np.hypot(cmds[..., 0], cmds[..., 1])
    assert np.all(h <= p.max_speed_h_mps * (1 + REL) + ABS), h.max()
    assert np.all(np.abs(cmds[..., 2]) <= p.max_speed_v_mps * (1 + REL) + ABS)
    acc = np.diff(cmds, axis=0) / dt
    acc = np.concatenate([np.zeros_like(acc[:1]) if acc0 is None else acc0[None], acc])
    # dividing a velocity difference by dt magnifies its rounding: allow for it
    slack = 1e-12 * (1 + np.abs(cmds).max()) / dt
    a_norm = np.linalg.norm(acc, axis=-1)
    assert np.all(a_norm <= p.max_accel_mps2 * (1 + REL) + ABS + slack), a_norm.max()
    jerk = np.linalg.norm(np.diff(acc, axis=0), axis=-1) / dt
    assert np.all(jerk <= p.max_jerk_mps3 * (1 + REL) + ABS + 2 * slack / dt), jerk.max()


def _ticks_to_settle(p: ShapingParams, dt: float) -> int:
    """An upper bound on the ticks to reach a constant target from any reachable state.

    Every velocity the shaper can hold, and the velocity it comes to rest at when it ramps its
    acceleration down, lies in the speed set, whose diameter is D. From the worst state the
    shaper ramps its acceleration a₀ down (a₀/J), then crosses D with a jerk-limited profile:
    at most D/A + A/J with an acceleration plateau, 2√(D/J) without. |a₀| ≤ A, and the rest
    velocity stays in the speed set, so also |a₀|²/(2J) ≤ D.
    """
    D = 2 * math.hypot(p.max_speed_h_mps, p.max_speed_v_mps)
    A, J = p.max_accel_mps2, p.max_jerk_mps3
    if math.isinf(J):
        T = 0.0 if math.isinf(A) else D / A
    else:
        a_eff = min(A, math.sqrt(2 * J * D))
        T = 2 * a_eff / J + (0.0 if math.isinf(A) else D / A) + 2 * math.sqrt(D / J)
    return math.ceil(T / dt) + 5  # a few ticks of discretisation at the phase changes


@settings(max_examples=150, deadline=None)
@given(
    limits(),
    arrays(np.float64, (B, 3), elements=finite),
    st.integers(1, 40).flatmap(lambda n: arrays(np.float64, (n, B, 3), elements=finite)),
)
def test_shaped_commands_never_exceed_any_limit(lim, v_start, targets):
    p, dt = lim
    state = ShapingState.initial(v_start, p)
    cmds, _ = _run(state, targets, dt, p)
    _assert_within_limits(cmds, dt, p)


@settings(max_examples=40, deadline=None)
@given(
    limits(dt=(0.02, 0.1), accel=(1.0, 30.0), jerk=(5.0, 500.0)),
    arrays(np.float64, (B, 3), elements=st.floats(-10, 10)),
    st.integers(0, 30).flatmap(lambda n: arrays(np.float64, (n, B, 3), elements=st.floats(-20, 20))),
    arrays(np.float64, (B, 3), elements=st.floats(-20, 20)),
)
def test_shaped_commands_converge_to_a_constant_target(lim, v_start, wander, target):
    p, dt = lim
    # wander first: the shaper meets the constant target with any velocity and acceleration
    _, state = _run(ShapingState.initial(v_start, p), wander, dt, p)
    n = _ticks_to_settle(p, dt)
    acc0 = state.acc
    cmds, state = _run(state, np.broadcast_to(target, (n, B, 3)), dt, p)
    goal = _clip_target(target, p)
    np.testing.assert_allclose(cmds[-1], goal, atol=1e-6)
    _assert_within_limits(cmds, dt, p, acc0)
    # and it stays there
    more, _ = _run(state, np.broadcast_to(target, (5, B, 3)), dt, p)
    np.testing.assert_allclose(more, np.broadcast_to(goal, more.shape), atol=1e-6)


def test_converges_without_overshoot_in_one_dimension():
    p = ShapingParams(max_speed_h_mps=3.0, max_speed_v_mps=1.0, max_accel_mps2=2.0, max_jerk_mps3=4.0)
    state = ShapingState.initial(np.zeros(3), p)
    cmds, _ = _run(state, np.broadcast_to([2.0, 0.0, 0.0], (400, 3)), 0.02, p)
    vx = cmds[:, 0]
    assert vx.max() <= 2.0 + 1e-9  # no overshoot of the target
    assert np.all(np.diff(vx) >= -1e-12)  # monotone approach
    assert abs(vx[-1] - 2.0) < 1e-9
    np.testing.assert_array_equal(cmds[:, 1:], 0.0)


def test_unlimited_shaper_passes_the_target_through():
    inf = math.inf
    p = ShapingParams(max_speed_h_mps=inf, max_speed_v_mps=inf, max_accel_mps2=inf, max_jerk_mps3=inf)
    state = ShapingState.initial(np.zeros((2, 3)), p)
    t = np.array([[30.0, -4.0, 7.0], [0.1, 0.2, -0.3]])
    v, _ = limit_velocity(state, t, 0.02, p)
    np.testing.assert_allclose(v, t, rtol=1e-12)


def test_speed_only_shaper_clips_horizontal_and_vertical_separately():
    inf = math.inf
    p = ShapingParams(max_speed_h_mps=1.0, max_speed_v_mps=0.5, max_accel_mps2=inf, max_jerk_mps3=inf)
    v, _ = limit_velocity(ShapingState.initial(np.zeros(3), p), np.array([3.0, 4.0, -2.0]), 0.02, p)
    np.testing.assert_allclose(v, [0.6, 0.8, -0.5], rtol=1e-12)


def test_initial_state_clips_the_measured_velocity():
    p = ShapingParams(max_speed_h_mps=1.0, max_speed_v_mps=0.5)
    s = ShapingState.initial(np.array([0.0, -2.0, 3.0]), p)
    np.testing.assert_allclose(s.vel, [0.0, -1.0, 0.5])
    np.testing.assert_array_equal(s.acc, 0.0)


# --------------------------------------------------------------------------- low-pass


@settings(max_examples=100, deadline=None)
@given(
    arrays(np.float64, (4, 3), elements=finite),
    arrays(np.float64, (4, 3), elements=finite),
    _log_uniform(1e-4, 10.0),
)
def test_lowpass_with_zero_tau_is_identity(prev, x, dt):
    np.testing.assert_array_equal(lowpass(prev, x, dt, 0.0), x)


def test_lowpass_is_exact_for_a_constant_input():
    tau, dt = 0.15, 0.02
    x, f0 = np.array([1.0, -2.0, 0.5]), np.zeros(3)
    f = f0
    for n in range(1, 51):
        f = lowpass(f, x, dt, tau)
        np.testing.assert_allclose(f, x + (f0 - x) * math.exp(-n * dt / tau), rtol=1e-10)


def _bisection_reference(state, target, dt, p, iters=12):
    """The limiter's search written out the slow, obvious way: per row, bisect the fraction of
    the way from the safe step (acceleration ramped down at the jerk limit) to the desired step
    for the largest one that keeps speed and rest velocity inside the limits."""
    from asfm.daemon.model import shaping as sh

    v0, a0 = state.vel, state.acc
    t = sh.clip_speed(target, p.max_speed_h_mps, p.max_speed_v_mps)
    a_des = sh._desired_accel(t - v0, dt, p)
    js = p.max_jerk_mps3 * dt
    a1 = sh._clamp_norm(a0 + sh._clamp_norm(a_des - a0, js), p.max_accel_mps2)
    out = np.array(a1)
    for i in np.ndindex(v0.shape[:-1]):
        def ok(a, i=i):
            v = v0[i] + a * dt
            rest = sh.rest_velocity(v, a, dt, p.max_jerk_mps3)
            return bool(sh.within_speed(v, p) & sh.within_speed(rest, p))

        if ok(a1[i]):
            continue
        m0 = float(np.linalg.norm(a0[i]))
        safe = a0[i] * (max(m0 - js, 0.0) / m0) if m0 > 0 else np.zeros(3)
        lo, hi = 0.0, 1.0
        for _ in range(iters):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if ok(safe + mid * (a1[i] - safe)) else (lo, mid)
        out[i] = safe + lo * (a1[i] - safe)
    return v0 + out * dt, out


def test_limiter_search_equals_bisection_on_saturating_commands():
    """The batched grid search gives exactly the bisection's command, also when only some rows of
    the batch saturate (a row's result never depends on its batch-mates)."""
    rng = np.random.default_rng(7)
    searched = 0
    for _ in range(60):
        p = ShapingParams(force_tau_s=0.0, max_speed_h_mps=float(rng.uniform(0.3, 3)),
                          max_speed_v_mps=float(rng.uniform(0.2, 1.5)),
                          max_accel_mps2=float(rng.uniform(0.5, 5)),
                          max_jerk_mps3=float(rng.uniform(0.5, 30)))
        dt = float(rng.uniform(0.01, 0.3))
        state = ShapingState.initial(rng.normal(0, 1, (4, 3)), p)
        for _ in range(15):
            target = rng.normal(0, 3, (4, 3))
            v, a = limit_velocity(state, target, dt, p)
            v_ref, a_ref = _bisection_reference(state, target, dt, p)
            np.testing.assert_allclose(a, a_ref, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(v, v_ref, rtol=1e-12, atol=1e-12)
            searched += int(np.any(np.abs(a - _bisection_reference(state, target, dt, p, iters=0)[1]) > 0))
            state = ShapingState(state.force_lp, v, a)
    assert searched > 50  # the search path really ran
