"""The simulated social world: E experiments stepped together in one set of arrays.

Each experiment holds the accompanied human (walking its route), N pedestrians (walking to
random destinations, a new one on arrival), static obstacles and one drone (or several: below).
People react to each other, to the obstacles and to the drone (:mod:`asfm.sim.crowd`, the
daemon's force laws; the drone's force as the scenario's ``pedestrians.drone_reaction`` names).

The drone is either

- ``drone="internal"``: flown by the daemon's controller step (:func:`asfm.daemon.controller.step`,
  batched over E; or the APF baseline of :mod:`asfm.sim.apf` with ``method="apf"``), through the
  simulated MAVLink vehicle's velocity response (:mod:`asfm.daemon.model.response`, batched:
  dead time, velocity gain, acceleration and jerk limits), r ← r + v·dt, floor at z = 0; or
- ``drone="external"``: the caller (a simulated MAVLink vehicle) passes the drone's true position
  and velocity to every :meth:`World.step`.

Several drones (``drones=H``): H accompanied humans, crowd agents 0 … H − 1, each on its own
route (the scenario's ``pairs``; the ``crossing`` layouts of :func:`crossing_routes` make the
drones meet head-on and at right angles; with ``shared_route`` a scenario's fixed looped route
is walked by all H, spaced evenly along it: :func:`shared_route_starts`), each with its drone:
internal, all flown by the one controller step in one batch of R = E·F rows (:class:`World`);
external, the caller passes the F drones' true states (R rows) to every step. One drone (the
default) is the single-drone world, bit for bit.

Array layout (ENU m, m/s; people stand on the floor, their arrays have z = 0); R = E with one
drone, else E·F, row e·F + k the drone ``fly[k]`` of experiment e:

====================  ===========  ==================================================
``human_pos/vel``     (R, 3)       each drone's accompanied human (one drone: crowd agent 0)
``ped_pos/vel``       (E, N, 3)    pedestrians (agents H …), ``ped_mask`` (E, N)
``others_pos/vel``    (R, P, 3)    everyone but the row's human (one drone: the pedestrians)
``cylinders``         (E, C, 4)    [x, y, radius, height], ``cylinders_mask`` (E, C)
``boxes``             (E, K, 6)    [min xyz, max xyz], ``boxes_mask`` (E, K)
``drone_pos/vel``     (R, 3)       ``drones_pos/vel`` (E, F, 3) the same by experiment
``human_heading``     (R,)         rad, the companion point's heading θ_h: the controller's own
                                   (``ControllerState.heading``) with an internal drone, else
                                   its rule (deadband, rate limit) on the human's velocity
====================  ===========  ==================================================

:meth:`World.scene` returns the controller's :class:`~asfm.daemon.controller.Scene`, built by the
daemon's scene builder (:mod:`asfm.daemon.model.scene`, the one the live tracker uses) from the
ground truth: the human's floor track, one sample per step in a ring buffer, resampled at the
predictor's ``dt_s`` by the tracker's resampler. The ring is pre-filled with the human's initial
constant-velocity walk (the experiment starts mid-walk: the human has walked at v0 before t = 0),
where the live tracker, seeing a track for the first time, would pad a standing start.

Deterministic: experiment e is drawn from ``numpy.random.default_rng(seeds[e])`` alone, so an
experiment gives the same result in any batch (the paired comparison of the sweep).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from asfm.daemon import controller as ctl
from asfm.daemon.model.companion import companion_point, update_heading
from asfm.daemon.model.drones import takes_its_half
from asfm.daemon.model.params import CompanionParams, ControllerParams
from asfm.daemon.model.predictor import ConstantVelocity
from asfm.daemon.model.response import ARDUCOPTER_RESPONSE, ResponseModel, VehicleResponse, model_step
from asfm.daemon.model.scene import build_scene, history_span_s, resample_history

from .crowd import Crowd, CrowdParams
from .scenario import Scenario, load_scenario

METHODS = ("asfm_pred", "asfm", "apf")


# -- predictors ---------------------------------------------------------------------------------


class ConstantVelocityPredictor(ConstantVelocity):
    """The daemon's constant-velocity forecast (:class:`asfm.daemon.model.predictor.ConstantVelocity`:
    the last displacement held) asking for ``n_history`` resampled positions (it uses the last two;
    a longer history only sizes the scene's ``human_history``)."""

    def __init__(self, dt_s: float = 0.4, n_history: int = 2):
        super().__init__(dt_s=dt_s)
        self._n_history = max(int(n_history), 2)

    @property
    def n_history(self) -> int:
        return self._n_history


@dataclass(frozen=True)
class HoldPredictor:
    """A forecast that stands still at the last sample. Used where the prediction is unused
    (ASFM without prediction, α = 0), so those runs do not pay for a forecast."""

    dt_s: float = 0.4
    n_history: int = 2

    def predict(self, history: np.ndarray, steps: int = 10) -> np.ndarray:
        h = np.asarray(history, dtype=float)
        return np.repeat(h[..., -1:, :], steps, axis=-2)


def default_predictor():
    """The daemon's shipped predictor (``asfm.daemon.model.predictor.load_predictor()``), or its
    constant-velocity forecast where the weights file is not available (with a warning: results
    then differ from the shipped model's)."""
    from asfm.daemon.model.predictor import load_predictor

    try:
        return load_predictor()
    except FileNotFoundError as exc:
        warnings.warn(
            f"shipped predictor unavailable ({exc}); using a constant-velocity stand-in",
            RuntimeWarning,
            stacklevel=2,
        )
        return ConstantVelocityPredictor()


# -- method parameters ------------------------------------------------------------------------


def method_params(method: str, params: ControllerParams) -> ControllerParams:
    """Controller parameters of a sweep method. ``asfm_pred``: as given. ``asfm`` (no
    prediction): α = 0 and β ← α + β, so the total goal attraction is unchanged and all of it
    pulls towards the current companion point. ``apf``: as given (only the shaping limits,
    companion geometry and prediction settings are used)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: expected one of {', '.join(METHODS)}")
    if method == "asfm":
        return dataclasses.replace(params, alpha=0.0, beta=params.alpha + params.beta)
    return params


# -- drawing one experiment -------------------------------------------------------------------


def _blocked(xy: np.ndarray, scenario: Scenario, clearance: float, person_height: float) -> np.ndarray:
    """True where a floor point is within ``clearance`` of an obstacle footprint."""
    out = np.zeros(xy.shape[:-1], dtype=bool)
    for c in scenario.cylinders:
        out |= np.hypot(xy[..., 0] - c.x, xy[..., 1] - c.y) < c.radius + clearance
    for b in scenario.boxes:
        if b.min[2] >= person_height:  # overhead: people walk under it
            continue
        out |= (
            (xy[..., 0] > b.min[0] - clearance)
            & (xy[..., 0] < b.max[0] + clearance)
            & (xy[..., 1] > b.min[1] - clearance)
            & (xy[..., 1] < b.max[1] + clearance)
        )
    return out


def _free_points(
    rng: np.random.Generator,
    shape: tuple[int, ...],
    scenario: Scenario,
    margin: float,
    clearance: float,
    person_height: float,
) -> np.ndarray:
    """Uniform floor points in the area shrunk by ``margin``, off the obstacles (rejection)."""
    (x0, x1), (y0, y1) = scenario.x_bounds, scenario.y_bounds
    lo = np.array([x0 + margin, y0 + margin])
    hi = np.array([x1 - margin, y1 - margin])
    if np.any(hi <= lo):
        lo, hi = np.array([x0, y0]), np.array([x1, y1])
    pts = rng.uniform(lo, hi, size=shape + (2,))
    for _ in range(200):
        bad = _blocked(pts, scenario, clearance, person_height)
        if not bad.any():
            break
        pts[bad] = rng.uniform(lo, hi, size=(int(bad.sum()), 2))
    return pts


def _place_apart(
    rng: np.random.Generator, n: int, scenario: Scenario, keep_out: np.ndarray, person_height: float
) -> np.ndarray:
    """n floor points off the obstacles, >= 1.5 m from ``keep_out`` points and >= 0.6 m apart:
    greedy acceptance over a pool of uniform candidates (drawn again while too few fit)."""
    out = np.zeros((0, 2))
    for _ in range(20):
        if len(out) >= n:
            break
        pool = _free_points(rng, (max(4 * (n - len(out)), 16),), scenario, 0.2, 0.4, person_height)
        far = np.all(
            np.hypot(pool[:, None, 0] - keep_out[None, :, 0], pool[:, None, 1] - keep_out[None, :, 1]) > 1.5,
            axis=1,
        )
        pool = pool[far]
        d_pool = np.hypot(pool[:, None, 0] - pool[None, :, 0], pool[:, None, 1] - pool[None, :, 1]) <= 0.6
        d_out = np.hypot(pool[:, None, 0] - out[None, :, 0], pool[:, None, 1] - out[None, :, 1]) <= 0.6
        blocked = d_out.any(axis=1)
        take: list[int] = []
        for c in range(len(pool)):
            if len(out) + len(take) >= n:
                break
            if not blocked[c]:
                take.append(c)
                blocked |= d_pool[c]
        out = np.concatenate([out, pool[take]])
    if len(out) < n:  # crowded beyond reason: accept overlap rather than loop forever
        out = np.concatenate([out, _free_points(rng, (n - len(out),), scenario, 0.2, 0.4, person_height)])
    return out


def crossing_routes(
    kind: str, drones: int, half_length_m: float, width_m: float, companion: CompanionParams,
    centre: np.ndarray, angle_rad: float,
) -> np.ndarray:
    """(drones, 5, 2) the humans' looped routes of a crossing layout (:class:`~asfm.sim.scenario.Pairs`):
    each starts at the middle of its loop's far side, then its four corners in the walking order.

    In the layout's frame, with w the companion's side offset d_c·|sin φ_c|, L = ``half_length_m``
    and D = ``width_m``: loop 0 is the rectangle x ∈ [−L, L], y ∈ [−w − D, −w], walked clockwise
    when the companion is on the left (φ_c > 0; else mirrored), so every turn is away from the
    drone and the near side y = −w is walked east with the drone on the line y = 0. Loop 1 is
    loop 0 turned 180° about the centre (its near side walked west: that drone meets drone 0
    head-on), loops 2 and 3 are loops 0 and 1 turned 90° (their drones fly the line x = 0,
    across the first two at right angles). The humans start together at their far sides'
    middles: every drone is at the centre (2L + D)/v after the start (v the humans' speed), and
    again every lap, (4L + 2D)/v. ``kind`` ``head_on``: loops 0 and 1; ``right_angle``: 0 and 2; 3 drones:
    0, 1, 2; 4: all four. The layout is then turned by ``angle_rad`` and centred on ``centre`` (2,)."""
    L, D = float(half_length_m), float(width_m)
    w = companion.distance_m * abs(math.sin(companion.angle_rad))
    if w < 0.3:
        raise ValueError(f"a crossing layout needs the companion beside the human: its side offset "
                         f"d_c·|sin φ_c| is {w:.2f} m")
    far, near = -w - D, -w
    loop0 = np.array([[0.0, far], [-L, far], [-L, near], [L, near], [L, far]])  # clockwise
    if companion.angle_rad < 0:  # companion on the right: the mirror image, anticlockwise
        loop0 = loop0 * [1.0, -1.0]
    turn = np.array([[0.0, -1.0], [1.0, 0.0]])  # +90°
    loops = [loop0, -loop0, loop0 @ turn.T, -(loop0 @ turn.T)]
    if drones == 2:
        if kind not in ("head_on", "right_angle"):
            raise ValueError(f"unknown crossing {kind!r}: expected head_on or right_angle")
        pick = [0, 1] if kind == "head_on" else [0, 2]
    elif 1 <= drones <= 4:
        pick = list(range(drones))
    else:
        raise ValueError(f"a crossing layout takes 1 to 4 drones, got {drones}")
    c, s_ = math.cos(angle_rad), math.sin(angle_rad)
    rot = np.array([[c, -s_], [s_, c]])
    return np.stack([loops[k] for k in pick]) @ rot.T + np.asarray(centre, dtype=float)


def crossing_kind(scenario: Scenario, drones: int, seed: int) -> str:
    """The layout an experiment flies: ``random`` (own random routes), ``head_on`` /
    ``right_angle`` (2 drones; ``alternate``: head-on for an even seed), ``head_on+right_angle``
    (3 or 4 drones), ``loop`` (1 drone of a crossing scenario, alone on loop A)."""
    if scenario.pairs.layout != "crossing":
        return "random"
    if drones == 1:
        return "loop"
    if drones >= 3:
        return "head_on+right_angle"
    kind = scenario.pairs.crossing
    if kind == "alternate":
        return "head_on" if seed % 2 == 0 else "right_angle"
    return kind


def check_drones(scenario: Scenario, drones: int, shared_route: bool = False) -> None:
    """ValueError unless the scenario has routes for ``drones`` accompanied humans (with
    ``shared_route``, a fixed looped route does: :func:`shared_route_starts`)."""
    if drones < 1:
        raise ValueError(f"drones must be >= 1, got {drones}")
    if scenario.pairs.layout == "crossing":
        if drones > 4:
            raise ValueError(f"a crossing layout takes 1 to 4 drones, got {drones}")
    elif drones > 1 and scenario.random_waypoints == 0:
        if shared_route and scenario.loop and len(scenario.waypoints) > 1:
            return
        if shared_route:
            raise ValueError(f"scenario {scenario.name!r} has one fixed route that does not loop "
                             "(human.loop = false): several drones need a looped route to share, "
                             "pairs.layout = \"crossing\" or human.random_waypoints > 0")
        raise ValueError(f"scenario {scenario.name!r} has one fixed route (human.waypoints): several drones "
                         "need pairs.layout = \"crossing\" or human.random_waypoints > 0")


def shared_route_starts(waypoints: np.ndarray, drones: int) -> tuple[np.ndarray, np.ndarray]:
    """Where each of ``drones`` humans sharing one closed route starts: human k at arc length
    k·L/``drones`` along it (L its length, waypoints (W, 2) [m], walked in their order, the last
    back to the first), so they walk it spaced evenly, in step. Returns the start points
    (drones, 2) [m] and the index of each one's first goal, the waypoint after its start
    (drones,); human 0 starts at waypoint 0 with waypoint 1 next, as one human alone does."""
    w = np.asarray(waypoints, dtype=float)
    seg = np.roll(w, -1, axis=0) - w
    length = np.hypot(seg[:, 0], seg[:, 1])
    ends = np.cumsum(length)
    starts, first = np.zeros((drones, 2)), np.zeros(drones, dtype=np.intp)
    for k in range(drones):
        s = k * ends[-1] / drones
        j = int(np.searchsorted(ends, s, side="right"))  # the segment s lies on (its end beyond s)
        u = (s - (ends[j] - length[j])) / length[j] if length[j] > 0 else 0.0
        starts[k] = w[j] + u * seg[j]
        first[k] = (j + 1) % len(w)
    return starts, first


def _routes(rng: np.random.Generator, scenario: Scenario, drones: int, seed: int, person_height: float,
            companion: CompanionParams, shared_route: bool = False) -> np.ndarray:
    """(drones, W, 2) every accompanied human's route (the first draws of the experiment); with
    ``shared_route`` a fixed looped route is every human's (:func:`shared_route_starts`)."""
    if scenario.pairs.layout == "crossing":
        pr = scenario.pairs
        angle = rng.uniform(0.0, 2.0 * math.pi) if pr.rotate else 0.0
        (x0, x1), (y0, y1) = scenario.x_bounds, scenario.y_bounds
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2]) + rng.uniform(-pr.shift_m, pr.shift_m, 2)
        routes = crossing_routes(crossing_kind(scenario, drones, seed), drones, pr.half_length_m, pr.width_m,
                                 companion, centre, angle)
        out = (routes[..., 0] < x0) | (routes[..., 0] > x1) | (routes[..., 1] < y0) | (routes[..., 1] > y1)
        if out.any():
            raise ValueError(f"scenario {scenario.name!r}: a crossing loop of half length "
                             f"{pr.half_length_m:g} m leaves the area (x {x0:g}..{x1:g}, y {y0:g}..{y1:g})")
        return routes
    if scenario.random_waypoints > 0:
        # Keep the route 1.5 m inside the area so the companion point stays inside the fence.
        return np.stack([_free_points(rng, (scenario.random_waypoints,), scenario, 1.5, 1.0, person_height)
                         for _ in range(drones)])
    check_drones(scenario, drones, shared_route)
    return np.repeat(np.array(scenario.waypoints, dtype=float)[None], drones, axis=0)


def _draw_experiment(
    scenario: Scenario, seed: int, n_dest: int, person_height: float, companion: CompanionParams,
    drones: int = 1, shared_route: bool = False,
) -> dict[str, np.ndarray]:
    """Everything random about one experiment, from its own generator (batch-independent).
    ``drones`` accompanied humans (their routes drawn first, human 0's first of all: one drone
    on a random-waypoint scenario draws exactly as before several existed). Each human starts at
    its route's first point with the second as its first goal (``first``), or, sharing one fixed
    route (several drones, ``shared_route``), spaced along it (:func:`shared_route_starts`)."""
    rng = np.random.default_rng(seed)
    N = scenario.pedestrians
    routes = _routes(rng, scenario, drones, seed, person_height, companion, shared_route)  # (H, W, 2)
    W = routes.shape[1]
    if drones > 1 and shared_route and scenario.pairs.layout != "crossing" and scenario.random_waypoints == 0:
        start, first = shared_route_starts(routes[0], drones)
    else:
        start, first = routes[:, 0], np.full(drones, 1 if W > 1 else 0, dtype=np.intp)
    nxt = routes[np.arange(drones), first]
    heading = np.array([math.atan2(b[1] - a[1], b[0] - a[0]) if routes.shape[1] > 1 else 0.0
                        for a, b in zip(start, nxt, strict=True)])
    # the drones start on their posts
    drone_xy = np.stack([companion_point(a, np.float64(th), companion)[:2] for a, th in zip(start, heading,
                                                                                           strict=True)])
    # Pedestrians: off obstacles, apart from each other, clear of the humans and the drones.
    keep_out = [*start, *drone_xy]
    if scenario.drone_start is not None:
        keep_out.append(np.array(scenario.drone_start[:2]))
    keep_out = np.array(keep_out)
    ped = _place_apart(rng, N, scenario, keep_out, person_height)
    dest = _free_points(rng, (N, n_dest), scenario, 0.3, 0.5, person_height)
    speed = np.clip(rng.normal(scenario.pedestrian_speed_mps, scenario.pedestrian_speed_sd_mps, N), 0.3, 1.8)
    return {
        "route": routes,
        "start": start,
        "first": first,
        "heading": heading,
        "drone_xy": drone_xy,
        "ped": ped,
        "dest": dest,
        "speed": speed,
        "layout": crossing_kind(scenario, drones, seed),
    }


# -- the world ----------------------------------------------------------------------------------


class World:
    """E experiments of one scenario (module docstring for the layout and the two drone modes).

    Parameters: ``scenario`` a :class:`Scenario` or the name/path of one; ``experiments`` E;
    ``seeds`` one per experiment (default ``scenario.seed + arange(E)``); ``dt_s`` the step [s]
    (the controller runs at it in internal mode); ``method`` ``asfm_pred`` | ``asfm`` | ``apf``;
    ``controller_params`` (default :class:`ControllerParams`; its ``dt_s`` and geofence are set
    from this world); ``apf_params`` (:class:`asfm.sim.apf.ApfParams`); ``predictor`` (default
    :func:`default_predictor`); ``crowd_params`` (default: the scenario's
    ``pedestrians.drone_reaction``, :meth:`CrowdParams.for_reaction`; given, it wins);
    ``vehicle`` the internal vehicle's velocity response (default the ArduCopter preset the
    simulated vehicle flies); ``destinations`` pre-drawn destinations per pedestrian (cycled).

    Several drones: ``drones`` H accompanied humans, crowd agents 0 … H−1, each on its own
    route (the scenario's ``pairs``: :class:`~asfm.sim.scenario.Pairs`; with ``shared_route`` a
    scenario's one fixed looped route, which the H humans walk spaced evenly along it, and its
    ``drone.start`` ignored: every drone starts on its post), and a drone
    for each of ``fly`` (default all H; a subset leaves the others' humans walking their routes
    alone: the paired reference of a drone without the others). Every drone is flown by the
    same controller step, batched over R = E·F rows (F = len(fly); row e·F + k is drone
    ``fly[k]`` of experiment e), each seeing the other flying drones as the scene's ``drones_*``
    (true positions and velocities, their previous tick's commands as ``drones_setpoint``, all
    sharing, ranks = their indices) and every other person (the other humans included) as
    people. Each human reacts to its own drone with ``CrowdParams.human_drone`` and to the
    others as the pedestrians do. ``drones=1`` is the single-drone world, to the bit. External
    drones (``drone="external"``): the same rows, each step given the F drones' true states.
    """

    def __init__(
        self,
        scenario: Scenario | str,
        experiments: int = 1,
        drone: str = "internal",
        *,
        seeds: Sequence[int] | None = None,
        dt_s: float = 0.05,
        method: str = "asfm_pred",
        controller_params: ControllerParams | None = None,
        apf_params=None,
        predictor=None,
        crowd_params: CrowdParams | None = None,
        vehicle: VehicleResponse = ARDUCOPTER_RESPONSE,
        destinations: int = 32,
        arrive_radius_m: float = 0.5,
        drones: int = 1,
        fly: Sequence[int] | None = None,
        shared_route: bool = False,
    ) -> None:
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario)
        if drone not in ("internal", "external"):
            raise ValueError(f"drone must be 'internal' or 'external', got {drone!r}")
        if experiments < 1:
            raise ValueError(f"experiments must be >= 1, got {experiments}")
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        H = int(drones)
        check_drones(scenario, H, shared_route)
        fly = tuple(range(H)) if fly is None else tuple(sorted({int(k) for k in fly}))
        if not fly or fly[0] < 0 or fly[-1] >= H:
            raise ValueError(f"fly must name some of the drones 0..{H - 1}, got {fly}")
        if H > 1 and scenario.drone_start is not None and not shared_route:
            raise ValueError("several drones start on their posts: the scenario's drone.start is for one")
        self.scenario = scenario
        self.E = E = int(experiments)
        self.H, self.fly, self.F = H, fly, len(fly)
        self.drone_mode = drone
        self.dt_s = float(dt_s)
        self.seeds = np.asarray(
            list(seeds) if seeds is not None else scenario.seed + np.arange(E), dtype=np.int64
        )
        if self.seeds.shape != (E,):
            raise ValueError(f"need one seed per experiment ({E}), got {self.seeds.shape[0]}")
        self.crowd_params = crowd_params or CrowdParams.for_reaction(scenario.drone_reaction)
        self.arrive_radius_m = arrive_radius_m
        self.vehicle = vehicle
        self.method = method
        base = controller_params or ControllerParams()
        lo, hi = scenario.fence
        base = dataclasses.replace(
            base, dt_s=self.dt_s, guards=dataclasses.replace(base.guards, fence_min=lo, fence_max=hi)
        )
        self.params = method_params(method, base)
        self.predictor = predictor if predictor is not None else default_predictor()
        # The controller only needs a forecast when it is weighted (α > 0) or for the APF's goal.
        self._ctrl_predictor = self.predictor
        if method == "asfm" or (method == "asfm_pred" and self.params.alpha == 0.0):
            self._ctrl_predictor = HoldPredictor(dt_s=self.predictor.dt_s)
        self._apf_params = apf_params
        if method == "apf" and apf_params is None:
            from .apf import ApfParams

            self._apf_params = ApfParams()

        cp = self.params.companion
        h = self.crowd_params.person_height_m
        draws = [
            _draw_experiment(scenario, int(s), destinations, h, cp, H, shared_route)
            for s in self.seeds
        ]
        self.layout = [d["layout"] for d in draws]  # per experiment (crossing_kind)
        N = scenario.pedestrians
        self.N = N
        self.route = np.stack([d["route"] for d in draws])  # (E, H, W, 2)
        self.route_idx = np.stack([d["first"] for d in draws]).astype(np.intp)  # (E, H)
        self.dest = np.stack([d["dest"] for d in draws]).reshape(E, N, destinations, 2)
        self.dest_idx = np.zeros((E, N), dtype=np.intp)

        A = N + H
        pos = np.zeros((E, A, 3))
        pos[:, :H, :2] = np.stack([d["start"] for d in draws])
        pos[:, H:, :2] = np.stack([d["ped"] for d in draws]).reshape(E, N, 2)
        goal = np.zeros((E, A, 3))
        goal[:, :H, :2] = np.take_along_axis(self.route, self.route_idx[:, :, None, None], axis=2)[:, :, 0]
        goal[:, H:, :2] = self.dest[:, :, 0]
        v0 = np.empty((E, A))
        v0[:, :H] = scenario.human_speed_mps
        v0[:, H:] = np.stack([d["speed"] for d in draws]).reshape(E, N)
        to_goal = goal - pos
        dist = np.linalg.norm(to_goal, axis=-1)
        vel = (
            to_goal / np.where(dist > 1e-9, dist, 1.0)[..., None] * np.where(dist > 1e-9, v0, 0.0)[..., None]
        )
        # one drone beside agent 0: the crowd's own drone term; else the drones of every human
        self._simple = fly == (0,)
        # drone k of the flying ones accompanies agent fly[k], who reacts to it as its own human
        self._owners = np.asarray(fly, dtype=np.int64)
        self.crowd = Crowd(pos, vel, goal, v0, np.ones((E, A), dtype=bool), self.crowd_params, humans=H)
        self.leg_deadline_s = 2.0 * dist / np.maximum(v0, 0.1) + 5.0

        self.cylinders = np.broadcast_to(scenario.cylinder_array(), (E, len(scenario.cylinders), 4)).copy()
        self.cylinders_mask = np.ones(self.cylinders.shape[:2], dtype=bool)
        self.boxes = np.broadcast_to(scenario.box_array(), (E, len(scenario.boxes), 6)).copy()
        self.boxes_mask = np.ones(self.boxes.shape[:2], dtype=bool)

        F = self.F
        self.R = R = E * F
        fl = np.asarray(fly, dtype=np.intp)
        # people seen from each drone row: every agent but its own human (its human first, later)
        self._others_idx = np.array([[a for a in range(A) if a != k] for k in fly], dtype=np.intp)
        self._peers = np.array([[j for j in range(F) if j != k] for k in range(F)],
                               dtype=np.intp).reshape(F, F - 1)
        self._rank = np.tile(fl.astype(float), E)
        self._peer_rank = np.tile(fl[self._peers].astype(float), (E, 1))
        if F > 1:
            self._rows_cyl = np.repeat(self.cylinders, F, axis=0)
            self._rows_cyl_mask = np.repeat(self.cylinders_mask, F, axis=0)
            self._rows_box = np.repeat(self.boxes, F, axis=0)
            self._rows_box_mask = np.repeat(self.boxes_mask, F, axis=0)
        else:
            self._rows_cyl, self._rows_cyl_mask = self.cylinders, self.cylinders_mask
            self._rows_box, self._rows_box_mask = self.boxes, self.boxes_mask

        self._heading = np.concatenate([d["heading"][fl] for d in draws]).astype(float)  # (R,) external only
        if scenario.drone_start is not None and H == 1:
            self.drone_pos = np.tile(np.asarray(scenario.drone_start, dtype=float), (E, 1))
        else:
            self.drone_pos = np.zeros((R, 3))
            self.drone_pos[:, :2] = np.stack([d["drone_xy"][fl] for d in draws]).reshape(R, 2)
            self.drone_pos[:, 2] = cp.height_m
        self.drone_vel = np.zeros((R, 3))
        self._sent = np.zeros((R, 3))  # every drone's last command (what its telemetry tells the others)
        # … and whether it is not taking its half of a pair's correction (its telemetry's guards):
        # the person floor held it, or it braked for no drone (``drones.takes_its_half``, the
        # tracker's rule too); the others then take the whole of it
        self._not_sharing = np.ones(R, dtype=bool)
        self._vehicle = ResponseModel.at_rest_with(self.drone_vel, vehicle, self.dt_s)
        self.t = 0.0
        self.steps = 0

        # Ring buffer of the human's floor track, one sample per step, pre-filled backwards. Each
        # sample is written twice (at k and k + R), so the last R samples, oldest first, are always
        # the contiguous view [k + 1, k + R + 1) after a write at k: no reordering copy per tick.
        p = self.predictor
        n_ring = int(math.ceil(history_span_s(p.dt_s, p.n_history) / self.dt_s)) + 3
        back = -np.arange(n_ring - 1, -1, -1, dtype=float) * self.dt_s
        xy = self.human_pos[:, None, :2] + self.human_vel[:, None, :2] * back[None, :, None]
        self._ring_t = np.concatenate([back, back])
        self._ring_xy = np.concatenate([xy, xy], axis=1)
        self._ring_k = n_ring - 1  # index of the newest sample
        self._ring_n = n_ring

        self.last_output = None
        self.ctrl_state = None
        if drone == "internal":
            self.ctrl_state = ctl.ControllerState.initial(self.scene(), self.params)

    # -- views --------------------------------------------------------------------------------
    # Rows: one per flying drone (R = E·F; F = 1: one per experiment). The human of a row is its
    # drone's; "others" are every other person of its experiment (other humans, then pedestrians).
    @property
    def human_pos(self) -> np.ndarray:
        """(R, 3) each drone's accompanied human."""
        if self.F == 1:
            return self.crowd.pos[:, self.fly[0]]
        return self.crowd.pos[:, self.fly].reshape(self.R, 3)

    @property
    def human_vel(self) -> np.ndarray:
        if self.F == 1:
            return self.crowd.vel[:, self.fly[0]]
        return self.crowd.vel[:, self.fly].reshape(self.R, 3)

    @property
    def ped_pos(self) -> np.ndarray:
        """(E, N, 3) the pedestrians (crowd agents H …)."""
        return self.crowd.pos[:, self.H:]

    @property
    def ped_vel(self) -> np.ndarray:
        return self.crowd.vel[:, self.H:]

    @property
    def ped_mask(self) -> np.ndarray:
        return self.crowd.mask[:, self.H:]

    def _rows_of_others(self, a: np.ndarray) -> np.ndarray:
        if self._simple and self.H == 1:
            return a[:, 1:]
        out = a[:, self._others_idx]  # (E, F, A − 1, ...)
        return out.reshape((self.R,) + out.shape[2:])

    @property
    def others_pos(self) -> np.ndarray:
        """(R, A − 1, 3) every person but the row's human (one drone: the pedestrians)."""
        return self._rows_of_others(self.crowd.pos)

    @property
    def others_vel(self) -> np.ndarray:
        return self._rows_of_others(self.crowd.vel)

    @property
    def others_mask(self) -> np.ndarray:
        return self._rows_of_others(self.crowd.mask)

    @property
    def drones_pos(self) -> np.ndarray:
        """(E, F, 3) the flying drones of every experiment."""
        return self.drone_pos.reshape(self.E, self.F, 3)

    @property
    def drones_vel(self) -> np.ndarray:
        return self.drone_vel.reshape(self.E, self.F, 3)

    @property
    def human_heading(self) -> np.ndarray:
        """(R,) θ_h [rad] of the companion point: with an internal drone the controller's held
        heading (``ControllerState.heading``, the one its last step flew to), else the same rule
        (:func:`~asfm.daemon.model.companion.update_heading`, deadband and rate limit of
        ``params.companion``) applied to the human's velocity every step."""
        return self._heading if self.ctrl_state is None else self.ctrl_state.heading

    def human_history(self) -> np.ndarray:
        """(R, H, 2) the human's floor positions at t − (H−1−k)·dt_p, k = 0..H−1 (oldest first),
        H = predictor.n_history, dt_p = predictor.dt_s: the tracker's resampler
        (:func:`asfm.daemon.model.scene.resample_history`) on the ring of past steps."""
        p = self.predictor
        a, b = self._ring_k + 1, self._ring_k + 1 + self._ring_n
        return resample_history(self._ring_t[a:b], self._ring_xy[:, a:b], p.dt_s, max(int(p.n_history), 2))

    def _peer_rows(self, a: np.ndarray) -> np.ndarray:
        """(R, F − 1, 3) of the row-indexed ``a`` (R, 3): the other flying drones of each row."""
        out = a.reshape(self.E, self.F, 3)[:, self._peers]
        return out.reshape(self.R, self.F - 1, 3)

    def scene(self) -> ctl.Scene:
        """The controller's view of every drone now (batched over the rows), assembled as the live
        tracker assembles it (:func:`asfm.daemon.model.scene.build_scene`)."""
        drones = {}
        if self.F > 1:
            drones = dict(drones_pos=self._peer_rows(self.drone_pos),
                          drones_vel=self._peer_rows(self.drone_vel),
                          drones_setpoint=self._peer_rows(self._sent), drones_rank=self._peer_rank,
                          drones_sharing=~self._not_sharing.reshape(self.E, self.F)[:, self._peers].reshape(
                              self.R, self.F - 1),
                          own_rank=self._rank)
        return build_scene(
            drone_pos=self.drone_pos,
            drone_vel=self.drone_vel,
            human_pos=self.human_pos,
            human_vel=self.human_vel,
            human_history=self.human_history(),
            people_pos=self.others_pos,
            people_vel=self.others_vel,  # as the live tracker gives the daemon
            people_mask=self.others_mask,
            cylinders=self._rows_cyl,
            cylinders_mask=self._rows_cyl_mask,
            boxes=self._rows_box,
            boxes_mask=self._rows_box_mask,
            **drones,
        )

    # -- stepping -----------------------------------------------------------------------------
    def _control(self) -> ctl.StepOutput:
        scene = self.scene()
        if self.method == "apf":
            from . import apf

            out, self.ctrl_state = apf.step(
                scene, self.ctrl_state, self.params, self._apf_params, self._ctrl_predictor
            )
        else:
            out, self.ctrl_state = ctl.step(scene, self.ctrl_state, self.params, self._ctrl_predictor)
        return out

    def step(
        self,
        dt: float | None = None,
        drone_pos: np.ndarray | None = None,
        drone_vel: np.ndarray | None = None,
    ):
        """Advance every experiment by ``dt`` s (default ``dt_s``; not below it, the history ring
        is sized for it). Internal drone: runs the controller step first and returns its
        :class:`~asfm.daemon.controller.StepOutput` (one row per drone). External drone:
        ``drone_pos`` [m] is required (``drone_vel`` [m/s] defaults to zero), (E, 3) or (3,) with
        one flying drone, else (R, 3) or (E, F, 3) (row e·F + k: drone ``fly[k]`` of experiment
        e); the crowd feels every one. The return value is None."""
        dt = self.dt_s if dt is None else float(dt)
        if not dt >= self.dt_s * (1 - 1e-9):
            raise ValueError(f"dt must be >= the world's dt_s ({self.dt_s} s), got {dt}")
        out = None
        if self.drone_mode == "external":
            if drone_pos is None:
                raise ValueError("drone='external': step() needs drone_pos (the vehicle's true position)")
            self.drone_pos = self._external_rows(drone_pos, "drone_pos")
            self.drone_vel = (
                np.zeros((self.R, 3)) if drone_vel is None else self._external_rows(drone_vel, "drone_vel")
            )
        else:
            if drone_pos is not None or drone_vel is not None:
                raise ValueError("drone='internal': the world flies the drone; do not pass drone_pos/vel")
            if abs(dt - self.params.dt_s) > 1e-12:
                raise ValueError(f"drone='internal' steps at the controller's dt ({self.params.dt_s} s)")
            out = self._control()
            self.last_output = out

        env = dict(cylinders=self.cylinders, cylinders_mask=self.cylinders_mask, boxes=self.boxes,
                   boxes_mask=self.boxes_mask)
        if self._simple:
            self.crowd.step(dt, drone_pos=self.drone_pos, **env)
        else:
            self.crowd.step(dt, drone_pos=self.drones_pos, drone_owner=self._owners, **env)
        self.t += dt
        self.steps += 1
        self._update_goals()

        if out is not None:
            # the vehicle gets the feed-forward the daemon's driver sends with the command
            m = model_step(self._vehicle, out.velocity, dt, self.vehicle, self.ctrl_state.accel_ff)
            self.drone_pos = self.drone_pos + m.vel * dt
            below = self.drone_pos[:, 2] < 0.0
            self.drone_pos[:, 2] = np.maximum(self.drone_pos[:, 2], 0.0)
            m.vel[:, 2] = np.where(below, np.maximum(m.vel[:, 2], 0.0), m.vel[:, 2])
            self._vehicle = m
            self.drone_vel = m.vel.copy()
            self._sent = out.velocity  # the others learn it from this drone's telemetry, a tick late
            if self.F > 1:
                braking = np.asarray(out.drone_limited, dtype=bool) | np.asarray(out.drone_escape, dtype=bool)
                held = np.asarray(out.floor_active, dtype=bool)
                self._not_sharing = ~takes_its_half(held, braking).reshape(self._not_sharing.shape)

        if self.ctrl_state is None:
            cp = self.params.companion
            self._heading = update_heading(
                self.human_vel[:, :2], self._heading, cp.heading_deadband_mps, cp.heading_rate_max_radps * dt
            )
        k, R = (self._ring_k + 1) % self._ring_n, self._ring_n
        self._ring_t[k] = self._ring_t[k + R] = self.t
        self._ring_xy[:, k] = self._ring_xy[:, k + R] = self.human_pos[:, :2]
        self._ring_k = k
        return out

    def _external_rows(self, a, what: str) -> np.ndarray:
        """(R, 3) from an external drone state: one flying drone broadcasts as before, several
        must give every row."""
        a = np.asarray(a, dtype=float)
        if self.F == 1:
            return np.broadcast_to(a, (self.E, 3)).copy()
        if a.shape == (self.E, self.F, 3):
            a = a.reshape(self.R, 3)
        if a.shape != (self.R, 3):
            raise ValueError(f"{what}: {self.F} drones fly: expected ({self.R}, 3) or "
                             f"({self.E}, {self.F}, 3), got {a.shape}")
        return a.copy()

    def _update_goals(self) -> None:
        """Next goal for every agent that arrived (within ``arrive_radius_m``) or overran its
        leg deadline (2 × straight-line time + 5 s: a walker stuck behind an obstacle moves on)."""
        c, t, H = self.crowd, self.t, self.H
        gx = c.goal[..., 0] - c.pos[..., 0]
        gy = c.goal[..., 1] - c.pos[..., 1]
        due = (gx * gx + gy * gy < self.arrive_radius_m**2) | (t > self.leg_deadline_s)
        e_i, a_i = np.nonzero(due)
        if e_i.size == 0:
            return
        human = a_i < H
        if human.any():  # next waypoint, cycled if the route loops, else held at the last one
            eh, ah = e_i[human], a_i[human]
            W = self.route.shape[2]
            nxt = self.route_idx[eh, ah] + 1
            self.route_idx[eh, ah] = nxt % W if self.scenario.loop else np.minimum(nxt, W - 1)
            c.goal[eh, ah, :2] = self.route[eh, ah, self.route_idx[eh, ah]]
        ep, ap = e_i[~human], a_i[~human] - H
        if ep.size:  # next pre-drawn destination
            self.dest_idx[ep, ap] = (self.dest_idx[ep, ap] + 1) % self.dest.shape[2]
            c.goal[ep, ap + H, :2] = self.dest[ep, ap, self.dest_idx[ep, ap]]
        leg = np.hypot(c.goal[e_i, a_i, 0] - c.pos[e_i, a_i, 0], c.goal[e_i, a_i, 1] - c.pos[e_i, a_i, 1])
        # at the speed the crowd lets them walk now (slower in a dense crowd), not their free v0
        self.leg_deadline_s[e_i, a_i] = t + 2.0 * leg / np.maximum(c.desired_speed()[e_i, a_i], 0.1) + 5.0

    def companion_point(self) -> np.ndarray:
        """(R, 3) where each drone should be now (from the true human state)."""
        return companion_point(self.human_pos[:, :2], self.human_heading, self.params.companion)
