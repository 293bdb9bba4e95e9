"""The two reference predictors (pure numpy, no I/O).

- :class:`ConstantVelocity`: the last displacement repeated (the strong baseline, the fallback).
- :class:`DifferentialRegression`: the thesis model (seed ch. 5), a recursive linear
  regression on the last ``n_lags`` position differences, fitted by RMSprop
  (:func:`.training.rmsprop_least_squares`) or least squares.

Both follow the predictor interface of :mod:`asfm.daemon.model.predictor`.
"""

from __future__ import annotations

import numpy as np

from .common import check_dt, check_history, check_tracks, sliding_windows
from .training import quadratic_cost, rmsprop_least_squares


class ConstantVelocity:
    """Constant-velocity forecast: the last displacement repeated.

    p(t + k·dt) = p(t) + k · (p(t) − p(t − dt)),  k = 1 … steps   [m]

    Needs two positions. Known to beat many learned models on real pedestrians
    (Schöller et al., RA-L 2020), hence the baseline and the fallback.
    """

    name = "constant_velocity"

    def __init__(self, dt_s: float = 0.4):
        self.dt_s = check_dt(dt_s)

    @property
    def n_history(self) -> int:
        return 2

    def predict(self, history, steps: int = 10) -> np.ndarray:
        h = check_history(history, 2, steps)
        v = h[..., -1, :] - h[..., -2, :]
        k = np.arange(1, int(steps) + 1, dtype=float)[:, None]
        return h[..., -1:, :] + k * v[..., None, :]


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
        self.dt_s = check_dt(dt_s)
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
        tr = check_tracks(tracks, self.n_lags + 2)
        d = [np.diff(t, axis=0) for t in tr]
        win = sliding_windows(d, self.n_lags + 1)  # (W, n_lags + 1, 2) differences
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
        if self.solver == "lstsq":
            w = np.linalg.lstsq(X, y, rcond=None)[0]
            history = [quadratic_cost(G, b, c, w)]
            n_iter = 1
        else:
            rng = np.random.default_rng(self.random_state)
            w, history, n_iter = rmsprop_least_squares(
                G,
                b,
                c,
                rng.normal(0.0, 0.1, X.shape[1]),
                learning_rate=self.learning_rate,
                decay=self.decay,
                eps=self.eps,
                max_iter=self.max_iter,
                tol=self.tol,
                n_iter_no_change=self.n_iter_no_change,
            )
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
        h = check_history(history, self.n_history, steps)
        P = self._path_matrix(int(steps))
        d = np.diff(h[..., -self.n_history :, :], axis=-2)  # (..., n_lags, 2)
        off = P[:, :-1] @ d + P[:, -1:]
        return h[..., -1:, :] + off
