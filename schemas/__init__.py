"""Floor 1: wire messages, codec, key expressions (imports nothing of ours)."""

from .codec import SchemaError, decode, encode, to_builtins
from .keys import Keys
from .messages import *  # noqa: F403
from .messages import __all__ as _messages_all

__all__ = ["Keys", "SchemaError", "decode", "encode", "to_builtins", *_messages_all]
