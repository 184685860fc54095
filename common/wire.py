"""Wire format: msgpack messages with numpy arrays as raw bytes, never pickle.

A message is a msgpack map ``{"schema": SCHEMA_VERSION, "kind": str, "header": {...},
"arrays": {name: [dtype, shape, bytes]}}``. Headers and small messages are pydantic
models; arrays travel as their raw little-endian bytes with dtype and shape, packed from a
memoryview (no copy on the way out) and read back with ``np.frombuffer`` (a read-only view
of the received bytes). Decoding checks everything before anyone uses the message and
raises ``DecodeError`` whose ``reason`` is a short metric label.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

SCHEMA_VERSION = 1
DTYPES = {"float32", "int64", "int32", "int8", "bool"}  # what may cross the network

H = TypeVar("H", bound=BaseModel)


class DecodeError(ValueError):
    """A message failed validation; ``reason`` is a short label for the drop metric."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def encode(kind: str, header: BaseModel, arrays: dict[str, np.ndarray] | None = None) -> bytes:
    """Pack a message; arrays must have one of ``DTYPES`` (a little-endian, C-contiguous
    copy is made only of an array that is not already)."""
    packed = {}
    for name, a in (arrays or {}).items():
        a = np.asarray(a)
        if a.dtype.byteorder == ">":  # the wire carries little-endian bytes
            a = a.astype(a.dtype.newbyteorder("<"))
        if not a.flags.c_contiguous:  # (np.ascontiguousarray would make 0-d arrays 1-d)
            a = a.copy(order="C")
        if a.dtype.name not in DTYPES:
            raise TypeError(f"array {name}: dtype {a.dtype} cannot be sent")
        data = memoryview(a).cast("B") if a.size else b""
        packed[name] = [a.dtype.name, list(a.shape), data]
    msg = {"schema": SCHEMA_VERSION, "kind": kind, "header": header.model_dump(mode="json")}
    msg["arrays"] = packed
    return msgpack.packb(msg, use_bin_type=True)


def decode(
    payload: bytes | memoryview, kind: str, header_model: type[H], max_bytes: int
) -> tuple[H, dict[str, np.ndarray]]:
    """Unpack and check a message of ``kind``: size, msgpack, schema version, kind, header
    fields, array dtypes and byte counts. Array shapes and values are the caller's to check
    (``check_arrays``)."""
    if len(payload) > max_bytes:
        raise DecodeError("too_large", f"{len(payload)} bytes > limit {max_bytes}")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as err:  # any malformed input
        raise DecodeError("not_msgpack", str(err)[:200]) from None
    if not isinstance(msg, dict):
        raise DecodeError("bad_envelope", f"top level is {type(msg).__name__}")
    if msg.get("schema") != SCHEMA_VERSION:
        raise DecodeError("schema_version", f"got {msg.get('schema')!r}, want {SCHEMA_VERSION}")
    if msg.get("kind") != kind:
        raise DecodeError("wrong_kind", f"got {msg.get('kind')!r}, want {kind!r}")
    try:
        header = header_model.model_validate(msg.get("header"))
    except ValidationError as err:
        raise DecodeError("bad_header", str(err).splitlines()[0][:200]) from None
    raw = msg.get("arrays", {})
    if not isinstance(raw, dict):
        raise DecodeError("bad_envelope", "arrays is not a map")
    arrays = {}
    for name, item in raw.items():
        try:
            arrays[name] = _array(name, item)
        except DecodeError:
            raise
        except Exception as err:  # e.g. an absurd shape: whatever it is, it is a bad array
            raise DecodeError("bad_array", f"{name}: {err!r}"[:200]) from None
    return header, arrays


def _array(name: str, item: Any) -> np.ndarray:
    if not (isinstance(item, list) and len(item) == 3):
        raise DecodeError("bad_array", f"{name}: not [dtype, shape, bytes]")
    dtype, shape, data = item
    if not isinstance(dtype, str) or dtype not in DTYPES:
        raise DecodeError("dtype", f"{name}: dtype {dtype!r} not allowed")
    if not (isinstance(shape, list) and all(isinstance(d, int) and 0 <= d < 2**31 for d in shape)):
        raise DecodeError("bad_array", f"{name}: bad shape {shape!r}")
    if not isinstance(data, bytes):
        raise DecodeError("bad_array", f"{name}: data is not bytes")
    dt = np.dtype(dtype)
    size = 1
    for d in shape:
        size *= d
    if len(data) != dt.itemsize * size:
        raise DecodeError("bad_array", f"{name}: {len(data)} bytes for shape {shape} {dtype}")
    return np.frombuffer(data, dtype=dt).reshape(shape)


@dataclass(frozen=True)
class ArraySpec:
    """Expected dtype and shape of one array; a str dim is looked up in ``dims``."""

    dtype: str
    shape: tuple[int | str, ...]

    def resolve(self, dims: dict[str, int]) -> tuple[int, ...]:
        """The concrete shape, each str dim looked up in ``dims``."""
        return tuple(dims[d] if isinstance(d, str) else d for d in self.shape)


def check_arrays(
    arrays: dict[str, np.ndarray], specs: dict[str, ArraySpec], dims: dict[str, int]
) -> None:
    """Exactly the named arrays, each of its dtype and shape, floats all finite."""
    missing, extra = specs.keys() - arrays.keys(), arrays.keys() - specs.keys()
    if missing or extra:
        raise DecodeError("arrays", f"missing {sorted(missing)}, unexpected {sorted(extra)}")
    for name, spec in specs.items():
        a = arrays[name]
        want = spec.resolve(dims)
        if a.dtype.name != spec.dtype:
            raise DecodeError("dtype", f"{name}: {a.dtype.name}, expected {spec.dtype}")
        if a.shape != want:
            raise DecodeError("shape", f"{name}: {a.shape}, expected {want}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise DecodeError("non_finite", f"{name}: {int((~np.isfinite(a)).sum())} values")
