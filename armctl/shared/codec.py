"""The one codec of armctl's zenoh payloads: msgpack maps, validated field by field.

Every decoder raises `MessageError` with a stable `code` and a message a person understands, so a
service can answer a bad request with an error reply and carry on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import msgpack
import numpy as np

from armctl.shared.errors import Malformed

MAX_PAYLOAD_BYTES = 1 << 20
MAX_ARRAY_LEN = 100_000


class MessageError(Malformed):
    """What the decoders raise: an ArmError (armctl/shared/errors.py) with the code they give."""


def _plain(value: Any) -> Any:
    """numpy scalars and arrays become msgpack-native types."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot encode {type(value).__name__}")


def encode(message: Mapping[str, Any]) -> bytes:
    return msgpack.packb(message, default=_plain, use_bin_type=True)


def decode(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Bytes to a map, or `MessageError('malformed', …)`."""
    data = bytes(payload)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError("malformed", f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    if not data:
        return {}
    try:
        value = msgpack.unpackb(data, raw=False, strict_map_key=True, max_array_len=MAX_ARRAY_LEN, max_map_len=1000)
    except Exception as exc:  # msgpack raises a zoo of types for garbage
        raise MessageError("malformed", f"not a msgpack payload ({type(exc).__name__})") from exc
    if not isinstance(value, dict):
        raise MessageError("malformed", f"expected a map, got {type(value).__name__}")
    return value


def check_fields(message: Mapping[str, Any], allowed: set[str] | frozenset[str]) -> None:
    """Refuse unknown fields: a misspelt field must not be silently ignored."""
    unknown = sorted(set(message) - set(allowed))
    if unknown:
        raise MessageError("malformed", f"unknown field {unknown[0]!r}; known: {', '.join(sorted(allowed))}")


def _missing(key: str) -> MessageError:
    return MessageError("malformed", f"missing field {key!r}")


def number(message: Mapping[str, Any], key: str, default: float | None = None) -> float:
    """A finite float field."""
    if key not in message:
        if default is None:
            raise _missing(key)
        return default
    value = message[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MessageError("malformed", f"field {key!r} must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise MessageError("malformed", f"field {key!r} must be finite, got {value}")
    return float(value)


def optional_number(message: Mapping[str, Any], key: str) -> float | None:
    if message.get(key) is None:
        return None
    return number(message, key)


def integer(message: Mapping[str, Any], key: str, default: int | None = None) -> int:
    if key not in message:
        if default is None:
            raise _missing(key)
        return default
    value = message[key]
    if isinstance(value, bool) or not isinstance(value, int):
        raise MessageError("malformed", f"field {key!r} must be an integer, got {type(value).__name__}")
    return value


def string(
    message: Mapping[str, Any], key: str, default: str | None = None, choices: Sequence[str] | None = None
) -> str:
    if key not in message:
        if default is None:
            raise _missing(key)
        return default
    value = message[key]
    if not isinstance(value, str):
        raise MessageError("malformed", f"field {key!r} must be a string, got {type(value).__name__}")
    if choices is not None and value not in choices:
        raise MessageError("malformed", f"field {key!r} must be one of {', '.join(choices)}, got {value!r}")
    return value


def array(message: Mapping[str, Any], key: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """A finite float array of the given shape (None = any length on that axis)."""
    if key not in message:
        raise _missing(key)
    return to_array(message[key], key, shape)


def to_array(value: Any, key: str, shape: tuple[int | None, ...]) -> np.ndarray:
    if not isinstance(value, list | tuple):
        raise MessageError("malformed", f"field {key!r} must be an array, got {type(value).__name__}")
    try:
        result = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise MessageError("malformed", f"field {key!r} must hold only numbers") from exc
    if result.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(result.shape, shape, strict=True)
    ):
        want_text = "×".join("N" if s is None else str(s) for s in shape)
        got_text = "×".join(str(s) for s in result.shape)
        raise MessageError("malformed", f"field {key!r} must have shape {want_text}, got {got_text}")
    if not np.all(np.isfinite(result)):
        raise MessageError("malformed", f"field {key!r} must hold only finite numbers (no NaN or infinity)")
    return result
