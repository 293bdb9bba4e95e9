"""Human path predictors: forecast where the accompanied person will be.

Every predictor here shares one interface, so the controller can use any of them:

- ``dt_s``: the sample step (s) the model works at; the runtime resamples the human's
  mocap history to it.
- ``n_history``: how many past positions it needs, including the current one.
- ``predict(history, steps=10)``: ``history`` is (..., H, 2) metres, H >= n_history, oldest
  first, the last row the current position, any leading batch dimensions (E experiments, or
  none for one human); returns (..., steps, 2) future positions (not differences), one per
  ``dt_s``, vectorized over the leading dimensions.
- ``name``: a short string for telemetry.

Models:

- :class:`ConstantVelocity`: the last displacement repeated (the strong baseline).
- :class:`DifferentialRegression`: the thesis model (seed ch. 5), a recursive linear
  regression on the last ``n_lags`` position differences, fitted by RMSprop or least squares.
- :class:`DirectHeadingRegression`: the linear improved model of issue 5, a direct
  multi-horizon regression in the walker's heading frame whose weights depend on how jittery
  the track is; see its docstring and ``bench/RESULTS.md`` for what each ingredient gave.
- :class:`DirectHeadingMLP`: the same linear model plus a small residual MLP (one hidden
  layer, trained by Adam on the L2 error, three nets averaged): the shipped default.

The classes are pure numpy. The only I/O is the explicit :func:`save_predictor` /
:func:`load_predictor` pair at the bottom (a small JSON file with model type, weights,
``dt_s`` and what it was trained on).
"""

from __future__ import annotations

import bisect
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_NAME = "asfm-predictor"
FORMAT_VERSION = 1
DEFAULT_WEIGHTS_FILE = "predictor_default.json"


# --------------------------------------------------------------------------- helpers


def _check_history(history, n_history: int, steps: int) -> np.ndarray:
    h = np.asarray(history, dtype=float)
    if h.ndim < 2 or h.shape[-1] != 2:
        raise ValueError(f"history must have shape (..., H, 2), got {h.shape}")
    if h.shape[-2] < n_history:
        raise ValueError(f"history has {h.shape[-2]} positions, the model needs at least {n_history}")
    if int(steps) != steps or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    return h


def _check_dt(dt_s) -> float:
    dt = float(dt_s)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt_s must be a positive number of seconds, got {dt_s!r}")
    return dt


def _check_tracks(tracks, min_len: int) -> list[np.ndarray]:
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


def _sliding_windows(tracks: list[np.ndarray], length: int) -> np.ndarray:
    """All windows of ``length`` consecutive positions, stride 1: (W, length, 2)."""
    parts = [np.lib.stride_tricks.sliding_window_view(t, length, axis=0) for t in tracks if len(t) >= length]
    if not parts:
        raise ValueError(f"no track has the {length} positions needed to fit")
    # sliding_window_view puts the window axis last: (W, 2, length) -> (W, length, 2)
    return np.concatenate(parts).transpose(0, 2, 1).copy()


# --------------------------------------------------------------------------- constant velocity


class ConstantVelocity:
    """Constant-velocity forecast: the last displacement repeated.

    p(t + k·dt) = p(t) + k · (p(t) − p(t − dt)),  k = 1 … steps   [m]

    Needs two positions. Known to beat many learned models on real pedestrians
    (Schöller et al., RA-L 2020), hence the baseline and the fallback.
    """

    name = "constant_velocity"

    def __init__(self, dt_s: float = 0.4):
        self.dt_s = _check_dt(dt_s)

    @property
    def n_history(self) -> int:
        return 2

    def predict(self, history, steps: int = 10) -> np.ndarray:
        h = _check_history(history, 2, steps)
        v = h[..., -1, :] - h[..., -2, :]
        k = np.arange(1, int(steps) + 1, dtype=float)[:, None]
        return h[..., -1:, :] + k * v[..., None, :]


# --------------------------------------------------------------------------- thesis regression


class DifferentialRegression:
    """The thesis path predictor (seed ch. 5): recursive regression on position differences.

    Features of one sample: the last ``n_lags`` differences Δ = p(t) − p(t − dt) of one
    coordinate, plus a bias; target: the next difference. The ``n_lags + 1`` weights w are
    shared by x and y (each coordinate is one sample). The forecast is made recursively,
    ``steps`` differences one at a time, and the path rebuilt by cumulative sum from the
    current position.

    Cost and gradient (seed eq. 5.15), X the (N, n_lags + 1) design matrix, y the targets:

        J(w) = 1/(2N) Σ (X w − y)²,       ∂J/∂w_p = 1/N Σ (X w − y) X_p

    RMSprop (seed eqs. 5.16–5.19), g = ∇J(w):

        E[g²] ← γ E[g²] + (1 − γ) g²                 (γ = ``decay``)
        w ← w − η g / √(E[g²] + ε)                   (η = ``learning_rate``, ε = ``eps``)

    starting from random weights drawn from ``random_state``; full-batch, so J and ∇J are
    computed exactly from the sufficient statistics XᵀX, Xᵀy, yᵀy (the same sums, without
    touching the N rows per iteration). Stops when the best cost has not fallen by more
    than ``tol`` (relative) for ``n_iter_no_change`` iterations, or after ``max_iter``, and
    keeps the weights of the lowest cost seen.
    ``solver="lstsq"`` gives the closed-form minimiser of the same J.

    Learned state: ``coef_`` (n_lags + 1,) — lag weights oldest first, bias last (m per
    step); ``cost_history_`` (J after each iteration, m²; one entry for lstsq, the seed's
    Fig 5.6); ``n_iter_``; ``n_samples_``.
    """

    name = "differential_regression"

    def __init__(
        self,
        n_lags: int = 5,
        dt_s: float = 0.4,
        solver: str = "rmsprop",
        learning_rate: float = 1e-3,
        decay: float = 0.9,
        eps: float = 1e-8,
        max_iter: int = 20000,
        tol: float = 1e-7,
        random_state: int | None = 0,
        n_iter_no_change: int = 50,
    ):
        if int(n_lags) != n_lags or n_lags < 1:
            raise ValueError(f"n_lags must be a positive integer, got {n_lags!r}")
        if solver not in ("rmsprop", "lstsq"):
            raise ValueError(f"solver must be 'rmsprop' or 'lstsq', got {solver!r}")
        if not learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {learning_rate!r}")
        if not 0 <= decay < 1:
            raise ValueError(f"decay must be in [0, 1), got {decay!r}")
        if int(max_iter) != max_iter or max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
        self.n_lags = int(n_lags)
        self.dt_s = _check_dt(dt_s)
        self.solver = solver
        self.learning_rate = float(learning_rate)
        self.decay = float(decay)
        self.eps = float(eps)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.random_state = random_state
        self.n_iter_no_change = int(n_iter_no_change)
        self._path_cache: dict[int, np.ndarray] = {}

    @property
    def n_history(self) -> int:
        return self.n_lags + 1

    def _design(self, tracks) -> tuple[np.ndarray, np.ndarray]:
        tr = _check_tracks(tracks, self.n_lags + 2)
        d = [np.diff(t, axis=0) for t in tr]
        win = _sliding_windows(d, self.n_lags + 1)  # (W, n_lags + 1, 2) differences
        # x and y are separate samples sharing the weights
        lags = win[:, :-1, :].transpose(0, 2, 1).reshape(-1, self.n_lags)
        y = win[:, -1, :].reshape(-1)
        X = np.concatenate([lags, np.ones((len(lags), 1))], axis=1)
        return X, y

    def fit(self, tracks) -> DifferentialRegression:
        """Fit on ``tracks``: a list of (T_i, 2) position arrays sampled every ``dt_s``."""
        X, y = self._design(tracks)
        n = len(y)
        G = X.T @ X / n
        b = X.T @ y / n
        c = float(y @ y) / n

        def cost(w):
            return 0.5 * float(w @ G @ w - 2.0 * b @ w + c)

        if self.solver == "lstsq":
            w = np.linalg.lstsq(X, y, rcond=None)[0]
            history = [cost(w)]
            n_iter = 1
        else:
            rng = np.random.default_rng(self.random_state)
            w = rng.normal(0.0, 0.1, X.shape[1])
            Eg2 = np.zeros_like(w)
            history = []
            best = math.inf
            w_best = w
            since_best = 0
            n_iter = 0
            for n_iter in range(1, self.max_iter + 1):  # noqa: B007 (n_iter used after the loop)
                g = G @ w - b
                Eg2 = self.decay * Eg2 + (1.0 - self.decay) * g * g
                w = w - self.learning_rate * g / np.sqrt(Eg2 + self.eps)
                J = cost(w)
                history.append(J)
                if J < best:
                    w_best = w
                if J < best * (1.0 - self.tol):
                    since_best = 0
                else:
                    since_best += 1
                best = min(best, J)
                if since_best >= self.n_iter_no_change:
                    break
            # the iterate oscillates around the optimum at a scale set by η: keep the best one
            w = w_best
        self.coef_ = np.asarray(w, dtype=float)
        self.cost_history_ = np.asarray(history, dtype=float)
        self.n_iter_ = int(n_iter)
        self.n_samples_ = int(n)
        self._path_cache = {}
        return self

    def cost(self, tracks) -> float:
        """J(w) of eq. 5.15 on ``tracks`` with the fitted weights (m²)."""
        X, y = self._design(tracks)
        r = X @ self.coef_ - y
        return 0.5 * float(r @ r) / len(y)

    def _path_matrix(self, steps: int) -> np.ndarray:
        """(steps, n_lags + 1) matrix P with future offsets = P @ [Δ_oldest … Δ_last, 1].

        The recursion Δ(t+1) = Σ w_i Δ(t−n+i) + w_bias is linear in the observed
        differences, so the whole path is one matrix product (no loop at predict time).
        """
        m = self._path_cache.get(steps)
        if m is None:
            n = self.n_lags
            w = self.coef_
            # rows: each difference as a combination of [Δ_1 … Δ_n, 1]
            rows = [np.eye(n + 1)[i] for i in range(n)]
            fut = []
            for _ in range(steps):
                nxt = sum(w[i] * rows[-n + i] for i in range(n)) + w[n] * np.eye(n + 1)[n]
                rows.append(nxt)
                fut.append(nxt)
            m = np.cumsum(np.array(fut), axis=0)
            self._path_cache[steps] = m
        return m

    def predict(self, history, steps: int = 10) -> np.ndarray:
        if not hasattr(self, "coef_"):
            raise RuntimeError("DifferentialRegression is not fitted: call fit() or load_predictor()")
        h = _check_history(history, self.n_history, steps)
        P = self._path_matrix(int(steps))
        d = np.diff(h[..., -self.n_history :, :], axis=-2)  # (..., n_lags, 2)
        off = P[:, :-1] @ d + P[:, -1:]
        return h[..., -1:, :] + off


# --------------------------------------------------------------------------- improved model


def _hat_basis(x: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """Piecewise-linear 'hat' functions of x on ``knots`` (a partition of unity), (..., K)."""
    xc = np.clip(x, knots[0], knots[-1])[..., None]
    lo = knots[:-1]
    width = np.diff(knots)
    # fraction of the way through each interval, 0 left of it and 1 right of it
    t = np.clip((xc - lo) / width, 0.0, 1.0)  # (..., K-1)
    out = np.empty(x.shape + (len(knots),))
    out[..., 0] = 1.0 - t[..., 0]
    out[..., 1:-1] = t[..., :-1] - t[..., 1:]
    out[..., -1] = t[..., -1]
    return out


def _hat_mix(blocks: np.ndarray, knots: tuple[float, ...], x: float, skip_first: bool = False):
    """Σ_b hat_b(x)·blocks[b] for a scalar x (two neighbouring blocks at most). With
    ``skip_first`` blocks[0] is a placeholder: the first hat contributes nothing."""
    if x <= knots[0]:
        i, t = 0, 0.0
    elif x >= knots[-1]:
        i, t = len(knots) - 2, 1.0
    else:
        i = bisect.bisect_right(knots, x) - 1
        t = (x - knots[i]) / (knots[i + 1] - knots[i])
    lo = 0.0 if (skip_first and i == 0) else 1.0 - t
    if t == 0.0:
        return lo * blocks[i]
    if lo == 0.0:
        return t * blocks[i + 1]
    return lo * blocks[i] + t * blocks[i + 1]


class DirectHeadingRegression:
    """Direct multi-horizon regression in the heading frame, weighted by track jitter and speed.

    The improved deterministic predictor of issue 5. From the last ``n_lags`` position
    differences Δ_i (m per step), with û the heading of the last difference (x axis of the
    walker's frame, y to its left) and R the rotation into that frame:

        j = mean_i |Δ_i − Δ_(i−1)|                    (track jitter, m per step)
        v = |Δ_last| / dt                             (speed, m/s)
        φ_b(j) = hat functions on ``jitter_knots_m``  (Σ_b φ_b = 1)
        ψ_c(v) = hat functions on ``speed_knots_mps`` (Σ_c ψ_c = 1; none if None)
        offset_k = Rᵀ Σ_i [Σ_b φ_b(j) W[b, i, k] + Σ_(c≥1) ψ_c(v) V[c, i, k]] · R Δ_i
        p(t + k·dt) = p(t) + offset_k,   k = 1 … horizon

    (ψ_0 is left out: with it the two partitions of unity would be collinear.) The speed bins
    are the "damping learned per speed". W and V hold a 2×2 block per bin, lag and horizon
    (no bias: the forecast is equivariant to translation and rotation, and mirrored tracks
    are added when fitting so that it is left/right symmetric too). Each horizon is fitted
    directly (not recursively), minimising the mean L2 error Σ |p̂ − p| (the ADE/FDE
    criterion, not its square) by iteratively reweighted least squares (``irls_iter``
    rounds, weights 1/max(e, ``irls_floor_m``)), with a tiny ``ridge`` for conditioning.

    Why the jitter bins: hand-annotated tracks (ETH/BIWI) are 3–4× more jittery than the
    spline-smoothed UCY ones; on jittery tracks the best velocity estimate averages several
    differences, on smooth ones it is the last one. Training data is mostly smooth, so the
    observed part of each training window is also copied with Gaussian noise of each std in
    ``noise_aug_m`` (m, per axis) to teach the jittery regime.

    The speed bins let the fit damp (or not) the extrapolation by how fast the walker goes;
    they were kept because they improved the validation splits (``bench/RESULTS.md``).
    Defaults were chosen on the ETH/UCY val splits (mean over files), not on test.

    Beyond ``horizon`` steps the forecast continues at the last predicted velocity.
    Learned state: ``coef_`` (n_bins · n_lags · 2, horizon, 2); ``n_samples_``.
    """

    name = "direct_heading_regression"

    def __init__(
        self,
        n_lags: int = 7,
        horizon: int = 12,
        dt_s: float = 0.4,
        jitter_knots_m: tuple[float, ...] = (0.0, 0.03, 0.06, 0.12, 0.25),
        noise_aug_m: tuple[float, ...] = (0.0, 0.03, 0.06),
        irls_iter: int = 2,
        ridge: float = 1e-6,
        random_state: int | None = 0,
        irls_floor_m: float = 0.05,
        speed_knots_mps: tuple[float, ...] | None = (0.0, 0.5, 1.0, 1.5, 2.5),
    ):
        if int(n_lags) != n_lags or n_lags < 2:
            raise ValueError(f"n_lags must be an integer >= 2, got {n_lags!r}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        knots = np.asarray(jitter_knots_m, dtype=float)
        if knots.ndim != 1 or len(knots) < 2 or np.any(np.diff(knots) <= 0):
            raise ValueError(f"jitter_knots_m must be >= 2 increasing values, got {jitter_knots_m!r}")
        if speed_knots_mps is not None:
            sk = np.asarray(speed_knots_mps, dtype=float)
            if sk.ndim != 1 or len(sk) < 2 or np.any(np.diff(sk) <= 0):
                raise ValueError(
                    f"speed_knots_mps must be None or >= 2 increasing values, got {speed_knots_mps!r}"
                )
            speed_knots_mps = tuple(float(k) for k in sk)
        if any(s < 0 for s in noise_aug_m) or len(noise_aug_m) == 0:
            raise ValueError(f"noise_aug_m must be non-empty and >= 0, got {noise_aug_m!r}")
        self.n_lags = int(n_lags)
        self.horizon = int(horizon)
        self.dt_s = _check_dt(dt_s)
        self.jitter_knots_m = tuple(float(k) for k in knots)
        self.noise_aug_m = tuple(float(s) for s in noise_aug_m)
        self.irls_iter = int(irls_iter)
        self.ridge = float(ridge)
        self.random_state = random_state
        self.irls_floor_m = float(irls_floor_m)
        self.speed_knots_mps = speed_knots_mps

    SETTINGS = ("n_lags", "horizon", "dt_s", "jitter_knots_m", "noise_aug_m", "irls_iter", "ridge",
                "random_state", "irls_floor_m", "speed_knots_mps")

    def linear_settings(self) -> dict[str, Any]:
        """The constructor settings of the linear model (``SETTINGS``), by name."""
        return {k: getattr(self, k) for k in DirectHeadingRegression.SETTINGS}

    @property
    def n_bins(self) -> int:
        """Blocks of 2·n_lags features: jitter bins, plus speed bins after the first."""
        return len(self.jitter_knots_m) + (len(self.speed_knots_mps) - 1 if self.speed_knots_mps else 0)

    @property
    def n_history(self) -> int:
        return self.n_lags + 1

    def _features(self, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, n_history, 2) positions -> features (N, F), heading cos, sin (N,)."""
        d = h[:, 1:, :] - h[:, :-1, :]  # (N, n_lags, 2)
        last = d[:, -1, :]
        nrm = np.sqrt(last[:, 0] ** 2 + last[:, 1] ** 2)
        ok = nrm > 1e-9
        safe = np.where(ok, nrm, 1.0)
        c = np.where(ok, last[:, 0] / safe, 1.0)
        s = np.where(ok, last[:, 1] / safe, 0.0)
        rx = c[:, None] * d[:, :, 0] + s[:, None] * d[:, :, 1]
        ry = -s[:, None] * d[:, :, 0] + c[:, None] * d[:, :, 1]
        dr = np.stack([rx, ry], axis=-1).reshape(len(h), -1)  # (N, 2·n_lags)
        dd = d[:, 1:, :] - d[:, :-1, :]
        jit = np.sqrt(dd[..., 0] ** 2 + dd[..., 1] ** 2).mean(axis=1)
        phi = _hat_basis(jit, np.asarray(self.jitter_knots_m))  # (N, B)
        if self.speed_knots_mps:
            psi = _hat_basis(nrm / self.dt_s, np.asarray(self.speed_knots_mps))[:, 1:]
            phi = np.concatenate([phi, psi], axis=1)
        X = (phi[:, :, None] * dr[:, None, :]).reshape(len(h), -1)
        return X, c, s

    def fit(self, tracks) -> DirectHeadingRegression:
        """Fit on ``tracks``: a list of (T_i, 2) arrays sampled every ``dt_s``; every window
        of n_history + horizon consecutive positions (stride 1) is one sample."""
        tr = _check_tracks(tracks, self.n_history + self.horizon)
        return self.fit_windows(_sliding_windows(tr, self.n_history + self.horizon))

    def fit_windows(self, windows) -> DirectHeadingRegression:
        """Fit on windows (W, n_history + horizon, 2): observed part first, then the future."""
        w = np.asarray(windows, dtype=float)
        need = self.n_history + self.horizon
        if w.ndim != 3 or w.shape[1] != need or w.shape[2] != 2:
            raise ValueError(f"windows must have shape (W, {need}, 2), got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError("windows hold non-finite positions")
        rng = np.random.default_rng(self.random_state)
        obs_all, fut_all = [], []
        n_obs = self.n_history
        for sigma in self.noise_aug_m:
            obs = w[:, :n_obs].copy()
            if sigma > 0:
                obs += rng.normal(0.0, sigma, obs.shape)
            obs_all.append(obs)
            fut_all.append(w[:, n_obs:] - obs[:, -1:, :])
        obs = np.concatenate(obs_all)
        fut = np.concatenate(fut_all)
        X, c, s = self._features(obs)
        # targets in the heading frame
        Y = np.stack(
            [
                c[:, None] * fut[..., 0] + s[:, None] * fut[..., 1],
                -s[:, None] * fut[..., 0] + c[:, None] * fut[..., 1],
            ],
            axis=-1,
        )  # (N, K, 2)
        n, nf = X.shape
        # The mirror image (y -> -y) of every sample is added too, for left/right symmetry.
        # Mirroring negates the heading-frame y components of features and targets and leaves
        # the jitter alone, so its normal equations are S·A·S and S·B·[1, -1] with S = ±1 per
        # feature: the mirrored copies need no rows of their own (half the fitting cost), and
        # their IRLS weights equal the originals' because the solution is symmetric.
        S = np.tile([1.0, -1.0], nf // 2)
        flip_out = np.array([1.0, -1.0])
        weights = np.ones((n, self.horizon))
        eye = np.eye(nf)
        coef = np.zeros((nf, self.horizon, 2))
        for _ in range(self.irls_iter + 1):
            for k in range(self.horizon):
                sw = np.sqrt(weights[:, k])[:, None]
                Xw = X * sw
                G = Xw.T @ Xw
                B = Xw.T @ (Y[:, k, :] * sw)
                A = G + S[:, None] * G * S[None, :] + 2.0 * self.ridge * weights[:, k].sum() * eye
                coef[:, k, :] = np.linalg.solve(A, B + S[:, None] * B * flip_out)
            err = np.linalg.norm((X @ coef.reshape(nf, -1)).reshape(Y.shape) - Y, axis=-1)
            weights = 1.0 / np.maximum(err, self.irls_floor_m)
        self.coef_ = coef
        self.n_samples_ = int(len(w))
        return self

    def _predict_one(self, h: np.ndarray, steps: int) -> np.ndarray:
        """Same forecast as the batched path for one (H, 2) history, with few numpy calls:
        the control loop predicts one human per tick, and at this size numpy's per-call
        overhead, not arithmetic, is the cost, so the 2·n_lags scalars are done in Python."""
        pts = h[-self.n_history :].tolist()
        d = [(b[0] - a[0], b[1] - a[1]) for a, b in zip(pts[:-1], pts[1:], strict=True)]
        dx, dy = d[-1]
        nrm = math.hypot(dx, dy)
        c, s = (dx / nrm, dy / nrm) if nrm > 1e-9 else (1.0, 0.0)
        jit = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(d[:-1], d[1:], strict=True)) / (
            len(d) - 1
        )
        dr = []
        for ex, ey in d:
            dr.append(c * ex + s * ey)
            dr.append(c * ey - s * ex)
        off = self._one_offsets(dr, jit, nrm, steps).reshape(steps, 2)
        return off @ np.array([[c, s], [-s, c]]) + h[-1]

    def _one_offsets(self, dr: list, jit: float, nrm: float, steps: int) -> np.ndarray:
        """Heading-frame offsets (2·steps,) of one human from its 2·n_lags heading-frame
        differences ``dr`` (x, y interleaved), jitter and last-step length (m)."""
        per_bin = self._per_bin()
        nj = len(self.jitter_knots_m)
        W = _hat_mix(per_bin[:nj], self.jitter_knots_m, jit)
        if self.speed_knots_mps:
            knots = self.speed_knots_mps
            # the first speed bin has no block of its own (see the docstring)
            W = W + _hat_mix(per_bin[nj - 1 :], knots, nrm / self.dt_s, skip_first=True)
        return np.array(dr) @ W[:, : 2 * steps]

    def _per_bin(self) -> np.ndarray:
        """coef_ as (n_bins, 2·n_lags, 2·horizon), cached for the one-human path."""
        cache = getattr(self, "_per_bin_cache", None)
        if cache is None or cache[0] is not self.coef_:
            cache = (self.coef_, self.coef_.reshape(self.n_bins, 2 * self.n_lags, 2 * self.horizon))
            self._per_bin_cache = cache
        return cache[1]

    def _batch_offsets(self, hh: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Heading-frame offsets (N, 2·k) of histories (N, n_history, 2), heading cos, sin."""
        X, c, s = self._features(hh)
        return X @ self.coef_[:, :k, :].reshape(X.shape[1], -1), c, s

    def predict(self, history, steps: int = 10) -> np.ndarray:
        if not hasattr(self, "coef_"):
            raise RuntimeError(f"{type(self).__name__} is not fitted: call fit() or load_predictor()")
        h = _check_history(history, self.n_history, steps)
        steps = int(steps)
        if h.ndim == 2 and steps <= self.horizon:
            return self._predict_one(h, steps)
        lead = h.shape[:-2]
        hh = h[..., -self.n_history :, :].reshape(-1, self.n_history, 2)
        k = min(steps, self.horizon)
        off, c, s = self._batch_offsets(hh, k)
        ox = off[:, 0::2]
        oy = off[:, 1::2]
        wx = c[:, None] * ox - s[:, None] * oy
        wy = s[:, None] * ox + c[:, None] * oy
        out = np.stack([wx, wy], axis=-1) + hh[:, -1:, :]
        if steps > k:
            prev = out[:, -2, :] if k > 1 else hh[:, -1, :]
            v = out[:, -1, :] - prev
            extra = out[:, -1:, :] + np.arange(1, steps - k + 1)[:, None] * v[:, None, :]
            out = np.concatenate([out, extra], axis=1)
        return out.reshape(lead + (steps, 2))


class DirectHeadingMLP(DirectHeadingRegression):
    """:class:`DirectHeadingRegression` plus a small residual MLP: the shipped improved model.

    The linear model is fitted first, exactly as in the parent class (same settings, same
    ``coef_``). A one-hidden-layer network then learns what it leaves over, in the same
    heading frame:

        z = [R Δ_1 … R Δ_last without its (always 0) y, log(j + 0.01 m)]    (2·n_lags inputs)
        r = W₂ᵀ tanh(W₁ᵀ (z − μ)/σ + b₁) + b₂                             (2·horizon outputs)
        offset_k = Rᵀ (linear offset_k + r_k)

    with μ, σ the training mean and spread of z. It is trained by Adam (``mlp_lr``, cosine
    decay to 0 over ``mlp_epochs`` passes, minibatches of ``mlp_batch``, W₂ starting at 0 so
    training starts from the linear forecast) on the mean L2 error over the horizon (the ADE
    criterion), on fresh augmented copies of the training windows every pass: each window's
    observed part gets Gaussian noise of one std drawn from ``noise_aug_m``, and half of
    them are mirrored (y → −y), so the net sees the jittery regime and left/right symmetry
    as the linear fit does. Seeded by ``random_state``. ``mlp_ensemble`` nets are trained
    from different random starts and averaged; their mean is itself one net with
    ``mlp_ensemble · mlp_hidden`` hidden units (outputs scaled by 1/mlp_ensemble), which is
    how it is stored and evaluated, so averaging costs no extra call.

    Inputs are rotation and translation invariant (heading frame), so the forecast stays
    equivariant to both. Settings (``mlp_hidden``, ``mlp_epochs``, ``mlp_lr``,
    ``mlp_ensemble``) were chosen on the ETH/UCY val splits (mean over files), not on test;
    see ``bench/RESULTS.md``.
    The one-human path costs a few µs more than the linear model: two small products.

    Learned state: ``coef_`` (as the parent); with H = mlp_ensemble · mlp_hidden,
    ``mlp_W1_`` (2·n_lags, H), ``mlp_b1_`` (H,), ``mlp_W2_`` (H, 2·horizon), ``mlp_b2_``
    (2·horizon,); ``mlp_mean_`` and ``mlp_scale_`` (2·n_lags,); ``mlp_loss_`` (mean L2 error
    per pass and net, m; not saved).
    """

    name = "direct_heading_mlp"
    JITTER_OFFSET_M = 0.01  # inside the log of the jitter input

    def __init__(
        self,
        *,
        mlp_hidden: int = 64,
        mlp_epochs: int = 60,
        mlp_lr: float = 3e-3,
        mlp_batch: int = 256,
        mlp_ensemble: int = 3,
        **linear_settings: Any,
    ):
        # the linear model's settings and defaults are the parent's (DirectHeadingRegression.SETTINGS)
        super().__init__(**linear_settings)
        for key, val in (
            ("mlp_hidden", mlp_hidden),
            ("mlp_epochs", mlp_epochs),
            ("mlp_batch", mlp_batch),
            ("mlp_ensemble", mlp_ensemble),
        ):
            if int(val) != val or val < 1:
                raise ValueError(f"{key} must be a positive integer, got {val!r}")
        if not (math.isfinite(float(mlp_lr)) and mlp_lr > 0):
            raise ValueError(f"mlp_lr must be > 0, got {mlp_lr!r}")
        self.mlp_hidden = int(mlp_hidden)
        self.mlp_epochs = int(mlp_epochs)
        self.mlp_lr = float(mlp_lr)
        self.mlp_batch = int(mlp_batch)
        self.mlp_ensemble = int(mlp_ensemble)

    def _mlp_inputs(self, h: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(N, n_history, 2) positions and their heading -> raw MLP inputs z (N, 2·n_lags)."""
        d = h[:, 1:, :] - h[:, :-1, :]
        rx = c[:, None] * d[:, :, 0] + s[:, None] * d[:, :, 1]
        ry = -s[:, None] * d[:, :, 0] + c[:, None] * d[:, :, 1]
        dr = np.stack([rx, ry], axis=-1).reshape(len(h), -1)[:, :-1]
        dd = d[:, 1:, :] - d[:, :-1, :]
        jit = np.sqrt(dd[..., 0] ** 2 + dd[..., 1] ** 2).mean(axis=1)
        return np.concatenate([dr, np.log(jit + self.JITTER_OFFSET_M)[:, None]], axis=1)

    def fit_windows(self, windows) -> DirectHeadingMLP:
        """Fit the linear model, then the residual MLP, on windows (W, n_history + horizon, 2)."""
        super().fit_windows(windows)
        w = np.asarray(windows, dtype=float)
        rng = np.random.default_rng(None if self.random_state is None else self.random_state + 1)
        n_obs, K = self.n_history, self.horizon
        sigmas = np.asarray(self.noise_aug_m)

        def augmented():
            obs = (
                w[:, :n_obs]
                + rng.normal(0.0, 1.0, (len(w), n_obs, 2))
                * sigmas[rng.integers(0, len(sigmas), len(w))][:, None, None]
            )
            fut = w[:, n_obs:].copy()
            flip = rng.random(len(w)) < 0.5
            obs[flip, :, 1] *= -1.0
            fut[flip, :, 1] *= -1.0
            lin, c, s = DirectHeadingRegression._batch_offsets(self, obs, K)
            rel = fut - obs[:, -1:, :]
            y = np.stack(
                [
                    c[:, None] * rel[..., 0] + s[:, None] * rel[..., 1],
                    c[:, None] * rel[..., 1] - s[:, None] * rel[..., 0],
                ],
                axis=-1,
            ).reshape(len(w), -1)
            return self._mlp_inputs(obs, c, s), y - lin

        z, _ = augmented()
        mean = z.mean(axis=0)
        scale = z.std(axis=0) + 1e-6
        nz, H = z.shape[1], self.mlp_hidden
        members, losses = [], []
        for _member in range(self.mlp_ensemble):
            params = [
                rng.normal(0.0, 1.0 / math.sqrt(nz), (nz, H)),
                np.zeros(H),
                np.zeros((H, 2 * K)),
                np.zeros(2 * K),
            ]
            m1 = [np.zeros_like(p) for p in params]
            m2 = [np.zeros_like(p) for p in params]
            beta1, beta2, t = 0.9, 0.999, 0
            for ep in range(self.mlp_epochs):
                z, r = augmented()
                z = (z - mean) / scale
                lr = self.mlp_lr * 0.5 * (1.0 + math.cos(math.pi * ep / self.mlp_epochs))
                order = rng.permutation(len(z))
                total = 0.0
                for i in range(0, len(z), self.mlp_batch):
                    idx = order[i : i + self.mlp_batch]
                    zb, rb = z[idx], r[idx]
                    W1, b1, W2, b2 = params
                    hid = np.tanh(zb @ W1 + b1)
                    e = (hid @ W2 + b2 - rb).reshape(len(zb), K, 2)
                    nrm = np.sqrt(e[..., 0] ** 2 + e[..., 1] ** 2 + 1e-6)
                    total += float(nrm.sum())
                    g = (e / nrm[..., None]).reshape(len(zb), -1) / (len(zb) * K)
                    ga = (g @ W2.T) * (1.0 - hid * hid)
                    grads = [zb.T @ ga, ga.sum(axis=0), hid.T @ g, g.sum(axis=0)]
                    t += 1
                    for j, (p, gj) in enumerate(zip(params, grads, strict=True)):
                        m1[j] = beta1 * m1[j] + (1.0 - beta1) * gj
                        m2[j] = beta2 * m2[j] + (1.0 - beta2) * gj * gj
                        p -= lr * (m1[j] / (1.0 - beta1**t)) / (np.sqrt(m2[j] / (1.0 - beta2**t)) + 1e-8)
                losses.append(total / (len(z) * K))
            members.append(params)
        # the ensemble mean is itself one net: hidden units side by side, outputs averaged
        n = self.mlp_ensemble
        params = [
            np.concatenate([p[0] for p in members], axis=1),
            np.concatenate([p[1] for p in members]),
            np.concatenate([p[2] for p in members], axis=0) / n,
            np.mean([p[3] for p in members], axis=0),
        ]
        self.mlp_W1_, self.mlp_b1_, self.mlp_W2_, self.mlp_b2_ = params
        self.mlp_mean_, self.mlp_scale_ = mean, scale
        self.mlp_loss_ = np.asarray(losses)
        return self

    def linear_part(self) -> DirectHeadingRegression:
        """The fitted linear model alone (shares ``coef_``): the forecast without the MLP."""
        if not hasattr(self, "coef_"):
            raise RuntimeError("DirectHeadingMLP is not fitted: call fit() or load_predictor()")
        lin = DirectHeadingRegression(**self.linear_settings())
        lin.coef_ = self.coef_
        if hasattr(self, "n_samples_"):
            lin.n_samples_ = self.n_samples_
        return lin

    def _mlp_folded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(W₁/σ, b₁ − (μ/σ)·W₁, W₂, b₂): the standardisation folded in, cached."""
        cache = getattr(self, "_mlp_cache", None)
        if cache is None or cache[0] is not self.mlp_W1_:
            W1 = self.mlp_W1_ / self.mlp_scale_[:, None]
            b1 = self.mlp_b1_ - (self.mlp_mean_ / self.mlp_scale_) @ self.mlp_W1_
            cache = (self.mlp_W1_, (W1, b1, self.mlp_W2_, self.mlp_b2_))
            self._mlp_cache = cache
        return cache[1]

    def _one_offsets(self, dr: list, jit: float, nrm: float, steps: int) -> np.ndarray:
        W1, b1, W2, b2 = self._mlp_folded()
        z = dr[:-1]
        z.append(math.log(jit + self.JITTER_OFFSET_M))
        hid = np.tanh(np.array(z) @ W1 + b1)
        res = hid @ W2[:, : 2 * steps] + b2[: 2 * steps]
        return super()._one_offsets(dr, jit, nrm, steps) + res

    def _batch_offsets(self, hh: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        off, c, s = super()._batch_offsets(hh, k)
        W1, b1, W2, b2 = self._mlp_folded()
        hid = np.tanh(self._mlp_inputs(hh, c, s) @ W1 + b1)
        return off + hid @ W2[:, : 2 * k] + b2[: 2 * k], c, s

    def predict(self, history, steps: int = 10) -> np.ndarray:
        if not hasattr(self, "mlp_W1_"):
            raise RuntimeError("DirectHeadingMLP is not fitted: call fit() or load_predictor()")
        return super().predict(history, steps)


# --------------------------------------------------------------------------- save / load

_MODELS = {
    "ConstantVelocity": ConstantVelocity,
    "DifferentialRegression": DifferentialRegression,
    "DirectHeadingRegression": DirectHeadingRegression,
    "DirectHeadingMLP": DirectHeadingMLP,
}
_MLP_WEIGHTS = ("mlp_W1", "mlp_b1", "mlp_W2", "mlp_b2", "mlp_mean", "mlp_scale")


def predictor_to_dict(model, trained_on: Any = None) -> dict:
    """The JSON-ready description of a predictor: type, settings, weights, ``dt_s``, provenance."""
    kind = type(model).__name__
    if kind not in _MODELS:
        raise TypeError(f"cannot save a {kind}; known predictors: {sorted(_MODELS)}")
    doc: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "model": kind,
        "dt_s": model.dt_s,
    }
    if isinstance(model, DifferentialRegression):
        if not hasattr(model, "coef_"):
            raise ValueError("cannot save an unfitted DifferentialRegression")
        doc["params"] = {"n_lags": model.n_lags, "solver": model.solver}
        doc["weights"] = {"coef": model.coef_.tolist()}
        doc["fit"] = {"n_iter": model.n_iter_, "final_cost_m2": float(model.cost_history_[-1])}
    elif isinstance(model, DirectHeadingRegression):
        if not hasattr(model, "coef_"):
            raise ValueError("cannot save an unfitted DirectHeadingRegression")
        settings = model.linear_settings()
        del settings["dt_s"]  # stored once, at the top
        doc["params"] = {k: list(v) if isinstance(v, tuple) else v for k, v in settings.items()}
        doc["fit"] = {"n_windows": getattr(model, "n_samples_", None)}
        doc["weights"] = {"coef": model.coef_.tolist()}
        if isinstance(model, DirectHeadingMLP):
            if not hasattr(model, "mlp_W1_"):
                raise ValueError("cannot save an unfitted DirectHeadingMLP")
            doc["params"].update(
                {
                    "mlp_hidden": model.mlp_hidden,
                    "mlp_epochs": model.mlp_epochs,
                    "mlp_lr": model.mlp_lr,
                    "mlp_batch": model.mlp_batch,
                    "mlp_ensemble": model.mlp_ensemble,
                }
            )
            loss = getattr(model, "mlp_loss_", None)
            doc["fit"]["mlp_final_loss_m"] = float(loss[-1]) if loss is not None and len(loss) else None
            for key in _MLP_WEIGHTS:
                doc["weights"][key] = getattr(model, f"{key}_").tolist()
    else:
        doc["params"] = {}
        doc["weights"] = {}
    doc["trained_on"] = trained_on if trained_on is not None else getattr(model, "trained_on_", None)
    order = ("format", "version", "model", "dt_s", "trained_on", "params", "fit", "weights")
    return {k: doc[k] for k in order if k in doc}


def predictor_from_dict(doc: dict, source: str = "predictor file"):
    """Inverse of :func:`predictor_to_dict`; a bad document raises ValueError naming the key."""

    def need(d, key, where):
        if not isinstance(d, dict) or key not in d:
            raise ValueError(f"{source}: missing key '{where}{key}'")
        return d[key]

    if need(doc, "format", "") != FORMAT_NAME:
        raise ValueError(f"{source}: key 'format' must be {FORMAT_NAME!r}, got {doc['format']!r}")
    if need(doc, "version", "") != FORMAT_VERSION:
        raise ValueError(f"{source}: key 'version' must be {FORMAT_VERSION}, got {doc['version']!r}")
    kind = need(doc, "model", "")
    if kind not in _MODELS:
        raise ValueError(f"{source}: key 'model' is {kind!r}; known: {sorted(_MODELS)}")
    try:
        dt_s = _check_dt(need(doc, "dt_s", ""))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: key 'dt_s': {exc}") from None
    params = need(doc, "params", "")
    weights = need(doc, "weights", "")
    try:
        if kind == "ConstantVelocity":
            model = ConstantVelocity(dt_s=dt_s)
        elif kind == "DifferentialRegression":
            model = DifferentialRegression(
                n_lags=need(params, "n_lags", "params."), dt_s=dt_s, solver=params.get("solver", "lstsq")
            )
            coef = np.asarray(need(weights, "coef", "weights."), dtype=float)
            if coef.shape != (model.n_lags + 1,):
                raise ValueError(
                    f"key 'weights.coef' must have {model.n_lags + 1} values, got shape {coef.shape}"
                )
            model.coef_ = coef
            model.cost_history_ = np.asarray([doc.get("fit", {}).get("final_cost_m2", np.nan)])
            model.n_iter_ = int(doc.get("fit", {}).get("n_iter", 0))
        else:
            extra = {}
            if kind == "DirectHeadingMLP":
                extra = {
                    "mlp_hidden": need(params, "mlp_hidden", "params."),
                    "mlp_epochs": params.get("mlp_epochs", 60),
                    "mlp_lr": params.get("mlp_lr", 3e-3),
                    "mlp_batch": params.get("mlp_batch", 256),
                    "mlp_ensemble": params.get("mlp_ensemble", 1),
                }
            model = _MODELS[kind](
                **extra,
                n_lags=need(params, "n_lags", "params."),
                horizon=need(params, "horizon", "params."),
                dt_s=dt_s,
                jitter_knots_m=tuple(need(params, "jitter_knots_m", "params.")),
                noise_aug_m=tuple(params.get("noise_aug_m", (0.0,))),
                irls_iter=params.get("irls_iter", 2),
                ridge=params.get("ridge", 1e-6),
                irls_floor_m=params.get("irls_floor_m", 0.05),
                random_state=params.get("random_state", 0),
                speed_knots_mps=params.get("speed_knots_mps"),
            )
            coef = np.asarray(need(weights, "coef", "weights."), dtype=float)
            nf = model.n_bins * model.n_lags * 2
            if coef.shape != (nf, model.horizon, 2):
                raise ValueError(
                    f"key 'weights.coef' must have shape {(nf, model.horizon, 2)}, got {coef.shape}"
                )
            model.coef_ = coef
            if kind == "DirectHeadingMLP":
                nz, K2 = 2 * model.n_lags, 2 * model.horizon
                H = model.mlp_hidden * model.mlp_ensemble
                shapes = {
                    "mlp_W1": (nz, H),
                    "mlp_b1": (H,),
                    "mlp_W2": (H, K2),
                    "mlp_b2": (K2,),
                    "mlp_mean": (nz,),
                    "mlp_scale": (nz,),
                }
                for key in _MLP_WEIGHTS:
                    a = np.asarray(need(weights, key, "weights."), dtype=float)
                    if a.shape != shapes[key]:
                        raise ValueError(f"key 'weights.{key}' must have shape {shapes[key]}, got {a.shape}")
                    if not np.all(np.isfinite(a)) or (key == "mlp_scale" and np.any(a <= 0)):
                        raise ValueError(f"key 'weights.{key}' holds non-finite or invalid values")
                    setattr(model, f"{key}_", a)
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(source) else f"{source}: {msg}") from None
    if "coef_" in vars(model) and not np.all(np.isfinite(model.coef_)):
        raise ValueError(f"{source}: key 'weights.coef' holds non-finite values")
    model.trained_on_ = doc.get("trained_on")
    return model


def save_predictor(model, path, trained_on: Any = None) -> Path:
    """Write ``model`` to a JSON file at ``path`` (see :func:`predictor_to_dict`)."""
    doc = predictor_to_dict(model, trained_on)
    weights = doc.pop("weights")
    # readable header, weights last and compact (one line each) so the file stays small
    head = json.dumps(doc, indent=1)[:-2]
    body = ",\n".join(
        f"  {json.dumps(k)}: {json.dumps(v, separators=(',', ':'))}" for k, v in weights.items()
    )
    p = Path(path)
    p.write_text(
        f'{head},\n "weights": {{\n{body}\n }}\n}}\n' if body else f'{head},\n "weights": {{}}\n}}\n'
    )
    return p


def load_predictor(path=None):
    """Load a predictor file; ``None`` loads the shipped default (``predictor_default.json``)."""
    if path is None:
        from importlib import resources

        res = resources.files("asfm.daemon.model").joinpath(DEFAULT_WEIGHTS_FILE)
        source = f"shipped {DEFAULT_WEIGHTS_FILE}"
        text = res.read_text()
    else:
        source = str(path)
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ValueError(f"{source}: cannot read predictor file: {exc.strerror}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}: not valid JSON ({exc})") from None
    return predictor_from_dict(doc, source)
