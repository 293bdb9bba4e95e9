"""The heading-frame predictors (pure numpy, no I/O).

- :class:`DirectHeadingRegression`: a direct multi-horizon linear regression in the walker's
  heading frame whose weights depend on how jittery the track is and how fast it goes,
  fitted by :func:`.training.irls_mirrored`.
- :class:`DirectHeadingMLP`: the same linear model plus a small residual MLP (one hidden
  layer, three nets averaged, :func:`.training.adam_residual_mlp`): the shipped default.

Both follow the predictor interface of :mod:`asfm.daemon.model.predictor` (figures:
``bench/RESULTS.md``, "Path prediction").
"""

from __future__ import annotations

import bisect
import math
from typing import Any

import numpy as np

from .common import check_dt, check_history, check_tracks, sliding_windows
from .training import adam_residual_mlp, irls_mirrored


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

    From the last ``n_lags`` position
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

    The speed bins let the fit damp (or not) the extrapolation by how fast the walker goes.
    Defaults are chosen on the ETH/UCY val splits (mean over files), not on test.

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
        self.dt_s = check_dt(dt_s)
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
        tr = check_tracks(tracks, self.n_history + self.horizon)
        return self.fit_windows(sliding_windows(tr, self.n_history + self.horizon))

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
        # the mirror image (y -> -y) of every sample is fitted too (left/right symmetry)
        coef = irls_mirrored(X, Y, ridge=self.ridge, irls_iter=self.irls_iter, floor=self.irls_floor_m)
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
        h = check_history(history, self.n_history, steps)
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

        params, mean, scale, losses = adam_residual_mlp(
            augmented,
            rng,
            hidden=self.mlp_hidden,
            epochs=self.mlp_epochs,
            lr=self.mlp_lr,
            batch=self.mlp_batch,
            ensemble=self.mlp_ensemble,
            horizon=K,
        )
        self.mlp_W1_, self.mlp_b1_, self.mlp_W2_, self.mlp_b2_ = params
        self.mlp_mean_, self.mlp_scale_ = mean, scale
        self.mlp_loss_ = losses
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
