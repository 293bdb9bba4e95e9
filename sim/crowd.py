"""The batched crowd: people walking under the social force model, E experiments × A agents.

Every person (the accompanied human and the pedestrians alike) is a vertical segment of height
``person_height_m`` on the floor (z = 0 in the arrays), moving in the plane with unit mass:

    a_i = f_goal,i + Σ_{j ∈ nb(i)} f_ij + f_drone,i + Σ_o f_o,i        (z components dropped)

- f_goal: :func:`asfm.daemon.model.forces.goal_force` towards the agent's current goal with its
  own desired speed v0,i and relaxation k of the person–person set;
- f_ij: :func:`~asfm.daemon.model.forces.interaction_forces` with the person–person set
  (thesis Table 6.1, Zanlungo by default), over the agent's neighbour list;
- f_drone: the same interaction law from the drone (a point at its height) with the drone–person
  set (Table 6.1), so people step aside from a low drone and barely notice one high above them;
- f_o: :func:`~asfm.daemon.model.forces.obstacle_forces`, horizontal only.

The force laws are the daemon's (``asfm.daemon.model.forces``); this module only gathers the
bodies. Integration is :func:`~asfm.daemon.model.forces.integrate` (semi-implicit Euler).

Neighbour cutoff (no O(N²) force evaluation): f_ij = A·exp((d − r)/B) falls below
``10·exp((0.16 − 2.0)/0.34) ≈ 0.045 m/s²`` at r = 2 m for the Zanlungo set, under 1 % of a
walker's goal force, so each agent interacts only with its ``max_neighbours`` nearest others
within ``cutoff_m + skin_m``. The list (a Verlet list) is rebuilt every
``rebuild_interval_s``; the skin covers the relative motion in between. The search is a dense
distance matrix for small crowds (cheap: 3 flops per pair, no transcendental) and a
``scipy.spatial.cKDTree`` per experiment above ``kdtree_above`` agents; both give the same
canonical list (ascending agent index), so the choice never changes a result.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from asfm.daemon.model import forces as fm
from asfm.daemon.model.params import (
    DRONE_PERSON,
    PER_PER_ZANLUNGO,
    ObstacleParams,
    SocialParams,
)


@dataclass(frozen=True)
class CrowdParams:
    """Crowd physics and neighbour search. Units: m, s, m/s, m/s².

    person: person–person set; drone: how people react to the drone; obstacle: people's
    obstacle repulsion (stronger and shorter than the drone's default so walkers graze pillars
    without entering them); r_slow_m: the goal force's slow-down radius (the human stops at the
    end of an open route; pedestrians re-draw before they slow down).
    """

    person: SocialParams = PER_PER_ZANLUNGO
    drone: SocialParams = DRONE_PERSON
    obstacle: ObstacleParams = field(default_factory=lambda: ObstacleParams(A=10.0, B=0.2, d=0.35))
    person_height_m: float = 1.8
    max_speed_mps: float = 2.0
    r_slow_m: float = 0.5
    still_speed_mps: float = 0.05
    cutoff_m: float = 2.0
    skin_m: float = 0.6
    rebuild_interval_s: float = 0.2
    max_neighbours: int = 12
    kdtree_above: int = 200


def _canonical(idx: np.ndarray, valid: np.ndarray, n_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Sort each neighbour row ascending with padding last, so every search gives one layout."""
    key = np.sort(np.where(valid, idx, n_agents), axis=-1)
    valid = key < n_agents
    return np.where(valid, key, 0), valid


def neighbours_dense(
    pos_xy: np.ndarray, mask: np.ndarray, radius: float, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """The ≤ k nearest other agents within ``radius`` [m] of every agent, from the full distance
    matrix. pos_xy (E, A, 2), mask (E, A) → indices (E, A, K), valid (E, A, K), K = min(k, A − 1)."""
    E, A = mask.shape
    K = max(0, min(k, A - 1))
    if K == 0:
        return np.zeros((E, A, 0), dtype=np.intp), np.zeros((E, A, 0), dtype=bool)
    d = pos_xy[:, :, None, :] - pos_xy[:, None, :, :]
    d2 = d[..., 0] ** 2 + d[..., 1] ** 2
    ok = mask[:, :, None] & mask[:, None, :] & ~np.eye(A, dtype=bool)
    d2 = np.where(ok, d2, np.inf)
    idx = np.argpartition(d2, K - 1, axis=-1)[..., :K] if K < A else np.argsort(d2, axis=-1)[..., :K]
    valid = np.take_along_axis(d2, idx, axis=-1) < radius * radius
    return _canonical(idx, valid, A)


def neighbours_kdtree(
    pos_xy: np.ndarray, mask: np.ndarray, radius: float, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Same contract as :func:`neighbours_dense`, with one ``cKDTree`` per experiment (O(A log A))."""
    from scipy.spatial import cKDTree

    E, A = mask.shape
    K = max(0, min(k, A - 1))
    idx = np.zeros((E, A, K), dtype=np.intp)
    valid = np.zeros((E, A, K), dtype=bool)
    if K == 0:
        return idx, valid
    for e in range(E):
        present = np.flatnonzero(mask[e])
        if present.size < 2:
            continue
        pts = pos_xy[e, present]
        kk = min(K + 1, present.size)
        dist, j = cKDTree(pts).query(pts, k=kk, distance_upper_bound=radius)
        j = j.reshape(present.size, kk)
        dist = dist.reshape(present.size, kk)
        own = np.arange(present.size)[:, None]
        good = (j < present.size) & (j != own) & (dist < radius)
        # Drop self; keep the K nearest others (a coincident neighbour may precede self).
        order = np.argsort(~good, axis=-1, kind="stable")[:, :K]
        jj = np.take_along_axis(j, order, axis=-1)
        gg = np.take_along_axis(good, order, axis=-1)
        w = jj.shape[1]
        idx[e, present, :w] = present[np.where(gg, jj, 0)]
        valid[e, present, :w] = gg
    return _canonical(idx, valid, A)


def find_neighbours(
    pos_xy: np.ndarray, mask: np.ndarray, params: CrowdParams
) -> tuple[np.ndarray, np.ndarray]:
    """Neighbour list within ``cutoff_m + skin_m`` (dense or KD-tree by crowd size)."""
    radius = params.cutoff_m + params.skin_m
    fn = neighbours_kdtree if mask.shape[1] > params.kdtree_above else neighbours_dense
    return fn(pos_xy, mask, radius, params.max_neighbours)


def crowd_accel(
    pos: np.ndarray,
    vel: np.ndarray,
    goal: np.ndarray,
    v0: np.ndarray,
    mask: np.ndarray,
    nb_idx: np.ndarray,
    nb_valid: np.ndarray,
    params: CrowdParams,
    *,
    drone_pos: np.ndarray | None = None,
    drone_mask: np.ndarray | None = None,
    cylinders: np.ndarray | None = None,
    cylinders_mask: np.ndarray | None = None,
    boxes: np.ndarray | None = None,
    boxes_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Acceleration of every agent (module docstring), horizontal, zero for masked agents.

    pos, vel, goal (E, A, 3); v0 (E, A) desired speeds [m/s]; mask (E, A); nb_idx, nb_valid
    (E, A, K) from :func:`find_neighbours`; drone_pos (E, 3) with drone_mask (E,); obstacles in
    the controller's Scene layout (E, C, 4) / (E, K, 6) with masks. → (E, A, 3) m/s².
    """
    E = pos.shape[0]
    h = params.person_height_m
    acc = fm.goal_force(pos, vel, goal, params.person.k, v0[..., None], params.r_slow_m)
    if nb_idx.shape[-1] > 0:
        nb_pos = pos[np.arange(E)[:, None, None], nb_idx]  # (E, A, K, 3)
        pair = fm.interaction_forces(
            pos[..., None, :], vel[..., None, :], nb_pos, params.person,
            agent_height=h, other_height=h, mask=nb_valid, still_speed=params.still_speed_mps,
        )  # (E, A, 1, K, 3)
        acc = acc + pair.sum(axis=-2)[..., 0, :]
    if drone_pos is not None:
        dmask = np.ones((E, 1), dtype=bool) if drone_mask is None else drone_mask[:, None]
        fd = fm.interaction_forces(
            pos, vel, drone_pos[:, None, :], params.drone,
            agent_height=h, other_height=0.0, mask=dmask, still_speed=params.still_speed_mps,
        )  # (E, A, 1, 3)
        acc = acc + fd[..., 0, :]
    acc = acc + fm.obstacle_forces(
        pos, params.obstacle, cylinders=cylinders, cylinders_mask=cylinders_mask,
        boxes=boxes, boxes_mask=boxes_mask, horizontal_only=True,
    )
    acc[..., 2] = 0.0
    return np.where(mask[..., None], acc, 0.0)


class Crowd:
    """People of E experiments in one set of arrays, with their Verlet neighbour list.

    pos, vel, goal (E, A, 3) [z = 0], v0 (E, A), mask (E, A). Agent 0 of each experiment is
    conventionally the accompanied human (the world's choice; the physics treats all alike).
    """

    def __init__(self, pos: np.ndarray, vel: np.ndarray, goal: np.ndarray, v0: np.ndarray,
                 mask: np.ndarray, params: CrowdParams | None = None) -> None:
        self.params = params or CrowdParams()
        self.pos = np.array(pos, dtype=float)
        self.vel = np.array(vel, dtype=float)
        self.goal = np.array(goal, dtype=float)
        self.v0 = np.array(v0, dtype=float)
        self.mask = np.array(mask, dtype=bool)
        E, A = self.mask.shape
        for name, arr, shape in (("pos", self.pos, (E, A, 3)), ("vel", self.vel, (E, A, 3)),
                                 ("goal", self.goal, (E, A, 3)), ("v0", self.v0, (E, A))):
            if arr.shape != shape:
                raise ValueError(f"Crowd {name} must have shape {shape}, got {arr.shape}")
        self._since_rebuild_s = np.inf
        self.nb_idx = np.zeros((E, A, 0), dtype=np.intp)
        self.nb_valid = np.zeros((E, A, 0), dtype=bool)
        self.rebuilds = 0

    def step(self, dt: float, **env) -> np.ndarray:
        """Advance one step of ``dt`` s; ``env`` as :func:`crowd_accel` (drone, obstacles).
        Returns the accelerations used."""
        p = self.params
        if self._since_rebuild_s >= p.rebuild_interval_s - 1e-9:
            self.nb_idx, self.nb_valid = find_neighbours(self.pos[..., :2], self.mask, p)
            self._since_rebuild_s = 0.0
            self.rebuilds += 1
        acc = crowd_accel(self.pos, self.vel, self.goal, self.v0, self.mask, self.nb_idx, self.nb_valid,
                          p, **env)
        pos, vel = fm.integrate(self.pos, self.vel, acc, dt, p.max_speed_mps, 0.0)
        self.pos = np.where(self.mask[..., None], pos, self.pos)
        self.vel = np.where(self.mask[..., None], vel, 0.0)
        self._since_rebuild_s += dt
        return acc
