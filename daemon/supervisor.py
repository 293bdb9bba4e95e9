"""Safety supervisor: the daemon's state machine, separate from the model.

IDLE → TAKEOFF → FOLLOW ⇄ HOLD → LANDING → LANDED, plus FAILSAFE.

Pure logic: :meth:`Supervisor.update` takes the facts of one tick (:class:`Facts`) and
returns the state; the runtime performs what a state means (stream setpoints, call land…).
Every transition is recorded with its reason and handed to ``on_transition``.

Triggers (thresholds from ``[supervisor]`` in the config):

- human unseen ≥ human_timeout_s → HOLD (zero velocity); ≥ human_land_timeout_s → LANDING;
- drone pose stale ≥ drone_timeout_s → HOLD; ≥ drone_land_timeout_s → LANDING;
- drone outside the geofence → HOLD (the guard returns it inward), back to FOLLOW inside;
- two streams claim one mocap source (a second bridge of that name, a forged stream) → HOLD
  naming it, back to FOLLOW once the second one has fallen silent;
- vehicle link lost → FAILSAFE: stop streaming, report (the autopilot's own link-loss failsafe
  flies the vehicle meanwhile); the link back, it says what the vehicle did and, still in the
  air, lands it (``link_back_action``: or holds it until an operator says follow, or waits for
  ``resume``; a landing the loss interrupted, or a battery below battery_land_pct, lands it
  whatever that says); on the ground, LANDED;
- battery below battery_land_pct → LANDING;
- the vehicle left OFFBOARD/GUIDED not at our request (pilot takeover) → IDLE: stop
  commanding until the operator asks again (``follow``);
- the vehicle disarmed while following or holding (pilot, crash detection, a reboot) → LANDED:
  nothing commands a disarmed vehicle;
- a control tick that raised → HOLD for at least ``TICK_FAIL_HOLD_S``; ``TICK_FAILS_MAX``
  failures within ``TICK_FAIL_WINDOW_S`` → FAILSAFE (stop commanding: the autopilot's own
  offboard-loss failsafe takes over).

Operator replies say what will really happen: a refusal gives the reason; ``land`` during
FAILSAFE is queued and carried out when the link returns; ``resume`` looks at the vehicle's
real state (on the ground and disarmed → LANDED; armed on the ground → LANDING; in the air → HOLD).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from asfm.schemas import Transition

from .config import SupervisorSection
from .ratelog import without_figures

STREAMING = frozenset({"TAKEOFF", "FOLLOW", "HOLD"})
TICK_FAIL_HOLD_S = 1.0  # after a failed tick, HOLD at least this long before following again
TICK_FAILS_MAX = 5  # this many failed ticks …
TICK_FAIL_WINDOW_S = 10.0  # … within this window → FAILSAFE (each retry comes after a 1 s hold)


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
    human_cause: str = ""  # why the human's pose is not fresh, when it is not
    drone_cause: str = ""  # why the drone's pose is not fresh, when it is not
    mocap_alarm: str = ""  # two streams claim one mocap source (Tracker.alarm), when they do
    link_report: str = ""  # after a link loss, the link back: what the vehicle did meanwhile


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
        self._hold_until_s = -math.inf
        self._tick_fails: list[float] = []
        self.pending: str = ""  # an operator command queued until it can be carried out
        self._link_failsafe = False  # FAILSAFE because the vehicle link was lost (not a failing tick)
        self._lost_in = ""  # the state the link loss interrupted
        self._seq = 0

    # ------------------------------------------------------------------ transitions
    def _go(self, to: str, reason: str, now_s: float) -> None:
        """Enter ``to`` for ``reason``. Staying in a state whose cause differs only in its figures
        (``drone pose stale for 0.3 s (no mocap frame for 0.4 s)`` → ``… 0.5 s)``) updates the
        reason without a transition: one event per cause, not one per tick."""
        if to == self.state and without_figures(reason) == without_figures(self.reason):
            self.reason = reason
            return
        if to != "FAILSAFE":
            self.pending = ""
            self._link_failsafe = False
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

    def link_lost(self, now_s: float, why: str = "vehicle link lost") -> None:
        if self.state not in ("IDLE", "LANDED", "FAILSAFE"):
            self._lost_in = self.state
            self._go("FAILSAFE", why, now_s)
            self._link_failsafe = True

    def tick_failed(self, why: str, now_s: float) -> None:
        """A control tick raised: hold (the runtime's HOLD path is the simplest that commands);
        failing again and again, stop commanding altogether."""
        self._tick_fails = [t for t in self._tick_fails if now_s - t < TICK_FAIL_WINDOW_S] + [now_s]
        if self.state not in STREAMING:
            return
        if len(self._tick_fails) >= TICK_FAILS_MAX:
            self._go("FAILSAFE", f"control tick failing repeatedly ({len(self._tick_fails)} in "
                                 f"{TICK_FAIL_WINDOW_S:g} s): {why}", now_s)
        elif self.state != "TAKEOFF":
            self._hold_until_s = now_s + TICK_FAIL_HOLD_S
            self._go("HOLD", f"control tick failed: {why}", now_s)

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
            if f.in_air and f.armed:
                # Disarmed is on the ground whatever the last landed state said: the heartbeat
                # that reports the disarm after a landing can come before EXTENDED_SYS_STATE.
                return False, "vehicle already in the air: use follow"
            self._go("TAKEOFF", "operator: takeoff", now)
            return True, "taking off: arming and climbing (the outcome follows as a state change)"
        if command == "land":
            if s in ("LANDING", "LANDED"):
                return True, f"already {s}"
            if s == "FAILSAFE" and not f.vehicle_connected:
                self.pending = "land"
                return True, ("queued: the vehicle link is down; the land command goes out as soon as "
                              "it is back (until then the autopilot's own link-loss failsafe applies)")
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
            if s == "FAILSAFE" and not f.in_air:
                if f.armed:
                    self._go("LANDING", f"operator: {command} (vehicle armed on the ground)", now)
                    return True, "the vehicle is on the ground and armed: landing (it disarms), not flying"
                self._go("LANDED", f"operator: {command} (vehicle on the ground, disarmed)", now)
                return True, "the vehicle is on the ground and disarmed: now LANDED (use takeoff to fly)"
            if s == "FAILSAFE" or (s in ("IDLE", "HOLD") and f.in_air):
                self._hold_by_operator = False
                self._go("HOLD", f"operator: {command}", now)
                return True, "holding; following once human and drone are tracked"
            return False, f"cannot {command} from {s}" + ("" if f.in_air else " (not in the air)")
        return False, f"unknown command {command!r}"

    def _link_back(self, f: Facts) -> None:
        """The link is back after a link-loss FAILSAFE: say what the vehicle did; a vehicle still
        in the air is landed (or held, or left to the operator: ``link_back_action``)."""
        what, now = f"vehicle link back ({f.link_report or 'no report'})", f.now_s
        action = self.cfg.link_back_action
        low = self._battery_low(f)
        if (self._lost_in == "LANDING" or low) and (f.in_air or f.armed):
            # A landing the loss interrupted, or a battery too low to wait on an operator, goes on
            # whatever link_back_action says: holding or waiting would spend what is left of it.
            self._go("LANDING", f"{what}: landing ({low or 'the landing it interrupted'})", now)
        elif action == "wait":
            self._link_failsafe = False
            self._go("FAILSAFE", f"{what}: waiting for an operator (resume or land)", now)
        elif f.in_air and action == "hold":
            self._hold_by_operator = True
            self._go("HOLD", f"{what}: holding until an operator says follow", now)
        elif f.in_air or f.armed:
            self._go("LANDING", f"{what}: landing{' (armed on the ground)' if not f.in_air else ''}", now)
        else:
            self._go("LANDED", f"{what}: on the ground, disarmed", now)

    def _battery_low(self, f: Facts) -> str:
        """The reason to land for the battery ("battery low (15% < 20%)"), or "" when it is fine
        or unknown."""
        if f.battery_pct is None or f.battery_pct >= self.cfg.battery_land_pct:
            return ""
        return f"battery low ({f.battery_pct:.0f}% < {self.cfg.battery_land_pct:.0f}%)"

    # ------------------------------------------------------------------ per tick
    def update(self, f: Facts) -> str:
        c, s, now = self.cfg, self.state, f.now_s
        if s in ("FOLLOW", "HOLD", "TAKEOFF", "LANDING") and not f.vehicle_connected:
            self.link_lost(now)
            return self.state
        if s == "FAILSAFE" and self.pending == "land" and f.vehicle_connected:
            if f.in_air or f.armed:
                self._go("LANDING", "operator: land (queued during FAILSAFE; link back)", now)
            else:
                self._go("LANDED", "operator: land (queued during FAILSAFE; on the ground)", now)
            return self.state
        if s == "FAILSAFE" and self._link_failsafe and f.vehicle_connected:
            self._link_back(f)
            return self.state
        hc = f" ({f.human_cause})" if f.human_cause else ""
        dc = f" ({f.drone_cause})" if f.drone_cause else ""
        if s in ("FOLLOW", "HOLD"):
            if not f.armed and not f.in_air:
                self._go("LANDED", "vehicle disarmed on the ground: no longer commanding it", now)
            elif low := self._battery_low(f):
                self._go("LANDING", low, now)
            elif f.human_age_s >= c.human_land_timeout_s:
                self._go("LANDING", f"human not seen for {c.human_land_timeout_s:g} s{hc}", now)
            elif f.drone_age_s >= c.drone_land_timeout_s:
                self._go("LANDING", f"drone pose stale for {c.drone_land_timeout_s:g} s{dc}", now)
            elif f.mocap_alarm:
                self._go("HOLD", f"mocap alarm: {f.mocap_alarm}", now)
            elif f.human_age_s >= c.human_timeout_s:
                self._go("HOLD", f"human not seen for {c.human_timeout_s:g} s{hc}", now)
            elif f.drone_age_s >= c.drone_timeout_s:
                self._go("HOLD", f"drone pose stale for {c.drone_timeout_s:g} s{dc}", now)
            elif f.fence_outside:
                self._go("HOLD", "outside the geofence: returning", now)
            elif (s == "HOLD" and not self._hold_by_operator and f.guided and now >= self._hold_until_s):
                self._go("FOLLOW", "tracking restored", now)
        elif s == "TAKEOFF" and f.fence_outside and f.in_air:
            self._go("HOLD", "left the geofence during take-off: returning", now)
        elif s in ("IDLE", "LANDED") and c.auto_takeoff and f.vehicle_connected and not f.in_air:
            if f.human_age_s < c.human_timeout_s and f.drone_age_s < c.drone_timeout_s:
                self._go("TAKEOFF", "auto take-off: human and drone tracked", now)
        return self.state
