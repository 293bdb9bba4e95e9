"""What a real PX4 v1.15.2 in software-in-the-loop showed, taught to the simulated PX4 and held
against the driver and the daemon:

- after "Disarmed by landing" PX4 goes back to its last user mode (OFFBOARD) and will not arm
  there without a live setpoint stream: the daemon takes off from whatever mode the vehicle is
  in, and flies three times in a row from one boot;
- NAV_TAKEOFF climbs above the home set at arming, whose height in the vehicle's local frame
  drifts: the daemon judges the climb from the drone's height when it armed;
- long STATUSTEXTs come in MAVLink 2 chunks (``id``, ``chunk_seq``), the COMMAND_ACK of a refused
  arming before its texts, the specific reason before the generic denial: the driver puts the
  chunks back together and a refusal carries the specific reason;
- EVENT messages (libevents), which no maintained Python library decodes: logged raw.

The unit tests feed the reassembler and the telemetry parsed MAVLink messages; the flights run
the driver or the whole daemon (in-process, ``tests/daemon_rig.py``) against the simulated PX4 on
loopback UDP. Assertions are about states, modes, texts and counts, never about durations.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import struct
import threading
import time
from collections.abc import AsyncIterator

import numpy as np
import pytest
from daemon_rig import WAIT_S, DaemonRig, free_port, run, wait_until

from asfm.daemon.config import load_config
from asfm.drivers.mavlink.core import Core
from asfm.drivers.mavlink.events import PX4_EVENT_MSG_ID, PX4_EVENT_TYPE, px4_event
from asfm.drivers.mavlink.link import Link, _fill_unknown_header, mavutil
from asfm.drivers.mavlink.local_frame import LocalFrame
from asfm.drivers.mavlink.telemetry import STATUSTEXT_CHUNK_LEN, StatusTextAssembler, Telemetry
from asfm.drivers.mavlink.vehicle import CommandError, Vehicle
from asfm.drivers.zenoh_io import MocapPublisher
from asfm.schemas import Body, MocapFrame, encode
from asfm.sim.vehicle import SimVehicle
from asfm.sim.vehicle_mavlink import PX4_ARMING_DENIED

M = mavutil.mavlink
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
GENERIC = "Arming denied: Resolve system health failures first"  # PX4's denial, the tab dropped
NO_ESTIMATE = "Preflight Fail: No valid position estimate"  # the simulated PX4's specific reason


def _parsed(msg) -> object:
    """A message as the driver gets it: packed, then decoded by a fresh pymavlink parser."""
    buf = msg.pack(M.MAVLink(None, srcSystem=1, srcComponent=1))
    return M.MAVLink(None).decode(bytearray(buf))


def _chunk(text: str | bytes, text_id: int, seq: int, severity: int = M.MAV_SEVERITY_CRITICAL):
    data = text.encode() if isinstance(text, str) else text
    return _parsed(M.MAVLink_statustext_message(severity, data, text_id, seq))


def _px4_chunks(text: str, text_id: int) -> list:
    """``text`` cut as PX4 and the simulated PX4 cut it: 50 bytes per chunk, one id."""
    data, n = text.encode(), STATUSTEXT_CHUNK_LEN
    return [_chunk(data[i:i + n], text_id, k) for k, i in enumerate(range(0, len(data), n))]


def _add(asm: StatusTextAssembler, msg, now: float) -> list[str]:
    return [t for t, _sev in asm.add(msg.text, msg.severity, msg.id, msg.chunk_seq, now=now)]


# ----------------------------------------------------------------------------- STATUSTEXT chunks


def test_px4s_chunked_arming_denial_is_one_text_not_two():
    """The real PX4's 52-char denial (ending in the tab that marks a text also sent as an EVENT)
    arrives as "…firs" + "t\\t": the driver used to show "…firs; t\\t"."""
    first, second = _px4_chunks(PX4_ARMING_DENIED, 15)
    assert len(first.text) == STATUSTEXT_CHUNK_LEN and second.text == "t\t"
    asm = StatusTextAssembler()
    assert _add(asm, first, 0.0) == [] and asm.pending == 1
    assert _add(asm, second, 0.0) == [GENERIC] and asm.pending == 0


def test_chunks_are_ordered_by_chunk_seq_and_kept_apart_by_id():
    long_a = "A" * 50 + "B" * 50 + "end of a"
    long_b = "x" * 50 + "end of b"
    a0, a1, a2 = _px4_chunks(long_a, 7)
    b0, b1 = _px4_chunks(long_b, 8)
    asm = StatusTextAssembler()
    out = []
    for msg in (a2, b0, a0, b1, a1):  # out of order, two texts interleaved
        out += _add(asm, msg, 0.0)
    assert out == [long_b, long_a]
    # id 0: the only chunk, given out at once, even 50 chars long (no NUL)
    assert _add(asm, _chunk("y" * 50, 0, 0), 0.0) == ["y" * 50]
    # a repeated chunk changes nothing
    c0, c1 = _px4_chunks("z" * 50 + "tail", 9)
    assert _add(asm, c0, 0.0) == [] and _add(asm, c0, 0.0) == [] and _add(asm, c1, 0.0) == ["z" * 50 + "tail"]


def test_a_text_whose_last_chunk_is_lost_is_given_out_after_the_timeout():
    clock = [100.0]
    asm = StatusTextAssembler(timeout_s=1.0, clock=lambda: clock[0])
    first, _lost = _px4_chunks(PX4_ARMING_DENIED, 3)
    assert _add(asm, first, clock[0]) == []
    clock[0] += 0.5
    assert asm.expire() == []  # not yet: the rest may still come
    clock[0] += 0.6
    assert [t for t, _ in asm.expire()] == [GENERIC[:STATUSTEXT_CHUNK_LEN] + "…"]
    # a lost chunk in the middle: the gap shows; the next text's arrival flushes the old one
    a0, _a1, a2 = _px4_chunks("A" * 50 + "B" * 50 + "C", 4)
    _add(asm, a0, clock[0])
    _add(asm, a2, clock[0])
    clock[0] += 1.5
    assert _add(asm, _chunk("next", 0, 0), clock[0]) == ["A" * 50 + "…C", "next"]


def _telemetry() -> Telemetry:
    link = Link("udpin:127.0.0.1:9", on_message=lambda m: None, on_link_state=lambda s: None)
    return Telemetry(Core(link, link.url), None, local_frame=LocalFrame(), stream_rate_hz=None,
                     pose_rate_hz=None, statustext_keep=10, event_queue_size=16, on_renew=lambda why: None)


def test_a_refused_arming_carries_the_specific_reason_said_before_it():
    """PX4 says the failed check's own text ("Preflight Fail: ekf2 missing data") once; the
    denial that follows the request is generic, and its chunks may come after the ACK."""
    async def body():
        tel = _telemetry()
        tel._on_statustext(_chunk("Preflight Fail: ekf2 missing data", 0, 0))
        await asyncio.sleep(0.01)
        sent = time.monotonic()  # the arming request goes out; PX4 acknowledges (DENIED) at once

        async def late_denial() -> None:
            await asyncio.sleep(0.1)
            for msg in _px4_chunks(PX4_ARMING_DENIED, 21):
                tel._on_statustext(msg)

        task = asyncio.ensure_future(late_denial())
        why = await tel.refusal_reason(sent, ARM, 2.0)
        await task
        assert why.startswith("Preflight Fail: ekf2 missing data (") and why.endswith(f"s before); {GENERIC}")
        # another command's refusal does not borrow an arming reason
        assert await tel.refusal_reason(sent, M.MAV_CMD_DO_SET_MODE, 0.0) == GENERIC
        # a reason that came with the refusal is not doubled
        again = time.monotonic()
        tel._on_statustext(_chunk("Preflight Fail: ekf2 missing data", 0, 0))
        for msg in _px4_chunks(PX4_ARMING_DENIED, 22):
            tel._on_statustext(msg)
        assert await tel.refusal_reason(again, ARM, 0.0) == f"Preflight Fail: ekf2 missing data; {GENERIC}"

    run(body(), 20.0)


# ----------------------------------------------------------------------------- PX4's EVENTs


def test_px4_events_are_logged_raw_with_their_sender(caplog):
    """pymavlink 2.4.50 has no EVENT (id 410): it arrives as UNKNOWN_410 with an empty header.
    The link fills the header in from the frame; the telemetry logs the event undecoded."""
    event_id, boot_ms, seq, levels, args = 0x0102ABCD, 12345, 7, 0x63, b"\x05\x00\x01"
    payload = struct.pack("<IIHBBB40s", event_id, boot_ms, seq, 0, 0, levels, args).rstrip(b"\x00")
    msg_id = PX4_EVENT_MSG_ID.to_bytes(3, "little")
    header = bytes([M.PROTOCOL_MARKER_V2, len(payload), 0, 0, 9, 1, 1]) + msg_id  # seq 9, from 1/1
    parser = M.MAVLink(None)
    msg = parser.decode(bytearray(header + payload + b"\x00\x00"))  # the CRC cannot be checked anyway
    assert msg.get_type() == PX4_EVENT_TYPE and msg.get_srcSystem() == 0  # pymavlink's empty header
    _fill_unknown_header(msg)
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
    ev = px4_event(msg)
    assert (ev.event_id, ev.time_boot_ms, ev.sequence) == (event_id, boot_ms, seq)
    assert (ev.external_level, ev.internal_level) == (M.MAV_SEVERITY_ERROR, M.MAV_SEVERITY_INFO)
    assert ev.arguments[:3] == args and len(ev.arguments) == 40
    assert "0x0102abcd" in str(ev) and "050001" in str(ev) and "raw" in str(ev)
    with caplog.at_level(logging.INFO, logger="asfm.drivers.mavlink.telemetry"):
        _telemetry().handlers[PX4_EVENT_TYPE](msg)
    assert any("PX4 event 0x0102abcd" in r.getMessage() for r in caplog.records)
    assert px4_event(_chunk("not an event", 0, 0)) is None


# ----------------------------------------------------------------------------- the driver and the sim

SIM_FAST = dict(heartbeat_rate_hz=20.0, telemetry_rate_hz=50.0, status_rate_hz=10.0,
                offboard_stream_min_s=0.3, offboard_loss_timeout_s=0.3, takeoff_speed_mps=3.0,
                land_speed_mps=3.0, velocity_tau_s=0.1, max_accel_mps2=8.0)
DRIVER_FAST = dict(heartbeat_timeout_s=0.5, command_timeout_s=0.3, command_retries=2,
                   gcs_heartbeat_rate_hz=20.0)


@contextlib.asynccontextmanager
async def pair(sim_kw: dict | None = None) -> AsyncIterator[tuple[SimVehicle, Vehicle]]:
    port = free_port(socket.SOCK_DGRAM)
    sim = SimVehicle(f"udpout:127.0.0.1:{port}", autopilot="px4", **{**SIM_FAST, **(sim_kw or {})})
    v = Vehicle(f"udpin:127.0.0.1:{port}", **DRIVER_FAST)
    await v.start()
    sim.start()
    try:
        assert await v.wait_connected(WAIT_S) == "px4"
        yield sim, v
    finally:
        await v.close()
        sim.stop()


@contextlib.asynccontextmanager
async def streaming(v: Vehicle) -> AsyncIterator[None]:
    """Velocity setpoints (zero) at 50 Hz while inside, as the daemon's tick sends them."""
    async def stream() -> None:
        while True:
            v.send_velocity((0.0, 0.0, 0.0))
            await asyncio.sleep(0.02)

    task = asyncio.ensure_future(stream())
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


@pytest.mark.slow
def test_px4_after_landing_is_back_in_offboard_and_arms_only_once_out_of_it():
    """The SITL: "Disarmed by landing", OFFBOARD again, and 19 refusals in 120 s. The simulated
    PX4 does the same; out of OFFBOARD (accepted while disarmed) it arms and flies again."""
    async def body():
        async with pair({"own_position_estimate": True}) as (sim, v):
            assert await v.action.prepare_takeoff() == "AUTO.LOITER"  # already there: nothing asked
            await v.arm()
            await v.takeoff(1.0)
            await wait_until(lambda: v.state().landed_state == "in_air" and v.mode == "AUTO.LOITER",
                             "in the air, AUTO.LOITER")
            async with streaming(v):
                await v.start_guided()
                await wait_until(lambda: v.state().guided, "OFFBOARD, armed")
                await v.land()
                await wait_until(lambda: not sim.armed and sim.true_state().on_ground, "landed and disarmed")
            loss_s = sim.offboard_loss_timeout_s
            await wait_until(lambda: time.monotonic() - sim.last_setpoint().stamp_s > loss_s,
                             "the setpoint stream to be over for PX4 (COM_OF_LOSS_T)")
            await wait_until(lambda: not v.state().armed and v.mode == "OFFBOARD",
                             "the driver to see OFFBOARD")
            assert sim.mode == "OFFBOARD" and "Disarmed by landing" in sim.statustexts
            st = v.state()
            # the mode as it is; not guided: a disarmed vehicle follows nothing
            assert st.mode == "OFFBOARD" and not st.guided
            for _ in range(3):  # no setpoint stream: no arming, however often asked
                with pytest.raises(CommandError) as ei:
                    await v.arm()
                assert ei.value.result == "MAV_RESULT_DENIED" and GENERIC in ei.value.detail, ei.value
                assert "firs;" not in str(ei.value)
            assert not sim.armed and sim.mode == "OFFBOARD"
            assert await v.action.prepare_takeoff() == "AUTO.LOITER"
            assert sim.mode == "AUTO.LOITER"
            await v.arm()
            await v.takeoff(1.0)
            await wait_until(lambda: v.state().landed_state == "in_air", "the second take-off")

    run(body(), 60.0)


def test_px4s_arming_refusal_comes_before_its_texts_and_still_carries_them_whole():
    """No position estimate: PX4 acknowledges DENIED, then says the check's own reason and the
    generic denial in two chunks. The driver used to raise with no text at all."""
    async def body():
        async with pair() as (sim, v):
            with pytest.raises(CommandError) as ei:
                await v.arm()
            err = ei.value
            assert err.result == "MAV_RESULT_DENIED"
            assert err.detail == f"{NO_ESTIMATE}; {GENERIC}", err.detail
            assert sim.statustexts[-2:] == [NO_ESTIMATE, PX4_ARMING_DENIED]
            assert v.state().statustext[-2:] == [NO_ESTIMATE, GENERIC]

    run(body(), 30.0)


def test_px4_refuses_to_arm_in_a_mode_that_prevents_it_and_prepare_takeoff_leaves_it():
    async def body():
        async with pair({"own_position_estimate": True}) as (sim, v):
            sim.pilot_set_mode("AUTO.LAND")
            await wait_until(lambda: v.mode == "AUTO.LAND", "AUTO.LAND")
            with pytest.raises(CommandError):
                await v.arm()
            assert not sim.armed
            await v.action.prepare_takeoff()
            await v.arm()
            assert sim.armed and sim.mode == "AUTO.LOITER"
            await v.disarm()  # a disarm returns to the user's last mode that allows arming
            await wait_until(lambda: not sim.armed, "disarmed")
            assert sim.mode == "AUTO.LOITER"

    run(body(), 30.0)


# ----------------------------------------------------------------------------- the daemon

HUMAN = (1.4, 0.0, 0.0)


class Feed(threading.Thread):
    """The mocap system at 100 Hz: the human standing, the drone where the simulated vehicle is
    (left out when the daemon takes the drone's pose from the vehicle)."""

    def __init__(self, session, key: str, sim: SimVehicle, *, drone: bool) -> None:
        super().__init__(name="test-px4-feed", daemon=True)
        self.pub = MocapPublisher(session, key)
        self.sim, self.drone = sim, drone
        self._halt = threading.Event()

    def run(self) -> None:
        seq, next_s = 0, time.monotonic()
        while not self._halt.is_set():
            ts = self.sim.true_state()
            bodies = [Body(name="human", kind="human", position=HUMAN)]
            if self.drone:
                bodies.append(Body(name="drone1", kind="drone", position=ts.position,
                                   orientation=ts.orientation))
            seq += 1
            self.pub.put(encode(MocapFrame(seq=seq, stamp_s=time.monotonic(), source="test", bodies=bodies)))
            next_s += 0.01
            self._halt.wait(max(0.0, next_s - time.monotonic()))

    def stop(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.pub.undeclare()


class Rig(DaemonRig):
    """The daemon in-process, the simulated PX4 on loopback UDP, the feed above, an operator."""

    def __init__(self, sim_kw: dict | None = None, **overrides) -> None:
        udp = free_port(socket.SOCK_DGRAM)
        over = {
            "mavlink": {"url": f"udpin:127.0.0.1:{udp}", "heartbeat_timeout_s": 1.0,
                        "command_timeout_s": 0.5},
            "control": {"takeoff_height_m": 1.5, "takeoff_timeout_s": 10.0, "land_timeout_s": 10.0},
            "supervisor": {"human_timeout_s": 0.5, "drone_timeout_s": 0.5},
        }
        for section, values in overrides.items():
            over.setdefault(section, {}).update(values)
        sim = SimVehicle(f"udpout:127.0.0.1:{udp}", autopilot="px4", heartbeat_rate_hz=5.0,
                         status_rate_hz=5.0, takeoff_speed_mps=3.0, land_speed_mps=2.0, velocity_tau_s=0.1,
                         **(sim_kw or {}))
        super().__init__(load_config(None, over), sim)

    def start_feed(self) -> None:
        from_vehicle = self.cfg.mavlink.drone_pose == "vehicle"
        self.feed = Feed(self.session, self.keys.mocap_for("test"), self.sim, drone=not from_vehicle)
        self.feed.start()

    def reasons(self, state: str) -> list[str]:
        return [e.reason for e in self.transitions() if e.to_state == state]


def test_px4_preset_sends_the_drag_feedforward_the_controller_decided():
    """With the PX4 response preset the daemon sends k_d · v − K_i · I (its model's integral) as
    acceleration with every FOLLOW setpoint; the simulated PX4 receives exactly that, and the
    telemetry says what was sent."""
    async def scenario():
        async with Rig(model={"anticipation": {"response": "px4"}}) as rig:
            sim = rig.sim
            assert (await rig.control("takeoff")).ok
            await rig.wait_state("FOLLOW", 20.0)
            await rig.wait(lambda: (t := rig.latest()) is not None and t.setpoint is not None
                           and t.setpoint.acceleration is not None, WAIT_S, "a setpoint with acceleration")
            t = rig.latest()
            k_d = rig.cfg.model.anticipation.response.drag_h_per_s
            a, v = np.asarray(t.setpoint.acceleration), np.asarray(t.setpoint.velocity)
            assert a[2] == 0.0 and k_d > 0
            # the integral's share is what is left of the last transient: small beside k_d · v
            assert np.linalg.norm(a[:2] - k_d * v[:2]) < 0.5 * max(1.0, k_d * np.linalg.norm(v[:2]))
            sp = sim.last_setpoint()
            assert sp.accel_ned is not None and sp.velocity_ned is not None
            assert abs(sp.accel_ned[2]) < 1e-9

    run(scenario(), 60.0)


@pytest.mark.slow
def test_three_flights_in_a_row_from_one_boot_of_px4():
    """Take off, follow, land, three times, the simulated PX4 never restarted: after each landing
    it is back in OFFBOARD, disarmed, and the daemon leaves that mode before arming again."""
    async def scenario():
        async with Rig() as rig:
            sim = rig.sim
            for flight in range(1, 4):
                reply = await rig.control("takeoff")
                assert reply.ok, reply.message
                await rig.wait_state("FOLLOW", 20.0)
                assert sim.mode == "OFFBOARD" and sim.armed
                assert (await rig.control("land")).ok
                await rig.wait_state("LANDED", 15.0)
                await rig.wait(lambda: not sim.armed and sim.mode == "OFFBOARD", WAIT_S,
                               f"PX4 back in OFFBOARD, disarmed, after landing {flight}")
                await rig.wait(lambda: rig.daemon.vehicle.state().mode == "OFFBOARD", WAIT_S,
                               "the daemon to see OFFBOARD")
                vs = rig.daemon.vehicle.state()
                assert not vs.armed and not vs.guided, vs
            assert [e.to_state for e in rig.transitions()] == ["TAKEOFF", "FOLLOW", "LANDING", "LANDED"] * 3
            assert rig.reasons("FOLLOW") == ["take-off complete"] * 3
            assert sim.boots == 1 and sim.counters["reboots"] == 0

    run(scenario(), 150.0)


def test_takeoff_from_a_home_whose_local_height_is_not_zero():
    """The drone's pose from the vehicle (as with PX4 SITL): its local frame puts the ground
    0.9 m low. PX4 climbs 1.5 m above that home, to 0.6 m in that frame: the daemon used to
    wait for 0.9 × 1.5 m there and abandon the take-off."""
    async def scenario():
        sim_kw = {"home_offset_z_m": -0.9, "own_position_estimate": True}
        async with Rig(sim_kw, mavlink={"drone_pose": "vehicle"}) as rig:
            sim = rig.sim
            await rig.wait(lambda: (t := rig.latest()) is not None and t.drone_position is not None
                           and abs(t.drone_position[2] + 0.9) < 0.05, WAIT_S,
                           "the drone on the ground at −0.9 m")
            reply = await rig.control("takeoff")
            assert reply.ok, reply.message
            await rig.wait_state("FOLLOW", 25.0)
            assert rig.reasons("FOLLOW") == ["take-off complete"], rig.transitions()
            assert sim.true_state().position[2] > 1.2  # it truly climbed its 1.5 m …
            assert rig.latest().drone_position[2] < 1.2  # … to below 0.9 × 1.5 m in its own frame
            assert "LANDING" not in [e.to_state for e in rig.transitions()]

    run(scenario(), 90.0)


def test_a_takeoff_refused_for_want_of_a_position_says_why():
    """No vision poses forwarded and no estimate of its own: the simulated PX4 refuses to arm,
    ACK first and texts after; the take-off failure names the specific reason, in one piece."""
    async def scenario():
        async with Rig(mavlink={"vision_rate_hz": 0.0}) as rig:
            reply = await rig.control("takeoff")
            assert reply.ok, reply.message
            await rig.wait(lambda: rig.latest().state == "IDLE" and len(rig.transitions()) >= 2, 20.0,
                           "the take-off to fail")
            why = rig.transitions()[-1].reason
            assert why.startswith("take-off failed: COMPONENT_ARM_DISARM failed: MAV_RESULT_DENIED"), why
            assert why.endswith(f"{NO_ESTIMATE}; {GENERIC}"), why
            assert not rig.sim.armed

    run(scenario(), 60.0)


def test_a_udpin_link_says_once_that_it_waits_for_the_autopilots_first_heartbeat(caplog):
    """`asfm run` before PX4 over udpin: the socket binds with nobody there. The driver says so
    once (then every 30 s), and says when the autopilot is heard."""
    async def body():
        port = free_port(socket.SOCK_DGRAM)
        url = f"udpin:127.0.0.1:{port}"
        v = Vehicle(url, **DRIVER_FAST)
        sim = SimVehicle(f"udpout:127.0.0.1:{port}", autopilot="px4", **SIM_FAST)

        def lines(text: str) -> list[str]:
            return [r.getMessage() for r in caplog.records if text in r.getMessage()]

        with caplog.at_level(logging.INFO, logger="asfm.drivers.mavlink.link"):
            await v.start()
            try:
                waiting = f"waiting for the autopilot's first HEARTBEAT on {url} (nothing heard yet)"
                await wait_until(lambda: lines(waiting), "the waiting line")
                await asyncio.sleep(4 * DRIVER_FAST["heartbeat_timeout_s"])
                assert len(lines("waiting for the autopilot")) == 1  # once, not per time-out
                sim.start()
                await v.wait_connected(WAIT_S)
                await wait_until(lambda: lines(f"autopilot heard on {url} after"), "the heard line")
            finally:
                await v.close()
                sim.stop()

    run(body(), 30.0)
