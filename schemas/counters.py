"""Every counter the daemon keeps, in one list: its name, where it is kept, whether it counts a
fault, and what it means (floor 1: imports nothing of ours).

The daemon's counters are the union of the runtime's (``Daemon.counters`` in
``daemon/runtime.py``, built from :func:`runtime_counters`) and the tracker's (the ``Counters``
dataclass of ``daemon/tracker.py``); they travel in ``Telemetry.counters`` and
``DaemonStatus.counters``. ``asfm watch``, ``asfm ctl status`` and the demo's report show them
through the helpers below, so a counter on this list is shown by all three, and a name received
but not on this list is shown as a fault: nothing the daemon sends is hidden.
``tests/test_verdict.py`` fails when the runtime or the tracker keeps a name missing here.

A new counter is one line in :data:`COUNTERS`.

Kinds: ``count`` is a plain count (work done, things seen); ``fault`` counts something that
failed or was left out; ``drop`` is a fault that dropped a whole mocap frame (the demo's
``dropped_frames`` is the sum of these).
"""

from __future__ import annotations

from typing import Literal, NamedTuple

Kind = Literal["count", "fault", "drop"]
Origin = Literal["runtime", "tracker"]


class Counter(NamedTuple):
    """One counter of the daemon."""

    name: str
    origin: Origin  # runtime: Daemon.counters; tracker: daemon/tracker.py Counters
    kind: Kind
    meaning: str  # one line, for views and docs

    @property
    def fault(self) -> bool:
        """True when a non-zero value means something failed or was left out."""
        return self.kind != "count"


RUNTIME: Origin = "runtime"
TRACKER: Origin = "tracker"
COUNT: Kind = "count"
FAULT: Kind = "fault"
DROP: Kind = "drop"

# One line per counter; the order is the order the views show them in.
COUNTERS: tuple[Counter, ...] = (
    # daemon/runtime.py Daemon.counters
    Counter("ticks", RUNTIME, COUNT, "control ticks run"),
    Counter("setpoints", RUNTIME, COUNT, "velocity setpoints handed to the vehicle link"),
    Counter("telemetry", RUNTIME, COUNT, "telemetry messages published (one per tick)"),
    Counter("vision_sent", RUNTIME, COUNT, "drone mocap poses forwarded to the autopilot's estimator"),
    Counter("overruns", RUNTIME, FAULT, "control tick slots missed (the loop was late) and skipped"),
    Counter("caught_up", RUNTIME, FAULT, "missed tick slots the controller stepped through on the next "
            "tick (control.late_tick_slots_max)"),
    Counter("send_errors", RUNTIME, FAULT, "setpoints or vision poses the vehicle link did not send"),
    Counter("tick_errors", RUNTIME, FAULT, "control ticks that raised (HOLD; FAILSAFE when repeated)"),
    Counter("bad_queries", RUNTIME, FAULT, "control queries whose payload did not decode"),
    # daemon/tracker.py Counters
    Counter("frames", TRACKER, COUNT, "mocap frames received (decoded)"),
    Counter("accepted", TRACKER, COUNT, "mocap frames used"),
    Counter("sources", TRACKER, COUNT, "mocap sources seen (distinct frame.source)"),
    Counter("decode_errors", TRACKER, DROP, "mocap messages that did not decode (garbage, truncated)"),
    Counter("dropped_old", TRACKER, DROP, "frames whose sequence is not newer than the source's (repeat)"),
    Counter("dropped_seq_jump", TRACKER, DROP, "frames whose sequence jumped ahead of the source's"),
    Counter("dropped_stamp", TRACKER, DROP, "frames stamped too far from the receive clock"),
    Counter("dropped_stamp_order", TRACKER, DROP, "newer sequence, but a stamp not after the source's last"),
    Counter("dropped_nonfinite", TRACKER, DROP, "frames with a non-finite stamp"),
    Counter("dropped_empty", TRACKER, DROP, "frames with no usable body"),
    Counter("dropped_publisher", TRACKER, DROP, "frames not from the source's publisher (second or new one)"),
    Counter("dropped_source_key", TRACKER, DROP, "frames whose source is not the one their key names"),
    Counter("dropped_foreign", TRACKER, DROP, "frames of a source not in tracker.sources (when that is set)"),
    Counter("contested", TRACKER, FAULT, "episodes of two streams claiming one mocap source (HOLD)"),
    Counter("resyncs", TRACKER, FAULT, "mocap sources re-locked on a new sequence or clock after drops"),
    Counter("glitches", TRACKER, FAULT, "body poses ignored: a jump faster than max_speed_mps (marker swap)"),
    Counter("invalid_bodies", TRACKER, FAULT, "bodies flagged untracked by the mocap system (left out)"),
    Counter("bad_bodies", TRACKER, FAULT, "bodies with non-finite or implausible values (left out)"),
    Counter("stale_bodies", TRACKER, FAULT, "body poses not newer than the body's track (left out)"),
    Counter("neighbour_telemetry", TRACKER, COUNT, "other drones' telemetry messages used (their setpoints)"),
    Counter("neighbour_bad", TRACKER, FAULT, "other drones' telemetry undecodable or implausible (setpoint)"),
    Counter("neighbour_old", TRACKER, FAULT, "other drones' telemetry not after its last (repeat, replay)"),
    Counter("neighbour_foreign", TRACKER, FAULT, "telemetry of a drone not in drones.names (ignored)"),
    Counter("neighbour_impostor", TRACKER, FAULT, "telemetry whose source is not its key's drone (ignored)"),
    Counter("neighbour_vanished", TRACKER, FAULT, "other drones gone from the mocap while flying (held)"),
)

BY_NAME: dict[str, Counter] = {c.name: c for c in COUNTERS}  # a name listed twice: tests/test_verdict.py


def runtime_counters() -> dict[str, int]:
    """The runtime's counters at start: every ``runtime`` name at 0 (``Daemon.counters``)."""
    return {c.name: 0 for c in COUNTERS if c.origin == "runtime"}


def is_fault(name: str) -> bool:
    """True for a fault counter, and for a name not on the list (it may be one: shown, not hidden)."""
    c = BY_NAME.get(name)
    return c is None or c.fault


def ordered(counters: dict[str, int]) -> dict[str, int]:
    """Every counter of ``counters``: the listed ones in list order, then unknown names (sorted)."""
    known = {c.name: counters[c.name] for c in COUNTERS if c.name in counters}
    return {**known, **{k: counters[k] for k in sorted(counters) if k not in BY_NAME}}


def fault_counters(counters: dict[str, int]) -> dict[str, int]:
    """The fault counters of ``counters`` (list order), zeros included, then any name not on the
    list (sorted). A listed counter the sender does not carry is left out, never invented as 0."""
    return {k: v for k, v in ordered(counters).items() if is_fault(k)}


def plain_counters(counters: dict[str, int]) -> dict[str, int]:
    """The plain counts of ``counters`` (list order): every listed ``count`` counter present."""
    return {k: v for k, v in ordered(counters).items() if not is_fault(k)}


def dropped_frames(counters: dict[str, int]) -> int:
    """Mocap frames dropped for any reason: the sum of every ``drop`` counter present."""
    return int(sum(counters.get(c.name, 0) for c in COUNTERS if c.kind == "drop"))
