"""The MAVLink driver against the simulated vehicle, over real MAVLink on loopback UDP.

Both autopilot flavours. Each test gets its own port. Time constants are shortened through
constructor arguments (heartbeats at 20 Hz, short watchdog and command timeouts, a short
PX4 stream-before-OFFBOARD window) so the file runs in seconds; waits poll for a condition
with a generous deadline and never assert on durations. The driver keeps PX4's real rule
(> 1 s of setpoints, plus its margin) whatever the simulated window: it is the driver's.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import socket
import time
from collections.abc import AsyncIterator, Callable

import daemon_rig
import pytest
from pymavlink import mavutil

from asfm.drivers.mavlink.dialect import ARDUCOPTER, PX4
from asfm.drivers.mavlink.offboard import SetpointStream
from asfm.drivers.mavlink.vehicle import (
    STREAMED_MESSAGES,
    TYPE_MASK_VELOCITY,
    TYPE_MASK_VELOCITY_YAW,
    TYPE_MASK_VELOCITY_YAW_RATE,
    CommandError,
    EventKind,
    Vehicle,
    VehicleEvent,
)
from asfm.schemas import VehicleState
from asfm.sim.vehicle import SimVehicle

AUTOPILOTS = ["px4", "ardupilot"]
HOLD_MODE = {"px4": "POSCTL", "ardupilot": "LOITER"}  # what a pilot switches to
LAND_MODE = {"px4": "AUTO.LAND", "ardupilot": "LAND"}
GUIDED_MODE = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}

SIM_FAST = dict(
    heartbeat_rate_hz=20.0,
    telemetry_rate_hz=50.0,
    status_rate_hz=10.0,
    offboard_stream_min_s=0.3,
    offboard_loss_timeout_s=0.3,
    guided_timeout_s=0.5,
    takeoff_speed_mps=3.0,
    land_speed_mps=3.0,
    velocity_tau_s=0.1,
    max_accel_mps2=8.0,
    yaw_gain_per_s=8.0,
    max_yaw_rate_radps=4.0,
)
DRIVER_FAST = dict(
    heartbeat_timeout_s=0.4, command_timeout_s=0.3, command_retries=2, gcs_heartbeat_rate_hz=20.0
)
WAIT_S = 8.0  # deadline for any one condition: generous, this machine is shared and noisy


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(coro) -> None:
    asyncio.run(asyncio.wait_for(coro, 60.0))


wait_until = functools.partial(daemon_rig.wait_until, timeout_s=WAIT_S)  # this file's deadline


async def next_event(v: Vehicle, pred: Callable[[VehicleEvent], bool], what: str) -> VehicleEvent:
    async def scan() -> VehicleEvent:
        while True:
            ev = await v.events.get()
            if pred(ev):
                return ev

    try:
        return await asyncio.wait_for(scan(), WAIT_S)
    except TimeoutError:
        raise AssertionError(f"timed out waiting for event: {what}") from None


class Pump:
    """What the daemon does every tick: forward the drone's mocap pose, stream the setpoint."""

    def __init__(self, sim: SimVehicle, vehicle: Vehicle) -> None:
        self.sim, self.vehicle = sim, vehicle
        self.vision = True
        self.velocity: tuple[float, float, float] | None = None
        self.yaw: dict[str, float] = {}
        self._task: asyncio.Task | None = None

    async def _run(self) -> None:
        while True:
            s = self.sim.true_state()
            if self.vision:
                self.vehicle.send_vision_pose(s.position, s.orientation, time.monotonic())
            if self.velocity is not None:
                self.vehicle.send_velocity(self.velocity, **self.yaw)
            await asyncio.sleep(0.02)

    def __enter__(self) -> Pump:
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()


@contextlib.asynccontextmanager
async def pair(autopilot: str, sim_kw: dict | None = None, drv_kw: dict | None = None) -> AsyncIterator:
    port = free_udp_port()
    sim = SimVehicle(f"udpout:127.0.0.1:{port}", autopilot=autopilot, **{**SIM_FAST, **(sim_kw or {})})
    vehicle = Vehicle(f"udpin:127.0.0.1:{port}", **{**DRIVER_FAST, **(drv_kw or {})})
    await vehicle.start()
    sim.start()
    try:
        assert await vehicle.wait_connected(WAIT_S) == autopilot
        yield sim, vehicle
    finally:
        await vehicle.close()
        sim.stop()


async def enter_guided(sim: SimVehicle, v: Vehicle, pump: Pump) -> None:
    """PX4: start the stream and ask (the driver waits for its stream rule); ArduCopter: GUIDED."""
    if v.autopilot == "px4":
        pump.velocity = (0.0, 0.0, 0.0)
    await v.start_guided()
    # The mode, not `guided`: that one is true only once armed as well.
    await wait_until(lambda: v.state().mode == GUIDED_MODE[v.autopilot], "the driver to see the guided mode")


async def take_off(sim: SimVehicle, v: Vehicle, height_m: float) -> None:
    if v.autopilot == "ardupilot":
        await v.start_guided()
    await v.arm()
    await v.takeoff(height_m)
    await wait_until(lambda: v.state().landed_state == "in_air", "landed_state in_air (take-off complete)")
    # Settled at the height asked for, above the take-off point (PX4 got it as AMSL).
    assert sim.true_state().position[2] == pytest.approx(height_m, abs=0.1)
    assert v.state().position[2] == pytest.approx(height_m, abs=0.1)
    st = v.state()  # the one typed snapshot, the tick's as telemetry's
    assert isinstance(st, VehicleState) and st.armed and st.landed_state == "in_air"


# ----------------------------------------------------------------------------- connection


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_connects_detects_autopilot_and_reports_enu_state(autopilot):
    async def body():
        sim_kw = {"home_enu": (1.0, 2.0, 0.0), "home_yaw_rad": 0.5}
        async with pair(autopilot, sim_kw, {"stream_rate_hz": 20.0}) as (sim, v):
            # stream_rate_hz: SET_MESSAGE_INTERVAL for each message state() uses, on connection.
            n_streams = len(STREAMED_MESSAGES)
            await wait_until(lambda: v.counters["acks_accepted"] >= n_streams, "stream requests acked")
            await wait_until(lambda: v.state().position is not None, "LOCAL_POSITION_NED")
            st = v.state()
            assert st.connected and st.autopilot == autopilot and st.heartbeat_age_s is not None
            assert st.mode == sim.mode and not st.armed and not st.guided
            assert st.position == pytest.approx((1.0, 2.0, 0.0), abs=1e-5)
            await wait_until(lambda: v.state().attitude_rpy is not None, "ATTITUDE")
            assert v.state().attitude_rpy[2] == pytest.approx(0.5, abs=1e-5)
            await wait_until(lambda: v.state().landed_state == "on_ground", "EXTENDED_SYS_STATE")
            sim.set_battery_pct(42.0)
            await wait_until(lambda: v.state().battery_pct == 42.0, "the battery level")
            assert v.state().battery_v is not None and v.state().battery_v > 0
            outcome = await v.request_streams(20.0)
            assert set(outcome.values()) == {"accepted"} and "LOCAL_POSITION_NED" in outcome

    run(body())


def test_wait_connected_times_out_without_a_vehicle():
    async def body():
        v = Vehicle(f"udpin:127.0.0.1:{free_udp_port()}", **DRIVER_FAST)
        await v.start()
        try:
            with pytest.raises(TimeoutError, match="no autopilot HEARTBEAT"):
                await v.wait_connected(0.2)
            with pytest.raises(CommandError) as ei:
                await v.arm()
            assert ei.value.result == "not_connected"
            assert v.send_velocity((1.0, 0.0, 0.0)) is None
            assert v.counters["setpoints_dropped_not_connected"] == 1
        finally:
            await v.close()

    run(body())


# ----------------------------------------------------------------------------- arming and vision


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
@pytest.mark.parametrize("vision_message", ["vision_position_estimate", "odometry"])
def test_arm_refused_without_position_then_accepted_with_vision_pose(autopilot, vision_message):
    async def body():
        sim_kw = {"home_enu": (3.0, -1.0, 0.0), "home_yaw_rad": 2.0}
        async with pair(autopilot, sim_kw, {"vision_message": vision_message}) as (sim, v):
            with pytest.raises(CommandError) as ei:
                await v.arm()
            err = ei.value
            assert err.command == "COMPONENT_ARM_DISARM"
            assert err.result in ("MAV_RESULT_DENIED", "MAV_RESULT_FAILED") and err.code in (2, 4)
            assert "position" in str(err).lower()  # the autopilot's STATUSTEXT is carried along
            assert not sim.armed
            with Pump(sim, v):
                await wait_until(lambda: sim.counters["vision_poses"] >= 3, "vision poses at the sim")
                await v.arm()
                assert sim.armed
                await wait_until(lambda: v.state().armed, "the driver to see armed")
            # The pose crossed the wire in NED and comes back to the same ENU pose.
            pos, yaw = sim.last_vision_pose()
            assert pos == pytest.approx((3.0, -1.0, 0.0), abs=1e-5)
            assert yaw == pytest.approx(2.0, abs=1e-5)

    run(body())


def test_vision_pose_is_rate_limited():
    async def body():
        async with pair("px4", drv_kw={"vision_rate_hz": 1.0}) as (_sim, v):
            sent = [
                v.send_vision_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), time.monotonic()) for _ in range(5)
            ]
            assert sent == [True, False, False, False, False]
            assert v.counters["vision_rate_limited"] == 4

    run(body())


# ----------------------------------------------------------------------------- a whole flight


def _moved(before, after):
    return [a - b for a, b in zip(after, before, strict=True)]


def _stopped(sim: SimVehicle) -> bool:
    return math.hypot(*sim.true_state().velocity) < 0.02


async def _fly_axis(
    sim: SimVehicle, pump: Pump, velocity, axis: int, distance_m: float = 0.25
) -> list[float]:
    await wait_until(lambda: _stopped(sim), "the vehicle to stop")
    start = sim.true_state().position
    pump.velocity = velocity
    await wait_until(
        lambda: abs(sim.true_state().position[axis] - start[axis]) > distance_m, f"moving along axis {axis}"
    )
    pump.velocity = (0.0, 0.0, 0.0)
    return _moved(start, sim.true_state().position)


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
@pytest.mark.slow
def test_flight_takeoff_guided_velocity_yaw_land(autopilot):
    async def body():
        events: list[VehicleEvent] = []
        async with pair(autopilot, {"home_amsl_m": 123.4}) as (sim, v):
            v.on_event(events.append)
            with Pump(sim, v) as pump:
                await wait_until(lambda: sim.counters["vision_poses"] >= 3, "vision poses at the sim")
                await take_off(sim, v, 1.0)

                if autopilot == "px4":
                    # OFFBOARD without a setpoint stream: the driver refuses, and asks nothing.
                    commands = sim.counters["commands"]
                    with pytest.raises(CommandError) as ei:
                        await v.start_guided(wait_s=0.0)
                    assert ei.value.command == "DO_SET_MODE"
                    assert ei.value.result == "no_setpoint_stream"
                    assert sim.counters["commands"] == commands and sim.mode == "AUTO.LOITER"
                await enter_guided(sim, v, pump)
                assert sim.mode == GUIDED_MODE[autopilot]

                # Commanded ENU directions move the vehicle that way.
                east = await _fly_axis(sim, pump, (1.0, 0.0, 0.0), 0)
                assert east[0] > 0.25 and abs(east[1]) < 0.05 and abs(east[2]) < 0.05
                assert sim.last_setpoint().type_mask == TYPE_MASK_VELOCITY
                north = await _fly_axis(sim, pump, (0.0, 1.0, 0.0), 1)
                assert north[1] > 0.25 and abs(north[0]) < 0.1 and abs(north[2]) < 0.05
                up = await _fly_axis(sim, pump, (0.0, 0.0, 0.8), 2)
                assert up[2] > 0.25 and abs(up[0]) < 0.1 and abs(up[1]) < 0.1

                # Yaw: an ENU heading (north = π/2), then a counter-clockwise rate.
                pump.yaw = {"yaw_rad": math.pi / 2}
                await wait_until(lambda: abs(sim.true_state().yaw_rad - math.pi / 2) < 0.02, "yaw to north")
                assert sim.last_setpoint().type_mask == TYPE_MASK_VELOCITY_YAW
                yaw0 = sim.true_state().yaw_rad
                pump.yaw = {"yaw_rate_radps": 0.5}
                await wait_until(lambda: sim.true_state().yaw_rad > yaw0 + 0.2, "counter-clockwise yaw")
                assert sim.last_setpoint().type_mask == TYPE_MASK_VELOCITY_YAW_RATE
                pump.yaw = {}
                assert sim.counters["condition_yaw"] == 0

                await v.land()
                await wait_until(lambda: sim.true_state().on_ground and not sim.armed, "landing and disarm")
                await wait_until(
                    lambda: not v.state().armed and v.state().landed_state == "on_ground", "landed"
                )
                pump.velocity = None
            # Disarmed by landing, PX4 goes back to its last user mode (OFFBOARD); ArduCopter stays in
            # LAND. Either way `guided` is false: a disarmed vehicle follows nothing.
            after = GUIDED_MODE[autopilot] if autopilot == "px4" else LAND_MODE[autopilot]
            await wait_until(lambda: v.state().mode == after, f"the mode after landing: {after}")
            assert not v.state().guided
            left_guided = [
                e for e in events if e.kind == "mode_changed" and e.previous_mode == GUIDED_MODE[autopilot]
            ]
            assert [e.mode for e in left_guided] == [LAND_MODE[autopilot]]
            assert not left_guided[0].pilot_takeover  # we asked for it
            assert v.counters["pilot_takeovers"] == 0
            assert v.counters["setpoints_sent"] > 0 and v.last_setpoint_handoff_s is not None
            assert events and all(isinstance(e.kind, EventKind) for e in events)

    run(body())


def test_send_velocity_rejects_two_yaw_channels_and_bad_numbers():
    async def body():
        async with pair("px4") as (_sim, v):
            with pytest.raises(ValueError, match="not both"):
                v.send_velocity((0.0, 0.0, 0.0), yaw_rad=0.0, yaw_rate_radps=0.1)
            with pytest.raises(ValueError, match="finite"):
                v.send_velocity((math.nan, 0.0, 0.0))
            with pytest.raises(ValueError, match="three numbers"):
                v.send_velocity((1.0, 2.0))
            assert v.counters["setpoints_sent"] == 0

    run(body())


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_acceleration_feedforward_goes_out_in_ned_with_its_mask_bits_cleared(autopilot):
    """The drag feed-forward rides in SET_POSITION_TARGET_LOCAL_NED's afx/afy/afz (ENU → NED),
    with the AX/AY/AZ ignore bits cleared; without one the mask is the plain velocity mask."""
    acc_bits = (mavutil.mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                | mavutil.mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                | mavutil.mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)

    async def body():
        async with pair(autopilot) as (sim, v):
            await wait_until(lambda: v.state().connected, "connected")
            with pytest.raises(ValueError, match="finite"):
                v.send_velocity((1.0, 0.0, 0.0), accel_enu=(math.inf, 0.0, 0.0))
            n = sim.counters["setpoints"]
            assert v.send_velocity((1.0, 2.0, 0.5), yaw_rad=0.3, accel_enu=(0.4, -0.2, 0.1)) is not None
            await wait_until(lambda: sim.counters["setpoints"] > n, "the setpoint at the sim")
            sp = sim.last_setpoint()
            assert sp.type_mask == TYPE_MASK_VELOCITY_YAW & ~acc_bits
            assert sp.accel_ned == pytest.approx((-0.2, 0.4, -0.1))  # NED: north, east, down
            assert sp.velocity_ned == pytest.approx((2.0, 1.0, -0.5))
            n = sim.counters["setpoints"]
            v.send_velocity((1.0, 0.0, 0.0))
            await wait_until(lambda: sim.counters["setpoints"] > n, "the second setpoint")
            assert sim.last_setpoint().type_mask == TYPE_MASK_VELOCITY
            assert sim.last_setpoint().accel_ned is None

    run(body())


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_takeoff_refused_while_disarmed_reports_result(autopilot):
    async def body():
        async with pair(autopilot, {"own_position_estimate": True}) as (sim, v):
            with pytest.raises(CommandError) as ei:
                await v.takeoff(1.0)
            assert ei.value.command == "NAV_TAKEOFF"
            assert ei.value.result in ("MAV_RESULT_DENIED", "MAV_RESULT_FAILED")
            assert sim.true_state().on_ground

    run(body())


# ----------------------------------------------------------------------------- PX4's stream rule

NOT_AVAILABLE = "Switching to Offboard is currently not available"  # PX4's (and the sim's) refusal


def test_px4_offboard_is_asked_only_once_the_drivers_own_setpoints_qualify():
    """Stream and ask at once: the driver holds the request until its own count of sent setpoints
    satisfies PX4's rule (> 1 s at > 2 Hz, the simulated PX4's real window), so the autopilot
    accepts the first request and never says it is not available."""
    async def body():
        async with pair("px4", {"own_position_estimate": True, "offboard_stream_min_s": 1.0}) as (sim, v):
            texts: list[str] = []
            v.on_event(lambda e: texts.append(e.text) if e.kind is EventKind.STATUSTEXT else None)
            with Pump(sim, v) as pump:
                assert not v.can_start_guided
                pump.velocity = (0.0, 0.0, 0.0)
                await v.start_guided()
                assert sim.mode == "OFFBOARD"
                need_s, n_need = v.offboard.required
                ran_s, n = v.offboard.stream.running(time.monotonic(), 1.0 / PX4.guided_stream_min_rate_hz)
                assert need_s > PX4.guided_stream_s and ran_s >= need_s and n >= n_need
                assert v.can_start_guided
            assert v.counters["offboard_start_retries"] == 0
            assert not [t for t in texts if NOT_AVAILABLE in t]

    run(body())


def test_px4_offboard_is_asked_again_while_the_autopilot_still_refuses():
    """An autopilot that sees the stream later than the driver sent it (a loaded link): it refuses
    the first request; the driver asks again while the stream goes on, and gets OFFBOARD."""
    async def body():
        async with pair("px4", {"own_position_estimate": True, "offboard_stream_min_s": 1.8}) as (sim, v):
            with Pump(sim, v) as pump:
                pump.velocity = (0.0, 0.0, 0.0)
                await v.start_guided(wait_s=5.0)
                assert sim.mode == "OFFBOARD"
            assert v.counters["offboard_start_retries"] >= 1

    run(body())


def test_px4_offboard_is_not_asked_when_the_stream_has_gaps():
    """Setpoints at 1.5 Hz (gaps longer than PX4's 0.5 s) never make a stream: the driver waits out
    its time and refuses without sending the mode request."""
    async def body():
        async with pair("px4", {"own_position_estimate": True}) as (sim, v):
            async def slow_stream() -> None:
                while True:
                    v.send_velocity((0.0, 0.0, 0.0))
                    await asyncio.sleep(1 / 1.5)

            n_streams = len(STREAMED_MESSAGES)  # the connection's stream requests are answered first
            await wait_until(lambda: v.counters["acks_accepted"] >= n_streams, "stream requests acked")
            task = asyncio.ensure_future(slow_stream())
            try:
                commands = sim.counters["commands"]
                with pytest.raises(CommandError) as ei:
                    await v.start_guided(wait_s=2.0)
                assert ei.value.result == "no_setpoint_stream" and "needs" in ei.value.detail
                assert sim.counters["commands"] == commands and sim.mode != "OFFBOARD"
                assert v.counters["offboard_start_refused"] == 1
            finally:
                task.cancel()

    run(body())


def test_setpoint_stream_count_restarts_after_a_gap():
    s = SetpointStream()
    assert s.running(0.0, 0.5) == (0.0, 0)
    for i in range(11):
        s.sent(i * 0.1, 0.5)
    assert s.running(1.0, 0.5) == (pytest.approx(1.0), 11)
    assert s.running(1.6, 0.5) == (0.0, 0)  # broken off: nothing sent for longer than the gap
    s.sent(1.7, 0.5)
    assert s.running(1.7, 0.5) == (0.0, 1)
    s.reset()
    assert s.running(1.7, 0.5) == (0.0, 0)


def test_dialects_state_their_stream_rule():
    assert PX4.needs_stream_before_guided and PX4.guided_stream_s == 1.0
    assert PX4.guided_stream_min_rate_hz == 2.0
    assert not ARDUCOPTER.needs_stream_before_guided


# ----------------------------------------------------------------------------- typed events and state


def test_event_kinds_are_a_closed_set():
    ev = VehicleEvent("link_lost", 0.0)  # type: ignore[arg-type]
    assert ev.kind is EventKind.LINK_LOST and ev.kind == "link_lost"
    with pytest.raises(ValueError):
        VehicleEvent("_streams_silent", 0.0)  # type: ignore[arg-type]


def test_state_is_one_typed_snapshot_in_enu():
    async def body():
        sim_kw = {"home_enu": (1.0, 2.0, 0.0), "home_yaw_rad": 0.5}
        async with pair("px4", sim_kw) as (_sim, v):
            await wait_until(lambda: v.state().attitude_rpy is not None and v.state().position is not None,
                             "position and attitude")
            a, b = v.state(), v.state()
            assert isinstance(a, VehicleState) and b.seq > a.seq
            assert a.position == pytest.approx((1.0, 2.0, 0.0), abs=1e-5)
            assert a.attitude_rpy[2] == pytest.approx(0.5, abs=1e-5)
            pose = v.pose_enu()
            assert pose is not None and pose.position == pytest.approx(a.position, abs=1e-5)

    run(body())


# ----------------------------------------------------------------------------- failures


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_unsupported_command_raises_with_result_name(autopilot):
    async def body():
        async with pair(autopilot) as (_sim, v):
            with pytest.raises(CommandError) as ei:
                await v.command_long(31000, (1.0,))  # MAV_CMD_WAYPOINT_USER_1: nobody implements it
            assert ei.value.result == "MAV_RESULT_UNSUPPORTED" and ei.value.code == 3
            assert ei.value.command == "WAYPOINT_USER_1"

    run(body())


def test_silent_vehicle_gives_timeout_after_retries():
    async def body():
        async with pair("ardupilot") as (sim, v):
            sim.pause_link()
            before_sim, before_drv = sim.counters["commands"], v.counters["commands_sent"]
            with pytest.raises(CommandError) as ei:
                await v.arm()
            assert ei.value.result == "timeout" and ei.value.code is None
            assert v.counters["commands_sent"] - before_drv == 1 + DRIVER_FAST["command_retries"]
            assert sim.counters["commands"] == before_sim
            sim.resume_link()

    run(body())


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_link_loss_and_return_are_reported(autopilot):
    async def body():
        async with pair(autopilot) as (sim, v):
            sim.pause_link()
            ev = await next_event(v, lambda e: e.kind == "link_lost", "link_lost")
            assert ev.kind is EventKind.LINK_LOST and ev.autopilot == autopilot
            assert not v.state().connected
            sim.resume_link()
            await next_event(v, lambda e: e.kind == "link_restored", "link_restored")
            assert v.state().connected and v.counters["link_lost"] == 1

    run(body())


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_a_streaming_vehicle_gone_quiet_is_lost_before_its_heartbeat_times_out(autopilot, caplog):
    """A link silent without closing (a relay that drops every byte, a radio out of range): the
    vehicle streamed, then sent nothing. With a 60 s heartbeat time-out it is reported lost after
    ``stream_silence_s``, the reason named (a real PX4 fails safe after COM_OF_LOSS_T, long before
    a 3 s heartbeat time-out would tell the daemon)."""
    async def body():
        drv = {"heartbeat_timeout_s": 60.0, "stream_silence_s": 0.3}
        async with pair(autopilot, None, drv) as (sim, v):
            await wait_until(lambda: v._link.streaming, "the vehicle to be streaming")
            sim.pause_link()
            await next_event(v, lambda e: e.kind == "link_lost", "link_lost, long before 60 s")
            assert "streams silent for" in caplog.text and not v.state().connected
            sim.resume_link()
            await next_event(v, lambda e: e.kind == "link_restored", "link_restored")

    with caplog.at_level(logging.WARNING, logger="asfm.drivers.mavlink.link"):
        run(body())


def test_a_vehicle_that_sends_only_heartbeats_is_not_lost_between_them():
    """Streams never asked (ArduCopter sends only HEARTBEAT then): a 1 s gap between heartbeats is
    no silence, whatever ``stream_silence_s``; only the heartbeat time-out counts."""
    async def body():
        drv = {"heartbeat_timeout_s": 5.0, "stream_silence_s": 0.3, "stream_rate_hz": None}
        async with pair("ardupilot", {"heartbeat_rate_hz": 1.0}, drv) as (_sim, v):
            await asyncio.sleep(3.5)
            assert not v._link.streaming and v.state().connected and v.counters["link_lost"] == 0

    run(body())


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_pilot_takeover_is_reported(autopilot):
    async def body():
        async with pair(autopilot, {"own_position_estimate": True}) as (sim, v):
            with Pump(sim, v) as pump:
                pump.vision = False
                await enter_guided(sim, v, pump)
                sim.pilot_set_mode(HOLD_MODE[autopilot])
                ev = await next_event(
                    v,
                    lambda e: e.kind == "mode_changed" and e.previous_mode == GUIDED_MODE[autopilot],
                    "takeover",
                )
            assert ev.pilot_takeover
            assert ev.previous_mode == GUIDED_MODE[autopilot] and ev.mode == HOLD_MODE[autopilot]
            assert not v.state().guided

    run(body())


def test_px4_offboard_loss_failsafe_leaves_offboard_and_is_not_our_request():
    async def body():
        async with pair("px4", {"own_position_estimate": True}) as (sim, v):
            with Pump(sim, v) as pump:
                await take_off(sim, v, 1.0)  # PX4 takes no failsafe action while disarmed
                await enter_guided(sim, v, pump)
                pump.velocity = None  # the stream stops
                ev = await next_event(
                    v,
                    lambda e: e.kind == "mode_changed" and e.previous_mode == "OFFBOARD",
                    "leaving OFFBOARD",
                )
            assert ev.previous_mode == "OFFBOARD" and ev.mode == "AUTO.LOITER" and ev.pilot_takeover
            assert sim.counters["offboard_failsafes"] == 1

    run(body())


def test_ardupilot_guided_timeout_stops_the_vehicle():
    async def body():
        async with pair("ardupilot", {"own_position_estimate": True}) as (sim, v):
            with Pump(sim, v) as pump:
                await take_off(sim, v, 1.0)
                pump.velocity = (1.0, 0.0, 0.0)
                await wait_until(lambda: sim.true_state().velocity[0] > 0.9, "flying east")
                pump.velocity = None  # the stream stops: ArduCopter keeps the last command until GUID_TIMEOUT
                await wait_until(lambda: sim.counters["guided_timeouts"] == 1, "GUID_TIMEOUT")
                await wait_until(lambda: abs(sim.true_state().velocity[0]) < 0.05, "stopping")
            assert sim.mode == "GUIDED" and v.state().guided

    run(body())


def test_gcs_heartbeat_stops_while_unhealthy():
    async def body():
        async with pair("px4") as (sim, v):
            await wait_until(lambda: sim.counters["gcs_heartbeats"] >= 3, "GCS heartbeats at the sim")
            v.set_gcs_healthy(False)
            await asyncio.sleep(0.1)  # let a datagram already in flight arrive
            n = sim.counters["gcs_heartbeats"]
            await asyncio.sleep(0.5)  # ten heartbeat periods at 20 Hz
            assert sim.counters["gcs_heartbeats"] == n
            v.set_gcs_healthy(True)
            await wait_until(lambda: sim.counters["gcs_heartbeats"] > n + 1, "GCS heartbeats again")

    run(body())


# ----------------------------------------------------------------------------- dialects (no I/O)


@pytest.mark.parametrize("d", [PX4, ARDUCOPTER], ids=["px4", "ardupilot"])
def test_every_mode_name_round_trips_through_custom_mode(d):
    values = [d.custom_mode(name) for name in d.modes]
    assert len(set(values)) == len(values)
    for name in d.modes:
        assert d.mode_name(d.custom_mode(name)) == name
    with pytest.raises(ValueError, match="unknown"):
        d.custom_mode("NO_SUCH_MODE")


def test_px4_mode_encoding_and_set_mode_params():
    assert PX4.custom_mode("OFFBOARD") == 6 << 16
    assert PX4.custom_mode("AUTO.LOITER") == 4 << 16 | 3 << 24
    assert PX4.set_mode_params("OFFBOARD") == (1.0, 6.0, 0.0)
    assert PX4.set_mode_params("AUTO.LAND") == (1.0, 4.0, 6.0)
    assert PX4.mode_name(4 << 16 | 77 << 24) == "AUTO.SUB77"  # unknown sub-mode still named
    assert ARDUCOPTER.set_mode_params("GUIDED") == (1.0, 4.0, 0.0)
    assert ARDUCOPTER.mode_name(99) == "MODE_99"


def test_takeoff_altitude_is_amsl_for_px4_and_relative_for_ardupilot():
    assert PX4.takeoff_param7(2.0, 100.0) == 102.0
    assert math.isnan(PX4.takeoff_param7(2.0, None))
    assert ARDUCOPTER.takeoff_param7(2.0, 100.0) == 2.0
