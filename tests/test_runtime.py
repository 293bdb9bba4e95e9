"""The control daemon's runtime in-process: the real :class:`Daemon` on a loopback Zenoh
endpoint, a simulated PX4 on loopback UDP, and this test as mocap source and operator.

Each test runs one daemon inside ``asyncio.run``. The daemon's loop is the test's loop, so
everything the test does that blocks (opening a Zenoh session, Zenoh queries) runs in a worker
thread and the daemon keeps ticking meanwhile. The mocap feed is a thread publishing
:class:`MocapFrame`s at 100 Hz: the human standing still, the drone where the simulated vehicle
truly is, and one pedestrian; it can hide the human or slip crafted payloads into its stream.
The simulated vehicle gets its position estimate from the vision poses the daemon forwards.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import socket
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable

import msgspec
import pytest
from daemon_rig import DaemonRig, free_port, run

from asfm.cli.common import query_status
from asfm.daemon.config import ConfigError, load_config
from asfm.drivers.zenoh_io import MocapPublisher
from asfm.schemas import (
    Body,
    ControlReply,
    ControlRequest,
    MocapFrame,
    Telemetry,
    decode,
    encode,
)
from asfm.sim.vehicle import SimVehicle

pytestmark = pytest.mark.integration

RATE_HZ = 50.0
FEED_HZ = 100.0
HUMAN = (1.4, 0.0, 0.0)  # companion point 1.2 m off: near the take-off spot
PEDESTRIAN = (-3.0, 4.0, 0.0)
HUMAN_TIMEOUT_S = 0.4
HUMAN_LAND_TIMEOUT_S = 1.5
BATTERY_LAND_PCT = 20.0
TYPE_MASK_VELOCITY_YAW = 2503
TYPE_MASK_VELOCITY_YAW_RATE = 1479


class Feed(threading.Thread):
    """The mocap system: one frame every 1/FEED_HZ s, plus crafted payloads slipped in between.

    Sequence numbers are allocated in this thread only, so a crafted frame that must count as
    fresh (a NaN frame) is never overtaken by a good one.
    """

    def __init__(self, session, key: str, sim: SimVehicle) -> None:
        super().__init__(name="test-mocap-feed", daemon=True)
        self.pub = MocapPublisher(session, key)
        self.sim = sim
        self.human: tuple[float, float, float] | None = HUMAN  # None: the human is not seen
        self.pedestrian: tuple[float, float, float] = PEDESTRIAN
        self.seq = 0
        self.last_good_seq = 0
        self.published_seqs: dict[str, list[int]] = {}
        self._inject: deque[tuple[str, Callable[[int], bytes]]] = deque()
        self._halt = threading.Event()

    def frame(self, seq: int, *, human=..., schema: int = 1) -> MocapFrame:
        ts = self.sim.true_state()
        human = self.human if human is ... else human
        bodies = [Body(name="drone1", kind="drone", position=ts.position, orientation=ts.orientation),
                  Body(name="ped1", kind="pedestrian", position=self.pedestrian)]
        if human is not None:
            bodies.append(Body(name="human", kind="human", position=human))
        return MocapFrame(schema=schema, seq=seq, stamp_s=time.monotonic(), source="test", bodies=bodies)

    def inject(self, label: str, make: Callable[[int], bytes]) -> None:
        self._inject.append((label, make))

    def run(self) -> None:
        period = 1.0 / FEED_HZ
        next_s = time.monotonic()
        while not self._halt.is_set():
            while self._inject:
                label, make = self._inject.popleft()
                self.seq += 1
                self.published_seqs.setdefault(label, []).append(self.seq)
                self.pub.put(make(self.seq))
            self.seq += 1
            self.pub.put(encode(self.frame(self.seq)))
            self.last_good_seq = self.seq
            next_s += period
            self._halt.wait(max(0.0, next_s - time.monotonic()))

    def stop(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.pub.undeclare()


class Rig(DaemonRig):
    """Daemon + simulated vehicle + the crafted mocap feed above + an operator's Zenoh session."""

    def __init__(self, sim_kw: dict | None = None, **overrides) -> None:
        udp = free_port(socket.SOCK_DGRAM)
        over = {
            # 1.5 s of silence before the link counts as lost: a suite on a busy machine has seen
            # the simulated vehicle's thread (5 Hz heartbeat and status) starved for 1.0 s.
            "mavlink": {"url": f"udpin:127.0.0.1:{udp}", "heartbeat_timeout_s": 1.5,
                        "stream_silence_s": 1.5, "command_timeout_s": 0.5},
            "control": {"rate_hz": RATE_HZ, "takeoff_height_m": 1.5, "takeoff_timeout_s": 10.0,
                        "land_timeout_s": 10.0},
            "supervisor": {"human_timeout_s": HUMAN_TIMEOUT_S, "human_land_timeout_s": HUMAN_LAND_TIMEOUT_S,
                           "drone_timeout_s": 0.5, "drone_land_timeout_s": 3.0,
                           "battery_land_pct": BATTERY_LAND_PCT},
        }
        for section, values in overrides.items():
            over.setdefault(section, {}).update(values)
        # velocity_tau_s 0.1: with the sim's default 0.25 s lag the shipped controller gains orbit a
        # standing human's companion point in a growing oscillation (reported; not this file's
        # subject), which would blur what these tests look at.
        sim = SimVehicle(f"udpout:127.0.0.1:{udp}", autopilot="px4", heartbeat_rate_hz=5.0,
                         status_rate_hz=5.0, takeoff_speed_mps=3.0, land_speed_mps=2.0,
                         velocity_tau_s=0.1, **(sim_kw or {}))
        super().__init__(load_config(None, over), sim)

    def start_feed(self) -> None:
        self.feed = Feed(self.session, self.keys.mocap_for("test"), self.sim)
        self.feed.start()

    async def take_off(self) -> None:
        reply = await self.control("takeoff")
        assert reply.ok, reply.message
        await self.wait_state("FOLLOW", 15.0)


def _drop_counts(t: Telemetry) -> tuple[int, int, int]:
    c = t.counters  # a non-finite body is left out of its frame; a non-finite stamp drops the frame
    return c["decode_errors"], c["dropped_nonfinite"] + c["bad_bodies"], c["dropped_old"]


# ====================================================================== bad input and queries


def test_bad_mocap_and_bad_queries_are_counted_never_crash_and_good_frames_keep_flowing(caplog):
    async def scenario():
        async with Rig() as rig:
            feed = rig.feed
            before = rig.latest()
            d0, n0, o0 = _drop_counts(before)

            def unknown_kind(seq: int) -> bytes:
                raw = msgspec.to_builtins(feed.frame(seq))
                raw["bodies"][0]["kind"] = "alien"
                return msgspec.msgpack.encode(raw)

            def with_human(pos):
                return lambda seq: encode(feed.frame(seq, human=pos))

            bad = [
                ("garbage", lambda seq: b"\xc1 not msgpack at all"),
                ("garbage", lambda seq: b""),
                ("garbage", lambda seq: msgspec.msgpack.encode({"seq": seq, "bodies": "nope"})),
                ("schema", lambda seq: encode(feed.frame(seq, schema=2))),
                ("schema", unknown_kind),
                ("nonfinite", with_human((math.nan, 0.0, 0.0))),
                ("nonfinite", with_human((1.0, math.inf, 0.0))),
                ("nonfinite", lambda seq: encode(msgspec.structs.replace(feed.frame(seq), stamp_s=math.nan))),
                ("old", lambda seq: encode(feed.frame(1))),
                ("old", lambda seq: encode(feed.frame(feed.last_good_seq))),  # a repeat
            ]
            for label, make in bad:
                feed.inject(label, make)

            def counted() -> bool:
                d, n, o = _drop_counts(rig.latest())
                return d - d0 >= 5 and n - n0 >= 3 and o - o0 >= 2

            await rig.wait(counted, 5.0, f"bad frames counted in telemetry (before {d0, n0, o0})")
            await rig.settle(0.3)  # good frames keep arriving: none of them may be counted as bad
            d, n, o = _drop_counts(rig.latest())
            assert (d - d0, n - n0, o - o0) == (5, 3, 2), "every bad frame counted once, no good frame"

            # Good frames are still used: the human moves and the telemetry follows.
            nan_seqs = feed.published_seqs["nonfinite"]
            feed.human = (3.0, 1.0, 0.0)
            await rig.wait(lambda: rig.latest().human_position == (3.0, 1.0, 0.0), 2.0,
                           "telemetry following the human after the bad frames")
            after = rig.latest()
            assert after.frame_seq > max(nan_seqs)
            assert after.counters["accepted"] > before.counters["accepted"]
            assert all(math.isfinite(x) for x in after.human_position + after.drone_position)
            assert after.state == "IDLE"

            # Control queries with bad payloads: refused, with the reason, and counted.
            replies = await rig.query(rig.keys.control, b"\xc1\xc1 garbage")
            assert len(replies) == 1
            r = decode(ControlReply, replies[0])
            assert r.ok is False and r.state == "IDLE"
            assert "ControlRequest" in r.message and "undecodable" in r.message
            fly = encode(ControlRequest(command="fly"))
            r = decode(ControlReply, (await rig.query(rig.keys.control, fly))[0])
            assert r.ok is False and "$.command" in r.message and "fly" in r.message
            r = decode(ControlReply, (await rig.query(rig.keys.control, None))[0])
            assert r.ok is False and "ControlRequest" in r.message
            # A well-formed command that makes no sense now is refused with a reason, not an error.
            r = await rig.control("resume")
            assert r.ok is False and "FAILSAFE" in r.message
            # Replays (a repeated sequence number; a stale, a future, a negative stamp): refused with
            # the reason and logged, once per operator, repeats summarised.
            eve = rig.keys.control_for("eve")

            async def ask(stamp_s: float, seq: int) -> ControlReply:
                req = encode(ControlRequest(command="status", stamp_s=stamp_s, seq=seq))
                return decode(ControlReply, (await rig.query(eve, req))[0])

            now_w, seq = time.time(), time.time_ns()
            with caplog.at_level(logging.WARNING, logger="asfm.daemon"):
                assert (await ask(now_w, seq)).ok
                r = await ask(now_w, seq)
                assert not r.ok and r.message.startswith("replayed request: sequence"), r.message
                for k, stamp in enumerate((now_w - 60.0, now_w + 60.0, -1.0, math.nan)):
                    r = await ask(stamp, seq + 1 + k)
                    assert not r.ok and r.message.startswith("stale or replayed request: stamped"), r.message
                assert (await ask(time.time(), seq + 10)).ok  # a fresh one still goes through
            refused = [m.getMessage() for m in caplog.records if "operator eve" in m.getMessage()]
            # one line per cause: the repeated sequence, the stamps outside the window (4 of them)
            assert len(refused) == 2 and "refused: replayed request" in refused[0], refused
            assert "refused: stale or replayed request: stamped -60.0 s" in refused[1], refused

            st = await rig.status()
            assert st is not None, "status query not answered"
            assert st.state == "IDLE" and st.vehicle_connected and st.human_seen and st.drone_seen
            assert st.counters["bad_queries"] == 3
            assert st.counters["decode_errors"] - d0 == 5
            assert st.uptime_s > 0
            assert st.cpu_latency == "off"  # no PM QoS request unless the config asks
            assert rig.bad_messages == 0  # everything the daemon published decodes
            assert not rig.task.done()

    run(scenario())


# ====================================================================== systemd notify and ticks


class FakeSystemd(threading.Thread):
    """systemd's end of $NOTIFY_SOCKET: a bound AF_UNIX datagram socket read by a thread.

    ``stop_reading(s)``: nobody reads for ``s`` seconds, as when systemd falls behind (the
    queue fills at ~10 datagrams); reading resumes on its own, so a daemon blocked on the
    socket is released and the test fails on its figures instead of hanging.
    """

    def __init__(self) -> None:
        super().__init__(name="test-systemd", daemon=True)
        self.dir = tempfile.mkdtemp(prefix="asfm-notify-")
        self.path = os.path.join(self.dir, "notify.sock")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.02)
        self.reading = threading.Event()
        self.reading.set()
        self._resume_at = 0.0
        self.lock = threading.Lock()
        self.got: list[tuple[float, str]] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            if not self.reading.is_set():
                if time.monotonic() < self._resume_at:
                    time.sleep(0.02)
                    continue
                self.reading.set()
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            with self.lock:
                self.got.append((time.monotonic(), data.decode()))

    def stop_reading(self, seconds: float) -> None:
        self._resume_at = time.monotonic() + seconds
        self.reading.clear()

    def messages(self, a: float = -math.inf, b: float = math.inf) -> list[str]:
        with self.lock:
            return [m for t, m in self.got if a <= t < b]

    def pings(self, a: float, b: float) -> int:
        return sum(1 for m in self.messages(a, b) if m == "WATCHDOG=1")

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.sock.close()
        os.unlink(self.path)
        os.rmdir(self.dir)


@pytest.mark.slow
def test_systemd_notify_tick_rate_and_a_stalled_loop(monkeypatch):
    systemd = FakeSystemd()
    systemd.start()
    monkeypatch.setenv("NOTIFY_SOCKET", systemd.path)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # ping every 0.1 s

    async def scenario():
        async with Rig() as rig:
            await rig.settle(0.1)
            ready = [m for m in systemd.messages() if m.startswith("READY=1")]
            assert len(ready) == 1 and "STATUS=IDLE" in ready[0]

            # Ticks keep the control grid: every slot that fell due either ran or was counted as an
            # overrun (so this holds on a busy machine too), never more ticks than slots; the
            # telemetry comes on every tick; the watchdog is pinged.
            t0, first = time.monotonic(), rig.latest()
            await rig.settle(1.5)
            t1, last = time.monotonic(), rig.latest()
            span_s = last.stamp_s - first.stamp_s
            ticks = last.counters["ticks"] - first.counters["ticks"]
            slots = ticks + last.counters["overruns"] - first.counters["overruns"]
            due = span_s * RATE_HZ
            assert 0.9 * due - 2 <= slots <= 1.05 * due + 2, f"{slots} tick slots for {due:.0f} due"
            assert 0 < last.tick_rate_hz <= 1.1 * RATE_HZ + 1, "no burst"
            n_tel = last.counters["telemetry"] - first.counters["telemetry"]
            assert n_tel == ticks, f"{n_tel} telemetry messages for {ticks} ticks"
            assert 1 <= systemd.pings(t0 + 0.2, t1) <= 16, "WATCHDOG=1 every half WATCHDOG_USEC"

            # A state change is reported to systemd.
            r = await rig.control("land")  # on the ground: straight to LANDED
            assert r.ok and r.state == "LANDED"
            await rig.settle(0.2)
            assert any(m.startswith("STATUS=LANDED") for m in systemd.messages())

            # A stalled loop: status goes unanswered, the watchdog goes quiet, overruns are counted;
            # afterwards the ticks resume on the grid instead of bursting to catch up.
            overruns0 = rig.latest().counters["overruns"]
            answers = []

            def ask_while_stalled() -> None:
                time.sleep(0.1)
                answers.append(query_status(rig.session, rig.keys, 0.4))

            asker = threading.Thread(target=ask_while_stalled)
            stall_s = time.monotonic()
            asker.start()
            time.sleep(0.8)  # blocks the daemon's loop (the test shares it)
            stall_e = time.monotonic()
            asker.join()
            assert answers == [None], "a stalled daemon must not look healthy"
            assert systemd.pings(stall_s + 0.05, stall_e) == 0
            await rig.settle(1.2)
            t2 = time.monotonic()
            after = rig.latest()
            assert after.counters["overruns"] - overruns0 >= 0.5 * 0.8 * RATE_HZ
            assert 0 < after.tick_rate_hz <= 1.1 * RATE_HZ + 1, "no catch-up burst"
            assert systemd.pings(stall_e + 0.2, t2) >= 5, "the watchdog pings again"

            # systemd falling behind (nobody reads the socket) must not stall the daemon.
            ticks3 = rig.latest().counters["ticks"]
            systemd.stop_reading(3.0)
            await rig.settle(2.0)  # 20 pings: twice what the socket queues
            ticks = rig.latest().counters["ticks"] - ticks3
            st = await rig.status(timeout_s=0.5)
            assert systemd.reading.is_set() is False, "the daemon stalled while systemd was not reading"
            assert st is not None and st.state == "LANDED"
            assert ticks >= 0.25 * RATE_HZ * 2.0  # it kept ticking (a blocked loop would not tick at all)
            assert rig.daemon.notifier.errors > 0  # counted, not blocking
            await rig.wait(systemd.reading.is_set, 3.0, "systemd reading again")
            await rig.settle(0.5)
            assert systemd.pings(time.monotonic() - 0.3, math.inf) >= 1
            assert not rig.task.done()
        await asyncio.sleep(0.1)
        assert "STOPPING=1" in systemd.messages()

    try:
        run(scenario())
    finally:
        systemd.close()


# ====================================================================== flights


@pytest.mark.slow
def test_operator_flight_and_losing_the_human():
    async def scenario():
        async with Rig() as rig:
            sim = rig.sim
            r = await rig.control("takeoff")
            assert r.ok and r.state == "TAKEOFF", r.message
            await rig.wait_state("FOLLOW", 15.0)
            assert [e.to_state for e in rig.transitions()] == ["TAKEOFF", "FOLLOW"]
            assert sim.true_state().position[2] > 1.0 and sim.mode == "OFFBOARD"

            # Following: setpoints reach the vehicle, ≥ 20 per second, velocity + yaw.
            n0 = sim.counters["setpoints"]
            await rig.settle(1.0)
            assert sim.counters["setpoints"] - n0 >= 20
            assert rig.sim_setpoint_age_s() < 0.2
            assert sim.last_setpoint().type_mask == TYPE_MASK_VELOCITY_YAW
            following = [t for t in rig.since(time.monotonic() - 0.8) if t.state == "FOLLOW"]
            assert following and all(t.setpoint is not None and t.forces is not None for t in following)
            assert following[-1].setpoint_rate_hz >= 20
            # The loop stalled for 50 ms (two slots missed): the late tick steps through them.
            caught0 = rig.latest().counters["caught_up"]
            time.sleep(0.05)  # blocks the daemon's loop (the test shares it)
            await rig.wait(lambda: rig.latest().counters["caught_up"] > caught0, 2.0, "a late tick caught up")

            # The human disappears: HOLD brakes to zero velocity (within the shaper's acceleration
            # and jerk limits, as every command does), then LANDING.
            rig.feed.human = None
            hidden = time.monotonic()
            await rig.wait_state("HOLD", 3.0)

            def held_ticks():
                return [t for t in rig.since(hidden) if t.state == "HOLD" and t.setpoint is not None]

            # Braking is counted in ticks (one telemetry message each), not seconds: a busy machine
            # skips late ticks, and the shaper steps once per tick. From v0 at the accel and jerk
            # limits it needs about v0/a + a/j seconds of ticks.
            await rig.wait(lambda: len(held_ticks()) >= 3, 3.0, "HOLD setpoints")
            lim = rig.daemon.cfg.model.shaping
            v0 = math.dist(held_ticks()[0].setpoint.velocity, (0, 0, 0))
            brake_s = v0 / lim.max_accel_mps2 + lim.max_accel_mps2 / lim.max_jerk_mps3
            n_brake = math.ceil(brake_s / rig.daemon.cfg.model.dt_s) + 3
            await rig.wait(lambda: len(held_ticks()) >= n_brake + 5, 10.0, f"{n_brake + 5} HOLD ticks")
            held = held_ticks()
            speeds = [math.dist(t.setpoint.velocity, (0, 0, 0)) for t in held]
            assert held and all(b <= a + 1e-9 for a, b in zip(speeds, speeds[1:], strict=False)), speeds
            late = held[n_brake:]
            assert late and all(math.dist(t.setpoint.velocity, (0, 0, 0)) < 1e-6 for t in late), [
                (t.setpoint, t.guards, t.drone_position, t.nearest_person_m) for t in late[:5]]
            sp = sim.last_setpoint()
            assert rig.sim_setpoint_age_s() < 0.2 and sim.mode == "OFFBOARD"
            assert max(map(abs, sp.velocity_ned)) < 1e-6 and sp.type_mask == TYPE_MASK_VELOCITY_YAW_RATE
            await rig.wait_state("LANDING", 5.0)
            await rig.wait_state("LANDED", 10.0)
            ev = {e.to_state: e for e in rig.transitions()}
            assert "human not seen" in ev["HOLD"].reason and "human not seen" in ev["LANDING"].reason
            assert ev["HOLD"].stamp_s - hidden >= HUMAN_TIMEOUT_S - 0.05
            assert ev["LANDING"].stamp_s - hidden >= HUMAN_LAND_TIMEOUT_S - 0.05
            assert sim.true_state().on_ground and not sim.armed

            # The human is back: take off again, then the operator lands.
            rig.feed.human = HUMAN
            await rig.settle(0.2)
            await rig.take_off()
            r = await rig.control("land")
            assert r.ok, r.message
            await rig.wait_state("LANDING", 2.0)
            await rig.wait_state("LANDED", 10.0)
            assert [e.to_state for e in rig.transitions()] == [
                "TAKEOFF", "FOLLOW", "HOLD", "LANDING", "LANDED", "TAKEOFF", "FOLLOW", "LANDING", "LANDED"]
            assert rig.transitions()[-2].reason == "operator: land"
            assert sim.true_state().on_ground and not sim.armed
            st = await rig.status()
            assert st.state == "LANDED"

    run(scenario())


def test_landing_descends_under_the_guards_then_the_autopilot_lands():
    """LANDING in the air: the daemon descends at control.land_descent_mps through HOLD's guards
    (a person stepping next to the descending drone is escaped from), below the fence's floor
    (0.6 m usable), and only near control.land_handover_m (0.2 m) hands over to the autopilot's
    land, which disarms on the ground."""
    async def scenario():
        async with Rig() as rig:
            sim, cfg = rig.sim, rig.daemon.cfg
            await rig.take_off()
            await rig.settle(0.5)
            start = time.monotonic()
            r = await rig.control("land")
            assert r.ok, r.message

            def descending():
                return [t for t in rig.since(start) if t.state == "LANDING" and t.setpoint is not None]

            # from whatever it was doing (here still climbing to the companion height) to
            # straight down, within the shaper's limits
            await rig.wait(lambda: (ds := descending()) and ds[-1].setpoint.velocity[2] < -0.3, 5.0,
                           "a descending setpoint")
            assert sim.mode == "OFFBOARD"  # still under the daemon's velocity control
            vz = [t.setpoint.velocity[2] for t in descending()]
            assert all(b <= a + 1e-9 for a, b in zip(vz, vz[1:], strict=False)), vz
            # A person steps beside the descending drone, inside the floor's reach: it escapes.
            d = sim.true_state().position
            rig.feed.pedestrian = (d[0] + 0.65, d[1], 0.0)
            stepped = time.monotonic()
            await rig.wait(lambda: any("separation_floor" in t.guards for t in rig.since(stepped)
                                       if t.state == "LANDING"), 3.0, "the floor in the descent")
            away = [t for t in rig.since(stepped) if t.state == "LANDING" and "separation_floor" in t.guards]
            assert away[-1].setpoint.velocity[0] < -0.05, away[-1].setpoint  # away from the person (−x)
            floor = cfg.control.land_handover_m
            await rig.wait_state("LANDED", 25.0)
            assert sim.true_state().on_ground and not sim.armed
            streamed = descending()
            assert min(t.drone_position[2] for t in streamed if t.drone_position) <= floor + 0.2
            # the hand-over, as the daemon saw it (the loop that sends the land command): its first
            # LANDING tick without a setpoint after the descent finds the drone low already
            after = [t for t in rig.since(streamed[-1].stamp_s)
                     if t.state == "LANDING" and t.setpoint is None]
            assert after and after[0].drone_position is not None, after[:1]
            assert after[0].drone_position[2] <= floor + 0.25, after[0].drone_position

    run(scenario())


def test_landing_without_a_fresh_drone_pose_is_the_autopilots_at_once():
    """No guarded descent without a pose to guard it (nor with land_descent_mps 0): the land
    command goes out with no LANDING setpoint before it."""
    async def scenario():
        async with Rig(control={"land_descent_mps": 0.0}) as rig:
            await rig.take_off()
            start = time.monotonic()
            r = await rig.control("land")
            assert r.ok, r.message
            await rig.wait_state("LANDED", 10.0)
            assert not [t for t in rig.since(start) if t.state == "LANDING" and t.setpoint is not None]

    run(scenario())


@pytest.mark.slow
def test_link_loss_pilot_takeover_and_low_battery():
    async def scenario():
        async with Rig(supervisor={"link_back_action": "wait"}) as rig:
            sim = rig.sim
            await rig.take_off()

            # Link lost: FAILSAFE, reported with its reason; nothing more is streamed.
            sim.pause_link()
            await rig.wait_state("FAILSAFE", 5.0)
            failsafe = rig.transitions()[-1]
            assert failsafe.to_state == "FAILSAFE" and failsafe.reason == "vehicle link lost"
            sent0 = rig.latest().counters["setpoints"]
            await rig.settle(0.3)
            quiet = rig.since(time.monotonic() - 0.25)
            assert quiet and all(t.setpoint is None for t in quiet)
            assert rig.latest().counters["setpoints"] == sent0

            # Link back (link_back_action = wait): still FAILSAFE, saying what the vehicle did, still
            # silent, until the operator resumes.
            received0 = sim.counters["setpoints"]
            sim.resume_link()
            await rig.wait(lambda: rig.daemon.vehicle.state().connected, 5.0, "the link back")
            await rig.settle(1.0)
            assert rig.latest().state == "FAILSAFE"
            back = rig.transitions()[-1]
            assert back.to_state == "FAILSAFE" and back.reason.startswith("vehicle link back (after "), back
            assert "waiting for an operator" in back.reason and "in_air" in back.reason, back
            assert sim.counters["setpoints"] == received0, "setpoints sent while in FAILSAFE"
            st = await rig.status()
            assert st.state == "FAILSAFE" and st.vehicle_connected
            r = await rig.control("resume")
            assert r.ok and r.state == "HOLD", r.message
            await rig.wait_state("FOLLOW", 8.0)
            assert sim.mode == "OFFBOARD" and rig.sim_setpoint_age_s() < 0.2

            # The pilot takes over: IDLE, and the daemon stops commanding.
            sim.pilot_set_mode("POSCTL")
            await rig.wait_state("IDLE", 3.0)
            assert "POSCTL" in rig.transitions()[-1].reason
            await rig.settle(0.2)
            received1 = sim.counters["setpoints"]
            await rig.settle(0.5)
            assert sim.counters["setpoints"] == received1, "setpoints sent after a pilot takeover"
            assert sim.mode == "POSCTL"

            # The operator asks to follow again; then the battery runs low: LANDING.
            r = await rig.control("follow")
            assert r.ok, r.message
            await rig.wait_state("FOLLOW", 8.0)
            sim.set_battery_pct(10)
            await rig.wait_state("LANDING", 3.0)
            assert rig.transitions()[-1].reason.startswith("battery low")
            await rig.wait_state("LANDED", 10.0)
            assert sim.true_state().on_ground
            assert [e.to_state for e in rig.transitions()] == [
                "TAKEOFF", "FOLLOW", "FAILSAFE", "FAILSAFE", "HOLD", "FOLLOW", "IDLE", "HOLD", "FOLLOW",
                "LANDING", "LANDED"]

    run(scenario())


@pytest.mark.slow
def test_stopping_in_flight_with_frames_still_coming_is_clean(caplog):
    """SIGTERM while following, the mocap feed still running: the daemon exits 0 and logs no
    error (no tick may run against a closing session or vehicle link)."""
    async def scenario():
        async with Rig() as rig:
            await rig.take_off()
            await rig.settle(0.5)
            # stop while a tick is armed, waiting for its frame: the frame still comes
            await rig.wait(lambda: rig.daemon._armed, 1.0, "a tick armed")
            with caplog.at_level(logging.WARNING, logger="asfm"):
                caplog.clear()
                t_stop = time.monotonic()
                rig.daemon.stop()
                assert await asyncio.wait_for(rig.task, 10.0) == 0
            errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
            assert not errors, [r.getMessage() for r in errors]
            # the armed tick did not run once stopping began (the daemon's clock is this one)
            with rig.lock:
                late = [t.stamp_s - t_stop for _, t in rig.telemetry if t.stamp_s > t_stop + 0.001]
            assert not late, f"ticks {late} s after the stop"

    run(scenario())


def test_px4_enters_offboard_on_the_drivers_stream_count_not_a_fixed_wait():
    """A PX4 that takes OFFBOARD only after 1.6 s of setpoints (its view of the stream lags, as
    under load): the take-off still ends in OFFBOARD and FOLLOW, because the driver asks once its
    own count of sent setpoints qualifies and asks again while the autopilot still refuses."""
    async def scenario():
        async with Rig(sim_kw={"offboard_stream_min_s": 1.6}) as rig:
            await rig.take_off()
            assert [e.to_state for e in rig.transitions()] == ["TAKEOFF", "FOLLOW"]
            assert rig.sim.mode == "OFFBOARD" and rig.sim_setpoint_age_s() < 0.2

    run(scenario())


@pytest.mark.parametrize(("override", "message"), [
    ({"control": {"in_air_height_m": 0.0}}, r"control.in_air_height_m: must be in \(0, 100\] m, got 0.0"),
    ({"control": {"in_air_height_m": 2.0}}, "below takeoff_height_m"),
    ({"control": {"takeoff_reached_fraction": 1.5}},
     r"control.takeoff_reached_fraction: must be in \(0, 1\], got 1.5"),
    ({"mavlink": {"stream_rate_hz": 0.0}}, r"mavlink.stream_rate_hz: must be in \[0.5, 500\] Hz"),
    ({"mavlink": {"offboard_stream_margin_s": -0.1}},
     r"mavlink.offboard_stream_margin_s: must be in \[0, 5\] s, got -0.1"),
    ({"mavlink": {"offboard_stream_margin_s": 9.0}},
     r"mavlink.offboard_stream_margin_s: must be in \[0, 5\] s, got 9.0"),
])
def test_the_runtimes_named_parameters_are_range_checked(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(None, override)
