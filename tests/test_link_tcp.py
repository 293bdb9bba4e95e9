"""The MAVLink link survives its autopilot: TCP as ArduPilot's SITL serves it, kill, reboot, streams.

Against the simulated vehicle's TCP server (``tcpin:127.0.0.1:0``, as SITL's tcp:5760) and UDP.
Every wait polls a condition with a generous deadline; the one timing bound (the event loop's
longest stall while the link is down, < 50 ms) is a behaviour bound with a wide margin: a
send that waits on the dead link stalls for seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import time
from collections.abc import AsyncIterator

import pytest
from daemon_rig import wait_until

from asfm.drivers.mavlink.link import mavutil
from asfm.drivers.mavlink.vehicle import CommandError, EventKind, LocalFrame, Vehicle, VehicleEvent
from asfm.sim.vehicle import SimVehicle

SIM_FAST = dict(
    heartbeat_rate_hz=20.0,
    telemetry_rate_hz=50.0,
    status_rate_hz=10.0,
    takeoff_speed_mps=3.0,
    land_speed_mps=3.0,
    velocity_tau_s=0.1,
    max_accel_mps2=8.0,
)
HB_TIMEOUT_S = 0.5
DRIVER_FAST = dict(
    heartbeat_timeout_s=HB_TIMEOUT_S, command_timeout_s=0.3, command_retries=2, gcs_heartbeat_rate_hz=20.0,
    reconnect_min_s=0.05, reconnect_max_s=0.2,
)
WAIT_S = 10.0


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(coro) -> None:
    asyncio.run(asyncio.wait_for(coro, 90.0))




class Events:
    def __init__(self, v: Vehicle) -> None:
        self.seen: list[tuple[float, VehicleEvent]] = []
        v.on_event(lambda e: self.seen.append((time.monotonic(), e)))

    def kinds(self) -> list[str]:
        return [e.kind for _, e in self.seen]

    async def wait(self, kind: str, after: int = 0) -> tuple[float, VehicleEvent]:
        await wait_until(lambda: any(e.kind == kind for _, e in self.seen[after:]), f"event {kind}")
        return next((t, e) for t, e in self.seen[after:] if e.kind == kind)


class Pump:
    """The daemon's hot path: vision pose and velocity setpoint at 50 Hz from the loop; records the
    longest gap between iterations (a stall of the loop)."""

    def __init__(self, sim: SimVehicle, v: Vehicle) -> None:
        self.sim, self.v = sim, v
        self.velocity: tuple[float, float, float] | None = (0.0, 0.0, 0.0)
        self.max_gap_s = 0.0
        self.max_call_s = 0.0
        self.watch = False
        self._task: asyncio.Task | None = None

    async def _run(self) -> None:
        last = time.monotonic()
        while True:
            s = self.sim.true_state()
            t0 = time.monotonic()
            self.v.send_vision_pose(s.position, s.orientation, t0)
            if self.velocity is not None:
                self.v.send_velocity(self.velocity)
            t1 = time.monotonic()
            await asyncio.sleep(0.02)
            now = time.monotonic()
            if self.watch:
                self.max_call_s = max(self.max_call_s, t1 - t0)
                self.max_gap_s = max(self.max_gap_s, now - last - 0.02)
            last = now

    def __enter__(self) -> Pump:
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()


@contextlib.asynccontextmanager
async def tcp_pair(autopilot: str = "ardupilot", sim_kw: dict | None = None,
                   drv_kw: dict | None = None) -> AsyncIterator:
    sim = SimVehicle("tcpin:127.0.0.1:0", autopilot=autopilot, **{**SIM_FAST, **(sim_kw or {})}).start()
    v = Vehicle(sim.url_for_gcs, **{**DRIVER_FAST, **(drv_kw or {})})
    try:
        await v.start()
        assert await v.wait_connected(WAIT_S) == autopilot
        yield sim, v
    finally:
        await v.close()
        sim.stop()


async def take_off(sim: SimVehicle, v: Vehicle, pump: Pump, height_m: float = 1.0) -> None:
    await wait_until(lambda: sim.counters["vision_poses"] >= 3, "vision poses at the sim")
    await v.start_guided()
    await v.arm()
    await v.takeoff(height_m)
    await wait_until(lambda: v.state().landed_state == "in_air", "in the air (EXTENDED_SYS_STATE)")


# ----------------------------------------------------------------------------- TCP


def test_tcp_connect_streams_on_request_and_arming_refused_before_position():
    """ArduPilot over TCP: telemetry only after the driver asks; arming refused until the EKF has
    a position (the vision pose), with the autopilot's reason."""
    async def body():
        async with tcp_pair("ardupilot") as (sim, v):
            assert sim.tcp_connections == 1
            await wait_until(lambda: v.state().landed_state == "on_ground", "EXTENDED_SYS_STATE (asked for)")
            await wait_until(lambda: v.state().position is not None, "LOCAL_POSITION_NED (asked for)")
            assert sim.counters["stream_requests"] >= 7
            with pytest.raises(CommandError) as ei:
                await v.arm()
            assert ei.value.result == "MAV_RESULT_FAILED" and "Position Estimate" in str(ei.value)
            with Pump(sim, v):
                await wait_until(lambda: sim.counters["vision_poses"] >= 3, "vision poses over TCP")
                await v.arm()
            await wait_until(lambda: v.state().armed, "armed")

    run(body())


def test_tcp_autopilot_killed_loop_never_stalls_loss_declared_and_link_renewed(caplog):
    """The autopilot dies in flight and comes back (a new boot, disarmed on the ground): the loop
    sending at 50 Hz never waits on the dead link, loss is declared within the heartbeat
    time-out, the log says it once, the link reconnects and every piece of state is renewed."""
    async def body():
        async with tcp_pair("ardupilot") as (sim, v):
            ev = Events(v)
            with Pump(sim, v) as pump:
                await take_off(sim, v, pump)
                requests_before = sim.counters["stream_requests"]
                caplog.clear()
                with caplog.at_level(logging.WARNING, logger="asfm.drivers.mavlink.link"):
                    pump.watch = True
                    n = len(ev.seen)
                    t_kill = time.monotonic()
                    sim.kill()
                    t_lost, _ = await ev.wait("link_lost", n)
                    assert t_lost - t_kill < HB_TIMEOUT_S + 0.5
                    st = v.state()
                    assert not st.connected and st.mode == "" and st.landed_state == "unknown"
                    assert st.position is None and not st.armed
                    await asyncio.sleep(2.0)  # down for a while; the driver retries in the background
                    assert v.send_velocity((0.0, 0.0, 0.0)) is None
                    pump.watch = False
                    link_logs = [r for r in caplog.records if r.name == "asfm.drivers.mavlink.link"]
                assert pump.max_gap_s < 0.05, f"loop stalled {pump.max_gap_s * 1e3:.0f} ms"
                assert pump.max_call_s < 0.05, f"a send took {pump.max_call_s * 1e3:.0f} ms"
                assert not any(r.exc_info for r in link_logs), "no tracebacks"
                assert len(link_logs) <= 6, [r.getMessage() for r in link_logs]
                assert v.counters["connect_failures"] >= 2  # it kept trying

                sim.revive()
                await ev.wait("link_restored", n)
                await wait_until(lambda: v.state().landed_state == "on_ground", "landed state renewed")
                assert sim.counters["stream_requests"] > requests_before
                assert sim.tcp_connections == 2
                await ev.wait("rebooted", n)
                st = v.state()
                assert st.connected and not st.armed and st.mode == "STABILIZE"
                assert v.counters["reconnects"] >= 1

    run(body())


def test_tcp_autopilot_not_listening_yet_waits_with_one_line(caplog):
    """``asfm run`` before the SITL: start() returns, one clear line, connects when it listens."""
    async def body():
        port = free_port()
        v = Vehicle(f"tcp:127.0.0.1:{port}", **DRIVER_FAST)
        with caplog.at_level(logging.WARNING, logger="asfm.drivers.mavlink.link"):
            await v.start()  # must not raise
            try:
                await wait_until(lambda: v.counters["connect_failures"] >= 5, "several attempts")
                lines = [r for r in caplog.records if r.name == "asfm.drivers.mavlink.link"]
                assert len(lines) == 1 and not lines[0].exc_info
                assert "waiting for the autopilot" in lines[0].getMessage()
                assert f"127.0.0.1:{port}" in lines[0].getMessage()
                with SimVehicle(f"tcpin:127.0.0.1:{port}", autopilot="ardupilot", **SIM_FAST):
                    assert await v.wait_connected(WAIT_S) == "ardupilot"
                    await wait_until(lambda: v.state().landed_state == "on_ground", "streams")
            finally:
                await v.close()

    run(body())


def test_bad_url_is_one_clear_error():
    with pytest.raises(ValueError, match="tcp:HOST:PORT"):
        Vehicle("tcp:5760")


# ----------------------------------------------------------------------------- UDP and faults


@contextlib.asynccontextmanager
async def udp_pair(autopilot: str = "ardupilot", sim_kw: dict | None = None,
                   drv_kw: dict | None = None) -> AsyncIterator:
    port = free_port(socket.SOCK_DGRAM)
    sim = SimVehicle(f"udpout:127.0.0.1:{port}", autopilot=autopilot, **{**SIM_FAST, **(sim_kw or {})})
    v = Vehicle(f"udpin:127.0.0.1:{port}", **{**DRIVER_FAST, **(drv_kw or {})})
    await v.start()
    sim.start()
    try:
        assert await v.wait_connected(WAIT_S) == autopilot
        yield sim, v
    finally:
        await v.close()
        sim.stop()


@pytest.mark.parametrize("downtime_s", [2.0, 0.1], ids=["slower-than-timeout", "quicker-than-timeout"])
@pytest.mark.slow
def test_reboot_in_flight_is_reported_and_landed_state_renewed(downtime_s):
    """After a reboot ArduCopter streams nothing until asked again: the landed state must not stay
    'in_air' (the take-off would be refused as 'already in the air')."""
    async def body():
        async with udp_pair("ardupilot") as (sim, v):
            ev = Events(v)
            with Pump(sim, v) as pump:
                await take_off(sim, v, pump)
                n = len(ev.seen)
                requests = sim.counters["stream_requests"]
                sim.reboot(downtime_s)
                _, rb = await ev.wait("rebooted", n)
                # Its clock went back, or (up only briefly before) advanced by less than the wall time.
                assert rb.boot_ms is not None and rb.previous_boot_ms is not None
                assert sim.counters["reboots"] == 1
                await wait_until(lambda: v.state().landed_state == "on_ground", "landed state renewed")
                assert sim.counters["stream_requests"] > requests
                assert not v.state().armed and v.state().mode == "STABILIZE"
                if downtime_s > HB_TIMEOUT_S:
                    assert "link_lost" in ev.kinds()[n:] and "link_restored" in ev.kinds()[n:]
                # Flyable again: arm and take off after the reboot.
                await take_off(sim, v, pump)
            # Typed kinds only: the driver's own renewals (streams silent) are never events.
            assert all(isinstance(k, EventKind) for k in ev.kinds())

    run(body())


def test_heartbeats_lost_and_back_state_forgotten_then_renewed():
    async def body():
        async with udp_pair("px4") as (sim, v):
            ev = Events(v)
            await wait_until(lambda: v.state().landed_state == "on_ground", "landed state")
            sim.set_heartbeats(False)
            await ev.wait("link_lost")
            st = v.state()
            # The mode is a heartbeat's: forgotten with the link. (The landed state is forgotten too,
            # but the sim's EXTENDED_SYS_STATE keeps coming without heartbeats and may be heard again
            # before this line runs on a busy machine: not asserted here.)
            assert st.mode == "" and not st.connected
            sim.set_heartbeats(True)
            await ev.wait("link_restored")
            await wait_until(lambda: v.state().mode == "AUTO.LOITER", "mode heard again")
            await wait_until(lambda: v.state().landed_state == "on_ground", "landed state heard again")
            assert "rebooted" not in ev.kinds()  # same boot

    run(body())


@pytest.mark.parametrize("fault", ["deny", "ignore"])
def test_command_denied_or_never_acknowledged(fault):
    async def body():
        async with udp_pair("ardupilot", {"own_position_estimate": True}) as (sim, v):
            sim.set_command_fault(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, fault)
            with pytest.raises(CommandError) as ei:
                await v.arm()
            assert ei.value.result == ("MAV_RESULT_DENIED" if fault == "deny" else "timeout")
            assert not sim.armed
            sim.set_command_fault(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, None)
            await v.arm()
            assert sim.armed

    run(body())


def test_vehicle_pose_in_site_enu_through_the_local_frame_and_ekf_origin():
    """LOCAL_POSITION_NED + ATTITUDE → site ENU through the configured alignment; setpoints go the
    other way; SET_GPS_GLOBAL_ORIGIN is sent and confirmed."""
    async def body():
        frame = LocalFrame(origin_enu=(10.0, 5.0, 0.0), yaw_rad=math.pi / 2)
        origin = (47.397742, 8.545594, 488.0)
        kw = {"local_frame": frame, "ekf_origin": origin}
        async with udp_pair("px4", {"home_enu": (1.0, 2.0, 0.0), "home_yaw_rad": 0.5},
                            kw) as (sim, v):
            poses = []
            v.on_pose(poses.append)
            await wait_until(lambda: v.pose_enu() is not None and v.pose_enu().orientation is not None,
                             "a pose")
            pose = v.pose_enu()
            # Local (1, 2, 0) rotated by +90° about up: (−2, 1, 0); plus the origin.
            assert pose.position == pytest.approx((8.0, 6.0, 0.0), abs=1e-5)
            yaw = math.atan2(2 * pose.orientation[2] * pose.orientation[3],
                             1 - 2 * pose.orientation[2] ** 2)
            assert yaw == pytest.approx(0.5 + math.pi / 2, abs=1e-5)
            assert v.state().position == pytest.approx((8.0, 6.0, 0.0), abs=1e-5)
            await wait_until(lambda: len(poses) >= 2, "on_pose callbacks")
            assert poses[-1].stamp_s <= time.monotonic()
            # Site north (0, 1, 0) is the vehicle's local east: NED (0, 1, 0).
            v.send_velocity((0.0, 1.0, 0.0))
            await wait_until(lambda: sim.last_setpoint() is not None, "the setpoint")
            assert sim.last_setpoint().velocity_ned == pytest.approx((0.0, 1.0, 0.0), abs=1e-6)
            await wait_until(lambda: v.ekf_origin_confirmed, "GPS_GLOBAL_ORIGIN")
            assert sim.ekf_origin == pytest.approx(origin, abs=1e-6)

    run(body())
