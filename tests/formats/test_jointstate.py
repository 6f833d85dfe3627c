"""The bulk JointState decoder against rosbags' own serializers and deserializers.

Messages are serialized by rosbags (``serialize_cdr`` little and big endian, ``serialize_ros1``),
decoded by the bulk path and by the per-message fallback (forced), and compared bit for bit,
NaN payloads included.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lcest.formats import jointstate
from lcest.formats.jointstate import DecodedJointStates, decode_joint_states
from numpy.typing import ArrayLike
from rosbags.typesys import Stores, get_typestore

from lcest.errors import LogReadError

ROS2 = get_typestore(Stores.LATEST)
ROS1 = get_typestore(Stores.ROS1_NOETIC)
TYPE = "sensor_msgs/msg/JointState"


def make_message(encoding: str, stamp_ns: int, names: list[str], position: ArrayLike,
                 velocity: ArrayLike | None = None, effort: ArrayLike | None = None,
                 frame_id: str = "base_link", seq: int = 0) -> object:
    store = ROS1 if encoding == "ros1" else ROS2
    time = store.types["builtin_interfaces/msg/Time"](stamp_ns // 10**9, stamp_ns % 10**9)
    header_cls = store.types["std_msgs/msg/Header"]
    header = header_cls(seq, time, frame_id) if encoding == "ros1" else header_cls(time, frame_id)
    empty = np.zeros(0)
    return store.types[TYPE](
        header, names, np.asarray(position, dtype=np.float64),
        empty if velocity is None else np.asarray(velocity, dtype=np.float64),
        empty if effort is None else np.asarray(effort, dtype=np.float64),
    )


def serialize(message: object, encoding: str) -> bytes:
    if encoding == "ros1":
        return bytes(ROS1.serialize_ros1(message, TYPE))
    little = encoding != "cdr-be"
    return bytes(ROS2.serialize_cdr(message, TYPE, little_endian=little))


def wire(encoding: str) -> str:
    return "ros1" if encoding == "ros1" else "cdr"


def random_bits(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """float64 values with arbitrary bit patterns (NaN payloads, inf, subnormals)."""
    return rng.integers(0, 2**64, size=shape, dtype=np.uint64, endpoint=False).view(np.float64)


def slow_only(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(message: bytes, encoding: str) -> jointstate._Layout:
        raise jointstate._LayoutError("forced")

    monkeypatch.setattr(jointstate, "_parse_layout", refuse)


def assert_identical(fast: DecodedJointStates, slow: DecodedJointStates) -> None:
    assert len(fast.batches) == len(slow.batches)
    for a, b in zip(fast.batches, slow.batches, strict=True):
        assert a.names == b.names
        np.testing.assert_array_equal(a.header_ns, b.header_ns)
        np.testing.assert_array_equal(a.log_ns, b.log_ns)
        for x, y in ((a.position, b.position), (a.velocity, b.velocity), (a.effort, b.effort)):
            assert (x is None) == (y is None)
            if x is not None and y is not None:
                assert x.dtype == y.dtype == np.float64
                np.testing.assert_array_equal(x.view(np.uint64), y.view(np.uint64))


def decode_both(blobs: list[bytes], encoding: str, monkeypatch: pytest.MonkeyPatch
                ) -> tuple[DecodedJointStates, DecodedJointStates]:
    log_ns = np.arange(len(blobs), dtype=np.int64) * 1000 + 7
    fast = decode_joint_states(blobs, log_ns, wire(encoding), "log.bag", "/joint_states")
    with monkeypatch.context() as patch:
        slow_only(patch)
        slow = decode_joint_states(blobs, log_ns, wire(encoding), "log.bag", "/joint_states")
    assert slow.slow_path == len(blobs)
    return fast, slow


@pytest.mark.parametrize("encoding", ["cdr", "cdr-be", "ros1"])
def test_bulk_and_full_deserializer_agree_bit_for_bit(encoding: str,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    names = ["shoulder", "elbow", "wrist_1", "wrist_2", "wrist_3", "gripper"]
    stamps = 1_700_000_000 * 10**9 + np.cumsum(rng.integers(1, 10**7, 500))
    blobs = [
        serialize(make_message(encoding, int(t), names, random_bits(rng, (6,)),
                               random_bits(rng, (6,)), random_bits(rng, (6,)), seq=i), encoding)
        for i, t in enumerate(stamps)
    ]
    fast, slow = decode_both(blobs, encoding, monkeypatch)
    assert fast.slow_path == 0
    assert_identical(fast, slow)
    (batch,) = fast.batches
    np.testing.assert_array_equal(batch.header_ns, stamps)
    assert batch.position.shape == (500, 6)


@pytest.mark.parametrize("encoding", ["cdr", "cdr-be", "ros1"])
def test_mixed_layouts_split_by_names_and_keep_order(encoding: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(11)
    layouts = [
        (["a", "b"], True, False, ""),
        (["a", "b"], False, True, "x"),  # same names, other arrays and frame: same batch
        (["c"], True, True, "base"),
        (["b", "a"], True, True, ""),  # same set, other order: its own batch
        (["gripper_finger_joint"], False, False, "map"),
    ]
    blobs, expected_names = [], []
    for i in range(300):
        names, vel, eff, frame = layouts[int(rng.integers(len(layouts)))]
        k = len(names)
        message = make_message(
            encoding, 10**9 + i, names, rng.normal(size=k),
            rng.normal(size=k) if vel else None, rng.normal(size=k) if eff else None, frame, i,
        )
        blobs.append(serialize(message, encoding))
        expected_names.append(tuple(names))
    fast, slow = decode_both(blobs, encoding, monkeypatch)
    assert_identical(fast, slow)
    assert [b.names for b in fast.batches] == list(dict.fromkeys(expected_names))
    for batch in fast.batches:
        rows = [i for i, n in enumerate(expected_names) if n == batch.names]
        np.testing.assert_array_equal(batch.header_ns, 10**9 + np.array(rows))
    ab = fast.batches[[b.names for b in fast.batches].index(("a", "b"))]
    # Rows without velocity (or effort) are NaN where other rows of the batch have them.
    assert ab.velocity is not None and ab.effort is not None
    assert np.isnan(ab.velocity).any() and np.isfinite(ab.velocity).any()
    only = fast.batches[[b.names for b in fast.batches].index(("gripper_finger_joint",))]
    assert only.velocity is None and only.effort is None


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    encoding=st.sampled_from(["cdr", "cdr-be", "ros1"]),
    names=st.lists(st.text(min_size=0, max_size=9), min_size=1, max_size=7, unique=True),
    frame=st.text(max_size=12),
    fields=st.tuples(st.booleans(), st.booleans()),
    count=st.integers(1, 12),
    seed=st.integers(0, 2**32 - 1),
)
def test_random_messages_decode_like_rosbags(encoding: str, names: list[str], frame: str,
                                             fields: tuple[bool, bool], count: int,
                                             seed: int) -> None:
    rng = np.random.default_rng(seed)
    k = len(names)
    stamps = rng.integers(0, 2**31 - 1, count) * 10**9 + rng.integers(0, 10**9, count)
    messages = [
        make_message(encoding, int(t), names, random_bits(rng, (k,)),
                     random_bits(rng, (k,)) if fields[0] else None,
                     random_bits(rng, (k,)) if fields[1] else None, frame, i)
        for i, t in enumerate(stamps)
    ]
    blobs = [serialize(m, encoding) for m in messages]
    log_ns = np.arange(count, dtype=np.int64)
    decoded = decode_joint_states(blobs, log_ns, wire(encoding), "log", "/js")
    assert decoded.slow_path == 0
    (batch,) = decoded.batches
    assert batch.names == tuple(names)
    np.testing.assert_array_equal(batch.header_ns, stamps)
    truth = np.array([m.position for m in messages])  # type: ignore[attr-defined]
    np.testing.assert_array_equal(batch.position.view(np.uint64), truth.view(np.uint64))
    assert (batch.velocity is None) != fields[0]
    assert (batch.effort is None) != fields[1]
    for piece in (jointstate._deserialize(b, wire(encoding), "log", "", 0) for b in blobs[:2]):
        assert piece.names == tuple(names)


def test_many_layouts_of_one_length_fall_back_and_stay_identical(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # 30 distinct one-letter joint names: every message has the same length, all layouts differ.
    rng = np.random.default_rng(5)
    letters = [chr(ord("a") + i) for i in range(26)] + list("ABCD")
    blobs = [serialize(make_message("cdr", i, [letters[i % 30]], rng.normal(size=1)), "cdr")
             for i in range(90)]
    fast, slow = decode_both(blobs, "cdr", monkeypatch)
    assert 0 < fast.slow_path < 90
    assert_identical(fast, slow)
    assert len(fast.batches) == 30


@pytest.mark.parametrize("extra", [1, 2, 3])
def test_cdr_trailing_padding_is_accepted_like_rosbags(extra: int) -> None:
    blob = serialize(make_message("cdr", 5, ["j"], [1.5]), "cdr") + b"\0" * extra
    decoded = decode_joint_states([blob, blob], np.array([1, 2]), "cdr", "log")
    assert decoded.slow_path == 0
    np.testing.assert_array_equal(decoded.batches[0].position, [[1.5], [1.5]])


@pytest.mark.parametrize("encoding", ["cdr", "ros1"])
def test_too_much_trailing_data_is_an_error(encoding: str) -> None:
    blob = serialize(make_message(encoding, 5, ["j"], [1.5]), encoding) + b"\0" * 4
    with pytest.raises(LogReadError, match=r"topic /js: message 0 .*not a valid"):
        decode_joint_states([blob], np.array([1]), wire(encoding), "log.bag", "/js")


@pytest.mark.parametrize("encoding", ["cdr", "ros1"])
def test_position_count_must_match_names(encoding: str) -> None:
    good = serialize(make_message(encoding, 1, ["a", "b"], [1.0, 2.0]), encoding)
    bad = serialize(make_message(encoding, 2, ["a", "b"], [1.0]), encoding)
    with pytest.raises(LogReadError, match=r"log\.bag: topic /js: message 1 .*1 positions for 2"):
        decode_joint_states([good, bad], np.array([1, 2]), wire(encoding), "log.bag", "/js")


@pytest.mark.parametrize("encoding", ["cdr", "ros1"])
def test_velocity_must_be_empty_or_full(encoding: str) -> None:
    bad = serialize(make_message(encoding, 2, ["a", "b"], [1.0, 2.0], velocity=[3.0]), encoding)
    with pytest.raises(LogReadError, match=r"message 0 .*1 velocities for 2 joint names"):
        decode_joint_states([bad], np.array([1]), wire(encoding), "log.bag", "/js")


def test_repeated_and_missing_names_are_errors() -> None:
    repeated = serialize(make_message("cdr", 1, ["a", "a"], [1.0, 2.0]), "cdr")
    with pytest.raises(LogReadError, match="repeats joint names a"):
        decode_joint_states([repeated], np.array([1]), "cdr", "log")
    nameless = serialize(make_message("cdr", 1, [], []), "cdr")
    with pytest.raises(LogReadError, match="no joint names"):
        decode_joint_states([nameless], np.array([1]), "cdr", "log")


@pytest.mark.parametrize("encoding", ["cdr", "ros1"])
def test_truncated_and_garbled_messages_are_errors_naming_the_message(encoding: str) -> None:
    rng = np.random.default_rng(8)
    good = serialize(make_message(encoding, 1, ["a", "b", "c"], [1.0, 2.0, 3.0]), encoding)
    for cut in range(len(good)):
        with pytest.raises(LogReadError, match=r"topic /js: message 1 "):
            decode_joint_states([good, good[:cut]], np.array([1, 2]), wire(encoding), "f", "/js")
    # Random single-bit flips: the result is either a correct decode or a LogReadError.
    for _ in range(300):
        flipped = bytearray(good)
        bit = int(rng.integers(len(good) * 8))
        flipped[bit // 8] ^= 1 << (bit % 8)
        try:
            decoded = decode_joint_states([bytes(flipped)], np.array([1]), wire(encoding), "f")
        except LogReadError as exc:
            assert exc.path == "f"
            continue
        # Accepted: it must be exactly what rosbags' deserializer makes of the same bytes.
        (batch,) = decoded.batches
        piece = jointstate._deserialize(bytes(flipped), wire(encoding), "f", "", 0)
        assert batch.names == piece.names
        np.testing.assert_array_equal(batch.header_ns, piece.header_ns)
        np.testing.assert_array_equal(batch.position.view(np.uint64),
                                      piece.position.view(np.uint64))


def test_bulk_decode_matches_log_times_and_memoryviews() -> None:
    blobs = [memoryview(serialize(make_message("cdr", 10 * i, ["a"], [float(i)]), "cdr"))
             for i in range(4)]
    decoded = decode_joint_states(blobs, np.array([4, 3, 2, 1]), "cdr", "log")
    (batch,) = decoded.batches
    np.testing.assert_array_equal(batch.log_ns, [4, 3, 2, 1])
    np.testing.assert_array_equal(batch.header_ns, [0, 10, 20, 30])
    np.testing.assert_array_equal(batch.position[:, 0], [0.0, 1.0, 2.0, 3.0])


def test_empty_input_gives_no_batches() -> None:
    decoded = decode_joint_states([], np.zeros(0, dtype=np.int64), "cdr", "log")
    assert decoded.batches == [] and decoded.slow_path == 0
