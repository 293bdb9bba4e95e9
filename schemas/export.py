"""JSON Schema export, one file per message, so other languages can speak to the daemon."""

from __future__ import annotations

import json
from pathlib import Path

import msgspec

from .messages import MESSAGES


def export_json_schemas(out_dir: str | Path) -> list[Path]:
    """Write ``<Message>.schema.json`` for every wire message; return the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for cls in MESSAGES:
        schema = msgspec.json.schema(cls)
        schema["$comment"] = "asfm wire message; msgpack map on Zenoh, same field names"
        path = out / f"{cls.__name__}.schema.json"
        path.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n")
        written.append(path)
    return written
