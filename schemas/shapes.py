"""Obstacle geometry: one shape convention, and the one conversion between its two forms.

The geometry (ENU, metres) is the model's, the layout the controller's ``Scene`` and the
simulated world's arrays use, and the names a scenario's ``[[obstacles.*]]`` tables use:

- cylinder row ``[x, y, radius, height]`` (:data:`CYLINDER_COLUMNS`): a vertical cylinder with its
  axis through (x, y), standing on the floor, z from 0 to ``height``;
- box row ``[x_min, y_min, z_min, x_max, y_max, z_max]`` (:data:`BOX_COLUMNS`): an axis-aligned
  box between its two corners; ``z_min`` > 0 is an overhead box (people walk under it when
  z_min ≥ their height).

On the wire an obstacle is a tracked :class:`~asfm.schemas.Body` (mocap follows a body's pivot)
with a shape relative to the body's floor position (x, y): :class:`~asfm.schemas.Cylinder`
(``radius_m``, ``height_m``, axis through x, y) or :class:`~asfm.schemas.Box` (``size_m``
centred on x, y, from ``bottom_m`` up). The body's z is ignored: a real rigid body's pivot sits
wherever its markers put it.

:func:`rows_of` (wire → rows) and :func:`body_of` (rows → wire) are the conversion, exact both
ways (``rows_of(body_of(name, kind, row)) == (kind, row)``). A shape's rows relative to its body,
``rows_of((0, 0, 0), shape)``, plus the body's x, y on the x and y columns (:func:`place`), is
how a batched builder keeps many obstacles in step with their bodies.

Pure Python (floor 1).
"""

from __future__ import annotations

from typing import Literal

from .messages import Body, Box, Cylinder

__all__ = ["BOX_COLUMNS", "CYLINDER_COLUMNS", "X_COLUMNS", "Y_COLUMNS", "body_of", "place", "rows_of"]

ShapeKind = Literal["cylinder", "box"]

CYLINDER_COLUMNS = ("x", "y", "radius", "height")  # [m]
BOX_COLUMNS = ("x_min", "y_min", "z_min", "x_max", "y_max", "z_max")  # [m]
# the columns a body's x, y move (see place): by kind
X_COLUMNS = {"cylinder": (0,), "box": (0, 3)}
Y_COLUMNS = {"cylinder": (1,), "box": (1, 4)}


def rows_of(position: tuple[float, ...], shape: Cylinder | Box) -> tuple[ShapeKind, tuple[float, ...]]:
    """(kind, row) of a wire shape on a body at ``position`` [m] (its z ignored):

    cylinder: [x, y, radius_m, height_m];
    box: [x − sx/2, y − sy/2, bottom_m, x + sx/2, y + sy/2, bottom_m + sz]."""
    x, y = float(position[0]), float(position[1])
    if isinstance(shape, Cylinder):
        return "cylinder", (x, y, float(shape.radius_m), float(shape.height_m))
    if isinstance(shape, Box):
        sx, sy, sz = (float(v) for v in shape.size_m)
        z0 = float(shape.bottom_m)
        return "box", (x - sx / 2, y - sy / 2, z0, x + sx / 2, y + sy / 2, z0 + sz)
    raise TypeError(f"not an obstacle shape: {shape!r}")


def place(kind: ShapeKind, relative_row, x, y):
    """``relative_row`` (``rows_of((0, 0, 0), shape)[1]``) moved to a body at (x, y) [m]: x added
    to :data:`X_COLUMNS`, y to :data:`Y_COLUMNS`. Takes a tuple of numbers, or a numpy array with
    the rows in its last axis and x, y broadcasting against the others (batched)."""
    if hasattr(relative_row, "ndim"):
        out = relative_row.astype(float, copy=True)
        for i in X_COLUMNS[kind]:
            out[..., i] += x
        for i in Y_COLUMNS[kind]:
            out[..., i] += y
        return out
    row = [float(v) for v in relative_row]
    for i in X_COLUMNS[kind]:
        row[i] += x
    for i in Y_COLUMNS[kind]:
        row[i] += y
    return tuple(row)


def body_of(name: str, kind: ShapeKind, row) -> Body:
    """The obstacle body of a cylinder or box row (the inverse of :func:`rows_of`): position at
    the footprint's centre on the floor (z = 0)."""
    r = tuple(float(v) for v in row)
    if kind == "cylinder":
        x, y, radius, height = r
        return Body(name=name, kind="obstacle", position=(x, y, 0.0),
                    shape=Cylinder(radius_m=radius, height_m=height))
    if kind == "box":
        x0, y0, z0, x1, y1, z1 = r
        return Body(name=name, kind="obstacle", position=((x0 + x1) / 2, (y0 + y1) / 2, 0.0),
                    shape=Box(size_m=(x1 - x0, y1 - y0, z1 - z0), bottom_m=z0))
    raise ValueError(f"unknown obstacle kind {kind!r} (cylinder or box)")
