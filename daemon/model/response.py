"""How a multicopter's velocity follows the velocity it is told (ENU m, s): one pure, batched
model shared by the simulated MAVLink vehicle (E = 1), the sweep's vehicle (E experiments) and
the controller's anticipation of its own vehicle (:mod:`asfm.daemon.controller`).

``v_w(t)``: the wanted velocity (setpoint, or the mode's own), seen by the vehicle's velocity
controller ``delay_s`` late (estimator, attitude loop and motor lag together, as one dead time).
Per step of ``dt``, horizontal (norm-limited) and vertical apart as both autopilots' position
controllers do::

    a_t = clamp(K_v (v_w − v), a_max)          K_v = 1 / tau_s
    a  ← a + clamp(a_t − a, j_max · dt)        (never past the target within one step)
    v  ← v + a · dt

Presets (sources: the autopilots' parameter defaults):

- :data:`ARDUCOPTER_RESPONSE`: AC_PosControl input shaping in GUIDED velocity control,
  PSC_JERK_XY = 5 m/s³, WPNAV_ACCEL = 250 cm/s² (a_max horizontal), PSC_JERK_Z = 5 m/s³,
  PILOT_ACCEL_Z = 250 cm/s²; the shaping gain K_v = j_max / a_max = 2 /s (AC_PosControl's
  kinematic shaping); dead time 0.15 s, calibrated so that the daemon's following error on it
  matches the real ArduCopter 4.7 SITL's (bench/sim_vehicle_calibration.py, RESULTS.md).
- :data:`PX4_RESPONSE`: mc_pos_control in OFFBOARD velocity: MPC_XY_VEL_P_ACC = 1.8 /s,
  MPC_ACC_HOR = 3 m/s², MPC_JERK_MAX = 8 m/s³, MPC_ACC_UP_MAX = 4 m/s², MPC_Z_VEL_P_ACC = 4 /s;
  dead time 0.10 s, calibrated against the same ArduCopter figures (no PX4 SITL reference was
  measured).
- :func:`first_order`: no dead time, no jerk limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from asfm.schemas.tunables import check, tunable


@dataclass(frozen=True, slots=True)
class VehicleResponse:
    """The response's parameters (module docstring); inf disables a limit."""

    delay_s: tunable(float, "dead time from command to the velocity controller [s]", ge=0, le=2) = 0.0
    tau_s: tunable(float, "horizontal velocity time constant 1/K_v [s]", gt=0, le=10) = 0.5
    max_accel_h_mps2: tunable(float, "horizontal acceleration limit [m/s²]", gt=0) = 2.5
    max_jerk_h_mps3: tunable(float, "horizontal jerk limit [m/s³]", gt=0) = 5.0
    tau_z_s: tunable(float, "vertical velocity time constant [s]", gt=0, le=10) = 0.5
    max_accel_z_mps2: tunable(float, "vertical acceleration limit [m/s²]", gt=0) = 2.5
    max_jerk_z_mps3: tunable(float, "vertical jerk limit [m/s³]", gt=0) = 5.0

    def __post_init__(self) -> None:
        check(self)  # a response built in code meets the same limits as one read from a file


ARDUCOPTER_RESPONSE = VehicleResponse(delay_s=0.15, tau_s=0.5, max_accel_h_mps2=2.5, max_jerk_h_mps3=5.0,
                                      tau_z_s=0.5, max_accel_z_mps2=2.5, max_jerk_z_mps3=5.0)
PX4_RESPONSE = VehicleResponse(delay_s=0.10, tau_s=1 / 1.8, max_accel_h_mps2=3.0, max_jerk_h_mps3=8.0,
                               tau_z_s=0.25, max_accel_z_mps2=4.0, max_jerk_z_mps3=8.0)
RESPONSES: dict[str, VehicleResponse] = {"ardupilot": ARDUCOPTER_RESPONSE, "px4": PX4_RESPONSE}


def first_order(tau_s: float, max_accel_mps2: float) -> VehicleResponse:
    """A plain first-order, acceleration-limited response: no dead time, no jerk limit."""
    return VehicleResponse(delay_s=0.0, tau_s=tau_s, max_accel_h_mps2=max_accel_mps2,
                           max_jerk_h_mps3=math.inf, tau_z_s=tau_s, max_accel_z_mps2=max_accel_mps2,
                           max_jerk_z_mps3=math.inf)


def delay_steps(response: VehicleResponse, dt_s: float) -> int:
    """The dead time as a whole number of steps of ``dt_s`` (rounded)."""
    return int(round(response.delay_s / dt_s))


def _clamp_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """v scaled down to |v| ≤ limit along its last axis (inf: unchanged)."""
    if math.isinf(limit):
        return v
    n = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    return v * (limit / np.maximum(n, limit))


def _shape_axis(err: np.ndarray, a_prev: np.ndarray, dt: float, tau: float, a_max: float,
                j_max: float) -> np.ndarray:
    a_t = _clamp_norm(err / tau, a_max)
    a = a_prev + _clamp_norm(a_t - a_prev, j_max * dt)
    # Never overshoot the target within one step.
    e = np.sqrt(np.sum(err * err, axis=-1, keepdims=True))
    na = np.sqrt(np.sum(a * a, axis=-1, keepdims=True))
    past = (na * dt > e) & (np.sum(a * err, axis=-1, keepdims=True) > 0)
    return np.where(past, err / dt, a)


def response_step(vel: np.ndarray, acc: np.ndarray, v_wanted: np.ndarray, dt: float,
                  r: VehicleResponse) -> tuple[np.ndarray, np.ndarray]:
    """One step of the response (module docstring): (v, a) (..., 3) and the (already delayed)
    wanted velocity (..., 3) → the new (v, a)."""
    err = v_wanted - vel
    a = np.empty(np.broadcast(err, acc).shape)
    a[..., :2] = _shape_axis(err[..., :2], acc[..., :2], dt, r.tau_s, r.max_accel_h_mps2, r.max_jerk_h_mps3)
    a[..., 2:] = _shape_axis(err[..., 2:], acc[..., 2:], dt, r.tau_z_s, r.max_accel_z_mps2,
                             r.max_jerk_z_mps3)
    return vel + a * dt, a


@dataclass(frozen=True)
class ResponseModel:
    """A fixed-step model of the vehicle (:func:`model_step`): the wanted velocities not yet
    seen ``pending`` (..., n, 3), oldest first (n = :func:`delay_steps`), the model's velocity
    ``vel`` and acceleration ``acc`` (..., 3), and ``lead`` (..., 3) [m]: how far an ideal
    vehicle that flew every command at once would be ahead of this one,
    lead = ∫ (v_cmd − v) dt (Smith predictor), bounded by (delay_s + tau_s) · max(|v_cmd|, |v|)
    + ``LEAD_SLACK_M`` (horizontal and vertical apart) so a mismatch cannot stay in it."""

    pending: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    lead: np.ndarray

    @classmethod
    def at_rest_with(cls, vel: np.ndarray, response: VehicleResponse, dt_s: float) -> ResponseModel:
        """A vehicle flying steadily at ``vel`` (..., 3) with that velocity also wanted: no lead."""
        v = np.asarray(vel, dtype=float)
        n = delay_steps(response, dt_s)
        pending = np.broadcast_to(v[..., None, :], v.shape[:-1] + (n, 3)).copy()
        return cls(pending=pending, vel=v.copy(), acc=np.zeros_like(v), lead=np.zeros_like(v))


def model_step(m: ResponseModel, v_cmd: np.ndarray, dt: float, r: VehicleResponse) -> ResponseModel:
    """Feed one command (..., 3) through the dead time and the response; advance the lead."""
    if m.pending.shape[-2] > 0:
        seen = m.pending[..., 0, :]
        pending = np.concatenate([m.pending[..., 1:, :], v_cmd[..., None, :]], axis=-2)
    else:
        seen, pending = v_cmd, m.pending
    vel, acc = response_step(m.vel, m.acc, seen, dt, r)
    lead = m.lead + (v_cmd - vel) * dt
    # The lead is the model's alone: whatever the real vehicle did that the model did not (a
    # take-off it flew on its own, a command it ignored) would stay in it for good. Bound it by
    # what a lag of delay + tau can hold at the speeds in play (+ LEAD_SLACK_M), per axis group.
    lim_h = (r.delay_s + r.tau_s) * _speed(v_cmd[..., :2], vel[..., :2]) + LEAD_SLACK_M
    lim_z = (r.delay_s + r.tau_z_s) * _speed(v_cmd[..., 2:], vel[..., 2:]) + LEAD_SLACK_M
    lead = np.concatenate([_clamp_each(lead[..., :2], lim_h), _clamp_each(lead[..., 2:], lim_z)], axis=-1)
    return ResponseModel(pending=pending, vel=vel, acc=acc, lead=lead)


LEAD_SLACK_M = 0.05  # [m] the lead allowed at standstill


def _speed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """max(|a|, |b|) along the last axis, keeping it (..., 1)."""
    na = np.sqrt(np.sum(a * a, axis=-1, keepdims=True))
    return np.maximum(na, np.sqrt(np.sum(b * b, axis=-1, keepdims=True)))


def _clamp_each(v: np.ndarray, limit: np.ndarray) -> np.ndarray:
    n = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    return v * (limit / np.maximum(n, limit))
