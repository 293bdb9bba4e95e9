"""Artificial-potential-field (APF) baseline [Zhu et al. 2016, as compared in the thesis].

A kinematic potential field: the field is the velocity the drone asks for (m/s),

    v_att(g)  = −ξ (r − g),  saturated to |v_att| ≤ ξ · s_sat          (ξ [1/s], s_sat [m])
    v_rep,j   = η (1/ρ_j − 1/ρ₀) (1/ρ_j²) n̂_j   for ρ_j < ρ₀, else 0   (η [m³/s], ρ₀ [m])
    v         = (1 − w) v_att(g_now) + w v_att(g_pred) + Σ_j v_rep,j

with the same goal as the ASFM (the companion point now, g_now, and at the prediction horizon,
g_pred, weighted by w = ``pred_weight``), the same sensing (ρ_j is the body distance to each
person — vertical segments — and the surface distance to each obstacle, n̂_j pointing away from
it) and the same command shaping as the daemon (low-pass, speed, acceleration and jerk limits,
``asfm.daemon.model.shaping``). The daemon's separation floor and geofence clamp are safety
layers of the daemon, not part of the method, and so is its approach-speed envelope near
people: all three are off by default (``guards=False``) so the evaluation measures what the
method itself does; ``guards=True`` adds them as the daemon's step applies them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from asfm.daemon.controller import (
    ControllerState,
    Scene,
    StepOutput,
    companion_targets,
    people_with_human,
    shape_and_guard,
)
from asfm.daemon.model import forces as fm
from asfm.daemon.model.params import ControllerParams
from asfm.daemon.model.shaping import lowpass
from asfm.schemas.tunables import check, tunable


@dataclass(frozen=True)
class ApfParams:
    """APF gains (module docstring); ρ is floored at rho_min_m so the field stays finite on contact."""

    xi: tunable(float, "attraction gain ξ [1/s]", gt=0, le=100) = 1.5
    saturation_m: tunable(float, "the attraction saturates at this distance [m]", gt=0, le=100) = 2.0
    eta: tunable(float, "repulsion gain η [m³/s]", gt=0, le=100) = 0.3
    rho0_m: tunable(float, "repulsion range ρ0 [m]", gt=0, le=100) = 1.5
    rho_min_m: tunable(float, "floor of the distance ρ in the repulsion [m]", gt=0, le=10) = 0.05
    pred_weight: tunable(float, "weight w of the predicted companion point", ge=0, le=1) = 0.4
    guards: tunable(bool, "fly the daemon's guards over the APF's command") = False

    def __post_init__(self) -> None:
        check(self)


def attraction(pos: np.ndarray, goal: np.ndarray, xi: float, saturation_m: float) -> np.ndarray:
    """v_att = −ξ (r − g), with |v_att| ≤ ξ·s_sat (direction kept). (..., 3) → (..., 3) m/s."""
    e, dist = fm.unit(goal - pos)
    return xi * np.minimum(dist, saturation_m)[..., None] * e


def repulsion(
    rho: np.ndarray, n_hat: np.ndarray, mask: np.ndarray | None, eta: float, rho0: float, rho_min: float
) -> np.ndarray:
    """Σ_j η (1/ρ_j − 1/ρ₀)(1/ρ_j²) n̂_j over ρ_j < ρ₀ (ρ floored at ``rho_min``).
    rho (..., J), n_hat (..., J, 3), mask (..., J) → (..., 3)."""
    r = np.maximum(rho, rho_min)
    mag = np.where(rho < rho0, eta * (1.0 / r - 1.0 / rho0) / (r * r), 0.0)
    if mask is not None:
        mag = np.where(mask, mag, 0.0)
    return np.sum(mag[..., None] * n_hat, axis=-2)


def step(
    scene: Scene,
    state: ControllerState,
    params: ControllerParams,
    apf: ApfParams,
    predictor,
) -> tuple[StepOutput, ControllerState]:
    """One APF tick, the same contract as :func:`asfm.daemon.controller.step` (pure, batched)."""
    dt = params.dt_s
    heading, g_now, pred, g_pred, _ = companion_targets(scene, state.heading, params, predictor)

    r = scene.drone_pos
    a_now = attraction(r, g_now, apf.xi, apf.saturation_m)
    a_pred = attraction(r, g_pred, apf.xi, apf.saturation_m)
    people, people_mask = people_with_human(scene)
    off = fm.segment_offset(r[..., None, :], 0.0, people, params.person_height_m)[..., 0, :, :]
    n_p, rho_p = fm.unit(off)
    v_people = repulsion(rho_p, n_p, people_mask, apf.eta, apf.rho0_m, apf.rho_min_m)
    v_obst = np.zeros_like(r)
    for geom, mask, fn in (
        (scene.cylinders, scene.cylinders_mask, fm.cylinder_offset),
        (scene.boxes, scene.boxes_mask, fm.box_offset),
    ):
        if geom.shape[-2] == 0:
            continue
        rho_o, n_o = fn(r[..., None, :], geom)
        v_obst = v_obst + repulsion(
            rho_o[..., 0, :], n_o[..., 0, :, :], mask, apf.eta, apf.rho0_m, apf.rho_min_m
        )
    total = (1.0 - apf.pred_weight) * a_now + apf.pred_weight * a_pred + v_people + v_obst

    sp = params.shaping
    f_lp = lowpass(state.shaping.force_lp, total, dt, sp.force_tau_s)
    raw = fm.clip_speed(f_lp, sp.max_speed_h_mps, sp.max_speed_v_mps)
    # The daemon's one safety path (the same envelope, give-way, floor and fence as the ASFM's).
    g = shape_and_guard(raw, scene, state.shaping, params, people, n_p, rho_p, people_mask, guards=apf.guards,
                        lead=params.anticipation.lead_gain * state.vehicle.lead)
    to_human = scene.human_pos[..., :2] - r[..., :2]
    out = StepOutput(
        velocity=g.velocity,
        yaw=np.arctan2(to_human[..., 1], to_human[..., 0]),
        raw_velocity=raw,
        f_goal=a_now,
        f_goal_pred=a_pred,
        f_people=v_people,
        f_obstacles=v_obst,
        f_height=np.zeros_like(r),
        f_total=total,
        f_filtered=f_lp,
        prediction=pred,
        companion=g_now,
        companion_pred=g_pred,
        nearest_person_m=g.nearest_person_m,
        approach_limited=g.approach_limited,
        floor_active=g.floor_active,
        fence_clamped=g.fence_clamped,
        fence_outside=g.fence_outside,
    )
    return out, state.after(g, params, force_lp=f_lp, heading=heading)
