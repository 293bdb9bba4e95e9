"""The one controller step, shared by the live daemon (E = 1) and the simulator's sweep
(E experiments at once): ``step(scene, state, params, predictor) -> (output, new state)``.

Pure: numpy in, numpy out; no I/O, no clock, no globals. Every array carries the same leading
batch dimensions ``...`` (none for the daemon, ``(E,)`` for the sweep).

One tick, in order (shared/DESIGN.md):
  predictor → companion point now and predicted → ASFM forces + height force (+ the other
  drones' force) → low-pass → :func:`shape_and_guard`: approach envelope near people (giving way
  sideways) → the other drones' shared envelope (separation and downwash, giving way to the
  right) → velocity limits (speed, accel, jerk) → separation floor and the drones' escape → the
  drones' hard limit → geofence clamp.

With no other drone in the scene (``Scene.drones_pos`` None, or no drone present in a row) every
drone term is skipped and that row is computed exactly as the single-drone step, bit for bit.

:func:`shape_and_guard` is the one safety path: the ASFM step, the APF baseline
(``asfm.sim.apf``) and HOLD (:func:`hold_step`, the daemon's zero-velocity command) all go
through it, so a guard changed here changes every one of them.

The velocity v in the force laws is the step's own last command (the model's velocity, as in
the thesis's semi-implicit integration v ← v + F·dt), not the measured one: a velocity-controlled
vehicle tracks that command, and the mocap velocity — noisier and a vehicle lag behind — would
feed the vehicle's own dynamics back into the damping terms.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np

from .model import forces as fm
from .model.companion import around_person, companion_point, update_heading
from .model.drones import drone_force, drone_pairs, drones_present, has_drones
from .model.guards import (
    approach_limit,
    drone_escape,
    drone_limit,
    escape_chase,
    escape_direction,
    geofence_clamp,
    nearest_of,
    no_way_over_heads,
    separation_floor,
    stranger_speed_cap,
)
from .model.params import ControllerParams
from .model.response import ResponseModel, VehicleResponse, model_step
from .model.scene import Scene  # noqa: F401  (re-exported: the step's input)
from .model.shaping import ShapingState, carried_acceleration, limit_velocity, lowpass


class Predictor(Protocol):
    """What the step needs of a path predictor (see ``asfm.daemon.model.predictor``)."""

    dt_s: float

    @property
    def n_history(self) -> int: ...

    def predict(self, history: np.ndarray, steps: int = 10) -> np.ndarray: ...


@dataclass(frozen=True)
class ControllerState:
    """Carried from tick to tick: the shaping state, the held human heading θ_h [rad] and the
    model of the vehicle's response to the commands sent (its lead, :class:`AnticipationParams`)."""

    shaping: ShapingState
    heading: np.ndarray
    vehicle: ResponseModel
    accel_ff: np.ndarray | None = None  # (..., 3) the feed-forward to send with the last command

    @classmethod
    def initial(cls, scene: Scene, params: ControllerParams) -> ControllerState:
        """Start from the drone's measured velocity; heading from the human's velocity (or the
        bearing from the human to the drone minus the companion angle, so the first companion
        point is on the drone's side of a standing human)."""
        rel = scene.drone_pos[..., :2] - scene.human_pos[..., :2]
        side = np.arctan2(rel[..., 1], rel[..., 0]) - params.companion.angle_rad
        heading = update_heading(scene.human_vel[..., :2], side, params.companion.heading_deadband_mps)
        shaping = ShapingState.initial(scene.drone_vel, params.shaping)
        vehicle = ResponseModel.at_rest_with(shaping.vel, params.anticipation.response, params.dt_s)
        return cls(shaping, heading, vehicle)

    def after(self, guarded: Guarded, params: ControllerParams, force_lp: np.ndarray | None = None,
              heading: np.ndarray | None = None) -> ControllerState:
        """The next state once ``guarded.velocity`` is sent: the shaper's, the vehicle model's, and
        the acceleration feed-forward that goes with the command (``accel_ff``: the daemon's
        driver sends it, the simulator's vehicle gets it)."""
        ff = params.anticipation.accel_ff(guarded.velocity, self.vehicle.integral)
        return ControllerState(
            ShapingState(force_lp=self.shaping.force_lp if force_lp is None else force_lp,
                         vel=guarded.shaper_vel, acc=guarded.shaper_acc),
            self.heading if heading is None else heading,
            model_step(self.vehicle, guarded.velocity, params.dt_s, params.anticipation.response, ff),
            ff,
        )


@dataclass(frozen=True)
class StepOutput:
    """Everything one tick decided, for the vehicle, telemetry and the evaluation."""

    velocity: np.ndarray  # (..., 3) the command sent, ENU m/s
    yaw: np.ndarray  # (...) rad, ENU (0 = east, CCW), facing the human
    raw_velocity: np.ndarray  # (..., 3) model velocity before shaping
    f_goal: np.ndarray
    f_goal_pred: np.ndarray
    f_people: np.ndarray
    f_obstacles: np.ndarray
    f_height: np.ndarray
    f_total: np.ndarray
    f_filtered: np.ndarray
    prediction: np.ndarray  # (..., steps, 2) the human's forecast floor positions
    companion: np.ndarray  # (..., 3)
    companion_pred: np.ndarray  # (..., 3)
    nearest_person_m: np.ndarray  # (...) including the accompanied human
    approach_limited: np.ndarray  # (...) bool: the approach envelope or the pace near strangers cut it
    floor_active: np.ndarray  # (...) bool
    fence_clamped: np.ndarray  # (...) bool
    fence_outside: np.ndarray  # (...) bool
    # Other drones (None when the scene has none):
    f_drones: np.ndarray | None = None  # (..., 3) Σ_k f_k, unweighted (the total has ε times it)
    nearest_drone_m: np.ndarray | None = None  # (...) centre distance to the nearest other drone
    drone_limited: np.ndarray | None = None  # (...) bool: a drone pair's envelope or hard limit cut
    drone_escape: np.ndarray | None = None  # (...) bool: inside a separation or a wash: escaping


def people_with_human(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """People seen by the drone: the accompanied human first, then the others."""
    human = scene.human_pos[..., None, :]
    pos = np.concatenate([human, scene.people_pos], axis=-2)
    mask = np.concatenate([np.ones(human.shape[:-1], dtype=bool), scene.people_mask], axis=-1)
    return pos, mask


def _others(people_mask: np.ndarray) -> np.ndarray:
    """True for every person but the accompanied human (index 0 of :func:`people_with_human`)."""
    m = np.ones(people_mask.shape, dtype=bool)
    m[..., 0] = False
    return m


def _forecast_at(now_xy: np.ndarray, pred: np.ndarray, dt_p: float, t_s: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The forecast floor position (..., 2) at ``t_s`` > 0 ahead, linear between the forecast's
    points (now, dt_p, 2·dt_p, …), and the velocity (..., 2) of the segment that ends there."""
    pts = np.concatenate([now_xy[..., None, :], pred], axis=-2)
    q = t_s / dt_p
    q = round(q) if abs(q - round(q)) < 1e-9 else q  # a whole number of steps lands on a point
    i = min(max(math.ceil(q) - 1, 0), pts.shape[-2] - 2)
    w = q - i
    a, b = pts[..., i, :], pts[..., i + 1, :]
    return a + (b - a) * w, (b - a) / dt_p


def companion_targets(
    scene: Scene, held_heading: np.ndarray, params: ControllerParams, predictor: Predictor,
    lead_s: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The goals of one tick, shared by every method flown (ASFM here, the APF baseline in
    ``asfm.sim.apf``): (heading θ_h (...), companion point now (..., 3), forecast (..., S, 2),
    predicted companion point (..., 3), the goal ``lead_s`` ahead (..., 3)).

    The predicted point is the companion point of the forecast human position at
    ``lead_s`` + ``prediction_horizon_s`` (the horizon rounded to whole predictor steps), its
    heading from the forecast's own displacement there; the lead goal is the companion point of
    the forecast at ``lead_s`` (the point now when ``lead_s`` = 0). Every heading turns at most
    ``heading_rate_max_radps`` (the forecast ones relative to now, over their time ahead)."""
    cp = params.companion
    turn = cp.heading_rate_max_radps * params.dt_s
    heading = update_heading(scene.human_vel[..., :2], held_heading, cp.heading_deadband_mps, turn)
    g_now = companion_point(scene.human_pos[..., :2], heading, cp)
    dt_p = float(predictor.dt_s)
    horizon_s = max(int(round(params.prediction_horizon_s / dt_p)), 1) * dt_p
    steps = max(params.prediction_steps, math.ceil((lead_s + horizon_s) / dt_p - 1e-9))
    pred = predictor.predict(scene.human_history, steps)
    now_xy = scene.human_history[..., -1, :]

    def goal_at(t_s: float) -> np.ndarray:
        xy, vel = _forecast_at(now_xy, pred, dt_p, t_s)
        h = update_heading(vel, heading, cp.heading_deadband_mps, cp.heading_rate_max_radps * t_s)
        return companion_point(xy, h, cp)

    g_pred = goal_at(lead_s + horizon_s)
    g_lead = goal_at(lead_s) if lead_s > 0 else g_now
    return heading, g_now, pred, g_pred, g_lead


def step(
    scene: Scene, state: ControllerState, params: ControllerParams, predictor: Predictor
) -> tuple[StepOutput, ControllerState]:
    """One control tick (pure). See the module docstring for the order of operations."""
    dt = params.dt_s
    cp = params.companion

    an = params.anticipation
    heading, g_now, pred, g_pred, g_lead = companion_targets(scene, state.heading, params, predictor,
                                                             an.lead_s)

    # Forces on the drone (unweighted components), thesis ASFM total with height compensation.
    # The goals pull from where the lagging vehicle is going to be, towards where they will be
    # then (AnticipationParams).
    r, v_model = scene.drone_pos, state.shaping.vel
    r_lead = r + an.lead_gain * state.vehicle.lead
    v0, rs, kk = params.desired_speed_mps, params.slow_radius_m, params.drone_person.k
    # The ways to the goals go round the human where they are going to be, not through them.
    r_ar = cp.around_radius_m
    h_xy = scene.human_pos[..., :2] + cp.around_lookahead_s * scene.human_vel[..., :2]
    f_goal = fm.goal_force(r_lead, v_model, around_person(r_lead, g_lead, h_xy, r_ar), kk, v0, rs)
    f_goal_pred = fm.goal_force(r_lead, v_model, around_person(r_lead, g_pred, h_xy, r_ar), kk, v0, rs)
    people, people_mask = people_with_human(scene)
    geometry = fm.pair_geometry(r[..., None, :], 0.0, people, params.person_height_m, v_model[..., None, :])
    f_people = fm.person_force_sum(
        r, v_model, people, params.drone_person, person_height=params.person_height_m,
        mask=people_mask, still_speed=params.still_speed_mps, geometry=geometry,
    )
    f_obst = fm.obstacle_forces(
        r[..., None, :], params.obstacle,
        cylinders=scene.cylinders, cylinders_mask=scene.cylinders_mask,
        boxes=scene.boxes, boxes_mask=scene.boxes_mask,
    )[..., 0, :]
    f_height = fm.height_force(r_lead[..., 2], v_model[..., 2], cp.height_m, params.height.k_h,
                               params.height.c_h)
    f_total = fm.asfm_total(f_goal_pred, f_goal, f_people, f_obst, f_height, params)
    f_drones = None
    if has_drones(scene):  # F += ε Σ_k f_k, only in the rows that have another drone
        f_drones = drone_force(scene, v_model, params)
        some = drones_present(scene).any(axis=-1)
        f_total = np.where(some[..., None], f_total + params.epsilon * f_drones, f_total)

    # Shaping.
    sp = params.shaping
    f_lp = lowpass(state.shaping.force_lp, f_total, dt, sp.force_tau_s)
    raw = fm.clip_speed(v_model + f_lp * dt, sp.max_speed_h_mps, sp.max_speed_v_mps)
    n_people, d_people = geometry[0][..., 0, :, :], geometry[1][..., 0, :]
    g = shape_and_guard(raw, scene, state.shaping, params, people, n_people, d_people, people_mask,
                        lead=an.lead_gain * state.vehicle.lead)

    to_human = scene.human_pos[..., :2] - r[..., :2]
    yaw = np.arctan2(to_human[..., 1], to_human[..., 0])

    out = StepOutput(
        velocity=g.velocity, yaw=yaw, raw_velocity=raw,
        f_goal=f_goal, f_goal_pred=f_goal_pred, f_people=f_people, f_obstacles=f_obst,
        f_height=f_height, f_total=f_total, f_filtered=f_lp,
        prediction=pred, companion=g_now, companion_pred=g_pred, nearest_person_m=g.nearest_person_m,
        approach_limited=g.approach_limited, floor_active=g.floor_active, fence_clamped=g.fence_clamped,
        fence_outside=g.fence_outside, f_drones=f_drones, nearest_drone_m=g.nearest_drone_m,
        drone_limited=g.drone_limited, drone_escape=g.drone_escape,
    )
    return out, state.after(g, params, force_lp=f_lp, heading=heading)


@dataclass(frozen=True)
class Guarded:
    """What :func:`shape_and_guard` decided: the command and the shaper's next (vel, acc)."""

    velocity: np.ndarray  # (..., 3) the command to send, ENU m/s
    shaper_vel: np.ndarray  # (..., 3)
    shaper_acc: np.ndarray  # (..., 3)
    nearest_person_m: np.ndarray  # (...) body distance to the nearest person (incl. the human)
    approach_limited: np.ndarray  # (...) bool
    floor_active: np.ndarray  # (...) bool
    fence_clamped: np.ndarray  # (...) bool
    fence_outside: np.ndarray  # (...) bool
    nearest_drone_m: np.ndarray | None = None  # (...) None: no other drone in the scene
    drone_limited: np.ndarray | None = None  # (...) bool
    drone_escape: np.ndarray | None = None  # (...) bool


def shape_and_guard(
    target: np.ndarray, scene: Scene, shaping: ShapingState, params: ControllerParams,
    people: np.ndarray, n_people: np.ndarray, d_people: np.ndarray, people_mask: np.ndarray, *,
    guards: bool = True, lead: np.ndarray | None = None,
) -> Guarded:
    """The one path from a method's velocity target (..., 3) [m/s] to the command sent.

    approach envelope → the other drones' envelope → speed/accel/jerk limits → the approach
    envelope on the shaped command (``guards.approach_hard_brake_mps2``) → separation floor
    and the drones' escape → the drones' hard limit → geofence clamp
    (``asfm.daemon.model.guards``, ``asfm.daemon.model.shaping``). Other drones are the scene's
    (``Scene.drones_*``, :func:`~asfm.daemon.model.drones.drone_pairs`); each pair correction is
    shared (:func:`~asfm.daemon.model.guards.drone_limit`), and their escape has the person floor's
    priority (:func:`~asfm.daemon.model.guards.drone_escape`). People are the accompanied
    human first, then the others (:func:`people_with_human`: positions ``people`` (..., P, 3) and
    ``people_mask``), with their body geometry n̂ (..., P, 3) and distance r (..., P) from the
    drone; the guards see no way over a head (``guards.no_way_over_heads``).
    ``guards=False`` shapes only (the APF baseline measured as a method on its own). ``lead``
    (..., 3) [m]: how far ahead the vehicle is going to be (:class:`ControllerState`'s model,
    times ``lead_gain``); the geofence brakes from there, and allows for the rest of the
    vehicle's lag and its jerk-limited braking as a reaction time (:func:`fence_reaction_s`).
    """
    sp, gp, r = params.shaping, params.guards, scene.drone_pos
    no = np.zeros(r.shape[:-1], dtype=bool)
    away_xy = r[..., :2] - scene.human_pos[..., :2]
    if guards:  # over a head is as close as beside it (an overflight is a breach)
        n_people, d_people = no_way_over_heads(n_people, d_people, r, people, params.person_height_m,
                                               away_xy)
    dist, away = nearest_of(n_people, d_people, people_mask)
    if not guards:
        v_shaped, a_shaped = limit_velocity(shaping, target, params.dt_s, sp)
        outside = np.any((r < gp.fence_min_array) | (r > gp.fence_max_array), axis=-1)
        return Guarded(v_shaped, v_shaped, a_shaped, dist, no, no, no, outside)
    # The approach envelope shapes the target, so braking near people is smooth too; the hard
    # floor after the shaper stays the last resort.
    people_vel = None
    if scene.people_vel is not None:
        people_vel = np.concatenate([scene.human_vel[..., None, :], scene.people_vel], axis=-2)
    # No stepping round the accompanied human (person 0): the companion goal places the drone.
    others = _others(people_mask)
    target, braking = approach_limit(target, n_people, d_people, people_mask, gp, people_vel, away_xy, others)
    if gp.stranger_speed_mps > 0.0 and d_people.shape[-1] > 1:
        d_stranger = np.where(people_mask & others, d_people, np.inf).min(axis=-1)
        target, capped = stranger_speed_cap(target, d_stranger, gp, sp.max_speed_h_mps)
        braking = braking | capped  # reported as the approach guard (telemetry "approach")
    pairs = drone_pairs(scene, gp) if has_drones(scene) else None
    if pairs is not None:  # the pair envelope shapes the target too: braking for a drone is smooth
        target, drone_env = drone_limit(target, shaping.vel, pairs, gp, hard=False)
    v_shaped, a_shaped = limit_velocity(shaping, target, params.dt_s, sp)
    # The shaper lags its target: the envelope again on what is sent, at the vehicle's braking.
    hard = no
    if gp.approach_hard_brake_mps2 > 0.0:
        v_hard, hard = approach_limit(v_shaped, n_people, d_people, people_mask, gp, people_vel, away_xy,
                                      others, brake_mps2=gp.approach_hard_brake_mps2)
        if hard.any():
            # the shaper carries on from the cut command, not from rest: a restart at rest
            # acceleration rings where a target keeps pressing against someone's envelope
            v_hard = fm.clip_speed(v_hard, sp.max_speed_h_mps, sp.max_speed_v_mps)
            v_shaped = np.where(hard[..., None], v_hard, v_shaped)
            a_shaped = np.where(hard[..., None], carried_acceleration(v_shaped, a_shaped, params.dt_s, sp),
                                a_shaped)
    # Guards: safety beats smoothness.
    away = escape_direction(n_people, d_people, people_mask, dist, away, gp)
    v_cmd, floor_on = separation_floor(v_shaped, dist, away, gp,
                                       escape_chase(people_vel, d_people, people_mask, away, gp,
                                                    sp.max_speed_h_mps))
    floor_override = floor_on
    if gp.floor_band_keeps_course and floor_on.any():
        # in the band the shaper carries on from the command sent (as after the second approach
        # envelope); inside the floor the escape restarts it at rest, as before
        floor_override = floor_on & (dist < gp.separation_floor_m)
        v_cmd = np.where(floor_on[..., None], fm.clip_speed(v_cmd, sp.max_speed_h_mps, sp.max_speed_v_mps),
                         v_cmd)
        band = (floor_on & ~floor_override)[..., None]
        a_shaped = np.where(band, carried_acceleration(v_cmd, a_shaped, params.dt_s, sp), a_shaped)
        v_shaped = np.where(band, v_cmd, v_shaped)
    nearest_drone = drone_limited = escaping = None
    if pairs is not None:
        v_cmd, escaping = drone_escape(v_cmd, pairs, gp, floor_on, away, sp.max_speed_h_mps)
        v_cmd, drone_hard = drone_limit(v_cmd, None, pairs, gp, hard=True)  # on the measured motion
        # a shared correction may ask for more than the speed limits: they hold
        v_cmd = np.where(drone_hard[..., None], fm.clip_speed(v_cmd, sp.max_speed_h_mps, sp.max_speed_v_mps),
                         v_cmd)
        nearest_drone, drone_limited = pairs.nearest(), drone_env | drone_hard
    an = params.anticipation
    v_cmd, fenced, outside = geofence_clamp(r, v_cmd, gp, None if lead is None else r + lead,
                                            fence_reaction_s(an.response, an.lead_gain, gp.fence_brake_mps2))
    overridden = floor_override | fenced | outside
    if pairs is not None:
        overridden = overridden | escaping | drone_hard
    # An override breaks the shaper's continuity: restart it from the command actually sent,
    # at rest acceleration (which keeps its invariant).
    new_vel = np.where(overridden[..., None], fm.clip_speed(v_cmd, sp.max_speed_h_mps, sp.max_speed_v_mps),
                       v_shaped)
    new_acc = np.where(overridden[..., None], 0.0, a_shaped)
    return Guarded(v_cmd, new_vel, new_acc, dist, braking | hard, floor_on, fenced, outside, nearest_drone,
                   drone_limited, escaping)


@functools.lru_cache(maxsize=16)
def fence_reaction_s(r: VehicleResponse, lead_gain: float, a_b: float) -> np.ndarray:
    """How long [s] the vehicle of response ``r`` keeps going towards a wall before it brakes at
    a_b (``guards.fence_brake_mps2``), per axis (3,): the part of its lag the lead does not cover,
    (1 − lead_gain)·(delay_s + tau), plus turning its acceleration round at its jerk limit j from
    the most it may be accelerating outwards, (a_max + a_b)/j — the command only ramps down
    along the braking curve, so the vehicle may still be speeding up towards the wall when it
    starts. Horizontal and vertical from the response's own limits
    (:class:`~asfm.daemon.model.response.VehicleResponse`). A constant of the parameters: cached,
    read-only, so the tick does not rebuild it."""
    lag = (1.0 - lead_gain) * (r.delay_s + np.array([r.tau_s, r.tau_s, r.tau_z_s]))
    a_max = np.array([r.max_accel_h_mps2, r.max_accel_h_mps2, r.max_accel_z_mps2])
    jerk = np.array([r.max_jerk_h_mps3, r.max_jerk_h_mps3, r.max_jerk_z_mps3])
    t = lag + (a_max + a_b) / jerk
    t.flags.writeable = False
    return t


def hold_step(
    scene: Scene, state: ControllerState, params: ControllerParams, target: np.ndarray | None = None,
) -> tuple[Guarded, ControllerState]:
    """HOLD (pure): a zero-velocity target through :func:`shape_and_guard` — the drone brakes
    within the acceleration and jerk limits, and still gives way to walkers and other drones,
    keeps the separation floor, the drones' separation and downwash, and the geofence. The held
    heading and force low-pass carry over. ``target`` (..., 3) [m/s] instead of zero: the guarded
    descent of a landing, (0, 0, −v), through the same guards (the fence's floor stops it)."""
    r = scene.drone_pos
    people, people_mask = people_with_human(scene)
    n_people, d_people = fm.pair_geometry(r[..., None, :], 0.0, people, params.person_height_m,
                                          state.shaping.vel[..., None, :])
    n_people, d_people = n_people[..., 0, :, :], d_people[..., 0, :]
    v_target = np.zeros_like(r) if target is None else np.broadcast_to(target, r.shape).astype(float)
    g = shape_and_guard(v_target, scene, state.shaping, params, people, n_people, d_people,
                        people_mask, lead=params.anticipation.lead_gain * state.vehicle.lead)
    return g, state.after(g, params)


_Out = TypeVar("_Out")


def late_step(
    run: Callable[[ControllerState], tuple[_Out, ControllerState]], state: ControllerState,
    params: ControllerParams, slots: int, held: np.ndarray,
) -> tuple[_Out, ControllerState]:
    """A tick ``slots`` periods (dt_s each) after the last (the slots between were missed: a
    starved process): ``run`` (one :func:`step` or :func:`hold_step` on this tick's scene) once per
    slot, only the last one's command sent, so the shaper's acceleration and jerk limits, the
    force low-pass and the vehicle model keep wall time — a braking started late is not also
    stretched over fewer ticks. In the missed slots the vehicle flew ``held`` (..., 3) [m/s], the
    last command sent, with its feed-forward: the model is fed that, not the commands never sent.
    ``slots`` ≤ 1: ``run`` once."""
    for _ in range(max(slots, 1) - 1):
        _, nxt = run(state)
        vehicle = model_step(state.vehicle, held, params.dt_s, params.anticipation.response, state.accel_ff)
        state = dataclasses.replace(nxt, vehicle=vehicle, accel_ff=state.accel_ff)
    return run(state)


def empty_scene_arrays(batch: tuple[int, ...] = ()) -> dict[str, np.ndarray]:
    """Zero-size people/obstacle arrays with the right trailing shapes (for scenes without them)."""
    return {
        "people_pos": np.zeros(batch + (0, 3)),
        "people_mask": np.zeros(batch + (0,), dtype=bool),
        "cylinders": np.zeros(batch + (0, 4)),
        "cylinders_mask": np.zeros(batch + (0,), dtype=bool),
        "boxes": np.zeros(batch + (0, 6)),
        "boxes_mask": np.zeros(batch + (0,), dtype=bool),
    }
