"""The simulated vehicle on its own: its velocity response model and its ArduPilot-like streams.

The response is stepped directly (no threads, no sockets): a velocity step in GUIDED must show
the dead time, the acceleration and jerk limits of the configured :class:`VehicleResponse`.
The streams are checked with a bare pymavlink GCS on loopback UDP.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import time

import numpy as np
import pytest

from asfm.drivers.mavlink import frames
from asfm.drivers.mavlink.link import mavutil, open_connection
from asfm.sim.vehicle import (
    ARDUCOPTER_RESPONSE,
    LANDED_IN_AIR,
    PX4_RESPONSE,
    RESPONSES,
    SimSetpoint,
    SimVehicle,
    VehicleResponse,
    first_order,
)

M = mavutil.mavlink
DT = 0.01


def _flying(response: VehicleResponse, autopilot: str = "ardupilot") -> SimVehicle:
    sim = SimVehicle("udpout:127.0.0.1:9", autopilot=autopilot, response=response, rate_hz=1 / DT)
    sim._armed = True
    sim._mode = sim.dialect.guided_mode
    sim._landed_state = LANDED_IN_AIR
    sim._p = np.array([0.0, 0.0, 2.0])
    return sim


def _step_response(response: VehicleResponse, v_cmd_enu=(2.0, 0.0, 0.0), seconds: float = 4.0):
    """Velocity step at t = 0; returns (t, v, a) sampled every DT."""
    sim = _flying(response)
    t0 = 1000.0
    ts, vs, accs = [], [], []
    for k in range(int(seconds / DT)):
        now = t0 + k * DT
        sim._setpoint = SimSetpoint(now, 0, 1, None, tuple(frames.enu_to_ned(v_cmd_enu)), None, None)
        sim._step(now, DT)
        ts.append(k * DT)
        vs.append(sim._v.copy())
        accs.append(sim._a.copy())
    return np.array(ts), np.array(vs), np.array(accs)


@pytest.mark.parametrize("response", [ARDUCOPTER_RESPONSE, PX4_RESPONSE], ids=["arducopter", "px4"])
def test_velocity_step_shows_dead_time_and_acceleration_and_jerk_limits(response):
    # A loop that must integrate out its airframe's drag settles in tens of seconds.
    t, v, a = _step_response(response, seconds=4.0 if response.integral_h_per_s2 == 0 else 40.0)
    moving = np.flatnonzero(np.abs(v[:, 0]) > 1e-9)
    assert t[moving[0]] >= response.delay_s - DT  # nothing happens before the dead time
    assert t[moving[0]] <= response.delay_s + 2 * DT
    ah = np.linalg.norm(a[:, :2], axis=1)
    assert ah.max() <= response.max_accel_h_mps2 + 1e-9
    jerk = np.linalg.norm(np.diff(a[:, :2], axis=0), axis=1) / DT
    assert jerk.max() <= response.max_jerk_h_mps3 + 1e-6
    assert v[-1, 0] == pytest.approx(2.0, abs=0.05)  # it gets there
    assert v[:, 0].max() <= 2.0 + 1e-9  # without overshooting
    assert abs(v[:, 1]).max() < 1e-9 and abs(v[:, 2]).max() < 1e-9
    # Slower than the plain first-order model the unit tests use: it lags the command.
    _, v_fast, _ = _step_response(first_order(0.1, 8.0))
    i = int(0.5 / DT)
    assert v[i, 0] < v_fast[i, 0] - 0.5


def test_px4_velocity_loop_against_drag_lags_then_integrates_it_out():
    """PX4's proportional loop alone settles at K_v / (K_v + k_d) of the command against the
    SIH airframe's drag; its integrator brings the rest within tens of seconds (what the real
    PX4 SIH flew: 0.76–0.82 of a 1.5–2.5 m/s command while following)."""
    r = PX4_RESPONSE
    k_v = 1.0 / r.tau_s
    t, v, _ = _step_response(r, seconds=40.0)
    at = lambda s: v[int(s / DT), 0]  # noqa: E731
    assert 0.70 * 2.0 < at(3.0) < 0.85 * 2.0
    assert at(3.0) < at(10.0) < at(30.0)
    no_integral = dataclasses.replace(r, integral_h_per_s2=0.0)
    _, v_p, _ = _step_response(no_integral, seconds=15.0)
    assert v_p[-1, 0] == pytest.approx(2.0 * k_v / (k_v + r.drag_h_per_s), rel=1e-3)
    # landed, the integral is gone: a new flight starts from a clean loop
    sim = _flying(r)
    sim._v_int = np.array([1.0, 0.0])
    sim._p[2] = sim.home_enu[2]
    sim._landed_state = LANDED_IN_AIR
    sim._step(1000.0, DT)
    assert sim._v_int is None


def test_drag_feedforward_closes_the_px4_velocity_deficit_at_once():
    """k_d · v sent as acceleration (AnticipationParams.accel_ff) cancels the SIH drag: the
    simulated PX4 then reaches the command within seconds instead of tens of seconds."""
    from asfm.daemon.model.params import AnticipationParams

    r = PX4_RESPONSE
    cmd = np.array([2.0, 0.0, 0.0])
    ff = AnticipationParams(response=r).accel_ff(cmd)
    assert ff == pytest.approx([2.0 * r.drag_h_per_s, 0.0, 0.0])
    assert AnticipationParams(response=r, drag_feedforward_gain=0.0).accel_ff(cmd) is None
    assert AnticipationParams().accel_ff(cmd) is None  # the ArduCopter preset models no drag

    def at_3_s(accel_ned) -> float:
        sim = _flying(r)
        for k in range(int(3.0 / DT)):
            now = 1000.0 + k * DT
            sim._setpoint = SimSetpoint(now, 0, 1, None, tuple(frames.enu_to_ned(cmd)), None, None, accel_ned)
            sim._step(now, DT)
        return float(sim._v[0])

    plain, fed = at_3_s(None), at_3_s(tuple(frames.enu_to_ned(ff)))
    # The integral wound up on the way there still overshoots a little: the real PX4 SIH flew
    # 1.02–1.06 of its command with the feed-forward on.
    assert plain < 0.85 * 2.0 and 0.97 * 2.0 < fed < 1.15 * 2.0


def test_legacy_first_order_arguments_and_bad_response():
    sim = SimVehicle("udpout:127.0.0.1:9", velocity_tau_s=0.1, max_accel_mps2=8.0)
    assert sim.response.delay_s == 0 and math.isinf(sim.response.max_jerk_h_mps3)
    assert SimVehicle("udpout:127.0.0.1:9", autopilot="ardupilot").response == ARDUCOPTER_RESPONSE
    with pytest.raises(ValueError, match="not both"):
        SimVehicle("udpout:127.0.0.1:9", response=PX4_RESPONSE, velocity_tau_s=0.1)
    with pytest.raises(ValueError, match="delay_s"):
        VehicleResponse(delay_s=-1.0)
    with pytest.raises(ValueError, match="streams"):
        SimVehicle("udpout:127.0.0.1:9", streams="sometimes")


# ----------------------------------------------------------------------------- streams over MAVLink


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _collect(gcs, seconds: float) -> dict[str, list]:
    out: dict[str, list] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = gcs.recv_match(blocking=True, timeout=0.05)
        if msg is not None:
            out.setdefault(msg.get_type(), []).append(msg)
    return out


def test_ardupilot_streams_only_when_requested_and_forgets_on_reboot():
    port = _free_udp_port()
    gcs = open_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    sim = SimVehicle(f"udpout:127.0.0.1:{port}", autopilot="ardupilot", heartbeat_rate_hz=10.0)
    try:
        sim.start()
        got = _collect(gcs, 0.6)
        assert "HEARTBEAT" in got
        assert not {"LOCAL_POSITION_NED", "EXTENDED_SYS_STATE", "ATTITUDE"} & set(got)
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                  M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 100_000, 0, 0, 0, 0, 0)
        gcs.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1)
        got = _collect(gcs, 0.8)
        acks = [m for m in got.get("COMMAND_ACK", []) if m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL]
        assert acks and acks[0].result == M.MAV_RESULT_ACCEPTED
        assert len(got.get("EXTENDED_SYS_STATE", [])) >= 3  # 10 Hz asked
        assert "LOCAL_POSITION_NED" in got and "GLOBAL_POSITION_INT" in got  # the POSITION group
        assert "ATTITUDE" not in got  # not asked
        boot_ms = got["LOCAL_POSITION_NED"][-1].time_boot_ms
        sim.reboot(0.3)
        time.sleep(0.5)
        got = _collect(gcs, 0.6)
        assert "HEARTBEAT" in got and "LOCAL_POSITION_NED" not in got  # requests forgotten
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                  M.MAVLINK_MSG_ID_SYSTEM_TIME, 100_000, 0, 0, 0, 0, 0)
        got = _collect(gcs, 0.5)
        assert got["SYSTEM_TIME"][0].time_boot_ms < boot_ms  # a new boot
        assert sim.counters["reboots"] == 1 and not sim.armed and sim.true_state().on_ground
    finally:
        sim.stop()
        gcs.close()


def test_px4_streams_from_boot():
    port = _free_udp_port()
    gcs = open_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        with SimVehicle(f"udpout:127.0.0.1:{port}", autopilot="px4"):
            got = _collect(gcs, 1.2)
        assert {"LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "SYS_STATUS"} <= set(got)
    finally:
        gcs.close()


def test_world_drone_from_a_real_vehicle_over_mavlink():
    """``asfm sim world --vehicle URL``: the drone is the vehicle's own pose, asked for (ArduPilot
    streams nothing unasked) on a link of its own, in the site's ENU through the local frame."""
    from asfm.drivers.mavlink.vehicle import LocalFrame
    from asfm.sim.external_vehicle import MavlinkDroneSource

    with SimVehicle("tcpin:127.0.0.1:0", autopilot="ardupilot", home_enu=(1.0, 2.0, 0.0),
                    home_yaw_rad=0.3, heartbeat_rate_hz=10.0) as sim:
        src = MavlinkDroneSource(sim.url_for_gcs, frame=LocalFrame(origin_enu=(-6.0, -2.8, 0.0)),
                                 rerequest_s=0.3)
        with src:
            deadline = time.monotonic() + 10.0
            while (src.true_state() is None or src.true_state().orientation == (0.0, 0.0, 0.0, 1.0)) \
                    and time.monotonic() < deadline:
                time.sleep(0.02)
            st = src.true_state()
            assert st is not None, "no LOCAL_POSITION_NED: streams not requested?"
            assert st.position == pytest.approx((-5.0, -0.8, 0.0), abs=1e-5)
            yaw = math.atan2(2 * st.orientation[2] * st.orientation[3], 1 - 2 * st.orientation[2] ** 2)
            assert yaw == pytest.approx(0.3, abs=1e-5)
            assert src.publish_as_mocap and st.on_ground and not st.armed
        assert sim.counters["stream_requests"] >= 2


def test_the_vehicles_pose_is_carried_forward_by_its_own_velocity_between_messages(monkeypatch):
    """The feed samples the drone at 120 Hz and the vehicle streams it at 50 Hz: between messages
    the pose moves with the message's velocity (no 20 ms steps), at most MAX_EXTRAPOLATION_S."""
    from types import SimpleNamespace

    from asfm.sim import external_vehicle as ev

    src = ev.MavlinkDroneSource("udpin:127.0.0.1:0")
    msg = SimpleNamespace(x=1.0, y=2.0, z=-1.5, vx=1.0, vy=-0.5, vz=0.0)  # NED; 1 m/s north
    now = [100.0]
    monkeypatch.setattr(ev.time, "monotonic", lambda: now[0])
    src._local = (100.0, msg)
    p0 = src.true_state().position
    now[0] = 100.02
    p1 = src.true_state().position
    assert p1[1] - p0[1] == pytest.approx(0.02 * 1.0) and p1[0] - p0[0] == pytest.approx(0.02 * -0.5)
    now[0] = 105.0  # the stream stopped: carried forward 0.1 s, then it stays
    p2 = src.true_state().position
    assert p2[1] - p0[1] == pytest.approx(ev.MAX_EXTRAPOLATION_S * 1.0)
    assert src.true_state().stamp_s == pytest.approx(100.0 + ev.MAX_EXTRAPOLATION_S)


def test_a_nan_acceleration_feedforward_is_no_feedforward():
    """NaN fields are 'not set' to both autopilots: the simulated one follows the velocity and
    takes no acceleration from a NaN afx/afy/afz, rather than flying NaN."""
    from types import SimpleNamespace

    from asfm.drivers.mavlink.offboard import _IGNORE_ACC, TYPE_MASK_VELOCITY
    from asfm.sim.vehicle_mavlink import MAV_FRAME_LOCAL_NED

    sim = _flying(PX4_RESPONSE)
    msg = SimpleNamespace(type_mask=TYPE_MASK_VELOCITY & ~_IGNORE_ACC, coordinate_frame=MAV_FRAME_LOCAL_NED,
                          x=0.0, y=0.0, z=0.0, vx=1.0, vy=0.0, vz=0.0, afx=math.nan, afy=0.0, afz=0.0,
                          yaw=0.0, yaw_rate=0.0)
    sim._on_setpoint(msg, 1000.0)
    assert sim.last_setpoint().accel_ned is None and sim.last_setpoint().velocity_ned == (1.0, 0.0, 0.0)
    msg.afx = 0.5
    sim._on_setpoint(msg, 1000.02)
    assert sim.last_setpoint().accel_ned == (0.5, 0.0, 0.0)


def _hover_velocities(autopilot: str, seconds: float, **kw) -> np.ndarray:
    """The horizontal velocity of a vehicle told to stand still in the air, every DT."""
    sim = SimVehicle("udpout:127.0.0.1:9", autopilot=autopilot, rate_hz=1 / DT, **kw)
    sim._armed, sim._mode, sim._landed_state = True, sim.dialect.guided_mode, LANDED_IN_AIR
    sim._p = np.array([0.0, 0.0, 2.0])
    out = []
    for k in range(int(seconds / DT)):
        now = 1000.0 + k * DT
        sim._setpoint = SimSetpoint(now, 0, 1, None, (0.0, 0.0, 0.0), None, None)
        sim._step(now, DT)
        out.append(sim._v[:2].copy())
    return np.array(out)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_autopilot_presets_are_disturbed_as_the_real_ones_are(autopilot):
    """The preset vehicle is pushed by its fitted random acceleration (Disturbance): its velocity
    wanders from the command by as much as the real SITL vehicle's left the response model
    (0.20 m/s rms on PX4, 0.10 on ArduCopter, replayed: bench/RESULTS.md); the same flight for a
    seed, another for another seed; with a response given, or NO_DISTURBANCE, none at all."""
    from asfm.sim.vehicle_flight import DISTURBANCES, NO_DISTURBANCE, Disturbance

    v = _hover_velocities(autopilot, 60.0)
    rms = float(np.sqrt((v[int(5 / DT):] ** 2).sum(axis=1).mean()))
    want = {"px4": (0.08, 0.4), "ardupilot": (0.02, 0.15)}[autopilot]
    assert want[0] < rms < want[1]
    assert np.array_equal(v, _hover_velocities(autopilot, 60.0, seed=0))
    assert not np.array_equal(v, _hover_velocities(autopilot, 60.0, seed=1))
    assert not _hover_velocities(autopilot, 5.0, disturbance=NO_DISTURBANCE).any()
    assert not _hover_velocities(autopilot, 5.0, response=RESPONSES[autopilot]).any()
    assert DISTURBANCES[autopilot].accel_sd_mps2 > 0
    with pytest.raises(ValueError, match="accel_sd_mps2"):
        Disturbance(accel_sd_mps2=-1.0)


def test_no_disturbance_on_the_ground():
    sim = SimVehicle("udpout:127.0.0.1:9", autopilot="px4", rate_hz=1 / DT)
    for k in range(200):
        sim._step(1000.0 + k * DT, DT)
    assert not sim._v.any() and not sim._p[:2].any()


def test_the_simulated_px4_flies_its_own_dead_time_not_the_measured_one():
    """PX4_RESPONSE's 0.20 s dead time holds the daemon's measurement path (it was fitted on what
    the daemon measured); the preset vehicle itself answers after DEAD_TIMES_S (0.10 s), the rest
    of the response unchanged."""
    from asfm.sim.vehicle_flight import DEAD_TIMES_S, NO_DISTURBANCE

    sim = SimVehicle("udpout:127.0.0.1:9", autopilot="px4", rate_hz=1 / DT, disturbance=NO_DISTURBANCE)
    assert sim.response == dataclasses.replace(PX4_RESPONSE, delay_s=DEAD_TIMES_S["px4"])
    assert DEAD_TIMES_S["px4"] < PX4_RESPONSE.delay_s
    sim._armed, sim._mode, sim._landed_state = True, sim.dialect.guided_mode, LANDED_IN_AIR
    sim._p = np.array([0.0, 0.0, 2.0])
    moved = None
    for k in range(int(0.5 / DT)):
        now = 1000.0 + k * DT
        sim._setpoint = SimSetpoint(now, 0, 1, None, tuple(frames.enu_to_ned((2.0, 0.0, 0.0))), None, None)
        sim._step(now, DT)
        if moved is None and abs(sim._v[0]) > 1e-9:
            moved = k * DT
    assert moved == pytest.approx(DEAD_TIMES_S["px4"], abs=2 * DT)
