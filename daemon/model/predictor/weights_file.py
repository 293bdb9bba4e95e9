"""Reading and writing predictor weights files: the only I/O of the predictors.

- :func:`save_predictor`: a model to a JSON file (the document of :mod:`.weights_format`),
  a readable header first, then one compact line per weight array.
- :func:`load_predictor`: a JSON file back to a model; ``None`` loads the shipped default,
  ``predictor_default.json``, package data of ``asfm.daemon.model``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .weights_format import predictor_from_dict, predictor_to_dict

DEFAULT_WEIGHTS_FILE = "predictor_default.json"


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
