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


def _finite_frame(frame: MocapFrame) -> bool:
    if not math.isfinite(frame.stamp_s):
        return False
    for b in frame.bodies:
        for x in b.position:
            if not math.isfinite(x):
                return False
        for x in b.orientation:
            if not math.isfinite(x):
                return False
    return True


@dataclass
class Tracker:
    human_name: str = "human"
    drone_name: str = "drone1"
    history_dt_s: float = 0.4
    history_len: int = 6
    velocity_tau_s: float = 0.08
    max_speed_mps: float = 15.0
    tracks: dict[str, Track] = field(default_factory=dict)
    counters: Counters = field(default_factory=Counters)
    last_seq: int = -1
    last_frame_stamp_s: float | None = None
    last_frame_recv_s: float | None = None
    drone_orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        self._hist: deque[tuple[float, float, float]] = deque()
        self._hist_keep_s = (self.history_len + 2) * self.history_dt_s

    # ------------------------------------------------------------------ ingest
    def ingest(self, frame: MocapFrame, recv_s: float) -> bool:
        """Take one frame; return False (and count why) when it is dropped."""
        self.counters.frames += 1
        if frame.seq <= self.last_seq:
            self.counters.dropped_old += 1
            return False
        if not _finite_frame(frame):
            self.counters.dropped_nonfinite += 1
            return False
        self.last_seq = frame.seq
        self.last_frame_stamp_s = frame.stamp_s
        self.last_frame_recv_s = recv_s
        self.counters.accepted += 1
        for body in frame.bodies:
            if not body.valid:
                self.counters.invalid_bodies += 1
                continue
            self._update(body.name, body.kind, body.position, body.shape, frame.stamp_s, recv_s)
            if body.name == self.drone_name:
                self.drone_orientation = body.orientation
        return True

    def _update(self, name, kind, position, shape, stamp_s, recv_s) -> None:
        p = np.array(position, dtype=float)
        tr = self.tracks.get(name)
        if tr is None or stamp_s - tr.stamp_s > RESET_GAP_S or tr.kind != kind:
            self.tracks[name] = Track(name, kind, p, np.zeros(3), stamp_s, recv_s, shape)
            if name == self.human_name:
                self._hist.clear()
                self._hist.append((stamp_s, p[0], p[1]))
            return
        dt = stamp_s - tr.stamp_s
        if dt <= 0:
            return
        raw_v = (p - tr.pos) / dt
        if float(np.linalg.norm(raw_v)) > self.max_speed_mps and tr.glitches < 3:
            # A glitch is ignored; three in a row means the body really is elsewhere.
            tr.glitches += 1
            self.counters.glitches += 1
            return
        a = 1.0 - math.exp(-dt / self.velocity_tau_s) if tr.glitches == 0 else 1.0
        tr.vel = tr.vel + a * (raw_v - tr.vel) if tr.glitches == 0 else np.zeros(3)
        tr.glitches = 0
        tr.pos, tr.stamp_s, tr.recv_s, tr.shape = p, stamp_s, recv_s, shape
        if name == self.human_name:
            if stamp_s - self._hist[-1][0] >= self.history_dt_s / 8:
                self._hist.append((stamp_s, p[0], p[1]))
                while self._hist and stamp_s - self._hist[0][0] > self._hist_keep_s:
                    self._hist.popleft()

    # ------------------------------------------------------------------ queries
    def age_s(self, name: str, now_s: float) -> float:
        tr = self.tracks.get(name)
        return math.inf if tr is None else now_s - tr.recv_s

    @property
    def human(self) -> Track | None:
        return self.tracks.get(self.human_name)

    @property
    def drone(self) -> Track | None:
        return self.tracks.get(self.drone_name)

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
        human, drone = self.human, self.drone
        if human is None or drone is None:
            return None
        people, cyl, box = [], [], []
        for tr in self.tracks.values():
            if tr.name in (self.human_name, self.drone_name) or now_s - tr.recv_s > PEOPLE_TIMEOUT_S:
                continue
            if tr.kind in ("pedestrian", "human"):
                people.append(tr.pos)
            elif tr.kind == "obstacle" and isinstance(tr.shape, Cylinder):
                cyl.append((tr.pos[0], tr.pos[1], tr.shape.radius_m, tr.shape.height_m))
            elif tr.kind == "obstacle" and isinstance(tr.shape, Box):
                sx, sy, sz = tr.shape.size_m
                box.append((tr.pos[0] - sx / 2, tr.pos[1] - sy / 2, 0.0, tr.pos[0] + sx / 2,
                            tr.pos[1] + sy / 2, sz))
        return Scene(
            drone_pos=drone.pos, drone_vel=drone.vel, human_pos=human.pos, human_vel=human.vel,
            human_history=self.human_history(),
            people_pos=np.array(people, dtype=float).reshape(-1, 3),
            people_mask=np.ones(len(people), dtype=bool),
            cylinders=np.array(cyl, dtype=float).reshape(-1, 4),
            cylinders_mask=np.ones(len(cyl), dtype=bool),
            boxes=np.array(box, dtype=float).reshape(-1, 6),
            boxes_mask=np.ones(len(box), dtype=bool),
        )
