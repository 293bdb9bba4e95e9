"""Model parameters: social-force presets (thesis Table 6.1) and the controller's settings.

All dataclasses are frozen. Each field is declared once with its unit, default and range
(:func:`asfm.schemas.tunables.tunable`); the daemon config (``asfm.daemon.config``) decodes them
from TOML against those limits, naming any bad key, and its reference (``docs/config-reference.md``)
and example (``deploy/asfm.toml``) are generated from them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from asfm.schemas.tunables import tunable

from .response import ARDUCOPTER_RESPONSE, VehicleResponse, drag_feedforward

_COORD_M = tunable(float, "[m]", ge=-1.0e4, le=1.0e4)  # finite: a site is at most 20 km across
_XYZ = tuple[_COORD_M, _COORD_M, _COORD_M]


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

    k: tunable(float, "goal-force relaxation k [1/s]", ge=0, le=100)
    A: tunable(float, "interaction strength A [m/s²]", ge=0, le=1000)
    B: tunable(float, "interaction range B [m]", gt=0, le=100)
    d: tunable(float, "body-contact distance d [m]", ge=0, le=100)
    lam: tunable(float, "anisotropy λ (1 = isotropic)", ge=0, le=1)


# Thesis Table 6.1 (k, A, B, d, λ).
PER_PER_ZANLUNGO = SocialParams(k=4.9, A=10.0, B=0.34, d=0.16, lam=1.0)
PER_PER_LUBER = SocialParams(k=2.0, A=1.25, B=0.1, d=0.2, lam=0.5)
ROBOT_PERSON_FERRER = SocialParams(k=2.3, A=2.66, B=0.79, d=0.4, lam=0.59)
DRONE_PERSON = SocialParams(k=5.0, A=2.75, B=0.565, d=0.295, lam=0.55)

# The drone–drone set: no thesis row and nothing learned (no recorded flights of two drones yet);
# a project choice from the vehicle's size and the separation guard, SocialParams' docstring units:
# - d = 0.5 m: the centre distance at which two 0.5 m (tip to tip) quadrotors touch, 2 × 0.25 m;
# - B = 0.5 m: the force falls by e over one more such distance, so it reaches past the 1.0 m
#   separation (GuardParams.drone_separation_m) but hardly to 2 m (A·e^(−3) = 0.2 m/s²);
# - A = 4 m/s²: at the 1.0 m separation the force is A·e^((d − 1.0)/B) = 4/e = 1.47 m/s², what a
#   person 1.0 m away pushes with (γ · drone_person there: 2 · 2.75 · e^((0.295 − 1.0)/0.565)
#   = 1.58 m/s², head-on): another drone is kept off as a pedestrian is, the hard separation
#   guard (asfm.daemon.model.guards.drone_*) doing the rest;
# - λ = 1, isotropic: each drone sees every other from the mocap whatever its heading, and the
#   pair's forces are then equal and opposite (f_ik = −f_ki), each taking half of the avoidance;
# - k = 0: the set has no goal force (the drone's goal force is drone_person's k).
DRONE_DRONE = SocialParams(k=0.0, A=4.0, B=0.5, d=0.5, lam=1.0)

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

    A: tunable(float, "obstacle repulsion strength A [m/s²]", ge=0, le=1000) = 4.0
    B: tunable(float, "obstacle repulsion range B [m]", gt=0, le=100) = 0.4
    d: tunable(float, "clearance at which the obstacle force equals A [m]", ge=-10, le=10) = 0.3


@dataclass(frozen=True)
class CompanionParams:
    """Where the drone flies relative to the human (companion point).

    distance_m d_c, angle_rad φ_c (positive = the human's left), height_m h_c above the floor,
    heading_deadband_mps: below this walking speed the human's heading is held;
    heading_rate_max_radps: the companion point's heading turns at most this fast (inf: no limit);
    around_radius_m: the way to the point goes round the human at this radius
    (:func:`asfm.daemon.model.companion.around_person`; 0: straight), about the human's position
    extrapolated around_lookahead_s at their velocity.
    """

    distance_m: tunable(float, "companion distance d_c from the human [m]", ge=0, le=100) = 1.2
    angle_rad: tunable(float, "companion angle φ_c from the human's heading, + = the human's left [rad]",
                       ge=-math.pi, le=math.pi) = math.pi / 2
    height_m: tunable(float, "companion height h_c above the floor [m]", ge=0, le=100) = 1.8
    heading_deadband_mps: tunable(float, "below this walking speed the human's heading is held [m/s]",
                                  ge=0, le=10) = 0.2
    heading_rate_max_radps: tunable(float, "the companion point swings round the human at most this fast "
                                    "(inf: no limit) [rad/s]", ge=0) = 1.0
    around_radius_m: tunable(float, "the way to the companion point goes round a circle of this radius "
                             "about the human, not through them (0: straight) [m]", ge=0, le=100) = 0.9
    around_lookahead_s: tunable(float, "the way round the human goes round where they will be this far "
                                "ahead at their velocity [s]", ge=0, le=10) = 0.8


@dataclass(frozen=True)
class HeightParams:
    """Height compensation f_h = −k_h (z − z_ref) − c_h v_z; z_ref is the companion height."""

    k_h: tunable(float, "height stiffness k_h [1/s²]", ge=0, le=100) = SHIPPED_WEIGHTS.k_h
    c_h: tunable(float, "height damping c_h [1/s]", ge=0, le=100) = SHIPPED_WEIGHTS.c_h


@dataclass(frozen=True)
class ShapingParams:
    """Command shaping: force low-pass and velocity-command limits (inf disables a limit).

    The low-pass f_lp ← f_lp + (1 − e^(−dt/τ))(f − f_lp) delays the goal loop by about τ, a
    phase lag of τ·ω_n at its natural frequency (:class:`ControllerParams`): it has to stay well
    below 1/ω_n or the drone rings round the companion point when the human stops. The jerk
    limit, not the filter, is what keeps the command smooth."""

    force_tau_s: tunable(float, "low-pass time constant of the force (0: none) [s]", ge=0, le=10) = 0.04
    max_speed_h_mps: tunable(float, "horizontal speed limit of the command (inf: none) [m/s]", gt=0) = 2.5
    max_speed_v_mps: tunable(float, "vertical speed limit of the command (inf: none) [m/s]", gt=0) = 1.0
    max_accel_mps2: tunable(float, "acceleration limit of the command (inf: none) [m/s²]", gt=0) = 3.0
    max_jerk_mps3: tunable(float, "jerk limit of the command (inf: none) [m/s³]", gt=0) = 20.0


@dataclass(frozen=True)
class GuardParams:
    """Pure safety guards applied inside the controller step.

    separation_floor_m: hard floor on the drone–person body distance. Within
    separation_floor_m + floor_reaction_m the command is straight away from the nearest person at
    escape_speed_mps, or as fast as anyone there walks the same way (a walker who keeps coming
    would catch a slower escape): the guard acts a reaction distance early, because a vehicle
    with ~0.25 s of lag meeting a walker at 1.3 m/s closes ~0.3 m before its escape takes hold.
    Before the floor,
    the speed of approach towards each person is limited to the braking curve
    √(2·approach_brake_mps2·max(0, r − floor − approach_buffer_m)) (with approach_reaction_s, the
    stopping speed after that reaction time; towards the accompanied human after the larger of it
    and approach_reaction_human_s), so the drone can stop (the buffer covers the vehicle's lag)
    and goes round people instead of through them. The envelope shapes the shaper's target, and
    the shaper's acceleration and jerk limits then let the command sent lag it: a person who
    steps into the way, or a drone turning towards them at speed, gets a command closing faster
    than the curve for the 0.2–0.4 s the shaper takes to slow down, on top of the vehicle's own
    lag. So the same envelope acts again on the shaped command, at the vehicle's braking
    approach_hard_brake_mps2 (above a_b: it only catches what the shaper cannot follow), its cut
    given back sideways as the first one's, and the shaper carries on from the cut command
    (0: off; bench/RESULTS.md, "The approach envelope on the command sent"). The closing speed
    is relative to the person;
    of a person's speed away from the drone only the share approach_receding_credit counts (1:
    all, the person keeps walking; 0: none, they may stop at once): safety bought with ρ
    (bench/RESULTS.md, "The contacts with the drone's own human").
    With escape_from_all the escape leaves everyone inside the floor's reach, each weighted by
    how deep they are in (straight away from the nearest when they are alone there); without it,
    straight away from the nearest whoever else is close.
    Give way: the closing speed the envelope removes near a pedestrian is added back sideways,
    times give_way_gain, on the side the drone already passes them (its tangential speed
    relative to them at least give_way_min_tangential_mps), else on the side away from the
    accompanied human; 0 turns it off. Without it a walker heading straight at the drone
    herds it back along their line (the promenade demo, seed 11: 6 s more than 2 m from the
    companion point; 0 s with it).
    Slower past strangers: within stranger_radius_m of a pedestrian's body the target's
    horizontal speed is at most stranger_speed_mps, the cap rising linearly to max_speed_h_mps at
    twice the radius; the accompanied human does not count (``guards.stranger_speed_cap``).
    Other drones (``asfm.daemon.model.guards.drone_limit``, ``drone_escape``): each pair
    constraint is shared, each drone taking half of the correction (all of it against a drone
    that does not share). A pair on a collision course may close at most at the stopping speed
    of both braking at drone_brake_mps2 (2·a together) after drone_reaction_s, over the room
    left before drone_separation_m + drone_buffer_m (the envelope, which gives the cut closing
    speed back sideways times drone_give_way_gain, each drone to its right of the line to the
    other) and before drone_separation_m itself (the hard limit after the shaper); inside
    drone_separation_m the drone escapes straight away at escape_speed_mps. Downwash: no drone
    inside the vertical cylinder of radius downwash_radius_m reaching downwash_depth_m below
    another drone (so neither is in the other's wash): the same braking towards its surface, and
    from inside the drone leaves sideways, never climbing into the other.
    Defaults, for a quadrotor of 0.25–0.5 m tip to tip (R = 0.25 m tip radius at the upper end):
    drone_separation_m = 1.0 m, two such spans between centres; downwash_radius_m = 2R = 0.5 m,
    the wash below a vehicle being a column about as wide as the vehicle (radius R) and the
    other's rotors reaching R from its centre (the column's widening further down is not
    modelled: raise the radius for it); downwash_depth_m = 3 m, the wash staying strong several
    metres down, and 3 m spans a capture volume's height (the default fence tops at 4 m), so
    indoors no drone flies over another; drone_reaction_s = 1.2 s, how long a vehicle of either
    response preset keeps its speed once told to brake: dead time + velocity time constant +
    turning its acceleration round at its jerk limit, a_max/j_max (ArduCopter 0.15 + 0.5 +
    2.5/5 = 1.15 s, PX4 0.2 + 0.56 + 3/8 = 1.13 s), rounded up; drone_buffer_m = 0.3 m for what
    the lag overshoots beyond that: braking alone (no sidestep) head-on at 2 m/s each, the
    pair keeps 1.12 m (ArduCopter) and 1.27 m (PX4) in the batched model
    (tests/test_drone_drone.py).
    Geofence: an axis-aligned box [fence_min, fence_max] (ENU m); the outward velocity
    component is limited to the stopping speed of fence_brake_mps2 over (distance to wall −
    fence_margin_m) after the vehicle's reaction time (asfm.daemon.controller.fence_reaction_s);
    outside the box the command returns inward at return_speed_mps.
    """

    separation_floor_m: tunable(float, "hard floor on the drone–person body distance [m]", ge=0, le=10) = 0.5
    floor_reaction_m: tunable(float, "the floor's escape starts this far before it [m]", ge=0, le=10) = 0.3
    escape_speed_mps: tunable(float, "speed of the floor's escape (at least that of people following "
                              "it) [m/s]", ge=0, le=20) = 0.8
    floor_band_keeps_course: tunable(bool, "between the floor and its reach the command fades into the "
                                     "escape as it gets deeper, keeping part of its way past the person "
                                     "(false: the whole escape from the reach on)") = True
    approach_brake_mps2: tunable(float, "approach speed towards a person ≤ √(2·a·(r − floor − buffer)) "
                                 "[m/s²]", ge=0, le=100) = 0.8
    approach_buffer_m: tunable(float, "distance the approach braking keeps for the vehicle's lag [m]",
                               ge=0, le=10) = 0.2
    approach_reaction_s: tunable(float, "the approach braking allows for this long at full speed "
                                 "before the vehicle brakes (0: none) [s]", ge=0, le=5) = 0.0
    approach_reaction_human_s: tunable(float, "the approach braking towards the accompanied human allows "
                                       "for this long (the larger of the two) [s]", ge=0, le=5) = 0.65
    approach_hard_brake_mps2: tunable(float, "the command sent, after the shaper, closes on a person at most "
                                      "at the envelope's stopping speed at this braking (0: off) [m/s²]",
                                      ge=0, le=100) = 1.2
    stranger_speed_mps: tunable(float, "within stranger_radius_m of a pedestrian's body (not the "
                                "accompanied human's) the target flies at most this fast horizontally, "
                                "the cap rising linearly to the shaper's max_speed_h_mps at twice the "
                                "radius (0: off) [m/s]", ge=0, le=20) = 1.2
    stranger_radius_m: tunable(float, "how near a pedestrian's body stranger_speed_mps holds [m]",
                               gt=0, le=20) = 1.5
    approach_receding_credit: tunable(float, "share of a person's speed away from the drone the approach "
                                      "braking counts as room (1: all; 0: none, a walker may stop at "
                                      "once) [-]", ge=0, le=1) = 1.0
    escape_from_all: tunable(bool, "the escape leaves everyone inside the floor's reach (false: the "
                             "nearest only)") = True
    give_way_gain: tunable(float, "the cut closing speed, added back sideways (0: brake only)",
                           ge=0, le=10) = 1.0
    give_way_min_tangential_mps: tunable(float, "pass on the side already passing at this tangential "
                                         "speed, else away from the human [m/s]", ge=0, le=10) = 0.1
    drone_separation_m: tunable(float, "hard floor on the distance between two drones' centres [m]",
                                ge=0, le=10) = 1.0
    drone_buffer_m: tunable(float, "distance the drone–drone braking keeps before that floor [m]",
                            ge=0, le=10) = 0.3
    drone_brake_mps2: tunable(float, "each drone's braking in the pair's stopping curve (both brake: "
                              "the pair at twice this) [m/s²]", ge=0, le=100) = 1.0
    drone_reaction_s: tunable(float, "the drone–drone braking allows for this long at full closing speed "
                              "before the vehicles brake [s]", ge=0, le=5) = 1.2
    drone_course_margin_s: tunable(float, "a pair closing faster than its stopping curve counts as on a "
                                   "collision course unless its path misses by that excess speed times "
                                   "this more (0: the bare miss) [s]", ge=0, le=5) = 0.5
    drone_give_way_gain: tunable(float, "the cut drone–drone closing speed, added back sideways, each "
                                 "to its right of the other (0: brake only)", ge=0, le=10) = 1.0
    downwash_radius_m: tunable(float, "radius of the downwash cylinder below another drone: no drone "
                               "inside; 2 × the vehicle's tip radius (0: off) [m]", ge=0, le=10) = 0.5
    downwash_depth_m: tunable(float, "how far below another drone its downwash cylinder reaches "
                              "(0: off) [m]", ge=0, le=100) = 3.0
    fence_min: tunable(_XYZ, "geofence box, lower corner (ENU): set it to the capture volume [m]") = \
        (-50.0, -50.0, 0.3)
    fence_max: tunable(_XYZ, "geofence box, upper corner (ENU) [m]") = (50.0, 50.0, 4.0)
    fence_margin_m: tunable(float, "the fence brakes to a stop this far inside its walls [m]",
                            ge=0, le=10) = 0.3
    fence_brake_mps2: tunable(float, "deceleration of the fence's braking curve [m/s²]", ge=0, le=100) = 2.0
    return_speed_mps: tunable(float, "speed back inside when outside the fence [m/s]", ge=0, le=10) = 0.5

    @property
    def floor_reach_m(self) -> float:
        """Where the floor acts [m]: separation_floor_m + floor_reaction_m."""
        return self.separation_floor_m + self.floor_reaction_m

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
    (delay_s + tau_s) ahead, where they will be then. lead_gain [-] in [0, 1]: 1 (the default)
    anticipates the whole lag, 0 turns it off; bench/RESULTS.md has what it does in the batched
    world and in the demo.
    """

    response: tunable(VehicleResponse, "how the vehicle's velocity follows the command: a table, or "
                      "a preset name (ardupilot, px4)") = ARDUCOPTER_RESPONSE
    lead_gain: tunable(float, "share of the vehicle's lag the goals anticipate (0: off)", ge=0, le=1) = 1.0
    drag_feedforward_gain: tunable(float, "share of the response's drag sent as acceleration "
                                   "feed-forward with each command (0: none)", ge=0, le=1.5) = 1.0
    integral_compensation_gain: tunable(float, "share of the modelled velocity-loop integral "
                                        "taken back out of the feed-forward (0: none)", ge=0, le=1) = 1.0

    @property
    def lead_s(self) -> float:
        """How far ahead [s] the goals are taken: lead_gain · (delay_s + τ), τ the velocity lag
        1 / (1/tau_s + drag_feedforward_gain · k_d): the drag fed forward quickens the loop, as
        a_t = K_v e + g k_d v_cmd − k_d v = (K_v + g k_d) e at g = 1."""
        r = self.response
        tau = 1.0 / (1.0 / r.tau_s + self.drag_feedforward_gain * r.drag_h_per_s)
        return self.lead_gain * (r.delay_s + tau)

    def accel_ff(self, v_cmd: np.ndarray, integral: np.ndarray | None = None) -> np.ndarray | None:
        """The acceleration [m/s²] sent with the command v_cmd (..., 3):
        g_d · k_d · v_cmd − g_i · K_i · I horizontally (:func:`~.response.drag_feedforward`),
        g_d = drag_feedforward_gain, g_i = integral_compensation_gain, I (..., 2) [m] the model's
        velocity-loop integral: what is left of it after a transient the autopilot would fly
        off with its slow integral mode; None with no modelled drag (the ArduCopter preset) or
        a drag gain of 0."""
        a = drag_feedforward(v_cmd, self.response, self.drag_feedforward_gain)
        k_i = self.integral_compensation_gain * self.response.integral_h_per_s2
        if a is not None and integral is not None and k_i > 0.0:
            a[..., :2] -= k_i * integral
        return a


@dataclass(frozen=True)
class ControllerParams:
    """Everything the pure controller step needs besides the scene and the predictor.

    ASFM weights (thesis eq. for the drone's total force): α on the predicted companion
    point, β on the current one, γ on people, δ on obstacles; ε on the other drones
    (``drone_drone``, :data:`DRONE_DRONE`), a term that is absent without them.

    The goal force k (v0·min(1, |g − r|/r_slow)·ê − v) is, inside r_slow, a position loop of
    gain v0/r_slow [1/s] under a velocity loop of rate k [1/s]: following a walker at u it
    trails by u·r_slow/v0 less what the predicted goal makes up, and with an ideal vehicle its
    damping ratio is ζ = ½·√(k·r_slow/v0) (0.39 at k 5, r_slow 0.3 m, v0 2.5 m/s), so the
    force low-pass (``shaping.force_tau_s``) has to stay short against 1/ω_n = √(r_slow/(k·v0))
    (0.15 s). bench/RESULTS.md has the promenade and the sweep for r_slow.
    """

    dt_s: tunable(float, "the step's period; the daemon sets it to 1/control.rate_hz [s]", gt=0, le=1) = 0.02
    alpha: tunable(float, "weight α of the predicted companion point", ge=0, le=100) = SHIPPED_WEIGHTS.alpha
    beta: tunable(float, "weight β of the current companion point", ge=0, le=100) = SHIPPED_WEIGHTS.beta
    gamma: tunable(float, "weight γ of the people force", ge=0, le=100) = SHIPPED_WEIGHTS.gamma
    delta: tunable(float, "weight δ of the obstacle force", ge=0, le=100) = SHIPPED_WEIGHTS.delta
    drone_person: tunable(SocialParams, "how the drone reacts to people (Table 6.1): a table, or a preset "
                          "name (drone_person, robot_person_ferrer, per_per_zanlungo, per_per_luber)") = \
        DRONE_PERSON
    epsilon: tunable(float, "weight ε of the other drones' force", ge=0, le=100) = 1.0
    drone_drone: tunable(SocialParams, "how the drone reacts to other drones (not in Table 6.1: "
                         "params.DRONE_DRONE; k unused)") = DRONE_DRONE
    obstacle: tunable(ObstacleParams, "the obstacles' repulsion") = field(default_factory=ObstacleParams)
    desired_speed_mps: tunable(float, "desired speed v0 of the drone's goal force [m/s]", ge=0, le=20) = 2.5
    slow_radius_m: tunable(float, "inside r_slow of a goal the desired speed falls linearly to 0 [m]",
                           ge=0, le=100) = 0.3
    person_height_m: tunable(float, "height of a person's body segment h_p [m]", ge=0, le=5) = 1.8
    prediction_horizon_s: tunable(float, "how far ahead the human's path is predicted [s]",
                                  ge=0, le=10) = 1.2
    prediction_steps: tunable(int, "steps of the predicted path", ge=1, le=1000) = 10
    companion: tunable(CompanionParams, "where the drone flies relative to the human") = \
        field(default_factory=CompanionParams)
    height: tunable(HeightParams, "height compensation f_h = −k_h (z − z_ref) − c_h v_z") = \
        field(default_factory=HeightParams)
    shaping: tunable(ShapingParams, "command shaping: low-pass and limits") = \
        field(default_factory=ShapingParams)
    guards: tunable(GuardParams, "safety guards: separation floor, approach envelope, give way, other "
                    "drones, downwash, geofence") = \
        field(default_factory=GuardParams)
    anticipation: tunable(AnticipationParams, "the controller's model of its own vehicle") = \
        field(default_factory=AnticipationParams)
    still_speed_mps: tunable(float, "below this speed a person's anisotropy angle is taken as 0 [m/s]",
                             ge=0, le=1) = 0.05


def with_weights(params: ControllerParams, weights: ForceWeights) -> ControllerParams:
    """``params`` with its force weights and height gains replaced by ``weights``."""
    return replace(params, alpha=weights.alpha, beta=weights.beta, gamma=weights.gamma,
                   delta=weights.delta, height=HeightParams(k_h=weights.k_h, c_h=weights.c_h))


def weights_of(params: ControllerParams) -> ForceWeights:
    """The force weights and height gains ``params`` flies."""
    return ForceWeights(alpha=params.alpha, beta=params.beta, gamma=params.gamma, delta=params.delta,
                        k_h=params.height.k_h, c_h=params.height.c_h)

