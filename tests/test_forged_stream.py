"""A forged mocap stream, flown: the hostile lab's attack on the real daemon in flight.

The attacker publishes on the real source's key, claiming its name, with sequence numbers 5,000
ahead of the real feed and the human moved 1.5 m. Against the daemon that trusted any frame
whose sequence was ahead by less than ``max_seq_jump``, the forged frames were accepted, the
real ones then dropped as "sequence not newer", and the drone followed the forged human in
FOLLOW. Here the daemon must raise the alarm (HOLD naming the source, an event), never follow
the forged poses, and follow again once the forger has fallen silent.
"""

from __future__ import annotations

import math
import threading
import time

import msgspec
import pytest
import zenoh
from daemon_rig import run
from test_faults import Flight

from asfm.drivers.zenoh_io import make_config, open_session
from asfm.schemas import encode

pytestmark = pytest.mark.integration

FORGED_SHIFT_M = 1.5
SEQ_AHEAD = 5000


class Forger(threading.Thread):
    """Publishes the feed's own frames, shifted and renumbered, on the real source's key."""

    def __init__(self, fl: Flight, *, copy_publisher_id: bool, rate_hz: float = 100.0) -> None:
        super().__init__(daemon=True)
        self.fl, self.copy_id, self.period = fl, copy_publisher_id, 1.0 / rate_hz
        self.halt = threading.Event()
        self.sent = 0

    def run(self) -> None:
        fl = self.fl
        with open_session(make_config("connect", endpoint=fl.endpoint)) as s:
            pub = s.declare_publisher(fl.keys.mocap_for(fl.feed.source))
            real_id = fl.feed._pub._id  # what an unauthenticated attacker can read off the wire
            while not self.halt.is_set():
                f = fl.feed.frame(time.monotonic())
                bodies = [msgspec.structs.replace(b, position=(b.position[0] + FORGED_SHIFT_M,
                                                               *b.position[1:]))
                          if b.name == "human" else b for b in f.bodies]
                forged = msgspec.structs.replace(f, seq=fl.feed.seq + SEQ_AHEAD, bodies=bodies)
                self.sent += 1
                if self.copy_id:
                    pub.put(encode(forged), source_info=zenoh.SourceInfo(real_id, 10**6 + self.sent))
                else:
                    pub.put(encode(forged))
                time.sleep(self.period)


@pytest.mark.parametrize("copy_publisher_id", [False, True], ids=["second-publisher", "copied-publisher-id"])
@pytest.mark.slow
def test_a_forged_stream_on_the_real_source_is_an_alarm_and_never_followed(copy_publisher_id):
    async def scenario():
        async with Flight([]) as fl:
            await fl.take_off()
            n0 = len(fl.transitions())
            forger = Forger(fl, copy_publisher_id=copy_publisher_id)
            forger.start()
            try:
                await fl.wait(lambda: fl.latest().state == "HOLD", 10.0, "HOLD on the alarm")
                await fl.settle(2.0)
                hold = [e for e in fl.transitions()[n0:] if e.to_state == "HOLD"]
                assert hold and hold[0].reason.startswith("mocap alarm: mocap source 'sim' claimed by two "
                                                          "streams"), [e.reason for e in hold]
                # The daemon's human stays the real one: never where the forger put it.
                real = fl.feed.world.human_pos[0]
                t = fl.latest()
                assert t.human_position is not None
                assert math.dist(t.human_position[:2], real[:2]) < 0.5, (t.human_position, real)
                assert t.state == "HOLD" and t.counters["contested"] >= 1, t.counters
                dropped = t.counters["dropped_publisher"] + t.counters["dropped_seq_jump"]
                assert dropped >= forger.sent * 0.5, (t.counters, forger.sent)
                assert t.counters["resyncs"] == 0, t.counters
            finally:
                forger.halt.set()
                forger.join(5.0)
            # The forger gone, the real feed alone: following again, never having landed.
            await fl.wait(lambda: fl.latest().state == "FOLLOW", 10.0, "FOLLOW once the forger is silent")
            states = [e.to_state for e in fl.transitions()[n0:]]
            assert "LANDING" not in states and "FAILSAFE" not in states, states

    run(scenario(), 120.0)
