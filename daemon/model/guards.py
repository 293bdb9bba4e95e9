"""Pure safety guards applied inside the controller step (so the simulator flies them too).

The state machine around them (HOLD, return, land) belongs to the runtime supervisor.
Batched over leading dimensions like the rest of the model. People: the approach envelope,
giving way, the separation floor and its escape; other drones (:mod:`asfm.daemon.model.drones`):
:func:`drone_limit` and :func:`drone_escape`; the geofence.
"""

from __future__ import annotations

import math

import numpy as np

from .drones import DronePairs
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


def stranger_speed_cap(v: np.ndarray, d: np.ndarray, params: GuardParams, max_speed_h_mps: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Slower past strangers: the horizontal speed of v (..., 3) [m/s] at most

        v_cap(d) = v_s + (v_h − v_s)·clip((d − R)/R, 0, 1)

    with d (...) [m] the body distance to the nearest pedestrian other than the accompanied
    human, v_s ``stranger_speed_mps``, R ``stranger_radius_m`` and v_h ``max_speed_h_mps`` (the
    shaper's limit: no cap from 2R on). A pedestrian who crosses the drone's way turns its
    bearing faster, the faster the drone flies, than either approach envelope can brake for
    (bench/RESULTS.md, "The approach envelope on the command sent"); beside its own human the
    drone keeps its speed. Returns (v, capped (...)): v itself where nothing is capped."""
    vs, R = params.stranger_speed_mps, params.stranger_radius_m
    cap = vs + (max_speed_h_mps - vs) * np.clip((d - R) / R, 0.0, 1.0)
    sp = np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2)
    over = sp > cap
    if not over.any():
        return v, over
    k = np.where(over, cap / np.maximum(sp, 1e-12), 1.0)
    out = v.copy()
    out[..., :2] *= k[..., None]
    return out, over


def approach_limit(
    vel_cmd: np.ndarray, n_hat: np.ndarray, dist: np.ndarray, mask: np.ndarray, params: GuardParams,
    people_vel: np.ndarray | None = None, away_xy: np.ndarray | None = None,
    give_way_mask: np.ndarray | None = None, brake_mps2: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Limit the closing speed towards each person j to the stopping speed
    u_j ≤ −a_b T + √((a_b T)² + 2·a_b·max(0, r_j − r_floor − buffer)) [m/s] (:func:`_stopping_speed`;
    T = ``approach_reaction_s``, 0: u_j ≤ √(2·a_b·(r_j − r_floor − buffer))), u_j = −(v − v_j)·n̂_j
    − (1 − c)·min(0, v_j·n̂_j), a_b ``approach_brake_mps2``, v_j the person's velocity (0 when
    unknown), c ``approach_receding_credit`` (the share of a walker's speed away from the drone
    that counts as room: 1 all, 0 none, a walker who may stop at once; ``brake_mps2``, when
    given, in place of a_b: the hard envelope after the shaper): near someone walking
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
    a_b = params.approach_brake_mps2 if brake_mps2 is None else brake_mps2
    u_max = _stopping_speed(room, a_b, reaction)
    rel = vel_cmd[..., None, :] if people_vel is None else vel_cmd[..., None, :] - people_vel
    u = -(n_hat * rel).sum(axis=-1)
    c = params.approach_receding_credit
    if people_vel is not None and c < 1.0:
        # a walker going away (w < 0) may stop at once: only the share c of w counts as room
        w = (n_hat * people_vel).sum(axis=-1)
        u = u - (1.0 - c) * np.minimum(w, 0.0)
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

    With ``floor_band_keeps_course`` that holds inside the floor r < r_f; in the band r_f ≤ r <
    R = r_f + ``floor_reaction_m``, of depth δ = (R − r)/(R − r_f) ∈ (0, 1], the command fades
    into the escape,

        v ← (1 − δ)·v + max(0, u − (1 − δ)·v·ê)·ê,  u = max(s·δ, c),

    so the part of its way past the person shrinks to nothing at the floor while it moves out
    along ê at least at u (s ``escape_speed_mps``): at R the command as it came but for any
    closing on the person (which the approach envelopes hold to a few tenths of a m/s there),
    at r_f the escape, at least as fast. Returns (command (..., 3), active (...))."""
    active = distance < params.floor_reach_m
    if not active.any():
        return vel_cmd, active
    # The escape is the fade at full depth (δ = 1: nothing kept, out at max(s, c)); without
    # floor_band_keeps_course it is that throughout the reach. In the band the command fades
    # into it instead of jumping to it: a drone passing someone keeps part of its way past, and
    # is pushed out at least as fast as it is deep in (and as fast as they follow it).
    band = params.floor_reach_m - params.separation_floor_m
    if params.floor_band_keeps_course and band > 0:
        depth = np.clip((params.floor_reach_m - distance) / band, 0.0, 1.0)
    else:
        depth = np.ones_like(distance)
    need = params.escape_speed_mps * depth
    if chase_mps is not None:
        need = np.maximum(need, chase_mps * (depth > 0.0))
    kept = (1.0 - depth)[..., None] * vel_cmd
    radial = (kept * away).sum(axis=-1)
    pushed = kept + np.maximum(0.0, need - radial)[..., None] * away
    return np.where(active[..., None], pushed, vel_cmd), active


def drone_limit(vel_cmd: np.ndarray, base: np.ndarray | None, pairs: DronePairs, params: GuardParams, *,
                hard: bool) -> tuple[np.ndarray, np.ndarray]:
    """The pair constraints with every other drone k on the command v (..., 3) [m/s], shared.

    Separation, then downwash, each along its normal n̂ (n̂_k, then the cylinder's n̂_c;
    :mod:`~asfm.daemon.model.drones`). The pair may close at most at its stopping speed
    (:func:`_stopping_speed`)

        u_max,k = −a T + √((a T)² + 2·a·room_k),  a = a_b / σ_k,  T = ``drone_reaction_s``,

    a_b ``drone_brake_mps2``: both drones brake (a = 2 a_b) when k shares (σ_k = ½), this one
    alone (a = a_b) otherwise; room_k = r_k − s_k − buffer for the separation (s_k =
    ``drone_separation_m`` + m_k, m_k the pair's margin ``DronePairs.margin``, 0 unless the scene
    gives ``drones_margin_m``; buffer ``drone_buffer_m``) and c_k − m_k − buffer for the downwash
    (its distance to the exclusion cylinder); with ``hard`` (after the shaper: what its lag let
    through) r_k − s_k and c_k − m_k, no buffer.

    Shared as in reciprocal velocity obstacles (ORCA: van den Berg, Guy, Lin & Manocha,
    "Reciprocal n-body collision avoidance", 2011), along n̂: from the pair's closing speed on
    their last commands, u⁰_k = −(v⁰ − v*_k)·n̂ (v⁰ ``base`` (..., 3), this drone's last command;
    v*_k k's, from its telemetry, or its measured velocity where k does not share; with
    ``hard``, or ``base`` None, on both drones' measured velocities, what the two vehicles really
    do, which both daemons see alike), this drone changes its own closing by at most its share
    of what is left of the budget,

        −(v − v⁰)·n̂ ≤ σ_k·(u_max,k − u⁰_k),

    v ← v + max(0, −(v − v⁰)·n̂ − σ_k·(u_max,k − u⁰_k))·n̂: k's daemon computes the same u⁰ and
    takes the other half, so together the pair closes at most at u_max (each giving up half of a
    closing speed too high, each allowed half of the room to speed up), with no standoff from two
    drones each waiting for the other.

    Only a pair on a collision course is braked: where its relative path Δ_k + w·t
    (horizontally, for the downwash) stays at least s_k + buffer (r_dw + m_k + buffer; no buffer
    with ``hard``) from k, both with w = v − v*_k and with the measured relative velocity, it passes
    untouched (:func:`_line_miss`); a pair closing faster than its curve, max(u⁰_k, measured) −
    u_max,k = e > 0, needs ``drone_course_margin_s``·e [m] more miss.

    Without ``hard`` the cut, times ``drone_give_way_gain``, and at most the pair's measured
    closing speed (two drones pressed together by their goals stop, they do not circle each
    other), is added back sideways, ⟂ n̂ so the limit holds: along t̂_k, to this drone's right
    of the line to k, or its left where the pair's relative path already passes that way, its
    miss distance m = r_k·((v − v*_k)·t̂_k)/|v − v*_k| ≤ −s/4 (both daemons see the same m);
    for the downwash's caps along ĥ_k, out from under or over k. Each to its own right: the two
    move apart sideways, and a head-on pair passes instead of braking into a standoff. Returns
    (command (..., 3), active (...)); rows where nothing is cut are returned as they came, bit
    for bit."""
    b = 0.0 if hard else params.drone_buffer_m
    m = pairs.margin  # 0.0 without one: the same bits as the plain separation
    s, r_dw = params.drone_separation_m + m, params.downwash_radius_m + m
    if hard or base is None:
        base, rel0 = pairs.vel_measured, pairs.rel_measured
    else:
        rel0 = base[..., None, :] - pairs.other_vel
    out, active = _pair_cut(vel_cmd, base, rel0, pairs, pairs.n_hat, pairs.dist - s - b, s + b, False,
                            params, None if hard else pairs.side, None)
    if pairs.wash_on:
        side = None if hard else np.where(pairs.wash_cap[..., None], pairs.h_hat, pairs.side)
        out, wash = _pair_cut(out, base, rel0, pairs, pairs.n_wash, pairs.wash - m - b, r_dw + b, True,
                              params, side, pairs.wash_cap)
        active = active | wash
    return out, active


def _line_miss(offset: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """How close (..., D) [m] the relative path Δ + (v − v*)·t, t ≥ 0, comes: |Δ + w t*|,
    t* = max(0, −Δ·w/|w|²) (t* = 0 at rest)."""
    ww = (rel * rel).sum(axis=-1)
    t = np.where(ww > 1e-12, np.maximum(0.0, -(offset * rel).sum(axis=-1) / np.maximum(ww, 1e-12)), 0.0)
    p = offset + rel * t[..., None]
    return np.sqrt((p * p).sum(axis=-1))


def _pair_cut(vel: np.ndarray, base: np.ndarray, rel0: np.ndarray, pairs: DronePairs, n: np.ndarray,
              room: np.ndarray, clear: float, xy: bool, params: GuardParams, side: np.ndarray | None,
              fixed_side: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """One pair constraint of :func:`drone_limit` along n (..., D, 3) with room (..., D) [m],
    from this drone's velocity ``base`` (..., 3) and the pair's relative velocity ``rel0``
    (..., D, 3) it is measured from, only where the pair's relative path (horizontally
    with ``xy``) would come closer than ``clear`` [m] (:func:`_line_miss`: on a course that stays
    clear there is nothing to brake for); ``side`` (..., D, 3) the give-way direction (None:
    none), ``fixed_side`` (..., D) where it is not turned round by the pair's tangential motion."""
    rel = vel[..., None, :] - pairs.other_vel
    u_max = _stopping_speed(room, params.drone_brake_mps2 / pairs.share, params.drone_reaction_s)
    u0 = -(n * rel0).sum(axis=-1)
    change = -(n * (vel - base)[..., None, :]).sum(axis=-1)
    excess = np.where(pairs.mask, np.maximum(0.0, change - pairs.share * (u_max - u0)), 0.0)
    if (excess > 0.0).any():
        # as commanded and as the two really fly (each is also steered by its other guards, and
        # lags): clear only if both are
        seen = pairs.rel_measured
        if xy:
            miss = np.minimum(_line_miss(pairs.offset[..., :2], rel[..., :2]),
                              _line_miss(pairs.offset[..., :2], seen[..., :2]))
        else:
            miss = np.minimum(_line_miss(pairs.offset, rel), _line_miss(pairs.offset, seen))
        # A pair already closing faster than its curve cannot shed the excess at once (the
        # vehicles lag their commands): a near pass at that speed is one sideways nudge (a person
        # guard's) from a course it can no longer brake for, so it needs that much more miss.
        late = np.maximum(0.0, np.maximum(u0, pairs.closing) - u_max)
        course = miss < clear + params.drone_course_margin_s * late
        excess = np.where(course, excess, 0.0)
    active = (excess > 1e-12).any(axis=-1)
    if not active.any():
        return vel, active
    out = vel + (excess[..., None] * n).sum(axis=-2)
    if side is not None and params.drone_give_way_gain > 0.0:
        # The pair's relative path misses by m = r·((v − v*)·t̂)/|v − v*| on the side it already
        # takes; left only where that is clearly left, by a quarter of the separation: a pair
        # offset that far passes the way it is, while the few centimetres other guards (people)
        # put between two drones meeting nearly head-on do not turn keep-right into a squeeze
        # (two walkers passing each other, their drones between them: a 4 s standoff at 5 cm),
        # nor noise split the two daemons' choice.
        going = (side * rel).sum(axis=-1)
        miss = pairs.dist * going / np.maximum(np.sqrt((rel * rel).sum(axis=-1)), 1e-9)
        sign = np.where(miss <= -0.25 * params.drone_separation_m, -1.0, 1.0)
        if fixed_side is not None:
            sign = np.where(fixed_side, 1.0, sign)
        # At most as fast as the pair really closes: two drones pressed together by their goals
        # (companion points closer than the separation) stop there instead of circling each other.
        aside = np.minimum(params.drone_give_way_gain * excess, np.maximum(pairs.closing, 0.0))
        out = out + ((aside * sign)[..., None] * side).sum(axis=-2)
    return np.where(active[..., None], out, vel), active


def drone_escape(
    vel_cmd: np.ndarray, pairs: DronePairs, params: GuardParams, floor_on: np.ndarray,
    floor_away: np.ndarray, max_speed_mps: float = math.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Inside another drone's separation (r_k < s = ``drone_separation_m`` + the pair's margin
    m_k, ``DronePairs.margin``) or the pair's downwash
    cylinder (c_k < 0) the command is the escape, at the same priority as the person floor's:

        ê = Σ_k max(0, s − r_k)·n̂_k + Σ_k max(0, −c_k)·ĥ_k, normalised

    (away from every drone it is inside, each weighted by how deep; out of a wash sideways),
    where the person floor is on too (``floor_on`` (...), the floor's command ``vel_cmd`` along
    its escape ``floor_away`` (..., 3)) ê ← ê + ``floor_away`` normalised; never towards a drone
    whose wash it is in (the vertical component towards it is dropped and ê normalised again, or
    ĥ of the deepest wash if nothing is left). Speed: ``escape_speed_mps``,
    or faster: the person floor's speed |v| where that is on (its chase), and as fast as a drone
    inside that does not share follows ê, max(0, v*_k·ê), within ``max_speed_mps`` (a sharing
    one escapes too). Returns (command (..., 3), active (...)); other rows bit for bit as they
    came."""
    s = params.drone_separation_m + pairs.margin
    w_sep = np.where(pairs.mask, np.maximum(0.0, s - pairs.dist), 0.0)
    w_wash = (np.where(pairs.mask, np.maximum(0.0, -pairs.wash), 0.0) if pairs.wash_on
              else np.zeros_like(w_sep))
    active = ((w_sep > 0.0) | (w_wash > 0.0)).any(axis=-1)
    if not active.any():
        return vel_cmd, active
    e = (w_sep[..., None] * pairs.n_hat).sum(axis=-2) + (w_wash[..., None] * pairs.h_hat).sum(axis=-2)
    size = np.sqrt((e * e).sum(axis=-1))
    # the weights cancel (squeezed evenly between two): straight away from the deepest
    deepest = (w_sep + w_wash).argmax(axis=-1)
    pick = np.take_along_axis(pairs.n_hat, deepest[..., None, None], axis=-2)[..., 0, :]
    e = np.where((size > 1e-9)[..., None], e / np.maximum(size, 1e-9)[..., None], pick)
    both = floor_on & active
    if both.any():
        f = e + floor_away
        fs = np.sqrt((f * f).sum(axis=-1))
        e = np.where((both & (fs > 1e-9))[..., None], f / np.maximum(fs, 1e-9)[..., None], e)
    # in a wash: not up into the drone above, not down onto the one below
    dz = -pairs.n_hat[..., 2]  # > 0: k is above (n̂ from k to this drone points down)
    in_wash = w_wash > 0.0
    up_bad = (in_wash & (dz > 0.0)).any(axis=-1)
    down_bad = (in_wash & (dz < 0.0)).any(axis=-1)
    if (up_bad | down_bad).any():
        e = e.copy()
        e[..., 2] = np.where(up_bad, np.minimum(e[..., 2], 0.0), e[..., 2])
        e[..., 2] = np.where(down_bad, np.maximum(e[..., 2], 0.0), e[..., 2])
        # what is left, at full speed: sideways out of the deepest wash if nothing is
        size = np.sqrt((e * e).sum(axis=-1))
        out_of = np.take_along_axis(pairs.h_hat, w_wash.argmax(axis=-1)[..., None, None], axis=-2)[..., 0, :]
        e = np.where((size > 1e-9)[..., None], e / np.maximum(size, 1e-9)[..., None], out_of)
    speed = np.full(active.shape, params.escape_speed_mps)
    chasing = (w_sep > 0.0) & (pairs.share >= 1.0)
    if chasing.any():
        along = (pairs.other_vel * e[..., None, :]).sum(axis=-1)
        chase = np.where(chasing, np.maximum(0.0, along), 0.0).max(axis=-1, initial=0.0)
        speed = np.maximum(speed, np.minimum(chase, max_speed_mps))
    if both.any():
        speed = np.where(both, np.maximum(speed, np.sqrt((vel_cmd * vel_cmd).sum(axis=-1))), speed)
    return np.where(active[..., None], e * speed[..., None], vel_cmd), active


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
