"""The companion performance metric and the per-experiment safety figures.

This is a *reconstruction*, documented as such, of the robot-companion performance measure of
Ferrer, Garrell & Sanfeliu (2013) and Garrell et al. (2017) as the thesis uses it, with the
drone's footprint in place of the robot's. Horizontal discs (floor plane):

- R: the drone's footprint, radius ``drone_radius_m`` (0.25 m) around the drone;
- C: personal spaces, radius ``personal_radius_m`` (0.6 m) around every person, the
  accompanied human included;
- B: the companion zone: points between ``companion_inner_m`` (0.6 m) and ``companion_outer_m``
  (2.0 m) from the human and within ± ``companion_half_angle_rad`` (60°) of the companion
  bearing θ_h + φ_c (the human's heading plus the companion angle); B is empty unless the drone's
  height is within [``band_min_m``, ``band_max_m``] = [1.0, 2.5] m;
- A: the social zone: points within ``social_radius_m`` (3.0 m) of the human.

    ρ(t) = ( |R ∩ (B \\ C)| + ½ · |R ∩ (A \\ (B ∪ C))| ) / |R|  ∈ [0, 1]

Areas are estimated on a fixed, deterministic set of ``samples`` points filling R with equal
area each (a Vogel / sunflower spiral), so ρ is the mean of the per-point scores. An
experiment's performance is the mean of ρ over the steps after ``settle_s`` (5 s).

Only people closer than personal_radius + drone_radius (0.85 m) to the drone are tested
against C: a person farther away cannot cover a point of R.

Per experiment also: ``min_separation_m`` the smallest body distance from the drone (a point)
to any person (a vertical segment of ``person_height_m``) — the distance the daemon's separation
floor acts on; ``personal_space_time_s`` the time the drone's centre spends inside a personal
space (horizontal distance < personal_radius_m to any person, the human included);
``overflights`` the number of times the drone is over a person: above the top of their segment
(drone z > ``person_height_m``) and within ``overflight_radius_m`` (0.5 m) of them horizontally,
the human included; ``floor_breaches`` the number of breach episodes, where a breach is the body
distance below ``separation_floor_m`` *or* an overflight (a drone high over a head is a breach
though its body distance may exceed the floor). Both are counted as episodes with the hysteresis
``breach_hysteresis_m`` = η (0.1 m), so jitter at a threshold counts once: an overflight lasts
while some person is within overflight_radius + η horizontally with the drone above their top −
η; a breach lasts while the body distance is below the floor + η or an overflight lasts.
``contacts`` the number of contact episodes: the body distance below ``contact_m``
(:data:`asfm.sim.verdict.CONTACT_M`, 0.3 m: a rotor against a body), with the same hysteresis;
``breaches_drone_closed`` the breaches the drone closed: at the tick a breach starts, with n̂ the
unit vector from the nearest person's body to the drone and the velocities the positions' change
over the step, the drone's share of the closing speed −v_d·n̂ exceeds the person's v_p·n̂ (the
closing speed −d|r|/dt = −v_d·n̂ + v_p·n̂ split between the two movers; an overflight breach is
split the same way); ``geofence_exits`` the number of times the drone leaves the geofence box
(episodes).

Several drones (:class:`DroneMetricAccumulator`), per drone: ``nearest_drone_m`` the smallest
centre distance to any other drone over the run; ``drone_separations`` the episodes with the
nearest other drone closer than ``drone_separation_m`` (1.0 m, the guard's default) and
``drone_separation_time_s`` the time spent so; ``drone_contacts`` the episodes closer than
``drone_contact_m`` (0.5 m: two rotor discs of 0.25 m radius touching); ``downwash_incursions``
the episodes with this drone inside another's downwash cylinder — horizontally within
``downwash_radius_m`` (0.5 m) of it and from its height down to ``downwash_depth_m`` (3 m) below
it, 0 ≤ z_k − z ≤ depth — and ``downwash_time_s`` the time spent so. Episodes with the same
hysteresis η as the breaches (0.1 m, on the distance; for the wash on the radius and both ends
of the height range). The thresholds are the metric's own: turning a guard off does not move them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from asfm.daemon.model.forces import segment_offset
from asfm.daemon.model.params import ControllerParams, GuardParams

from . import crowd_kernels as _kern
from .verdict import BREACH_HYSTERESIS_M, CONTACT_M, drone_closed_gap

_GOLDEN = math.pi * (3.0 - math.sqrt(5.0))


@dataclass(frozen=True)
class MetricParams:
    """Radii [m], angles [rad] and times [s] of the metric (module docstring)."""

    drone_radius_m: float = 0.25
    personal_radius_m: float = 0.6
    companion_inner_m: float = 0.6
    companion_outer_m: float = 2.0
    companion_half_angle_rad: float = math.pi / 3
    band_min_m: float = 1.0
    band_max_m: float = 2.5
    social_radius_m: float = 3.0
    settle_s: float = 5.0
    samples: int = 64
    person_height_m: float = ControllerParams.person_height_m
    separation_floor_m: float = GuardParams.separation_floor_m
    breach_hysteresis_m: float = BREACH_HYSTERESIS_M
    overflight_radius_m: float = 0.5
    contact_m: float = CONTACT_M
    drone_separation_m: float = GuardParams.drone_separation_m
    drone_contact_m: float = 0.5
    downwash_radius_m: float = GuardParams.downwash_radius_m
    downwash_depth_m: float = GuardParams.downwash_depth_m


def footprint_samples(n: int, radius: float) -> np.ndarray:
    """(n, 2) offsets filling a disc of ``radius`` with equal area per point (Vogel spiral)."""
    i = np.arange(n, dtype=float)
    r = radius * np.sqrt((i + 0.5) / n)
    th = i * _GOLDEN
    return np.stack([r * np.cos(th), r * np.sin(th)], axis=-1)


def companion_score(
    drone_pos: np.ndarray,
    human_pos: np.ndarray,
    heading: np.ndarray,
    people_pos: np.ndarray,
    people_mask: np.ndarray,
    companion_angle_rad: float,
    params: MetricParams = MetricParams(),
    samples: np.ndarray | None = None,
) -> np.ndarray:
    """ρ(t) for every experiment. drone_pos, human_pos (..., 3); heading (...) [rad];
    people_pos (..., P, 3) the *other* people with people_mask (..., P). → (...) in [0, 1].

    The angular test |bearing| ≤ half-angle is done as û · q ≥ cos(half-angle) · |q| (no arctan);
    only people whose personal space can reach the footprint are tested against C."""
    pts = footprint_samples(params.samples, params.drone_radius_m) if samples is None else samples
    qx = drone_pos[..., 0, None] + pts[:, 0]  # (..., M)
    qy = drone_pos[..., 1, None] + pts[:, 1]
    rx = qx - human_pos[..., 0, None]
    ry = qy - human_pos[..., 1, None]
    d2 = rx * rx + ry * ry
    d_h = np.sqrt(d2)
    ang = np.asarray(heading) + companion_angle_rad
    dot = rx * np.cos(ang)[..., None] + ry * np.sin(ang)[..., None]
    z = drone_pos[..., 2]
    band = (z >= params.band_min_m) & (z <= params.band_max_m)
    in_b = (
        (d_h >= params.companion_inner_m)
        & (d_h <= params.companion_outer_m)
        & (dot >= math.cos(params.companion_half_angle_rad) * d_h)
        & band[..., None]
    )
    in_a = d2 <= params.social_radius_m**2
    in_c = d2 < params.personal_radius_m**2
    if people_pos.shape[-2]:
        dx = people_pos[..., 0] - drone_pos[..., 0, None]
        dy = people_pos[..., 1] - drone_pos[..., 1, None]
        reach = (params.personal_radius_m + params.drone_radius_m) ** 2
        near = people_mask & (dx * dx + dy * dy < reach)
        k = int(near.sum(axis=-1).max(initial=0))
        if k:
            j = np.argsort(~near, axis=-1, kind="stable")[..., :k]
            ok = np.take_along_axis(near, j, axis=-1)[..., None, :]
            px = np.take_along_axis(people_pos[..., 0], j, axis=-1)[..., None, :]
            py = np.take_along_axis(people_pos[..., 1], j, axis=-1)[..., None, :]
            ex = qx[..., None] - px
            ey = qy[..., None] - py
            in_c = in_c | ((ex * ex + ey * ey < params.personal_radius_m**2) & ok).any(axis=-1)
    score = (in_b & ~in_c).astype(float) + 0.5 * (in_a & ~in_b & ~in_c)
    return score.mean(axis=-1)


class MetricAccumulator:
    """Running per-experiment figures over a run; :meth:`update` after every world step.

    ``jit``: the compiled pass (:func:`asfm.sim.metric_kernels.metric_update_core`) or the numpy
    path (the reference); default the compiled one where numba is on
    (:data:`asfm.sim.crowd_kernels.ENABLED`)."""

    def __init__(
        self,
        experiments: int,
        fence: tuple,
        companion_angle_rad: float,
        params: MetricParams = MetricParams(),
        jit: bool | None = None,
    ) -> None:
        self.p = params
        self.jit = _kern.ENABLED if jit is None else bool(jit) and _kern.ENABLED
        self.angle = companion_angle_rad
        self.lo = np.asarray(fence[0], dtype=float)
        self.hi = np.asarray(fence[1], dtype=float)
        self.samples = footprint_samples(params.samples, params.drone_radius_m)
        E = experiments
        self.rho_sum = np.zeros(E)
        self.rho_n = 0
        self.min_sep = np.full(E, np.inf)
        self.ps_time = np.zeros(E)
        self.breaches = np.zeros(E, dtype=np.int64)
        self.exits = np.zeros(E, dtype=np.int64)
        self.overflights = np.zeros(E, dtype=np.int64)
        self.contacts = np.zeros(E, dtype=np.int64)
        self.drone_closed = np.zeros(E, dtype=np.int64)
        self._in_contact = np.zeros(E, dtype=bool)
        self._prev: tuple[np.ndarray, np.ndarray] | None = None  # (drone, everyone) of the last update
        self._in_breach = np.zeros(E, dtype=bool)
        self._in_overflight = np.zeros(E, dtype=bool)
        self._outside = np.zeros(E, dtype=bool)
        if self.jit:
            from . import metric_kernels

            self._core = metric_kernels.metric_update_core
            self._prm = metric_kernels.pack_params(params)
            self._prev_drone = np.zeros((E, 3))
            self._prev_every: np.ndarray | None = None
            self._has_prev = False

    def update(
        self,
        t: float,
        dt: float,
        drone_pos: np.ndarray,
        human_pos: np.ndarray,
        heading: np.ndarray,
        people_pos: np.ndarray,
        people_mask: np.ndarray,
    ) -> None:
        p = self.p
        if self.jit:
            self._update_jit(t, dt, drone_pos, human_pos, heading, people_pos, people_mask)
            return
        if t >= p.settle_s - 1e-9:
            self.rho_sum += companion_score(
                drone_pos, human_pos, heading, people_pos, people_mask, self.angle, p, self.samples
            )
            self.rho_n += 1
        everyone = np.concatenate([human_pos[:, None, :], people_pos], axis=1)
        mask = np.concatenate([np.ones((human_pos.shape[0], 1), dtype=bool), people_mask], axis=1)
        off = segment_offset(drone_pos[:, None, :], 0.0, everyone, p.person_height_m)[:, 0]
        r_all = np.where(mask, np.sqrt((off * off).sum(axis=-1)), np.inf)
        j = r_all.argmin(axis=-1)
        rows = np.arange(r_all.shape[0])
        dist = r_all[rows, j]
        self.min_sep = np.minimum(self.min_sep, dist)
        dxy = everyone[..., :2] - drone_pos[:, None, :2]
        d2 = np.where(mask, dxy[..., 0] ** 2 + dxy[..., 1] ** 2, np.inf)
        d2_min = d2.min(axis=-1)
        self.ps_time += dt * (d2_min < p.personal_radius_m**2)
        # An episode starts past a threshold and ends only when back beyond it by the hysteresis,
        # so a drone hovering at the floor (or at a head's edge) is one episode, not one per tick.
        eta, h, z = p.breach_hysteresis_m, p.person_height_m, drone_pos[:, 2]
        over = (z > h) & (d2_min < p.overflight_radius_m**2)
        over_held = (z > h - eta) & (d2_min < (p.overflight_radius_m + eta) ** 2)
        start = over & ~self._in_overflight
        self.overflights += start
        self._in_overflight = (self._in_overflight | start) & over_held
        start = ((dist < p.separation_floor_m) | over) & ~self._in_breach
        self.breaches += start
        if start.any() and self._prev is not None and dt > 0:
            # Who closed the gap, at the breach's first tick (module docstring).
            n_hat = off[rows, j] / np.maximum(dist, 1e-9)[:, None]
            v_d = (drone_pos - self._prev[0]) / dt
            v_p = (everyone[rows, j] - self._prev[1][rows, j]) / dt
            self.drone_closed += start & drone_closed_gap(v_d, v_p, n_hat)
        held = (dist < p.separation_floor_m + eta) | self._in_overflight
        self._in_breach = (self._in_breach | start) & held
        start = (dist < p.contact_m) & ~self._in_contact
        self.contacts += start
        self._in_contact = (self._in_contact | start) & (dist < p.contact_m + eta)
        self._prev = (drone_pos.copy(), everyone.copy())
        outside = np.any((drone_pos < self.lo) | (drone_pos > self.hi), axis=-1)
        self.exits += outside & ~self._outside
        self._outside = outside

    def _update_jit(self, t, dt, drone_pos, human_pos, heading, people_pos, people_mask) -> None:
        """:meth:`update` in one compiled pass (its figures to rounding)."""
        do_rho = t >= self.p.settle_s - 1e-9
        E, P = people_mask.shape
        if self._prev_every is None or self._prev_every.shape[1] != P + 1:
            self._prev_every = np.zeros((E, P + 1, 3))
        f64 = np.float64
        self._core(
            do_rho, float(dt), np.ascontiguousarray(drone_pos, f64), np.ascontiguousarray(human_pos, f64),
            np.ascontiguousarray(np.broadcast_to(heading, (E,)), f64), np.ascontiguousarray(people_pos, f64),
            np.ascontiguousarray(people_mask, bool), self.samples, float(self.angle), self._prm,
            self.lo, self.hi, self._prev_drone, self._prev_every, self._has_prev,
            self.rho_sum, self.min_sep, self.ps_time, self.breaches, self.overflights, self.contacts,
            self.drone_closed, self.exits, self._in_breach, self._in_overflight, self._in_contact,
            self._outside)
        self._has_prev = True
        self.rho_n += do_rho

    def results(self) -> dict[str, np.ndarray]:
        """performance (mean ρ after settling; NaN if the run was shorter), min_separation_m,
        personal_space_time_s, floor_breaches, breaches_drone_closed, contacts, geofence_exits,
        overflights — each (E,)."""
        perf = self.rho_sum / self.rho_n if self.rho_n else np.full_like(self.rho_sum, np.nan)
        return {
            "performance": perf,
            "min_separation_m": self.min_sep.copy(),
            "personal_space_time_s": self.ps_time.copy(),
            "floor_breaches": self.breaches.copy(),
            "breaches_drone_closed": self.drone_closed.copy(),
            "contacts": self.contacts.copy(),
            "geofence_exits": self.exits.copy(),
            "overflights": self.overflights.copy(),
        }


class DroneMetricAccumulator:
    """The drone–drone figures of E experiments of F drones each (module docstring);
    :meth:`update` after every world step with the drones' positions (E, F, 3)."""

    def __init__(self, experiments: int, drones: int, params: MetricParams = MetricParams()) -> None:
        self.p = params
        shape = (experiments, drones)
        self.nearest = np.full(shape, np.inf)
        self.separations = np.zeros(shape, dtype=np.int64)
        self.separation_time = np.zeros(shape)
        self.contacts = np.zeros(shape, dtype=np.int64)
        self.downwash = np.zeros(shape, dtype=np.int64)
        self.downwash_time = np.zeros(shape)
        self._in_sep = np.zeros(shape, dtype=bool)
        self._in_contact = np.zeros(shape, dtype=bool)
        self._in_wash = np.zeros(shape, dtype=bool)
        self._other = ~np.eye(drones, dtype=bool)

    def update(self, dt: float, drones_pos: np.ndarray) -> None:
        p, eta = self.p, self.p.breach_hysteresis_m
        off = drones_pos[:, :, None, :] - drones_pos[:, None, :, :]  # (E, F, F, 3): r_i − r_k
        rho2 = off[..., 0] ** 2 + off[..., 1] ** 2
        dist = np.where(self._other, np.sqrt(rho2 + off[..., 2] ** 2), np.inf)
        near = dist.min(axis=-1)
        self.nearest = np.minimum(self.nearest, near)
        under = near < p.drone_separation_m
        self.separation_time += dt * under
        start = under & ~self._in_sep
        self.separations += start
        self._in_sep = (self._in_sep | start) & (near < p.drone_separation_m + eta)
        start = (near < p.drone_contact_m) & ~self._in_contact
        self.contacts += start
        self._in_contact = (self._in_contact | start) & (near < p.drone_contact_m + eta)
        above = -off[..., 2]  # z_k − z_i: how far drone k is above drone i
        r, depth = p.downwash_radius_m, p.downwash_depth_m
        inside = (self._other & (rho2 < r * r) & (above >= 0.0) & (above <= depth)).any(axis=-1)
        held = (self._other & (rho2 < (r + eta) ** 2) & (above >= -eta) & (above <= depth + eta)).any(axis=-1)
        if r <= 0.0 or depth <= 0.0:
            inside = held = np.zeros_like(inside)
        self.downwash_time += dt * inside
        start = inside & ~self._in_wash
        self.downwash += start
        self._in_wash = (self._in_wash | start) & held

    def results(self) -> dict[str, np.ndarray]:
        """nearest_drone_m, drone_separations, drone_separation_time_s, drone_contacts,
        downwash_incursions, downwash_time_s — each (E·F,), row e·F + k for drone k of experiment e."""
        return {
            "nearest_drone_m": self.nearest.ravel().copy(),
            "drone_separations": self.separations.ravel().copy(),
            "drone_separation_time_s": self.separation_time.ravel().copy(),
            "drone_contacts": self.contacts.ravel().copy(),
            "downwash_incursions": self.downwash.ravel().copy(),
            "downwash_time_s": self.downwash_time.ravel().copy(),
        }
