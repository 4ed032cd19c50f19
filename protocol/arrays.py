"""numpy array <-> msgpack map: {"dtype": str, "shape": [int, ...], "data": bytes}.

Data is always little-endian and C-ordered, whatever the sender's machine, and only the
dtypes in ALLOWED_DTYPES travel: no object, bool, complex, string or structured dtypes,
which either cannot be read safely or have no portable meaning.
"""

from __future__ import annotations

import math
from typing import Any, Final

import numpy as np

from . import limits
from .errors import ProtocolError

__all__ = ["ALLOWED_DTYPES", "encode_array", "decode_array"]

#: dtype names (numpy's ``dtype.name``) that may appear in "dtype".
ALLOWED_DTYPES: Final[frozenset[str]] = frozenset(
    {
        "float16",
        "float32",
        "float64",
        "int8",
        "int16",
        "int32",
        "int64",
        "uint8",
        "uint16",
        "uint32",
    }
)

_ARRAY_KEYS: Final[frozenset[str]] = frozenset({"dtype", "shape", "data"})


def _little_endian(name: str) -> np.dtype[Any]:
    dtype: np.dtype[Any] = np.dtype(name).newbyteorder("<")
    return dtype


def encode_array(array: object, where: str) -> dict[str, Any]:
    """The wire map for `array`; ProtocolError (naming `where`) if it cannot travel."""
    if not isinstance(array, np.ndarray):
        raise ProtocolError(f"{where}: expected a numpy array, got {type(array).__name__}")
    name = array.dtype.name
    if name not in ALLOWED_DTYPES:
        raise ProtocolError(f"{where}: dtype {name} cannot be sent (allowed: {sorted(ALLOWED_DTYPES)})")
    if array.ndim > limits.MAX_ARRAY_NDIM:
        raise ProtocolError(f"{where}: {array.ndim} dimensions, at most {limits.MAX_ARRAY_NDIM}")
    wire = np.ascontiguousarray(array, dtype=_little_endian(name))
    # A flat uint8 view lets msgpack take the bytes without another full copy (tobytes).
    data = memoryview(wire.reshape(-1).view(np.uint8))  # type: ignore[arg-type]
    return {"dtype": name, "shape": list(wire.shape), "data": data}


def decode_array(obj: object, where: str) -> np.ndarray:
    """The array held by wire map `obj`, read-only and zero-copy over the received bytes.

    Every field is checked before anything is allocated: the byte count must equal
    prod(shape) * itemsize exactly, so a forged shape cannot make us allocate more than the
    message already holds.
    """
    if not isinstance(obj, dict):
        raise ProtocolError(f"{where}: expected an array map, got {type(obj).__name__}")
    if set(obj) != _ARRAY_KEYS:
        raise ProtocolError(
            f"{where}: array map must have exactly the keys dtype, shape, data; got "
            f"{sorted(str(k)[:32] for k in obj)[:8]}"
        )
    name, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(name, str) or name not in ALLOWED_DTYPES:
        shown = name[:32] if isinstance(name, str) else type(name).__name__
        raise ProtocolError(f"{where}: dtype {shown!r} is not allowed (allowed: {sorted(ALLOWED_DTYPES)})")
    if not isinstance(shape, (list, tuple)) or len(shape) > limits.MAX_ARRAY_NDIM:
        raise ProtocolError(f"{where}: shape must be a list of at most {limits.MAX_ARRAY_NDIM} ints")
    for dim in shape:
        # bool is an int subclass; True as a dimension is a type confusion, not a 1.
        if type(dim) is not int or dim < 0:
            raise ProtocolError(f"{where}: shape entries must be non-negative ints, got {shape!r}"[:200])
    if not isinstance(data, bytes):
        raise ProtocolError(f"{where}: data must be msgpack bin, got {type(data).__name__}")
    dtype = _little_endian(name)
    expected = math.prod(shape) * dtype.itemsize  # exact Python ints: no overflow
    if len(data) != expected:
        raise ProtocolError(
            f"{where}: {len(data)} data bytes, but shape {tuple(shape)} of {name} needs {expected}"
        )
    if expected == 0:
        # np.frombuffer refuses an empty buffer on some numpy versions.
        array = np.zeros(tuple(shape), dtype=dtype)
        array.flags.writeable = False
        return array
    return np.frombuffer(data, dtype=dtype).reshape(tuple(shape))
