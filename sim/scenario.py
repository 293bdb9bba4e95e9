"""Scenarios of the simulated world: small TOML files, loaded into a frozen :class:`Scenario`.

A scenario names the walking area, the static obstacles, the accompanied human's route, the
crowd size, the seed and the drone's start. ENU metres, seconds. Example (every table but
``area`` is optional)::

    name = "plaza"
    seed = 7
    duration_s = 60.0           # default length of a run (demo, sweep)

    [area]                      # where people walk and draw destinations
    x = [-10.0, 10.0]
    y = [-8.0, 8.0]

    [fence]                     # the drone's geofence box; default: area grown by 1 m, z 0.3..4 m
    min = [-11.0, -9.0, 0.3]
    max = [11.0, 9.0, 4.0]

    [[obstacles.cylinders]]     # standing on the floor
    x = 0.0
    y = 0.0
    radius = 0.6
    height = 3.0

    [[obstacles.boxes]]         # axis-aligned
    min = [5.0, 5.0, 0.0]
    max = [7.0, 6.0, 2.5]

    [human]
    waypoints = [[-6.0, -4.0], [6.0, -4.0], [6.0, 4.0], [-6.0, 4.0]]
    loop = true                 # start again at the first waypoint after the last
    random_waypoints = 0        # > 0: ignore ``waypoints``, draw this many from the seed
    speed_mps = 1.1

    [pedestrians]
    count = 6
    speed_mps = 1.2             # mean desired speed, drawn per pedestrian
    speed_sd_mps = 0.15

    [drone]
    start = [-6.0, -2.8, 0.0]   # on the floor beside the human's start

Shipped scenarios (``sim/scenarios/*.toml``) load by name: ``load_scenario("plaza")``.
Unknown keys, wrong types and impossible values raise :class:`ScenarioError` naming the key.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


class ScenarioError(ValueError):
    """A scenario file or value is wrong; the message names the offending key."""


@dataclass(frozen=True)
class Cylinder:
    """Vertical cylinder on the floor: centre (x, y), radius and height [m]."""

    x: float
    y: float
    radius: float
    height: float


@dataclass(frozen=True)
class Box:
    """Axis-aligned box: min and max corners (x, y, z) [m]."""

    min: tuple[float, float, float]
    max: tuple[float, float, float]


@dataclass(frozen=True)
class Scenario:
    """One simulated scene. See the module docstring for the TOML layout and units."""

    name: str = "unnamed"
    seed: int = 0
    duration_s: float = 60.0
    x_bounds: tuple[float, float] = (-10.0, 10.0)
    y_bounds: tuple[float, float] = (-10.0, 10.0)
    fence_min: tuple[float, float, float] | None = None
    fence_max: tuple[float, float, float] | None = None
    cylinders: tuple[Cylinder, ...] = ()
    boxes: tuple[Box, ...] = ()
    waypoints: tuple[tuple[float, float], ...] = ()
    loop: bool = True
    random_waypoints: int = 0
    human_speed_mps: float = 1.1
    pedestrians: int = 0
    pedestrian_speed_mps: float = 1.2
    pedestrian_speed_sd_mps: float = 0.15
    drone_start: tuple[float, float, float] | None = None
    source: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        _validate(self)

    # -- derived -------------------------------------------------------------------------
    @property
    def area_m2(self) -> float:
        """Walking area [m²] (the bounds' rectangle; obstacles not subtracted)."""
        return (self.x_bounds[1] - self.x_bounds[0]) * (self.y_bounds[1] - self.y_bounds[0])

    @property
    def density(self) -> float:
        """Pedestrians per m² of walking area."""
        return self.pedestrians / self.area_m2

    @property
    def fence(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """The drone's geofence (min, max) corners; default the area grown by 1 m, z 0.3..4 m."""
        lo = self.fence_min or (self.x_bounds[0] - 1.0, self.y_bounds[0] - 1.0, 0.3)
        hi = self.fence_max or (self.x_bounds[1] + 1.0, self.y_bounds[1] + 1.0, 4.0)
        return tuple(map(float, lo)), tuple(map(float, hi))

    def with_density(self, density: float) -> Scenario:
        """The same scene with round(density · area) pedestrians."""
        if not (density >= 0 and math.isfinite(density)):
            raise ScenarioError(f"density must be a finite number >= 0, got {density!r}")
        return dataclasses.replace(self, pedestrians=int(round(density * self.area_m2)))

    def replace(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, **changes)

    def cylinder_array(self) -> np.ndarray:
        """(C, 4) rows [x, y, radius, height] (the controller's Scene layout)."""
        return np.array([[c.x, c.y, c.radius, c.height] for c in self.cylinders], dtype=float).reshape(-1, 4)

    def box_array(self) -> np.ndarray:
        """(K, 6) rows [x_min, y_min, z_min, x_max, y_max, z_max]."""
        return np.array([[*b.min, *b.max] for b in self.boxes], dtype=float).reshape(-1, 6)


def _validate(s: Scenario) -> None:
    def bounds(name: str, b: tuple[float, float]) -> None:
        if len(b) != 2 or not all(math.isfinite(v) for v in b) or not b[0] < b[1]:
            raise ScenarioError(f"{name} must be [low, high] with low < high, got {list(b)}")

    bounds("area.x", s.x_bounds)
    bounds("area.y", s.y_bounds)
    if s.fence_min is not None or s.fence_max is not None:
        lo, hi = s.fence
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ScenarioError(f"fence.min must be below fence.max on every axis, got {lo} / {hi}")
    for i, c in enumerate(s.cylinders):
        if not (c.radius > 0 and c.height > 0):
            raise ScenarioError(f"obstacles.cylinders[{i}]: radius and height must be > 0")
    for i, b in enumerate(s.boxes):
        if not all(a < h for a, h in zip(b.min, b.max, strict=True)):
            raise ScenarioError(f"obstacles.boxes[{i}]: min must be below max on every axis")
    if s.random_waypoints < 0:
        raise ScenarioError("human.random_waypoints must be >= 0")
    if s.random_waypoints == 0 and not s.waypoints:
        raise ScenarioError(
            "human.waypoints is empty and human.random_waypoints is 0: the human has no route"
        )
    for i, (x, y) in enumerate(s.waypoints):
        if not (s.x_bounds[0] <= x <= s.x_bounds[1] and s.y_bounds[0] <= y <= s.y_bounds[1]):
            raise ScenarioError(f"human.waypoints[{i}] = [{x}, {y}] lies outside the area")
    for key, v in (("human.speed_mps", s.human_speed_mps), ("pedestrians.speed_mps", s.pedestrian_speed_mps)):
        if not (0 < v <= 3.0):
            raise ScenarioError(f"{key} must be in (0, 3] m/s, got {v}")
    if s.pedestrian_speed_sd_mps < 0:
        raise ScenarioError("pedestrians.speed_sd_mps must be >= 0")
    if s.pedestrians < 0:
        raise ScenarioError("pedestrians.count must be >= 0")
    if s.duration_s <= 0:
        raise ScenarioError("duration_s must be > 0")
    if s.drone_start is not None and len(s.drone_start) != 3:
        raise ScenarioError("drone.start must be [x, y, z]")


# -- TOML ---------------------------------------------------------------------------------

_TOP = {"name", "seed", "duration_s", "area", "fence", "obstacles", "human", "pedestrians", "drone"}
_TABLES = {
    "area": {"x", "y"},
    "fence": {"min", "max"},
    "obstacles": {"cylinders", "boxes"},
    "human": {"waypoints", "loop", "random_waypoints", "speed_mps"},
    "pedestrians": {"count", "speed_mps", "speed_sd_mps"},
    "drone": {"start"},
}


def _num(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ScenarioError(f"{where} must be a finite number, got {v!r}")
    return float(v)


def _int(where: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ScenarioError(f"{where} must be an integer, got {v!r}")
    return v


def _vec(where: str, v: Any, n: int) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise ScenarioError(f"{where} must be a list of {n} numbers, got {v!r}")
    return tuple(_num(f"{where}[{i}]", x) for i, x in enumerate(v))


def _table(where: str, v: Any, allowed: set[str]) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ScenarioError(f"{where} must be a table, got {v!r}")
    for k in v:
        if k not in allowed:
            raise ScenarioError(f"unknown key '{where}.{k}' (allowed: {', '.join(sorted(allowed))})")
    return v


def scenario_from_dict(data: dict[str, Any], *, source: str = "") -> Scenario:
    """Build a :class:`Scenario` from parsed TOML; every key is checked."""
    for k in data:
        if k not in _TOP:
            raise ScenarioError(f"unknown key '{k}' (allowed: {', '.join(sorted(_TOP))})")
    kw: dict[str, Any] = {"source": source}
    if "name" in data:
        if not isinstance(data["name"], str):
            raise ScenarioError("name must be a string")
        kw["name"] = data["name"]
    if "seed" in data:
        kw["seed"] = _int("seed", data["seed"])
    if "duration_s" in data:
        kw["duration_s"] = _num("duration_s", data["duration_s"])
    if "area" not in data:
        raise ScenarioError("missing table 'area' (x = [low, high], y = [low, high])")
    area = _table("area", data["area"], _TABLES["area"])
    for ax in ("x", "y"):
        if ax not in area:
            raise ScenarioError(f"missing key 'area.{ax}'")
        kw[f"{ax}_bounds"] = _vec(f"area.{ax}", area[ax], 2)
    if "fence" in data:
        fence = _table("fence", data["fence"], _TABLES["fence"])
        for k in ("min", "max"):
            if k not in fence:
                raise ScenarioError(f"missing key 'fence.{k}'")
            kw[f"fence_{k}"] = _vec(f"fence.{k}", fence[k], 3)
    if "obstacles" in data:
        obs = _table("obstacles", data["obstacles"], _TABLES["obstacles"])
        cyl, box = [], []
        for i, c in enumerate(obs.get("cylinders", [])):
            w = f"obstacles.cylinders[{i}]"
            c = _table(w, c, {"x", "y", "radius", "height"})
            for k in ("x", "y", "radius", "height"):
                if k not in c:
                    raise ScenarioError(f"missing key '{w}.{k}'")
            cyl.append(Cylinder(*(_num(f"{w}.{k}", c[k]) for k in ("x", "y", "radius", "height"))))
        for i, b in enumerate(obs.get("boxes", [])):
            w = f"obstacles.boxes[{i}]"
            b = _table(w, b, {"min", "max"})
            for k in ("min", "max"):
                if k not in b:
                    raise ScenarioError(f"missing key '{w}.{k}'")
            box.append(Box(_vec(f"{w}.min", b["min"], 3), _vec(f"{w}.max", b["max"], 3)))
        kw["cylinders"], kw["boxes"] = tuple(cyl), tuple(box)
    if "human" in data:
        h = _table("human", data["human"], _TABLES["human"])
        if "waypoints" in h:
            if not isinstance(h["waypoints"], list):
                raise ScenarioError("human.waypoints must be a list of [x, y] pairs")
            kw["waypoints"] = tuple(_vec(f"human.waypoints[{i}]", p, 2) for i, p in enumerate(h["waypoints"]))
        if "loop" in h:
            if not isinstance(h["loop"], bool):
                raise ScenarioError("human.loop must be true or false")
            kw["loop"] = h["loop"]
        if "random_waypoints" in h:
            kw["random_waypoints"] = _int("human.random_waypoints", h["random_waypoints"])
        if "speed_mps" in h:
            kw["human_speed_mps"] = _num("human.speed_mps", h["speed_mps"])
    if "pedestrians" in data:
        p = _table("pedestrians", data["pedestrians"], _TABLES["pedestrians"])
        if "count" in p:
            kw["pedestrians"] = _int("pedestrians.count", p["count"])
        if "speed_mps" in p:
            kw["pedestrian_speed_mps"] = _num("pedestrians.speed_mps", p["speed_mps"])
        if "speed_sd_mps" in p:
            kw["pedestrian_speed_sd_mps"] = _num("pedestrians.speed_sd_mps", p["speed_sd_mps"])
    if "drone" in data:
        d = _table("drone", data["drone"], _TABLES["drone"])
        if "start" in d:
            kw["drone_start"] = _vec("drone.start", d["start"], 3)
    return Scenario(**kw)


def _scenario_dir():
    """The shipped scenarios' folder: package data of ``asfm.sim`` (importlib.resources), or the
    folder beside this file where the package is seen as a namespace (some editable installs)."""
    try:
        root = importlib.resources.files("asfm.sim") / "scenarios"
        if root.is_dir():
            return root
    except (NotADirectoryError, ModuleNotFoundError, TypeError):
        pass
    return Path(__file__).resolve().parent / "scenarios"


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``asfm/sim/scenarios``."""
    return sorted(p.name[:-5] for p in _scenario_dir().iterdir() if p.name.endswith(".toml"))


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Load a scenario from a TOML file, or by name from the shipped ones ("plaza", "crowd",
    "empty", "sweep"). Raises :class:`ScenarioError` for a missing file or a bad key."""
    p = Path(path_or_name)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError(f"scenario file not found: {p}")
        text, source = p.read_text(encoding="utf-8"), str(p)
    else:
        res = _scenario_dir() / f"{path_or_name}.toml"
        if not res.is_file():
            raise ScenarioError(
                f"unknown scenario {str(path_or_name)!r}: not a file and not one of "
                f"{', '.join(shipped_scenarios())}"
            )
        text, source = res.read_text(encoding="utf-8"), f"asfm.sim/scenarios/{path_or_name}.toml"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from exc
    try:
        return scenario_from_dict(data, source=source)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from exc


DEFAULT_DEMO_SCENARIO = "plaza"
