"""The companion point: where the drone should be beside the human.

g = p_h + d_c · [cos(θ_h + φ_c), sin(θ_h + φ_c), 0] + [0, 0, h_c]

p_h is the human's position projected to the floor (z = 0: a mocap marker on the head or
shoulders says nothing about where the drone should fly), θ_h the human's heading from its
velocity, held while the human walks slower than a deadband; d_c [m], φ_c [rad, positive to
the human's left], h_c [m above the floor] from :class:`CompanionParams`.

When the human turns, the point swings round them, and the straight way to it can pass through
them: :func:`around_person` turns the way to a goal so it goes round a circle about the human.
"""

from __future__ import annotations

import math

import numpy as np

from .params import CompanionParams


def update_heading(
    vel_xy: np.ndarray, held: np.ndarray, deadband_mps: float, max_step_rad: float = math.inf
) -> np.ndarray:
    """θ_h = atan2(v_y, v_x) while |v_xy| ≥ deadband, else the held heading; the change from the
    held heading is limited to ±``max_step_rad`` (the shorter way round). (..., 2), (...) → (...).

    The limit makes the companion point swing round the human at most ω·d_c m/s (ω the heading
    rate limit): a walker turning a corner would otherwise throw the point 1.7 m in one tick, and
    a point that moves faster than the drone can fly only drags it across the person."""
    vx, vy = vel_xy[..., 0], vel_xy[..., 1]
    fresh = np.arctan2(vy, vx)
    if math.isfinite(max_step_rad):
        turn = np.remainder(fresh - held + math.pi, 2 * math.pi) - math.pi
        fresh = held + np.minimum(np.maximum(turn, -max_step_rad), max_step_rad)
    return np.where(np.hypot(vx, vy) >= deadband_mps, fresh, held)


def companion_point(human_xy: np.ndarray, heading: np.ndarray, params: CompanionParams) -> np.ndarray:
    """g (..., 3) from the human's floor position (..., 2) and heading θ_h (...) [rad]."""
    ang = heading + params.angle_rad
    out = np.empty(np.shape(heading) + (3,))
    out[..., 0] = human_xy[..., 0] + params.distance_m * np.cos(ang)
    out[..., 1] = human_xy[..., 1] + params.distance_m * np.sin(ang)
    out[..., 2] = params.height_m
    return out


def around_person(pos: np.ndarray, goal: np.ndarray, human_xy: np.ndarray, radius_m: float) -> np.ndarray:
    """The goal, moved so the way to it goes round the human: (..., 3) → (..., 3).

    In the floor plane, with c the human (where they will be: the caller's choice), r the drone
    and g the goal: where the segment r → g passes closer than ``radius_m`` (R) to c, and g
    itself is outside the circle of R about c, the goal is replaced by the point at the same
    distance |g − r| from r in the direction of the tangent point t on that circle
    (t = c + R·[cos β, sin β], β = ψ_r ± arccos(R / |r − c|), ψ_r the bearing of r from c), on the
    side of the shorter turn from r's bearing to g's. From inside the circle, the way leads out
    along the bearing ψ_r ± π/4 at R. The distance is kept so the goal force's slow-down
    (:func:`asfm.daemon.model.forces.goal_force`) still acts only at the goal itself; z is the
    goal's. Elsewhere the goal is returned unchanged. ``radius_m`` 0: off.
    """
    if not radius_m > 0:
        return goal
    r, g = pos[..., :2], goal[..., :2]
    seg = g - r
    seg_len2 = (seg * seg).sum(axis=-1)
    rel_r, rel_g = r - human_xy, g - human_xy
    t = np.clip(-(rel_r * seg).sum(axis=-1) / np.maximum(seg_len2, 1e-12), 0.0, 1.0)
    near = rel_r + t[..., None] * seg
    R2 = radius_m * radius_m
    blocked = ((near * near).sum(axis=-1) < R2) & ((rel_g * rel_g).sum(axis=-1) >= R2) & (seg_len2 > 1e-12)
    if not np.any(blocked):
        return goal
    d_r = np.sqrt((rel_r * rel_r).sum(axis=-1))
    psi_r = np.arctan2(rel_r[..., 1], rel_r[..., 0])
    turn = np.remainder(np.arctan2(rel_g[..., 1], rel_g[..., 0]) - psi_r + math.pi, 2 * math.pi) - math.pi
    side = np.where(turn >= 0, 1.0, -1.0)
    outside = np.arccos(np.minimum(radius_m / np.maximum(d_r, 1e-12), 1.0))
    beta = psi_r + side * np.where(d_r > radius_m, outside, math.pi / 4)
    tx = human_xy[..., 0] + radius_m * np.cos(beta) - r[..., 0]
    ty = human_xy[..., 1] + radius_m * np.sin(beta) - r[..., 1]
    scale = np.sqrt(seg_len2 / np.maximum(tx * tx + ty * ty, 1e-12))
    out = goal.copy()
    out[..., 0] = np.where(blocked, r[..., 0] + tx * scale, goal[..., 0])
    out[..., 1] = np.where(blocked, r[..., 1] + ty * scale, goal[..., 1])
    return out
