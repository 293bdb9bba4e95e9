"""Model parameters: social-force presets (thesis Table 6.1) and the controller's settings.

All dataclasses are frozen; the daemon config (``asfm.daemon.config``) builds them from
TOML, naming any bad key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from .response import ARDUCOPTER_RESPONSE, VehicleResponse


def _frozen_array(values) -> np.ndarray:
    a = np.array(values, dtype=float)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class SocialParams:
    """One social-force parameter set (thesis Table 6.1).

    k [1/s] relaxation of the goal force; A [m/s²] interaction strength; B [m] interaction
    range; d [m] body-contact distance; lam [-] anisotropy λ (1 = isotropic).
    """

    k: float
    A: float
    B: float
    d: float
    lam: float


# Thesis Table 6.1 (k, A, B, d, λ).
PER_PER_ZANLUNGO = SocialParams(k=4.9, A=10.0, B=0.34, d=0.16, lam=1.0)
PER_PER_LUBER = SocialParams(k=2.0, A=1.25, B=0.1, d=0.2, lam=0.5)
ROBOT_PERSON_FERRER = SocialParams(k=2.3, A=2.66, B=0.79, d=0.4, lam=0.59)
DRONE_PERSON = SocialParams(k=5.0, A=2.75, B=0.565, d=0.295, lam=0.55)

PRESETS: dict[str, SocialParams] = {
    "per_per_zanlungo": PER_PER_ZANLUNGO,
    "per_per_luber": PER_PER_LUBER,
    "robot_person_ferrer": ROBOT_PERSON_FERRER,
    "drone_person": DRONE_PERSON,
}


@dataclass(frozen=True)
class ForceWeights:
    """The ASFM's force weights and height gains.

    The drone's total force F = α·f_goal(predicted companion point) + β·f_goal(current one)
    + γ·Σ_j f_j(people) + δ·Σ_o f_o(obstacles) + f_h, with the height compensation
    f_h = −k_h·(z − z_ref) − c_h·v_z. α, β, γ, δ [-]; k_h [1/s²]; c_h [1/s]; all ≥ 0.
    """

    alpha: float
    beta: float
    gamma: float
    delta: float
    k_h: float
    c_h: float


# Named weight sets. "shipped" is the daemon's default and what the sweep flies unless told
# otherwise; the others stay flyable by name ([model] weights = "…", asfm sweep --weights).
# How "shipped" was chosen, and every set's figures: bench/RESULTS.md, "The weights the daemon flies".
SHIPPED_WEIGHTS = ForceWeights(alpha=0.4, beta=0.6, gamma=2.0, delta=1.0, k_h=2.0, c_h=1.0)
WEIGHT_SETS: dict[str, ForceWeights] = {
    "shipped": SHIPPED_WEIGHTS,
    # The random search of the former sweep (24 candidates x 48 experiments x 30 s, ideal vehicle).
    "random_search_30s": ForceWeights(alpha=0.1994, beta=0.5923, gamma=0.333, delta=0.4745,
                                      k_h=2.017, c_h=1.594),
}


@dataclass(frozen=True)
class ObstacleParams:
    """Obstacle repulsion f_o = A·exp((d − r_o)/B)·n̂_o. Project defaults (the thesis gives none
    for the drone): A [m/s²], B [m], d [m] clearance at which the force equals A."""

    A: float = 4.0
    B: float = 0.4
    d: float = 0.3


@dataclass(frozen=True)
class CompanionParams:
    """Where the drone flies relative to the human (companion point).

    distance_m d_c, angle_rad φ_c (positive = the human's left), height_m h_c above the floor,
    heading_deadband_mps: below this walking speed the human's heading is held;
    heading_rate_max_radps: the companion point's heading turns at most this fast (inf: no limit).
    """

    distance_m: float = 1.2
    angle_rad: float = math.pi / 2
    height_m: float = 1.8
    heading_deadband_mps: float = 0.2
    heading_rate_max_radps: float = 1.0


@dataclass(frozen=True)
class HeightParams:
    """Height compensation f_h = −k_h (z − z_ref) − c_h v_z; z_ref is the companion height."""

    k_h: float = SHIPPED_WEIGHTS.k_h  # 1/s²
    c_h: float = SHIPPED_WEIGHTS.c_h  # 1/s


@dataclass(frozen=True)
class ShapingParams:
    """Command shaping: force low-pass and velocity-command limits (inf disables a limit)."""

    force_tau_s: float = 0.08
    max_speed_h_mps: float = 2.5
    max_speed_v_mps: float = 1.0
    max_accel_mps2: float = 3.0
    max_jerk_mps3: float = 20.0


@dataclass(frozen=True)
class GuardParams:
    """Pure safety guards applied inside the controller step.

    separation_floor_m: hard floor on the drone–person body distance. Within
    separation_floor_m + floor_reaction_m the command is straight away from the nearest person at
    escape_speed_mps: the guard acts a reaction distance early, because a vehicle with ~0.25 s of
    lag meeting a walker at 1.3 m/s closes ~0.3 m before its escape takes hold. Before the floor, the speed of
    approach towards each person is limited to the braking curve
    √(2·approach_brake_mps2·max(0, r − floor − approach_buffer_m)), so the drone can stop (the
    buffer covers the vehicle's lag) and goes round people instead of through them.
    With escape_from_all the escape leaves everyone inside the floor's reach, each weighted by
    how deep they are in (straight away from the nearest when they are alone there); without it,
    straight away from the nearest whoever else is close.
    Give way: the closing speed the envelope removes near a pedestrian is added back sideways,
    times give_way_gain, on the side the drone already passes them (its tangential speed
    relative to them at least give_way_min_tangential_mps), else on the side away from the
    accompanied human; 0 turns it off. Without it a walker heading straight at the drone
    herds it back along their line (the promenade demo, seed 11: 6 s more than 2 m from the
    companion point; 0 s with it).
    Geofence: an axis-aligned box [fence_min, fence_max] (ENU m); the outward velocity
    component is limited to the braking curve sqrt(2·fence_brake_mps2·(distance to wall −
    fence_margin_m)); outside the box the command returns inward at return_speed_mps.
    """

    separation_floor_m: float = 0.5
    floor_reaction_m: float = 0.3
    escape_speed_mps: float = 1.5
    approach_brake_mps2: float = 1.5
    approach_buffer_m: float = 0.2
    escape_from_all: bool = True
    give_way_gain: float = 1.0
    give_way_min_tangential_mps: float = 0.1
    fence_min: tuple[float, float, float] = (-50.0, -50.0, 0.3)
    fence_max: tuple[float, float, float] = (50.0, 50.0, 4.0)
    fence_margin_m: float = 0.3
    fence_brake_mps2: float = 2.0
    return_speed_mps: float = 0.5

    @cached_property
    def fence_min_array(self) -> np.ndarray:
        """``fence_min`` as a read-only array (built once, not every tick)."""
        return _frozen_array(self.fence_min)

    @cached_property
    def fence_max_array(self) -> np.ndarray:
        """``fence_max`` as a read-only array (built once, not every tick)."""
        return _frozen_array(self.fence_max)


@dataclass(frozen=True)
class AnticipationParams:
    """The controller's model of its own vehicle (Smith predictor).

    ``response`` is how the vehicle's velocity follows the command
    (:mod:`asfm.daemon.model.response`; a preset ``"ardupilot"`` / ``"px4"`` in the config).
    The step feeds each command it sends through that model and keeps the lead
    ℓ = ∫ (v_cmd − v̂) dt [m] — how far an ideal vehicle that flew every command at once would be
    ahead of the lagging one — and computes the goal and height forces at r + lead_gain·ℓ, where
    the drone is going to be, towards the companion points forecast ``lead_s`` = lead_gain ·
    (delay_s + tau_s) ahead, where they will be then. lead_gain [-] in [0, 1]: 0 (the default)
    turns it off; bench/RESULTS.md has what it does in the batched world and in the demo.
    """

    response: VehicleResponse = ARDUCOPTER_RESPONSE
    lead_gain: float = 0.0

    @property
    def lead_s(self) -> float:
        """How far ahead [s] the goals are taken: lead_gain · (delay_s + tau_s)."""
        return self.lead_gain * (self.response.delay_s + self.response.tau_s)


@dataclass(frozen=True)
class ControllerParams:
    """Everything the pure controller step needs besides the scene and the predictor.

    ASFM weights (thesis eq. for the drone's total force): α on the predicted companion
    point, β on the current one, γ on people, δ on obstacles.
    """

    dt_s: float = 0.02
    alpha: float = SHIPPED_WEIGHTS.alpha
    beta: float = SHIPPED_WEIGHTS.beta
    gamma: float = SHIPPED_WEIGHTS.gamma
    delta: float = SHIPPED_WEIGHTS.delta
    drone_person: SocialParams = DRONE_PERSON
    obstacle: ObstacleParams = field(default_factory=ObstacleParams)
    desired_speed_mps: float = 2.5  # v0 of the drone's goal force
    slow_radius_m: float = 1.2  # r_slow: inside it the desired speed falls linearly to 0
    person_height_m: float = 1.8
    prediction_horizon_s: float = 1.2
    prediction_steps: int = 10
    companion: CompanionParams = field(default_factory=CompanionParams)
    height: HeightParams = field(default_factory=HeightParams)
    shaping: ShapingParams = field(default_factory=ShapingParams)
    guards: GuardParams = field(default_factory=GuardParams)
    anticipation: AnticipationParams = field(default_factory=AnticipationParams)
    still_speed_mps: float = 0.05  # below it the anisotropy angle is taken as 0


def with_weights(params: ControllerParams, weights: ForceWeights) -> ControllerParams:
    """``params`` with its force weights and height gains replaced by ``weights``."""
    return replace(params, alpha=weights.alpha, beta=weights.beta, gamma=weights.gamma,
                   delta=weights.delta, height=HeightParams(k_h=weights.k_h, c_h=weights.c_h))


def weights_of(params: ControllerParams) -> ForceWeights:
    """The force weights and height gains ``params`` flies."""
    return ForceWeights(alpha=params.alpha, beta=params.beta, gamma=params.gamma, delta=params.delta,
                        k_h=params.height.k_h, c_h=params.height.c_h)

