"""msgpack encoding and strict decoding of the wire messages.

Decoding validates types and constraints and raises one error type, :class:`SchemaError`,
whose message names the message type and the offending field path (msgspec's ``at $...``).
"""

from __future__ import annotations

from functools import cache
from typing import Any, TypeVar

import msgspec

from .messages import SCHEMA_VERSION

T = TypeVar("T", bound=msgspec.Struct)

_encoder = msgspec.msgpack.Encoder()


class SchemaError(ValueError):
    """A payload that is not a valid message of the expected type (names the field)."""


def encode(msg: msgspec.Struct) -> bytes:
    """msgpack bytes of a message."""
    return _encoder.encode(msg)


@cache
def _decoder(cls: type[T]) -> msgspec.msgpack.Decoder:
    return msgspec.msgpack.Decoder(cls)


def decode(cls: type[T], data: bytes | bytearray | memoryview) -> T:
    """Decode ``data`` as ``cls``; raise :class:`SchemaError` naming what was wrong."""
    try:
        msg = _decoder(cls).decode(data)
    except msgspec.ValidationError as exc:  # subclass of DecodeError: catch first
        raise SchemaError(f"invalid {cls.__name__}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise SchemaError(f"undecodable {cls.__name__} payload: {exc}") from None
    version = getattr(msg, "schema", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise SchemaError(
            f"invalid {cls.__name__}: schema version {version} is not {SCHEMA_VERSION} (at $.schema)"
        )
    return msg


def to_builtins(msg: msgspec.Struct) -> Any:
    """Plain dict/list form (for JSON reports and printing)."""
    return msgspec.to_builtins(msg)
