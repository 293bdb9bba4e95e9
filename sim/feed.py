"""The simulated mocap feed: one experiment of the batched world, published as
:class:`MocapFrame` over Zenoh, with the simulated MAVLink vehicle as the drone.

The world (crowd, accompanied human, obstacles) steps at the feed rate; the drone's true
pose comes from :class:`SimVehicle`, which the daemon flies over real MAVLink. Published
positions get Gaussian noise (``noise_m`` per axis), the way a mocap system's would. A
person's marker is at the top of the vertical segment the model sees, z = the world's
``person_height_m`` (default ``ControllerParams.person_height_m``). With
``start_height_m`` > 0 the people stand still until the drone is that high (the accompanied
person waits for the drone to take off).

Several drones: ``vehicle`` a sequence of N vehicles, ``drone_name`` and ``human_name`` the N
drones' and their humans' body names (drone k accompanies human k), the world
``World(drones=N, drone="external", shared_route=True)``; every frame carries every human, every
pedestrian, every drone and the obstacles. The world waits until every drone is up (and, with
``wait_for_follow``, until every drone's telemetry has reported FOLLOW). Injected faults name
the first drone and its human.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from asfm.drivers.zenoh_io import MocapPublisher
from asfm.schemas import Body, Keys, MocapFrame, SchemaError, Telemetry, decode, encode, shapes
from asfm.schemas.defaults import DRONE

from .faults import Fault, FaultInjector
from .scenario import Scenario
from .world import World

log = logging.getLogger("asfm.sim.feed")


def obstacle_bodies(scenario: Scenario) -> list[Body]:
    """Obstacles as mocap bodies with their shapes (:func:`asfm.schemas.shapes.body_of`: positions
    at their footprint centre, a box's bottom height in ``Box.bottom_m``)."""
    return ([shapes.body_of(f"obstacle{i}", "cylinder", c.row) for i, c in enumerate(scenario.cylinders)]
            + [shapes.body_of(f"box{i}", "box", b.row) for i, b in enumerate(scenario.boxes)])


class _SinkPublisher:
    """A publisher's ``put`` that hands the (decoded) frame to a callable instead of Zenoh."""

    def __init__(self, sink: Callable[[MocapFrame], None]) -> None:
        self.sink = sink

    def put(self, data: bytes) -> None:
        try:
            frame = decode(MocapFrame, data)
        except SchemaError:  # an injected garbage/truncated fault: nothing the sink can carry
            return
        self.sink(frame)


_FAR_M = 1e4  # where an unseen drone is put for the crowd (out of everyone's reach) [m]


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class MocapFeed:
    """Steps the world and publishes frames at ``rate_hz`` until stopped (own thread).

    ``vehicle``: the drone (anything with ``true_state()``), or a sequence of them (several
    drones; then ``drone_name`` and ``human_name`` are sequences of as many names). ``world``: the
    world to step instead of a new one (external, one experiment, as many drones, dt 1/``rate_hz``;
    e.g. built first to place the vehicles on its drones' posts, :attr:`World.drone_pos`)."""

    def __init__(self, scenario: Scenario, session, keys: Keys, vehicle, *, rate_hz: float = 120.0,
                 noise_m: float = 0.002, seed: int | None = None, human_name: str | Sequence[str] = "human",
                 drone_name: str | Sequence[str] = DRONE, start_height_m: float = 0.0,
                 wait_for_follow: bool = False, faults: list[Fault] | None = None,
                 sink: Callable[[MocapFrame], None] | None = None, source: str = "sim",
                 world: World | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        several = not hasattr(vehicle, "true_state")
        self.vehicles = list(vehicle) if several else [vehicle]
        self.drone_names = list(drone_name) if several else [drone_name]
        self.human_names = list(human_name) if several else [human_name]
        n = len(self.vehicles)
        if several and not (n >= 1 and len(self.drone_names) == n == len(self.human_names)):
            raise ValueError(f"{n} vehicles need as many drone and human names, got "
                             f"{len(self.drone_names)} and {len(self.human_names)}")
        self.scenario = scenario
        if world is not None:
            if (world.drone_mode, world.E, world.F) != ("external", 1, n):
                raise ValueError(f"world: expected an external world of 1 experiment and {n} drones, got "
                                 f"{world.drone_mode}, {world.E}, {world.F}")
            self.world = world
        elif several:
            self.world = World(scenario, experiments=1, drone="external", dt_s=1.0 / rate_hz, drones=n,
                               shared_route=True)
        else:
            self.world = World(scenario, experiments=1, drone="external", dt_s=1.0 / rate_hz)
        self.vehicle = self.vehicles[0]
        self.rate_hz = rate_hz
        self.noise_m = noise_m
        self.rng = np.random.default_rng(scenario.seed if seed is None else seed)
        self.keys = keys
        self.human_name, self.drone_name = self.human_names[0], self.drone_names[0]
        # sink: frames go there (e.g. a simulated NatNet server, asfm.sim.natnet_feed) instead of Zenoh
        # (Zenoh: on the source's own key, asfm/<site>/mocap/<source>/frame, with source info)
        self.source = source
        self._pub = MocapPublisher(session, keys.mocap_for(source)) if sink is None else _SinkPublisher(sink)
        self._obstacles = obstacle_bodies(scenario)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # The world stands still until the drone is this high (or, with wait_for_follow, until the
        # daemon reports FOLLOW): the person waits for their drone.
        self.start_height_m = start_height_m
        self.started = start_height_m <= 0 and not wait_for_follow
        self._follow_seen = threading.Event()  # set once every drone has reported FOLLOW
        self._following: set[str] = set()
        self._wait_for_follow = wait_for_follow
        if wait_for_follow:
            tel = ([Keys(keys.site, d).telemetry for d in self.drone_names] if several else [keys.telemetry])
            self._tel_keys = dict(zip(tel, self.drone_names, strict=True))
            self._tel_subs = [session.declare_subscriber(k, self._on_telemetry) for k in tel]
        self.seq = 0
        self.overruns = 0
        # Injected mocap faults (asfm.sim.faults), timed from the moment the world starts walking.
        self.faults = FaultInjector(list(faults), self.human_name, self.drone_name) if faults else None
        self._walk_t0: float | None = None

    def frame(self, stamp_s: float) -> MocapFrame:
        w = self.world
        n = self.noise_m
        truths = [v.true_state() for v in self.vehicles]
        z = float(w.crowd_params.person_height_m)  # a person's marker: the top of their segment [m]
        bodies = []
        for k, name in enumerate(self.human_names):  # human k: world row k (experiment 0)
            hp = w.human_pos[k] + self.rng.normal(0.0, n, 3)
            hv = w.human_vel[k]
            bodies.append(Body(name=name, kind="human", position=(float(hp[0]), float(hp[1]), z),
                               orientation=_yaw_quat(math.atan2(hv[1], hv[0]))))
        ped = w.ped_pos[0][w.ped_mask[0]]
        ped = ped + self.rng.normal(0.0, n, ped.shape)
        bodies += [Body(name=f"ped{i}", kind="pedestrian", position=(float(p[0]), float(p[1]), z))
                   for i, p in enumerate(ped)]
        for vehicle, truth, name in zip(self.vehicles, truths, self.drone_names, strict=True):
            # A real vehicle's drone (asfm.sim.external_vehicle) may be unseen yet, or not ours to publish.
            if truth is not None and getattr(vehicle, "publish_as_mocap", True):
                dp = np.asarray(truth.position) + self.rng.normal(0.0, n, 3)
                bodies.append(Body(name=name, kind="drone",
                                   position=(float(dp[0]), float(dp[1]), float(dp[2])),
                                   orientation=tuple(truth.orientation)))
        bodies += self._obstacles
        return MocapFrame(seq=self.seq, stamp_s=stamp_s, source=self.source, bodies=bodies)

    def _on_telemetry(self, sample) -> None:  # Zenoh thread: a set and an Event
        try:
            if decode(Telemetry, sample.payload.to_bytes()).state == "FOLLOW":
                self._following.add(self._tel_keys.get(str(sample.key_expr), ""))
                if self._following >= set(self.drone_names):
                    self._follow_seen.set()
        except SchemaError:
            pass

    def tick(self, dt: float) -> None:
        truths = [v.true_state() for v in self.vehicles]
        ready = self._follow_seen.is_set() if self._wait_for_follow else True
        if (not self.started and ready and all(t is not None for t in truths)
                and all(t.position[2] >= self.start_height_m for t in truths)):
            self.started = True
            log.info("drone%s at %s m%s: the world starts walking", "s" if len(truths) > 1 else "",
                     ", ".join(f"{t.position[2]:.2f}" for t in truths),
                     " and following" if self._wait_for_follow else "")
        if self.started:
            pos, vel = np.full((len(truths), 3), _FAR_M), np.zeros((len(truths), 3))
            for k, truth in enumerate(truths):
                if truth is not None:  # else the real vehicle's drone lost: nobody reacts to it
                    pos[k] = truth.position
                    vel[k] = truth.velocity
            self.world.step(dt, drone_pos=pos, drone_vel=vel)
        self.seq += 1
        now = time.monotonic()
        if self.started and self._walk_t0 is None:
            self._walk_t0 = now
        if self.faults is None:
            self._pub.put(encode(self.frame(now)))
            return
        t = -1.0 if self._walk_t0 is None else now - self._walk_t0
        for data in self.faults.apply(self.frame(now), t):
            self._pub.put(data)

    def run(self, duration_s: float | None = None) -> None:
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        nxt = t0
        while not self._stop.is_set():
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                break
            self.tick(period)
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -period:  # fell behind: skip, never burst to catch up
                self.overruns += 1
                nxt = time.monotonic()

    def start(self) -> MocapFeed:
        self._thread = threading.Thread(target=self.run, name="mocap-feed", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
