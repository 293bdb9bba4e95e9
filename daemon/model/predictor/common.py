"""Input checks and windowing shared by the path predictors (pure numpy, no I/O).

- :func:`check_history`: a (..., H, 2) history in metres with H ≥ the model's ``n_history``.
- :func:`check_dt`: a positive, finite sample step ``dt_s`` (s).
- :func:`check_tracks`: training tracks, each (T_i, 2) metres, finite; the too short ones dropped.
- :func:`sliding_windows`: every run of ``length`` consecutive positions of the tracks, stride 1.
"""

from __future__ import annotations

import math

import numpy as np


def check_history(history, n_history: int, steps: int) -> np.ndarray:
    h = np.asarray(history, dtype=float)
    if h.ndim < 2 or h.shape[-1] != 2:
        raise ValueError(f"history must have shape (..., H, 2), got {h.shape}")
    if h.shape[-2] < n_history:
        raise ValueError(f"history has {h.shape[-2]} positions, the model needs at least {n_history}")
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    return h


def check_dt(dt_s) -> float:
    dt = float(dt_s)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt_s must be a positive number of seconds, got {dt_s!r}")
    return dt


def check_tracks(tracks, min_len: int) -> list[np.ndarray]:
    if isinstance(tracks, np.ndarray) and tracks.ndim == 2:
        tracks = [tracks]
    out = []
    for i, t in enumerate(tracks):
        a = np.asarray(t, dtype=float)
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"track {i} must have shape (T, 2), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"track {i} holds non-finite positions")
        if len(a) >= min_len:
            out.append(a)
    if not out:
        raise ValueError(f"no track has the {min_len} positions needed to fit")
    return out


def sliding_windows(tracks: list[np.ndarray], length: int) -> np.ndarray:
    """All windows of ``length`` consecutive positions, stride 1: (W, length, 2)."""
    parts = [np.lib.stride_tricks.sliding_window_view(t, length, axis=0) for t in tracks if len(t) >= length]
    if not parts:
        raise ValueError(f"no track has the {length} positions needed to fit")
    # sliding_window_view puts the window axis last: (W, 2, length) -> (W, length, 2)
    return np.concatenate(parts).transpose(0, 2, 1).copy()
