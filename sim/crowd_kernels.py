"""Compiled kernels of the crowd step (numba): the same equations as :func:`asfm.sim.crowd.crowd_accel`'s
numpy path, one loop over agents instead of a dozen array passes over the flat pair batch.

Per agent i (of E·A, masked agents skipped), in this order (the numpy path's summation order):

    a_i = f_goal,i + Σ_{j ∈ nb(i), r_ij < r_c} s_i · f_ij + Σ_k f_drone,ik         [m/s²]

- f_goal = k (v0_i · min(1, |g − r|/r_slow) · ê(g − r) − v)   (:func:`~asfm.daemon.model.forces.goal_force`),
  or with a limited desired velocity (``CrowdParams.desired_accel_mps2``, ``human_desired_accel_mps2``)
  k (v_d,i − v), v_d,i moved towards that target by at most a_w,i·dt a step;
- f_ij = A · exp(min((d − r_ij)/B, 50)) · w(φ) · n̂_ij, r_ij the body distance of two upright
  segments of one height (their horizontal distance), n̂ from j to i, w = λ + (1 − λ)(1 + cos φ)/2,
  cos φ = −n̂ · ê_i (1 below ``still_speed``) (:func:`~asfm.daemon.model.forces.interaction_forces`);
  coincident bodies back off along −ê_i, or +x when still;
- f_drone: the same law from each drone k, a point at its height (segment gap in z), summed in
  drone order: the pedestrians' set on every agent but drone k's own human (agent ``owner[k]``),
  who reacts with the human's set, each inside its cutoff;
- s_i the person-force scale g(ρ̄_i)^p.

:func:`crowd_step_core` is the whole step after the neighbour search (which stays in numpy: it
runs every 0.4 s): the perceived density and its low-pass, the speed factor, these forces, the
walkers' obstacle forces (:func:`~asfm.daemon.model.forces.obstacle_forces`, horizontal) and the
semi-implicit Euler step; :func:`crowd_accel_core` the forces alone
(:func:`asfm.sim.crowd.crowd_accel`). Results equal the numpy path to rounding (≤ 1e-12 m/s² per
step, tested); not bit for bit, since numpy's vectorised ``exp`` and the C library's differ in the last place.

The numpy path is used when numba is missing or ``ASFM_NO_JIT=1`` is set (:data:`ENABLED`).
Compiled once per machine (``cache=True`` writes next to this file, or numba's user cache).
"""

from __future__ import annotations

import math
import os

import numpy as np

try:  # numba is a declared dependency; the numpy path remains the reference and the fallback
    import numba
except ImportError:  # pragma: no cover - exercised where numba is absent
    numba = None

ENABLED: bool = numba is not None and os.environ.get("ASFM_NO_JIT", "") not in ("1", "true", "yes")

_EPS = 1e-9  # forces._EPS: below this a vector has no direction


def _jit(fn=None, **extra):
    if fn is None:
        return lambda f: _jit(f, **extra)
    if numba is None:
        return fn
    opts = dict(nogil=True, fastmath=False, error_model="numpy", **extra)
    try:
        return numba.njit(cache=True, **opts)(fn)
    except RuntimeError:  # no writable cache location (a read-only install): compile per process
        return numba.njit(cache=False, **opts)(fn)


@_jit(inline="always")
def _unit3(vx, vy, vz):
    """(v̂, |v|) as forces.unit computes them: v̂ = v·(1/|v|), the zero vector below _EPS."""
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    if speed > _EPS:
        inv_s = 1.0 / speed
        return vx * inv_s, vy * inv_s, vz * inv_s, speed
    return 0.0, 0.0, 0.0, speed


@_jit(inline="always")
def _pair(ox, oy, oz, ex, ey, ez, speed, A, B, d, lam, still):
    """Force (fx, fy, fz) of one social interaction: offset o from the other body's nearest point
    to the agent's, the agent's heading ê and speed (:func:`_unit3` of its velocity); the arithmetic of
    forces.interaction_forces."""
    dist = math.sqrt(ox * ox + oy * oy + oz * oz)
    if dist > _EPS:
        inv = 1.0 / dist
        nx, ny, nz = ox * inv, oy * inv, oz * inv
    elif speed > _EPS:
        nx, ny, nz = -ex, -ey, -ez
    else:
        nx, ny, nz = 1.0, 0.0, 0.0
    if speed > still:
        cos_phi = -(nx * ex + ny * ey + nz * ez)
    else:
        cos_phi = 1.0
    w = lam + (1.0 - lam) * (1.0 + cos_phi) / 2.0
    mag = A * math.exp(min((d - dist) / B, 50.0)) * w
    return mag * nx, mag * ny, mag * nz


# Slots of the packed parameter vector of :func:`crowd_step_core` (:func:`pack_params` fills it).
(K_GOAL, R_SLOW, P_A, P_B, P_D, P_LAM, P_CUT2, HEIGHT, STILL,
 D_A, D_B, D_D, D_LAM, D_CUT2, H_A, H_B, H_D, H_LAM, H_CUT2,
 O_A, O_B, O_D, O_CUT, RHO_R2, RHO_AREA, RHO_LP, SPEED_DENSITY, G_MIN, RHO0, P_EXP,
 MAX_SPEED, DT, N_PARAMS) = range(33)

# How the goal force treats the desired velocity (``vmode`` of :func:`_agent_accel`).
VD_CLASSIC, VD_GIVEN, VD_LIMITED = 0, 1, 2


@_jit(inline="always")
def _unpack(prm):
    """The packed parameters as a tuple: constants the compiler keeps in registers (an array's
    elements it must reload after every store to the outputs, which might alias it)."""
    return (prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6], prm[7], prm[8], prm[9],
            prm[10], prm[11], prm[12], prm[13], prm[14], prm[15], prm[16], prm[17], prm[18],
            prm[19], prm[20], prm[21], prm[22], prm[23], prm[24], prm[25], prm[26], prm[27],
            prm[28], prm[29], prm[30], prm[31],)


@_jit(inline="always")
def _obstacles(px, py, pz, e, cyl, cyl_mask, box, box_mask, oA, oB, od, ocut):
    """(fx, fy) of :func:`~asfm.daemon.model.forces.obstacle_forces` (horizontal only) on a point,
    0 unless it is within the cutoff of one obstacle of its experiment (the numpy path's filter)."""
    near = False
    for c in range(cyl.shape[1]):
        if cyl_mask[e, c]:
            dx = px - cyl[e, c, 0]
            dy = py - cyl[e, c, 1]
            if dx * dx + dy * dy < (cyl[e, c, 2] + ocut) ** 2:
                near = True
    for b in range(box.shape[1]):
        if box_mask[e, b]:
            if (px > box[e, b, 0] - ocut and px < box[e, b, 3] + ocut
                    and py > box[e, b, 1] - ocut and py < box[e, b, 4] + ocut):
                near = True
    if not near:
        return 0.0, 0.0
    cx, cy = 0.0, 0.0
    for c in range(cyl.shape[1]):  # forces.cylinder_offset
        rx = px - cyl[e, c, 0]
        ry = py - cyl[e, c, 1]
        rho = math.sqrt(rx * rx + ry * ry)
        radius, height = cyl[e, c, 2], cyl[e, c, 3]
        dh = max(rho - radius, 0.0)
        dz = max(pz - height, 0.0) - max(-pz, 0.0)
        dist = math.sqrt(dh * dh + dz * dz)
        if rho > _EPS:
            inv = 1.0 / rho
            ux, uy = rx * inv, ry * inv
        else:
            ux, uy = 1.0, 0.0
        if dist > _EPS:
            invd = 1.0 / dist
            nx, ny = ux * dh * invd, uy * dh * invd
        else:
            nx, ny = ux, uy
        r_o = rho - radius if (rho < radius and dz == 0.0) else dist
        mag = oA * math.exp(min((od - r_o) / oB, 50.0)) if cyl_mask[e, c] else 0.0
        cx += mag * nx
        cy += mag * ny
    bx, by = 0.0, 0.0
    for b in range(box.shape[1]):  # forces.box_offset
        lo0, lo1, lo2 = box[e, b, 0], box[e, b, 1], box[e, b, 2]
        hi0, hi1, hi2 = box[e, b, 3], box[e, b, 4], box[e, b, 5]
        ox = px - min(max(px, lo0), hi0)
        oy = py - min(max(py, lo1), hi1)
        oz = pz - min(max(pz, lo2), hi2)
        nx, ny, _, dist = _unit3(ox, oy, oz)
        inside = lo0 <= px <= hi0 and lo1 <= py <= hi1 and lo2 <= pz <= hi2
        r_o = dist
        if inside or dist <= _EPS:
            # the nearest side or top face (never the bottom: the floor); first of equal depths
            depths = (px - lo0, py - lo1, math.inf, hi0 - px, hi1 - py, hi2 - pz)
            face = 0
            for f in range(1, 6):
                if depths[f] < depths[face]:
                    face = f
            nx = -1.0 if face == 0 else (1.0 if face == 3 else 0.0)
            ny = -1.0 if face == 1 else (1.0 if face == 4 else 0.0)
            if inside:
                r_o = -depths[face]
        mag = oA * math.exp(min((od - r_o) / oB, 50.0)) if box_mask[e, b] else 0.0
        bx += mag * nx
        by += mag * ny
    return cx + bx, cy + by


@_jit(inline="always")
def _agent_accel(e, i, pos, vel, goal, v0i, sc, nb_idx, nb_valid, q,
                 drone_pos, drone_live, owner, cyl, cyl_mask, box, box_mask, vdes, vmode, dvmax):
    """(a_x, a_y) of agent i of experiment e (module docstring) with desired speed v0i [m/s] and
    person-force scale sc; the walkers' obstacle forces included. ``vmode``: VD_CLASSIC the goal
    force towards v0i·s·ĝ; VD_GIVEN towards the desired velocity ``vdes[e, i]``; VD_LIMITED
    first moves ``vdes[e, i]`` (in place) towards v0i·s·ĝ by at most ``dvmax[e, i]`` m/s (≤ 0:
    this agent is a classic walker)."""
    K = nb_idx.shape[2]
    px, py, pz = pos[e, i, 0], pos[e, i, 1], pos[e, i, 2]
    vx, vy, vz = vel[e, i, 0], vel[e, i, 1], vel[e, i, 2]
    ex, ey, ez, speed = _unit3(vx, vy, vz)
    # goal force
    ux, uy, _, gd = _unit3(goal[e, i, 0] - px, goal[e, i, 1] - py, goal[e, i, 2] - pz)
    r_slow = q[R_SLOW]
    s = min(1.0, gd / r_slow) if r_slow > 0 else 1.0
    vs = v0i * s
    if vmode == VD_CLASSIC or (vmode == VD_LIMITED and not dvmax[e, i] > 0.0):
        ax = q[K_GOAL] * (vs * ux - vx)
        ay = q[K_GOAL] * (vs * uy - vy)
    else:
        if vmode == VD_LIMITED:  # CrowdParams' desired-velocity limit: |Δv_d| ≤ a_w·dt per step
            dx = vs * ux - vdes[e, i, 0]
            dy = vs * uy - vdes[e, i, 1]
            n = math.sqrt(dx * dx + dy * dy)
            lim = dvmax[e, i]
            if n > lim:
                f = lim / n
                dx, dy = dx * f, dy * f
            vdes[e, i, 0] = vdes[e, i, 0] + dx
            vdes[e, i, 1] = vdes[e, i, 1] + dy
        ax = q[K_GOAL] * (vdes[e, i, 0] - vx)
        ay = q[K_GOAL] * (vdes[e, i, 1] - vy)
    # person–person over the Verlet list
    sx, sy = 0.0, 0.0
    for kk in range(K):
        if not nb_valid[e, i, kk]:
            continue
        j = nb_idx[e, i, kk]
        dx = pos[e, j, 0] - px
        dy = pos[e, j, 1] - py
        if not dx * dx + dy * dy < q[P_CUT2]:
            continue
        fx, fy, _ = _pair(-dx, -dy, 0.0, ex, ey, ez, speed,
                          q[P_A], q[P_B], q[P_D], q[P_LAM], q[STILL])
        sx += fx * sc
        sy += fy * sc
    ax += sx
    ay += sy
    # the drones, points at their heights, on the segment z ∈ [0, h], in drone order; drone k's
    # own human (agent owner[k]) with the human's set
    for k in range(drone_pos.shape[1]):
        if not drone_live[e, k]:
            continue
        ddx = px - drone_pos[e, k, 0]
        ddy = py - drone_pos[e, k, 1]
        o = H_A if i == owner[k] else D_A
        if ddx * ddx + ddy * ddy < q[o + 4]:
            dz = drone_pos[e, k, 2]
            oz = max(0.0 - dz, 0.0) - max(dz - q[HEIGHT], 0.0)
            fx, fy, _ = _pair(ddx, ddy, oz, ex, ey, ez, speed,
                              q[o], q[o + 1], q[o + 2], q[o + 3], q[STILL])
            ax += fx
            ay += fy
    fx, fy = _obstacles(px, py, pz, e, cyl, cyl_mask, box, box_mask,
                        q[O_A], q[O_B], q[O_D], q[O_CUT])
    return ax + fx, ay + fy


@_jit
def crowd_accel_core(pos, vel, goal, v0, scale, mask, nb_idx, nb_valid, prm,
                     drone_pos, drone_live, owner, cyl, cyl_mask, box, box_mask, vdes, vmode, dvmax):
    """(E, A, 3) the accelerations of :func:`asfm.sim.crowd.crowd_accel` (desired speeds v0 and
    person-force scales ``scale`` (E, A) given; ``vmode`` VD_GIVEN: the desired velocities
    ``vdes`` (E, A, 3)), 0 for masked agents."""
    q = _unpack(prm)
    E, NA = mask.shape
    acc = np.zeros((E, NA, 3))
    for e in range(E):
        for i in range(NA):
            if mask[e, i]:
                ax, ay = _agent_accel(e, i, pos, vel, goal, v0[e, i], scale[e, i], nb_idx, nb_valid,
                                      q, drone_pos, drone_live, owner, cyl, cyl_mask, box, box_mask,
                                      vdes, vmode, dvmax)
                acc[e, i, 0] = ax
                acc[e, i, 1] = ay
    return acc


@_jit
def crowd_step_core(pos, vel, goal, v0, mask, nb_idx, nb_valid, density, first, prm,
                    drone_pos, drone_live, owner, cyl, cyl_mask, box, box_mask, vdes, vmode, dvmax):
    """One :meth:`asfm.sim.crowd.Crowd.step` after the neighbour search, in place on pos, vel
    (E, A, 3), density (E, A) and, with ``vmode`` VD_LIMITED, the desired velocities ``vdes``
    (E, A, 3) of the agents whose ``dvmax`` (E, A) [m/s per step] is > 0; returns the
    accelerations (E, A, 3). ``first``: the density starts at the
    instantaneous one. ``prm``: the packed parameters (the slot constants)."""
    q = _unpack(prm)
    E, NA = mask.shape
    K = nb_idx.shape[2]
    acc = np.zeros((E, NA, 3))
    sd = q[SPEED_DENSITY] != 0.0
    for e in range(E):
        for i in range(NA):
            if not mask[e, i]:
                if sd:  # an absent agent perceives no one (the numpy path's ρ = 0)
                    density[e, i] = 0.0 if first else density[e, i] + q[RHO_LP] * (0.0 - density[e, i])
                continue
            px, py = pos[e, i, 0], pos[e, i, 1]
            v0i, sc = v0[e, i], 1.0
            if sd:  # the perceived density, its low-pass and the speed factor
                n = 0
                for kk in range(K):
                    if nb_valid[e, i, kk]:
                        j = nb_idx[e, i, kk]
                        dx = pos[e, j, 0] - px
                        dy = pos[e, j, 1] - py
                        if dx * dx + dy * dy < q[RHO_R2]:
                            n += 1
                rho = n / q[RHO_AREA]
                if first:
                    density[e, i] = rho
                else:
                    density[e, i] = density[e, i] + q[RHO_LP] * (rho - density[e, i])
                x = density[e, i] / q[RHO0]
                g = q[G_MIN] + (1.0 - q[G_MIN]) * math.exp(-(x * x))
                v0i = v0i * g
                if q[P_EXP] == 1.0:
                    sc = g
                elif q[P_EXP] == 2.0:
                    sc = g * g
                elif q[P_EXP] != 0.0:
                    sc = g ** q[P_EXP]
            ax, ay = _agent_accel(e, i, pos, vel, goal, v0i, sc, nb_idx, nb_valid, q,
                                  drone_pos, drone_live, owner, cyl, cyl_mask, box, box_mask, vdes, vmode,
                                  dvmax)
            acc[e, i, 0] = ax
            acc[e, i, 1] = ay
    # semi-implicit Euler (forces.integrate), horizontal speed ≤ MAX_SPEED, people stay on the floor
    dt, vmax = q[DT], q[MAX_SPEED]
    for e in range(E):
        for i in range(NA):
            if not mask[e, i]:
                vel[e, i, 0] = 0.0
                vel[e, i, 1] = 0.0
                vel[e, i, 2] = 0.0
                continue
            wx = vel[e, i, 0] + acc[e, i, 0] * dt
            wy = vel[e, i, 1] + acc[e, i, 1] * dt
            if not math.isinf(vmax):
                sh = math.sqrt(wx * wx + wy * wy)
                f = vmax / max(sh, vmax) if vmax > 0 else 0.0
                wx, wy = wx * f, wy * f
            vel[e, i, 0], vel[e, i, 1], vel[e, i, 2] = wx, wy, 0.0
            pos[e, i, 0] = pos[e, i, 0] + wx * dt
            pos[e, i, 1] = pos[e, i, 1] + wy * dt
            pos[e, i, 2] = pos[e, i, 2] + 0.0 * dt
    return acc



@_jit
def neighbour_count(pos, mask, nb_idx, nb_valid, radius2):
    """(E, A) the number of listed others within √radius2 of each present agent, horizontally
    (:func:`asfm.sim.crowd.perceived_density`'s count)."""
    E, NA = mask.shape
    K = nb_idx.shape[2]
    out = np.zeros((E, NA))
    for e in range(E):
        for i in range(NA):
            if not mask[e, i]:
                continue
            n = 0
            for kk in range(K):
                if nb_valid[e, i, kk]:
                    j = nb_idx[e, i, kk]
                    dx = pos[e, j, 0] - pos[e, i, 0]
                    dy = pos[e, j, 1] - pos[e, i, 1]
                    if dx * dx + dy * dy < radius2:
                        n += 1
            out[e, i] = n
    return out
