"""One look for every view of a flight (Foxglove scene, flight plots, the watch screen).

Force arrows: length [m] = ``FORCE_SCALE_M_PER_MPS2`` × |f| [m/s²], capped at
``FORCE_ARROW_MAX_M``; each component has one colour (RGBA, 0–1) and one label, the same
in the 3D scene, the plots and ``asfm watch``. Components are the fields of
``asfm.schemas.Forces`` (reported unweighted; ``total`` is the weighted sum).
"""

from __future__ import annotations

FORCE_SCALE_M_PER_MPS2 = 0.25
FORCE_ARROW_MAX_M = 3.0

# field of Forces → (label, RGBA)
FORCE_STYLE: dict[str, tuple[str, tuple[float, float, float, float]]] = {
    "goal": ("goal (now)", (0.10, 0.62, 0.20, 1.0)),
    "goal_pred": ("goal (predicted)", (0.55, 0.85, 0.25, 1.0)),
    "people": ("people", (0.90, 0.15, 0.15, 1.0)),
    "obstacles": ("obstacles", (0.95, 0.55, 0.05, 1.0)),
    "height": ("height", (0.15, 0.45, 0.95, 1.0)),
    "total": ("total", (0.10, 0.10, 0.10, 1.0)),
    "filtered": ("filtered", (0.60, 0.20, 0.80, 1.0)),
}
FORCE_COMPONENTS = tuple(FORCE_STYLE)

# bodies and markers
HUMAN_RGBA = (0.10, 0.45, 0.95, 0.9)  # the accompanied human
PEDESTRIAN_RGBA = (0.55, 0.55, 0.60, 0.8)
PERSONAL_SPACE_RGBA = (0.90, 0.30, 0.30, 0.18)
OBSTACLE_RGBA = (0.45, 0.32, 0.20, 0.85)
DRONE_RGBA = (0.05, 0.05, 0.05, 1.0)
COMPANION_RGBA = (0.10, 0.62, 0.20, 1.0)
COMPANION_PRED_RGBA = (0.55, 0.85, 0.25, 1.0)
COMPANION_ZONE_RGBA = (0.10, 0.62, 0.20, 0.15)
PREDICTION_RGBA = (0.55, 0.85, 0.25, 1.0)

# Sizes [m] for drawing (the model's own distances come from the daemon config).
PERSON_RADIUS_M = 0.25
COMPANION_ZONE_RADIUS_M = 0.5  # the "accompanying" tolerance drawn round the companion point
DRONE_SIZE_M = (0.45, 0.45, 0.12)


def hex_colour(rgba: tuple[float, float, float, float]) -> str:
    """``#rrggbb`` of an RGBA tuple (matplotlib, rich)."""
    r, g, b, _ = rgba
    return "#{:02x}{:02x}{:02x}".format(*(max(0, min(255, round(c * 255))) for c in (r, g, b)))
