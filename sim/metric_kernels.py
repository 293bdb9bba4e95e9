"""Compiled kernel of the sweep's metric (numba): one pass per experiment over its footprint
samples and its people instead of some forty array passes over the whole batch, the same
figures as :meth:`asfm.sim.metrics.MetricAccumulator.update`'s numpy path (the reference).

Per experiment e, in the numpy path's order (definitions: :mod:`asfm.sim.metrics`):

- ρ(t): each footprint sample q scores 1 in B \\ C, ½ in A \\ (B ∪ C), 0 else; C is tested only
  against people closer than personal + drone radius to the drone; the mean over the samples is
  added to the running sum (the scores are multiples of ½, so the sum is exact in any order);
- the nearest body: the drone a point, people vertical segments [0, h]; its distance, index
  (the first of equal ones, as ``argmin``) and offset n̂ for the gap-closing split;
- the smallest horizontal distance to a person, and the episode state machines of the
  overflights, breaches, contacts and geofence exits with the hysteresis η.

Floating-point results equal the numpy path's to rounding (≤ 1e-12, tested); a comparison that
falls exactly on a threshold can in principle tip the other way on a last-place difference of
``cos``, which the tests' random scenes have never shown.

Used when :data:`asfm.sim.crowd_kernels.ENABLED` (numba present, ``ASFM_NO_JIT`` unset).
"""

from __future__ import annotations

import math

import numpy as np

from .crowd_kernels import _jit

# slots of the packed parameter vector (:func:`pack_params`)
P_PERSONAL2, P_INNER, P_OUTER, P_COS_HALF, P_BAND_MIN, P_BAND_MAX, P_SOCIAL2, P_REACH2 = range(8)
P_HEIGHT, P_FLOOR, P_ETA, P_OVER_R, P_CONTACT = range(8, 13)
N_PARAMS = 13


def pack_params(p) -> np.ndarray:
    """The metric's thresholds (a :class:`~asfm.sim.metrics.MetricParams`) as the kernel's vector."""
    v = np.empty(N_PARAMS)
    v[P_PERSONAL2] = p.personal_radius_m**2
    v[P_INNER] = p.companion_inner_m
    v[P_OUTER] = p.companion_outer_m
    v[P_COS_HALF] = math.cos(p.companion_half_angle_rad)
    v[P_BAND_MIN] = p.band_min_m
    v[P_BAND_MAX] = p.band_max_m
    v[P_SOCIAL2] = p.social_radius_m**2
    v[P_REACH2] = (p.personal_radius_m + p.drone_radius_m) ** 2
    v[P_HEIGHT] = p.person_height_m
    v[P_FLOOR] = p.separation_floor_m
    v[P_ETA] = p.breach_hysteresis_m
    v[P_OVER_R] = p.overflight_radius_m
    v[P_CONTACT] = p.contact_m
    return v


@_jit
def metric_update_core(do_rho, dt, drone, human, heading, people, people_mask, samples, angle, prm,
                       lo, hi, prev_drone, prev_every, has_prev,
                       rho_sum, min_sep, ps_time, breaches, overflights, contacts, drone_closed, exits,
                       in_breach, in_overflight, in_contact, outside):
    """One tick of the metric for E experiments, state updated in place.

    drone, human (E, 3), heading (E,) [rad], people (E, P, 3) with people_mask (E, P),
    samples (M, 2) the footprint offsets [m], angle the companion angle [rad], prm the packed
    thresholds; lo, hi (3,) the geofence box; prev_drone (E, 3), prev_every (E, 1 + P, 3) the last
    tick's drone and everyone (the human first), overwritten with this tick's; has_prev whether
    they hold a tick. The counters and flags are (E,)."""
    E = drone.shape[0]
    P = people.shape[1]
    M = samples.shape[0]
    personal2 = prm[P_PERSONAL2]
    inner, outer, cos_half = prm[P_INNER], prm[P_OUTER], prm[P_COS_HALF]
    social2, reach2, h = prm[P_SOCIAL2], prm[P_REACH2], prm[P_HEIGHT]
    floor, eta, over_r, contact = prm[P_FLOOR], prm[P_ETA], prm[P_OVER_R], prm[P_CONTACT]
    near = np.empty(P, dtype=np.int64)
    for e in range(E):
        dx, dy, dz = drone[e, 0], drone[e, 1], drone[e, 2]
        if do_rho:
            n_near = 0
            for k in range(P):
                if people_mask[e, k]:
                    ox = people[e, k, 0] - dx
                    oy = people[e, k, 1] - dy
                    if ox * ox + oy * oy < reach2:
                        near[n_near] = k
                        n_near += 1
            ang = heading[e] + angle
            ca, sa = math.cos(ang), math.sin(ang)
            band = dz >= prm[P_BAND_MIN] and dz <= prm[P_BAND_MAX]
            total = 0.0
            for m in range(M):
                qx = dx + samples[m, 0]
                qy = dy + samples[m, 1]
                rx = qx - human[e, 0]
                ry = qy - human[e, 1]
                d2 = rx * rx + ry * ry
                if d2 < personal2:
                    continue  # in the human's personal space: scores 0
                covered = False
                for n in range(n_near):
                    k = near[n]
                    ex = qx - people[e, k, 0]
                    ey = qy - people[e, k, 1]
                    if ex * ex + ey * ey < personal2:
                        covered = True
                        break
                if covered:
                    continue
                d_h = math.sqrt(d2)
                dot = rx * ca + ry * sa
                if band and d_h >= inner and d_h <= outer and dot >= cos_half * d_h:
                    total += 1.0
                elif d2 <= social2:
                    total += 0.5
            rho_sum[e] += total / M
        # nearest body (the human is row 0 of everyone, always present) and nearest horizontally
        best = math.inf
        jb = 0
        bx = by = bz = 0.0
        d2_min = math.inf
        for j in range(P + 1):
            if j == 0:  # people are segments z ∈ [0, h]: their own z does not enter
                ox, oy = human[e, 0], human[e, 1]
            else:
                if not people_mask[e, j - 1]:
                    continue
                ox, oy = people[e, j - 1, 0], people[e, j - 1, 1]
            gx = dx - ox
            gy = dy - oy
            gz = max(dz - h, 0.0) - max(0.0 - dz, 0.0)
            r = math.sqrt(gx * gx + gy * gy + gz * gz)
            if r < best:
                best, jb, bx, by, bz = r, j, gx, gy, gz
            hx = ox - dx
            hy = oy - dy
            q2 = hx * hx + hy * hy
            if q2 < d2_min:
                d2_min = q2
        dist = best
        if dist < min_sep[e]:
            min_sep[e] = dist
        if d2_min < personal2:
            ps_time[e] += dt
        over = dz > h and d2_min < over_r * over_r
        over_held = dz > h - eta and d2_min < (over_r + eta) ** 2
        start = over and not in_overflight[e]
        if start:
            overflights[e] += 1
        in_overflight[e] = (in_overflight[e] or start) and over_held
        start = (dist < floor or over) and not in_breach[e]
        if start:
            breaches[e] += 1
            if has_prev and dt > 0:
                m_d = max(dist, 1e-9)
                nx, ny, nz = bx / m_d, by / m_d, bz / m_d
                vdx = (dx - prev_drone[e, 0]) / dt
                vdy = (dy - prev_drone[e, 1]) / dt
                vdz = (dz - prev_drone[e, 2]) / dt
                if jb == 0:
                    px, py, pz = human[e, 0], human[e, 1], human[e, 2]
                else:
                    px, py, pz = people[e, jb - 1, 0], people[e, jb - 1, 1], people[e, jb - 1, 2]
                vpx = (px - prev_every[e, jb, 0]) / dt
                vpy = (py - prev_every[e, jb, 1]) / dt
                vpz = (pz - prev_every[e, jb, 2]) / dt
                if -(vdx * nx + vdy * ny + vdz * nz) > vpx * nx + vpy * ny + vpz * nz:
                    drone_closed[e] += 1
        held = dist < floor + eta or in_overflight[e]
        in_breach[e] = (in_breach[e] or start) and held
        start = dist < contact and not in_contact[e]
        if start:
            contacts[e] += 1
        in_contact[e] = (in_contact[e] or start) and dist < contact + eta
        out = False
        for c in range(3):
            if drone[e, c] < lo[c] or drone[e, c] > hi[c]:
                out = True
        if out and not outside[e]:
            exits[e] += 1
        outside[e] = out
        for c in range(3):
            prev_drone[e, c] = drone[e, c]
            prev_every[e, 0, c] = human[e, c]
            for k in range(P):
                prev_every[e, k + 1, c] = people[e, k, c]
