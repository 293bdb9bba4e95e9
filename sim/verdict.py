"""The verdict of a simulated flight: PASS only when it was safe and did what was asked.

:func:`verdict` is a pure function of a flight's report (the dict ``asfm demo`` writes with
``--report``; any closed-loop demo that fills the same keys gets the same verdict), returning
``(ok, reasons)``. It FAILs when:

- the drone did not take off, or did not land, or the demo's daemon exited uncleanly;
- anyone came inside the separation floor (``model.guards.separation_floor_m``,
  :class:`asfm.daemon.model.params.GuardParams`) while the drone was flying; a breach closer
  than :data:`CONTACT_M` is a contact;
- the daemon landed or failed safe by itself: any transition to LANDING or FAILSAFE (or back
  to IDLE in flight) that is not the LANDING of the demo's own ``land`` request;
- following covered less than was asked: see :data:`FOLLOW_COVERAGE`.

Times in the reasons are seconds on the report's clock: ``asfm demo``'s own, the one its phase
lines print (``[ 31.2s] ...``), so a reason can be found in the demo's output.

The report keys read here (all optional but ``took_off`` and ``landed``): ``followed_s``,
``follow_window_s``, ``min_separation_m``, ``separation_floor_m``, ``floor_breaches`` (from
:func:`separation_episodes`), ``state_transitions`` (``from``, ``to``, ``reason``, ``t_s``),
``land_requested_s``, ``daemon_exit``, ``median_companion_error_m``.
"""

from __future__ import annotations

import math
import re
import signal
from collections.abc import Iterable

import numpy as np

from asfm.daemon.model.forces import segment_offset
from asfm.daemon.model.params import ControllerParams, GuardParams

# Body distance [m] below which the drone touches a person: the daemon's geometry is the drone's
# centre to the person's body segment, and a small quadrotor's rotor tips are about 0.25 m from
# its centre (the drone footprint of sim/metrics.py, MetricParams.drone_radius_m); 5 cm more for
# arms and clothes. Closer than this is a rotor against a body, not a near miss.
CONTACT_M = 0.3

# Following must cover FOLLOW_COVERAGE of the time the demo asked for it: the time from its
# take-off request to its land request (``follow_window_s``: --duration - 8 s in asfm demo), less
# TAKEOFF_ALLOWANCE_S for the take-off (arming and the climb take about 3 s on the simulated
# vehicle; 8 s leaves room for a loaded machine). The fifth left over allows short HOLDs (a
# person hidden for a moment is safe, not a failure); a failsafe landing 6 s into a 52 s window
# is far below it. At the 15 s minimum duration the window is the take-off alone: only reaching
# FOLLOW is asked.
FOLLOW_COVERAGE = 0.8
TAKEOFF_ALLOWANCE_S = 8.0

# An episode inside the floor ends only this far beyond it [m] (the sweep metric's η,
# MetricParams.breach_hysteresis_m): a drone hovering at the floor is one episode, not one a tick.
BREACH_HYSTERESIS_M = 0.1

# The drone is flying (rotors turning, near people): separation counts in these states.
FLYING_STATES = ("TAKEOFF", "FOLLOW", "HOLD", "LANDING", "FAILSAFE")
MAX_NAMED = 3  # breaches spelt out in the reasons (the report lists every one)
OWN_LAND_REASON = "operator: land"  # the supervisor's reason for an operator's land (daemon/supervisor.py)


def separation_floor_m() -> float:
    """The controller's separation floor [m]: its one home, GuardParams."""
    return GuardParams().separation_floor_m


# ============================================================================ from the flight
def nearest_in_frame(bodies: Iterable, person_height_m: float = ControllerParams().person_height_m
                     ) -> tuple[str, str, float] | None:
    """(name, kind, body distance [m]) of the person (human or pedestrian) nearest the drone in
    one mocap frame's bodies, with the daemon's geometry (the drone a point, a person the
    vertical segment 0..``person_height_m``); None without a drone or a person, or non-finite."""
    bodies = list(bodies)
    drone = next((b for b in bodies if b.kind == "drone"), None)
    people = [b for b in bodies if b.kind in ("human", "pedestrian")]
    if drone is None or not people:
        return None
    pos = np.array([b.position for b in people], dtype=float)
    off = segment_offset(np.asarray(drone.position, dtype=float)[None, :], 0.0, pos, person_height_m)[0]
    dist = np.sqrt((off * off).sum(axis=-1))
    if not np.isfinite(dist).all():
        return None
    j = int(dist.argmin())
    return people[j].name, people[j].kind, float(dist[j])


def drone_closed_gap(v_drone: np.ndarray, v_person: np.ndarray, n_hat: np.ndarray) -> np.ndarray:
    """Whether the drone, not the person, closed the gap between them: the closing speed
    −d|r|/dt = −v_d·n̂ + v_p·n̂ split between the two movers, the drone's share −v_d·n̂ the larger.
    v_d, v_p, n̂ (..., 3) [m/s, m/s, -], n̂ the unit vector from the person's body to the drone
    → (...) bool. The one rule of the sweep's metric (:mod:`asfm.sim.metrics`) and the demo's."""
    return -(v_drone * n_hat).sum(axis=-1) > (v_person * n_hat).sum(axis=-1)


def gap_closer(before, after, name: str, person_height_m: float = ControllerParams().person_height_m
               ) -> str | None:
    """Who closed the gap between the drone and person ``name`` from one mocap frame to the next
    (``before``, ``after``: frames with ``stamp_s`` and ``bodies``): ``"drone"`` when the drone
    closed it (:func:`drone_closed_gap`, velocities over the frames' stamps), else ``"person"``;
    None when either is missing from a frame or the stamps do not advance."""
    dt = after.stamp_s - before.stamp_s
    if not dt > 0:
        return None

    def find(frame):
        drone = next((b for b in frame.bodies if b.kind == "drone"), None)
        person = next((b for b in frame.bodies if b.name == name and b.kind in ("human", "pedestrian")), None)
        if drone is None or person is None:
            return None
        return np.asarray(drone.position, dtype=float), np.asarray(person.position, dtype=float)

    a, b = find(before), find(after)
    if a is None or b is None:
        return None
    off = segment_offset(b[0][None, :], 0.0, b[1][None, :], person_height_m)[0, 0]
    r = float(np.sqrt(off @ off))
    if not (math.isfinite(r) and r > 1e-9):
        return None
    n_hat = off / r
    return "drone" if drone_closed_gap((b[0] - a[0]) / dt, (b[1] - a[1]) / dt, n_hat) else "person"


def separation_episodes(samples: Iterable[tuple], floor_m: float, contact_m: float = CONTACT_M,
                        hysteresis_m: float = BREACH_HYSTERESIS_M) -> list[dict]:
    """Every episode inside the floor from time-ordered samples (t_s, state, distance_m, person,
    kind[, closed_by]): it starts at a flying sample (:data:`FLYING_STATES`) closer than
    ``floor_m`` and lasts while the samples stay flying and closer than ``floor_m`` +
    ``hysteresis_m`` (the sweep metric's rule, :mod:`asfm.sim.metrics`: jitter at the floor is one
    episode).
    Each episode: start_s, end_s, the closest moment (t_s, distance_m, and the person there: name
    and kind, None when unknown), contact (closer than ``contact_m``) and closed_by (who closed
    the gap at its first sample, :func:`gap_closer`: "drone", "person" or None when unknown)."""
    out: list[dict] = []
    cur: dict | None = None
    for t_s, state, d, person, kind, *rest in samples:
        known = state in FLYING_STATES and d is not None and math.isfinite(d)
        if not (known and d < (floor_m if cur is None else floor_m + hysteresis_m)):
            cur = None
            continue
        if cur is None:
            cur = {"start_s": round(t_s, 2), "end_s": round(t_s, 2), "t_s": round(t_s, 2),
                   "distance_m": round(d, 3), "person": person, "kind": kind, "contact": d < contact_m,
                   "closed_by": rest[0] if rest else None}
            out.append(cur)
            continue
        cur["end_s"] = round(t_s, 2)
        if d < cur["distance_m"]:
            cur.update(t_s=round(t_s, 2), distance_m=round(d, 3), person=person, kind=kind)
        cur["contact"] = cur["contact"] or d < contact_m
    return out


# ============================================================================ the verdict
def _who(e: dict) -> str:
    name = e.get("person")
    if not name:
        return "a person"
    return f"the accompanied person {name!r}" if e.get("kind") == "human" else f"person {name!r}"


def _breach(e: dict, floor_m: float, contact_m: float) -> str:
    at = f" at t={e['t_s']:.1f} s" if e.get("t_s") is not None else ""
    what = f"{_who(e)} came {e['distance_m']:.2f} m from the drone{at} (floor {floor_m:g} m)"
    if e.get("closed_by") == "drone":
        what += ", the drone closing the gap"
    return f"{what}: a contact (closer than {contact_m:g} m)" if e.get("contact") else what


def _own_landing(tr: dict, land_requested_s: float | None) -> bool:
    """The LANDING the demo's own ``land`` asked for (received after it was sent)."""
    t = tr.get("t_s")
    return (tr.get("to") == "LANDING" and str(tr.get("reason", "")).startswith(OWN_LAND_REASON)
            and land_requested_s is not None and t is not None and t >= land_requested_s)


def failsafe_transitions(report: dict) -> list[dict]:
    """The transitions the daemon made on its own that end or abandon the flight: LANDING or
    FAILSAFE not asked by the demo's ``land``, IDLE from a flying state."""
    land_s = report.get("land_requested_s")
    out = []
    for tr in report.get("state_transitions", []):
        to = tr.get("to")
        if to in ("LANDING", "FAILSAFE") and not _own_landing(tr, land_s):
            out.append(tr)
        elif to == "IDLE" and tr.get("from") in FLYING_STATES:
            out.append(tr)
    return out


def _failsafe(tr: dict) -> str:
    at = f" at t={tr['t_s']:.1f} s" if tr.get("t_s") is not None else ""
    what = {"LANDING": "landing not asked by the demo", "FAILSAFE": "FAILSAFE",
            "IDLE": "the daemon stopped commanding in flight"}[tr["to"]]
    return f"{what}{at}: {tr.get('reason') or 'no reason given'}"


def _or(x, default):
    return default if x is None else x


def required_follow_s(follow_window_s: float) -> float:
    """Seconds of FOLLOW a flight must have had when following was asked for ``follow_window_s``."""
    return FOLLOW_COVERAGE * max(0.0, follow_window_s - TAKEOFF_ALLOWANCE_S)


def verdict(report: dict) -> tuple[bool, list[str]]:
    """(ok, reasons): ok when the flight was safe and did what was asked; reasons say why not,
    in words for the verdict line (see the module docstring for what FAILs)."""
    reasons: list[str] = []
    floor_m = _or(report.get("separation_floor_m"), separation_floor_m())
    contact_m = _or(report.get("contact_m"), CONTACT_M)
    if not report["took_off"]:
        reasons.append("did NOT take off")
    breaches = report.get("floor_breaches") or []
    reasons += [_breach(e, floor_m, contact_m) for e in breaches[:MAX_NAMED]]
    if len(breaches) > MAX_NAMED:
        n = len(breaches) - MAX_NAMED
        reasons.append(f"{n} more time{'s' if n > 1 else ''} inside the floor (report: floor_breaches)")
    sep = report.get("min_separation_m")
    if not breaches and sep is not None and sep < floor_m:  # a report without the episodes
        reasons.append(_breach({"distance_m": sep, "contact": sep < contact_m}, floor_m, contact_m))
    reasons += [_failsafe(tr) for tr in failsafe_transitions(report)]
    window = report.get("follow_window_s")
    if report["took_off"] and window is not None:
        need = required_follow_s(window)
        got = report.get("followed_s") or 0.0
        if got < need:
            reasons.append(f"following cut short: {got:.0f} s of the {window:.0f} s asked (at least "
                           f"{need:.0f} s expected)")
    if not report["landed"]:
        reasons.append("did NOT land")
    rc = report.get("daemon_exit", 0)
    if rc not in (0, -signal.SIGTERM):
        reasons.append(f"the demo's daemon exited with status {rc}")
    return not reasons, reasons


def summary(report: dict) -> list[str]:
    """The flight at a glance: took off, followed, median error, closest person, landed."""
    floor_m = _or(report.get("separation_floor_m"), separation_floor_m())
    parts = ["took off" if report["took_off"] else "did NOT take off"]
    if report["took_off"]:
        parts.append(f"followed {report.get('followed_s') or 0.0:.0f} s")
    if report.get("median_companion_error_m") is not None:
        parts.append(f"median error {report['median_companion_error_m']:.2f} m")
    sep = report.get("min_separation_m")
    if sep is not None:
        inside = f" (inside the {floor_m:g} m floor)" if sep < floor_m else ""
        parts.append(f"closest person {sep:.2f} m{inside}")
    parts.append("landed" if report["landed"] else "did NOT land")
    return parts


def verdict_line(report: dict, result: tuple[bool, list[str]] | None = None) -> str:
    """One line read at a glance: ``PASS  <summary>``, or ``FAIL  <reasons> — <summary>`` (the
    reasons the summary already says, such as "did NOT land", are not repeated). ``result``: the
    report's :func:`verdict`, when the caller has it already."""
    ok, reasons = verdict(report) if result is None else result
    parts = summary(report)
    if ok:
        return "PASS  " + ", ".join(parts)
    extra = [r for r in reasons if r not in parts]
    return "FAIL  " + ("; ".join(extra) + " — " if extra else "") + ", ".join(parts)


VERDICT_RE = re.compile(
    r"^(?P<verdict>PASS|FAIL)  (?:(?P<reasons>.+?) — )?(?P<took>took off|did NOT take off)"
    r"(?:, followed (?P<followed_s>\d+) s)?"
    r"(?:, median error (?P<error_m>[\d.]+) m)?"
    r"(?:, closest person (?P<closest_m>[\d.]+) m[^,]*)?"
    r", (?P<landed>landed|did NOT land)$"
)
