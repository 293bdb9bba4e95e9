"""Pure safety guards applied inside the controller step (so the simulator flies them too).

The state machine around them (HOLD, return, land) belongs to the runtime supervisor.
Batched over leading dimensions like the rest of the model.
"""

from __future__ import annotations

import math

import numpy as np

from .forces import segment_offset, unit
from .params import GuardParams

_UP = np.array([0.0, 0.0, 1.0])


def nearest_person(
    drone_pos: np.ndarray, people_pos: np.ndarray, mask: np.ndarray, person_height: float
) -> tuple[np.ndarray, np.ndarray]:
    """Body distance [m] from the drone (point) to the nearest person (vertical segment) and the
    unit vector from that person to the drone. drone (..., 3), people (..., P, 3), mask (..., P)
    → (...), (..., 3); distance is +inf where no person is present."""
    off = segment_offset(drone_pos[..., None, :], 0.0, people_pos, person_height)[..., 0, :, :]
    n_hat, dist = unit(off)
    return nearest_of(n_hat, dist, mask)


def nearest_of(n_hat: np.ndarray, dist: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`nearest_person` from precomputed body geometry n̂ (..., P, 3), r (..., P)."""
    dist = np.where(mask, dist, np.inf)
    if dist.shape[-1] == 0:
        return np.full(dist.shape[:-1], np.inf), np.zeros(dist.shape[:-1] + (3,))
    j = dist.argmin(axis=-1)
    d = dist.min(axis=-1)
    # n̂ of the nearest as a one-hot (1, P) @ (P, 3) product: fewer calls than take_along_axis
    pick = (np.arange(dist.shape[-1]) == j[..., None]).astype(float)
    n = (pick[..., None, :] @ n_hat)[..., 0, :]
    # Coincident: no direction away; climbing is the safe choice.
    n = np.where((d > 1e-9)[..., None], n, _UP)
    return d, n


def no_way_over_heads(
    n_hat: np.ndarray, dist: np.ndarray, drone_pos: np.ndarray, people_pos: np.ndarray,
    person_height: float, away_xy: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The guards' geometry of the people: each a vertical column with no top. A drone above
    a person's head (z > p_z + h_p) is as close to them as it is horizontally, r_j = |r − p_j|_xy,
    with n̂_j horizontal, so the floor, the approach envelope and the escape keep it off the space
    over their head as off their body (if it falls, it falls on them); below the top the body
    geometry (n̂ (..., P, 3), r (..., P)) is unchanged. Straight above someone, n̂_j is the
    direction away from the accompanied human, ``away_xy`` = r − p_h (..., 2)."""
    above = drone_pos[..., None, 2] > people_pos[..., 2] + person_height
    if not above.any():
        return n_hat, dist
    dxy = drone_pos[..., None, :2] - people_pos[..., :2]
    h = np.hypot(dxy[..., 0], dxy[..., 1])
    a = np.broadcast_to(away_xy[..., None, :], dxy.shape)
    a_size = np.hypot(a[..., 0], a[..., 1])
    fallback = np.where((a_size > 1e-9)[..., None], a / np.maximum(a_size, 1e-9)[..., None], [1.0, 0.0])
    n_xy = np.where((h > 1e-9)[..., None], dxy / np.maximum(h, 1e-9)[..., None], fallback)
    n_col = np.concatenate([n_xy, np.zeros(n_xy.shape[:-1] + (1,))], axis=-1)
    return np.where(above[..., None], n_col, n_hat), np.where(above, h, dist)


def give_way_sides(
    n_hat: np.ndarray, rel_vel: np.ndarray, away_xy: np.ndarray, min_tangential_mps: float
) -> np.ndarray:
    """The side t̂_j on which the drone passes person j: the horizontal unit vector ⟂ n̂_j,
    t̂_j = ±[−n̂_y, n̂_x, 0]/|n̂_xy|, signed

    - by the drone's tangential motion relative to j, (v − v_j)·t̂, where that is at least
      ``min_tangential_mps`` (it is already going round j on that side), else
    - away from the accompanied human, t̂·(r − p_h) ≥ 0: met head-on, the drone does not
      squeeze between a pedestrian and the person it accompanies.

    The second rule settles the head-on case, where the braking envelope itself makes the
    relative motion radial and its tangential sign mere noise. One row per (drone, person)
    pair: n̂ (..., 3), v − v_j (..., 3), r − p_h (..., 2) → (..., 3)."""
    t = np.zeros_like(n_hat)
    t[..., 0], t[..., 1] = -n_hat[..., 1], n_hat[..., 0]
    t /= np.maximum(np.hypot(t[..., 0], t[..., 1]), 1e-9)[..., None]
    going = (t * rel_vel).sum(axis=-1)
    side = (t[..., :2] * away_xy).sum(axis=-1)
    sign = np.where(np.abs(going) >= min_tangential_mps, np.sign(going), np.where(side >= 0.0, 1.0, -1.0))
    return t * sign[..., None]


def approach_limit(
    vel_cmd: np.ndarray, n_hat: np.ndarray, dist: np.ndarray, mask: np.ndarray, params: GuardParams,
    people_vel: np.ndarray | None = None, away_xy: np.ndarray | None = None,
    give_way_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Limit the closing speed towards each person j to the stopping speed
    u_j ≤ −a_b T + √((a_b T)² + 2·a_b·max(0, r_j − r_floor − buffer)) [m/s] (:func:`_stopping_speed`;
    T = ``approach_reaction_s``, 0: u_j ≤ √(2·a_b·(r_j − r_floor − buffer))), u_j = −(v − v_j)·n̂_j,
    a_b ``approach_brake_mps2``, v_j the person's velocity (0 when unknown): near someone walking
    at the drone, the drone gives way before the hard floor has to act; T is the time a lagging
    vehicle keeps its speed before it brakes: ``approach_reaction_s``, and for the person outside
    ``give_way_mask`` (the accompanied human) the larger of it and ``approach_reaction_human_s``.

    Only the excess closing speed is removed (Σ_j max(0, u_j − u_max,j)·n̂_j is added back), so
    motion round a person is untouched.

    Give way: given ``away_xy`` = r − p_h (..., 2), the drone's floor offset from the accompanied
    human, ``give_way_gain`` · the excess is also added along t̂_j (:func:`give_way_sides`) for
    every person j where ``give_way_mask`` (..., P) is True (default: all). Braking alone, a
    drone meeting a walker head-on backs away along the walker's line for as long as the walker
    keeps coming; stepping aside clears the line. t̂_j ⟂ n̂_j, so the closing-speed limit holds.
    vel (..., 3), n̂ (..., P, 3), r (..., P), mask (..., P), people_vel (..., P, 3) or None
    → (command (..., 3), active (...))."""
    room = np.maximum(0.0, dist - params.separation_floor_m - params.approach_buffer_m)
    reaction = params.approach_reaction_s
    if give_way_mask is not None and params.approach_reaction_human_s > reaction:
        # the accompanied human is the one person not given way to (the controller's mask)
        reaction = np.where(give_way_mask, reaction, params.approach_reaction_human_s)
    u_max = _stopping_speed(room, params.approach_brake_mps2, reaction)
    rel = vel_cmd[..., None, :] if people_vel is None else vel_cmd[..., None, :] - people_vel
    u = -(n_hat * rel).sum(axis=-1)
    excess = np.where(mask, np.maximum(0.0, u - u_max), 0.0)
    hit = excess > 1e-12
    active = hit.any(axis=-1)
    out = vel_cmd + (excess[..., None, :] @ n_hat)[..., 0, :]
    if away_xy is None or params.give_way_gain <= 0.0 or not active.any():
        return out, active
    # Only the (experiment, person) pairs the envelope cuts: a few in a hundred, so gathering
    # them is cheaper than the sides of every pair in a batch.
    if give_way_mask is not None:
        hit &= give_way_mask
    idx = np.nonzero(hit)
    rel_k = np.broadcast_to(rel, n_hat.shape)[idx]
    aside = give_way_sides(n_hat[idx], rel_k, away_xy[idx[:-1]], params.give_way_min_tangential_mps)
    push = (params.give_way_gain * excess[idx])[:, None] * aside
    if out.ndim == 1:
        out = out + push.sum(axis=0)
    else:
        np.add.at(out, idx[:-1], push)
    return out, active


def escape_direction(
    n_hat: np.ndarray, dist: np.ndarray, mask: np.ndarray, nearest: np.ndarray, away: np.ndarray,
    params: GuardParams,
) -> np.ndarray:
    """Where the floor escapes to: away from everyone inside its reach R = floor +
    ``floor_reaction_m``, each weighted by how deep they are in,
    ê = Σ_j w_j n̂_j / |Σ_j w_j n̂_j|,  w_j = max(0, R − r_j),
    which is straight away from the nearest person when they are the only one inside R (and
    ``away``, the nearest's n̂, where the weights cancel or the drone is inside someone).
    Escaping from the nearest alone drove the drone into the next person: in the sweep (1,200
    paired experiments) this cut the floor breaches by 52–77 % at 0.07–0.35 pedestrians/m²,
    performance unchanged (``escape_from_all`` False restores the old rule).
    n̂ (..., P, 3), r (..., P), mask (..., P), nearest distance (...), its n̂ (..., 3) → (..., 3)."""
    reach = params.floor_reach_m
    if not params.escape_from_all or not (nearest < reach).any():  # the floor is off: most ticks
        return away
    w = np.where(mask, np.maximum(0.0, reach - dist), 0.0)
    s = (w[..., None, :] @ n_hat)[..., 0, :]
    size = np.sqrt((s * s).sum(axis=-1))
    # Coincident with someone: their n̂ is arbitrary, and nearest_of's climb is kept.
    use = (size > 1e-6) & (nearest > 1e-9)
    return np.where(use[..., None], s / np.maximum(size, 1e-9)[..., None], away)


def escape_chase(
    people_vel: np.ndarray | None, dist: np.ndarray, mask: np.ndarray, away: np.ndarray, params: GuardParams,
    max_speed_mps: float = math.inf,
) -> np.ndarray | None:
    """How fast [m/s] the people inside the floor's reach follow the escape ê: the most any of
    them walks along it, c = max_j max(0, v_j·ê) over r_j < floor + ``floor_reaction_m``, at most
    ``max_speed_mps`` (the command's speed limit). A walker who keeps coming would otherwise
    catch a drone escaping more slowly than they walk.
    v_j (..., P, 3) or None (unknown: no chase), r (..., P), mask (..., P), ê (..., 3) → (...)."""
    if people_vel is None:
        return None
    inside = mask & (dist < params.floor_reach_m)
    if not inside.any():
        return None
    along = (people_vel * away[..., None, :]).sum(axis=-1)
    chase = np.where(inside, np.maximum(0.0, along), 0.0).max(axis=-1, initial=0.0)
    return np.minimum(chase, max_speed_mps)


def separation_floor(
    vel_cmd: np.ndarray, distance: np.ndarray, away: np.ndarray, params: GuardParams,
    chase_mps: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Hard floor: where the nearest person is closer than ``separation_floor_m`` +
    ``floor_reaction_m`` the command is along ``away`` (straight away from that person, or
    :func:`escape_direction` when others are inside the reach too), whatever the forces say, at
    max(``escape_speed_mps``, c) [m/s], c ``chase_mps`` (...) the speed those people follow it at
    (:func:`escape_chase`, 0 when not given): a walker who keeps coming closes in no further.
    Returns (command (..., 3), active (...))."""
    active = distance < params.floor_reach_m
    speed = params.escape_speed_mps if chase_mps is None else np.maximum(params.escape_speed_mps,
                                                                         chase_mps[..., None])
    escape = away * speed
    return np.where(active[..., None], escape, vel_cmd), active


def _stopping_speed(room: np.ndarray, a_b: float, reaction_s: float | np.ndarray) -> np.ndarray:
    """The highest speed [m/s] that stops within ``room`` [m] at ``a_b`` [m/s²] after
    ``reaction_s`` [s] at full speed: v·T + v²/(2 a_b) = room, v = −a_b T + √((a_b T)² + 2 a_b room)."""
    room = np.maximum(0.0, room)
    aT = a_b * np.asarray(reaction_s, dtype=float)
    return np.sqrt(aT * aT + 2 * a_b * room) - aT


def geofence_clamp(
    pos: np.ndarray, vel_cmd: np.ndarray, params: GuardParams, pos_ahead: np.ndarray | None = None,
    reaction_s: float | np.ndarray = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the drone in the box [fence_min, fence_max].

    Per axis, the component of the command towards a wall is limited to the stopping speed
    v_out ≤ −a_b T + √((a_b T)² + 2 · a_b · max(0, s − m)) (v·T + v²/(2 a_b) = s − m), s [m] the
    distance to that wall, m the margin, a_b ``fence_brake_mps2``, T ``reaction_s`` [s] the time
    the vehicle keeps going before it brakes (its lag; 0: an ideal vehicle,
    v_out ≤ √(2 a_b (s − m))), a number or per axis (3,): it fades to zero at the margin, so the
    component that would leave the box is removed before the wall. s is measured from
    ``pos_ahead`` where given (where a lagging vehicle is going to be: the controller's lead)
    when that is nearer the wall than ``pos``. Outside the box (``pos``) the command on that axis
    is ``return_speed_mps`` inward. Returns (command, clamped (...), outside (...)).
    """
    lo, hi = params.fence_min_array, params.fence_max_array
    a_b, m = params.fence_brake_mps2, params.fence_margin_m
    # Never measured from behind the vehicle: braking, the lead points back along its path while
    # the vehicle itself still goes on (its jerk limit is not in the lead).
    ahead_hi = pos if pos_ahead is None else np.maximum(pos, pos_ahead)
    ahead_lo = pos if pos_ahead is None else np.minimum(pos, pos_ahead)
    v_hi = _stopping_speed(hi - ahead_hi - m, a_b, reaction_s)
    v_lo = -_stopping_speed(ahead_lo - lo - m, a_b, reaction_s)
    v = np.minimum(np.maximum(vel_cmd, v_lo), v_hi)
    below, above = pos < lo, pos > hi
    out_any = below | above
    if out_any.any():
        v = np.where(below, params.return_speed_mps, np.where(above, -params.return_speed_mps, v))
    outside = out_any.any(axis=-1)
    clamped = (np.abs(v - vel_cmd) > 1e-12).any(axis=-1)
    return v, clamped, outside
