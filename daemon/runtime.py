"""The asyncio control daemon: mocap over Zenoh in, MAVLink out, telemetry on Zenoh.

Threads and the loop:
- Zenoh callbacks (mocap frames, the other drones' telemetry, status/control queries) run on
  Zenoh's threads and only hand their data to the loop (:class:`BatchHandoff`,
  ``call_soon_threadsafe``).
- pymavlink lives in the driver's own threads; the loop only calls its non-blocking sends
  and awaits its command futures.
- The loop does everything else, so a status reply proves the loop itself is alive.

Control tick: fixed rate (``control.rate_hz``) on monotonic deadlines (``loop.call_at``; a
missed deadline is counted as an overrun and skipped, never accumulated as drift; the next tick
steps the controller once per slot, up to ``control.late_tick_slots_max``, so a starved daemon's
shaping and braking keep wall time: :func:`~asfm.daemon.controller.late_step`). At each
deadline the tick waits up to ``control.frame_grace_s`` for a mocap frame newer than the last
one it used and runs the moment that frame is ingested, so a setpoint is computed from data
that is fresh by construction (frame → setpoint latency is processing time, not up to one
tick); with no fresh frame it runs at the end of the grace period on the latest data, so the
setpoint stream never stalls.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import logging
import math
import os
import signal
import sys
import time
from collections import deque

import msgspec
import numpy as np

from asfm.drivers.mavlink.events import EventKind, VehicleEvent
from asfm.drivers.zenoh_io import BatchHandoff, make_config, open_session, publisher_of
from asfm.drivers.zenoh_log import start_refusal_log
from asfm.schemas import (
    Body,
    ControlReply,
    ControlRequest,
    DaemonStatus,
    Forces,
    Keys,
    MocapFrame,
    Prediction,
    SchemaError,
    Setpoint,
    Telemetry,
    Transition,
    VehicleState,
    decode,
    encode,
)
from asfm.schemas.counters import runtime_counters

from .config import DaemonConfig
from .controller import ControllerState, hold_step, late_step, people_with_human, step
from .cpu_latency import CpuLatencyRequest
from .model.guards import nearest_person
from .notify import Notifier
from .ratelog import RateLimitedLog, without_figures
from .sinks import TelemetrySinks
from .supervisor import Facts, Supervisor
from .tracker import DRONE_GUARDS, Tracker

log = logging.getLogger("asfm.daemon")

SWITCH_INTERVAL_S = 0.0005
HANDOVER_TOLERANCE_M = 0.1  # the guarded descent hands over this close above land_handover_m [m]
# The frames held since the last tick are ingested this long before the next deadline, so the
# frame that fires the tick does not wait behind them (a tick's 4-5 frames at 240 Hz, warm: 0.3-0.5
# ms); those that come in between go straight in, as without the hold [s]
HOLD_RELEASE_LEAD_S = 0.003
KEY_SOURCES_KEPT = 64  # mocap keys whose source is remembered (more are parsed frame by frame)
LINK_TRAIL_TICKS = 512  # the drone's recent positions kept (> heartbeat_timeout_s at 50 Hz: 10 s)


def _t3(a) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


DAEMON_QUERY_S = 1.0  # how long a starting daemon listens for another one's token [s]


def _drone_guards(g) -> list[str]:
    """The drone guards a step's or HOLD's output says were active (none without other drones)."""
    return [name for name, on in zip(DRONE_GUARDS, (g.drone_limited, g.drone_escape), strict=True)
            if on is not None and bool(on)]


def _daemon_present(session, key: str, timeout_s: float) -> bool:
    """True when a liveliness token ``key`` is live somewhere this session reaches."""
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=timeout_s))


def make_tracker(cfg: DaemonConfig, predictor) -> Tracker:
    """The daemon's :class:`Tracker` from its config (the predictor sets the human history's step)."""
    return Tracker(
        human_name=cfg.bodies.human, drone_name=cfg.bodies.drone,
        history_dt_s=predictor.dt_s, history_len=max(predictor.n_history, 2),
        velocity_tau_s=cfg.tracker.velocity_tau_s, max_speed_mps=cfg.tracker.max_speed_mps,
        clock=cfg.tracker.clock, max_stamp_offset_s=cfg.tracker.max_stamp_offset_s,
        max_seq_jump=cfg.tracker.max_seq_jump, resync_frames=cfg.tracker.resync_frames,
        max_frame_rate_hz=cfg.tracker.max_frame_rate_hz,
        publisher_silence_s=cfg.tracker.publisher_silence_s, sources=tuple(cfg.tracker.sources),
        max_position_m=cfg.tracker.max_position_m,
        site_drones=tuple(cfg.drones.names), own_drone=cfg.drone,
        drone_bodies={n: cfg.drones.body_of(n) for n in cfg.drones.names},
        drone_timeout_s=cfg.supervisor.drone_timeout_s,
        telemetry_timeout_s=cfg.drones.telemetry_timeout_s, margin_rate_mps=cfg.drones.margin_rate_mps,
        margin_max_m=cfg.drones.margin_max_m, vanished_hold_s=cfg.drones.vanished_hold_s,
        in_air_height_m=cfg.control.in_air_height_m,
    )


class Daemon:
    """One drone's control daemon. ``await Daemon(cfg).run()`` until stopped."""

    def __init__(self, cfg: DaemonConfig, *, predictor=None, vehicle=None, zenoh_config=None) -> None:
        self.cfg = cfg
        # Telemetry.source: who sent it, for the other daemons' check (tracker); alone, "" keeps the
        # earlier release's bytes. A constant of the config, not worked out every tick.
        self._tel_source = cfg.drone if any(n != cfg.drone for n in cfg.drones.names) else ""
        self.keys = Keys(cfg.site, cfg.drone)
        if predictor is None:
            from .model.predictor import load_predictor

            predictor = load_predictor(cfg.predictor.path or None)
        self.predictor = predictor
        if vehicle is None:
            from asfm.drivers.mavlink.vehicle import FailsafePolicy, LocalFrame, Vehicle

            m, fs = cfg.mavlink, cfg.vehicle
            from_vehicle = m.drone_pose == "vehicle"
            # stream_rate_hz: ArduPilot sends LOCAL_POSITION_NED & co. only when asked.
            vehicle = Vehicle(m.url, heartbeat_timeout_s=m.heartbeat_timeout_s,
                              stream_silence_s=m.stream_silence_s,
                              command_timeout_s=m.command_timeout_s, command_retries=m.command_retries,
                              vision_rate_hz=(m.vision_rate_hz or None) if not from_vehicle else None,
                              stream_rate_hz=m.stream_rate_hz,
                              pose_rate_hz=m.pose_rate_hz if from_vehicle else None,
                              local_frame=LocalFrame(m.local_origin_enu, m.local_yaw_rad),
                              ekf_origin=m.ekf_origin if m.set_ekf_origin else None,
                              offboard_stream_margin_s=m.offboard_stream_margin_s,
                              failsafe=FailsafePolicy(fs.enforce_failsafe, fs.link_loss_timeout_s,
                                                      fs.link_loss_action, fs.gcs_loss_timeout_s))
        self.vehicle = vehicle
        self._zenoh_config = zenoh_config
        self.tracker = make_tracker(cfg, predictor)
        self.started_s = time.monotonic()
        self.supervisor = Supervisor(cfg.supervisor, now_s=self.started_s, on_transition=self._on_transition)
        self.notifier = Notifier()
        self.cpu_latency = CpuLatencyRequest(cfg.control.cpu_latency_us)
        self.sinks = TelemetrySinks.from_config(cfg)  # Foxglove view, own MCAP recording (or None)
        # Every runtime counter of the one list (asfm.schemas.counters), so every view shows it.
        self.counters: dict[str, int] = runtime_counters()
        self._ctrl: ControllerState | None = None
        self._last_sent: np.ndarray | None = None  # the last velocity setpoint sent (ENU m/s)
        self._skipped_slots = 0  # tick slots skipped since the last tick (overruns)
        self._period_s = 1.0 / cfg.control.rate_hz
        self._drone_from_vehicle = cfg.mavlink.drone_pose == "vehicle"
        self._next_deadline = 0.0
        self._armed = False
        self._stopped = False
        self._fallback: asyncio.TimerHandle | None = None
        self._frames_in: BatchHandoff | None = None  # the mocap hand-off (held between ticks)
        self._last_tick_frames = -1  # tracker.counters.accepted when the tick was armed
        self._airborne_reported = False
        self._pose_seq = 0
        self._tick_times: deque[float] = deque(maxlen=64)
        self._sent_times: deque[float] = deque(maxlen=256)
        self._stream_in_takeoff = False
        self._descending = False  # LANDING's guarded descent streams (_land_sequence)
        self._vehicle_seq = 0
        self._tasks: set[asyncio.Task] = set()
        self._guided_task: asyncio.Task | None = None
        self._stop = asyncio.Event()
        self._seq = 0
        self._operator_seq: dict[str, int] = {}  # the last accepted request's seq, per operator
        # (when, the drone's position then) of the last vehicle link loss, until the link is back
        self._link_loss: tuple[float, np.ndarray | None] | None = None
        # (tick time, fresh drone position) of the last seconds: where the drone was when the link
        # fell silent, which is heartbeat_timeout_s before the loss is declared
        self._drone_trail: deque[tuple[float, np.ndarray]] = deque(maxlen=LINK_TRAIL_TICKS)
        self._refusals = RateLimitedLog(log)
        self._drone_guards: list[str] = []  # the drone guards active on the last tick
        # mocap key → the source it names ("" for none): parsed once per key, not once per frame
        self._key_sources: dict[str, str] = {}

    # ================================================================ lifecycle
    async def run(self) -> int:
        """Fly until stopped: 0; 2 when another daemon already flies this drone on this site."""
        # The MAVLink reader and Zenoh's Python callbacks share the GIL with the loop; the default
        # 5 ms switch interval would let one of them hold the loop that long when it has a frame.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.cpu_latency.open()
        loop = asyncio.get_running_loop()
        self._loop = loop
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self._stop.set)
            except (NotImplementedError, RuntimeError):
                pass
        z = self.cfg.zenoh
        conf = self._zenoh_config or make_config(
            "listen", endpoint=z.endpoint or None, config_file=z.config_file or None
        )
        # Zenoh's own refusals (a wrong password, a foreign certificate, an access-control denial)
        # into this log with the peer's identity, repeats summarised (drivers/zenoh_log.py)
        zenoh_refusals = start_refusal_log(conf)
        session = await asyncio.to_thread(open_session, conf, what="daemon")
        # One daemon per drone: two would both command the vehicle. A daemon already flying this
        # drone on this site holds its liveliness token (gone the moment it dies).
        other = await asyncio.to_thread(_daemon_present, session, self.keys.daemon, DAEMON_QUERY_S)
        if other:
            log.error("drone %r on site %r is already flown by another asfm daemon (its token %s is "
                      "live): one daemon per drone; stop it or give this config another `drone` name",
                      self.cfg.drone, self.cfg.site, self.keys.daemon)
            await asyncio.to_thread(session.close)
            zenoh_refusals.stop()
            self.cpu_latency.close()
            return 2
        self._token = session.liveliness().declare_token(self.keys.daemon)
        try:
            self._session = session
            self._pub_tel = session.declare_publisher(self.keys.telemetry)
            self._pub_veh = session.declare_publisher(self.keys.vehicle)
            self._pub_evt = session.declare_publisher(self.keys.events)
            handoff = self._frames_in = BatchHandoff(loop, self._on_frames)
            self._sub = session.declare_subscriber(  # every source: asfm/<site>/mocap/*/frame
                self.keys.mocap, lambda s: handoff.push(
                    (time.monotonic(), s.payload.to_bytes(), str(s.key_expr), publisher_of(s)))
            )
            # The other drones' telemetry (their setpoints: asfm.daemon.tracker, "Other drones"); every
            # drone of the site, so that one flying here without being listed is reported too.
            own_telemetry = self.keys.telemetry
            drones_in = BatchHandoff(loop, self._on_drone_telemetry)
            self._sub_drones = session.declare_subscriber(
                self.keys.all_drones_telemetry, lambda s: None if str(s.key_expr) == own_telemetry else
                drones_in.push((time.monotonic(), str(s.key_expr), s.payload.to_bytes()))
            )
            self._q_status = session.declare_queryable(
                self.keys.status, lambda q: loop.call_soon_threadsafe(self._answer_status, q)
            )
            self._q_control = session.declare_queryable(  # control/<operator>: see _answer_control
                self.keys.control_all, lambda q: loop.call_soon_threadsafe(self._answer_control, q)
            )
            if self.sinks is not None:
                await asyncio.to_thread(self.sinks.start)
            self.vehicle.on_event(self._on_vehicle_event)
            if self.cfg.mavlink.drone_pose == "vehicle":
                self.vehicle.on_pose(self._on_vehicle_pose)
            await self.vehicle.start()
            self.vehicle.set_gcs_healthy(True)
            self._spawn(self._vehicle_state_loop())
            self._next_deadline = loop.time() + self._period_s
            loop.call_at(self._next_deadline, self._arm)
            log.info("asfm daemon up: site=%s drone=%s mocap=%s", self.cfg.site, self.cfg.drone,
                     self.keys.mocap)
            self.notifier.ready(f"{self.supervisor.state}: {self.supervisor.reason}")
            await self._stop.wait()
        finally:
            self.notifier.stopping()
            self._stopped = True
            for t in list(self._tasks):
                t.cancel()
            try:
                self.vehicle.set_gcs_healthy(False)
                await self.vehicle.close()
            except Exception:  # shutting down: report, never mask the original error
                log.exception("closing the vehicle link failed")
            await asyncio.to_thread(session.close)
            zenoh_refusals.stop()  # after the session: its last lines still go through the log
            if self.sinks is not None:
                await asyncio.to_thread(self.sinks.close)
            self.notifier.close()
            self.cpu_latency.close()
        return 0

    def stop(self) -> None:
        self._stop.set()

    def _spawn(self, coro) -> asyncio.Task:
        t = asyncio.ensure_future(coro)
        self._tasks.add(t)
        t.add_done_callback(self._task_done)
        return t

    def _task_done(self, t: asyncio.Task) -> None:
        self._tasks.discard(t)
        if not t.cancelled() and t.exception() is not None:
            log.error("background task failed: %r", t.exception())

    # ================================================================ inputs
    def _on_frames(self, items: list[tuple[float, bytes, str, str]]) -> None:
        """(receive time, payload, key, publisher) of each mocap sample since the last batch."""
        newest = None
        newest_recv_s = items[-1][0]
        key_sources = self._key_sources
        for recv_s, data, key, publisher in items:
            try:
                frame = decode(MocapFrame, data)
                if self._drone_from_vehicle and any(b.name == self.cfg.bodies.drone for b in frame.bodies):
                    frame = msgspec.structs.replace(frame, bodies=[
                        b for b in frame.bodies if b.name != self.cfg.bodies.drone])
            except SchemaError as exc:
                n = self.tracker.counters.decode_errors = self.tracker.counters.decode_errors + 1
                if n <= 5 or n % 1000 == 0:  # every bad frame is counted; the log is rate-limited
                    log.warning("dropped mocap frame (%d so far): %s", n, exc)
                continue
            if (key_source := key_sources.get(key)) is None:
                key_source = self.keys.source_of(key) or ""
                if len(key_sources) < KEY_SOURCES_KEPT:
                    key_sources[key] = key_source
            if self.tracker.ingest(frame, recv_s, publisher, key_source):
                newest = frame
        if self._armed and self.tracker.counters.accepted != self._last_tick_frames:
            self._fire()  # the tick first: it is what the frame's latency is measured to
        if newest is not None:
            self._forward_vision(newest, newest_recv_s)
            if self.sinks is not None:
                self.sinks.frame(newest)

    def _on_drone_telemetry(self, items: list[tuple[float, str, bytes]]) -> None:
        """(receive time, key, payload) of other drones' telemetry since the last batch: to the
        tracker, which checks, counts and logs what it does not use."""
        drone_of = self.keys.telemetry_drone
        for recv_s, key, data in items:
            drone = drone_of(key)
            if drone is None:  # not a telemetry key of this site (the subscription says it is)
                continue
            if not self.tracker.knows_drone(drone):  # foreign: counted without decoding it
                self.tracker.neighbour_telemetry(drone, None, recv_s)
                continue
            try:
                tel = decode(Telemetry, data)
            except SchemaError as exc:
                self.tracker.neighbour_telemetry(drone, None, recv_s, str(exc))
                continue
            self.tracker.neighbour_telemetry(drone, tel, recv_s)

    def _forward_vision(self, frame: MocapFrame, now_s: float) -> None:
        """The drone's mocap pose to the autopilot's estimator (the driver limits the rate)."""
        if self.cfg.mavlink.vision_rate_hz <= 0 or self._drone_from_vehicle:
            return
        name = self.cfg.bodies.drone
        pos = self.tracker.position_of(name)
        if pos is None or self.tracker.stamp_of(name) != frame.stamp_s:
            return
        try:
            if self.vehicle.send_vision_pose(pos, self.tracker.drone_orientation, frame.stamp_s):
                self.counters["vision_sent"] += 1
        except Exception as exc:
            self.counters["send_errors"] += 1
            log.debug("vision pose not sent: %s", exc)

    def _on_vehicle_pose(self, pose) -> None:
        """drone_pose = "vehicle": the vehicle's own estimate is the drone's track (source
        "vehicle", its own sequence); mocap frames' drone bodies are then left out."""
        self._pose_seq += 1
        frame = MocapFrame(seq=self._pose_seq, stamp_s=pose.stamp_s, source="vehicle", bodies=[
            Body(name=self.cfg.bodies.drone, kind="drone", position=pose.position,
                 orientation=pose.orientation or (0.0, 0.0, 0.0, 1.0))])
        self.tracker.ingest(frame, time.monotonic())

    def _on_vehicle_event(self, ev: VehicleEvent) -> None:
        now = time.monotonic()
        match ev.kind:
            case EventKind.LINK_LOST:
                log.warning("vehicle link lost")
                self._note_link_loss(now)
                self.supervisor.link_lost(now)
            case EventKind.REBOOTED:
                # It comes back disarmed on the ground with its streams forgotten (the driver asks again).
                log.warning("vehicle rebooted (boot time %s → %s ms)", ev.previous_boot_ms, ev.boot_ms)
                self._note_link_loss(now)
                self.supervisor.link_lost(now, "vehicle rebooted")
            case EventKind.MODE_CHANGED if ev.pilot_takeover:
                log.warning("vehicle left guided mode: %s", ev.mode)
                self.supervisor.pilot_takeover(ev.mode, now)
            case EventKind.STATUSTEXT:
                log.info("vehicle: %s", ev.text)
            case EventKind.CONNECTED | EventKind.LINK_RESTORED:
                log.info("vehicle %s", ev.kind.value.replace("_", " "))
            case EventKind.MODE_CHANGED | EventKind.ARMED_CHANGED:
                pass  # the tick reads mode and armed from the state

    def _note_link_loss(self, now: float) -> None:
        """Remember when the link fell silent (its last vehicle heartbeat, not the moment the loss
        is declared) and where the drone was then."""
        if self._link_loss is not None:  # a reboot during an outage: the outage started earlier
            return
        heard = getattr(self.vehicle, "last_heard_s", None)  # a test double may not say
        if heard is None:
            age = self.vehicle.state().heartbeat_age_s
            heard = now - age if age is not None and math.isfinite(age) else now
        t0 = min(heard, now)
        then = [p for t, p in self._drone_trail if t <= t0]
        self._link_loss = (t0, then[-1] if then else (self._drone_trail[0][1] if self._drone_trail else None))

    def _link_report(self, now: float, vs: VehicleState, drone_age_s: float) -> str:
        """What the vehicle did during the outage, as its link is back: how long, its mode, armed,
        landed state, and how far it moved (from the last fresh pose before to a fresh one now)."""
        t0, p0 = self._link_loss
        p1 = self.tracker.position_of(self.cfg.bodies.drone)
        moved = ""
        if p0 is not None and p1 is not None and drone_age_s < self.cfg.supervisor.drone_timeout_s:
            moved = (f", drifted {float(np.linalg.norm(p1[:2] - p0[:2])):.1f} m, now {float(p1[2]):.1f} m "
                     "high")
        armed = "armed" if vs.armed else "disarmed"
        return f"after {now - t0:.1f} s: {vs.mode or 'mode unknown'}, {armed}, {vs.landed_state}{moved}"

    # ================================================================ ticks
    def _arm(self) -> None:
        if self._stopped:
            return
        self._armed = True
        # Wait for a frame newer than the deadline (it fires the tick the moment it is ingested);
        # the fallback runs the tick on the latest data if none comes within the grace period.
        self._last_tick_frames = self.tracker.counters.accepted
        self._fallback = self._loop.call_later(self.cfg.control.frame_grace_s, self._fire)

    def _fire(self) -> None:
        if not self._armed or self._stopped:  # stopping: the session and the link are closing
            return
        self._armed = False
        if self._fallback is not None:
            self._fallback.cancel()
            self._fallback = None
        held = self._frames_in is not None and self.cfg.control.hold_frames_between_ticks
        if held:
            # until just before the next deadline: the tick is what uses them; a status reply or
            # the take-off's height wait sees the tracker at most one period old
            self._frames_in.hold()
        try:
            self._tick()
        except Exception as exc:  # a tick must never take the daemon down, nor stop the tick loop
            self._tick_failed(exc)
        finally:
            # Next deadline: fixed grid, skipping (and counting) any that already passed.
            now = self._loop.time()
            self._next_deadline += self._period_s
            if now > self._next_deadline:
                missed = int((now - self._next_deadline) / self._period_s) + 1
                self.counters["overruns"] += missed
                self._skipped_slots += missed
                self._next_deadline += missed * self._period_s
            if held:
                self._loop.call_at(self._next_deadline - HOLD_RELEASE_LEAD_S, self._frames_in.release)
            self._loop.call_at(self._next_deadline, self._arm)

    def _step(self, run, model, slots: int):
        """One controller step on this tick's scene, or, ``slots`` > 1 periods after the last
        tick, one per slot (:func:`~asfm.daemon.controller.late_step`, the vehicle having flown the
        last command sent in between)."""
        if slots > 1 and self._last_sent is not None:
            self.counters["caught_up"] += slots - 1
            return late_step(run, self._ctrl, model, slots, self._last_sent)
        return run(self._ctrl)

    def _tick_failed(self, exc: Exception) -> None:
        """Count, log (the first few with the traceback, then a summary), and answer with HOLD —
        FAILSAFE when it keeps failing (the supervisor's rule) — commanding zero velocity now."""
        n = self.counters["tick_errors"] = self.counters.get("tick_errors", 0) + 1
        if n <= 3:
            log.exception("control tick failed (%d so far)", n)
        elif n % 100 == 0:
            log.error("control tick failed (%d so far): %r", n, exc)
        try:
            self.supervisor.tick_failed(f"{type(exc).__name__}: {exc}", time.monotonic())
            if self.supervisor.streaming and self.vehicle.state().armed:
                self.vehicle.send_velocity((0.0, 0.0, 0.0), yaw_rate_radps=0.0)
        except Exception:
            log.exception("answering a failed tick failed too")

    def _ff(self) -> tuple[float, float, float] | None:
        """The acceleration feed-forward the controller decided with its last command
        (``ControllerState.accel_ff``: the one its vehicle model and the simulator's vehicle take)."""
        a = None if self._ctrl is None else self._ctrl.accel_ff
        return None if a is None else _t3(a)

    def _in_air(self, vs: VehicleState, drone: np.ndarray | None) -> bool:
        """The vehicle's landed state, or without one (no EXTENDED_SYS_STATE) armed and above
        ``control.in_air_height_m`` in the mocap."""
        return vs.landed_state in ("in_air", "takeoff", "landing") or (
            vs.landed_state == "unknown" and vs.armed and drone is not None
            and drone[2] > self.cfg.control.in_air_height_m
        )

    def _facts(self, now: float, vs: VehicleState | None = None) -> Facts:
        vs = vs or self.vehicle.state()
        tr, bodies, sc = self.tracker, self.cfg.bodies, self.cfg.supervisor
        drone = tr.position_of(bodies.drone)
        in_air = self._in_air(vs, drone)
        human_age, drone_age = tr.age_s(bodies.human, now), tr.age_s(bodies.drone, now)
        drone_cause = human_cause = ""
        frozen_after = self.cfg.tracker.frozen_after_s
        if in_air and frozen_after > 0 and (frozen := tr.frozen_s(bodies.drone)) >= frozen_after:
            # A flying drone's pose cannot stay bit-identical: the feed is frozen.
            drone_age = max(drone_age, frozen)
            drone_cause = f"mocap pose frozen: identical for {frozen:.1f} s"
        elif drone_age >= sc.drone_timeout_s:
            drone_cause = tr.stale_cause(bodies.drone, now)
        if human_age >= sc.human_timeout_s:
            human_cause = tr.stale_cause(bodies.human, now)
        if not self._airborne_reported and vs.connected and in_air and self.supervisor.state == "IDLE":
            self._airborne_reported = True
            log.warning("the vehicle is already in the air (%s, %s) and not under this daemon's command: "
                        "nothing is sent to it until an operator says follow (take it over) or land",
                        "armed" if vs.armed else "disarmed", vs.landed_state)
        link_report = ""
        if self._link_loss is not None and vs.connected:
            link_report = self._link_report(now, vs, drone_age)
        return Facts(
            now_s=now, human_age_s=human_age, drone_age_s=drone_age, link_report=link_report,
            vehicle_connected=vs.connected, guided=vs.guided, armed=vs.armed, in_air=in_air,
            battery_pct=vs.battery_pct,
            fence_outside=self._fence_outside(drone, floor=self.supervisor.state != "TAKEOFF"),
            human_cause=human_cause, drone_cause=drone_cause, mocap_alarm=tr.alarm(now),
        )

    def _fence_outside(self, drone: np.ndarray | None, floor: bool = True) -> bool:
        """Outside the geofence box; without ``floor`` its bottom does not count (a drone still
        climbing through it during take-off)."""
        if drone is None:
            return False
        g = self.cfg.model.guards
        below = (drone < g.fence_min_array)[: 3 if floor else 2].any()
        return bool(below or (drone > g.fence_max_array).any())

    def _tick(self) -> None:
        now = time.monotonic()
        self.counters["ticks"] += 1
        # The grid's slots since the last tick: more than one after slots were skipped (this
        # process starved of the CPU, or a long tick).
        slots = min(1 + self._skipped_slots, self.cfg.control.late_tick_slots_max)
        self._skipped_slots = 0
        self._tick_times.append(now)
        vs = self.vehicle.state()
        facts = self._facts(now, vs)
        sup = self.supervisor
        state = sup.update(facts)
        if facts.link_report:  # the supervisor has had it: once
            log.warning("vehicle link back %s (now %s)", facts.link_report, state)
            self._link_loss = None
        scene = self.tracker.scene(now)
        out = held_nearest = None
        setpoint = None
        guards: list[str] = []
        # Nothing commands a disarmed vehicle (the supervisor leaves FOLLOW/HOLD for it too).
        descending = self._descending and state == "LANDING"
        stream = ((sup.streaming or descending) and facts.vehicle_connected and vs.armed
                  and (state != "TAKEOFF" or self._stream_in_takeoff))
        if stream:
            if state == "FOLLOW" and scene is not None:
                if self._ctrl is None:
                    self._ctrl = ControllerState.initial(scene, self.cfg.model)
                    slots = 1
                out, self._ctrl = self._step(
                    lambda st: step(scene, st, self.cfg.model, self.predictor), self.cfg.model, slots)
                v = out.velocity
                if out.approach_limited:
                    guards.append("approach")
                if out.floor_active:
                    guards.append("separation_floor")
                if out.fence_clamped:
                    guards.append("geofence")
                guards += _drone_guards(out)
                setpoint = Setpoint(velocity=_t3(v), yaw_rad=float(out.yaw), acceleration=self._ff())
            else:
                v = np.zeros(3)
                if scene is not None:  # HOLD: brake to zero through the same guards as FOLLOW
                    if self._ctrl is None:
                        self._ctrl = ControllerState.initial(scene, self.cfg.model)
                        slots = 1
                    # LANDING's guarded descent: straight down, through HOLD's guards
                    model, target = self._descent if descending else (self.cfg.model, None)
                    held, self._ctrl = self._step(lambda st: hold_step(scene, st, model, target), model,
                                                  slots)
                    v, held_nearest = held.velocity, held.nearest_person_m
                    guards = [name for name, on in (("approach", held.approach_limited),
                                                    ("separation_floor", held.floor_active),
                                                    ("geofence", held.fence_clamped | held.fence_outside))
                              if on] + _drone_guards(held)
                else:
                    self._ctrl = None
                setpoint = Setpoint(velocity=_t3(v), yaw_rate_radps=0.0, acceleration=self._ff())
            sent_s = None
            try:
                sent_s = self.vehicle.send_velocity(setpoint.velocity, yaw_rad=setpoint.yaw_rad,
                                                    yaw_rate_radps=setpoint.yaw_rate_radps,
                                                    accel_enu=setpoint.acceleration)
            except Exception as exc:
                log.debug("setpoint not sent: %s", exc)
            if sent_s is None:  # the driver counts why (not connected, write error)
                self.counters["send_errors"] += 1
                setpoint = None
            else:
                self.counters["setpoints"] += 1
                self._sent_times.append(now)
                self._last_sent = np.asarray(setpoint.velocity, dtype=float)
            self._maybe_enter_guided(state, vs)
        else:
            sent_s = None
            self._ctrl = None
        # after the setpoint is out: none of this is on its latency path
        self._drone_guards = [g for g in guards if g in DRONE_GUARDS]
        self.notifier.watchdog(now)
        if facts.drone_age_s < self.cfg.supervisor.drone_timeout_s and \
                (d := self.tracker.position_of(self.cfg.bodies.drone)) is not None:
            self._drone_trail.append((now, d.copy()))
        if self.cfg.control.telemetry:
            self._publish_telemetry(now, sent_s, scene, out, setpoint, guards, held_nearest)

    def _maybe_enter_guided(self, state: str, vs: VehicleState) -> None:
        """Re-enter OFFBOARD/GUIDED when following or holding in the air without it (after an
        operator follow/resume), once the driver says its precondition holds (PX4: its own
        setpoint stream is long enough)."""
        if state not in ("FOLLOW", "HOLD") or vs.guided or not vs.armed:
            return
        if self._guided_task is not None and not self._guided_task.done():
            return
        if not self.vehicle.can_start_guided:
            return
        self._guided_task = self._spawn(self._enter_guided())

    async def _enter_guided(self) -> None:
        try:
            await self.vehicle.start_guided()
        except Exception as exc:
            log.warning("could not enter guided/offboard: %s", exc)
            await asyncio.sleep(1.0)

    def _rate(self, times: deque[float], now: float) -> float:
        """Events in the last second (the deque is in time order: count from the newest)."""
        n = 0
        for t in reversed(times):
            if now - t > 1.0:
                break
            n += 1
        return float(n)

    def _publish_telemetry(self, now, sent_s, scene, out, setpoint, guards, held_nearest=None) -> None:
        tr = self.tracker
        forces = pred = None
        comp = comp_pred = None
        d_comp = None
        if out is not None:
            forces = Forces(
                goal=_t3(out.f_goal), goal_pred=_t3(out.f_goal_pred), people=_t3(out.f_people),
                obstacles=_t3(out.f_obstacles), height=_t3(out.f_height), total=_t3(out.f_total),
                filtered=_t3(out.f_filtered),
            )
            pred = Prediction(
                seq=self._seq, stamp_s=now, dt_s=float(self.predictor.dt_s),
                points=[(float(p[0]), float(p[1])) for p in out.prediction],
                model=str(getattr(self.predictor, "name", type(self.predictor).__name__)),
            )
            comp, comp_pred = _t3(out.companion), _t3(out.companion_pred)
            d_comp = float(np.linalg.norm(out.companion - scene.drone_pos))
        d_human = nearest = None
        if scene is not None:
            d_human = float(np.linalg.norm(scene.human_pos[:2] - scene.drone_pos[:2]))
            if out is not None:
                nearest = float(out.nearest_person_m)
            elif held_nearest is not None:  # HOLD computed it already
                nearest = float(held_nearest)
            else:
                people, mask = people_with_human(scene)
                h = self.cfg.model.person_height_m
                nearest = float(nearest_person(scene.drone_pos, people, mask, h)[0])
        latency = age = None
        if tr.last_frame_stamp_s is not None:
            age = (now - tr.last_frame_recv_s) * 1000.0
            if sent_s is not None:  # frame's source stamp → datagram handed to the OS (same host clock)
                latency = (sent_s - tr.last_frame_stamp_s) * 1000.0
        counters = {**self.counters, **tr.counters.as_dict()}
        # A pose no fresher than the supervisor's hold threshold is not published as if it were
        # where the body is (a lost link, a body gone from the mocap): None says "not seen".
        sc, b = self.cfg.supervisor, self.cfg.bodies
        drone_seen = scene is not None and tr.age_s(b.drone, now) < sc.drone_timeout_s
        human_seen = scene is not None and tr.age_s(b.human, now) < sc.human_timeout_s
        tel = Telemetry(
            seq=self._seq, stamp_s=now, state=self.supervisor.state, reason=self.supervisor.reason,
            frame_seq=tr.last_seq, forces=forces, prediction=pred,
            setpoint_raw=_t3(out.raw_velocity) if out is not None else None, setpoint=setpoint,
            drone_position=_t3(scene.drone_pos) if drone_seen else None,
            drone_velocity=_t3(scene.drone_vel) if drone_seen else None,
            human_position=_t3(scene.human_pos) if human_seen else None,
            companion_point=comp, companion_point_pred=comp_pred,
            distance_human_m=d_human, distance_companion_m=d_comp, nearest_person_m=nearest,
            tick_rate_hz=self._rate(self._tick_times, now),
            setpoint_rate_hz=self._rate(self._sent_times, now),
            latency_ms=latency, mocap_age_ms=age, guards=guards, counters=counters,
            nearest_drone_m=tr.nearest_drone_m(), drones=tr.neighbour_report,
            source=self._tel_source,
        )
        self._seq += 1
        self._pub_tel.put(encode(tel))
        self.counters["telemetry"] += 1
        if self.sinks is not None:
            self.sinks.telemetry(tel)

    # ================================================================ supervisor actions
    def _on_transition(self, t: Transition) -> None:
        log.info("state %s → %s: %s", t.from_state, t.to_state, t.reason)
        self.notifier.status(f"{t.to_state}: {t.reason}")
        pub = getattr(self, "_pub_evt", None)
        if pub is not None:
            pub.put(encode(t))
        if getattr(self, "sinks", None) is not None:
            self.sinks.event(t)
        if t.to_state == "TAKEOFF":
            self._stream_in_takeoff = False
            self._spawn(self._takeoff_sequence())
        elif t.to_state == "LANDING":
            self._spawn(self._land_sequence())

    async def _takeoff_sequence(self) -> None:
        v, h = self.vehicle, self.cfg.control.takeoff_height_m
        sup = self.supervisor
        try:
            if why := await self._failsafe_refusal(wait=True):
                if self.cfg.supervisor.auto_takeoff:
                    await asyncio.sleep(1.0)  # auto take-off asks again at once: one refusal a second
                raise RuntimeError(why)
            autopilot = v.state().autopilot
            # Whatever mode it is in (PX4 after a landing: OFFBOARD, where it will not arm without
            # a live stream), the mode it arms and takes off from: PX4 AUTO.LOITER, ArduCopter GUIDED.
            await v.action.prepare_takeoff()
            # The climb is judged from the drone's height when it armed: both autopilots climb
            # NAV_TAKEOFF's height above the home they set at arming, and that home's height in
            # the daemon's frame need not be 0 (PX4 SITL's local frame put it at −1.36 … +0.13 m).
            d = self.tracker.drone
            base_z = float(d.pos[2]) if d is not None else 0.0
            await v.arm()
            if (d := self.tracker.drone) is not None:  # as it armed: PX4 sets its home then
                base_z = float(d.pos[2])
            if autopilot == "ardupilot":
                await v.takeoff(h)
                await self._wait_height(h, base_z)
                self._stream_in_takeoff = True
            else:
                await v.takeoff(h)
                await self._wait_height(h, base_z)
                # PX4 enters OFFBOARD only once setpoints stream: the ticks stream from now on, and
                # the driver asks for OFFBOARD once its own count of them satisfies PX4's rule.
                self._stream_in_takeoff = True
                await v.start_guided()
            sup.takeoff_done(time.monotonic())
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.error("take-off failed: %s", exc)
            sup.takeoff_failed(str(exc), time.monotonic(), self._facts(time.monotonic()).in_air)

    async def _wait_height(self, h: float, base_z: float = 0.0) -> None:
        """Until the drone has climbed ``control.takeoff_reached_fraction`` of ``h`` above
        ``base_z``, its height when it armed (TimeoutError after ``control.takeoff_timeout_s``).

        Why from there and not from 0 or the autopilot's own "take-off complete": NAV_TAKEOFF
        climbs above the home set at arming, and that home's height in this frame drifts (PX4
        v1.15.2 SITL: −1.36 … +0.13 m, 12 of 21 take-offs stalled waiting for an absolute 1.62 m);
        the climb seen in the frame the controller then flies in is what matters, and it is the
        same rule for ArduCopter, which reports no take-off completion (no mode change)."""
        c = self.cfg.control
        climb_m = c.takeoff_reached_fraction * h
        reached_m = base_z + climb_m
        deadline = time.monotonic() + c.takeoff_timeout_s
        while time.monotonic() < deadline:
            d = self.tracker.drone
            if d is not None and d.pos[2] >= reached_m:
                return
            await asyncio.sleep(0.05)
        raise TimeoutError(f"did not climb {climb_m:.2f} m above {base_z:.2f} m (its height when armed) "
                           f"within {c.takeoff_timeout_s:g} s")

    @functools.cached_property
    def _descent(self):
        """(model, target velocity (3,) [m/s]) the guarded descent flies, constants of the config:
        the configured model with the geofence's floor lowered so that it stops the descent at
        ``control.land_handover_m`` (its walls as they are), and straight down at
        ``control.land_descent_mps``."""
        m = self.cfg.model
        g = m.guards
        z = min(g.fence_min[2], self.cfg.control.land_handover_m - g.fence_margin_m)
        lo = (g.fence_min[0], g.fence_min[1], z)
        target = np.array([0.0, 0.0, -self.cfg.control.land_descent_mps])
        target.flags.writeable = False
        return dataclasses.replace(m, guards=dataclasses.replace(g, fence_min=lo)), target

    def _descent_floor_m(self) -> float:
        """Where the guarded descent hands over: the lowest height its fence lets the drone fly
        (``control.land_handover_m``, or the configured fence's where that is higher) [m]."""
        g = self._descent[0].guards
        return float(g.fence_min[2] + g.fence_margin_m)

    def _may_descend(self) -> bool:
        """The guarded descent needs the vehicle connected, armed, in the air and taking velocity
        setpoints (OFFBOARD/GUIDED), and a fresh pose of the drone (its own guards need it)."""
        vs, now = self.vehicle.state(), time.monotonic()
        drone = self.tracker.position_of(self.cfg.bodies.drone)
        fresh = self.tracker.age_s(self.cfg.bodies.drone, now) < self.cfg.supervisor.drone_timeout_s
        return (vs.connected and vs.armed and vs.guided and fresh and drone is not None
                and self._in_air(vs, drone) and self.tracker.scene(now) is not None)

    async def _guarded_descent(self) -> None:
        """Descend at ``control.land_descent_mps`` under the guards (the tick streams HOLD's path
        with a downward target, on :attr:`_descent`'s model) until within ``HANDOVER_TOLERANCE_M`` of
        ``control.land_handover_m`` (the lowered fence floor brakes it to a stop there), or the
        time that takes plus 5 s (a descent the guards hold up: a drone below), or until a
        condition of :meth:`_may_descend` fails; then the autopilot's land takes over."""
        rate, sup = self.cfg.control.land_descent_mps, self.supervisor
        d = self.tracker.position_of(self.cfg.bodies.drone)
        if rate <= 0 or d is None or not self._may_descend():
            return
        floor = self._descent_floor_m()
        budget = max(0.0, float(d[2]) - floor) / rate + 5.0
        self._descending = True
        t0 = time.monotonic()
        why = "timed out"
        try:
            while sup.state == "LANDING":
                d = self.tracker.position_of(self.cfg.bodies.drone)
                if d is not None and d[2] <= floor + HANDOVER_TOLERANCE_M:
                    why = f"at {d[2]:.2f} m"
                    break
                if not self._may_descend():
                    why = "its preconditions lost (link, mode or pose)"
                    break
                if time.monotonic() - t0 > budget:
                    break
                await asyncio.sleep(0.05)
        finally:
            self._descending = False
        log.info("guarded descent ended after %.1f s (%s): the autopilot lands", time.monotonic() - t0, why)

    async def _land_sequence(self) -> None:
        sup = self.supervisor
        deadline = time.monotonic() + self.cfg.control.land_timeout_s
        await self._guarded_descent()
        sent = False
        while sup.state == "LANDING" and time.monotonic() < deadline:
            if not sent:
                try:
                    await self.vehicle.land()
                    sent = True
                except asyncio.CancelledError:
                    raise
                except Exception as exc:
                    log.warning("land command failed (retrying): %s", exc)
                    await asyncio.sleep(0.5)
                    continue
            vs = self.vehicle.state()
            if vs.landed_state == "on_ground" or (sent and not vs.armed):
                sup.landed(time.monotonic())
                return
            await asyncio.sleep(0.1)
        if sup.state == "LANDING":
            log.error("landing not confirmed within %g s", self.cfg.control.land_timeout_s)

    async def _vehicle_state_loop(self) -> None:
        while True:
            await asyncio.sleep(0.1)
            self._vehicle_seq += 1
            vs = msgspec.structs.replace(self.vehicle.state(), seq=self._vehicle_seq,
                                         stamp_s=time.monotonic())
            self._pub_veh.put(encode(vs))
            if self.sinks is not None:
                self.sinks.vehicle(vs)

    # ================================================================ queries
    def _status(self) -> DaemonStatus:
        now = time.monotonic()
        return DaemonStatus(
            seq=self._seq, stamp_s=now, site=self.cfg.site, drone=self.cfg.drone,
            state=self.supervisor.state, reason=self.supervisor.reason,
            state_since_s=now - self.supervisor.since_s, uptime_s=now - self.started_s,
            vehicle_connected=self.vehicle.state().connected,
            human_seen=self.tracker.age_s(self.cfg.bodies.human, now) < self.cfg.supervisor.human_timeout_s,
            drone_seen=self.tracker.age_s(self.cfg.bodies.drone, now) < self.cfg.supervisor.drone_timeout_s,
            cpu_latency=self.cpu_latency.status,
            counters={**self.counters, **self.tracker.counters.as_dict()},
            instance=os.environ.get("ASFM_INSTANCE", ""),
            vehicle_failsafe=self.vehicle.failsafe_status() if hasattr(self.vehicle, "failsafe_status")
            else None,
            nearest_drone_m=self.tracker.nearest_drone_m(), drone_guards=list(self._drone_guards),
            drones=self.tracker.neighbour_report,
        )

    async def _failsafe_refusal(self, wait: bool = False) -> str:
        """Why take-off must wait for the vehicle's own link-loss failsafe ('' when it need not):
        with vehicle.enforce_failsafe, a parameter that does not hold (named), or not checked yet
        (``wait``: for a check under way, at most as long as its reads and sets can take)."""
        v = self.vehicle
        if not hasattr(v, "failsafe_refusal"):
            return ""
        if wait and v.failsafe.running:
            m = self.cfg.mavlink
            await v.failsafe.wait(8 * m.command_timeout_s * (m.command_retries + 1))
        return v.failsafe_refusal()

    def _answer_status(self, query) -> None:
        try:
            query.reply(self.keys.status, encode(self._status()))
        except Exception as exc:
            log.warning("status reply failed: %s", exc)

    def _stale_request(self, operator: str, req: ControlRequest) -> str:
        """Why a request is not fresh ('' when it is): its wall-clock stamp outside the window, or
        a sequence number not after the operator's last (a replay, a reordering)."""
        window = self.cfg.supervisor.request_window_s
        off = req.stamp_s - time.time()
        if not (req.stamp_s > 0 and abs(off) <= window):
            return (f"stale or replayed request: stamped {off:+.1f} s from this host's wall clock (allowed "
                    f"±{window:g} s; are both clocks synchronised?)")
        last = self._operator_seq.get(operator)
        if last is not None and req.seq <= last:
            return f"replayed request: sequence {req.seq} is not after this operator's last ({last})"
        return ""

    def _answer_control(self, query) -> None:
        """The operator is the control key's last chunk, never the request's ``operator`` field
        (what the sender claims): a hardened site's access control lets each authenticated
        session query only ``control/<its certificate name>`` (``drivers/zenoh_site.py``)."""
        now = time.monotonic()
        key = str(query.key_expr)
        operator = self.keys.operator_of(key)  # "" = the bare key (unsecured sites), None = not one name
        who = operator or "?"
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            req = decode(ControlRequest, payload)
        except SchemaError as exc:
            self.counters["bad_queries"] += 1
            reply = ControlReply(stamp_s=now, ok=False, state=self.supervisor.state, message=str(exc),
                                 operator=operator or "")
        else:
            if operator is None:
                ok, msg = False, f"{key} names no operator (control/<one name>)"
            elif stale := self._stale_request(operator, req):
                ok, msg = False, stale
            else:
                self._operator_seq[operator] = req.seq
                facts = self._facts(now)
                why = ""
                if req.command == "takeoff" and self.supervisor.state in ("IDLE", "LANDED") and \
                        facts.vehicle_connected and hasattr(self.vehicle, "failsafe_refusal"):
                    why = self.vehicle.failsafe_refusal()
                ok, msg = (False, f"take-off refused: {why}") if why else \
                    self.supervisor.request(req.command, facts)
            claim = f" (claims {req.operator!r})" if req.operator and req.operator != operator else ""
            line = f"operator {who}{claim} {req.command}: {'' if ok else 'refused: '}{msg}"
            if ok:
                log.info("%s", line)
            else:
                self._refusals.warn(without_figures(line), line, now)  # each refusal; repeats summed
            reply = ControlReply(stamp_s=now, seq=req.seq, ok=ok, state=self.supervisor.state, message=msg,
                                 operator=operator or "")
        try:
            query.reply(query.key_expr, encode(reply))
        except Exception as exc:
            log.warning("control reply failed: %s", exc)
