"""What every mocap bridge shares: body-map lookup + axis conversion into one MocapFrame,
counters and input rate, and the Zenoh sink.

A body the system reports as untracked is published with ``valid = False`` at its last
tracked pose (the origin, identity orientation, if never tracked): its pose in the packet
is meaningless and often not even a unit quaternion, and a receiver must not mistake a
placeholder for a measurement.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from asfm.schemas import Body, MocapFrame, encode

from .axes import Quat, Vec3, converter
from .bodymap import BodyMap

log = logging.getLogger("asfm.mocap")

_ORIGIN = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def _plausible(p: Vec3, q: Quat) -> bool:
    """Finite position, near-unit quaternion (NaN fails every comparison, inf fails the sum)."""
    n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
    return 0.81 <= n2 <= 1.21 and math.isfinite(p[0] + p[1] + p[2])


class FrameBuilder:
    """(mocap name, position, quaternion x y z w, tracked) in the system's frame → MocapFrame in ENU."""

    def __init__(self, body_map: BodyMap, frame: str = "y-up", source: str = "mocap") -> None:
        self.body_map = body_map
        self.convert = converter(frame)
        self.source = source
        self._last: dict[str, tuple[Vec3, Quat]] = {}

    def build(self, seq: int, stamp_s: float,
              poses: Iterable[tuple[str, Vec3, Quat, bool]]) -> MocapFrame:
        bodies = []
        for mocap_name, p, q, tracked in poses:
            spec = self.body_map.lookup(mocap_name)
            if spec is None:
                continue
            p, q = self.convert(p, q)
            valid = tracked and _plausible(p, q)
            if valid:
                self._last[spec.name] = (p, q)
            else:
                p, q = self._last.get(spec.name, _ORIGIN)
            bodies.append(Body(name=spec.name, kind=spec.kind, position=p, orientation=q, valid=valid,
                               shape=spec.shape))
        return MocapFrame(seq=seq, stamp_s=stamp_s, source=self.source, bodies=bodies)


@dataclass
class BridgeStats:
    """Counters of one bridge (read from any thread; written by the bridge's thread only)."""

    packets: int = 0  # datagrams / frames received
    frames: int = 0  # MocapFrames published
    malformed: int = 0  # packets that could not be decoded (skipped)
    dropped: int = 0  # frames missing from the source's frame counter (gaps)
    duplicates: int = 0  # repeated or out-of-order frames (skipped)
    restarts: int = 0  # the source's frame counter started again
    reconnects: int = 0  # the source went silent and was connected again
    waiting: int = 0  # frames received before the source was described (model definitions)
    publish_errors: int = 0
    _t0: float = field(default_factory=time.monotonic)
    _n0: int = 0
    rate_hz: float = 0.0

    def tick_rate(self, now: float) -> float:
        """Input rate since the previous call [Hz]."""
        dt = now - self._t0
        if dt > 0:
            self.rate_hz = (self.packets - self._n0) / dt
        self._t0, self._n0 = now, self.packets
        return self.rate_hz

    def as_dict(self) -> dict[str, float]:
        return {k: v for k, v in vars(self).items() if not k.startswith("_")}

    def line(self) -> str:
        return (f"input {self.rate_hz:.1f} Hz, frames {self.frames}, dropped {self.dropped}, "
                f"malformed {self.malformed}, duplicates {self.duplicates}, restarts {self.restarts}, "
                f"reconnects {self.reconnects}, waiting {self.waiting}")


class ZenohSink:
    """Publishes each MocapFrame (msgpack) on the site's mocap key; counts failures, never raises."""

    def __init__(self, session, key: str, stats: BridgeStats | None = None) -> None:
        self._pub = session.declare_publisher(key)
        self._lock = threading.Lock()
        self.stats = stats

    def __call__(self, frame: MocapFrame) -> None:
        try:
            with self._lock:
                self._pub.put(encode(frame))
        except Exception as exc:  # a closed session during shutdown, a full queue
            if self.stats is not None:
                self.stats.publish_errors += 1
            log.debug("mocap publish failed: %s", exc)


Sink = Callable[[MocapFrame], None]
