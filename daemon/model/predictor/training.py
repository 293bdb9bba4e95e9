"""The solvers that fit the path predictors' weights (pure numpy, no I/O).

- :func:`rmsprop_least_squares`: full-batch RMSprop on a least-squares cost given by its
  sufficient statistics (seed eqs. 5.15–5.19); fits :class:`DifferentialRegression`.
- :func:`irls_mirrored`: per-horizon iteratively reweighted least squares for the mean L2
  error, with every sample's left/right mirror image folded into the normal equations; fits
  :class:`DirectHeadingRegression`.
- :func:`adam_residual_mlp`: Adam on the mean L2 error of a one-hidden-layer tanh net, an
  ensemble merged into one net; fits the residual MLP of :class:`DirectHeadingMLP`.

The models build the design matrices, targets and augmented batches; these functions only
minimise. Each model's docstring states the cost it is fitted on.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np


def quadratic_cost(G: np.ndarray, b: np.ndarray, c: float, w: np.ndarray) -> float:
    """J(w) = 1/(2N) Σ (X w − y)² from G = XᵀX/N, b = Xᵀy/N, c = yᵀy/N (units of y²)."""
    return 0.5 * float(w @ G @ w - 2.0 * b @ w + c)


def rmsprop_least_squares(
    G: np.ndarray,
    b: np.ndarray,
    c: float,
    w0: np.ndarray,
    *,
    learning_rate: float,
    decay: float,
    eps: float,
    max_iter: int,
    tol: float,
    n_iter_no_change: int,
) -> tuple[np.ndarray, list[float], int]:
    """Minimise :func:`quadratic_cost` by full-batch RMSprop from ``w0`` (seed eqs. 5.16–5.19).

        g = ∇J(w) = G w − b
        E[g²] ← γ E[g²] + (1 − γ) g²                 (γ = ``decay``)
        w ← w − η g / √(E[g²] + ε)                   (η = ``learning_rate``, ε = ``eps``)

    Stops when the best cost has not fallen by more than ``tol`` (relative) for
    ``n_iter_no_change`` iterations, or after ``max_iter``. Returns (the weights of the
    lowest cost seen, J after each iteration, iterations run).
    """
    w = w0
    Eg2 = np.zeros_like(w)
    history = []
    best = math.inf
    w_best = w
    since_best = 0
    n_iter = 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007 (n_iter used after the loop)
        g = G @ w - b
        Eg2 = decay * Eg2 + (1.0 - decay) * g * g
        w = w - learning_rate * g / np.sqrt(Eg2 + eps)
        J = quadratic_cost(G, b, c, w)
        history.append(J)
        if J < best:
            w_best = w
        if J < best * (1.0 - tol):
            since_best = 0
        else:
            since_best += 1
        best = min(best, J)
        if since_best >= n_iter_no_change:
            break
    # the iterate oscillates around the optimum at a scale set by η: keep the best one
    return w_best, history, n_iter


def irls_mirrored(X: np.ndarray, Y: np.ndarray, *, ridge: float, irls_iter: int, floor: float) -> np.ndarray:
    """Weights C (F, K, 2) minimising Σ_n Σ_k |X_n C_k − Y_nk| over the samples and their mirrors.

    X (N, F) features whose columns alternate heading-frame x, y components; Y (N, K, 2)
    heading-frame targets. Each horizon k is a weighted least squares, re-solved
    ``irls_iter`` times with weights 1/max(e, ``floor``) (e the L2 error, m), plus a ridge
    of ``ridge`` × the weight sum.

    The mirror image (y -> -y) of every sample is added too, for left/right symmetry.
    Mirroring negates the heading-frame y components of features and targets and leaves
    the jitter alone, so its normal equations are S·A·S and S·B·[1, -1] with S = ±1 per
    feature: the mirrored copies need no rows of their own (half the fitting cost), and
    their IRLS weights equal the originals' because the solution is symmetric.
    """
    n, nf = X.shape
    horizon = Y.shape[1]
    S = np.tile([1.0, -1.0], nf // 2)
    flip_out = np.array([1.0, -1.0])
    weights = np.ones((n, horizon))
    eye = np.eye(nf)
    coef = np.zeros((nf, horizon, 2))
    for _ in range(irls_iter + 1):
        for k in range(horizon):
            sw = np.sqrt(weights[:, k])[:, None]
            Xw = X * sw
            G = Xw.T @ Xw
            B = Xw.T @ (Y[:, k, :] * sw)
            A = G + S[:, None] * G * S[None, :] + 2.0 * ridge * weights[:, k].sum() * eye
            coef[:, k, :] = np.linalg.solve(A, B + S[:, None] * B * flip_out)
        err = np.linalg.norm((X @ coef.reshape(nf, -1)).reshape(Y.shape) - Y, axis=-1)
        weights = 1.0 / np.maximum(err, floor)
    return coef


def adam_residual_mlp(
    augmented: Callable[[], tuple[np.ndarray, np.ndarray]],
    rng: np.random.Generator,
    *,
    hidden: int,
    epochs: int,
    lr: float,
    batch: int,
    ensemble: int,
    horizon: int,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """Train ``ensemble`` nets r = W₂ᵀ tanh(W₁ᵀ (z − μ)/σ + b₁) + b₂ and merge them into one.

    ``augmented()`` returns a fresh pass of raw inputs z (N, nz) and residual targets r
    (N, 2·horizon, x and y interleaved), drawing from ``rng``; it is called once for μ, σ
    (the mean and spread of z) and once per pass. Each net: W₁ ~ N(0, 1/nz), W₂ = 0 (so
    training starts from the linear forecast), Adam (β = 0.9, 0.999) on the mean L2 error
    per horizon step, learning rate ``lr`` with cosine decay to 0 over ``epochs`` passes,
    minibatches of ``batch``. The ensemble mean is itself one net: hidden units side by
    side, outputs averaged.

    Returns ([W₁, b₁, W₂, b₂] of the merged net, μ, σ, mean L2 error per pass and net (m)).
    """
    K = horizon
    z, _ = augmented()
    mean = z.mean(axis=0)
    scale = z.std(axis=0) + 1e-6
    nz, H = z.shape[1], hidden
    members, losses = [], []
    for _member in range(ensemble):
        params = [
            rng.normal(0.0, 1.0 / math.sqrt(nz), (nz, H)),
            np.zeros(H),
            np.zeros((H, 2 * K)),
            np.zeros(2 * K),
        ]
        m1 = [np.zeros_like(p) for p in params]
        m2 = [np.zeros_like(p) for p in params]
        beta1, beta2, t = 0.9, 0.999, 0
        for ep in range(epochs):
            z, r = augmented()
            z = (z - mean) / scale
            lr_ep = lr * 0.5 * (1.0 + math.cos(math.pi * ep / epochs))
            order = rng.permutation(len(z))
            total = 0.0
            for i in range(0, len(z), batch):
                idx = order[i : i + batch]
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
                    p -= lr_ep * (m1[j] / (1.0 - beta1**t)) / (np.sqrt(m2[j] / (1.0 - beta2**t)) + 1e-8)
            losses.append(total / (len(z) * K))
        members.append(params)
    # the ensemble mean is itself one net: hidden units side by side, outputs averaged
    n = ensemble
    merged = [
        np.concatenate([p[0] for p in members], axis=1),
        np.concatenate([p[1] for p in members]),
        np.concatenate([p[2] for p in members], axis=0) / n,
        np.mean([p[3] for p in members], axis=0),
    ]
    return merged, mean, scale, np.asarray(losses)
