"""The companion point: where the drone should be beside the human.

g = p_h + d_c · [cos(θ_h + φ_c), sin(θ_h + φ_c), 0] + [0, 0, h_c]

p_h is the human's position projected to the floor (z = 0: a mocap marker on the head or
shoulders says nothing about where the drone should fly), θ_h the human's heading from its
velocity, held while the human walks slower than a deadband; d_c [m], φ_c [rad, positive to
the human's left], h_c [m above the floor] from :class:`CompanionParams`.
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
