"""Safety supervisor: the daemon's state machine, separate from the model.

IDLE → TAKEOFF → FOLLOW ⇄ HOLD → LANDING → LANDED, plus FAILSAFE.

Pure logic: :meth:`Supervisor.update` takes the facts of one tick (:class:`Facts`) and
returns the state; the runtime performs what a state means (stream setpoints, call land…).
Every transition is recorded with its reason and handed to ``on_transition``.

Triggers (thresholds from ``[supervisor]`` in the config):

- human unseen ≥ human_timeout_s → HOLD (zero velocity); ≥ human_land_timeout_s → LANDING;
- drone pose stale ≥ drone_timeout_s → HOLD; ≥ drone_land_timeout_s → LANDING;
- drone outside the geofence → HOLD (the guard returns it inward), back to FOLLOW inside;
- vehicle link lost → FAILSAFE: stop streaming, report; only an operator ``resume`` leaves it;
- battery below battery_land_pct → LANDING;
- the vehicle left OFFBOARD/GUIDED not at our request (pilot takeover) → IDLE: stop
  commanding until the operator asks again (``follow``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from asfm.schemas import Transition

from .config import SupervisorSection

STREAMING = frozenset({"TAKEOFF", "FOLLOW", "HOLD"})


@dataclass(frozen=True)
class Facts:
    """What the runtime knows at one tick."""

    now_s: float
    human_age_s: float = math.inf
    drone_age_s: float = math.inf
    vehicle_connected: bool = False
    guided: bool = False
    armed: bool = False
    in_air: bool = False
    battery_pct: float | None = None
    fence_outside: bool = False


class Supervisor:
    def __init__(
        self,
        cfg: SupervisorSection,
        *,
        now_s: float = 0.0,
        on_transition: Callable[[Transition], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.state = "IDLE"
        self.reason = "started"
        self.since_s = now_s
        self.on_transition = on_transition
        self.history: list[Transition] = []
        self._hold_by_operator = False
        self._seq = 0

    # ------------------------------------------------------------------ transitions
    def _go(self, to: str, reason: str, now_s: float) -> None:
        if to == self.state and reason == self.reason:
            return
        t = Transition(seq=self._seq, stamp_s=now_s, from_state=self.state, to_state=to, reason=reason)
        self._seq += 1
        self.state, self.reason, self.since_s = to, reason, now_s
        self.history.append(t)
        if self.on_transition is not None:
            self.on_transition(t)

    @property
    def streaming(self) -> bool:
        """Setpoints go to the vehicle in this state (≥ 20 Hz while guided)."""
        return self.state in STREAMING

    # ------------------------------------------------------------------ runtime events
    def takeoff_done(self, now_s: float) -> None:
        if self.state == "TAKEOFF":
            self._go("FOLLOW", "take-off complete", now_s)

    def takeoff_failed(self, why: str, now_s: float, in_air: bool) -> None:
        if self.state == "TAKEOFF":
            self._go("LANDING" if in_air else "IDLE", f"take-off failed: {why}", now_s)

    def landed(self, now_s: float) -> None:
        if self.state == "LANDING":
            self._go("LANDED", "on the ground", now_s)

    def link_lost(self, now_s: float) -> None:
        if self.state not in ("IDLE", "LANDED", "FAILSAFE"):
            self._go("FAILSAFE", "vehicle link lost", now_s)

    def pilot_takeover(self, mode: str, now_s: float) -> None:
        if self.state in ("FOLLOW", "HOLD"):
            self._go("IDLE", f"vehicle left guided mode (now {mode}): pilot or autopilot failsafe", now_s)

    # ------------------------------------------------------------------ operator
    def request(self, command: str, f: Facts) -> tuple[bool, str]:
        """Operator command; returns (accepted, message)."""
        s, now = self.state, f.now_s
        if command == "status":
            return True, self.reason
        if command == "takeoff":
            if s not in ("IDLE", "LANDED"):
                return False, f"cannot take off from {s}"
            if not f.vehicle_connected:
                return False, "vehicle not connected"
            if f.human_age_s > self.cfg.human_timeout_s or f.drone_age_s > self.cfg.drone_timeout_s:
                return False, "human and drone must both be tracked"
            if f.in_air:
                return False, "vehicle already in the air: use follow"
            self._go("TAKEOFF", "operator: takeoff", now)
            return True, "taking off"
        if command == "land":
            if s in ("LANDING", "LANDED"):
                return True, f"already {s}"
            if not f.in_air and not f.armed:
                self._go("LANDED", "operator: land (on the ground)", now)
                return True, "on the ground"
            self._go("LANDING", "operator: land", now)
            return True, "landing"
        if command == "hold":
            if s not in ("FOLLOW", "HOLD"):
                return False, f"cannot hold from {s}"
            self._hold_by_operator = True
            self._go("HOLD", "operator: hold", now)
            return True, "holding"
        if command in ("follow", "resume"):
            if command == "resume" and s != "FAILSAFE":
                return False, "resume leaves FAILSAFE only"
            if not f.vehicle_connected:
                return False, "vehicle not connected"
            if s == "FAILSAFE" or (s in ("IDLE", "HOLD") and f.in_air):
                self._hold_by_operator = False
                self._go("HOLD", f"operator: {command}", now)
                return True, "holding; following once human and drone are tracked"
            return False, f"cannot {command} from {s}" + ("" if f.in_air else " (not in the air)")
        return False, f"unknown command {command!r}"

    # ------------------------------------------------------------------ per tick
    def update(self, f: Facts) -> str:
        c, s, now = self.cfg, self.state, f.now_s
        if s in ("FOLLOW", "HOLD", "TAKEOFF", "LANDING") and not f.vehicle_connected:
            self.link_lost(now)
            return self.state
        if s in ("FOLLOW", "HOLD"):
            if f.battery_pct is not None and f.battery_pct < c.battery_land_pct:
                self._go("LANDING", f"battery low ({f.battery_pct:.0f}% < {c.battery_land_pct:.0f}%)", now)
            elif f.human_age_s >= c.human_land_timeout_s:
                self._go("LANDING", f"human not seen for {c.human_land_timeout_s:g} s", now)
            elif f.drone_age_s >= c.drone_land_timeout_s:
                self._go("LANDING", f"drone pose stale for {c.drone_land_timeout_s:g} s", now)
            elif f.human_age_s >= c.human_timeout_s:
                self._go("HOLD", f"human not seen for {c.human_timeout_s:g} s", now)
            elif f.drone_age_s >= c.drone_timeout_s:
                self._go("HOLD", f"drone pose stale for {c.drone_timeout_s:g} s", now)
            elif f.fence_outside:
                self._go("HOLD", "outside the geofence: returning", now)
            elif s == "HOLD" and not self._hold_by_operator and f.guided:
                self._go("FOLLOW", "tracking restored", now)
        elif s in ("IDLE", "LANDED") and c.auto_takeoff and f.vehicle_connected and not f.in_air:
            if f.human_age_s < c.human_timeout_s and f.drone_age_s < c.drone_timeout_s:
                self._go("TAKEOFF", "auto take-off: human and drone tracked", now)
        return self.state
