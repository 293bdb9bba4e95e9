"""Tracker: validated latest poses, robust velocities and the human's resampled history.

Everything the daemon knows of the world passes through :meth:`Tracker.ingest`, which never
raises on bad data and never accepts a frame that updates nothing:

- Trust per source (the frame's ``source`` field, which the runtime has checked against the
  key it came on). A source is locked on one publisher (Zenoh source info: see
  :class:`asfm.drivers.zenoh_io.MocapPublisher`) and on its last accepted (sequence, stamp).
  A frame is consistent with the lock when its sequence is newer, by at most
  ``1 + Δstamp · max_frame_rate_hz`` (no source sends faster) and ``max_seq_jump``, and its
  stamp is newer too. A frame that is merely late (sequence and stamp both behind the lock: a
  repeat, a reordering) is dropped and counted. A frame that contradicts the lock (a sequence
  that restarted or jumped, a stamp going back, a new publisher) is dropped too, and
  ``resync_frames`` of them that are consistent among themselves re-lock the source onto
  them (a restarted bridge, a counter that really jumped), so one bad frame can blind the
  daemon for no more than that many frames — but only if the locked stream stopped meanwhile,
  and, for a forward jump or a new publisher, only if the new stream's bodies are where the
  tracks could have moved to (``max_speed_mps``).
- Two streams claiming one source are an alarm, never a silent switch: a frame from a second
  publisher while the locked one is live (it sent within ``publisher_silence_s``), or a
  consistent contradicting run while the locked stream goes on beside it (a copy of the
  publisher's id), is dropped (``dropped_publisher``, ``dropped_…``), counted once per episode
  (``contested``) and named by :meth:`Tracker.alarm` until the second stream has been silent
  for ``publisher_silence_s`` (the supervisor holds meanwhile).
- Clock: with ``clock = "shared"`` a stamp is this host's ``time.monotonic()`` (the wire
  convention), and a frame stamped more than ``max_stamp_offset_s`` from its receive time
  is dropped (``dropped_stamp``). With ``"per_source"`` (a bridge on another host) the offset
  receive − stamp is learned per source and a frame whose offset is that far from it is
  dropped, and it re-locks like the sequence.
- Bodies: a body with a non-finite or implausible value (|coordinate| > ``max_position_m``, a
  quaternion whose norm is not within 0.9–1.1) is left out of that frame and counted
  (``bad_bodies``); the rest of the frame is used. A body whose pose is not newer than its
  track (another source saw it later) is counted (``stale_bodies``).
- A single body jumping faster than ``max_speed_mps`` (a mocap glitch: marker swap,
  reflection) is ignored for that frame and counted.

Every drop reason has a counter (in telemetry and the status reply) and a log line at most
every ``LOG_EVERY_S`` per reason. :meth:`Tracker.stale_cause` says why a body is not fresh.

Velocity: first-order low-pass of finite differences over *source* timestamps,
v ← v + (1 − e^(−Δt/τ)) (Δp/Δt − v), τ = ``velocity_tau_s`` (mocap noise of a few mm at
120–240 Hz gives finite differences with tenths of m/s of noise; τ = 80 ms cuts that by ~5×
for 80 ms of lag).

Human history: floor positions stored every ``history_dt_s / 8`` and resampled at the
predictor's step ending at the latest pose by :func:`asfm.daemon.model.scene.resample_history`
(linear between samples, padded with the oldest position while the track is young, i.e. a
standing start) — the resampler the simulated world uses too.

Obstacle geometry follows the obstacle: cylinders and boxes are placed at the body's latest
position every tick (a moved obstacle is where the mocap last saw it), and the Scene is
assembled by :mod:`asfm.daemon.model.scene` (shared with the simulated world).

Other drones (``Scene.drones_*``, :mod:`asfm.daemon.model.drones`): the site's drones
(``site_drones``, config ``drones.names``) other than this one, each by its mocap body
(``drone_bodies``, default its name), in name order, then any other body of kind ``drone`` in the
mocap (a drone no daemon of this site flies: avoided, never sharing, rank after the listed ones),
by body name. Each is a track like any body (the same validation, velocity filter and glitch
rule) and is left out of the people and obstacles whatever its kind says. Rank: the drone's index
in the sorted site names, the same on every daemon. Each tick, for drone k:

- present (mask True) while its pose is at most ``drone_timeout_s`` old (the limit for this
  drone's own pose); after that, if it was in the air (last seen above ``in_air_height_m``, or its
  last telemetry's state TAKEOFF, FOLLOW, HOLD or LANDING, received within ``vanished_hold_s``), it
  is *vanished*: held where it was
  last seen, at rest (v_k = 0), present until ``vanished_hold_s`` after it was last seen, logged
  once and counted (``neighbour_vanished``) per episode; otherwise absent;
- sharing while its telemetry (:meth:`Tracker.neighbour_telemetry`, its daemon's
  ``asfm/<site>/<name>/telemetry``) carried a setpoint within ``telemetry_timeout_s`` and the
  latest one carried one, said its drone guards were acting (one of :data:`DRONE_GUARDS` in its
  guards: a drone that brakes for nobody is not taking its half, whatever this one's view of the
  pair) and did not say the person floor held it (``separation_floor``: then it is not taking its
  half either), it is listed, and it is not vanished: its ``setpoint.velocity`` is
  ``drones_setpoint`` and it takes half of each pair correction; otherwise the model uses its
  measured velocity and this drone takes the whole correction;
- margin m_k = min(``margin_max_m``, ``margin_rate_mps`` · u_k) [m] added to the pair's
  separation where k does not share and is in the air, u_k = max(time since its last telemetry
  with a setpoint, age of its pose) [s] (∞ for a drone never heard: the cap at once): the
  longer this drone flies without knowing what k was told to do, or where k is, the wider the
  berth; 0 where k shares or stands on the ground.

A neighbour's telemetry is checked before it is used: a drone not in ``site_drones`` is counted
(``neighbour_foreign``) and logged, never used; one whose ``source`` is not the drone its key
names is counted (``neighbour_impostor``) and logged, never used: another drone's telemetry
republished on this key (a replay, a relay mapping keys wrongly), or a daemon too old to say. A
deliberate forger can write any ``source``; on a hardened site the router's access control, which
lets only that drone's daemon publish on the key (``drivers/zenoh_site_drones.py``), is the
guarantee. An undecodable message or one with an implausible
setpoint (non-finite, faster than ``max_speed_mps``) is counted (``neighbour_bad``); a sequence
not after its drone's last is counted (``neighbour_old``) unless that drone has been silent for
``telemetry_timeout_s`` (a restarted daemon counts from 0 again). Its age is measured on this
host's receive clock (the neighbour's daemon may run on another host). Log lines: one per cause
at most every ``LOG_EVERY_S``.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from asfm.schemas import Box, Cylinder, MocapFrame, Neighbour, Telemetry

from . import ratelog
from .model.drones import takes_its_half
from .model.scene import BOX as _BOX
from .model.scene import CYLINDER as _CYLINDER
from .model.scene import NO_SHAPE as _NO_SHAPE
from .model.scene import Scene, build_scene, obstacles_from_bodies, resample_history
from .ratelog import RateLimitedLog

log = logging.getLogger("asfm.daemon.tracker")

RESET_GAP_S = 0.5  # a body unseen this long starts a fresh track (no velocity across the gap)
PEOPLE_TIMEOUT_S = 1.0  # other bodies unseen this long are forgotten
LOG_EVERY_S = ratelog.LOG_EVERY_S  # at most one log line per drop reason this often (every drop is counted)
Clock = Literal["shared", "per_source"]
CLOCKS: tuple[str, ...] = Clock.__args__


@dataclass
class Track:
    name: str
    kind: str
    pos: np.ndarray
    vel: np.ndarray
    stamp_s: float
    recv_s: float
    shape: Cylinder | Box | None = None
    glitches: int = 0


@dataclass
class Counters:
    frames: int = 0
    accepted: int = 0
    dropped_old: int = 0  # sequence not newer than the source's (repeat, reordering)
    dropped_seq_jump: int = 0  # sequence more than max_seq_jump ahead
    dropped_stamp: int = 0  # stamp too far from the receive clock
    dropped_stamp_order: int = 0  # newer sequence but a stamp not after the source's last
    dropped_nonfinite: int = 0  # non-finite stamp
    dropped_empty: int = 0  # no usable body at all
    dropped_publisher: int = 0  # not the source's publisher: a second one, or a new one proving itself
    dropped_source_key: int = 0  # the frame's source is not the one its key names (runtime)
    dropped_foreign: int = 0  # from a source not in ``sources`` (when that list is set)
    contested: int = 0  # episodes of two streams claiming one source (alarm: HOLD)
    resyncs: int = 0  # a source re-locked onto a new sequence / clock
    sources: int = 0
    glitches: int = 0
    invalid_bodies: int = 0  # flagged untracked by the mocap system (valid = false)
    bad_bodies: int = 0  # non-finite or implausible values: left out of the frame
    stale_bodies: int = 0  # a pose not newer than the body's track (from another source)
    decode_errors: int = 0
    neighbour_telemetry: int = 0  # other drones' telemetry messages used
    neighbour_bad: int = 0  # … undecodable, or an implausible setpoint
    neighbour_old: int = 0  # … a sequence not after its drone's last (repeat, replay, reordering)
    neighbour_foreign: int = 0  # … of a drone not in site_drones
    neighbour_impostor: int = 0  # … whose ``source`` is not the drone of its key
    neighbour_vanished: int = 0  # episodes of a neighbour gone from the mocap while flying

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


# what each drop counter means, for log lines and stale causes
DROP_REASONS = {
    "old": "sequence not newer than the source's last (repeat or reordering)",
    "seq_jump": "sequence jumped ahead of the source's",
    "stamp": "stamp far from the receive clock",
    "stamp_order": "stamp not after the source's last",
    "nonfinite": "non-finite stamp",
    "empty": "no usable body",
    "publisher": "not the source's publisher (a second one, or a new one proving itself)",
    "source_key": "source is not the one its key names",
    "foreign": "a source not in tracker.sources",
}
RUN_GAP_S = 0.5  # frames of a re-locking run arrive at most this far apart (receive time)
SPACE_SLACK_M = 0.1  # a re-locking stream's bodies: within max_speed · Δt of the tracks, + this


@dataclass
class _Source:
    """Trust state of one mocap source: what it is locked on, and the run that may re-lock it."""

    seq: int
    stamp_s: float
    offset_s: float  # receive − stamp (0 with a shared clock)
    publisher: str = ""  # the locked publisher ("" = one that gives no source info)
    publisher_recv_s: float = -math.inf  # its last frame, accepted or not
    # (seq, stamp, offset, recv, publisher) of the contradicting frames that may re-lock it
    run: list[tuple[int, float, float, float, str]] = field(default_factory=list)
    rival: str = ""  # what the second stream claiming the source is, in words
    rival_recv_s: float = -math.inf  # its last frame
    last_drop: str = ""
    last_drop_recv_s: float = -math.inf
    last_accept_recv_s: float = -math.inf


MAX_FOREIGN_NAMES = 16  # unlisted drones whose telemetry gets a log line of its own
FLYING_STATES = frozenset({"TAKEOFF", "FOLLOW", "HOLD", "LANDING"})  # a daemon in these flies its drone


@dataclass
class _Neighbour:
    """What this daemon knows of another drone: its body, rank and its daemon's telemetry."""

    name: str  # its drone name (its body name when unlisted)
    body: str  # its mocap rigid body
    rank: int  # index in the sorted site names; -1: not listed
    setpoint: np.ndarray | None = None  # (3,) its last sent velocity command [m/s]
    setpoint_recv_s: float = -math.inf  # receive time of the telemetry that carried it
    commanding: bool = False  # its latest telemetry carried a setpoint
    tel_seq: int = -1
    tel_recv_s: float = -math.inf
    state: str | None = None  # its daemon's state, from its latest telemetry
    vanished: bool = False
    # its latest telemetry says the person floor held its command: it is not taking its half of
    # a pair's correction, so this drone takes the whole (not sharing)
    floor_held: bool = False
    braking: bool = False  # its latest telemetry listed a drone guard (DRONE_GUARDS)


_KIND_CODE = {"human": 0, "pedestrian": 1, "drone": 2, "obstacle": 3}
DRONE_GUARDS = ("drone_limit", "drone_escape")  # the names of the drone guards in Telemetry.guards
_ch = itertools.chain.from_iterable


def _shape_params(shape: Cylinder | Box | None) -> tuple[int, tuple[float, float, float, float]]:
    """(kind, parameters) of an obstacle's geometry: cylinder (radius, height, 0, 0), box (size x,
    y, z, bottom height)."""
    if isinstance(shape, Cylinder):
        return _CYLINDER, (shape.radius_m, shape.height_m, 0.0, 0.0)
    if isinstance(shape, Box):
        return _BOX, (*shape.size_m, shape.bottom_m)
    return _NO_SHAPE, (0.0, 0.0, 0.0, 0.0)


@dataclass
class _Layout:
    """What a frame's list of (name, kind, valid) maps to; rebuilt only when that list changes
    (a live mocap system sends the same bodies in the same order frame after frame)."""

    key: tuple
    keep: list[int] | None  # body indices of the valid bodies, None when all are valid
    n_invalid: int
    slots: np.ndarray  # slot of each kept body
    where: slice | np.ndarray  # ``slots`` as a slice when they are consecutive (views, not copies)
    obstacles: list[tuple[int, int]]  # (body index, slot) of the kept obstacles
    drone_body: int | None  # body index of the drone, if kept
    human_kept: bool


@dataclass
class Tracker:
    """Per-body state lives in arrays indexed by a slot per body name, so one frame of many bodies
    is one vectorized update (the frame that triggers a control tick is on its latency path)."""

    human_name: str = "human"
    drone_name: str = "drone1"
    history_dt_s: float = 0.4
    history_len: int = 6
    velocity_tau_s: float = 0.08
    max_speed_mps: float = 15.0
    clock: str = "shared"
    max_stamp_offset_s: float = 0.5
    max_seq_jump: int = 10_000
    max_frame_rate_hz: float = 2000.0
    publisher_silence_s: float = 0.5
    resync_frames: int = 3
    sources: tuple[str, ...] = ()  # the sources frames are taken from; () = any
    max_position_m: float = 1000.0
    # other drones (module docstring): every drone of the site, this one (own_drone) included
    site_drones: tuple[str, ...] = ()
    own_drone: str = ""  # this drone's name in site_drones
    drone_bodies: dict[str, str] = field(default_factory=dict)  # name → mocap body (default: the name)
    drone_timeout_s: float = 0.3  # a neighbour's pose older than this is not where it is [s]
    telemetry_timeout_s: float = 0.3  # a neighbour's setpoint older than this: it does not share [s]
    margin_rate_mps: float = 1.0
    margin_max_m: float = 1.0
    vanished_hold_s: float = 10.0
    in_air_height_m: float = 0.3
    counters: Counters = field(default_factory=Counters)
    last_seq: int = -1
    last_frame_stamp_s: float | None = None
    last_frame_recv_s: float | None = None
    drone_orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, not {self.clock!r}")
        self._sources: dict[str, _Source] = {}
        self._warn = RateLimitedLog(log, LOG_EVERY_S)
        self._hist_keep_s = (self.history_len + 2) * self.history_dt_s
        # Human floor history (t, x, y), oldest first, in rows [_h0, _h0 + _hn) of a buffer with
        # one spare row after the end for the current pose (see human_history).
        self._hbuf = np.zeros((16 * (self.history_len + 2) + 1, 3))
        self._h0 = self._hn = 0
        self._slot: dict[str, int] = {}
        self._names: list[str] = []
        self._kinds: list[str] = []
        self._shapes: list[Cylinder | Box | None] = []
        self._layout: _Layout | None = None
        self._alloc(16)
        if self.site_drones and self.own_drone not in self.site_drones:
            raise ValueError(f"own_drone {self.own_drone!r} is not in site_drones {self.site_drones}")
        ranks = {name: k for k, name in enumerate(sorted(self.site_drones))}
        self.own_rank = ranks.get(self.own_drone, 0)
        self._listed = {n: _Neighbour(n, self.drone_bodies.get(n, n), ranks[n])
                        for n in sorted(self.site_drones) if n != self.own_drone}
        self._listed_bodies = {nb.body for nb in self._listed.values()}
        self._unlisted: dict[str, _Neighbour] = {}  # drone bodies of no listed drone, by body name
        self.neighbour_report: list[Neighbour] = []  # as of the last scene()
        self._foreign: set[str] = set()

    def _alloc(self, n: int) -> None:
        old = len(getattr(self, "_stamp", ()))

        def grow(a, fill, shape=()):
            out = np.full((n, *shape), fill, dtype=float)
            if old:
                out[:old] = a
            return out

        self._pos = grow(getattr(self, "_pos", None), 0.0, (3,))
        self._vel = grow(getattr(self, "_vel", None), 0.0, (3,))
        self._stamp = grow(getattr(self, "_stamp", None), -math.inf)
        self._recv = grow(getattr(self, "_recv", None), -math.inf)
        self._moved = grow(getattr(self, "_moved", None), -math.inf)  # stamp of the last change
        self._seen = grow(getattr(self, "_seen", None), -math.inf)  # recv of the last frame with it
        self._invalid = grow(getattr(self, "_invalid", None), -math.inf)  # … flagged invalid
        self._glitch = grow(getattr(self, "_glitch", None), 0.0)
        self._code = grow(getattr(self, "_code", None), -1.0)
        self._shape_kind = grow(getattr(self, "_shape_kind", None), float(_NO_SHAPE))
        self._shape_par = grow(getattr(self, "_shape_par", None), 0.0, (4,))

    def _slot_of(self, name: str, kind: str) -> int:
        i = self._slot.get(name)
        if i is None:
            i = len(self._names)
            if i >= len(self._stamp):
                self._alloc(2 * len(self._stamp))
            self._slot[name] = i
            self._names.append(name)
            self._kinds.append(kind)
            self._shapes.append(None)
        elif self._kinds[i] != kind:  # a body that changes kind starts a fresh track
            self._kinds[i] = kind
            self._stamp[i] = -math.inf
            self._shapes[i] = None
            self._shape_kind[i] = _NO_SHAPE
        self._code[i] = _KIND_CODE[kind]
        return i

    def _layout_of(self, bodies: list, key: tuple) -> _Layout:
        keep = [k for k, (_, _, ok) in enumerate(key) if ok]
        slots = np.array([self._slot_of(bodies[k].name, bodies[k].kind) for k in keep], dtype=np.intp)
        n = len(slots)
        consecutive = n > 0 and bool(np.all(slots == np.arange(slots[0], slots[0] + n)))
        drone = [k for k in keep if bodies[k].name == self.drone_name]
        return _Layout(
            key=key, keep=None if n == len(bodies) else keep, n_invalid=len(bodies) - n, slots=slots,
            where=slice(int(slots[0]), int(slots[0]) + n) if consecutive else slots,
            obstacles=[(k, int(slots[j])) for j, k in enumerate(keep) if bodies[k].kind == "obstacle"],
            drone_body=drone[0] if drone else None,
            human_kept=any(bodies[k].name == self.human_name for k in keep),
        )

    # ------------------------------------------------------------------ ingest
    def _drop(self, reason: str, frame: MocapFrame, recv_s: float, src: _Source | None) -> bool:
        name = f"dropped_{reason}"
        setattr(self.counters, name, getattr(self.counters, name) + 1)
        if src is not None:
            src.last_drop, src.last_drop_recv_s = reason, recv_s
        self._log(reason, recv_s, f"mocap frame dropped: {DROP_REASONS[reason]} (source {frame.source!r}, "
                                  f"seq {frame.seq}, stamp {frame.stamp_s:.3f} s, received {recv_s:.3f} s)")
        return False

    def _log(self, what: str, now_s: float, line: str) -> None:
        """One warning per ``what`` at most every LOG_EVERY_S, saying how many were not logged."""
        self._warn.warn(what, line, now_s)

    def _consistent(self, seq: int, stamp: float, offset: float, ref_seq: int, ref_stamp: float,
                    ref_offset: float) -> str:
        """'' when (seq, stamp, offset) can follow the reference, else the drop reason."""
        if seq <= ref_seq:
            return "old"
        if seq - ref_seq > min(self.max_seq_jump, 1 + max(stamp - ref_stamp, 0.0) * self.max_frame_rate_hz):
            return "seq_jump"
        if not stamp > ref_stamp:
            return "stamp_order"
        if self.clock == "per_source" and abs(offset - ref_offset) > self.max_stamp_offset_s:
            return "stamp"
        return ""

    def _trust(self, frame: MocapFrame, recv_s: float, publisher: str) -> bool:
        """The per-source publisher, sequence and clock rules; True when the frame may be used."""
        stamp, seq = frame.stamp_s, frame.seq
        src = self._sources.get(frame.source)
        if not math.isfinite(stamp):
            return self._drop("nonfinite", frame, recv_s, src)
        offset = recv_s - stamp
        if self.clock == "shared":
            if abs(offset) > self.max_stamp_offset_s:  # never re-locked: the clock is this host's
                return self._drop("stamp", frame, recv_s, src)
            offset = 0.0
        if src is None:
            if self.sources and frame.source not in self.sources:
                return self._drop("foreign", frame, recv_s, None)
            log.warning("new mocap source %r (publisher %s, %d bodies): its frames are used from now on",
                        frame.source, publisher or "without source info", len(frame.bodies))
            self._sources[frame.source] = _Source(seq, stamp, offset, publisher=publisher,
                                                  publisher_recv_s=recv_s, last_accept_recv_s=recv_s)
            self.counters.sources = len(self._sources)
            return True
        if publisher != src.publisher:
            if recv_s - src.publisher_recv_s < self.publisher_silence_s:
                self._contest(src, frame, recv_s, f"a second publisher {publisher or '(no source info)'!r} "
                                                  f"beside {src.publisher or '(no source info)'!r}")
                return self._drop("publisher", frame, recv_s, src)
            why = "publisher"  # the locked one fell silent: a restarted bridge must prove itself
        else:
            src.publisher_recv_s = recv_s
            why = self._consistent(seq, stamp, offset, src.seq, src.stamp_s, src.offset_s)
            if not why:
                src.seq, src.stamp_s, src.last_accept_recv_s = seq, stamp, recv_s
                if self.clock == "per_source":  # follow slow drift between the two clocks
                    src.offset_s += 0.01 * (offset - src.offset_s)
                return True
            if (seq <= src.seq and stamp <= src.stamp_s
                    and abs(offset - src.offset_s) <= self.max_stamp_offset_s):
                return self._drop(why, frame, recv_s, src)  # late (a repeat, a reordering): no claim
        run = src.run
        if run and (recv_s - run[-1][3] > RUN_GAP_S or run[-1][4] != publisher
                    or self._consistent(seq, stamp, offset, *run[-1][:3])):
            run.clear()
        run.append((seq, stamp, offset, recv_s, publisher))
        if len(run) < self.resync_frames:
            return self._drop(why, frame, recv_s, src)
        del run[:-self.resync_frames]  # bounded: only the newest matter
        if src.last_accept_recv_s >= run[0][3]:
            # the locked stream went on while this one ran beside it: two streams, one source
            self._contest(src, frame, recv_s, "two interleaved streams with one publisher id "
                                              f"(sequences near {src.seq} and {seq})")
            return self._drop(why, frame, recv_s, src)
        if why in ("seq_jump", "publisher") and (jump := self._space_jump(frame, recv_s)):
            self._log("space", recv_s, f"mocap source {frame.source!r} not re-synchronised: {jump} "
                                       f"({DROP_REASONS[why]})")
            return self._drop(why, frame, recv_s, src)
        # A consistent run of rejected frames: the source restarted or really jumped.
        self.counters.resyncs += 1
        offsets = sorted(r[2] for r in run)
        log.warning("mocap source %r re-synchronised after %d consistent frames: sequence %d → %d (%s)",
                    frame.source, len(run), src.seq, seq, DROP_REASONS[why])
        src.seq, src.stamp_s, src.offset_s = seq, stamp, offsets[len(offsets) // 2]
        src.publisher, src.publisher_recv_s = publisher, recv_s
        src.last_accept_recv_s = recv_s
        run.clear()
        return True

    def _contest(self, src: _Source, frame: MocapFrame, recv_s: float, what: str) -> None:
        """A second stream claims ``frame.source``: one alarm per episode (see :meth:`alarm`)."""
        if recv_s - src.rival_recv_s >= self.publisher_silence_s:
            self.counters.contested += 1
            log.error("mocap source %r claimed by two streams: %s; the second one's frames are dropped "
                      "(alarm until it has been silent for %g s)", frame.source, what,
                      self.publisher_silence_s)
        src.rival, src.rival_recv_s = what, recv_s

    def _space_jump(self, frame: MocapFrame, recv_s: float) -> str:
        """'' when every body of ``frame`` is within reach of its track (``max_speed_mps`` over
        the receive time since the track's last pose, + ``SPACE_SLACK_M``), else the worst jump."""
        worst, text = 0.0, ""
        for b in frame.bodies:
            i = self._slot.get(b.name)
            if i is None or self._stamp[i] == -math.inf:
                continue
            d = math.dist(b.position, self._pos[i])
            dt = max(recv_s - float(self._recv[i]), 0.0)
            excess = d - (self.max_speed_mps * dt + SPACE_SLACK_M)
            if excess > worst:  # NaN compares False: a bad body is the body filter's business
                worst, text = excess, f"body {b.name!r} would jump {d:.2f} m in {dt:.3f} s"
        return text

    def alarm(self, now_s: float) -> str:
        """Why the mocap input is contested now ('' when it is not): two streams claimed one
        source within the last ``publisher_silence_s``."""
        for name, src in self._sources.items():
            if now_s - src.rival_recv_s < self.publisher_silence_s:
                return f"mocap source {name!r} claimed by two streams: {src.rival}"
        return ""

    def ingest(self, frame: MocapFrame, recv_s: float, publisher: str = "",
               key_source: str | None = None) -> bool:
        """Take one frame (from ``publisher``: its Zenoh source info, "" = none; on the key of
        source ``key_source``, None = not from a mocap key); return False (and count why) when it
        is dropped."""
        self.counters.frames += 1
        if key_source is not None and key_source != frame.source:
            return self._drop("source_key", frame, recv_s, None)
        if not self._trust(frame, recv_s, publisher):
            return False
        bodies = frame.bodies
        nb = len(bodies)
        # position and orientation of every body in one array call
        rows = np.fromiter(_ch([b.position + b.orientation for b in bodies]), float, 7 * nb).reshape(nb, 7)
        a = np.abs(rows)  # a NaN compares False: not ok
        ok = (a[:, :3] <= self.max_position_m).all(axis=1) & (a[:, 3:] <= 1.1).all(axis=1)
        q = np.where(ok[:, None], rows[:, 3:], 0.0)  # no overflow: only |q| ≤ 1.1 is squared
        q2 = (q * q).sum(axis=1)
        ok &= (q2 >= 0.81) & (q2 <= 1.21)
        n_bad = nb - int(ok.sum())
        if n_bad:
            self.counters.bad_bodies += n_bad
            bad = [bodies[k].name for k in np.flatnonzero(~ok)[:3]]
            self._log("bad_body", recv_s, f"mocap bodies left out of a frame: {', '.join(bad)}"
                                          f"{' …' if n_bad > 3 else ''} (non-finite or implausible"
                                          f" position or orientation; source {frame.source!r})")
            if n_bad == nb and nb:
                return self._drop("empty", frame, recv_s, self._sources.get(frame.source))
        self.last_seq = frame.seq
        self.last_frame_stamp_s = frame.stamp_s
        self.last_frame_recv_s = recv_s
        self.counters.accepted += 1
        key = tuple([(b.name, b.kind, b.valid and bool(ok[k])) for k, b in enumerate(bodies)])
        lay = self._layout
        if lay is None or lay.key != key:
            lay = self._layout = self._layout_of(bodies, key)
        if lay.n_invalid:
            self.counters.invalid_bodies += lay.n_invalid - n_bad
            for k, (name, kind, good) in enumerate(key):
                if not good and ok[k]:
                    i = self._slot_of(name, kind)
                    self._invalid[i] = self._seen[i] = recv_s
        if not len(lay.slots):
            return True
        pos = rows[:, :3] if lay.keep is None else rows[lay.keep, :3]
        self._update(lay, pos, frame.stamp_s, recv_s)
        for k, i in lay.obstacles:
            shape = bodies[k].shape
            if shape != self._shapes[i] or self._shape_kind[i] == _NO_SHAPE:
                self._shapes[i] = shape
                kind, par = _shape_params(shape)
                self._shape_kind[i] = kind
                self._shape_par[i] = par
        if lay.drone_body is not None:
            self.drone_orientation = bodies[lay.drone_body].orientation
        h = self._slot.get(self.human_name)
        if lay.human_kept and self._stamp[h] == frame.stamp_s:
            self._record_history(frame.stamp_s, self._pos[h])
        return True

    def _update(self, lay: _Layout, p: np.ndarray, stamp_s: float, recv_s: float) -> None:
        idx = lay.where
        dt = stamp_s - self._stamp[idx]
        fresh = ~(dt <= RESET_GAP_S)  # new body, or unseen too long: no velocity across the gap
        moved = ~fresh & (dt > 0)
        safe_dt = np.where(moved, dt, 1.0)
        old_pos, vel, g = self._pos[idx], self._vel[idx], self._glitch[idx]
        raw_v = (p - old_pos) / safe_dt[:, None]
        speed = np.sqrt((raw_v * raw_v).sum(axis=1))
        # A glitch (marker swap, reflection) is ignored; three in a row: the body really moved.
        glitch = moved & (speed > self.max_speed_mps) & (g < 3)
        take = fresh | (moved & ~glitch)
        smooth = moved & ~glitch & (g == 0)
        a = 1.0 - np.exp(-safe_dt / self.velocity_tau_s)
        new_vel = np.where(smooth[:, None], vel + a[:, None] * (raw_v - vel), 0.0)
        take_c = take[:, None]
        self._seen[idx] = recv_s
        stale = ~fresh & ~(dt > 0)
        if stale.any():  # another source already gave a newer pose of these bodies
            self.counters.stale_bodies += int(stale.sum())
        changed = take & (fresh | (p != old_pos).any(axis=1))
        self._moved[idx] = np.where(changed, stamp_s, self._moved[idx])
        self._vel[idx] = np.where(take_c, new_vel, vel)
        self._pos[idx] = np.where(take_c, p, old_pos)
        self._stamp[idx] = np.where(take, stamp_s, self._stamp[idx])
        self._recv[idx] = np.where(take, recv_s, self._recv[idx])
        self._glitch[idx] = np.where(glitch, g + 1, np.where(take, 0.0, g))
        if glitch.any():
            self.counters.glitches += int(glitch.sum())
        if lay.human_kept and fresh.any():
            h = self._slot[self.human_name]
            if h in lay.slots[fresh]:
                self._h0 = self._hn = 0  # a fresh human track: no history across the gap

    def _record_history(self, stamp_s: float, p: np.ndarray) -> None:
        n, h0 = self._hn, self._h0
        if n and stamp_s - self._hbuf[h0 + n - 1, 0] < self.history_dt_s / 8:
            return
        if h0 + n + 1 >= len(self._hbuf):  # full: move the live rows to the front (amortised)
            self._hbuf[:n] = self._hbuf[h0:h0 + n]
            h0 = self._h0 = 0
        self._hbuf[h0 + n] = (stamp_s, p[0], p[1])
        n += 1
        while stamp_s - self._hbuf[h0, 0] > self._hist_keep_s:
            h0 += 1
            n -= 1
        self._h0, self._hn = h0, n

    # ------------------------------------------------------------------ queries
    def _track(self, i: int) -> Track:
        return Track(self._names[i], self._kinds[i], self._pos[i].copy(), self._vel[i].copy(),
                     float(self._stamp[i]), float(self._recv[i]), self._shapes[i], int(self._glitch[i]))

    @property
    def tracks(self) -> dict[str, Track]:
        """Snapshot of every body's track, by name."""
        return {n: self._track(i) for n, i in self._slot.items() if self._stamp[i] > -math.inf}

    def age_s(self, name: str, now_s: float) -> float:
        i = self._slot.get(name)
        return math.inf if i is None else now_s - float(self._recv[i])

    def frozen_s(self, name: str) -> float:
        """How long (source time) the body's accepted pose has stayed bit-identical: real
        mocap always has noise, so a moving body (a drone in flight) frozen for long is a
        frozen source, not a still body."""
        i = self._slot.get(name)
        if i is None or self._stamp[i] == -math.inf:
            return 0.0
        return float(self._stamp[i] - self._moved[i])

    def stale_cause(self, name: str, now_s: float) -> str:
        """Why a body's pose is not fresh, in words (for the supervisor's reason)."""
        i = self._slot.get(name)
        frames_age = math.inf if self.last_frame_recv_s is None else now_s - self.last_frame_recv_s
        drops = [s for s in self._sources.values() if s.last_drop_recv_s > s.last_accept_recv_s]
        if drops:
            s = max(drops, key=lambda s: s.last_drop_recv_s)
            total = sum(getattr(self.counters, f"dropped_{r}") for r in DROP_REASONS)
            return f"mocap frames rejected: {DROP_REASONS[s.last_drop]} ({total} dropped so far)"
        if i is None:
            if frames_age == math.inf:
                return "no mocap frame received yet"
            return f"body {name!r} is in no mocap frame"
        if self._seen[i] < (self.last_frame_recv_s or -math.inf):
            return f"body {name!r} missing from the mocap frames"
        if self._invalid[i] > self._recv[i]:
            return f"body {name!r} flagged untracked by the mocap system"
        if frames_age > 0.5:
            return f"no mocap frame for {frames_age:.1f} s"
        return f"body {name!r} not updated for {now_s - float(self._recv[i]):.1f} s"

    @property
    def human(self) -> Track | None:
        i = self._slot.get(self.human_name)
        return None if i is None or self._stamp[i] == -math.inf else self._track(i)

    @property
    def drone(self) -> Track | None:
        i = self._slot.get(self.drone_name)
        return None if i is None or self._stamp[i] == -math.inf else self._track(i)

    def position_of(self, name: str) -> np.ndarray | None:
        """The latest position of a body (a read-only view, no Track built), or None if unseen."""
        i = self._slot.get(name)
        if i is None or self._stamp[i] == -math.inf:
            return None
        v = self._pos[i]
        v.flags.writeable = False  # a view of the tracker's state: look, don't touch
        return v

    def stamp_of(self, name: str) -> float | None:
        """Source stamp of a body's latest accepted pose, or None if unseen."""
        i = self._slot.get(name)
        return None if i is None or self._stamp[i] == -math.inf else float(self._stamp[i])

    def human_history(self) -> np.ndarray:
        """(history_len, 2) floor positions at ``history_dt_s`` spacing, oldest first."""
        i = self._slot.get(self.human_name)
        n, h0 = self._hn, self._h0
        seen = i is not None and self._stamp[i] > -math.inf
        if seen and (n == 0 or self._stamp[i] > self._hbuf[h0 + n - 1, 0]):
            # end exactly at the latest pose: it goes in the spare row, not into the history
            self._hbuf[h0 + n] = (self._stamp[i], self._pos[i, 0], self._pos[i, 1])
            n += 1
        h = self._hbuf[h0:h0 + n]
        return resample_history(h[:, 0], h[:, 1:], self.history_dt_s, self.history_len)

    def scene(self, now_s: float) -> Scene | None:
        """The controller's Scene (no batch dims), or None until human and drone are seen; the
        other drones' part of it is also reported in :attr:`neighbour_report`."""
        h, d = self._slot.get(self.human_name), self._slot.get(self.drone_name)
        own = None if d is None or self._stamp[d] == -math.inf else self._pos[d]
        drones = self._neighbours(now_s, own)
        if h is None or own is None or self._stamp[h] == -math.inf:
            return None
        n = len(self._names)
        live = (now_s - self._recv[:n]) <= PEOPLE_TIMEOUT_S
        live[h] = live[d] = False
        for body in self._listed_bodies:  # a drone is never a person or an obstacle
            if (i := self._slot.get(body)) is not None:
                live[i] = False
        code = self._code[:n]
        is_person = live & (code <= 1)
        obstacle = live & (code == 3)
        pos = self._pos[:n]
        cylinders, boxes = obstacles_from_bodies(pos, self._shape_kind[:n], self._shape_par[:n], obstacle)
        return build_scene(
            drone_pos=self._pos[d].copy(), drone_vel=self._vel[d].copy(),
            human_pos=self._pos[h].copy(), human_vel=self._vel[h].copy(),
            human_history=self.human_history(),
            people_pos=pos[is_person], people_vel=self._vel[:n][is_person],
            cylinders=cylinders, boxes=boxes, **drones,
        )

    # ------------------------------------------------------------------ other drones
    def neighbour_telemetry(self, drone: str, tel: Telemetry | None, recv_s: float, error: str = "") -> bool:
        """Take drone ``drone``'s telemetry (from its key ``asfm/<site>/<drone>/telemetry``;
        ``tel`` None with ``error`` when it did not decode); False (counted, logged once per cause)
        when it is not used (module docstring)."""
        nb = self._listed.get(drone)
        if nb is None:
            if drone == self.own_drone:
                return False
            self.counters.neighbour_foreign += 1
            listed = ", ".join(self.site_drones) or "none"
            if len(self._foreign) < MAX_FOREIGN_NAMES:  # a line per name, for a bounded number of them
                self._foreign.add(drone)
            self._log(f"foreign:{drone}" if drone in self._foreign else "foreign", recv_s,
                      f"telemetry of drone {drone!r} ignored: it is not in drones.names ({listed}); a daemon "
                      "flying it on this site is not flown with: list every drone on every daemon")
            return False
        if tel is None:
            return self._bad_telemetry(drone, error, recv_s)
        if tel.source != drone:  # says it is another drone's, or nobody's: not this drone's daemon
            self.counters.neighbour_impostor += 1
            self._log(f"impostor:{drone}", recv_s,
                      f"telemetry on the key of drone {drone!r} not used: its source is {tel.source!r}, not "
                      f"{drone!r} (another drone's telemetry on this key, or a daemon too old to say)")
            return False
        if tel.seq <= nb.tel_seq and recv_s - nb.tel_recv_s <= self.telemetry_timeout_s:
            self.counters.neighbour_old += 1
            self._log(f"old:{drone}", recv_s,
                      f"telemetry of drone {drone!r} dropped: sequence {tel.seq} is not after its last "
                      f"({nb.tel_seq}): a repeat, a replay or a reordering")
            return False
        v = None
        if tel.setpoint is not None:
            v = np.array(tel.setpoint.velocity, dtype=float)
            if not (np.isfinite(v).all() and float(np.sqrt(v @ v)) <= self.max_speed_mps):
                return self._bad_telemetry(drone, f"setpoint velocity {tel.setpoint.velocity} is non-finite "
                                                  f"or faster than {self.max_speed_mps:g} m/s", recv_s)
        nb.tel_seq, nb.tel_recv_s, nb.state = tel.seq, recv_s, tel.state
        nb.commanding = v is not None
        nb.floor_held = "separation_floor" in tel.guards
        nb.braking = any(g in tel.guards for g in DRONE_GUARDS)
        if v is not None:
            nb.setpoint, nb.setpoint_recv_s = v, recv_s
        self.counters.neighbour_telemetry += 1
        return True

    def knows_drone(self, drone: str) -> bool:
        """Is ``drone`` one of the other drones of ``site_drones`` (whose telemetry is used)?"""
        return drone in self._listed

    def _bad_telemetry(self, drone: str, why: str, recv_s: float) -> bool:
        self.counters.neighbour_bad += 1
        self._log(f"bad:{drone}:{ratelog.without_figures(why)}", recv_s,
                  f"telemetry of drone {drone!r} not used: {why}")
        return False

    def _neighbour_list(self) -> list[_Neighbour]:
        """The listed neighbours (name order), then drone bodies of no listed drone (body order)."""
        for i in np.flatnonzero(self._code[:len(self._names)] == _KIND_CODE["drone"]):
            body = self._names[i]
            if body != self.drone_name and body not in self._listed_bodies and body not in self._unlisted:
                log.warning("mocap body %r is a drone not in drones.names: avoided as a drone that does not "
                            "share the corrections (no daemon of this site flies it with this one)", body)
                self._unlisted[body] = _Neighbour(body, body, -1)
        if not self._unlisted:
            return list(self._listed.values())
        return [*self._listed.values(), *(self._unlisted[b] for b in sorted(self._unlisted))]

    def _neighbours(self, now_s: float, own: np.ndarray | None) -> dict[str, np.ndarray]:
        """The Scene's ``drones_*`` (none when the site has no other drone) and
        :attr:`neighbour_report` (module docstring)."""
        nbs = self._neighbour_list()
        if not nbs:
            self.neighbour_report = []
            return {}
        D = len(nbs)
        pos, vel, sp = np.zeros((D, 3)), np.zeros((D, 3)), np.zeros((D, 3))
        mask, sharing = np.zeros(D, bool), np.zeros(D, bool)
        margin, rank = np.zeros(D), np.zeros(D)
        report = []
        extra_rank = max(len(self.site_drones), 1)  # unlisted drones rank after every listed one
        for k, nb in enumerate(nbs):
            rank[k] = nb.rank if nb.rank >= 0 else extra_rank + k
            i = self._slot.get(nb.body)
            tracked = i is not None and self._stamp[i] > -math.inf and (
                self._code[i] == _KIND_CODE["drone"] or nb.rank >= 0)
            age = now_s - float(self._recv[i]) if tracked else math.inf
            # in the air: last seen above in_air_height_m, or its daemon says it flies it (a recent word:
            # a daemon that stopped long ago says nothing of a drone now standing on the floor)
            told = nb.state in FLYING_STATES and now_s - nb.tel_recv_s <= self.vanished_hold_s
            flying = told or (tracked and float(self._pos[i, 2]) > self.in_air_height_m)
            fresh = age <= self.drone_timeout_s
            held = not fresh and tracked and flying and age <= self.vanished_hold_s
            if held and not nb.vanished:
                self.counters.neighbour_vanished += 1
                p = self._pos[i]
                self._log(f"vanished:{nb.name}", now_s,
                          f"drone {nb.name!r} gone from the mocap while flying (last seen {age:.1f} s ago at "
                          f"({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m): avoided there for "
                          f"{self.vanished_hold_s:g} s after it was last seen")
            elif nb.vanished and not held:
                log.info("drone %r %s", nb.name, "back in the mocap" if fresh else
                         f"no longer held where it was last seen ({age:.0f} s ago)")
            nb.vanished = held
            present = fresh or held
            tel_age = now_s - nb.setpoint_recv_s
            share = bool(present and not held and nb.rank >= 0 and nb.commanding
                         and takes_its_half(nb.floor_held, nb.braking)
                         and tel_age <= self.telemetry_timeout_s)
            if present:
                mask[k] = True
                pos[k] = self._pos[i]
                if fresh:
                    vel[k] = self._vel[i]
                if share:
                    sharing[k], sp[k] = True, nb.setpoint
                elif flying and self.margin_rate_mps > 0.0:  # (0 · ∞ would be NaN)
                    margin[k] = min(self.margin_max_m, self.margin_rate_mps * max(tel_age, age))
            dist = (float(np.sqrt(((pos[k] - own) ** 2).sum())) if present and own is not None else None)
            report.append(Neighbour(
                name=nb.name, rank=nb.rank, present=present, distance_m=dist, sharing=bool(share),
                telemetry_age_s=tel_age if math.isfinite(tel_age) else None, margin_m=float(margin[k]),
                vanished=held, state=nb.state))
        self.neighbour_report = report
        return dict(drones_pos=pos, drones_vel=vel, drones_mask=mask, drones_setpoint=sp,
                    drones_sharing=sharing, drones_rank=rank, own_rank=np.asarray(float(self.own_rank)),
                    drones_margin_m=margin)

    def nearest_drone_m(self) -> float | None:
        """Centre distance [m] to the nearest present other drone, as of the last :meth:`scene`."""
        d = [n.distance_m for n in self.neighbour_report if n.distance_m is not None]
        return min(d) if d else None
