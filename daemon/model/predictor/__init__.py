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
- :class:`DirectHeadingRegression`: a direct multi-horizon linear regression in the walker's
  heading frame whose weights depend on how jittery the track is (its equations: its docstring;
  its figures: ``bench/RESULTS.md``, "Path prediction").
- :class:`DirectHeadingMLP`: the same linear model plus a small residual MLP (one hidden
  layer, trained by Adam on the L2 error, three nets averaged): the shipped default.

Modules (everything public is importable from here):

- :mod:`.baseline`: ConstantVelocity, DifferentialRegression.
- :mod:`.heading`: DirectHeadingRegression, DirectHeadingMLP.
- :mod:`.training`: the solvers that fit them (RMSprop, IRLS, Adam for the residual MLP).
- :mod:`.common`: input checks and training windows.
- :mod:`.weights_format`: the weights document (model type, settings, weights, ``dt_s``,
  provenance) and the models it knows, as plain dicts.
- :mod:`.weights_file`: the only I/O, :func:`save_predictor` / :func:`load_predictor` (a small
  JSON file; ``load_predictor()`` reads the shipped ``predictor_default.json``).

All but :mod:`.weights_file` are pure numpy.
"""

from .baseline import ConstantVelocity, DifferentialRegression
from .heading import DirectHeadingMLP, DirectHeadingRegression
from .weights_file import DEFAULT_WEIGHTS_FILE, load_predictor, save_predictor
from .weights_format import FORMAT_NAME, FORMAT_VERSION, MODELS, predictor_from_dict, predictor_to_dict

__all__ = [
    "DEFAULT_WEIGHTS_FILE",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MODELS",
    "ConstantVelocity",
    "DifferentialRegression",
    "DirectHeadingMLP",
    "DirectHeadingRegression",
    "load_predictor",
    "predictor_from_dict",
    "predictor_to_dict",
    "save_predictor",
]
