"""The body map: which mocap rigid bodies are published, under which name, as which kind.

A TOML file (commented example: ``deploy/bodies.example.toml``)::

    [bodies.Helmet]            # the rigid body's name in the mocap software
    kind = "human"             # human | pedestrian | drone | obstacle
    name = "human"             # published name (default: the rigid body's name)

    [bodies."Ped*"]            # shell-style patterns match several bodies (names kept)
    kind = "pedestrian"

    [bodies.Pillar1]
    kind = "obstacle"
    shape = { type = "cylinder", radius_m = 0.3, height_m = 3.0 }   # or type = "box", size_m = [x, y, z]

Exact names win over patterns; patterns are tried in file order. A body that matches
nothing is ignored, with one warning per name (:meth:`BodyMap.lookup`).
"""

from __future__ import annotations

import fnmatch
import logging
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import get_args

import msgspec

from asfm.schemas import Box, Cylinder
from asfm.schemas.messages import BodyKind

log = logging.getLogger("asfm.mocap")

KINDS: tuple[str, ...] = get_args(BodyKind)


class BodyMapError(ValueError):
    """A body map that cannot be used (the message names the file and the entry)."""


@dataclass(frozen=True)
class BodySpec:
    name: str  # published name
    kind: str
    shape: Cylinder | Box | None = None


@dataclass
class BodyMap:
    exact: dict[str, BodySpec] = field(default_factory=dict)
    patterns: list[tuple[str, BodySpec]] = field(default_factory=list)
    _warned: set[str] = field(default_factory=set)
    _cache: dict[str, BodySpec | None] = field(default_factory=dict)

    def lookup(self, mocap_name: str) -> BodySpec | None:
        """The spec for a rigid body, or None (warned once per name) when the map does not list it."""
        try:
            return self._cache[mocap_name]
        except KeyError:
            pass
        spec = self.exact.get(mocap_name)
        if spec is None:
            for pat, s in self.patterns:
                if fnmatch.fnmatchcase(mocap_name, pat):
                    spec = BodySpec(mocap_name, s.kind, s.shape)
                    break
        if spec is None and mocap_name not in self._warned:
            self._warned.add(mocap_name)
            log.warning("rigid body %r is not in the body map: ignored", mocap_name)
        self._cache[mocap_name] = spec
        return spec

    @property
    def unknown(self) -> set[str]:
        return set(self._warned)


def _spec(key: str, entry: object, where: str) -> BodySpec:
    if not isinstance(entry, dict):
        raise BodyMapError(f"{where}: bodies.{key} must be a table")
    extra = set(entry) - {"kind", "name", "shape"}
    if extra:
        raise BodyMapError(f"{where}: bodies.{key}: unknown key(s) {', '.join(sorted(extra))}")
    kind = entry.get("kind")
    if kind not in KINDS:
        raise BodyMapError(f"{where}: bodies.{key}.kind must be one of {', '.join(KINDS)}, not {kind!r}")
    is_pattern = any(c in key for c in "*?[")
    name = entry.get("name", key)
    if is_pattern and "name" in entry:
        raise BodyMapError(f"{where}: bodies.{key}: a pattern keeps the bodies' names (no 'name')")
    if not isinstance(name, str) or not 1 <= len(name) <= 64:
        raise BodyMapError(f"{where}: bodies.{key}.name must be a string of 1 to 64 characters")
    shape = None
    if "shape" in entry:
        if kind != "obstacle":
            raise BodyMapError(f"{where}: bodies.{key}.shape is only for kind = \"obstacle\"")
        try:
            shape = msgspec.convert(entry["shape"], Cylinder | Box)
        except msgspec.ValidationError as exc:
            raise BodyMapError(f"{where}: bodies.{key}.shape: {exc}") from None
    return BodySpec(name, kind, shape)


def parse_body_map(data: dict, where: str = "body map") -> BodyMap:
    extra = set(data) - {"bodies"}
    if extra:
        raise BodyMapError(f"{where}: unknown top-level key(s) {', '.join(sorted(extra))} "
                           f"(expected [bodies.*])")
    bodies = data.get("bodies", {})
    if not isinstance(bodies, dict) or not bodies:
        raise BodyMapError(f"{where}: no [bodies.NAME] tables")
    bm = BodyMap()
    published: dict[str, str] = {}
    for key, entry in bodies.items():
        spec = _spec(key, entry, where)
        if any(c in key for c in "*?["):
            bm.patterns.append((key, spec))
        else:
            if spec.name in published:
                raise BodyMapError(f"{where}: bodies.{key} and bodies.{published[spec.name]} are both "
                                   f"published as {spec.name!r}")
            published[spec.name] = key
            bm.exact[key] = spec
    return bm


def load_body_map(path: str | Path) -> BodyMap:
    """Read and check a body map file; :class:`BodyMapError` names what is wrong."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except OSError as exc:
        raise BodyMapError(f"body map {p}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise BodyMapError(f"body map {p}: {exc}") from None
    return parse_body_map(data, str(p))
