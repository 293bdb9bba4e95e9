"""The vehicle's own link-loss failsafe: the parameter part of the driver, the parameters that
decide what the autopilot does when our link goes silent, and ``[vehicle] enforce_failsafe``.

Against the simulated autopilots over real MAVLink on loopback UDP (both flavours), then the real
daemon in-process (``daemon_rig``). Waits poll for a condition with a generous deadline; distances
come from the simulator's true state. Found flying a real ArduCopter 4.7: with the TCP link open
but silent, GUIDED kept flying the last velocity command for GUID_TIMEOUT, then hovered.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import struct
import time
from collections.abc import AsyncIterator, Callable

import pytest
from daemon_rig import WAIT_S, DaemonRig, free_port, run, wait_until

from asfm.daemon.config import VehicleSection, load_config
from asfm.drivers.mavlink.link import mavutil
from asfm.drivers.mavlink.params import FailsafePolicy, ParamError, decode_value, encode_value
from asfm.drivers.mavlink.vehicle import Vehicle
from asfm.sim.feed import MocapFeed
from asfm.sim.scenario import load_scenario
from asfm.sim.vehicle import SimVehicle

_M = mavutil.mavlink
AUTOPILOTS = ["px4", "ardupilot"]
SIM_FAST = dict(heartbeat_rate_hz=20.0, telemetry_rate_hz=50.0, status_rate_hz=10.0,
                offboard_stream_min_s=0.3, takeoff_speed_mps=3.0, land_speed_mps=3.0,
                own_position_estimate=True)
DRIVER_FAST = dict(heartbeat_timeout_s=0.4, command_timeout_s=0.3, command_retries=2,
                   gcs_heartbeat_rate_hz=20.0)
SPEED_MPS = 1.1  # the walking speed the drift was measured at


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.asynccontextmanager
async def pair(autopilot: str, sim_kw: dict | None = None, policy: FailsafePolicy | None = None,
               ) -> AsyncIterator[tuple[SimVehicle, Vehicle]]:
    port = free_udp_port()
    sim = SimVehicle(f"udpout:127.0.0.1:{port}", autopilot=autopilot, **{**SIM_FAST, **(sim_kw or {})})
    vehicle = Vehicle(f"udpin:127.0.0.1:{port}", failsafe=policy, **DRIVER_FAST)
    await vehicle.start()
    sim.start()
    try:
        assert await vehicle.wait_connected(WAIT_S) == autopilot
        assert await vehicle.failsafe.wait(WAIT_S), "the failsafe check at connection"
        yield sim, vehicle
    finally:
        await vehicle.close()
        sim.stop()


class Stream:
    """What the daemon does every tick: a velocity setpoint (None: silence)."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self.velocity: tuple[float, float, float] | None = None

    async def _run(self) -> None:
        while True:
            if self.velocity is not None:
                self.vehicle.send_velocity(self.velocity)
            await asyncio.sleep(0.02)

    def __enter__(self) -> Stream:
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    def __exit__(self, *exc: object) -> None:
        self._task.cancel()


async def take_off(sim: SimVehicle, v: Vehicle, stream: Stream, height_m: float = 1.0) -> None:
    if v.autopilot == "ardupilot":
        await v.start_guided()
    await v.arm()
    await v.takeoff(height_m)
    await wait_until(lambda: v.state().landed_state == "in_air", "the take-off")
    if v.autopilot == "px4":
        stream.velocity = (0.0, 0.0, 0.0)
        await v.start_guided()
    await wait_until(lambda: sim.mode == v.dialect.guided_mode, "the guided mode")


def east(sim: SimVehicle) -> float:
    return sim.true_state().position[0]


async def excursion(sim: SimVehicle, until: Callable[[], bool], timeout_s: float) -> tuple[float, float]:
    """(largest, last) eastward distance from where the vehicle is now, sampled until ``until``."""
    x0, top = east(sim), 0.0
    deadline = time.monotonic() + timeout_s
    while not until():
        if time.monotonic() > deadline:
            raise AssertionError("timed out waiting for the vehicle to come to rest")
        top = max(top, east(sim) - x0)
        await asyncio.sleep(0.01)
    return max(top, east(sim) - x0), east(sim) - x0


def at_rest(sim: SimVehicle) -> bool:
    return math.hypot(*sim.true_state().velocity[:2]) < 0.03


# ----------------------------------------------------------------------------- the parameter part


def test_values_travel_cast_for_ardupilot_and_bytewise_for_px4():
    """ArduPilot casts an integer into PARAM_VALUE's float; PX4 copies its bytes (MAVSDK does the
    same by autopilot); REAL32 is the float itself; a value the type cannot hold is refused."""
    int32, int8, real32 = _M.MAV_PARAM_TYPE_INT32, _M.MAV_PARAM_TYPE_INT8, _M.MAV_PARAM_TYPE_REAL32
    assert encode_value("FS_GCS_ENABLE", 5, int8, bytewise=False) == 5.0
    raw = encode_value("COM_OBL_RC_ACT", 4, int32, bytewise=True)
    assert struct.pack("<f", raw) == struct.pack("<i", 4) and raw != 4.0
    assert decode_value(raw, int32, bytewise=True) == 4
    assert decode_value(encode_value("X", -1, int32, bytewise=True), int32, bytewise=True) == -1
    assert decode_value(5.0, int8, bytewise=False) == 5
    assert encode_value("GUID_TIMEOUT", 0.5, real32, bytewise=True) == 0.5
    for bad in (2.5, 300):
        with pytest.raises(ParamError, match=r"parameter FS_GCS_ENABLE: bad_value"):
            encode_value("FS_GCS_ENABLE", bad, int8, bytewise=False)


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_params_read_set_checked_back_and_unknown_ones_named(autopilot):
    int_name, float_name = {"px4": ("COM_OBL_RC_ACT", "COM_OF_LOSS_T"),
                            "ardupilot": ("FS_GCS_ENABLE", "GUID_TIMEOUT")}[autopilot]

    async def body():
        async with pair(autopilot) as (sim, v):
            # The real autopilots' defaults and storage types.
            pi, pf = await v.get_param(int_name), await v.get_param(float_name)
            assert (pi.value, pf.value) == ((0, 1.0) if autopilot == "px4" else (0, 3.0))
            assert pi.type_name == ("INT32" if autopilot == "px4" else "INT8") and pf.type_name == "REAL32"
            # Set: the echo is checked; the simulated autopilot decoded what the driver encoded.
            assert (await v.set_param(int_name, 4)).value == 4 and sim.param(int_name) == 4
            assert (await v.set_param(float_name, 0.7)).value == pytest.approx(0.7)
            assert sim.param(float_name) == pytest.approx(0.7)
            assert (await v.get_param(int_name)).value == 4
            # A parameter the autopilot does not have: no answer at all, then a typed error naming it.
            with pytest.raises(ParamError, match=r"NO_SUCH_PARAM: not_found") as e:
                await v.get_param("NO_SUCH_PARAM")
            assert e.value.name == "NO_SUCH_PARAM" and e.value.result == "not_found"
            with pytest.raises(ParamError, match=r"NO_SUCH_PARAM: not_found"):
                await v.set_param("NO_SUCH_PARAM", 1)
            # A write the autopilot does not take (it answers the value it keeps): rejected, named.
            sim.set_param_readonly(int_name)
            with pytest.raises(ParamError, match=rf"{int_name}: rejected: asked 5, the autopilot holds 4"):
                await v.set_param(int_name, 5)
            with pytest.raises(ValueError, match="1–16 ASCII"):
                await v.get_param("A_NAME_LONGER_THAN_16")

    run(body())


def test_a_sixteen_character_name_has_no_terminating_nul():
    """PARAM_VALUE.param_id is 16 chars, NUL-padded when shorter, not terminated at 16."""
    mav = _M.MAVLink(None)
    msg = mav.param_value_encode(b"ABCDEFGHIJKLMNOP", 1.0, _M.MAV_PARAM_TYPE_REAL32, 1, 0)
    back = mav.decode(bytearray(msg.pack(mav)))
    assert back.param_id == "ABCDEFGHIJKLMNOP"
    short = mav.decode(bytearray(mav.param_value_encode(b"GUID_TIMEOUT", 1.0, 9, 1, 0).pack(mav)))
    assert short.param_id == "GUID_TIMEOUT"


# ----------------------------------------------------------------------------- what the sims do


@pytest.mark.slow
def test_ardupilot_guided_flies_one_velocity_command_for_guid_timeout_then_stops():
    """The drift, reproduced: GUIDED given one velocity command and then silence flies it for
    GUID_TIMEOUT (3 s by default), then stops (ArduCopter's own response: the sim's preset)."""
    async def body():
        async with pair("ardupilot", {"velocity_tau_s": None}) as (sim, v):
            with Stream(v) as stream:
                await take_off(sim, v, stream)
            assert sim.param("GUID_TIMEOUT") == 3.0 and not v.failsafe_status().enforce
            await wait_until(lambda: at_rest(sim), "hovering after the take-off")
            v.send_velocity((SPEED_MPS, 0.0, 0.0))  # one command, then nothing
            stopped = lambda: sim.counters["guided_timeouts"] == 1 and at_rest(sim)  # noqa: E731
            top, last = await excursion(sim, stopped, 20.0)
            # ≈ 1.1 m/s × (3 s − the response's lag) of flight: metres, where 1 s would be ~0.5 m.
            assert 2.0 <= last <= top <= 4.5, (top, last)
            assert sim.mode == "GUIDED" and sim.armed

    run(body())


@pytest.mark.parametrize(("response", "timeout_s"), [("arducopter", 0.5), ("fast", 1.0)])
@pytest.mark.slow
def test_enforced_guid_timeout_bounds_the_drift_after_a_silent_link(response, timeout_s):
    """With enforce_failsafe the driver sets GUID_TIMEOUT to link_loss_timeout_s and checks it back;
    at 1.1 m/s a silent link then moves the drone ≤ 1.5 m (the largest excursion, braking included),
    and our heartbeat's silence for FS_GCS_TIMEOUT lands it (FS_GCS_ENABLE 5). With ArduCopter's own
    response braking from 1.1 m/s takes ≈ 0.6 m, so 0.5 s is what keeps it within 1.5 m; the daemon
    rig's faster response ("fast", as test_faults flies) keeps it within 1.5 m at 1.0 s."""
    policy = FailsafePolicy(enforce=True, link_loss_timeout_s=timeout_s, gcs_loss_timeout_s=2.0)
    sim_kw = {"velocity_tau_s": 0.1} if response == "fast" else {}

    async def body():
        async with pair("ardupilot", sim_kw, policy) as (sim, v):
            st = v.failsafe_status()
            assert st.enforce and st.checked and st.holds, st
            assert sim.param("GUID_TIMEOUT") == pytest.approx(timeout_s) and sim.param("FS_GCS_ENABLE") == 5
            assert sim.param("FS_GCS_TIMEOUT") == 2.0
            assert st.params["GUID_TIMEOUT"].value == pytest.approx(timeout_s)
            assert "stops (GUID_TIMEOUT)" in st.summary and "Land (FS_GCS_ENABLE 5)" in st.summary
            with Stream(v) as stream:
                await take_off(sim, v, stream)
                stream.velocity = (SPEED_MPS, 0.0, 0.0)
                await wait_until(lambda: abs(sim.true_state().velocity[0] - SPEED_MPS) < 0.02, "1.1 m/s east")
                sim.pause_link()  # the TCP link stays up, nothing gets through
                top, _ = await excursion(sim, lambda: sim.counters["guided_timeouts"] == 1 and at_rest(sim),
                                         15.0)
                assert top <= 1.5, f"drifted {top:.2f} m after the link went silent"
                await wait_until(lambda: sim.mode == "LAND", "the GCS failsafe's LAND", 15.0)
                await wait_until(lambda: not sim.armed and sim.true_state().on_ground, "landed, disarmed",
                                 15.0)
                assert sim.counters["gcs_failsafes"] == 1 and "GCS Failsafe" in sim.statustexts

    run(body())


@pytest.mark.slow
def test_px4_leaves_offboard_after_com_of_loss_t_into_the_enforced_action():
    """COM_OF_LOSS_T is honoured (5 s: still OFFBOARD a second after the stream stopped); enforced
    to link_loss_timeout_s with COM_OBL_RC_ACT 4 the stream's silence lands the drone. PX4 1.15 has
    no COM_OBL_ACT: reported absent, not a problem."""
    async def body():
        async with pair("px4", {"params": {"COM_OF_LOSS_T": 5.0}}) as (sim, v):
            assert (await v.get_param("COM_OF_LOSS_T")).value == 5.0
            with Stream(v) as stream:
                await take_off(sim, v, stream)
                stream.velocity = None
                await asyncio.sleep(1.0)
                assert sim.mode == "OFFBOARD" and sim.counters["offboard_failsafes"] == 0
                await wait_until(lambda: sim.mode == "AUTO.LOITER", "COM_OBL_RC_ACT 0 without RC: Hold", 15.0)

        policy = FailsafePolicy(enforce=True, link_loss_timeout_s=0.5, link_loss_action="land")
        async with pair("px4", {"params": {"COM_OF_LOSS_T": 5.0}}, policy) as (sim, v):
            st = v.failsafe_status()
            assert st.holds and sim.param("COM_OF_LOSS_T") == 0.5 and sim.param("COM_OBL_RC_ACT") == 4, st
            assert st.params["COM_OBL_ACT"].value is None and "absent" in st.params["COM_OBL_ACT"].error
            assert st.summary == "setpoints silent 0.5 s → leaves OFFBOARD (COM_OF_LOSS_T), then Land mode " \
                                 "(COM_OBL_RC_ACT 4)"
            with Stream(v) as stream:
                await take_off(sim, v, stream)
                stream.velocity = None
                await wait_until(lambda: sim.mode == "AUTO.LAND", "COM_OBL_RC_ACT 4: Land")
                await wait_until(lambda: not sim.armed and sim.true_state().on_ground, "landed, disarmed")
            assert sim.counters["offboard_failsafes"] == 1

    run(body())


def test_the_failsafe_is_read_again_after_a_reboot_and_a_parameter_that_does_not_take_is_named():
    policy = FailsafePolicy(enforce=True)

    async def body():
        async with pair("ardupilot", None, policy) as (sim, v):
            assert v.failsafe_status().holds and v.failsafe_refusal() == ""
            await v.set_param("FS_GCS_ENABLE", 0)  # someone else's change, stored by the autopilot …
            sim.set_param_readonly("FS_GCS_ENABLE")  # … and from now on not writable
            checks = v.failsafe.checks
            sim.reboot(0.5)
            await wait_until(lambda: v.failsafe.checks > checks, "the check after the reboot", 20.0)
            st = v.failsafe_status()
            assert not st.holds and st.problem.startswith("FS_GCS_ENABLE not set to 5 (rejected"), st
            assert "FS_GCS_ENABLE" in v.failsafe_refusal()
            assert st.params["GUID_TIMEOUT"].error == "" and st.params["FS_GCS_ENABLE"].value == 0

    run(body())


# ----------------------------------------------------------------------------- the daemon


class Flight(DaemonRig):
    """The daemon flying a simulated autopilot in the ``empty`` scenario (as test_faults flies)."""

    def __init__(self, autopilot: str, *, vehicle: dict | None = None, params: dict | None = None,
                 auto_takeoff: bool = False) -> None:
        self.scenario = load_scenario("empty")
        udp = free_port(socket.SOCK_DGRAM)
        lo, hi = self.scenario.fence
        cfg = load_config(None, {
            "mavlink": {"url": f"udpin:127.0.0.1:{udp}", "heartbeat_timeout_s": 1.0,
                        "command_timeout_s": 0.5},
            "vehicle": vehicle or {},
            "control": {"takeoff_height_m": 1.5, "takeoff_timeout_s": 15.0, "land_timeout_s": 15.0},
            "supervisor": {"human_timeout_s": 0.5, "human_land_timeout_s": 4.0, "drone_timeout_s": 0.5,
                           "drone_land_timeout_s": 3.0, "auto_takeoff": auto_takeoff},
            "model": {"guards": {"fence_min": list(lo), "fence_max": list(hi)}},
        })
        start = self.scenario.drone_start
        sim = SimVehicle(f"udpout:127.0.0.1:{udp}", autopilot=autopilot, heartbeat_rate_hz=5.0,
                         status_rate_hz=5.0, takeoff_speed_mps=3.0, land_speed_mps=2.0, velocity_tau_s=0.1,
                         home_enu=(start[0], start[1], 0.0), params=params)
        super().__init__(cfg, sim)

    def start_feed(self) -> None:
        self.feed = MocapFeed(self.scenario, self.session, self.keys, self.sim, rate_hz=120.0,
                              start_height_m=1.2, wait_for_follow=True).start()

    async def checked(self):
        async def ask():
            st = await self.status()
            return st if st is not None and st.vehicle_failsafe is not None and st.vehicle_failsafe.checked \
                else None
        deadline = time.monotonic() + 20.0
        while (st := await ask()) is None:
            assert time.monotonic() < deadline, "no checked vehicle_failsafe in the status"
            await asyncio.sleep(0.2)
        return st


@pytest.mark.slow
def test_status_and_ctl_show_the_failsafe_and_a_parameter_that_cannot_be_set_blocks_take_off(
        capsys, monkeypatch):
    """enforce_failsafe with COM_OF_LOSS_T refusing writes: the status names it, `asfm ctl status`
    shows every parameter with its meaning, `asfm ctl takeoff` is refused naming it, doctor warns;
    once it can be set (the vehicle rebooted, read again) the take-off goes ahead."""
    from asfm.cli.doctor_cmd import _check_vehicle_failsafe
    from asfm.cli.main import main

    async def scenario():
        fl = Flight("px4", vehicle={"enforce_failsafe": True}, params={"COM_OF_LOSS_T": 2.0})
        fl.sim.set_param_readonly("COM_OF_LOSS_T")
        async with fl:
            st = (await fl.checked()).vehicle_failsafe
            assert st.enforce and not st.holds and st.autopilot == "px4"
            t = f"{VehicleSection().link_loss_timeout_s:g}"  # the shipped timeout, asked for
            want = f"COM_OF_LOSS_T not set to {t} (rejected: asked {t}, the autopilot holds 2)"
            assert st.problem == want, st
            assert st.params["COM_OBL_RC_ACT"].value == 4 and st.params["COM_OBL_RC_ACT"].error == ""
            ctl = ["ctl", "--zenoh-endpoint", fl.endpoint]
            capsys.readouterr()
            assert await asyncio.to_thread(main, [*ctl[:1], "status", *ctl[1:]]) == 0
            out = capsys.readouterr().out
            assert '"vehicle_failsafe"' in out and '"COM_OF_LOSS_T"' in out and "Land mode" in out, out
            assert await asyncio.to_thread(main, [*ctl[:1], "takeoff", *ctl[1:]]) == 1
            out = capsys.readouterr().out
            assert out.startswith("refused: take-off refused: vehicle link-loss failsafe not enforced: "
                                  "COM_OF_LOSS_T"), out
            assert fl.latest().state == "IDLE" and not fl.sim.armed
            monkeypatch.setenv("ASFM_ZENOH_ENDPOINT", fl.endpoint)
            status, what, note = await asyncio.to_thread(_check_vehicle_failsafe)
            assert (status, what) == ("warn", "vehicle link-loss failsafe") and "COM_OF_LOSS_T" in note, note

            fl.sim.set_param_readonly("COM_OF_LOSS_T", False)
            checks = fl.daemon.vehicle.failsafe.checks
            fl.sim.reboot(0.5)
            await fl.wait(lambda: fl.daemon.vehicle.failsafe.checks > checks, 20.0,
                          "the check after the reboot")
            st = (await fl.checked()).vehicle_failsafe
            assert st.holds and fl.sim.param("COM_OF_LOSS_T") == VehicleSection().link_loss_timeout_s, st
            status, _, note = await asyncio.to_thread(_check_vehicle_failsafe)
            assert status == "ok" and f"px4, enforced: setpoints silent {t} s" in note, note
            reply = await fl.control("takeoff")
            assert reply.ok, reply.message
            await fl.wait_state("FOLLOW", 25.0)

    run(scenario(), 150.0)


def test_auto_takeoff_is_refused_too_while_the_failsafe_does_not_hold():
    """auto_takeoff goes through the take-off sequence: it ends at once, naming the parameter,
    without arming (and asks again at most once a second)."""
    async def scenario():
        fl = Flight("ardupilot", vehicle={"enforce_failsafe": True}, auto_takeoff=True)
        fl.sim.set_param_readonly("GUID_TIMEOUT")
        async with fl:
            await fl.wait(lambda: any(t.reason.startswith("take-off failed") for t in fl.transitions()), 20.0,
                          "the auto take-off to be refused")
            why = next(t.reason for t in fl.transitions() if t.reason.startswith("take-off failed"))
            t = f"{VehicleSection().link_loss_timeout_s:g}"
            assert why == ("take-off failed: vehicle link-loss failsafe not enforced: GUID_TIMEOUT not set "
                           f"to {t} (rejected: asked {t}, the autopilot holds 3)"), why
            await fl.settle(2.0)
            assert not fl.sim.armed and fl.sim.counters["commands"] < 40
            assert sum(t.to_state == "TAKEOFF" for t in fl.transitions()) <= 5, fl.transitions()

    run(scenario(), 90.0)


def test_doctor_says_where_the_failsafe_is_reported_without_a_daemon(monkeypatch):
    from asfm.cli.doctor_cmd import _check_vehicle_failsafe

    monkeypatch.setenv("ASFM_ZENOH_ENDPOINT", f"tcp/127.0.0.1:{free_port()}")
    status, what, note = _check_vehicle_failsafe()
    assert status == "ok" and "no daemon running here" in note
    assert "asfm ctl status → vehicle_failsafe" in note


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
@pytest.mark.slow
def test_a_silent_link_in_flight_ends_in_the_enforced_landing_within_a_short_drift(autopilot):
    """The field case: the link stays open but silent while following. With the shipped
    enforce_failsafe (link_loss_timeout_s 1 s, land) the autopilot stops the drift (≤ 1.5 m at
    1.1 m/s, scaled to the speed it had) and lands on its own (ArduCopter: after FS_GCS_TIMEOUT;
    PX4: after COM_OF_LOSS_T); the daemon is in FAILSAFE, and the link comes back."""
    async def scenario():
        async with Flight(autopilot, vehicle={"enforce_failsafe": True}) as fl:
            st = (await fl.checked()).vehicle_failsafe
            assert st.holds, st
            reply = await fl.control("takeoff")
            assert reply.ok, reply.message
            await fl.wait_state("FOLLOW", 25.0)
            await fl.wait(lambda: fl.feed._walk_t0 is not None, 10.0, "the walk")
            # Along the first straight side of the walk, following at the walking speed.
            await fl.wait(lambda: time.monotonic() - fl.feed._walk_t0 >= 4.0, 20.0, "4 s of walking")
            speed = math.hypot(*fl.sim.true_state().velocity[:2])
            p0 = fl.sim.true_state().position
            fl.sim.pause_link()
            top = 0.0
            deadline = time.monotonic() + 20.0
            while not (fl.sim.true_state().on_ground and not fl.sim.armed):
                assert time.monotonic() < deadline, f"not landed by itself: sim mode {fl.sim.mode}"
                p = fl.sim.true_state().position
                top = max(top, math.hypot(p[0] - p0[0], p[1] - p0[1]))
                await asyncio.sleep(0.01)
            # ≤ 1.5 m at 1.1 m/s: the drone follows a little faster than the walk (catching up), and
            # the drift scales with the speed it had.
            bound = 1.5 * max(speed, SPEED_MPS) / SPEED_MPS
            assert top <= bound, f"drifted {top:.2f} m at {speed:.2f} m/s after the link went silent"
            # Its own failsafe did it (PX4 then returns to its last user mode, as the real one does).
            if autopilot == "ardupilot":
                assert fl.sim.counters["gcs_failsafes"] == 1 and fl.sim.mode == "LAND"
            else:
                assert fl.sim.counters["offboard_failsafes"] == 1
                assert "Failsafe: offboard signal lost, landing" in fl.sim.statustexts
            await fl.wait_state("FAILSAFE", 10.0)
            fl.sim.resume_link()
            await fl.wait(lambda: fl.daemon.vehicle.state().connected, 10.0, "the link back")

    run(scenario(), 150.0)
