"""The simulated vehicle's flight: what velocity it wants in each mode, and how it moves.

:class:`FlightModel`, a mixin of :class:`asfm.sim.vehicle.SimVehicle`, steps the physical state
(ENU position ``_p`` m, velocity ``_v`` m/s, acceleration ``_a`` m/s², yaw ``_yaw`` rad, yaw rate
rad/s) once per tick:

- the wanted velocity and yaw rate of the current mode: hold (a P controller on the hold point,
  ``position_gain_per_s``, ``yaw_gain_per_s``), takeoff climb, land descent, or the guided
  setpoint (velocity and/or position, yaw or yaw rate); PX4's offboard-loss failsafe and
  ArduCopter's GUIDED timeout;
- capped at ``max_speed_mps``, delayed by ``response.delay_s`` on the vehicle's own clock, then
  through :func:`asfm.daemon.model.response.response_step` (the one response model the sweep's
  vehicle and the controller's anticipation use too); position integrated, yaw rate capped;
- a horizontal disturbance in the air (:class:`Disturbance`: what the real autopilots' velocity
  does that the response model does not, as a random acceleration);
- ground contact at the home height, the landed state, auto-disarm after landing, the battery
  draining while armed; roll and pitch from the horizontal acceleration (:meth:`_tilt_enu`).

Mode changes and status texts are :mod:`asfm.sim.vehicle_mavlink`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from asfm.daemon.model.response import ARDUCOPTER_RESPONSE, PX4_RESPONSE, response_step
from asfm.drivers.mavlink import frames
from asfm.schemas.tunables import check, tunable

from .vehicle_mavlink import (
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    SEV_CRITICAL,
    SEV_INFO,
)

GRAVITY = 9.81  # m/s²


@dataclass(frozen=True, slots=True)
class Disturbance:
    """A random horizontal acceleration w on the airborne vehicle, each axis a first-order
    Gauss–Markov process (Ornstein–Uhlenbeck) of standard deviation σ_w and correlation time τ_w::

        w ← φ w + σ_w √(1 − φ²) n,   φ = e^(−dt/τ_w),   n ~ N(0, 1);   v ← v + w dt

    The velocity loop (:func:`~asfm.daemon.model.response.response_step`) sees the velocity it
    causes and rejects it as the real loop does. It stands for what the real vehicles' velocity
    does that the response model does not (unmodelled dynamics, estimator noise): the presets
    below are fitted so that the simulated vehicle's velocity leaves the response model's replay
    of its own setpoints as far as the real SITL vehicle's does (bench/vehicle_residual.py;
    bench/RESULTS.md, "Again with the human turning like a real walker")."""

    accel_sd_mps2: tunable(float, "standard deviation σ_w of each horizontal axis [m/s²]", ge=0, le=10) = 0.0
    tau_s: tunable(float, "correlation time τ_w [s]", gt=0, le=60) = 0.4

    def __post_init__(self) -> None:
        check(self)

    def step(self, w: np.ndarray, dt: float, rng: np.random.Generator) -> np.ndarray:
        """The next w (..., 2) [m/s²] after dt [s]: the update above."""
        phi = math.exp(-dt / self.tau_s)
        return phi * w + self.accel_sd_mps2 * math.sqrt(1.0 - phi * phi) * rng.standard_normal(np.shape(w))


NO_DISTURBANCE = Disturbance(accel_sd_mps2=0.0)
# Fitted with bench/vehicle_residual.py on the real SITL flights: their velocity's rms residual
# 0.17–0.20 m/s on PX4 1.15.2 SIH, 0.08–0.10 m/s on ArduCopter 4.8-dev; the simulated autopilots
# (DEAD_TIMES_S) 0.06 and 0.10 m/s without it. ArduCopter's is there for its following error,
# 4 % easier than the real one's in median without it.
PX4_DISTURBANCE = Disturbance(accel_sd_mps2=0.45, tau_s=0.4)
ARDUCOPTER_DISTURBANCE = Disturbance(accel_sd_mps2=0.14, tau_s=0.15)
DISTURBANCES: dict[str, Disturbance] = {"px4": PX4_DISTURBANCE, "ardupilot": ARDUCOPTER_DISTURBANCE}

# The preset vehicles' own dead time [s]. PX4_RESPONSE's was fitted on what the daemon measures
# (the real flights' setpoints replayed against the velocity its tracker saw), so it holds the
# measurement path too: the mocap feed, Zenoh, the tracker's filter, MEASUREMENT_PATH_S (the
# simulated PX4's own trace, replayed: best fit 0.10 s above its dead time). The simulated PX4
# flies its preset's less that, and through the same path shows the real one's 0.48–0.50 s
# command → velocity delay. The ArduCopter preset was calibrated on the simulated vehicle's
# following error, path included: it is flown as it is.
MEASUREMENT_PATH_S = 0.10
DEAD_TIMES_S: dict[str, float] = {"px4": PX4_RESPONSE.delay_s - MEASUREMENT_PATH_S,
                                  "ardupilot": ARDUCOPTER_RESPONSE.delay_s}


class FlightModel:
    """The motion of :class:`asfm.sim.vehicle.SimVehicle` (a mixin; state in its ``__init__``)."""

    def _tilt_enu(self) -> tuple[float, float]:
        """Roll and pitch (FLU, ENU) that would produce the current horizontal acceleration."""
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        a_fwd = c * self._a[0] + s * self._a[1]
        a_left = -s * self._a[0] + c * self._a[1]
        # Accelerating forward needs nose down (positive FLU pitch); leftward needs left wing down.
        return -math.atan2(a_left, GRAVITY), math.atan2(a_fwd, GRAVITY)

    def _desired(self, now: float) -> tuple[np.ndarray, float]:
        """Desired ENU velocity and yaw rate in the current mode (and ``_ff_enu``, the acceleration
        feed-forward of the setpoint it follows, or None)."""
        self._ff_enu = None
        d = self.dialect
        zero = np.zeros(3)
        hold_v = np.clip(
            self.position_gain_per_s * (self._hold_p - self._p), -self.max_speed_mps, self.max_speed_mps
        )
        hold_yaw_rate = self.yaw_gain_per_s * frames.wrap_angle(self._hold_yaw - self._yaw)
        # PX4 takes no failsafe action while disarmed (failsafe/framework.cpp getSelectedAction):
        # disarmed in OFFBOARD it stays there, and refuses to arm.
        if self.autopilot == "px4" and self._mode == d.guided_mode and self._armed:
            sp = self._setpoint
            if sp is None or now - sp.stamp_s > self.offboard_loss_timeout_s:
                # COM_OF_LOSS_T expired: PX4 fails safe out of OFFBOARD.
                self.counters["offboard_failsafes"] += 1
                self._statustext(SEV_CRITICAL, "Failsafe: offboard signal lost, holding")
                self._set_mode(d.hold_mode, now)
        if not self._armed:
            return zero, 0.0
        if self._takeoff_z is not None:
            dz = self._takeoff_z - self._p[2]
            if abs(dz) < 0.05:
                self._takeoff_target_z = self._takeoff_z
                self._takeoff_z = None
                self._landed_state = LANDED_IN_AIR
                if self.autopilot == "px4":
                    self._set_mode(d.hold_mode, now)  # PX4 loiters after AUTO.TAKEOFF
                self._hold_p = np.array([self._p[0], self._p[1], self._takeoff_target_z])
                return hold_v, hold_yaw_rate
            vz = float(np.clip(3.0 * dz, -self.takeoff_speed_mps, self.takeoff_speed_mps))
            return np.array([hold_v[0], hold_v[1], vz]), hold_yaw_rate
        if self._mode == d.land_mode:
            return np.array([hold_v[0], hold_v[1], -self.land_speed_mps]), hold_yaw_rate
        if self._mode == d.guided_mode:
            return self._follow_setpoint(now, hold_v, hold_yaw_rate)
        return hold_v, hold_yaw_rate

    def _follow_setpoint(
        self, now: float, hold_v: np.ndarray, hold_yaw_rate: float
    ) -> tuple[np.ndarray, float]:
        sp = self._setpoint
        age = math.inf if sp is None else now - sp.stamp_s
        if self.autopilot != "px4":
            if not self._in_air():
                return np.zeros(3), 0.0  # ArduCopter needs NAV_TAKEOFF before it flies in GUIDED
            if sp is None:
                return hold_v, hold_yaw_rate
            if age > self.guided_timeout_s:
                if not self._guided_timed_out:
                    self._guided_timed_out = True
                    self.counters["guided_timeouts"] += 1
                    self._hold_p = self._p.copy()
                    self._hold_yaw = self._yaw
                return hold_v, hold_yaw_rate
        assert sp is not None
        v = np.zeros(3)
        if sp.velocity_ned is not None:
            v = v + frames.ned_to_enu(sp.velocity_ned)
            if sp.accel_ned is not None:  # both autopilots add it to their velocity loop's output
                self._ff_enu = frames.ned_to_enu(sp.accel_ned)
        if sp.position_ned is not None:
            v = v + self.position_gain_per_s * (frames.ned_to_enu(sp.position_ned) - self._p)
        if sp.yaw_ned is not None:
            yaw_rate = self.yaw_gain_per_s * float(
                frames.wrap_angle(frames.yaw_ned_to_enu(sp.yaw_ned) - self._yaw)
            )
        elif sp.yaw_rate_ned is not None:
            yaw_rate = float(frames.yaw_rate_ned_to_enu(sp.yaw_rate_ned))
        else:
            yaw_rate = 0.0
        # Between setpoints the vehicle holds the last one; its hold point follows it.
        self._hold_p = self._p.copy()
        self._hold_yaw = self._yaw
        return v, yaw_rate

    def _delayed(self, now: float, v_des: np.ndarray) -> np.ndarray:
        """The wanted velocity (and feed-forward) as the controller sees it, ``response.delay_s``
        late."""
        delay = self.response.delay_s
        if delay <= 0:
            return v_des
        h = self._v_hist
        h.append((now, v_des))
        while len(h) > 1 and h[1][0] <= now - delay:
            h.popleft()
        # The newest wanted velocity at least delay_s old; none yet (just booted): standing still.
        return h[0][1] if h[0][0] <= now - delay else np.zeros_like(v_des)

    def _disturb(self, dt: float) -> None:
        """Advance the disturbance (:class:`Disturbance`) and push the vehicle by it, in the air only."""
        d = self.disturbance
        if d.accel_sd_mps2 <= 0.0:
            return
        if self._landed_state == LANDED_ON_GROUND:
            self._w[:] = 0.0
            return
        self._w = d.step(self._w, dt, self._rng)
        self._v[:2] += self._w * dt

    def _step(self, now: float, dt: float) -> None:
        if dt <= 0:
            return
        v_des, yaw_rate = self._desired(now)
        speed = float(np.linalg.norm(v_des))
        if speed > self.max_speed_mps:
            v_des = v_des * (self.max_speed_mps / speed)
        ff = np.zeros(3) if self._ff_enu is None else np.asarray(self._ff_enu, dtype=float)
        seen = self._delayed(now, np.concatenate([v_des, ff]))
        v_des, ff = seen[:3], seen[3:]
        self._v, self._a, self._v_int = response_step(self._v, self._a, v_des, dt, self.response,
                                                      self._v_int, ff if ff.any() else None)
        self._disturb(dt)
        self._p = self._p + self._v * dt
        self._yaw_rate = float(np.clip(yaw_rate, -self.max_yaw_rate_radps, self.max_yaw_rate_radps))
        self._yaw = float(frames.wrap_angle(self._yaw + self._yaw_rate * dt))
        ground = self.home_enu[2]
        if self._p[2] <= ground:
            self._p[2] = ground
            self._v[2] = max(self._v[2], 0.0)
            if self._landed_state != LANDED_TAKEOFF and v_des[2] <= 0.0:
                self._v[:2] = 0.0  # on the ground only a climb moves it
                self._a = np.zeros(3)
                self._v_int = None  # a landed autopilot resets its velocity integrator
                if self._landed_state != LANDED_ON_GROUND:
                    self._landed_state = LANDED_ON_GROUND
                    if self._mode == self.dialect.land_mode and self._armed:
                        self._statustext(
                            SEV_INFO, "Landing detected" if self.autopilot == "px4" else "Land complete"
                        )
                        self._disarmed(now, by_landing=True)  # both autopilots disarm after landing
        elif self._p[2] > ground + 0.05 and self._landed_state == LANDED_ON_GROUND:
            self._landed_state = LANDED_IN_AIR
        if self._landed_state == LANDED_IN_AIR and self._mode == self.dialect.land_mode:
            self._landed_state = LANDED_LANDING
        if self._armed:
            self._battery_pct = max(0.0, self._battery_pct - self.battery_drain_pct_per_s * dt)
