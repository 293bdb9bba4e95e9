"""The fault matrix, flown: the real daemon in-process, the simulated PX4 over loopback UDP and
the simulated world's mocap feed (``asfm.sim.feed``) with faults injected at chosen times
(``asfm.sim.faults``, the same options as ``asfm sim world --fault``).

Each flight takes off, follows the walking human of the ``empty`` scenario, and then meets its
faults in turn; the assertions are about states, reasons and counters (what the daemon did),
never about how fast the machine was. The README's reliability table points here.
"""

from __future__ import annotations

import asyncio
import collections
import math
import re
import socket
import time

import numpy as np
import pytest
from daemon_rig import DaemonRig, free_port, run

from asfm.cli.common import send_control
from asfm.daemon.config import load_config
from asfm.drivers.zenoh_io import make_config, open_session
from asfm.schemas import Keys, Telemetry
from asfm.sim.faults import Fault, FaultError, FaultInjector
from asfm.sim.feed import MocapFeed
from asfm.sim.scenario import load_scenario
from asfm.sim.vehicle import SimVehicle

pytestmark = pytest.mark.integration

DRONE_TIMEOUT_S = 0.5
DRONE_LAND_TIMEOUT_S = 3.0
HUMAN_TIMEOUT_S = 0.5
HUMAN_LAND_TIMEOUT_S = 4.0


class Flight(DaemonRig):
    """Daemon + simulated vehicle + simulated world with faults + an operator session."""

    def __init__(self, faults: list[str], *, mavlink: dict | None = None, feed_vehicle=None,
                 supervisor: dict | None = None) -> None:
        """``mavlink``: extra [mavlink] config; ``feed_vehicle(sim)``: what the feed takes the
        drone's true pose from (default the simulated vehicle itself)."""
        self.scenario = load_scenario("empty")
        self.faults = [Fault.parse(f) for f in faults]
        udp = free_port(socket.SOCK_DGRAM)
        lo, hi = self.scenario.fence
        cfg = load_config(None, {
            "mavlink": {"url": f"udpin:127.0.0.1:{udp}", "heartbeat_timeout_s": 1.0,
                        "command_timeout_s": 0.5, **(mavlink or {})},
            "control": {"takeoff_height_m": 1.5, "takeoff_timeout_s": 15.0, "land_timeout_s": 15.0},
            "supervisor": {"human_timeout_s": HUMAN_TIMEOUT_S, "human_land_timeout_s": HUMAN_LAND_TIMEOUT_S,
                           "drone_timeout_s": DRONE_TIMEOUT_S, "drone_land_timeout_s": DRONE_LAND_TIMEOUT_S,
                           **(supervisor or {})},
            "model": {"guards": {"fence_min": list(lo), "fence_max": list(hi)}},
        })
        start = self.scenario.drone_start
        sim = SimVehicle(f"udpout:127.0.0.1:{udp}", autopilot="px4", heartbeat_rate_hz=5.0,
                         status_rate_hz=5.0, takeoff_speed_mps=3.0, land_speed_mps=2.0,
                         velocity_tau_s=0.1, home_enu=(start[0], start[1], 0.0))
        super().__init__(cfg, sim)
        self.feed_vehicle = feed_vehicle(sim) if feed_vehicle else sim

    def start_feed(self) -> None:
        self.feed = MocapFeed(self.scenario, self.session, self.keys, self.feed_vehicle, rate_hz=120.0,
                              start_height_m=1.2, wait_for_follow=True, faults=self.faults).start()

    async def take_off(self) -> None:
        reply = await self.control("takeoff")
        assert reply.ok, reply.message
        await self.wait(lambda: (t := self.latest()) is not None and t.state == "FOLLOW", 20.0, "FOLLOW")
        await self.wait(lambda: self.feed._walk_t0 is not None, 10.0, "the world to start walking")

    def flight_time(self) -> float:
        return time.monotonic() - self.feed._walk_t0

    async def until(self, t_s: float) -> None:
        """Wait until ``t_s`` seconds of flight time (the faults' clock)."""
        await self.wait(lambda: self.flight_time() >= t_s, t_s + 30.0, f"flight time {t_s:g} s")

    def window(self, a_s: float, b_s: float) -> list[Telemetry]:
        t0 = self.feed._walk_t0
        with self.lock:
            return [t for r, t in self.telemetry if t0 + a_s <= r < t0 + b_s]


def test_fault_specs_parse_and_bad_ones_name_the_problem():
    assert Fault.parse("drone_missing@10+0.3") == Fault("drone_missing", 10.0, 0.3)
    assert Fault.parse("seq_reset@2") == Fault("seq_reset", 2.0, 1.0)
    for bad, why in (("warp@1", "unknown kind 'warp'"), ("nan", "expected KIND@START"),
                     ("nan@x", "are seconds"), ("nan@1+0", "DURATION > 0"), ("nan@-1", "START must be ≥ 0")):
        with pytest.raises(FaultError, match=why):
            Fault.parse(bad)


def test_injector_delays_in_bursts_and_keeps_every_frame():
    from asfm.schemas import Body, MocapFrame

    inj = FaultInjector([Fault("delay", 1.0, 1.0)])
    sent = []
    for k in range(300):  # 3 s at 100 Hz
        body = Body(name="human", kind="human", position=(0, 0, 0))
        f = MocapFrame(seq=k + 1, stamp_s=k / 100, bodies=[body])
        sent.append(len(inj.apply(f, k / 100)))
    assert sum(sent) == 300  # nothing lost, only held
    bursts = [n for n in sent[100:201] if n]
    assert len(bursts) == 5 and min(bursts[:-1]) >= 19  # every 200 ms, ~20 frames at once


@pytest.mark.slow
def test_mocap_faults_that_must_not_interrupt_following():
    """Garbage, repeats, reorderings, forged stamps and sequences, a restarted source, bad
    values for a tenth of a second and 200 ms delivery bursts: the drone keeps following."""
    faults = ["duplicate@1+0.5", "out_of_order@2+0.5", "future_stamp@3+0.3", "seq_jump@4", "seq_reset@5",
              "garbage@6+0.3", "truncated@7+0.1", "nan@8+0.1", "inf@9+0.1", "absurd@10+0.1",
              "bad_quat@11+0.2", "human_invalid@12+0.2", "delay@13+2"]

    async def scenario():
        async with Flight(faults) as fl:
            await fl.take_off()
            start = fl.latest().counters
            n_events = len(fl.transitions())
            await fl.until(16.0)
            after = fl.transitions()[n_events:]
            assert after == [], f"following interrupted: {[(e.to_state, e.reason) for e in after]}"
            c = fl.latest().counters
            d = {k: c[k] - start.get(k, 0) for k in c}
            # frames the feed altered, by fault: the counts to expect (a fault whose window a busy
            # machine skipped altered none and has no entry)
            n = collections.Counter(fl.feed.faults.counts)
            expect_old = n["duplicate"] + n["out_of_order"] // 2 + 2  # + 2 frames before the re-lock
            assert expect_old <= d["dropped_old"] <= expect_old + 2, (d, n)  # a reset costs 2, not uptime
            assert d["resyncs"] == 1, d
            assert d["dropped_stamp"] == n["future_stamp"], (d, n)
            assert d["dropped_seq_jump"] == 1, d
            assert d["decode_errors"] == n["garbage"] + n["truncated"], (d, n)
            assert d["bad_bodies"] == n["nan"] + n["inf"] + n["absurd"] + n["bad_quat"], (d, n)
            assert d["invalid_bodies"] == n["human_invalid"], (d, n)
            # The 200 ms bursts: nothing lurches when a burst of frames catches up.
            burst = fl.window(13.0, 15.5)
            assert burst, "no telemetry during the delayed frames"
            speeds = [np.hypot(*t.drone_velocity[:2]) for t in burst if t.drone_velocity]
            assert max(speeds) < 2.5, f"velocity estimate jumped to {max(speeds):.2f} m/s"
            assert all(t.state == "FOLLOW" for t in fl.window(1.0, 16.0))

    run(scenario(), 120.0)


@pytest.mark.slow
def test_mocap_faults_that_must_hold_then_recover_and_then_land():
    faults = ["drone_missing@1+0.3", "drone_missing@3+1.0", "human_missing@6+1.5", "frozen@10+1.5",
              "drone_missing@15+6"]

    async def scenario():
        async with Flight(faults) as fl:
            await fl.take_off()
            n0 = len(fl.transitions())
            await fl.until(2.5)
            assert fl.transitions()[n0:] == [], "0.3 s without the drone's pose is within the hold threshold"
            await fl.until(14.5)
            seen = [(e.to_state, e.reason) for e in fl.transitions()[n0:]]
            holds = [r for s, r in seen if s == "HOLD"]
            assert any(r.startswith("drone pose stale for 0.5 s (body 'drone1' missing from the mocap frames")
                       for r in holds), seen
            assert any(r.startswith("human not seen for 0.5 s (body 'human' missing") for r in holds), seen
            assert any("mocap pose frozen" in r for r in holds), seen
            assert [s for s, _ in seen].count("FOLLOW") == 3, f"each hold recovers: {seen}"
            assert "LANDING" not in [s for s, _ in seen]
            await fl.wait(lambda: fl.latest().state == "LANDING", 15.0, "LANDING after 3 s without the drone")
            # No position published for a drone nobody sees (the last one is no longer where it is).
            unseen = fl.window(15.0 + DRONE_TIMEOUT_S + 0.1, 15.0 + DRONE_LAND_TIMEOUT_S)
            assert unseen and all(t.drone_position is None and t.drone_velocity is None for t in unseen), \
                [t.drone_position for t in unseen][:5]
            assert all(t.human_position is not None for t in unseen)
            last = fl.transitions()[-1]
            assert last.reason.startswith("drone pose stale for 3 s (body 'drone1' missing"), last.reason
            await fl.wait(lambda: fl.latest().state == "LANDED", 20.0, "LANDED")

    run(scenario(), 120.0)


@pytest.mark.slow
def test_the_human_lost_for_good_lands():
    async def scenario():
        async with Flight(["human_missing@1+30"]) as fl:
            await fl.take_off()
            await fl.wait(lambda: fl.latest().state == "LANDING", 15.0, "LANDING")
            reasons = [e.reason for e in fl.transitions()]
            want = (f"human not seen for {HUMAN_LAND_TIMEOUT_S:g} s "
                    "(body 'human' missing from the mocap frames)")
            assert want in reasons, reasons
            await fl.wait(lambda: fl.latest().state == "LANDED", 20.0, "LANDED")

    run(scenario(), 120.0)


@pytest.mark.slow
def test_a_tick_that_raises_holds_and_the_loop_goes_on(monkeypatch):
    """A bug in the controller step must not stop the tick loop nor leave the vehicle unattended."""
    import asfm.daemon.runtime as runtime

    real_step = runtime.step
    broken = {"on": False}

    def step(*a, **kw):
        if broken["on"]:
            raise ZeroDivisionError("float division by zero")
        return real_step(*a, **kw)

    monkeypatch.setattr(runtime, "step", step)

    async def scenario():
        async with Flight([]) as fl:
            await fl.take_off()
            broken["on"] = True
            await fl.wait(lambda: fl.latest().state == "HOLD", 5.0, "HOLD after a failed tick")
            why = fl.transitions()[-1].reason
            assert why == "control tick failed: ZeroDivisionError: float division by zero", why
            t_hold = time.monotonic()
            await asyncio.sleep(0.5)
            assert fl.latest().stamp_s > t_hold and fl.latest().state == "HOLD"  # ticks go on
            assert fl.sim.last_setpoint() is not None
            await fl.wait(lambda: fl.latest().state == "FAILSAFE", 10.0, "FAILSAFE when it keeps failing")
            assert "repeatedly" in fl.transitions()[-1].reason
            broken["on"] = False
            assert (await fl.control("resume")).ok
            await fl.wait(lambda: fl.latest().state == "FOLLOW", 10.0, "FOLLOW once the step works again")
            assert fl.latest().counters["tick_errors"] >= 5

    run(scenario(), 120.0)


def test_the_human_walking_out_of_the_fence_leaves_the_drone_inside(tmp_path):
    """The companion point goes out with the human; the fence keeps the drone in (the shared
    controller step, flown offline by the batched world, whose fence is the scenario's)."""
    from asfm.sim.world import World

    path = tmp_path / "out_of_fence.toml"
    path.write_text('''name = "out_of_fence"
seed = 1
[area]
x = [-10.0, 10.0]
y = [-10.0, 10.0]
[fence]
min = [-3.0, -8.0, 0.3]
max = [3.0, 8.0, 4.0]
[human]
waypoints = [[-2.0, -6.0], [7.0, -6.0], [7.0, 4.0], [-2.0, 4.0]]
loop = true
speed_mps = 1.1
[drone]
start = [-2.0, -4.8, 1.5]
''')
    sc = load_scenario(str(path))
    w = World(sc, experiments=1)
    lo, hi = np.array(sc.fence[0]), np.array(sc.fence[1])
    worst_out, human_out = 0.0, 0
    for k in range(int(40.0 / w.dt_s)):
        w.step()
        if k * w.dt_s < 3.0:
            continue
        p = w.drone_pos[0]
        worst_out = max(worst_out, float(np.max(np.r_[lo - p, p - hi])))
        human_out += not (lo[0] <= w.human_pos[0][0] <= hi[0])
    assert human_out * w.dt_s > 10.0, "the human never left the fence: the test would prove nothing"
    assert worst_out <= 0.05, f"the drone left the fence by {worst_out:.2f} m"
    assert math.isfinite(worst_out)


@pytest.mark.slow
def test_a_control_loop_starved_for_a_while_skips_its_missed_ticks_and_does_not_burst():
    """The event loop blocked for 0.4 s (a starved CPU, a swapped-out process): the missed
    deadlines are counted as overruns and skipped; no burst of catch-up setpoints follows (the
    controller steps through a few of the slots on the next tick, counted as caught_up)."""

    async def scenario():
        async with Flight([]) as fl:
            await fl.take_off()
            await asyncio.sleep(0.5)
            before = fl.latest().counters
            time.sleep(0.4)  # on the daemon's loop: this test's coroutine is that loop's
            resumed = time.monotonic()
            await asyncio.sleep(0.2)
            after = [t for r, t in fl.telemetry if r >= resumed]
            assert after, "no telemetry after the stall"
            c = fl.latest().counters
            assert c["overruns"] - before["overruns"] >= 15  # ~20 ticks due in 0.4 s at 50 Hz
            first = min(after, key=lambda t: t.stamp_s).counters
            # 0.2 s after the stall: at most the ticks due in 0.2 s (+ the one that was late)
            assert c["setpoints"] - first["setpoints"] <= 0.2 * fl.cfg.control.rate_hz + 2
            # the tick after the skip stepped the controller through some of them (at most
            # late_tick_slots_max − 1 of the ≈ 20), on one setpoint
            assert c["caught_up"] - before["caught_up"] >= 1
            assert fl.latest().state in ("FOLLOW", "HOLD")
            await fl.wait(lambda: fl.latest().state == "FOLLOW", 5.0, "FOLLOW after the stall")

    run(scenario(), 120.0)


@pytest.mark.slow
def test_the_daemon_killed_in_flight_and_restarted_does_not_rearm_and_says_the_vehicle_is_up(tmp_path):
    """SIGKILL in FOLLOW; PX4 fails safe out of OFFBOARD (COM_OF_LOSS_T) and loiters. The new
    daemon starts IDLE, says at start that a vehicle is airborne, sends nothing until an
    operator says follow, and then takes it over."""
    import signal
    import subprocess
    import sys

    sc = load_scenario("empty")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    udp = free_port(socket.SOCK_DGRAM)
    lo, hi = sc.fence
    cfg = tmp_path / "asfm.toml"
    cfg.write_text(f"""
site = "lab"
[zenoh]
endpoint = "{endpoint}"
[mavlink]
url = "udpin:127.0.0.1:{udp}"
heartbeat_timeout_s = 1.0
command_timeout_s = 0.5
[control]
takeoff_height_m = 1.5
[model.guards]
fence_min = {list(lo)}
fence_max = {list(hi)}
""")
    start = sc.drone_start
    sim = SimVehicle(f"udpout:127.0.0.1:{udp}", autopilot="px4", heartbeat_rate_hz=5.0, status_rate_hz=5.0,
                     takeoff_speed_mps=3.0, land_speed_mps=2.0, velocity_tau_s=0.1,
                     home_enu=(start[0], start[1], 0.0))
    keys = Keys()

    def spawn(log):
        return subprocess.Popen([sys.executable, "-m", "asfm.cli", "run", "--config", str(cfg)],
                                stdout=subprocess.DEVNULL, stderr=open(log, "w"))

    def connect():
        deadline = time.monotonic() + 15.0
        while True:
            try:
                return open_session(make_config("connect", endpoint=endpoint, connect_timeout_ms=500))
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)

    def status(s):
        from asfm.cli.common import query_status
        return query_status(s, keys, timeout_s=1.0)

    def wait(pred, timeout_s, what, log):
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}; daemon log:\n{log.read_text()[-3000:]}")
            time.sleep(0.1)

    first, second = tmp_path / "first.log", tmp_path / "second.log"
    sim.start()
    d1 = spawn(first)
    d2 = None
    try:
        s = connect()
        feed = MocapFeed(sc, s, keys, sim, rate_hz=100.0).start()
        try:
            wait(lambda: (st := status(s)) is not None and st.vehicle_connected and st.human_seen
                 and st.drone_seen, 20, "the first daemon to see everything", first)
            assert send_control(s, keys, "takeoff").ok
            wait(lambda: (st := status(s)) is not None and st.state == "FOLLOW", 25, "FOLLOW", first)
        finally:
            feed.stop()
            s.close()
        d1.send_signal(signal.SIGKILL)
        d1.wait(5)
        assert sim.true_state().position[2] > 1.0 and sim.armed
        killed = time.monotonic()
        d2 = spawn(second)
        s = connect()
        feed = MocapFeed(sc, s, keys, sim, rate_hz=100.0).start()
        try:
            wait(lambda: (st := status(s)) is not None and st.vehicle_connected and st.drone_seen, 20,
                 "the second daemon to see the vehicle", second)
            wait(lambda: "already in the air" in second.read_text(), 10, "the airborne warning", second)
            time.sleep(2.0)
            st = status(s)
            assert st.state == "IDLE", st
            sp = sim.last_setpoint()
            assert sp is None or sp.stamp_s < killed + 0.5, "the new daemon commanded the vehicle unasked"
            assert sim.armed and sim.true_state().position[2] > 1.0  # never disarmed, never re-armed
            reply = send_control(s, keys, "follow")
            assert reply.ok, reply.message
            wait(lambda: (st := status(s)) is not None and st.state == "FOLLOW", 20, "FOLLOW after follow",
                 second)
        finally:
            feed.stop()
            s.close()
    finally:
        for d in (d1, d2):
            if d is not None and d.poll() is None:
                d.terminate()
                d.wait(10)
        sim.stop()


@pytest.mark.slow
def test_drone_pose_from_the_vehicle_flies_and_mocap_drone_bodies_are_ignored():
    """mavlink.drone_pose = "vehicle": the drone's track is the autopilot's own estimate (here
    the simulated PX4's own position estimate); the feed's drone body is published 3 m off
    and must be ignored."""

    class Offset:
        def __init__(self, sim):
            self.sim = sim

        def true_state(self):
            import dataclasses as dc

            st = self.sim.true_state()
            return dc.replace(st, position=(st.position[0] + 3.0, st.position[1], st.position[2]))

    async def scenario():
        async with Flight([], mavlink={"drone_pose": "vehicle"}, feed_vehicle=Offset) as fl:
            fl.sim.set_own_position_estimate(True)
            await fl.take_off()
            await asyncio.sleep(1.0)
            t = fl.latest()
            true = np.array(fl.sim.true_state().position)
            assert np.linalg.norm(np.array(t.drone_position) - true) < 0.3, (t.drone_position, true)
            assert t.counters["sources"] == 2  # the world's mocap and the vehicle

    run(scenario(), 120.0)


@pytest.mark.slow
def test_a_world_without_a_vehicle_sees_the_drone_where_the_daemon_says():
    """`asfm sim world --vehicle none` beside a daemon whose drone pose comes from its vehicle
    (a real autopilot in SITL): the feed publishes the crowd and the human only, and the drone its
    people react to (and wait for, before walking) is where the daemon's telemetry puts it."""
    from asfm.sim.external_vehicle import TelemetryDroneSource

    class WorldWithoutVehicle(Flight):
        def start_feed(self) -> None:
            self.feed_vehicle = TelemetryDroneSource(self.session, self.keys)
            super().start_feed()

        def stop_feed(self) -> None:
            super().stop_feed()
            self.feed_vehicle.close()

    async def scenario():
        async with WorldWithoutVehicle([], mavlink={"drone_pose": "vehicle"}) as fl:
            fl.sim.set_own_position_estimate(True)
            await fl.take_off()  # FOLLOW, and the world walking: it saw the drone 1.2 m up
            await fl.until(2.0)
            seen = fl.feed_vehicle.true_state()
            assert seen is not None
            with fl.lock:  # the very position one of the daemon's telemetry messages carried
                told = [tuple(t.drone_position) for _, t in fl.telemetry if t.drone_position is not None]
            assert seen.position in told, (seen.position, told[-3:])
            assert not fl.feed_vehicle.publish_as_mocap
            assert fl.latest().counters["sources"] == 2  # the world's mocap (no drone in it) and the vehicle
            assert fl.latest().state == "FOLLOW"

    run(scenario(), 120.0)


@pytest.mark.parametrize("fault", ["deny", "ignore"])
def test_arming_denied_or_never_acknowledged_ends_the_takeoff_with_the_reason(fault):
    """Bounded retries, then a clear failure: TAKEOFF → IDLE with the arm command's result."""
    from pymavlink import mavutil

    async def scenario():
        async with Flight([]) as fl:
            fl.sim.set_command_fault(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, fault)
            reply = await fl.control("takeoff")
            assert reply.ok and "outcome" in reply.message
            await fl.wait(lambda: fl.latest().state == "IDLE" and len(fl.transitions()) >= 2, 20.0,
                          "the take-off to fail")
            why = fl.transitions()[-1].reason
            assert why.startswith("take-off failed:") and ("DENIED" in why.upper() or "TIMEOUT" in why.upper()
                                                           or "no ack" in why.lower()), why
            assert not fl.sim.armed and fl.sim.true_state().on_ground

    run(scenario(), 120.0)


@pytest.mark.slow
def test_heartbeats_lost_and_back_land_the_vehicle_still_in_the_air_and_say_what_it_did():
    """A failsafe that wanted the vehicle down keeps wanting it: the land command cannot get
    through during the outage, so it goes out when the link is back (link_back_action = land)."""
    async def scenario():
        async with Flight([]) as fl:
            await fl.take_off()
            fl.sim.set_heartbeats(False)
            await fl.wait(lambda: fl.latest().state == "FAILSAFE", 10.0, "FAILSAFE on heartbeat loss")
            fl.sim.set_heartbeats(True)
            await fl.wait(lambda: fl.latest().state == "LANDING", 10.0, "LANDING once the link is back")
            back = fl.transitions()[-1]
            assert back.reason.startswith("vehicle link back (after "), back
            assert back.reason.endswith(": landing"), back
            assert "OFFBOARD" in back.reason or "AUTO" in back.reason, back  # the mode it was in
            # how far it went meanwhile (mocap saw it throughout), and how high it is
            assert "drifted " in back.reason and " m high" in back.reason, back
            # timed from the last heartbeat, not from the loss declared heartbeat_timeout_s later
            after_s = float(re.search(r"after ([0-9.]+) s", back.reason).group(1))
            assert after_s >= fl.cfg.mavlink.heartbeat_timeout_s, back
            await fl.wait(lambda: fl.latest().state == "LANDED", 20.0, "LANDED")
            assert fl.sim.true_state().on_ground
            assert "FOLLOW" not in [e.to_state for e in fl.transitions()[-3:]], "re-engaged by itself"

    run(scenario(), 120.0)


@pytest.mark.slow
def test_heartbeats_lost_and_back_with_link_back_hold_hold_until_the_operator_says_follow():
    async def scenario():
        async with Flight([], supervisor={"link_back_action": "hold"}) as fl:
            await fl.take_off()
            fl.sim.set_heartbeats(False)
            await fl.wait(lambda: fl.latest().state == "FAILSAFE", 10.0, "FAILSAFE on heartbeat loss")
            fl.sim.set_heartbeats(True)
            await fl.wait(lambda: fl.latest().state == "HOLD", 10.0, "HOLD once the link is back")
            assert fl.transitions()[-1].reason.endswith("holding until an operator says follow")
            await asyncio.sleep(1.5)
            assert fl.latest().state == "HOLD", "re-engaged without an operator"
            reply = await fl.control("follow")
            assert reply.ok, reply.message
            await fl.wait(lambda: fl.latest().state == "FOLLOW", 15.0, "FOLLOW after follow")

    run(scenario(), 120.0)


@pytest.mark.slow
def test_ctl_takeoff_wait_reports_the_outcome(capsys):
    """`asfm ctl takeoff --wait`: the reply says a take-off started; the outcome follows — a
    refused arming is reported as a failure with its reason (exit 1), a good one as done."""
    from pymavlink import mavutil

    from asfm.cli.main import main

    async def scenario():
        async with Flight([]) as fl:
            ctl = ["ctl", "--zenoh-endpoint", fl.endpoint, "--wait", "30"]
            fl.sim.set_command_fault(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, "deny")
            assert await asyncio.to_thread(main, [*ctl[:1], "takeoff", *ctl[1:]]) == 1
            out = capsys.readouterr().out
            assert "ok: taking off" in out and "takeoff: failed, IDLE (take-off failed:" in out, out
            fl.sim.set_command_fault(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, None)
            assert await asyncio.to_thread(main, [*ctl[:1], "takeoff", *ctl[1:]]) == 0
            assert "takeoff: done, FOLLOW (take-off complete)" in capsys.readouterr().out

    run(scenario(), 120.0)
