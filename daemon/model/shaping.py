"""Command shaping: what the drone is told is smooth (the thesis's Fig 8.2 shows raw force
peaks reaching the drone; its future work asks to smooth them).

Two stages, both pure and batched over leading dimensions:

1. First-order low-pass on the force, exact for a constant input over one tick:
   f̃ ← f̃ + (1 − e^(−dt/τ)) (F − f̃), τ = ``force_tau_s`` (τ = 0 disables it).
2. Limits on the velocity command v (ENU m/s): horizontal speed |v_xy| ≤ ``max_speed_h_mps``,
   vertical |v_z| ≤ ``max_speed_v_mps``, acceleration |a| = |Δv|/dt ≤ ``max_accel_mps2`` and
   jerk |Δa|/dt ≤ ``max_jerk_mps3`` (inf disables a limit).

All limits hold at every tick, not just on average. The jerk limit is what makes that hard:
with a bounded jerk the acceleration cannot stop instantly, so the command must start
easing off before it reaches a speed limit. The shaper keeps the invariant that the
*rest velocity* — the velocity reached by ramping the current acceleration down to zero at the
jerk limit — lies inside the speed limits. Ramping down at the jerk limit always keeps that
invariant (the rest velocity does not move), so a feasible step always exists; each tick
takes the most aggressive step towards the target on the segment between that safe step and
the desired one that still keeps the invariant: the largest fraction k/4096 of the way that is
feasible, found by a two-stage grid search (65 fractions, then 65 between the last feasible one
and the next), each stage one batched feasibility test. Feasibility is monotone along the
segment, so this is exactly the result of 12 bisection steps at 2 array passes instead of 12:
the daemon runs one drone, where numpy's per-call overhead is the cost.
The desired acceleration towards a target velocity follows the braking curve
m = −J·dt/2 + √((J·dt/2)² + 2·J·|Δv|), the discrete form of a = √(2·J·|Δv|), so the command
converges to a constant target without overshoot beyond one tick's rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .forces import clip_speed, norm
from .params import ShapingParams

_GRID = 64  # fractions per stage: resolution 1 / _GRID² = 1/4096
_TOL = 1e-9


@dataclass(frozen=True)
class ShapingState:
    """Filtered force f̃ (..., 3) m/s², last velocity command v (..., 3) m/s, last command
    acceleration a (..., 3) m/s²."""

    force_lp: np.ndarray
    vel: np.ndarray
    acc: np.ndarray

    @classmethod
    def initial(cls, vel: np.ndarray, params: ShapingParams) -> ShapingState:
        """Start from a (measured) velocity, clipped into the speed limits, at rest acceleration."""
        v = clip_speed(np.asarray(vel, dtype=float), params.max_speed_h_mps, params.max_speed_v_mps)
        return cls(force_lp=np.zeros_like(v), vel=v, acc=np.zeros_like(v))


def lowpass(prev: np.ndarray, x: np.ndarray, dt: float, tau_s: float) -> np.ndarray:
    """f̃ ← f̃ + (1 − e^(−dt/τ)) (x − f̃); τ ≤ 0 passes x through."""
    if tau_s <= 0:
        return np.asarray(x, dtype=float)
    return prev + (1.0 - math.exp(-dt / tau_s)) * (x - prev)


def _clamp_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """v scaled down to |v| ≤ limit (unchanged inside: limit / max(|v|, limit) is exactly 1)."""
    if math.isinf(limit):
        return v
    if limit <= 0:
        return np.zeros_like(v)
    return v * (limit / np.maximum(norm(v), limit))[..., None]


def rest_velocity(vel: np.ndarray, acc: np.ndarray, dt: float, max_jerk: float) -> np.ndarray:
    """Velocity reached if |a| is cut by J·dt per tick until zero (direction kept):
    v + dt · Σ_{i=1..n} (|a| − i·J·dt) · â, n = ⌊|a| / (J·dt)⌋ (closed form)."""
    if math.isinf(max_jerk):
        return vel
    m = norm(acc)
    q = max_jerk * dt
    n = np.floor(m / q)
    total = n * (m - q * (n + 1.0) / 2.0)
    return vel + acc * (dt * total / np.where(m > 0, m, 1.0))[..., None]


def within_speed(vel: np.ndarray, params: ShapingParams) -> np.ndarray:
    h = norm(vel[..., :2]) <= params.max_speed_h_mps * (1 + _TOL) + _TOL
    v = np.abs(vel[..., 2]) <= params.max_speed_v_mps * (1 + _TOL) + _TOL
    return h & v


def _desired_accel(err: np.ndarray, dt: float, p: ShapingParams) -> np.ndarray:
    mag = norm(err)
    want = mag / dt
    if not math.isinf(p.max_jerk_mps3):
        h = p.max_jerk_mps3 * dt / 2.0
        brake = np.sqrt(h * h + 2.0 * p.max_jerk_mps3 * mag) - h
        want = np.minimum(want, brake)
    want = np.minimum(want, p.max_accel_mps2)
    return err * (want / np.where(mag > 0, mag, 1.0))[..., None]


def _keeps_invariant(v0: np.ndarray, a: np.ndarray, dt: float, p: ShapingParams) -> np.ndarray:
    """Does the step with acceleration ``a`` from ``v0`` keep the velocity and its rest velocity
    inside the speed limits?"""
    return _state_within(v0 + a * dt, a, dt, p)


def _state_within(v: np.ndarray, a: np.ndarray, dt: float, p: ShapingParams) -> np.ndarray:
    """The shaper's invariant on a state (v, a): the velocity and its rest velocity inside the
    speed limits."""
    return within_speed(v, p) & within_speed(rest_velocity(v, a, dt, p.max_jerk_mps3), p)


def carried_acceleration(vel: np.ndarray, acc: np.ndarray, dt: float, p: ShapingParams) -> np.ndarray:
    """The acceleration (..., 3) the shaper carries on with from a velocity a guard has cut
    (``vel``, ``acc`` (..., 3)): ``acc`` where the state keeps the invariant
    (:func:`_state_within`), else at rest (0), the restart's own invariant."""
    return np.where(_state_within(vel, acc, dt, p)[..., None], acc, 0.0)


def limit_velocity(
    state: ShapingState, target: np.ndarray, dt: float, params: ShapingParams
) -> tuple[np.ndarray, np.ndarray]:
    """One tick of the velocity limiter: (new command v (..., 3), its acceleration a (..., 3)).

    ``target`` is the velocity the model asks for (clipped into the speed limits first).
    """
    v0, a0 = state.vel, state.acc
    target = clip_speed(target, params.max_speed_h_mps, params.max_speed_v_mps)
    a_des = _desired_accel(target - v0, dt, params)
    jerk_step = params.max_jerk_mps3 * dt
    # Clamp into the jerk ball around a0, then project onto the accel ball; projection onto a
    # convex set is non-expansive, so the result stays inside the jerk ball (a0 is inside both).
    a1 = _clamp_norm(a0 + _clamp_norm(a_des - a0, jerk_step), params.max_accel_mps2)

    ok = _keeps_invariant(v0, a1, dt, params)
    if ok.all():
        return v0 + a1 * dt, a1
    # Only the rows whose desired step breaks the invariant are searched.
    a1f, a0f, v0f = a1.reshape(-1, 3), a0.reshape(-1, 3), v0.reshape(-1, 3)
    rows = np.flatnonzero(~ok.reshape(-1))
    a_start, v_start = a0f[rows], v0f[rows][:, None, :]
    if math.isinf(jerk_step):
        a_safe = np.zeros_like(a_start)
    else:
        m0 = norm(a_start)
        a_safe = a_start * (np.maximum(m0 - jerk_step, 0.0) / np.where(m0 > 0, m0, 1.0))[:, None]
    span = a1f[rows] - a_safe
    steps = np.arange(_GRID + 1.0)

    def last_feasible(base: np.ndarray, scale: float) -> np.ndarray:
        """Per row, the largest i with fractions base + j·scale feasible for every j ≤ i
        (j = 0 is known feasible), as base + i·scale."""
        frac = base[:, None] + steps[None, :] * scale
        good = _keeps_invariant(v_start, a_safe[:, None, :] + frac[..., None] * span[:, None, :], dt, params)
        good[:, 0] = True
        first_bad = np.where(good.all(axis=1), _GRID + 1, (~good).argmax(axis=1))
        return base + (first_bad - 1) * scale

    coarse = last_feasible(np.zeros(len(rows)), 1.0 / _GRID)
    frac = np.minimum(last_feasible(coarse, 1.0 / _GRID**2), 1.0)
    a_out = a1f.copy()
    a_out[rows] = a_safe + frac[:, None] * span
    a = a_out.reshape(a1.shape)
    return v0 + a * dt, a
