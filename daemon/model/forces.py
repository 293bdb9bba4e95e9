"""Social forces of the 3D Aerial Social Force Model (ASFM).

Every force is an acceleration in m/s² (unit mass), in the ENU world frame. Every function
takes arrays with any leading batch dimensions ``...`` (experiments, agents) and is
vectorized over bodies: pairwise terms broadcast to ``(..., A, P, 3)``; there is no Python
loop over pairs. Notation: r agent position, v its velocity, ê = v/|v|.

Bodies are vertical segments: a person stands on the floor and occupies z ∈ [0, h_p]
(default h_p = 1.8 m); a drone is a point (z_lo = z_hi = z). The distance between two bodies
is the distance between the nearest points of their segments.

Sources: Helbing & Molnár's social force model as used in the thesis (goal and interaction
forces, parameters of Table 6.1); the thesis's future-work "penalizing force" on height
(here the height-compensation force, eq. ``height_force``).
"""

from __future__ import annotations

import math

import numpy as np

from .params import ControllerParams, ObstacleParams, SocialParams

_EPS = 1e-9


def norm(v: np.ndarray) -> np.ndarray:
    """|v| over the last axis."""
    # Not np.vecdot (faster at the daemon's batch of one): it may hand the sum to BLAS, whose
    # summation order depends on the array layout, and a row's result would then depend on
    # its batch-mates (the sweep must equal single runs bit for bit). The multiply-and-reduce
    # sums the components in order whatever the layout.
    return np.sqrt((v * v).sum(axis=-1))


def unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(v/|v|, |v|); the zero vector maps to the zero vector."""
    n = norm(v)
    big = n > _EPS
    return v * (big / np.where(big, n, 1.0))[..., None], n


def goal_force(
    pos: np.ndarray, vel: np.ndarray, goal: np.ndarray, k: float, v0: float, r_slow: float
) -> np.ndarray:
    """Goal attraction (SFM): f_goal(g) = k (v0 · s · ê(g − r) − v), s = min(1, |g − r| / r_slow).

    k [1/s], v0 [m/s] desired speed, r_slow [m] radius inside which the desired speed falls
    linearly to zero, so the agent settles at the goal instead of orbiting it.
    Shapes: pos, vel, goal (..., 3) → (..., 3).
    """
    e, dist = unit(goal - pos)
    s = np.minimum(1.0, dist / r_slow) if r_slow > 0 else np.ones_like(dist)
    return k * (v0 * s[..., None] * e - vel)


def segment_offset(
    agent_pos: np.ndarray,
    agent_height: float,
    other_pos: np.ndarray,
    other_height: float,
) -> np.ndarray:
    """Vector from the nearest point of each *other* body to the nearest point of each agent.

    A body of height h > 0 is the vertical segment z ∈ [0, h] at its (x, y); h = 0 is the
    point at its own z. agent_pos (..., A, 3), other_pos (..., P, 3) → (..., A, P, 3).
    """
    a = agent_pos[..., :, None, :]
    o = other_pos[..., None, :, :]
    out = np.empty(np.broadcast(a, o).shape)
    np.subtract(a[..., :2], o[..., :2], out=out[..., :2])
    # z intervals as plain floats where they are fixed: one array operation fewer each
    a_lo, a_hi = (0.0, agent_height) if agent_height > 0 else (a[..., 2], a[..., 2])
    o_lo, o_hi = (0.0, other_height) if other_height > 0 else (o[..., 2], o[..., 2])
    # Vertical gap between the two z intervals, signed from other to agent (0 when they overlap):
    # at most one of the two terms is non-zero.
    np.subtract(np.maximum(a_lo - o_hi, 0.0), np.maximum(o_lo - a_hi, 0.0), out=out[..., 2])
    return out


def _direction_with_fallback(offset: np.ndarray, agent_vel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """n̂ = offset/|offset|; for coincident bodies (|offset| = 0) the agent backs off along −ê,
    or along +x when still, so the force stays finite and defined."""
    n, dist = unit(offset)
    if (dist > _EPS).all():  # the usual case: no coincident bodies
        return n, dist
    e, speed = unit(agent_vel)
    fallback = np.where((speed > _EPS)[..., None], -e, np.array([1.0, 0.0, 0.0]))
    fallback = np.broadcast_to(fallback[..., None, :], n.shape)
    n = np.where((dist > _EPS)[..., None], n, fallback)
    return n, dist


def anisotropy(n_hat: np.ndarray, agent_vel: np.ndarray, lam: float, still_speed: float) -> np.ndarray:
    """w(φ) = λ + (1 − λ)(1 + cos φ)/2 with cos φ = −n̂ · ê (φ = 0 below ``still_speed`` m/s).

    People ahead of the agent (φ ≈ 0) weigh fully; people behind weigh λ.
    n_hat (..., A, P, 3), agent_vel (..., A, 3) → (..., A, P).
    """
    e, speed = unit(agent_vel)
    cos_phi = -(n_hat @ e[..., :, None])[..., 0]
    cos_phi = np.where((speed > still_speed)[..., None], cos_phi, 1.0)
    return lam + (1.0 - lam) * (1.0 + cos_phi) / 2.0


def interaction_forces(
    agent_pos: np.ndarray,
    agent_vel: np.ndarray,
    other_pos: np.ndarray,
    params: SocialParams,
    *,
    agent_height: float,
    other_height: float,
    mask: np.ndarray | None = None,
    still_speed: float = 0.05,
) -> np.ndarray:
    """Pairwise interaction forces f_j = A · exp((d − r_j)/B) · w(φ_j) · n̂_j on every agent.

    r_j [m] is the body distance (see :func:`segment_offset`), n̂_j the unit vector from the
    nearest point of body j to the agent, w the anisotropy (:func:`anisotropy`). A, B, d, λ from
    ``params`` (thesis Table 6.1). ``mask`` (..., A, P) or (..., P) is False for absent pairs
    (padding, self-pairs). Returns the per-pair forces (..., A, P, 3); sum over axis -2 for the
    total on each agent.
    """
    n_hat, dist = pair_geometry(agent_pos, agent_height, other_pos, other_height, agent_vel)
    return interaction_from_geometry(n_hat, dist, agent_vel, params, mask=mask, still_speed=still_speed)


def pair_geometry(
    agent_pos: np.ndarray, agent_height: float, other_pos: np.ndarray, other_height: float,
    agent_vel: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(n̂_j (..., A, P, 3), r_j (..., A, P)) between bodies (:func:`segment_offset`), with the
    coincident-body fallback direction; computed once per tick and shared with the guards."""
    offset = segment_offset(agent_pos, agent_height, other_pos, other_height)
    return _direction_with_fallback(offset, agent_vel)


def interaction_from_geometry(
    n_hat: np.ndarray,
    dist: np.ndarray,
    agent_vel: np.ndarray,
    params: SocialParams,
    *,
    mask: np.ndarray | None = None,
    still_speed: float = 0.05,
) -> np.ndarray:
    """:func:`interaction_forces` from precomputed :func:`pair_geometry` (same equation)."""
    return _interaction_magnitude(n_hat, dist, agent_vel, params, mask, still_speed)[..., None] * n_hat


def _interaction_magnitude(n_hat, dist, agent_vel, params: SocialParams, mask, still_speed) -> np.ndarray:
    """|f_j| = A · exp((d − r_j)/B) · w(φ_j), zero where ``mask`` is False: (..., A, P)."""
    w = anisotropy(n_hat, agent_vel, params.lam, still_speed)
    # exp of a large positive number cannot occur for r >= 0, but the cap keeps bad inputs finite.
    mag = params.A * np.exp(np.minimum((params.d - dist) / params.B, 50.0)) * w
    if mask is not None:
        if mask.ndim == dist.ndim - 1:  # (..., P): broadcast over agents
            mask = mask[..., None, :]
        mag = np.where(mask, mag, 0.0)
    return mag


def person_force_sum(
    agent_pos: np.ndarray,
    agent_vel: np.ndarray,
    people_pos: np.ndarray,
    params: SocialParams,
    *,
    person_height: float,
    mask: np.ndarray | None = None,
    still_speed: float = 0.05,
    geometry: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Σ_j f_j on a point agent (a drone): agent (..., 3), people (..., P, 3) → (..., 3).
    ``geometry``: this pair's :func:`pair_geometry` if already computed."""
    v = agent_vel[..., None, :]
    if geometry is None:
        geometry = pair_geometry(agent_pos[..., None, :], 0.0, people_pos, person_height, v)
    n_hat, dist = geometry
    mag = _interaction_magnitude(n_hat, dist, v, params, mask, still_speed)  # (..., 1, P)
    # Σ_j |f_j| n̂_j as one (1, P) @ (P, 3) product per experiment
    return (mag[..., None, :] @ n_hat)[..., 0, 0, :]


def cylinder_offset(pos: np.ndarray, cylinders: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed surface distance r_o [m] and outward normal n̂_o from vertical cylinders.

    cylinders (..., C, 4) rows [x, y, radius, height], standing on the floor. Outside the solid
    r_o is the distance to its nearest surface point; inside it is minus the depth below the
    side wall, with n̂_o radial. pos (..., A, 3) → r_o (..., A, C), n̂_o (..., A, C, 3).
    """
    p = pos[..., :, None, :]
    c = cylinders[..., None, :, :]
    rx, ry = p[..., 0] - c[..., 0], p[..., 1] - c[..., 1]
    rho = np.sqrt(rx * rx + ry * ry)
    radius, height = c[..., 2], c[..., 3]
    dh = np.maximum(rho - radius, 0.0)  # horizontal distance beyond the wall
    z = p[..., 2]
    # vertical distance beyond the top (> 0) or below the floor (< 0); at most one term is non-zero
    dz = np.maximum(z - height, 0.0) - np.maximum(-z, 0.0)
    dist = np.sqrt(dh * dh + dz * dz)
    n_hat = np.empty(dist.shape + (3,))
    if (rho > _EPS).all() and (dist > _EPS).all():
        # The usual case, every point off every axis and outside every solid:
        # n̂ = (û_radial · dh, dz) / dist with û_radial = (rx, ry) / rho, rounded exactly as the
        # general branch rounds it, so that no row's result depends on its batch-mates.
        inv, invd = 1.0 / rho, 1.0 / dist
        np.multiply(rx * inv * dh, invd, out=n_hat[..., 0])
        np.multiply(ry * inv * dh, invd, out=n_hat[..., 1])
        np.multiply(dz, invd, out=n_hat[..., 2])
    else:
        ok = rho > _EPS
        inv = 1.0 / np.where(ok, rho, 1.0)
        # Radial unit vector; +x on the axis, where no direction is defined.
        ux, uy = np.where(ok, rx * inv, 1.0), np.where(ok, ry * inv, 0.0)
        big = dist > _EPS
        invd = np.where(big, 1.0 / np.where(big, dist, 1.0), 0.0)
        n_hat[..., 0] = np.where(big, ux * dh * invd, ux)
        n_hat[..., 1] = np.where(big, uy * dh * invd, uy)
        n_hat[..., 2] = dz * invd
    inside = (rho < radius) & (dz == 0.0)
    r_o = np.where(inside, rho - radius, dist)
    return r_o, n_hat


_BOX_NORMALS = np.array(
    [[-1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]
)


def box_offset(pos: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed surface distance r_o [m] and outward normal n̂_o from axis-aligned boxes.

    boxes (..., K, 6) rows [x_min, y_min, z_min, x_max, y_max, z_max]. Outside, r_o is the
    distance to the nearest surface point (at a corner n̂_o points diagonally out of it);
    inside it is minus the depth to the nearest side or top face (never the bottom: the floor).
    pos (..., A, 3) → r_o (..., A, K), n̂_o (..., A, K, 3).
    """
    p = pos[..., :, None, :]
    lo, hi = boxes[..., None, :, :3], boxes[..., None, :, 3:]
    off = p - np.clip(p, lo, hi)
    n_hat, dist = unit(off)
    inside = np.all((p >= lo) & (p <= hi), axis=-1)
    on_or_in = inside | (dist <= _EPS)
    if not on_or_in.any():  # the usual case: skip the penetration geometry
        return dist, n_hat
    depth = np.concatenate([p - lo, hi - p], axis=-1)  # (..., A, K, 6)
    depth[..., 2] = np.inf  # never push through the floor
    face = np.argmin(depth, axis=-1)
    n_hat = np.where(on_or_in[..., None], _BOX_NORMALS[face], n_hat)
    r_o = np.where(inside, -np.take_along_axis(depth, face[..., None], axis=-1)[..., 0], dist)
    return r_o, n_hat


def obstacle_forces(
    pos: np.ndarray,
    params: ObstacleParams,
    *,
    cylinders: np.ndarray | None = None,
    cylinders_mask: np.ndarray | None = None,
    boxes: np.ndarray | None = None,
    boxes_mask: np.ndarray | None = None,
    horizontal_only: bool = False,
) -> np.ndarray:
    """Σ_o f_o with f_o = A_o · exp((d_o − r_o)/B_o) · n̂_o, r_o measured to the obstacle surface.

    pos (..., A, 3); cylinders (..., C, 4), boxes (..., K, 6) with masks (..., C), (..., K)
    False for padding. ``horizontal_only`` drops the z component (walkers). → (..., A, 3).
    """
    total = np.zeros(pos.shape, dtype=float)
    for geom, mask, fn in ((cylinders, cylinders_mask, cylinder_offset), (boxes, boxes_mask, box_offset)):
        if geom is None or geom.shape[-2] == 0:
            continue
        r_o, n_hat = fn(pos, geom)
        mag = params.A * np.exp(np.minimum((params.d - r_o) / params.B, 50.0))
        if mask is not None:
            mag = np.where(mask[..., None, :], mag, 0.0)
        if horizontal_only:
            n_hat = n_hat * np.array([1.0, 1.0, 0.0])
        # Σ_o |f_o| n̂_o per agent as a (1, O) @ (O, 3) product
        total = total + (mag[..., None, :] @ n_hat)[..., 0, :]
    return total


def height_force(
    z: np.ndarray, vz: np.ndarray, z_ref: np.ndarray | float, k_h: float, c_h: float
) -> np.ndarray:
    """Height compensation (the thesis's future-work penalizing force), z only:
    f_h = −k_h (z − z_ref) − c_h · v_z, k_h [1/s²], c_h [1/s]. Returns (..., 3) with zero x, y."""
    fz = -k_h * (z - z_ref) - c_h * vz
    out = np.zeros(np.shape(fz) + (3,))
    out[..., 2] = fz
    return out


def asfm_total(
    f_goal_pred: np.ndarray,
    f_goal: np.ndarray,
    f_people: np.ndarray,
    f_obstacles: np.ndarray,
    f_height: np.ndarray,
    params: ControllerParams,
) -> np.ndarray:
    """Drone total (ASFM): F = α f_goal(g_pred) + β f_goal(g_now) + γ Σ_j f_j + δ Σ_o f_o + f_h.

    "ASFM without prediction" is α = 0. All terms (..., 3) in m/s².
    """
    return (
        params.alpha * f_goal_pred
        + params.beta * f_goal
        + params.gamma * f_people
        + params.delta * f_obstacles
        + f_height
    )


def clip_speed(vel: np.ndarray, max_h: float, max_v: float) -> np.ndarray:
    """Limit horizontal speed |v_xy| ≤ max_h and vertical |v_z| ≤ max_v (m/s), separately."""
    vx, vy = vel[..., 0], vel[..., 1]
    if math.isinf(max_h):
        out = np.array(vel, dtype=float)
    else:
        sh = np.sqrt(vx * vx + vy * vy)
        scale = max_h / np.maximum(sh, max_h) if max_h > 0 else np.zeros_like(sh)
        out = vel * scale[..., None]
    out[..., 2] = np.minimum(np.maximum(vel[..., 2], -max_v), max_v)
    return out


def integrate(
    pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, dt: float, max_speed_h: float, max_speed_v: float
) -> tuple[np.ndarray, np.ndarray]:
    """Semi-implicit Euler: v ← clip(v + F·dt), r ← r + v·dt (new v), speed limits separate."""
    v = clip_speed(vel + acc * dt, max_speed_h, max_speed_v)
    return pos + v * dt, v
