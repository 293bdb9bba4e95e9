"""The predictor weights format: which models it knows, and model ⇄ JSON-ready dict (no I/O).

A document is a dict with ``format`` = ``"asfm-predictor"``, ``version`` = 1, ``model`` (a
class name of :data:`MODELS`), ``dt_s`` (s), ``trained_on`` (free provenance), ``params``
(constructor settings), ``fit`` (fit summary) and ``weights`` (the learned arrays as nested
lists). :func:`predictor_to_dict` writes one, :func:`predictor_from_dict` checks one and
rebuilds the model; reading and writing the file is :mod:`.weights_file`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .baseline import ConstantVelocity, DifferentialRegression
from .common import check_dt
from .heading import DirectHeadingMLP, DirectHeadingRegression

FORMAT_NAME = "asfm-predictor"
FORMAT_VERSION = 1

MODELS = {
    "ConstantVelocity": ConstantVelocity,
    "DifferentialRegression": DifferentialRegression,
    "DirectHeadingRegression": DirectHeadingRegression,
    "DirectHeadingMLP": DirectHeadingMLP,
}
_MLP_WEIGHTS = ("mlp_W1", "mlp_b1", "mlp_W2", "mlp_b2", "mlp_mean", "mlp_scale")


def predictor_to_dict(model, trained_on: Any = None) -> dict:
    """The JSON-ready description of a predictor: type, settings, weights, ``dt_s``, provenance."""
    kind = type(model).__name__
    if kind not in MODELS:
        raise TypeError(f"cannot save a {kind}; known predictors: {sorted(MODELS)}")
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
    if kind not in MODELS:
        raise ValueError(f"{source}: key 'model' is {kind!r}; known: {sorted(MODELS)}")
    try:
        dt_s = check_dt(need(doc, "dt_s", ""))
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
            model = MODELS[kind](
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
