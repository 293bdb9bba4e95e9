"""Tracker: validated latest poses, robust velocities and the human's resampled history.

Everything the daemon knows of the world passes through :meth:`Tracker.ingest`, which never
raises on bad data: a frame with an older or repeated sequence number, or with any non-finite
number, is dropped whole and counted; a single body jumping faster than ``max_speed_mps``
(a mocap glitch: marker swap, reflection) is ignored for that frame and counted.

Velocity: first-order low-pass of finite differences over *source* timestamps,
v ← v + (1 − e^(−Δt/τ)) (Δp/Δt − v), τ = ``velocity_tau_s`` (mocap noise of a few mm at
120–240 Hz gives finite differences with tenths of m/s of noise; τ = 80 ms cuts that by ~5×
for 80 ms of lag).

Human history: floor positions stored every ``history_dt_s / 8`` and linearly resampled at the
predictor's step ending at the latest sample (padded with the oldest position while the
track is young, i.e. a standing start).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from asfm.schemas import Box, Cylinder, MocapFrame

from .controller import Scene

RESET_GAP_S = 0.5  # a body unseen this long starts a fresh track (no velocity across the gap)
PEOPLE_TIMEOUT_S = 1.0  # other bodies unseen this long are forgotten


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
    dropped_old: int = 0
    dropped_nonfinite: int = 0
    glitches: int = 0
    invalid_bodies: int = 0
    decode_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


_KIND_CODE = {"human": 0, "pedestrian": 1, "drone": 2, "obstacle": 3}


def _shape_rows(pos: np.ndarray, shape: Cylinder | Box | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Obstacle geometry in the controller's layout: cylinder [x, y, r, h] or box [min xyz, max xyz]."""
    if isinstance(shape, Cylinder):
        return np.array([pos[0], pos[1], shape.radius_m, shape.height_m]), None
    if isinstance(shape, Box):
        sx, sy, sz = shape.size_m
        return None, np.array([pos[0] - sx / 2, pos[1] - sy / 2, 0.0, pos[0] + sx / 2, pos[1] + sy / 2, sz])
    return None, None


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
    counters: Counters = field(default_factory=Counters)
    last_seq: int = -1
    last_frame_stamp_s: float | None = None
    last_frame_recv_s: float | None = None
    drone_orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        self._hist: deque[tuple[float, float, float]] = deque()
        self._hist_keep_s = (self.history_len + 2) * self.history_dt_s
        self._slot: dict[str, int] = {}
        self._names: list[str] = []
        self._kinds: list[str] = []
        self._shapes: list[Cylinder | Box | None] = []
        self._cyl_rows: list[np.ndarray | None] = []
        self._box_rows: list[np.ndarray | None] = []
        self._alloc(16)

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
        self._glitch = grow(getattr(self, "_glitch", None), 0.0)
        self._code = grow(getattr(self, "_code", None), -1.0)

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
            self._cyl_rows.append(None)
            self._box_rows.append(None)
        elif self._kinds[i] != kind:  # a body that changes kind starts a fresh track
            self._kinds[i] = kind
            self._stamp[i] = -math.inf
        self._code[i] = _KIND_CODE[kind]
        return i

    # ------------------------------------------------------------------ ingest
    def ingest(self, frame: MocapFrame, recv_s: float) -> bool:
        """Take one frame; return False (and count why) when it is dropped."""
        self.counters.frames += 1
        if frame.seq <= self.last_seq:
            self.counters.dropped_old += 1
            return False
        bodies = frame.bodies
        pos = np.array([b.position for b in bodies], dtype=float).reshape(-1, 3)
        quat = np.array([b.orientation for b in bodies], dtype=float).reshape(-1, 4)
        if not (math.isfinite(frame.stamp_s) and np.isfinite(pos).all() and np.isfinite(quat).all()):
            self.counters.dropped_nonfinite += 1
            return False
        self.last_seq = frame.seq
        self.last_frame_stamp_s = frame.stamp_s
        self.last_frame_recv_s = recv_s
        self.counters.accepted += 1
        keep = [k for k, b in enumerate(bodies) if b.valid]
        self.counters.invalid_bodies += len(bodies) - len(keep)
        if not keep:
            return True
        if len(keep) != len(bodies):
            pos = pos[keep]
        slots = np.array([self._slot_of(bodies[k].name, bodies[k].kind) for k in keep])
        self._update(slots, pos, frame.stamp_s, recv_s)
        for j, k in enumerate(keep):
            b = bodies[k]
            i = slots[j]
            if b.kind == "obstacle" and (b.shape != self._shapes[i] or self._cyl_rows[i] is None
                                         and self._box_rows[i] is None):
                self._shapes[i] = b.shape
                self._cyl_rows[i], self._box_rows[i] = _shape_rows(self._pos[i], b.shape)
            if b.name == self.drone_name:
                self.drone_orientation = b.orientation
        h = self._slot.get(self.human_name)
        if h is not None and self._stamp[h] == frame.stamp_s:
            self._record_history(frame.stamp_s, self._pos[h])
        return True

    def _update(self, idx: np.ndarray, p: np.ndarray, stamp_s: float, recv_s: float) -> None:
        dt = stamp_s - self._stamp[idx]
        fresh = ~(dt <= RESET_GAP_S)  # new body, or unseen too long: no velocity across the gap
        moved = ~fresh & (dt > 0)
        safe_dt = np.where(moved, dt, 1.0)
        raw_v = (p - self._pos[idx]) / safe_dt[:, None]
        speed = np.sqrt((raw_v * raw_v).sum(axis=1))
        g = self._glitch[idx]
        # A glitch (marker swap, reflection) is ignored; three in a row: the body really moved.
        glitch = moved & (speed > self.max_speed_mps) & (g < 3)
        take = fresh | (moved & ~glitch)
        a = np.where(g == 0, 1.0 - np.exp(-safe_dt / self.velocity_tau_s), 0.0)
        vel = self._vel[idx]
        new_vel = np.where((moved & ~glitch & (g == 0))[:, None], vel + a[:, None] * (raw_v - vel), 0.0)
        self._vel[idx] = np.where(take[:, None], new_vel, vel)
        self._pos[idx] = np.where(take[:, None], p, self._pos[idx])
        self._stamp[idx] = np.where(take, stamp_s, self._stamp[idx])
        self._recv[idx] = np.where(take, recv_s, self._recv[idx])
        self._glitch[idx] = np.where(glitch, g + 1, np.where(take, 0.0, g))
        n_glitch = int(glitch.sum())
        if n_glitch:
            self.counters.glitches += n_glitch
        h = self._slot.get(self.human_name)
        if h is not None and fresh.any() and h in idx[fresh]:
            self._hist.clear()

    def _record_history(self, stamp_s: float, p: np.ndarray) -> None:
        if not self._hist or stamp_s - self._hist[-1][0] >= self.history_dt_s / 8:
            self._hist.append((stamp_s, float(p[0]), float(p[1])))
            while stamp_s - self._hist[0][0] > self._hist_keep_s:
                self._hist.popleft()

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

    @property
    def human(self) -> Track | None:
        i = self._slot.get(self.human_name)
        return None if i is None or self._stamp[i] == -math.inf else self._track(i)

    @property
    def drone(self) -> Track | None:
        i = self._slot.get(self.drone_name)
        return None if i is None or self._stamp[i] == -math.inf else self._track(i)

    def human_history(self) -> np.ndarray:
        """(history_len, 2) floor positions at ``history_dt_s`` spacing, oldest first."""
        h = np.array(self._hist, dtype=float)
        human = self.human
        if human is not None and human.stamp_s > h[-1, 0]:  # end exactly at the latest pose
            h = np.vstack([h, [human.stamp_s, human.pos[0], human.pos[1]]])
        t_end = h[-1, 0]
        ts = t_end - self.history_dt_s * np.arange(self.history_len - 1, -1, -1)
        # np.interp holds the end values outside the samples: a standing start while young.
        return np.stack([np.interp(ts, h[:, 0], h[:, 1]), np.interp(ts, h[:, 0], h[:, 2])], axis=-1)

    def scene(self, now_s: float) -> Scene | None:
        """The controller's Scene (no batch dims), or None until human and drone are seen."""
        h, d = self._slot.get(self.human_name), self._slot.get(self.drone_name)
        if h is None or d is None or self._stamp[h] == -math.inf or self._stamp[d] == -math.inf:
            return None
        n = len(self._names)
        live = (now_s - self._recv[:n]) <= PEOPLE_TIMEOUT_S
        live[[h, d]] = False
        code = self._code[:n]
        is_person = live & (code <= 1)
        people = self._pos[:n][is_person]
        obst = np.flatnonzero(live & (code == 3))
        cyl = [self._cyl_rows[i] for i in obst if self._cyl_rows[i] is not None]
        box = [self._box_rows[i] for i in obst if self._box_rows[i] is not None]
        return Scene(
            drone_pos=self._pos[d].copy(), drone_vel=self._vel[d].copy(),
            human_pos=self._pos[h].copy(), human_vel=self._vel[h].copy(),
            human_history=self.human_history(),
            people_pos=people, people_mask=np.ones(len(people), dtype=bool),
            cylinders=np.array(cyl, dtype=float).reshape(-1, 4), cylinders_mask=np.ones(len(cyl), dtype=bool),
            boxes=np.array(box, dtype=float).reshape(-1, 6), boxes_mask=np.ones(len(box), dtype=bool),
            people_vel=self._vel[:n][is_person],
        )
