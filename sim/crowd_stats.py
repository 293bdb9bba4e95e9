"""Crowd statistics: one analysis of pedestrian trajectories, real (ETH/UCY) and simulated alike.

Every trajectory set, an ETH/UCY file or one experiment of the simulated crowd, goes through the
same three steps, so the two are measured by the same code:

1. :func:`resample`: each person's track linearly interpolated onto the times k·``dt_s``
   (``SAMPLE_DT_S`` = 0.4 s, the ETH/UCY annotation step; the simulation steps 0.05 s and is
   brought to the real sampling here, so no difference comes from sampling). An ETH/UCY file is
   already on that grid and passes unchanged.
2. :func:`walkable_area`: the floor people use, from the trajectories themselves (cells of
   ``CELL_M`` crossed by any track, small gaps closed), for real and simulated scenes alike.
3. :func:`measure`: per person-frame the local density, the nearest-neighbour distance, the
   speed, and the close-encounter episodes; :func:`summarize` bins them by local density.

Definitions (units: m, s, m/s, 1/m², per person-minute):

- **Local density** ρ_i(t) [1/m²]: the number of *other* people within ``DENSITY_RADIUS_M`` (3 m)
  of person i at t, divided by the walkable area within 3 m of i (the disk clipped to the
  walkable cells: near the edge of the observed floor or a wall the disk is not all floor), then
  averaged over a centred ``DENSITY_SMOOTH_S`` (4 s) window of i's own track. Others only: for a
  Poisson crowd of density ρ the expected count of others in a disk of area a around a person is
  ρ·a (Slivnyak), so the estimate is unbiased; counting oneself would add 1/a (0.035 /m²).
  3 m: a disk of 28 m² holds ~2 people at 0.07 /m², so a smaller disk is mostly noise, and a
  larger one spans most of the 12 m × 12 m sweep arena; the 4 s window (a neighbour crosses
  a 3 m disk in ~2–4 s) averages a few independent counts. The walkable area is what makes
  the figure comparable between a 144 m² walled arena and a camera's field of view. It is the
  density people *experience* (person-weighted), so it reads above people in view / floor area
  wherever people gather: students001 0.34 /m², the sweep's nominal 0.07 level 0.10.
- **Close-encounter episode**: a pair of people (all pairs, groups included) whose axis
  distance falls below ``ENCOUNTER_M`` (0.5 m) starts an episode; it lasts while the distance
  stays ≤ 0.5 + ``HYSTERESIS_M`` (0.6 m) and both are present; a new episode starts when the
  pair enters again. Sampled at 0.4 s, as the real tracks are.
- **Encounter rate** [per person-minute]: episodes counted once for each of the two people
  (a person's rate of close encounters), per minute of person-time. Binned by density, an
  episode counts at each participant's local density at its start frame, and person-time at
  each person-frame's local density (0.4 s per person-frame).
- **Contact fraction** [-]: the share of person-frames whose nearest neighbour is closer
  than ``CONTACT_M`` (0.3 m): the share of a person's time spent in body contact range.
  (Also reported over all pairs, ``contact_pair_frac``: pair-frames < 0.3 m over all
  co-present pair-frames; that one depends on how many people are in view, i.e. on the scene's
  size, so it does not compare across scenes.)
- **Nearest-neighbour distance** [m]: axis distance to the closest other present person, over
  person-frames with anyone else present.
- **Speed** [m/s]: |r(t + dt) − r(t − dt)| / (2·dt) on the 0.4 s grid (a central difference over
  0.8 s, the same smoothing for both); undefined at a track's first and last sample.
  ``speed_moving_*``: over person-frames at or above ``MOVING_MPS`` (0.3 m/s): real scenes hold
  people standing (waiting, chatting: a quarter of the person-frames in hotel, zara2 and
  students001 are below 0.2 m/s), simulated walkers always walk to a destination.
- **Sharp turns** (:func:`turn_peaks`): a heading change of ≥ 60° within 3.2 s while walking at
  ≥ 0.5 m/s; per turn its peak acceleration. ETH/UCY's six test files hold 161 (median 75°,
  peak p25 / p50 / p75 / p90 0.58 / 0.70 / 0.88 / 1.10 m/s²).
- **Acceleration** [m/s²]: |v(t + dt) − v(t − dt)| / (2·dt) of those central-difference velocities
  (five consecutive samples, 1.6 s), over the moving person-frames: how sharply people turn and
  change pace. The real tracks are annotated at 2.5 Hz and interpolated in between, so this is
  the acceleration of a walker's path at the scale of a stride or two, not of its gait.

Sources: the data are the ETH/UCY leave-one-scene-out ``test`` files (Pellegrini et al., ICCV
2009; Lerner et al., Computer Graphics Forum 2007), read in place (``read_ethucy``; the folder's
README for the format). biwi_eth's true annotation step is ≈ 0.67 s, not the nominal 0.4 s
(its speeds at 0.4 s have a median of 2.4 m/s); :data:`ETHUCY_STEP_S` corrects it.

The simulated crowd (:func:`simulate_crowd`) is the sweep's: the ``sweep`` scenario at a
density (sim/scenario.py, ``with_density``), walked by :class:`asfm.sim.world.World` with the
crowd of :mod:`asfm.sim.crowd` (its defaults: the calibrated walkers), no drone (the
``oblivious`` reaction and the drone far away; the accompanied human's own reaction to the
drone has nothing to react to 100 km away).

This module is analysis only (numpy/scipy); its one I/O is :func:`read_ethucy`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

SAMPLE_DT_S = 0.4  # the ETH/UCY annotation step [s]
ENCOUNTER_M = 0.5  # an episode starts below this axis distance [m]
HYSTERESIS_M = 0.1  # ... and ends above ENCOUNTER_M + this [m]
CONTACT_M = 0.3  # body contact range [m]
DENSITY_RADIUS_M = 3.0
DENSITY_SMOOTH_S = 4.0
CELL_M = 0.5  # walkable-area cells [m]
MOVING_MPS = 0.3
# Local-density bin edges [1/m²]: students001 reaches 0.6 locally, and so does the sweep's 0.35 level
# (random-waypoint walkers gather in the middle of the arena).
DENSITY_BINS = (0.0, 0.03, 0.06, 0.09, 0.12, 0.16, 0.20, 0.25, 0.30, 0.40, 0.60)

# The ETH/UCY test files: scene name → path under the data root.
ETHUCY_TEST = {
    "eth": "eth/test/biwi_eth.txt",
    "hotel": "hotel/test/biwi_hotel.txt",
    "zara1": "zara1/test/crowds_zara01.txt",
    "zara2": "zara2/test/crowds_zara02.txt",
    "students003": "univ/test/students003.txt",
    "students001": "univ/test/students001.txt",
}
# Seconds per annotated frame, by file stem; the nominal 0.4 s for every file not listed. biwi_eth
# is annotated every ≈ 0.67 s (the data folder's README; at 0.4 s its walkers would go 2.4 m/s).
ETHUCY_STEP_S = {"biwi_eth": 0.4 * 5.0 / 3.0}

# The walkers' calibration on these statistics (the person–person set and the speed–density
# relation) is the crowd's default: asfm.sim.crowd (PER_PER_ETHUCY, CrowdParams), found by
# bench/crowd_calibration.py and checked on the sweep's seeds by bench/crowd_realism.py.


# -- trajectories ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Trajectories:
    """Rows of (t [s], id, x [m], y [m]): any number of people, any sampling, one scene."""

    t: np.ndarray
    ids: np.ndarray
    x: np.ndarray
    y: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        n = np.shape(self.t)[0]
        for k in ("ids", "x", "y"):
            if np.shape(getattr(self, k)) != (n,):
                raise ValueError(f"Trajectories.{k} must have shape ({n},), got {np.shape(getattr(self, k))}")


@dataclass(frozen=True)
class Grid:
    """Trajectories on a regular time grid: times (F,) = k·dt_s, positions (F, N, 2) [m] with NaN
    where a person is absent, ids (N,)."""

    t: np.ndarray
    pos: np.ndarray
    ids: np.ndarray
    dt_s: float
    name: str = ""

    @property
    def present(self) -> np.ndarray:
        return ~np.isnan(self.pos[..., 0])


def read_ethucy(path, step_s: float | None = None) -> Trajectories:
    """One ETH/UCY file (rows ``frame ped_id x y``, metres, whitespace separated) as
    :class:`Trajectories`. Annotated frames are ``frame_step`` video frames apart (the smallest
    gap between distinct frame numbers, 10 in every file) and ``step_s`` seconds apart (default
    :data:`ETHUCY_STEP_S` for the file's stem, else 0.4 s); t = (frame − first) / frame_step · step_s,
    so gaps in frame numbers (nobody in view) stay gaps in time."""
    p = Path(path)
    rows = np.loadtxt(p, ndmin=2, dtype=float)
    if rows.shape[1] != 4 or rows.shape[0] == 0:
        raise ValueError(f"{p}: expected rows 'frame ped_id x y', got shape {rows.shape}")
    step = ETHUCY_STEP_S.get(p.stem, SAMPLE_DT_S) if step_s is None else float(step_s)
    frames = np.unique(rows[:, 0])
    frame_step = float(np.min(np.diff(frames))) if frames.size > 1 else 1.0
    t = (rows[:, 0] - frames[0]) / frame_step * step
    return Trajectories(t, rows[:, 1].astype(np.int64), rows[:, 2], rows[:, 3], name=p.stem)


def resample(traj: Trajectories, dt_s: float = SAMPLE_DT_S, max_gap_s: float = 1.0) -> Grid:
    """Each person's track linearly interpolated at the times k·dt_s inside its own time span, split
    where two consecutive samples are more than ``max_gap_s`` apart (no invented presence across
    a gap). A track already sampled at k·dt_s is returned unchanged."""
    order = np.lexsort((traj.t, traj.ids))
    t, ids = np.asarray(traj.t, float)[order], np.asarray(traj.ids)[order]
    x, y = np.asarray(traj.x, float)[order], np.asarray(traj.y, float)[order]
    uid, first = np.unique(ids, return_index=True)
    bounds = np.append(first, len(ids))
    tol = 1e-6 * dt_s
    k_lo = math.floor(t.min() / dt_s + 1e-6) if t.size else 0
    k_hi = math.ceil(t.max() / dt_s - 1e-6) if t.size else 0
    F = k_hi - k_lo + 1
    pos = np.full((F, len(uid), 2), np.nan)
    for j in range(len(uid)):
        a, b = bounds[j], bounds[j + 1]
        tt = t[a:b]
        splits = np.flatnonzero(np.diff(tt) > max_gap_s) + 1
        for s0, s1 in zip(np.r_[0, splits], np.r_[splits, len(tt)], strict=True):
            ts = tt[s0:s1]
            k0 = math.ceil((ts[0] - tol) / dt_s)
            k1 = math.floor((ts[-1] + tol) / dt_s)
            if k1 < k0:
                continue
            tk = np.clip(np.arange(k0, k1 + 1) * dt_s, ts[0], ts[-1])
            pos[k0 - k_lo : k1 - k_lo + 1, j, 0] = np.interp(tk, ts, x[a:b][s0:s1])
            pos[k0 - k_lo : k1 - k_lo + 1, j, 1] = np.interp(tk, ts, y[a:b][s0:s1])
    keep = ~np.all(np.isnan(pos[..., 0]), axis=1)  # drop frames where nobody is present
    return Grid(np.arange(k_lo, k_hi + 1)[keep] * dt_s, pos[keep], uid, float(dt_s), traj.name)


def _consecutive(grid: Grid) -> np.ndarray:
    """(F,) True where frame f is one dt after frame f − 1 (frames are dropped where nobody is)."""
    k = np.rint(grid.t / grid.dt_s).astype(np.int64)
    return np.r_[False, np.diff(k) == 1]


# -- the walkable floor ----------------------------------------------------------------------


@dataclass(frozen=True)
class Walkable:
    """Walkable cells (X, Y) of ``cell_m`` with corner ``origin``; ``area_map`` (X, Y) the
    walkable area [m²] within ``radius_m`` of each cell's centre."""

    mask: np.ndarray
    origin: np.ndarray
    cell_m: float
    radius_m: float
    area_map: np.ndarray

    @property
    def area_m2(self) -> float:
        return float(self.mask.sum()) * self.cell_m**2

    def area_within(self, xy: np.ndarray) -> np.ndarray:
        """Walkable area [m²] within ``radius_m`` of floor points xy (..., 2); NaN off the map."""
        ij = np.floor((xy - self.origin) / self.cell_m).astype(np.int64)
        ok = np.all((ij >= 0) & (ij < np.array(self.mask.shape)), axis=-1)
        ij = np.where(ok[..., None], ij, 0)
        return np.where(ok, self.area_map[ij[..., 0], ij[..., 1]], np.nan)


def walkable_area(grids: Grid | Sequence[Grid], cell_m: float = CELL_M,
                  radius_m: float = DENSITY_RADIUS_M) -> Walkable:
    """The floor the trajectories use: the cells of ``cell_m`` crossed by any track segment (each
    0.4 s step sampled every cell_m/4), then a morphological closing (3 × 3) that fills the gaps
    of one cell between neighbouring paths. All the tracks seen at a place go into it: a real
    file's hundreds, or every simulated experiment in the same arena."""
    grids = [grids] if isinstance(grids, Grid) else list(grids)
    pts = []
    for g in grids:
        p, ok = g.pos, g.present
        pts.append(p[ok])
        seg = ok[1:] & ok[:-1] & _consecutive(g)[1:, None]
        a, b = p[:-1][seg], p[1:][seg]
        if len(a):
            n = int(np.ceil(np.max(np.linalg.norm(b - a, axis=-1)) / (cell_m / 4))) + 1
            s = np.linspace(0.0, 1.0, n)[:, None, None]
            pts.append((a[None] + s * (b - a)[None]).reshape(-1, 2))
    pts = np.concatenate(pts)
    pad = 2
    origin = np.floor(pts.min(axis=0) / cell_m) * cell_m - pad * cell_m
    ij = np.floor((pts - origin) / cell_m).astype(np.int64)
    shape = tuple(ij.max(axis=0) + 1 + pad)
    mask = np.zeros(shape, dtype=bool)
    mask[ij[:, 0], ij[:, 1]] = True
    mask = ndimage.binary_closing(mask, structure=np.ones((3, 3), dtype=bool))
    r = int(np.ceil(radius_m / cell_m))
    di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    disk = (np.hypot(di, dj) * cell_m <= radius_m).astype(float)
    area = ndimage.convolve(mask.astype(float), disk, mode="constant", cval=0.0) * cell_m**2
    return Walkable(mask, origin, float(cell_m), float(radius_m), area)


# -- per person-frame quantities --------------------------------------------------------------


def _frame_xy(grid: Grid, f: int) -> tuple[np.ndarray, np.ndarray]:
    idx = np.flatnonzero(grid.present[f])
    return idx, grid.pos[f, idx]


@dataclass(frozen=True)
class _FramePass:
    """One KD-tree per frame, every neighbour query of :func:`measure` from it: others within the
    density radius (F, N), nearest-neighbour distance (F, N) (inf alone, NaN absent), and the
    rows (frame, i, j, distance) of every pair within ``r_pairs``."""

    count: np.ndarray
    nn: np.ndarray
    pair_f: np.ndarray
    pair_i: np.ndarray
    pair_j: np.ndarray
    pair_d: np.ndarray


def _frame_pass(grid: Grid, radius_m: float, r_pairs: float) -> _FramePass:
    F, N = grid.present.shape
    count = np.full((F, N), np.nan)
    nn = np.full((F, N), np.nan)
    fr, ii, jj, dd = [np.zeros(0, dtype=np.int64)], [np.zeros(0, dtype=np.int64)], \
        [np.zeros(0, dtype=np.int64)], [np.zeros(0)]
    for f in range(F):
        idx, xy = _frame_xy(grid, f)
        if idx.size == 0:
            continue
        if idx.size == 1:
            count[f, idx], nn[f, idx] = 0.0, np.inf
            continue
        tree = cKDTree(xy)
        count[f, idx] = tree.query_ball_point(xy, radius_m, return_length=True) - 1
        nn[f, idx] = tree.query(xy, k=2)[0][:, 1]
        pr = tree.query_pairs(r_pairs, output_type="ndarray")
        if pr.size:
            fr.append(np.full(len(pr), f))
            ii.append(idx[pr[:, 0]])
            jj.append(idx[pr[:, 1]])
            dd.append(np.linalg.norm(xy[pr[:, 0]] - xy[pr[:, 1]], axis=-1))
    return _FramePass(count, nn, *(np.concatenate(a) for a in (fr, ii, jj, dd)))


def track_smooth(values: np.ndarray, grid: Grid, window_s: float) -> np.ndarray:
    """(F, N) values averaged over a centred window of ±window_s/2 along each person's own run of
    consecutive samples (truncated at the run's ends; NaN where absent)."""
    half = int(round(window_s / grid.dt_s / 2))
    if half <= 0:
        return values
    out = np.full(values.shape, np.nan)
    brk = ~_consecutive(grid)
    for j in range(values.shape[1]):
        idx = np.flatnonzero(grid.present[:, j])
        if idx.size == 0:
            continue
        new = np.r_[True, (np.diff(idx) != 1) | brk[idx[1:]]]
        for run in np.split(idx, np.flatnonzero(new)[1:]):
            v = values[run, j]
            good = np.isfinite(v)
            c = np.r_[0.0, np.cumsum(np.where(good, v, 0.0))]
            w = np.r_[0, np.cumsum(good)]
            k = np.arange(run.size)
            lo, hi = np.maximum(k - half, 0), np.minimum(k + half + 1, run.size)
            n = w[hi] - w[lo]
            out[run, j] = np.where(n > 0, (c[hi] - c[lo]) / np.maximum(n, 1), np.nan)
    return out


def local_density(grid: Grid, walkable: Walkable, smooth_s: float = DENSITY_SMOOTH_S,
                  _fp: _FramePass | None = None) -> np.ndarray:
    """(F, N) local density [1/m²] (module docstring): others within ``walkable.radius_m`` over the
    walkable area there, averaged over ``smooth_s`` along the track; NaN where absent."""
    fp = _fp or _frame_pass(grid, walkable.radius_m, 0.0)
    area = walkable.area_within(np.where(grid.present[..., None], grid.pos, 0.0))
    raw = np.where(grid.present, fp.count / np.where(area > 0, area, np.nan), np.nan)
    return track_smooth(raw, grid, smooth_s)


def nearest_neighbour(grid: Grid) -> np.ndarray:
    """(F, N) axis distance [m] to the nearest other present person; inf when alone, NaN absent."""
    return _frame_pass(grid, 0.0, 0.0).nn


def speed(grid: Grid) -> np.ndarray:
    """(F, N) speed [m/s] by central difference |r(f+1) − r(f−1)| / (2·dt) over consecutive
    frames; NaN at a track's ends and where absent."""
    p = grid.pos
    out = np.full(grid.present.shape, np.nan)
    c = _consecutive(grid)
    ok = c[1:-1, None] & c[2:, None]  # f−1, f, f+1 consecutive in time
    d = np.linalg.norm(p[2:] - p[:-2], axis=-1) / (2.0 * grid.dt_s)
    out[1:-1] = np.where(ok, d, np.nan)
    return out


def _velocity(grid: Grid) -> np.ndarray:
    """(F, N, 2) central-difference velocity (r(f+1) − r(f−1)) / (2·dt) [m/s] over consecutive
    frames, as :func:`speed`; NaN at a track's ends and where absent."""
    p = grid.pos
    c = _consecutive(grid)
    v = np.full(p.shape, np.nan)
    ok = c[1:-1, None] & c[2:, None]
    v[1:-1] = np.where(ok[..., None], (p[2:] - p[:-2]) / (2.0 * grid.dt_s), np.nan)
    return v


def acceleration(grid: Grid) -> np.ndarray:
    """(F, N) acceleration magnitude [m/s²]: |v(f+1) − v(f−1)| / (2·dt), v the central-difference
    velocity of :func:`speed`, so over f−2 … f+2 consecutive frames (1.6 s at 0.4 s: the same
    smoothing for real and simulated tracks); NaN where undefined."""
    v = _velocity(grid)
    out = np.full(grid.present.shape, np.nan)
    out[1:-1] = np.linalg.norm(v[2:] - v[:-2], axis=-1) / (2.0 * grid.dt_s)
    return out


TURN_MIN_RAD = math.pi / 3  # a sharp turn: the heading changes by ≥ 60° …
TURN_WINDOW_FRAMES = 8  # … within 8 frames (3.2 s at 0.4 s) …
TURN_MIN_SPEED_MPS = 0.5  # … while walking at ≥ 0.5 m/s


def turn_peaks(grid: Grid, min_turn_rad: float = TURN_MIN_RAD, window: int = TURN_WINDOW_FRAMES,
               min_speed_mps: float = TURN_MIN_SPEED_MPS) -> np.ndarray:
    """Sharp turns and how hard they are: (T, 2) rows (peak acceleration [m/s²], turn [rad]).

    On each person's runs of consecutive frames walking at ≥ ``min_speed_mps`` (central-difference
    velocity, as :func:`speed`), the heading θ (unwrapped); a frame f is turning where
    |θ(f + window) − θ(f)| ≥ ``min_turn_rad``; each maximal stretch of turning frames is one turn,
    its peak the largest :func:`acceleration` over f … f + window of the stretch, its size the
    largest heading change in it. The statistic compares how sharply people turn, whatever how
    often they must (a 12 m arena's random destinations make its walkers turn far more often than
    people crossing a camera's view)."""
    c = _consecutive(grid)
    v = _velocity(grid)
    acc = acceleration(grid)
    sp = np.linalg.norm(v, axis=-1)
    theta = np.arctan2(v[..., 1], v[..., 0])
    out = []
    for j in range(v.shape[1]):
        walking = np.flatnonzero(np.isfinite(theta[:, j]) & (sp[:, j] >= min_speed_mps))
        if walking.size <= window:
            continue
        # runs of frames consecutive in the grid and in time
        breaks = np.flatnonzero((np.diff(walking) > 1) | ~c[walking[1:]]) + 1
        for run in np.split(walking, breaks):
            if run.size <= window:
                continue
            th = np.unwrap(theta[run, j])
            turn = np.abs(th[window:] - th[:-window])
            hot = np.flatnonzero(turn >= min_turn_rad)
            if hot.size == 0:
                continue
            for ev in np.split(hot, np.flatnonzero(np.diff(hot) > 1) + 1):
                a = acc[run[ev[0]]:run[min(ev[-1] + window, run.size - 1)] + 1, j]
                a = a[np.isfinite(a)]
                if a.size:
                    out.append((float(a.max()), float(turn[ev].max())))
    return np.array(out, dtype=float).reshape(-1, 2)


# -- close encounters ------------------------------------------------------------------------


def _episodes_from_rows(key: np.ndarray, frame: np.ndarray, d: np.ndarray, r_in: float) -> np.ndarray:
    """Indices (into the rows) of episode starts. Rows are every (pair key, frame, distance) with
    distance ≤ r_out, sorted by key then frame. A maximal run of one pair's consecutive frames is
    one stretch within r_out; it holds an episode iff some distance in it is < r_in, starting at
    the first such frame (the pair then stays in until the run ends: distance > r_out or absent)."""
    if key.size == 0:
        return np.zeros(0, dtype=np.int64)
    new_run = np.r_[True, (key[1:] != key[:-1]) | (frame[1:] != frame[:-1] + 1)]
    run_id = np.cumsum(new_run) - 1
    inside = d < r_in
    # first row of each run that is inside: among inside rows, keep the first per run
    rows = np.flatnonzero(inside)
    if rows.size == 0:
        return rows
    first = np.r_[True, run_id[rows[1:]] != run_id[rows[:-1]]]
    return rows[first]


def episode_starts(distance: np.ndarray, r_in: float = ENCOUNTER_M, hysteresis: float = HYSTERESIS_M,
                   ) -> np.ndarray:
    """Sample indices where one pair's episodes start, from its distance series (T,) [m] (NaN:
    one of them absent). Enter below r_in, leave above r_in + hysteresis or on absence."""
    d = np.asarray(distance, dtype=float)
    rows = np.flatnonzero(d <= r_in + hysteresis)  # NaN compares False: absence ends a run
    starts = _episodes_from_rows(np.zeros(rows.size, dtype=np.int64), rows, d[rows], r_in)
    return rows[starts]


def encounters(grid: Grid, r_in: float = ENCOUNTER_M, hysteresis: float = HYSTERESIS_M,
               _fp: _FramePass | None = None) -> np.ndarray:
    """(Q, 3) episode starts [frame, i, j] (i < j, columns of the grid) over all pairs."""
    fp = _fp or _frame_pass(grid, 0.0, r_in + hysteresis)
    keep = fp.pair_d <= r_in + hysteresis
    fr, ii, jj, dd = fp.pair_f[keep], fp.pair_i[keep], fp.pair_j[keep], fp.pair_d[keep]
    lo, hi = np.minimum(ii, jj), np.maximum(ii, jj)
    # frame index → time step, so a frame dropped (nobody present) breaks a run
    k = np.rint(grid.t / grid.dt_s).astype(np.int64)[fr]
    key = lo * grid.pos.shape[1] + hi
    order = np.lexsort((k, key))
    starts = order[_episodes_from_rows(key[order], k[order], dd[order], r_in)]
    return np.stack([fr[starts], lo[starts], hi[starts]], axis=1)


# -- measuring and summarizing -----------------------------------------------------------------


@dataclass(frozen=True)
class Samples:
    """Per person-frame figures of one or more trajectory sets (pooled with :func:`pool`):
    density [1/m²], nn [m] (inf alone), speed [m/s] and accel [m/s²] (NaN undefined,
    :func:`acceleration`); episode_density [1/m²] the
    local density of each participant at each episode's start (two per episode); dt_s the
    person-time per person-frame; pair_frames / contact_pair_frames over all co-present pairs."""

    density: np.ndarray
    nn: np.ndarray
    speed: np.ndarray
    episode_density: np.ndarray
    dt_s: float
    pair_frames: int
    contact_pair_frames: int
    name: str = ""
    accel: np.ndarray | None = None  # None: not measured (all NaN in the figures)


def measure(grid: Grid, walkable: Walkable | None = None, smooth_s: float = DENSITY_SMOOTH_S,
            ) -> Samples:
    """Every statistic of one trajectory set (module docstring). ``walkable`` default: from this
    grid's own tracks (:func:`walkable_area`)."""
    walkable = walkable or walkable_area(grid)
    ok = grid.present
    fp = _frame_pass(grid, walkable.radius_m, ENCOUNTER_M + HYSTERESIS_M)
    rho = local_density(grid, walkable, smooth_s, _fp=fp)
    v = speed(grid)
    ep = encounters(grid, _fp=fp)
    ep_rho = np.concatenate([rho[ep[:, 0], ep[:, 1]], rho[ep[:, 0], ep[:, 2]]])
    n_present = ok.sum(axis=1)
    pair_frames = int(np.sum(n_present * (n_present - 1) // 2))
    contact_pairs = int(np.sum(fp.pair_d < CONTACT_M))
    nn = fp.nn
    return Samples(rho[ok], nn[ok], v[ok], ep_rho, grid.dt_s, pair_frames, contact_pairs, grid.name,
                   acceleration(grid)[ok])


def pool(samples: Iterable[Samples], name: str = "") -> Samples:
    """Several :class:`Samples` as one (person-frames and episodes concatenated)."""
    s = list(samples)
    dts = {x.dt_s for x in s}
    if len(dts) != 1:
        raise ValueError(f"cannot pool samples of different steps {sorted(dts)}")
    return Samples(
        np.concatenate([x.density for x in s]),
        np.concatenate([x.nn for x in s]),
        np.concatenate([x.speed for x in s]),
        np.concatenate([x.episode_density for x in s]),
        s[0].dt_s,
        sum(x.pair_frames for x in s),
        sum(x.contact_pair_frames for x in s),
        name or "+".join(x.name for x in s),
        np.concatenate([_accel_of(x) for x in s]),
    )


def _accel_of(s: Samples) -> np.ndarray:
    return s.accel if s.accel is not None else np.full(s.speed.shape, np.nan)


def _figures(s: Samples, sel: np.ndarray, ep_sel: np.ndarray) -> dict:
    person_min = float(sel.sum()) * s.dt_s / 60.0
    nn = s.nn[sel]
    nn = nn[np.isfinite(nn)]
    v = s.speed[sel]
    v = v[np.isfinite(v)]
    vm = v[v >= MOVING_MPS]
    a = _accel_of(s)[sel]
    am = a[np.isfinite(a) & (s.speed[sel] >= MOVING_MPS)]  # moving person-frames, as the speed

    def q(a, p):
        return float(np.percentile(a, p)) if a.size else float("nan")

    return {
        "person_min": person_min,
        "episodes": int(ep_sel.sum()),
        "rate_per_person_min": float(ep_sel.sum()) / person_min if person_min > 0 else float("nan"),
        # Poisson, each episode once (the count holds it twice) and episodes independent: a floor
        # on the uncertainty (groups meeting again and again make it larger)
        "rate_se_per_person_min": (math.sqrt(ep_sel.sum() / 2.0) * 2.0 / person_min
                                   if person_min > 0 else float("nan")),
        "density_mean": float(np.nanmean(s.density[sel])) if sel.any() else float("nan"),
        "contact_frac": float(np.mean(s.nn[sel] < CONTACT_M)) if sel.any() else float("nan"),
        "close_frac": float(np.mean(s.nn[sel] < ENCOUNTER_M)) if sel.any() else float("nan"),
        "nn_median_m": q(nn, 50),
        "nn_p10_m": q(nn, 10),
        "speed_median_mps": q(v, 50),
        "speed_q25_mps": q(v, 25),
        "speed_q75_mps": q(v, 75),
        "speed_moving_median_mps": q(vm, 50),
        "moving_frac": float(vm.size / v.size) if v.size else float("nan"),
        "accel_moving_p50_mps2": q(am, 50),
        "accel_moving_p90_mps2": q(am, 90),
        "accel_moving_p99_mps2": q(am, 99),
    }


def summarize(s: Samples, bins: Sequence[float] | None = DENSITY_BINS) -> list[dict]:
    """Figures per local-density bin [lo, hi) (``bins`` edges [1/m²]), or one row over all
    person-frames with ``bins=None``. Each row: density_lo/hi, person_min, episodes (counted per
    participant), rate_per_person_min with rate_se_per_person_min (Poisson on the distinct episodes,
    a lower bound), density_mean, contact_frac, close_frac (share of
    person-frames with a neighbour within 0.5 m: time spent close, where the rate counts
    entries), nn_median_m, nn_p10_m,
    speed_median/q25/q75_mps, speed_moving_median_mps, moving_frac, accel_moving_p50/p90/p99_mps2
    (:func:`acceleration` of the moving person-frames, ≥ ``MOVING_MPS``); the all-frames row also
    contact_pair_frac (pair-frames < 0.3 m over all co-present pair-frames)."""
    finite = np.isfinite(s.density)
    if bins is None:
        row = {"name": s.name, "density_lo": 0.0, "density_hi": float("inf")}
        row.update(_figures(s, np.ones(s.density.shape, dtype=bool),
                            np.ones(s.episode_density.shape, dtype=bool)))
        row["contact_pair_frac"] = s.contact_pair_frames / s.pair_frames if s.pair_frames else float("nan")
        return [row]
    rows = []
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        sel = finite & (s.density >= lo) & (s.density < hi)
        ep_sel = (s.episode_density >= lo) & (s.episode_density < hi)
        row = {"name": s.name, "density_lo": float(lo), "density_hi": float(hi)}
        row.update(_figures(s, sel, ep_sel))
        rows.append(row)
    return rows


# -- the two sources --------------------------------------------------------------------------


def ethucy_samples(root, scenes: Sequence[str] | None = None) -> dict[str, Samples]:
    """:func:`measure` of each ETH/UCY test file (:data:`ETHUCY_TEST`) under ``root``, each with
    its own walkable area, by scene name."""
    out = {}
    for name in scenes or ETHUCY_TEST:
        tr = read_ethucy(Path(root) / ETHUCY_TEST[name])
        out[name] = measure(resample(Trajectories(tr.t, tr.ids, tr.x, tr.y, name=name)))
    return out


def sweep_seeds(density_index: int, n: int, seed: int = 0) -> list[int]:
    """The seeds the sweep flies at its density index (asfm.sim.sweep.plan: seed·10⁹ + d·10⁶ + i)."""
    return [seed * 1_000_000_000 + density_index * 1_000_000 + i for i in range(n)]


def simulate_crowd(density: float, seeds: Sequence[int], *, duration_s: float = 60.0,
                   warmup_s: float = 5.0, scenario="sweep", crowd_params=None,
                   dt_s: float = 0.05) -> list[Trajectories]:
    """The simulated crowd with no drone: ``scenario`` (default the sweep's arena) at ``density``
    [1/m²], one experiment per seed, stepped ``duration_s`` at ``dt_s`` by
    :class:`asfm.sim.world.World` (the crowd of :mod:`asfm.sim.crowd`; its accompanied human is a
    walker like the others and is included). ``crowd_params`` default
    ``CrowdParams.for_reaction("oblivious")``: no drone force (the drone, external, is also kept
    100 km away). Positions from ``warmup_s`` on (the sweep's metric skips its first 5 s too: the
    start is placed, not walked), at every step; :func:`resample` brings them to 0.4 s.
    Returns one :class:`Trajectories` per experiment, ids the agent index (0 the human)."""
    from .crowd import CrowdParams
    from .scenario import Scenario, load_scenario
    from .world import ConstantVelocityPredictor, World

    scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    scn = scn.with_density(density)
    params = crowd_params or CrowdParams.for_reaction("oblivious")
    world = World(scn, experiments=len(seeds), drone="external", seeds=seeds, dt_s=dt_s,
                  predictor=ConstantVelocityPredictor(), crowd_params=params)
    far = np.array([1e5, 1e5, 1.8])
    n_steps = int(round(duration_s / dt_s))
    k0 = min(int(round(warmup_s / dt_s)), n_steps)
    E, A = world.E, world.N + 1
    T = n_steps - k0 + 1
    xy = np.empty((T, E, A, 2))
    if k0 == 0:
        xy[0] = world.crowd.pos[..., :2]
    for k in range(1, n_steps + 1):
        world.step(drone_pos=far)
        if k >= k0:
            xy[k - k0] = world.crowd.pos[..., :2]
    t = (np.arange(T) + k0) * dt_s
    out = []
    for e in range(E):
        tt = np.repeat(t, A)
        ids = np.tile(np.arange(A), T)
        p = xy[:, e].reshape(-1, 2)
        out.append(Trajectories(tt, ids, p[:, 0], p[:, 1], name=f"sim d={density:g} seed={seeds[e]}"))
    return out


def balanced_experiments(density: float, agent_experiments: int = 240, scenario="sweep") -> int:
    """Experiments at ``density`` so that every level walks about the same person-time: ⌈
    agent_experiments / (pedestrians + 1)⌉ (the human is a walker too), at least 1."""
    from .scenario import Scenario, load_scenario

    scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    return max(1, math.ceil(agent_experiments / (scn.with_density(density).pedestrians + 1)))


def simulated_levels(densities: Sequence[float], experiments, *, seed_base: int = 0, crowd_params=None,
                     scenario="sweep", **kw) -> tuple[dict[float, Samples], Walkable]:
    """:func:`simulate_crowd` at every density, measured with one walkable area from all their
    tracks (one arena). ``experiments``: a count, or a function density → count. Seeds of level i:
    seed_base + i·10⁶ + j, which with seed_base 0 and the sweep's densities
    (asfm.sim.sweep.DEFAULT_DENSITIES) are the sweep's own seeds (:func:`sweep_seeds`).
    Returns ({density: pooled Samples}, walkable)."""
    grids: dict[float, list[Grid]] = {}
    for i, d in enumerate(densities):
        n = experiments(d) if callable(experiments) else int(experiments)
        seeds = [seed_base + i * 1_000_000 + j for j in range(n)]
        trs = simulate_crowd(d, seeds, scenario=scenario, crowd_params=crowd_params, **kw)
        grids[float(d)] = [resample(t) for t in trs]
    w = walkable_area([g for gs in grids.values() for g in gs])
    out = {d: pool([measure(g, w) for g in gs], name=f"sim {d:g}") for d, gs in grids.items()}
    return out, w
