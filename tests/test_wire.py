"""Wire format: round trips, zero-copy decoding, and every kind of bad message refused."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from common.channels import ROLLOUT, WEIGHTS
from common.keys import Keys
from common.messages import RolloutHeader, WeightsHeader
from common.wire import SCHEMA_VERSION, ArraySpec, DecodeError, check_arrays, decode, encode

L = "0" * 16  # a learner session id
LIMIT = 1 << 20


def test_round_trip_keeps_dtype_shape_and_values() -> None:
    arrays = {
        "f": np.arange(12, dtype=np.float32).reshape(3, 4),
        "i": np.array([[1, -2]], np.int64),
        "b": np.array([True, False]),
        "scalar": np.array(7, np.int64),  # 0-d stays 0-d
        "empty": np.zeros((2, 0, 3), np.float32),
        "strided": np.arange(20, dtype=np.float32).reshape(4, 5)[:, ::2],  # not contiguous
    }
    header, out = decode(
        encode(WEIGHTS, WeightsHeader(version=3, learner_session=L), arrays),
        WEIGHTS,
        LIMIT,
    )
    assert header.version == 3
    for k, a in arrays.items():
        assert out[k].dtype == a.dtype and out[k].shape == a.shape
        np.testing.assert_array_equal(out[k], a)


def test_big_endian_arrays_arrive_as_the_same_values() -> None:
    a = np.arange(3, dtype=">f4") + 0.5
    _, out = decode(
        encode(WEIGHTS, WeightsHeader(version=0, learner_session=L), {"a": a}),
        WEIGHTS,
        LIMIT,
    )
    assert out["a"].dtype == np.dtype("<f4")
    np.testing.assert_array_equal(out["a"], a)


def test_decoded_arrays_are_views_of_the_message() -> None:
    payload = encode(
        WEIGHTS, WeightsHeader(version=0, learner_session=L), {"w": np.ones(1000, np.float32)}
    )
    _, out = decode(payload, WEIGHTS, LIMIT)
    assert not out["w"].flags.owndata and not out["w"].flags.writeable


def test_objects_that_need_pickle_cannot_be_sent() -> None:
    with pytest.raises(TypeError, match="cannot be sent"):
        encode(WEIGHTS, WeightsHeader(version=0, learner_session=L), {"o": np.array([object()])})
    with pytest.raises(TypeError):
        encode(
            WEIGHTS, WeightsHeader(version=0, learner_session=L), {"c": np.ones(2, np.complex64)}
        )


def _raw(**over) -> bytes:
    msg = {
        "schema": SCHEMA_VERSION,
        "kind": WEIGHTS.kind,
        "header": {"version": 1, "learner_session": L},
        "arrays": {},
    }
    msg.update(over)
    return msgpack.packb(msg)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1\xc1", "not_msgpack"),
        (msgpack.packb([1, 2]), "bad_envelope"),
        (_raw(schema=SCHEMA_VERSION + 1), "schema_version"),
        (_raw(kind=ROLLOUT.kind), "wrong_kind"),
        (_raw(header={"version": -1, "learner_session": L}), "bad_header"),
        (_raw(header={"version": 1, "learner_session": L, "extra": 2}), "bad_header"),
        (_raw(arrays={"a": ["float64", [1], b"\0" * 8]}), "dtype"),
        (_raw(arrays={"a": ["float32", [2], b"\0" * 4]}), "bad_array"),
        (_raw(arrays={"a": ["float32", [-1], b""]}), "bad_array"),
        (_raw(arrays={"a": "nope"}), "bad_array"),
        (_raw(arrays={"a": [["float32"], [1], b"\0" * 4]}), "dtype"),
        (_raw(arrays={"a": ["float32", [2**40, 2**40], b""]}), "bad_array"),
        (_raw(arrays={"a": ["float32", [2**31 - 1, 2**31 - 1, 8], b""]}), "bad_array"),
        (b"x" * (LIMIT + 1), "too_large"),
    ],
)
def test_bad_messages_name_their_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(DecodeError) as err:
        decode(payload, WEIGHTS, LIMIT)
    assert err.value.reason == reason


def test_array_specs_check_names_shapes_dtypes_and_finiteness() -> None:
    specs = {"x": ArraySpec("float32", ("T", 3)), "t": ArraySpec("int64", ("T",))}
    good = {"x": np.zeros((4, 3), np.float32), "t": np.zeros(4, np.int64)}
    check_arrays(good, specs, {"T": 4})
    cases = [
        ({**good, "extra": good["t"]}, "arrays"),
        ({"x": good["x"]}, "arrays"),
        ({**good, "x": np.zeros((5, 3), np.float32)}, "shape"),
        ({**good, "t": np.zeros(4, np.int32)}, "dtype"),
        ({**good, "x": np.full((4, 3), np.inf, np.float32)}, "non_finite"),
    ]
    for arrays, reason in cases:
        with pytest.raises(DecodeError) as err:
            check_arrays(arrays, specs, {"T": 4})
        assert err.value.reason == reason


def test_rollout_header_refuses_bad_actor_ids_and_keys_carry_the_run() -> None:
    with pytest.raises(ValueError):
        RolloutHeader(
            actor="a/b",
            chunk=0,
            policy_version=0,
            num_steps=1,
            num_envs=1,
            num_students=0,
            seconds=0.0,
        )
    k = Keys("run-1")
    assert k.rollout("a1") == "cts/run-1/rollout/a1" and k.rollouts == "cts/run-1/rollout/*"
    assert Keys("other").weights != k.weights
    with pytest.raises(ValueError):
        Keys("bad/name")
