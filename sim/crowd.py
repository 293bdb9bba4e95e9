"""The batched crowd: people walking under the social force model, E experiments × A agents.

Every person (the accompanied human and the pedestrians alike) is a vertical segment of height
``person_height_m`` on the floor (z = 0 in the arrays), moving in the plane with unit mass:

    a_i = f_goal,i + Σ_{j ∈ nb(i)} f_ij + f_drone,i + Σ_o f_o,i        (z components dropped)

- f_goal: :func:`asfm.daemon.model.forces.goal_force` towards the agent's current goal with
  relaxation k of the person–person set and the desired speed v0,i · g(ρ̄_i): the agent's own
  free speed times the speed–density relation (a fundamental diagram as Weidmann's, fitted to
  ETH/UCY; :class:`CrowdParams`): g = g_min + (1 − g_min)·exp(−(ρ̄/ρ0)²), ρ̄_i the density of others
  within 2 m of agent i, low-passed over 2 s (state of :class:`Crowd`), so walkers slow down
  in a dense crowd and not in an empty one;
- f_ij: :func:`~asfm.daemon.model.forces.interaction_forces` with the person–person set
  (default :data:`PER_PER_ETHUCY`, calibrated on ETH/UCY jointly with the speed relation by
  bench/crowd_calibration.py; the thesis's Table 6.1 Zanlungo set is ``PER_PER_ZANLUNGO``),
  over the agent's neighbour list, scaled by g(ρ̄_i)² (slowed walkers keep less space);
- f_drone: the same interaction law from the drone (a point at its height). The pedestrians
  (agents 1…) use the set their *drone reaction* names (:data:`DRONE_REACTIONS`):
  ``"attentive"`` (the default) the person–person set, so they avoid the drone at least as
  they avoid each other; ``"weak"`` the drone–person set (Table 6.1), a 0.2–0.3 m step aside
  from a low drone and barely any notice of one high above them; ``"oblivious"`` none. The
  accompanied human (agent 0) keeps its own set, ``CrowdParams.human_drone`` (default the
  drone–person set: it knows its companion and lets it fly close), whatever the pedestrians'
  reaction, ``"oblivious"`` included;
- f_o: :func:`~asfm.daemon.model.forces.obstacle_forces`, horizontal only.

The force laws are the daemon's (``asfm.daemon.model.forces``); this module only gathers the
bodies. Integration is :func:`~asfm.daemon.model.forces.integrate` (semi-implicit Euler).

Cutoffs (no O(N²) force evaluation): a force A·exp((d − r)/B) (anisotropy weight ≤ 1) is
dropped where it is below ``negligible_mps2`` (0.05 m/s², under 1 % of a walker's goal force
k·v0 ≈ 5 m/s²), i.e. beyond r_c = d + B·ln(A / 0.05) (:attr:`CrowdParams.person_cutoff_m`:
1.96 m for the Zanlungo person–person set), 2.56 m for the drone–person set, 1.41 m for the
walkers' obstacles. Each agent keeps a neighbour list (a Verlet list) of its
``max_neighbours`` nearest others within max(r_c, the 2 m density disk) + ``skin_m``,
rebuilt every ``rebuild_interval_s``; the skin covers 2.5 m/s of relative motion in between.
Every step, only listed pairs closer than r_c are evaluated, in one flat batch; the perceived
density counts the listed others within 2 m. The search is a dense distance matrix for small
crowds (cheap: 3 flops per pair, no transcendental) and a ``scipy.spatial.cKDTree`` per
experiment above ``kdtree_above`` agents; both give the same canonical list (ascending agent
index), so the choice never changes a result.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from asfm.daemon.model import forces as fm
from asfm.daemon.model.params import (
    DRONE_PERSON,
    PER_PER_ZANLUNGO,  # noqa: F401  (re-exported: the thesis set, crowd_realism "thesis")
    ControllerParams,
    ObstacleParams,
    SocialParams,
)

from . import crowd_kernels as _kern

# The pedestrians' reaction to the drone, by name (a scenario's ``pedestrians.drone_reaction``);
# :data:`DRONE_REACTIONS` maps each to its force set.
DroneReaction = Literal["weak", "attentive", "oblivious"]


# The person–person set calibrated on ETH/UCY jointly with the speed–density relation
# (bench/crowd_calibration.py: differential evolution over F0.5 = A·exp((d − 0.5)/B), B, k, ρ0,
# g_min, v0 on calibration seeds 7.9·10⁹…, then the repulsion's speed exponent p and F0.5 on a
# grid; held-out check on the sweep's seeds by bench/crowd_realism.py). Against PER_PER_ZANLUNGO
# (k 4.9, A 10, B 0.34, d 0.16, λ 1): 1.8× the push at 0.5 m (6.5 vs 3.7 m/s²) and 2.3× the
# range, so walkers at free speed avoid each other earlier; scaled by g² in a crowd
# (repulsion_speed_exponent), so slowed walkers let others come close.
PER_PER_ETHUCY = SocialParams(k=5.11, A=10.03, B=0.776, d=0.16, lam=0.986)

# Free walking speed [m/s]: the pedestrians' mean desired speed, fitted with the speed relation
# (ETH/UCY's sparsest bin, 0.03–0.06 /m², moves at a median 1.35 m/s; walkers that steer round
# each other and turn at their destinations walk below their desired speed).
PEDESTRIAN_FREE_SPEED_MPS = 1.45


@dataclass(frozen=True)
class CrowdParams:
    """Crowd physics and neighbour search. Units: m, s, m/s, m/s², 1/m².

    person: person–person set (default :data:`PER_PER_ETHUCY`, calibrated on ETH/UCY; the thesis's
    Table 6.1 Zanlungo set is ``PER_PER_ZANLUNGO``); drone: how the *pedestrians* (agents 1…)
    react to the drone (None: not at all; :meth:`for_reaction` picks it by name; default the
    person set, the ``"attentive"`` reaction); human_drone: how the accompanied human (agent 0)
    reacts to the drone whatever the pedestrians do (default Table 6.1's drone–person set: the
    human knows its companion and steps aside 0.2–0.3 m from it when low; None: not at all);
    obstacle: people's obstacle repulsion (stronger and shorter than the drone's default so
    walkers graze pillars without entering them); r_slow_m: the goal force's slow-down radius
    (the human stops at the end of an open route; pedestrians re-draw before they slow down).

    The speed–density relation (a fundamental diagram, Weidmann's idea, fitted to ETH/UCY by
    bench/crowd_calibration.py), on when ``speed_density`` is True: every walker's desired speed
    is v0,i · g(ρ̄_i) with

        g(ρ) = g_min + (1 − g_min) · exp(−(ρ / ρ0)²)                                [-]
        ρ_i  = #(others within density_radius_m) / (π · density_radius_m²)        [1/m²]
        dρ̄_i/dt = (ρ_i − ρ̄_i) / density_tau_s                                    (low-pass)

    and the person–person forces on i are scaled by g(ρ̄_i)^p, p = ``repulsion_speed_exponent``
    (0: not scaled): the space a walker keeps grows with its speed (Seyfried et al. 2005, J. Stat. Mech.
    P10002: required length 0.36 + 1.06·v m), so people slowed in a dense crowd also let others
    come closer, as the goal force k·v0·g that holds them against the repulsion shrinks by g
    (without it, slowed walkers are pushed apart into a lattice and stop meeting at all);

    The desired velocity, limited where a_w > 0 (``desired_accel_mps2`` for the pedestrians,
    ``human_desired_accel_mps2`` for the accompanied humans, :class:`Crowd`'s ``humans``): the
    goal force pulls towards a desired velocity v_d,i (state of :class:`Crowd`, starting at the
    walker's velocity) that moves towards the classic target v0,i·g(ρ̄_i)·s·ĝ_i by at most a_w·dt a step:

        v_d,i ← v_d,i + clip_|·|(v0,i·g·s·ĝ_i − v_d,i, a_w·dt),      f_goal,i = k (v_d,i − v_i)

    so where a goal jumps (a destination reached, a waypoint passed) the walker slows into the
    turn and cuts its corner along the chord of its old and new velocity, changing its intention
    at most a_w m/s² (a U-turn: stop and go back), where the classic walker turns at k·|Δv|, several
    m/s². Real walkers' paths bend at 0.15 m/s² in the median and below 0.8 in 99 % of moving
    person-frames (ETH/UCY, bench/crowd_realism.py).

    g_min = ``speed_floor`` and ρ0 = ``speed_rho0_per_m2``: g is bounded in [g_min, 1], flat
    near ρ = 0 (people walk alone at their own speed), steepest at ρ0/√2 and levelling off at the
    floor, the shape of ETH/UCY's moving speed against local density (1.35 m/s at 0.03–0.06 /m²,
    0.66 at 0.40–0.60). The count comes from the neighbour list, so it saturates at
    ``max_neighbours`` others: ρ ≤ max_neighbours / (π R²) (0.95 /m² for 12 within 2 m), which
    must lie above :attr:`speed_floor_density_per_m2` = ρ0 · √ln 100, where g is within 1 % of
    (1 − g_min) of its floor (checked at construction).
    """

    person: SocialParams = PER_PER_ETHUCY
    drone: SocialParams | None = PER_PER_ETHUCY  # the "attentive" reaction (:data:`DRONE_REACTIONS`)
    human_drone: SocialParams | None = DRONE_PERSON  # agent 0's own reaction (Table 6.1)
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
    # speed–density relation g(ρ̄) (class docstring), fitted by bench/crowd_calibration.py
    speed_density: bool = True  # False: desired speed v0 whatever the crowd (the thesis's walkers)
    speed_rho0_per_m2: float = 0.358  # ρ0: density scale of the slow-down [1/m²] (ETH/UCY fit)
    speed_floor: float = 0.515  # g_min: the slowest fraction of v0 in a dense crowd [-] (ETH/UCY fit)
    density_radius_m: float = 2.0  # R: radius of the perceived density disk [m]
    density_tau_s: float = 2.0  # τ: low-pass of the perceived density [s] (a few steps of gait)
    repulsion_speed_exponent: float = 2.0  # p: f_ij on i × g(ρ̄_i)^p [-] (ETH/UCY fit: 1 meets too rarely)
    # a_w (class docstring): 0 = the goal force pulls towards v0·s·ĝ at once (the classic walker)
    desired_accel_mps2: float = 0.0  # a_w of the pedestrians [m/s²]
    # a_w of the accompanied humans (Crowd's ``humans``) [m/s²]: their sharp turns peak as real
    # walkers' do (bench/human_turns.py: median 0.73 against ETH/UCY's 0.70 m/s²; classic 1.57)
    human_desired_accel_mps2: float = 0.5

    def __post_init__(self) -> None:
        for name in ("desired_accel_mps2", "human_desired_accel_mps2"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"CrowdParams: {name} must be ≥ 0, got {getattr(self, name)}")
        if self.speed_density:
            if not (self.speed_rho0_per_m2 > 0 and 0 < self.speed_floor <= 1
                    and self.density_radius_m > 0 and self.density_tau_s >= 0):
                raise ValueError("CrowdParams: speed_rho0_per_m2, density_radius_m > 0, "
                                 "0 < speed_floor ≤ 1, density_tau_s ≥ 0 required")
            cap = self.max_neighbours / (math.pi * self.density_radius_m**2)
            if self.speed_floor_density_per_m2 > cap:
                raise ValueError(
                    f"CrowdParams: max_neighbours {self.max_neighbours} caps the perceived density "
                    f"at {cap:.2f} /m², below the {self.speed_floor_density_per_m2:.2f} /m² where "
                    "the speed factor reaches its floor")

    @property
    def speed_floor_density_per_m2(self) -> float:
        """ρ above which g(ρ) is within 1 % of (1 − g_min) of its floor: ρ0 · √ln 100 [1/m²]."""
        return self.speed_rho0_per_m2 * math.sqrt(math.log(100.0))

    def speed_factor(self, rho: np.ndarray) -> np.ndarray:
        """g(ρ) = g_min + (1 − g_min)·exp(−(ρ/ρ0)²) (class docstring) of perceived densities ρ
        [1/m²]; 1 everywhere when ``speed_density`` is off."""
        rho = np.asarray(rho, dtype=float)
        if not self.speed_density:
            return np.ones_like(rho)
        g_min = self.speed_floor
        return g_min + (1.0 - g_min) * np.exp(-((rho / self.speed_rho0_per_m2) ** 2))

    @classmethod
    def for_reaction(cls, reaction: DroneReaction, **fields) -> CrowdParams:
        """CrowdParams(**fields) with the pedestrians' drone force of the named reaction
        (:data:`DRONE_REACTIONS`); ``"attentive"`` with no fields is ``CrowdParams()``. The
        accompanied human's ``human_drone`` is not changed by the reaction. Unknown name:
        ValueError."""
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

    def _set_cutoff(self, p: SocialParams | None) -> float:
        return 0.0 if p is None else self._cutoff(p.A, p.B, p.d, self.negligible_mps2)

    @property
    def drone_cutoff_m(self) -> float:
        """As :attr:`person_cutoff_m` for the pedestrians' drone force; 0 when they ignore it."""
        return self._set_cutoff(self.drone)

    @property
    def human_drone_cutoff_m(self) -> float:
        """As :attr:`drone_cutoff_m` for the accompanied human's (agent 0) ``human_drone``."""
        return self._set_cutoff(self.human_drone)

    @property
    def neighbour_radius_m(self) -> float:
        """Radius of the Verlet list: the person–person cutoff, or the perceived-density disk
        if wider, plus the skin [m]."""
        r = self.person_cutoff_m
        if self.speed_density:
            r = max(r, self.density_radius_m)
        return r + self.skin_m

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
    """Neighbour list within :attr:`CrowdParams.neighbour_radius_m` (dense or KD-tree by crowd size)."""
    radius = params.neighbour_radius_m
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


def _social_accel_numpy(pos, vel, goal, v0, mask, nb_idx, nb_valid, params: CrowdParams,
                        person_scale, drone_pos, drone_live, drone_owner, desired_vel=None) -> np.ndarray:
    """Goal, person–person and drone accelerations of :func:`crowd_accel`, numpy: (E, A, 3);
    the drones as :func:`_drones` gives them."""
    E, A = mask.shape
    h = params.person_height_m
    if desired_vel is None:
        acc = fm.goal_force(pos, vel, goal, params.person.k, v0[..., None], params.r_slow_m)
    else:
        acc = params.person.k * (desired_vel - vel)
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
            if person_scale is not None:
                f = f * np.take(person_scale.reshape(E * A), agent)[:, None]
            acc = _scatter_add(acc, agent, f)
    agents = np.arange(A)
    for k in range(drone_pos.shape[1]):
        dk = drone_pos[:, k]
        dxy = pos[..., :2] - dk[:, None, :2]
        d2 = dxy[..., 0] ** 2 + dxy[..., 1] ** 2
        live = mask & drone_live[:, k, None]
        human = np.broadcast_to(agents == drone_owner[k], (E, A))
        # The pedestrians react as their reaction says, the drone's own human with its own set;
        # each agent gets one term of each drone, so the two passes commute.
        for sp, rc, who in ((params.drone, params.drone_cutoff_m, ~human),
                            (params.human_drone, params.human_drone_cutoff_m, human)):
            if sp is None:
                continue
            nz = np.flatnonzero((d2 < rc**2) & live & who)
            if nz.size:
                f = fm.interaction_forces(
                    np.take(P, nz, axis=0)[:, None, :],
                    np.take(V, nz, axis=0)[:, None, :],
                    np.take(dk, nz // A, axis=0)[:, None, :],
                    sp,
                    agent_height=h,
                    other_height=0.0,
                    still_speed=params.still_speed_mps,
                )[:, 0, 0, :]
                acc = _scatter_add(acc, nz, f)
    return acc


@functools.lru_cache(maxsize=32)
def _kernel_params(params: CrowdParams, dt: float) -> np.ndarray:
    """The packed parameter vector of :mod:`asfm.sim.crowd_kernels` (its slot constants), read-only."""
    k = _kern
    prm = np.zeros(k.N_PARAMS)
    pp = params.person
    prm[[k.K_GOAL, k.R_SLOW, k.P_A, k.P_B, k.P_D, k.P_LAM, k.P_CUT2, k.HEIGHT, k.STILL]] = (
        pp.k, params.r_slow_m, pp.A, pp.B, pp.d, pp.lam, params.person_cutoff_m**2,
        params.person_height_m, params.still_speed_mps)
    for first, sp, cut in ((k.D_A, params.drone, params.drone_cutoff_m),
                           (k.H_A, params.human_drone, params.human_drone_cutoff_m)):
        # a set that is off: B 1 (no division by 0) and a cutoff² no distance is below
        off = (1.0, 1.0, 0.0, 1.0, -1.0)
        prm[first:first + 5] = off if sp is None else (sp.A, sp.B, sp.d, sp.lam, cut**2)
    o = params.obstacle
    prm[[k.O_A, k.O_B, k.O_D, k.O_CUT]] = (o.A, o.B, o.d, params.obstacle_cutoff_m)
    R = params.density_radius_m
    prm[k.RHO_R2], prm[k.RHO_AREA] = R * R, math.pi * R * R
    prm[k.RHO_LP] = 1.0 - math.exp(-dt / params.density_tau_s) if params.density_tau_s > 0 else 1.0
    prm[k.SPEED_DENSITY] = float(params.speed_density)
    prm[k.G_MIN], prm[k.RHO0] = params.speed_floor, params.speed_rho0_per_m2
    prm[k.P_EXP] = params.repulsion_speed_exponent
    prm[k.MAX_SPEED], prm[k.DT] = params.max_speed_mps, dt
    prm.flags.writeable = False
    return prm


def _drones(E: int, drone_pos, drone_mask, drone_owner):
    """The drones as (E, D, 3) positions, (E, D) liveness and (D,) owners: ``drone_pos`` (E, 3) is
    one drone, (E, D, 3) several; ``drone_mask`` (E,) or (E, D), default all live; ``drone_owner``
    (D,) the agent each drone accompanies (its human, who reacts with ``CrowdParams.human_drone``),
    default drone k → agent k (one drone: agent 0); −1: no one's."""
    if drone_pos is None:
        return np.zeros((E, 0, 3)), np.zeros((E, 0), dtype=bool), np.zeros(0, dtype=np.int64)
    dpos = np.asarray(drone_pos, dtype=float)
    one = dpos.ndim == 2
    if one:
        dpos = dpos[:, None, :]
    D = dpos.shape[1]
    if drone_mask is None:
        live = np.ones((E, D), dtype=bool)
    else:
        live = np.asarray(drone_mask, dtype=bool)
        live = live[:, None] if live.ndim == 1 else live
        live = np.broadcast_to(live, (E, D))
    owner = np.arange(D, dtype=np.int64) if drone_owner is None else np.asarray(drone_owner, dtype=np.int64)
    if owner.shape != (D,):
        raise ValueError(f"drone_owner must have shape ({D},), got {owner.shape}")
    return dpos, live, owner


def _kernel_env(E: int, drone_pos, drone_mask, drone_owner, cylinders, cylinders_mask, boxes, boxes_mask):
    """The kernels' drone and obstacle arrays, filled in where the caller gave none."""
    dpos, live, owner = _drones(E, drone_pos, drone_mask, drone_owner)
    if cylinders is None:
        cylinders = np.zeros((E, 0, 4))
    if boxes is None:
        boxes = np.zeros((E, 0, 6))
    cm = np.ones(cylinders.shape[:2], dtype=bool) if cylinders_mask is None else cylinders_mask
    bm = np.ones(boxes.shape[:2], dtype=bool) if boxes_mask is None else boxes_mask
    c = np.ascontiguousarray
    return (c(dpos), c(live), c(owner), c(cylinders, dtype=float), c(cm, dtype=bool), c(boxes, dtype=float),
            c(bm, dtype=bool))


# The kernels' desired-velocity arguments where they are not read (VD_CLASSIC; the limit in VD_GIVEN)
_NO_DESIRED_VEL = np.zeros((0, 0, 3))
_NO_DVMAX = np.zeros((0, 0))


def _kernel_desired(desired_vel) -> tuple[np.ndarray, int, np.ndarray]:
    """:func:`crowd_accel`'s desired-velocity arguments of the kernel: the given velocities
    (VD_GIVEN), or none (VD_CLASSIC); the step limit is not read in either mode."""
    if desired_vel is None:
        return _NO_DESIRED_VEL, _kern.VD_CLASSIC, _NO_DVMAX
    return np.ascontiguousarray(desired_vel, dtype=float), _kern.VD_GIVEN, _NO_DVMAX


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
    person_scale: np.ndarray | None = None,
    drone_pos: np.ndarray | None = None,
    drone_mask: np.ndarray | None = None,
    drone_owner: np.ndarray | None = None,
    cylinders: np.ndarray | None = None,
    cylinders_mask: np.ndarray | None = None,
    boxes: np.ndarray | None = None,
    boxes_mask: np.ndarray | None = None,
    desired_vel: np.ndarray | None = None,
    jit: bool | None = None,
) -> np.ndarray:
    """Acceleration of every agent (module docstring), horizontal, zero for masked agents.
    ``desired_vel`` (E, A, 3) [m/s]: the goal force pulls towards it, k (v_d − v), instead of
    towards v0·s·ĝ (the limited desired velocity of :class:`Crowd`, ``CrowdParams.desired_accel_mps2``).

    pos, vel, goal (E, A, 3); v0 (E, A) the desired speeds in force [m/s] (:class:`Crowd` passes
    v0,i · g(ρ̄_i), the speed–density relation); mask (E, A); nb_idx, nb_valid
    (E, A, K) from :func:`find_neighbours`; drone_pos (E, 3) with drone_mask (E,) one drone, or
    (E, D, 3) with (E, D) several, ``drone_owner`` (D,) their humans (:func:`_drones`); obstacles in
    the controller's Scene layout (E, C, 4) / (E, K, 6) with masks. → (E, A, 3) m/s².
    person_scale (E, A) [-], default 1: a factor on the person–person forces agent i feels
    (:class:`Crowd` passes g(ρ̄_i)^p, ``CrowdParams.repulsion_speed_exponent``). The drone acts
    on every agent with ``params.drone`` but on its own human (agent 0 for one drone) with
    ``params.human_drone``, each within its own cutoff; several drones' terms add in drone order.

    Only pairs closer (horizontally, which bounds the body distance from below) than the
    cutoff of their force law are evaluated, gathered into one flat batch: the cost is the
    number of interacting pairs, not E·A·K. ``jit``: the compiled kernel
    (:mod:`asfm.sim.crowd_kernels`, every force in one pass) or the numpy path (default: the
    kernel where numba is available, :data:`~asfm.sim.crowd_kernels.ENABLED`).
    """
    E, A = mask.shape
    if _kern.ENABLED if jit is None else jit:
        c = np.ascontiguousarray
        scale = np.ones((E, A)) if person_scale is None else person_scale
        return _kern.crowd_accel_core(
            c(pos, dtype=float), c(vel, dtype=float), c(goal, dtype=float),
            c(np.broadcast_to(v0, (E, A)), dtype=float), c(scale, dtype=float), c(mask, dtype=bool),
            c(nb_idx, dtype=np.int64), c(nb_valid, dtype=bool), _kernel_params(params, 0.0),
            *_kernel_env(E, drone_pos, drone_mask, drone_owner, cylinders, cylinders_mask, boxes, boxes_mask),
            *_kernel_desired(desired_vel))
    P = pos.reshape(E * A, 3)
    acc = _social_accel_numpy(pos, vel, goal, v0, mask, nb_idx, nb_valid, params, person_scale,
                              *_drones(E, drone_pos, drone_mask, drone_owner), desired_vel)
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


def perceived_density(
    pos: np.ndarray, mask: np.ndarray, nb_idx: np.ndarray, nb_valid: np.ndarray, radius_m: float
) -> np.ndarray:
    """ρ_i = #(listed neighbours within ``radius_m`` of agent i, horizontally) / (π radius_m²)
    [1/m²], (E, A); 0 for masked agents. Others only (a person does not count itself). From the
    Verlet list, so at most K = nb_idx.shape[-1] others are counted."""
    E, A = mask.shape
    K = nb_idx.shape[-1]
    if K == 0:
        return np.zeros((E, A))
    if _kern.ENABLED:
        n = _kern.neighbour_count(np.ascontiguousarray(pos, dtype=float), np.ascontiguousarray(mask),
                                  np.ascontiguousarray(nb_idx, dtype=np.int64),
                                  np.ascontiguousarray(nb_valid), float(radius_m * radius_m))
        return n / (math.pi * radius_m * radius_m)
    X = pos[..., 0].reshape(E * A)
    Y = pos[..., 1].reshape(E * A)
    nb_flat = (nb_idx + (np.arange(E) * A)[:, None, None]).reshape(E * A, K)
    dx = np.take(X, nb_flat) - X[:, None]
    dy = np.take(Y, nb_flat) - Y[:, None]
    inside = nb_valid.reshape(E * A, K) & (dx * dx + dy * dy < radius_m * radius_m)
    n = inside.sum(axis=-1).reshape(E, A)
    return np.where(mask, n / (math.pi * radius_m * radius_m), 0.0)


_warmed = False


def _warm_up() -> None:
    """Compile (or load from numba's cache) the step kernel now, on a two-person crowd, so the
    first real step does not stall: a live world stepping at 50 Hz would stop publishing for the
    0.5 s of a cache load, or the seconds of a first compile, and its daemon would see a mocap
    dropout. Once per process; nothing without the kernels."""
    global _warmed
    if _warmed or not _kern.ENABLED:
        return
    _warmed = True
    pos = np.zeros((1, 2, 3))
    pos[0, 1, 0] = 1.0
    Crowd(pos, np.zeros_like(pos), pos[:, ::-1].copy(), np.ones((1, 2)), np.ones((1, 2), dtype=bool)
          ).step(0.05, drone_pos=np.zeros((1, 3)))


class Crowd:
    """People of E experiments in one set of arrays, with their Verlet neighbour list.

    pos, vel, goal (E, A, 3) [z = 0], v0 (E, A) each walker's own (free) desired speed [m/s],
    mask (E, A). Agents 0 … ``humans`` − 1 of each experiment are the accompanied humans (the
    world's choice): the physics treats them as every other walker (speed–density relation
    included) except for their reaction to the drones (``CrowdParams.human_drone``, by the drones'
    owners) and their desired-velocity limit (``CrowdParams.human_desired_accel_mps2``).

    State besides the bodies: ``density`` (E, A) the low-passed perceived density ρ̄ [1/m²]
    (NaN until the first step, which starts it at the instantaneous ρ: a crowd placed dense does
    not start at full speed), and the neighbour list.
    """

    def __init__(
        self,
        pos: np.ndarray,
        vel: np.ndarray,
        goal: np.ndarray,
        v0: np.ndarray,
        mask: np.ndarray,
        params: CrowdParams | None = None,
        humans: int = 1,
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
        self.density = np.full((E, A), np.nan)
        # the limited desired velocity v_d (CrowdParams' a_w); NaN until the first step
        self.desired_vel = np.full((E, A, 3), np.nan)
        p = self.params
        self._dvmax, self._dvmax_dt = None, None
        self.desired_accel = np.broadcast_to(  # a_w per agent [m/s²]: the first ``humans`` are accompanied
            np.where(np.arange(A) < humans, p.human_desired_accel_mps2, p.desired_accel_mps2), (E, A))
        self._limited = bool((self.desired_accel > 0.0).any())  # any walker's desired velocity limited
        _warm_up()

    def desired_speed(self) -> np.ndarray:
        """(E, A) the desired speeds in force: v0 · g(ρ̄) [m/s] (v0 before the first step)."""
        if not self.params.speed_density or np.isnan(self.density).all():
            return self.v0
        return self.v0 * self.params.speed_factor(np.nan_to_num(self.density))

    def step(self, dt: float, jit: bool | None = None, **env) -> np.ndarray:
        """Advance one step of ``dt`` s; ``env`` as :func:`crowd_accel` (drone, obstacles).
        Returns the accelerations used. ``jit``: as :func:`crowd_accel` (the whole step after
        the neighbour search in one compiled pass, :func:`asfm.sim.crowd_kernels.crowd_step_core`)."""
        p = self.params
        self._refresh_neighbours()
        limited = self._limited
        if limited and np.isnan(self.desired_vel).any():  # a walker starts intending what it does
            self.desired_vel = np.where(np.isnan(self.desired_vel), self.vel, self.desired_vel)
        if _kern.ENABLED if jit is None else jit:
            first = bool(np.isnan(self.density).all())
            E = self.mask.shape[0]
            names = ("drone_pos", "drone_mask", "drone_owner", "cylinders", "cylinders_mask", "boxes",
                     "boxes_mask")
            if set(env) - set(names):  # as crowd_accel would refuse it on the numpy path
                raise TypeError(f"Crowd.step() got unexpected keyword(s) {sorted(set(env) - set(names))}")
            ks = (env.get(n) for n in names)
            # new arrays, as the numpy path makes: a caller may keep the last step's
            pos, vel, rho = (np.array(a, dtype=float, order="C") for a in (self.pos, self.vel, self.density))
            c = np.ascontiguousarray
            if limited:  # v_d in place; the per-step limit a_w·dt built once per dt
                if self._dvmax_dt != dt:
                    self._dvmax, self._dvmax_dt = np.ascontiguousarray(self.desired_accel * dt), dt
                vd, mode, dvmax = self.desired_vel, _kern.VD_LIMITED, self._dvmax
            else:
                vd, mode, dvmax = _NO_DESIRED_VEL, _kern.VD_CLASSIC, _NO_DVMAX
            acc = _kern.crowd_step_core(
                pos, vel, c(self.goal, dtype=float), c(self.v0, dtype=float), c(self.mask, dtype=bool),
                c(self.nb_idx, dtype=np.int64), c(self.nb_valid, dtype=bool), rho, first,
                _kernel_params(p, float(dt)), *_kernel_env(E, *ks), vd, mode, dvmax)
            self.pos, self.vel, self.density = pos, vel, rho
            self._since_rebuild_s += dt
            return acc
        v0, scale = self._speed_terms(dt)
        desired = self._limit_desired(v0, dt) if limited else None
        acc = crowd_accel(self.pos, self.vel, self.goal, v0, self.mask, self.nb_idx, self.nb_valid, p,
                          person_scale=scale, desired_vel=desired, jit=False, **env)
        self._advance(acc, dt)
        return acc

    # The numpy step's pieces (a crowd with other forces, asfm.sim.world's, adds to its own).
    def _refresh_neighbours(self) -> None:
        """Rebuild the Verlet list when ``rebuild_interval_s`` has passed."""
        p = self.params
        if self._since_rebuild_s >= p.rebuild_interval_s - 1e-9:
            self.nb_idx, self.nb_valid = find_neighbours(self.pos[..., :2], self.mask, p)
            self._since_rebuild_s = 0.0
            self.rebuilds += 1

    def _limit_desired(self, v0: np.ndarray, dt: float) -> np.ndarray:
        """Move the desired velocity v_d of the limited agents (a_w > 0) towards v0·s·ĝ by at
        most a_w·dt (:class:`CrowdParams`), masked agents' unchanged, and keep it; → the
        velocities the goal force pulls towards (E, A, 3): v_d, or v0·s·ĝ for a classic walker."""
        p = self.params
        e, dist = fm.unit(self.goal - self.pos)
        s = np.minimum(1.0, dist / p.r_slow_m) if p.r_slow_m > 0 else np.ones_like(dist)
        target = (v0 * s)[..., None] * e
        d = target - self.desired_vel
        n = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
        lim = self.desired_accel * dt
        f = np.where(n > lim, lim / np.where(n > lim, n, 1.0), 1.0)
        on = self.desired_accel > 0.0
        new = self.desired_vel + d * f[..., None]
        self.desired_vel = np.where((self.mask & on)[..., None], new, self.desired_vel)
        return np.where(on[..., None], self.desired_vel, target)

    def _speed_terms(self, dt: float) -> tuple[np.ndarray, np.ndarray | None]:
        """Update the low-passed density ρ̄ over ``dt``; → (v0 · g(ρ̄) (E, A), the person-force
        scale g(ρ̄)^p (E, A), None when p = 0) (:class:`CrowdParams`); (v0, None) without the
        speed–density relation."""
        p = self.params
        if not p.speed_density:
            return self.v0, None
        rho = perceived_density(self.pos, self.mask, self.nb_idx, self.nb_valid, p.density_radius_m)
        if np.isnan(self.density).all():
            self.density = rho
        else:
            # exact first-order low-pass over dt (stable for any dt/τ; τ = 0: no filter)
            a = 1.0 - math.exp(-dt / p.density_tau_s) if p.density_tau_s > 0 else 1.0
            self.density = self.density + a * (rho - self.density)
        g = p.speed_factor(self.density)
        e = p.repulsion_speed_exponent
        return self.v0 * g, (None if e == 0.0 else g if e == 1.0 else g**e)

    def _advance(self, acc: np.ndarray, dt: float) -> None:
        """Semi-implicit Euler over ``dt`` with the accelerations ``acc`` (E, A, 3); masked agents stay."""
        p = self.params
        pos, vel = fm.integrate(self.pos, self.vel, acc, dt, p.max_speed_mps, 0.0)
        self.pos = np.where(self.mask[..., None], pos, self.pos)
        self.vel = np.where(self.mask[..., None], vel, 0.0)
        self._since_rebuild_s += dt
