"""Mocap faults the simulated feed can inject, each at a chosen time for a chosen duration.

A fault is written ``KIND@START[+DURATION]`` (seconds; START counts from the moment the world
starts walking, i.e. once the drone is up), e.g. ``drone_missing@10+0.3``,
``seq_reset@12``, ``delay@5+3``. A fault without a duration acts once at START (the kinds
marked *once* below) or lasts 1 s. ``asfm sim world --fault ...`` and the tests use them;
README's reliability table lists what the daemon does about each.

=================  ===========================================================================
kind               what the feed does while it is active
=================  ===========================================================================
drone_missing      leaves the drone out of the frames
human_missing      leaves the human out of the frames
human_invalid      flags the human untracked (``valid = false``)
nan                the human's position is NaN
inf                the drone's position is +inf
absurd             the human is 10⁷ m away
bad_quat           the drone's quaternion is (0, 0, 0, 0)
duplicate          every frame is sent twice
out_of_order       frames are sent in swapped pairs
future_stamp       frames are stamped 1000 s in the future
seq_reset          *once*: the sequence starts again at 1 (the source restarted)
seq_jump           *once*: one extra frame with sequence 2⁶² (and true positions)
frozen             every body keeps the values of the frame before the fault (new seq, stamps)
delay              frames are held and released in bursts every 200 ms (stamps unchanged)
garbage            undecodable bytes between the frames
truncated          the frames cut in half (truncated msgpack) instead of whole ones
=================  ===========================================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgspec

from asfm.schemas import Body, MocapFrame, defaults, encode

ONCE = frozenset({"seq_reset", "seq_jump"})
KINDS = frozenset({
    "drone_missing", "human_missing", "human_invalid", "nan", "inf", "absurd", "bad_quat", "duplicate",
    "out_of_order", "future_stamp", "seq_reset", "seq_jump", "frozen", "delay", "garbage", "truncated",
})
DELAY_BURST_S = 0.2
FUTURE_S = 1000.0


class FaultError(ValueError):
    """A fault spec that cannot be parsed; the message names it."""


@dataclass(frozen=True)
class Fault:
    kind: str
    start_s: float
    duration_s: float = 1.0

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s

    @classmethod
    def parse(cls, spec: str) -> Fault:
        """``KIND@START[+DURATION]``."""
        kind, at, when = spec.partition("@")
        if kind not in KINDS:
            raise FaultError(f"fault {spec!r}: unknown kind {kind!r} (one of {', '.join(sorted(KINDS))})")
        if not at:
            raise FaultError(f"fault {spec!r}: expected KIND@START[+DURATION], e.g. {kind}@10+0.5")
        start, plus, dur = when.partition("+")
        try:
            start_s = float(start)
            duration_s = float(dur) if plus else 1.0
        except ValueError:
            raise FaultError(f"fault {spec!r}: START and DURATION are seconds, e.g. {kind}@10+0.5") from None
        if not (math.isfinite(start_s) and start_s >= 0 and math.isfinite(duration_s) and duration_s > 0):
            raise FaultError(f"fault {spec!r}: START must be ≥ 0 and DURATION > 0 (finite)")
        return cls(kind, start_s, duration_s)


def _replace_body(frame: MocapFrame, name: str, **changes) -> MocapFrame:
    bodies = [msgspec.structs.replace(b, **changes) if b.name == name else b for b in frame.bodies]
    return msgspec.structs.replace(frame, bodies=bodies)


@dataclass
class FaultInjector:
    """Turns each frame the feed makes into the payloads it publishes (none, one or several)."""

    faults: list[Fault]
    human_name: str = "human"
    drone_name: str = defaults.DRONE
    seq_offset: int = 0  # added to the feed's sequence (a reset makes it negative)
    _done_once: set[int] = field(default_factory=set)
    _held: list[bytes] = field(default_factory=list)
    _held_since: float | None = None
    _swap: bytes | None = None
    _frozen_bodies: list[Body] | None = None
    _last_bodies: list[Body] | None = None
    counts: dict[str, int] = field(default_factory=dict)

    def apply(self, frame: MocapFrame, t_s: float) -> list[bytes]:
        """``frame`` as the feed made it; ``t_s`` seconds since the world started walking."""
        active = {f.kind for i, f in enumerate(self.faults) if f.active(t_s)
                  and not (f.kind in ONCE and i in self._done_once)}
        for i, f in enumerate(self.faults):
            if f.kind in ONCE and f.active(t_s):
                self._done_once.add(i)
        for k in active:
            self.counts[k] = self.counts.get(k, 0) + 1
        out: list[bytes] = []
        if "seq_reset" in active:
            self.seq_offset = 1 - frame.seq
        frame = msgspec.structs.replace(frame, seq=frame.seq + self.seq_offset)
        h, d = self.human_name, self.drone_name
        if "frozen" in active:
            if self._frozen_bodies is None:
                self._frozen_bodies = self._last_bodies or frame.bodies
            frame = msgspec.structs.replace(frame, bodies=self._frozen_bodies)
        else:
            self._frozen_bodies = None
            self._last_bodies = frame.bodies
        if "drone_missing" in active:
            frame = msgspec.structs.replace(frame, bodies=[b for b in frame.bodies if b.name != d])
        if "human_missing" in active:
            frame = msgspec.structs.replace(frame, bodies=[b for b in frame.bodies if b.name != h])
        if "human_invalid" in active:
            frame = _replace_body(frame, h, valid=False)
        if "nan" in active:
            frame = _replace_body(frame, h, position=(math.nan, 0.0, 1.7))
        if "inf" in active:
            frame = _replace_body(frame, d, position=(math.inf, 0.0, 1.0))
        if "absurd" in active:
            frame = _replace_body(frame, h, position=(1e7, -1e7, 1.7))
        if "bad_quat" in active:
            frame = _replace_body(frame, d, orientation=(0.0, 0.0, 0.0, 0.0))
        if "future_stamp" in active:
            frame = msgspec.structs.replace(frame, stamp_s=frame.stamp_s + FUTURE_S)
        if "seq_jump" in active:
            out.append(encode(msgspec.structs.replace(frame, seq=2**62)))
        data = encode(frame)
        if "truncated" in active:
            data = data[: len(data) // 2]
        if "garbage" in active:
            out.append(b"\xc1\xc1 not a mocap frame \x00\xff")
        if "out_of_order" in active:
            if self._swap is None:
                self._swap = data
                return out
            out += [data, self._swap]
            self._swap = None
        else:
            if self._swap is not None:
                out.append(self._swap)
                self._swap = None
            out.append(data)
        if "duplicate" in active:
            out.append(data)
        if "delay" in active or self._held:
            self._held += out
            out = []
            if self._held_since is None:
                self._held_since = t_s
            if t_s - self._held_since >= DELAY_BURST_S or "delay" not in active:
                out, self._held, self._held_since = self._held, [], None
        return out
