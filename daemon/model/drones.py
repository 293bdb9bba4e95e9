"""Other drones as agents of the scene: the drone–drone force and the pair geometry the guards use.

Every drone of a site is a mocap rigid body; the scene gives this one the others' positions,
velocities and last commands (:class:`~asfm.daemon.model.scene.Scene`'s ``drones_*``). A
drone is a point, the ASFM's body of height 0 (:func:`~asfm.daemon.model.forces.segment_offset`).
For this drone at r and another, k, at r_k (ENU m, m/s; batched over leading dims ``...``):

- force (:func:`drone_force`): the ASFM interaction law with its own set
  (``ControllerParams.drone_drone``, :data:`~asfm.daemon.model.params.DRONE_DRONE`),
  f_k = A·exp((d − r_k)/B)·w(φ_k)·n̂_k [m/s²], added to the total as ε·Σ_k f_k;
- separation: Δ_k = r − r_k, r_k = |Δ_k| [m], n̂_k = Δ_k / r_k (from k to this drone);
- downwash: the pair's exclusion cylinder in relative coordinates,
  C = {ρ_k < r_dw, |Δz_k| ≤ h_dw}, ρ_k = |Δ_k,xy|: this drone in the wash below k, or k in the
  wash below this one (r_dw ``downwash_radius_m``, h_dw ``downwash_depth_m``). Outside C its
  distance is c_k = √(e_h² + e_z²) [m], e_h = max(0, ρ_k − r_dw), e_z = max(0, |Δz_k| − h_dw),
  with the outward normal n̂_c = (e_h·ĥ_k + e_z·sgn(Δz_k)·ẑ) / c_k; inside, c_k = ρ_k − r_dw ≤ 0
  and n̂_c = ĥ_k, horizontal: out of the wash sideways, never up into the other;
- side: t̂_k = (−ĥ_y, ĥ_x, 0), the horizontal unit vector to this drone's right of the line to k
  (ĥ_k = Δ_k,xy / ρ_k, the horizontal direction away from k).

Every pair quantity is antisymmetric: k's daemon, computing from its own side, gets −n̂_k, −ĥ_k,
−n̂_c and −t̂_k, so the two agree on the constraint and each sidestepping to its own right moves
them apart (keep-right traffic: a head-on pair does not mirror into a standoff). Where the pair
has no horizontal direction (ρ_k = 0, one straight above the other, or coincident) the rank
breaks the tie: ĥ_k = −x̂ for the lower-ranked of the two and +x̂ for the other (n̂_k likewise
when they coincide), so they still move apart. Ranks are the scene's ``own_rank`` and
``drones_rank`` (equal ranks: the lower drone in z is the lower-ranked; equal z too: both take −x̂,
which no rule can split — give every drone its own rank).

Sharing: against a drone that takes its half (``Scene.drones_sharing``) the pair is computed with
that drone's last command v*_k (``drones_setpoint``, from its telemetry), which both daemons know
as they know this one's, and this drone takes σ_k = ½ of each correction
(:func:`~asfm.daemon.model.guards.drone_limit`); against any other (no setpoint, its daemon
silent) v*_k is its measured velocity and σ_k = 1.

Margin: the scene may widen a pair's separation, s_k = ``drone_separation_m`` + m_k (and the
downwash braking's room by m_k), m_k = ``Scene.drones_margin_m`` ≥ 0 [m]: what this drone does
not know of k (the daemon sets it for a neighbour whose telemetry is silent or that is held where
the mocap last saw it; :mod:`asfm.daemon.tracker`). Without it m_k = 0 and the guards are the
plain separation's, bit for bit.

Pure numpy; no I/O, no clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .forces import person_force_sum
from .params import ControllerParams, GuardParams

_EPS = 1e-9


def takes_its_half(floor_held, braking_for_a_drone):
    """Whether a neighbour drone takes its half of a pair's correction (it shares), from the guards
    its own step reported last: it braked for a drone (its drone envelope, hard limit or escape
    acted) and the person floor did not hold its command. Otherwise the other drone takes the
    whole. The one rule of the daemon's tracker (from the neighbour's telemetry) and the
    simulated world (from the step's flags). bools or arrays of them → the same shape."""
    return np.logical_and(braking_for_a_drone, np.logical_not(floor_held))


def has_drones(scene) -> bool:
    """Does ``scene`` hold any other drone (present in some row)? False: the single-drone step."""
    return (scene.drones_pos is not None and scene.drones_pos.shape[-2] > 0
            and bool(drones_present(scene).any()))


def drones_present(scene) -> np.ndarray:
    """(..., D) the scene's drones mask (all True where it has none)."""
    m = scene.drones_mask
    return np.ones(scene.drones_pos.shape[:-1], dtype=bool) if m is None else np.asarray(m, dtype=bool)


def drone_force(scene, v_model: np.ndarray, params: ControllerParams) -> np.ndarray:
    """Σ_k f_k (..., 3) [m/s²] on this drone from the other drones (module docstring), with the
    drone's model velocity ``v_model`` (..., 3) in the anisotropy (none with λ = 1)."""
    return person_force_sum(scene.drone_pos, v_model, scene.drones_pos, params.drone_drone,
                            person_height=0.0, mask=drones_present(scene), still_speed=params.still_speed_mps)


@dataclass(frozen=True)
class DronePairs:
    """This drone's pair geometry with each other drone (module docstring), one row per other
    drone k: shapes (..., D) and (..., D, 3)."""

    mask: np.ndarray  # (..., D) present
    offset: np.ndarray  # (..., D, 3) Δ_k = r − r_k [m]
    n_hat: np.ndarray  # (..., D, 3) n̂_k, from k to this drone
    dist: np.ndarray  # (..., D) r_k [m]
    h_hat: np.ndarray  # (..., D, 3) ĥ_k, horizontal, away from k
    rho: np.ndarray  # (..., D) ρ_k [m]
    wash: np.ndarray  # (..., D) c_k [m], ≤ 0 inside the exclusion cylinder
    n_wash: np.ndarray  # (..., D, 3) n̂_c
    wash_cap: np.ndarray  # (..., D) bool: c_k is measured to a cap (e_z > 0), n̂_c not horizontal
    side: np.ndarray  # (..., D, 3) t̂_k, to this drone's right of the line to k
    other_vel: np.ndarray  # (..., D, 3) v*_k [m/s]
    vel_measured: np.ndarray  # (..., 3) this drone's measured velocity [m/s]
    rel_measured: np.ndarray  # (..., D, 3) the pair's measured relative velocity v − v_k [m/s]
    closing: np.ndarray  # (..., D) its closing speed −(v − v_k)·n̂_k [m/s]
    share: np.ndarray  # (..., D) σ_k: ½ or 1
    margin: np.ndarray | float  # (..., D) m_k, the scene's extra separation per pair [m] (0.0: none)
    wash_on: bool  # the downwash exclusion is configured (radius and depth > 0)

    def nearest(self) -> np.ndarray:
        """(...) the distance [m] to the nearest other drone (inf: none)."""
        return np.where(self.mask, self.dist, np.inf).min(axis=-1, initial=np.inf)


def drone_pairs(scene, params: GuardParams) -> DronePairs:
    """The :class:`DronePairs` of ``scene`` (which :func:`has_drones`)."""
    r = np.asarray(scene.drone_pos, dtype=float)
    others = np.asarray(scene.drones_pos, dtype=float)
    mask = drones_present(scene)
    off = r[..., None, :] - others
    shape = np.broadcast_shapes(off.shape, mask.shape + (3,))
    off = np.broadcast_to(off, shape)
    D = shape[-2]

    own = np.zeros(shape[:-2]) if scene.own_rank is None else np.asarray(scene.own_rank, dtype=float)
    theirs = (np.arange(1.0, D + 1.0) if scene.drones_rank is None
              else np.asarray(scene.drones_rank, dtype=float))
    dz = off[..., 2]
    # lower-ranked of the pair: by rank, then by height; −x̂ is its way out where there is no other
    lower = np.where(own[..., None] != theirs, own[..., None] < theirs, dz <= 0.0)
    tie_x = np.where(lower, -1.0, 1.0)

    dist = np.sqrt((off * off).sum(axis=-1))
    rho = np.sqrt(off[..., 0] * off[..., 0] + off[..., 1] * off[..., 1])
    n_hat = off / np.where(dist > _EPS, dist, 1.0)[..., None]
    n_hat = np.where((dist > _EPS)[..., None], n_hat, 0.0)
    n_hat[..., 0] = np.where(dist > _EPS, n_hat[..., 0], tie_x)
    h_hat = np.zeros(shape)
    flat = rho > _EPS
    h_hat[..., 0] = np.where(flat, off[..., 0] / np.where(flat, rho, 1.0), tie_x)
    h_hat[..., 1] = np.where(flat, off[..., 1] / np.where(flat, rho, 1.0), 0.0)
    side = np.zeros(shape)
    side[..., 0], side[..., 1] = -h_hat[..., 1], h_hat[..., 0]

    r_dw, h_dw = params.downwash_radius_m, params.downwash_depth_m
    e_h = np.maximum(rho - r_dw, 0.0)
    e_z = np.maximum(np.abs(dz) - h_dw, 0.0)
    c = np.sqrt(e_h * e_h + e_z * e_z)
    inside = (rho < r_dw) & (np.abs(dz) <= h_dw)
    out = c > _EPS
    inv = 1.0 / np.where(out, c, 1.0)
    n_wash = h_hat.copy()
    n_wash[..., 0] = np.where(out, h_hat[..., 0] * e_h * inv, h_hat[..., 0])
    n_wash[..., 1] = np.where(out, h_hat[..., 1] * e_h * inv, h_hat[..., 1])
    n_wash[..., 2] = np.where(out, np.where(dz >= 0.0, 1.0, -1.0) * e_z * inv, 0.0)
    wash = np.where(inside, rho - r_dw, c)

    vel = np.zeros(shape) if scene.drones_vel is None else np.broadcast_to(scene.drones_vel, shape)
    sharing = (np.zeros(shape[:-1], dtype=bool) if scene.drones_setpoint is None
               else np.ones(shape[:-1], dtype=bool) if scene.drones_sharing is None
               else np.broadcast_to(np.asarray(scene.drones_sharing, dtype=bool), shape[:-1]))
    other_vel = (vel if scene.drones_setpoint is None
                 else np.where(sharing[..., None], scene.drones_setpoint, vel))
    share = np.where(sharing, 0.5, 1.0)
    margin = (0.0 if scene.drones_margin_m is None
              else np.broadcast_to(np.asarray(scene.drones_margin_m, dtype=float), shape[:-1]))
    own_vel = np.asarray(scene.drone_vel, dtype=float)
    rel_measured = own_vel[..., None, :] - vel
    closing = -(n_hat * rel_measured).sum(axis=-1)
    return DronePairs(mask=np.broadcast_to(mask, shape[:-1]), offset=off, n_hat=n_hat, dist=dist, h_hat=h_hat,
                      rho=rho, wash=wash, n_wash=n_wash, wash_cap=e_z > 0.0, side=side, other_vel=other_vel,
                      vel_measured=own_vel, rel_measured=rel_measured, closing=closing, share=share,
                      margin=margin, wash_on=r_dw > 0.0 and h_dw > 0.0)
