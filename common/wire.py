"""Wire format: msgpack messages with numpy arrays as raw bytes, never pickle.

A message is a msgpack map ``{"schema": SCHEMA_VERSION, "kind": str, "header": {...},
"arrays": {name: [dtype, shape, bytes]}}``. Headers and small messages are pydantic
models; arrays travel as their raw little-endian bytes with dtype and shape, packed from a
memoryview (no copy on the way out) and read back with ``np.frombuffer`` (a read-only view
of the received bytes). Decoding checks everything before anyone uses the message and
raises ``DecodeError`` whose ``reason`` is a short metric label.

Before msgpack builds anything, a walk over the message's headers (no objects made) holds
it to its kind's ``WireLimits``: bytes, elements, nesting depth and the length of each
string, binary, array and map. msgpack's own hooks would come too late: they run when a
container closes, after msgpack has allocated every open container at its declared length
(1000 nested array headers in 136 KB of payload cost 77 MiB before the first hook).
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

if TYPE_CHECKING:
    from common.channels import Channel

SCHEMA_VERSION = 1
DTYPES = {"float32", "int64", "int32", "int8", "bool"}  # what may cross the network


class DecodeError(ValueError):
    """A message failed validation; ``reason`` is a short label for the drop metric."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def encode(
    channel: Channel, header: BaseModel, arrays: dict[str, np.ndarray] | None = None
) -> bytes:
    """Pack a message of ``channel`` (``common.channels``): ``header`` must be of its model;
    arrays must have one of ``DTYPES`` (a little-endian, C-contiguous copy is made only of an
    array that is not already)."""
    if type(header) is not channel.model:
        raise TypeError(f"a {channel.kind} message has a {channel.model.__name__} header, "
                        f"got {type(header).__name__}")  # fmt: skip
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
    msg = {"schema": SCHEMA_VERSION, "kind": channel.kind, "header": header.model_dump(mode="json")}
    msg["arrays"] = packed
    return msgpack.packb(msg, use_bin_type=True)


@dataclass(frozen=True)
class WireLimits:
    """What one message of a kind may hold. Elements are the message's values, each
    counted once: containers, map keys, strings, binaries and scalars; depth counts nested
    containers (the envelope map is depth 1, an array's shape list depth 4). Lengths are
    items (arrays), entries (maps) or bytes (strings, binaries)."""

    max_bytes: int  # payload bytes; the smaller of this and ``decode``'s max_bytes applies
    max_elements: int
    max_depth: int
    max_array_len: int
    max_map_len: int
    max_str_len: int
    max_bin_len: int  # 0: the kind carries no arrays


# msgpack type bytes: the size of a scalar that its first byte gives (fixints, nil, bools,
# floats, ints; 0: any other type), and the kind and length-field width of the sized types
_SIZES = {0xC0: 1, 0xC2: 1, 0xC3: 1, 0xCA: 5, 0xCB: 9, 0xCC: 2, 0xCD: 3, 0xCE: 5, 0xCF: 9}
_SIZES |= {0xD0: 2, 0xD1: 3, 0xD2: 5, 0xD3: 9}
_SCALAR = bytes(1 if b < 0x80 or b >= 0xE0 else _SIZES.get(b, 0) for b in range(256))
_SIZED = {
    0xD9: ("str", 1), 0xDA: ("str", 2), 0xDB: ("str", 4),
    0xC4: ("bin", 1), 0xC5: ("bin", 2), 0xC6: ("bin", 4),
    0xDC: ("array", 2), 0xDD: ("array", 4), 0xDE: ("map", 2), 0xDF: ("map", 4),
}  # fmt: skip
_ONE_BYTE = re.compile(rb"[\x00-\x7f\xc0\xc2\xc3\xe0-\xff]+")  # fixints, nil, bools
_ONE_BYTE_OR_EMPTY = re.compile(rb"[\x00-\x80\x90\xc0\xc2\xc3\xe0-\xff]+")  # and {}, []
_LENGTH = {w: struct.Struct(f">{c}").unpack_from for w, c in ((1, "B"), (2, "H"), (4, "I"))}


def check_structure(payload: bytes | memoryview, limits: WireLimits) -> int:
    """Walk the msgpack headers of ``payload`` without building any object and raise
    ``DecodeError`` ("too_long", "too_many_elements", "too_deep", "not_msgpack") as soon as
    a value breaks ``limits`` (byte size aside); returns the number of elements. A
    container's items count against the budget when its header is read."""
    data = payload if isinstance(payload, bytes) else memoryview(payload).cast("B")
    end, pos = len(data), 0
    todo = 1  # values still to read in the innermost open container (the root: one value)
    outer: list[int] = []  # the same for each container around it
    budget = limits.max_elements - 1
    while todo or outer:
        if not todo:
            todo = outer.pop()
            continue
        todo -= 1
        if pos >= end:
            raise DecodeError("not_msgpack", f"truncated at byte {pos}")
        b = data[pos]
        size = _SCALAR[b]
        if size == 1 or ((b == 0x80 or b == 0x90) and len(outer) < limits.max_depth):
            # a run of one-byte values (and empty containers, where they may nest): one step
            run = _ONE_BYTE if len(outer) >= limits.max_depth else _ONE_BYTE_OR_EMPTY
            stop = run.match(data, pos, pos + todo + 1).end()
            todo -= stop - pos - 1
            pos = stop
            continue
        if size:
            pos += size
            continue
        if 0xA0 <= b <= 0xBF:  # fixstr
            n, kind, pos = b & 0x1F, "str", pos + 1
        elif 0x80 <= b <= 0x9F:  # fixmap, fixarray
            n, kind, pos = b & 0x0F, "map" if b < 0x90 else "array", pos + 1
        elif b in _SIZED:
            kind, w = _SIZED[b]
            if pos + 1 + w > end:
                raise DecodeError("not_msgpack", f"truncated at byte {pos}")
            (n,) = _LENGTH[w](data, pos + 1)
            pos += 1 + w
        else:  # 0xc1 (never used) and the extension types, which this format has none of
            raise DecodeError("not_msgpack", f"type byte 0x{b:02x} at byte {pos}")
        if kind == "str" or kind == "bin":
            cap = limits.max_str_len if kind == "str" else limits.max_bin_len
            if n > cap:
                raise DecodeError("too_long", f"{kind} of {n} bytes > max_{kind}_len {cap}")
            pos += n
            continue
        cap = limits.max_array_len if kind == "array" else limits.max_map_len
        if n > cap:
            raise DecodeError("too_long", f"{kind} of {n} entries > max_{kind}_len {cap}")
        if len(outer) >= limits.max_depth:
            raise DecodeError("too_deep", f"containers nested deeper than {limits.max_depth}")
        if n:
            items = n if kind == "array" else 2 * n
            budget -= items
            if budget < 0:
                raise DecodeError("too_many_elements", f"more than {limits.max_elements} values")
            outer.append(todo)
            todo = items
    if pos != end:
        what = "truncated" if pos > end else f"{end - pos} bytes after the message"
        raise DecodeError("not_msgpack", what)
    return limits.max_elements - budget


def decode(
    payload: bytes | memoryview, channel: Channel, max_bytes: int
) -> tuple[Any, dict[str, np.ndarray]]:
    """Unpack and check a message of ``channel``: its wire limits (and ``max_bytes``) before
    anything is allocated, then msgpack, schema version, kind, header fields (an instance of
    the channel's model comes back), array dtypes and byte counts. Array shapes and values
    are the caller's to check (``check_arrays``)."""
    limits, kind = channel.limits, channel.kind
    data = payload if isinstance(payload, bytes) else memoryview(payload).cast("B")
    cap = min(limits.max_bytes, max_bytes)
    if len(data) > cap:
        raise DecodeError("too_large", f"{len(data)} bytes > limit {cap}")
    check_structure(data, limits)
    try:
        msg = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_str_len=limits.max_str_len,
            max_bin_len=limits.max_bin_len,
            max_array_len=limits.max_array_len,
            max_map_len=limits.max_map_len,
            max_ext_len=0,
        )
    except Exception as err:  # any malformed input (e.g. a str that is not UTF-8)
        raise DecodeError("not_msgpack", str(err)[:200]) from None
    if not isinstance(msg, dict):
        raise DecodeError("bad_envelope", f"top level is {type(msg).__name__}")
    if msg.get("schema") != SCHEMA_VERSION:
        raise DecodeError("schema_version", f"got {msg.get('schema')!r}, want {SCHEMA_VERSION}")
    if msg.get("kind") != kind:
        raise DecodeError("wrong_kind", f"got {msg.get('kind')!r}, want {kind!r}")
    try:
        header = channel.model.model_validate(msg.get("header"))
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
    raw = np.frombuffer(data, dtype=np.uint8 if dt.kind == "b" else dt)
    if dt.kind == "b" and raw.size and raw.max() > 1:  # numpy and torch leave them undefined
        raise DecodeError("bad_array", f"{name}: {int((raw > 1).sum())} bool bytes not 0 or 1")
    return raw.view(dt).reshape(shape)


@dataclass(frozen=True)
class ArraySpec:
    """Expected dtype and shape of one array; a str dim is looked up in ``dims``. ``low``
    and ``high`` bound its values, inclusive (None: no bound on that side); a str ``high``
    names a dim whose indices the values are (``high`` is that dim less one)."""

    dtype: str
    shape: tuple[int | str, ...]
    low: float | None = None
    high: float | str | None = None

    def resolve(self, dims: dict[str, int]) -> tuple[int, ...]:
        """The concrete shape, each str dim looked up in ``dims``."""
        return tuple(dims[d] if isinstance(d, str) else d for d in self.shape)


def check_arrays(
    arrays: dict[str, np.ndarray], specs: dict[str, ArraySpec], dims: dict[str, int]
) -> None:
    """Exactly the named arrays, each of its dtype and shape, floats all finite ("non_finite")
    and values within the spec's bounds: "out_of_range" for floats, "bad_array" for the
    integer codes (ids, indices) outside their domain; one min and one max per array."""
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
        high = dims[spec.high] - 1 if isinstance(spec.high, str) else spec.high
        _check_values(name, a, spec.low, high)


def _check_values(name: str, a: np.ndarray, low: float | None, high: float | None) -> None:
    floats = a.dtype.kind == "f"
    bounded = low is not None or high is not None
    if not a.size or a.dtype.kind == "b" or not (floats or bounded):
        return
    lo, hi = a.min(), a.max()  # NaN propagates into both
    if floats and not (np.isfinite(lo) and np.isfinite(hi)):
        raise DecodeError("non_finite", f"{name}: {int((~np.isfinite(a)).sum())} values")
    typed_low, typed_high = _in_type(low, a.dtype), _in_type(high, a.dtype)
    if (typed_low is not None and lo < typed_low) or (typed_high is not None and hi > typed_high):
        reason = "out_of_range" if floats else "bad_array"
        raise DecodeError(reason, f"{name}: values in [{lo}, {hi}], allowed [{low}, {high}]")


def _in_type(bound: float | None, dtype: np.dtype) -> float | None:
    """A bound in a float array's own type (a float32 clamped to 1e-6 is float32(1e-6), less
    than 1e-6); beyond the type's range it becomes an infinity."""
    if bound is None or dtype.kind != "f":
        return bound
    with np.errstate(over="ignore"):
        return dtype.type(bound)
