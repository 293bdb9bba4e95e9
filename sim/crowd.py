"""The batched crowd: people walking under the social force model, E experiments × A agents.

Every person (the accompanied human and the pedestrians alike) is a vertical segment of height
``person_height_m`` on the floor (z = 0 in the arrays), moving in the plane with unit mass:

    a_i = f_goal,i + Σ_{j ∈ nb(i)} f_ij + f_drone,i + Σ_o f_o,i        (z components dropped)

- f_goal: :func:`asfm.daemon.model.forces.goal_force` towards the agent's current goal with its
  own desired speed v0,i and relaxation k of the person–person set;
- f_ij: :func:`~asfm.daemon.model.forces.interaction_forces` with the person–person set
  (thesis Table 6.1, Zanlungo by default), over the agent's neighbour list;
- f_drone: the same interaction law from the drone (a point at its height) with the set the
  pedestrians' *drone reaction* names (:data:`DRONE_REACTIONS`): ``"weak"`` (the default) the
  drone–person set (Table 6.1), so people step aside 0.2–0.3 m from a low drone and barely notice
  one high above them; ``"attentive"`` the person–person set (they avoid the drone as they avoid
  each other); ``"oblivious"`` none (f_drone = 0);
- f_o: :func:`~asfm.daemon.model.forces.obstacle_forces`, horizontal only.

The force laws are the daemon's (``asfm.daemon.model.forces``); this module only gathers the
bodies. Integration is :func:`~asfm.daemon.model.forces.integrate` (semi-implicit Euler).

Cutoffs (no O(N²) force evaluation): a force A·exp((d − r)/B) (anisotropy weight ≤ 1) is
dropped where it is below ``negligible_mps2`` (0.05 m/s², under 1 % of a walker's goal force
k·v0 ≈ 6 m/s²), i.e. beyond r_c = d + B·ln(A / 0.05): 1.96 m for the Zanlungo person–person
set, 2.56 m for the drone–person set, 1.41 m for the walkers' obstacles. Each agent keeps a
neighbour list (a Verlet list) of its ``max_neighbours`` nearest others within r_c +
``skin_m``, rebuilt every ``rebuild_interval_s``; the skin covers 2.5 m/s of relative motion
in between. Every step, only listed pairs closer than r_c are evaluated, in one flat batch.
The search is a dense distance matrix for small crowds (cheap: 3 flops per pair, no transcendental) and a
``scipy.spatial.cKDTree`` per experiment above ``kdtree_above`` agents; both give the same
canonical list (ascending agent index), so the choice never changes a result.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from asfm.daemon.model import forces as fm
from asfm.daemon.model.params import (
    DRONE_PERSON,
    PER_PER_ZANLUNGO,
    ControllerParams,
    ObstacleParams,
    SocialParams,
)

# The pedestrians' reaction to the drone, by name (a scenario's ``pedestrians.drone_reaction``);
# :data:`DRONE_REACTIONS` maps each to its force set.
DroneReaction = Literal["weak", "attentive", "oblivious"]


@dataclass(frozen=True)
class CrowdParams:
    """Crowd physics and neighbour search. Units: m, s, m/s, m/s².

    person: person–person set; drone: how people react to the drone (None: not at all;
    :meth:`for_reaction` picks it by name); obstacle: people's obstacle repulsion (stronger and
    shorter than the drone's default so walkers graze pillars without entering them); r_slow_m:
    the goal force's slow-down radius (the human stops at the end of an open route; pedestrians
    re-draw before they slow down).
    """

    person: SocialParams = PER_PER_ZANLUNGO
    drone: SocialParams | None = DRONE_PERSON
    obstacle: ObstacleParams = field(default_factory=lambda: ObstacleParams(A=10.0, B=0.2, d=0.35))
    person_height_m: float = ControllerParams.person_height_m  # the model's h_p [m]
    max_speed_mps: float = 2.0
    r_slow_m: float = 0.5
    still_speed_mps: float = 0.05
    negligible_mps2: float = 0.05
    skin_m: float = 1.0
    rebuild_interval_s: float = 0.4
    max_neighbours: int = 12
    kdtree_above: int = 200

    @classmethod
    def for_reaction(cls, reaction: DroneReaction, **fields) -> CrowdParams:
        """CrowdParams(**fields) with the drone force of the named reaction (:data:`DRONE_REACTIONS`);
        ``"weak"`` with no fields is ``CrowdParams()``. Unknown name: ValueError."""
        if reaction not in DRONE_REACTIONS:
            raise ValueError(f"unknown drone reaction {reaction!r}: expected one of "
                             f"{', '.join(DRONE_REACTIONS)}")
        base = cls(**fields)
        return replace(base, drone=DRONE_REACTIONS[reaction](base))

    @staticmethod
    def _cutoff(A: float, B: float, d: float, f_min: float) -> float:
        # A·exp((d − r)/B) = f_min  ⇔  r = d + B·ln(A / f_min); the anisotropy weight is ≤ 1.
        return d + B * math.log(max(A / f_min, 1.0))

    @property
    def person_cutoff_m(self) -> float:
        """Body distance beyond which a person–person force is below ``negligible_mps2``."""
        p = self.person
        return self._cutoff(p.A, p.B, p.d, self.negligible_mps2)

    @property
    def drone_cutoff_m(self) -> float:
        """As :attr:`person_cutoff_m` for the drone force; 0 when people ignore the drone."""
        p = self.drone
        if p is None:
            return 0.0
        return self._cutoff(p.A, p.B, p.d, self.negligible_mps2)

    @property
    def obstacle_cutoff_m(self) -> float:
        p = self.obstacle
        return self._cutoff(p.A, p.B, p.d, self.negligible_mps2)


# How pedestrians react to the drone: the social-force set of f_drone, from the crowd's params.
DRONE_REACTIONS: dict[str, Callable[[CrowdParams], SocialParams | None]] = {
    "weak": lambda p: DRONE_PERSON,  # Table 6.1's drone–person set: a 0.2–0.3 m step aside
    "attentive": lambda p: p.person,  # as they avoid each other
    "oblivious": lambda p: None,  # no drone force
}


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
    x, y = pos_xy[..., 0], pos_xy[..., 1]
    d2 = (x[:, :, None] - x[:, None, :]) ** 2 + (y[:, :, None] - y[:, None, :]) ** 2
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
    """Neighbour list within ``person_cutoff_m + skin_m`` (dense or KD-tree by crowd size)."""
    radius = params.person_cutoff_m + params.skin_m
    fn = neighbours_kdtree if mask.shape[1] > params.kdtree_above else neighbours_dense
    return fn(pos_xy, mask, radius, params.max_neighbours)


def _scatter_add(acc: np.ndarray, flat: np.ndarray, f: np.ndarray) -> np.ndarray:
    """acc (E, A, 3) + Σ of the rows of f (M, 3) into agents ``flat`` (M,) (= e·A + a), each agent's
    terms added in the order they appear (deterministic, independent of the batch)."""
    E, A, _ = acc.shape
    out = acc.copy()
    for c in range(2):  # people move in the plane; z stays 0
        out[..., c] += np.bincount(flat, weights=f[:, c], minlength=E * A).reshape(E, A)
    return out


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

    Only pairs closer (horizontally, which bounds the body distance from below) than the
    cutoff of their force law are evaluated, gathered into one flat batch: the cost is the
    number of interacting pairs, not E·A·K.
    """
    E, A = mask.shape
    h = params.person_height_m
    acc = fm.goal_force(pos, vel, goal, params.person.k, v0[..., None], params.r_slow_m)
    P = pos.reshape(E * A, 3)
    V = vel.reshape(E * A, 3)
    X, Y = P[:, 0], P[:, 1]
    K = nb_idx.shape[-1]
    if K > 0:
        nb_flat = (nb_idx + (np.arange(E) * A)[:, None, None]).reshape(E * A, K)
        dx = np.take(X, nb_flat) - X[:, None]
        dy = np.take(Y, nb_flat) - Y[:, None]
        near = nb_valid.reshape(E * A, K) & (dx * dx + dy * dy < params.person_cutoff_m**2)
        near &= mask.reshape(E * A, 1)
        nz = np.flatnonzero(near)
        if nz.size:
            agent = nz // K
            other = np.take(nb_flat, nz)
            f = fm.interaction_forces(
                np.take(P, agent, axis=0)[:, None, :],
                np.take(V, agent, axis=0)[:, None, :],
                np.take(P, other, axis=0)[:, None, :],
                params.person,
                agent_height=h,
                other_height=h,
                still_speed=params.still_speed_mps,
            )[:, 0, 0, :]
            acc = _scatter_add(acc, agent, f)
    if drone_pos is not None and params.drone is not None:
        dxy = pos[..., :2] - drone_pos[:, None, :2]
        near = (dxy[..., 0] ** 2 + dxy[..., 1] ** 2 < params.drone_cutoff_m**2) & mask
        if drone_mask is not None:
            near &= drone_mask[:, None]
        nz = np.flatnonzero(near)
        if nz.size:
            f = fm.interaction_forces(
                np.take(P, nz, axis=0)[:, None, :],
                np.take(V, nz, axis=0)[:, None, :],
                np.take(drone_pos, nz // A, axis=0)[:, None, :],
                params.drone,
                agent_height=h,
                other_height=0.0,
                still_speed=params.still_speed_mps,
            )[:, 0, 0, :]
            acc = _scatter_add(acc, nz, f)
    near = np.zeros((E, A), dtype=bool)
    rc = params.obstacle_cutoff_m
    if cylinders is not None and cylinders.shape[-2]:
        dx = pos[:, :, None, 0] - cylinders[:, None, :, 0]
        dy = pos[:, :, None, 1] - cylinders[:, None, :, 1]
        hit = dx * dx + dy * dy < (cylinders[:, None, :, 2] + rc) ** 2
        if cylinders_mask is not None:
            hit &= cylinders_mask[:, None, :]
        near |= hit.any(axis=-1)
    if boxes is not None and boxes.shape[-2]:
        lo, hi = boxes[:, None, :, :2], boxes[:, None, :, 3:5]
        p2 = pos[:, :, None, :2]
        hit = np.all((p2 > lo - rc) & (p2 < hi + rc), axis=-1)
        if boxes_mask is not None:
            hit &= boxes_mask[:, None, :]
        near |= hit.any(axis=-1)
    near &= mask
    nz = np.flatnonzero(near)
    if nz.size:
        e_i = nz // A
        f = fm.obstacle_forces(
            np.take(P, nz, axis=0)[:, None, :],
            params.obstacle,
            cylinders=None if cylinders is None else cylinders[e_i],
            cylinders_mask=None if cylinders_mask is None else cylinders_mask[e_i],
            boxes=None if boxes is None else boxes[e_i],
            boxes_mask=None if boxes_mask is None else boxes_mask[e_i],
            horizontal_only=True,
        )[:, 0, :]
        acc = _scatter_add(acc, nz, f)
    acc[..., 2] = 0.0
    return np.where(mask[..., None], acc, 0.0)


class Crowd:
    """People of E experiments in one set of arrays, with their Verlet neighbour list.

    pos, vel, goal (E, A, 3) [z = 0], v0 (E, A), mask (E, A). Agent 0 of each experiment is
    conventionally the accompanied human (the world's choice; the physics treats all alike).
    """

    def __init__(
        self,
        pos: np.ndarray,
        vel: np.ndarray,
        goal: np.ndarray,
        v0: np.ndarray,
        mask: np.ndarray,
        params: CrowdParams | None = None,
    ) -> None:
        self.params = params or CrowdParams()
        self.pos = np.array(pos, dtype=float)
        self.vel = np.array(vel, dtype=float)
        self.goal = np.array(goal, dtype=float)
        self.v0 = np.array(v0, dtype=float)
        self.mask = np.array(mask, dtype=bool)
        E, A = self.mask.shape
        for name, arr, shape in (
            ("pos", self.pos, (E, A, 3)),
            ("vel", self.vel, (E, A, 3)),
            ("goal", self.goal, (E, A, 3)),
            ("v0", self.v0, (E, A)),
        ):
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
        acc = crowd_accel(
            self.pos, self.vel, self.goal, self.v0, self.mask, self.nb_idx, self.nb_valid, p, **env
        )
        pos, vel = fm.integrate(self.pos, self.vel, acc, dt, p.max_speed_mps, 0.0)
        self.pos = np.where(self.mask[..., None], pos, self.pos)
        self.vel = np.where(self.mask[..., None], vel, 0.0)
        self._since_rebuild_s += dt
        return acc
