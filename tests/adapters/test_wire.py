"""The wire codec against the documented byte layout (docs/protocol.md), not against itself."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cram_teleop.adapters import wire
from cram_teleop.adapters.wire import Flags, JointCommand, JointState, WireError
from cram_teleop.errors import InvalidInput

N = 12
U32 = st.integers(0, 2**32 - 1)
U64 = st.integers(0, 2**64 - 1)
FLAG_WORDS = st.sets(st.sampled_from(list(Flags)[1:])).map(lambda fs: sum(fs, Flags.NONE))


def vectors(n):
    floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
    return hnp.arrays(np.float64, n, elements=floats)


def reference_command(seq, flags, stamp_ns, position, velocity) -> bytes:
    """The documented layout, packed field by field with `struct` only."""
    n = len(position)
    return struct.pack(
        f"<4sBBHIIQ{n}d{n}d", b"CRAM", 1, 1, n, seq, int(flags), stamp_ns, *position, *velocity
    )


def reference_state(seq, flags, stamp_ns, position, velocity, last) -> bytes:
    n = len(position)
    return struct.pack(
        f"<4sBBHIIQ{n}d{n}dI",
        b"CRAM",
        1,
        2,
        n,
        seq,
        int(flags),
        stamp_ns,
        *position,
        *velocity,
        last,
    )


def same_floats(a, b) -> bool:
    return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


# --- layout ----------------------------------------------------------------------------------


def test_flag_bits_are_the_documented_ones():
    assert Flags.ENABLED == 1 << 0
    assert Flags.STOP_LATCHED == 1 << 1
    assert Flags.WATCHDOG_STOP == 1 << 8
    assert Flags.COMMAND_REJECTED == 1 << 9
    assert Flags.FAULT == 1 << 10


def test_sizes():
    assert wire.command_size(N) == 24 + 16 * N == len(reference_command(0, 0, 0, [0] * N, [0] * N))
    assert wire.state_size(N) == 28 + 16 * N


def test_command_bytes_at_documented_offsets():
    q = np.arange(N) * 0.1
    dq = -np.arange(N) * 0.01
    payload = wire.encode_command(7, Flags.ENABLED | Flags.STOP_LATCHED, 123456789, q, dq)
    assert payload[0:4] == b"CRAM"
    assert payload[4] == 1 and payload[5] == 1
    assert int.from_bytes(payload[6:8], "little") == N
    assert int.from_bytes(payload[8:12], "little") == 7
    assert int.from_bytes(payload[12:16], "little") == 0b11
    assert int.from_bytes(payload[16:24], "little") == 123456789
    assert struct.unpack_from("<d", payload, 24 + 8 * 3)[0] == q[3]
    assert struct.unpack_from("<d", payload, 24 + 8 * N + 8 * 5)[0] == dq[5]


@given(seq=U32, flags=FLAG_WORDS, stamp=U64, q=vectors(N), dq=vectors(N))
def test_command_matches_reference_packing_and_round_trips(seq, flags, stamp, q, dq):
    payload = wire.encode_command(seq, flags, stamp, q, dq)
    assert payload == reference_command(seq, flags, stamp, q, dq)
    msg = wire.decode(payload, expected_n=N)
    assert isinstance(msg, JointCommand)
    assert (msg.seq, msg.flags, msg.stamp_ns) == (seq, flags, stamp)
    assert same_floats(msg.position, q) and same_floats(msg.velocity, dq)


@given(
    n=st.integers(1, 40).flatmap(lambda n: st.tuples(vectors(n), vectors(n))),
    seq=U32,
    flags=FLAG_WORDS,
    stamp=U64,
    last=U32,
)
def test_state_matches_reference_packing_and_round_trips(n, seq, flags, stamp, last):
    q, dq = n
    payload = wire.encode_state(seq, flags, stamp, q, dq, last)
    assert payload == reference_state(seq, flags, stamp, q, dq, last)
    msg = wire.decode(payload)
    assert isinstance(msg, JointState)
    assert (msg.seq, msg.flags, msg.stamp_ns, msg.last_command_seq) == (seq, flags, stamp, last)
    assert same_floats(msg.position, q) and same_floats(msg.velocity, dq)


def test_decoded_arrays_are_read_only_and_flags_typed():
    payload = reference_state(1, 0x301, 5, [0.5] * N, [0.0] * N, 9)
    msg = wire.decode(bytearray(payload), expected_n=N)
    assert msg.flags == Flags.ENABLED | Flags.WATCHDOG_STOP | Flags.COMMAND_REJECTED
    for a in (msg.position, msg.velocity):
        assert not a.flags.writeable
        with pytest.raises(ValueError):
            a[0] = 1.0


def test_messages_copy_writable_inputs():
    q = np.zeros(N)
    msg = JointCommand(1, Flags.ENABLED, 0, q, np.zeros(N))
    q[0] = 1.0
    assert msg.position[0] == 0.0 and not msg.position.flags.writeable


# --- malformed payloads ----------------------------------------------------------------------

GOOD_COMMAND = reference_command(3, 1, 99, [0.65] + [0.0] * (N - 1), [0.0] * N)
GOOD_STATE = reference_state(3, 1, 99, [0.65] + [0.0] * (N - 1), [0.0] * N, 2)


def patched(payload: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(payload)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


@pytest.mark.parametrize(
    ("payload", "field", "words"),
    [
        (patched(GOOD_COMMAND, 0, "<4s", b"CRAN"), "magic", "CRAN"),
        (patched(GOOD_COMMAND, 4, "<B", 2), "version", "got 2"),
        (patched(GOOD_COMMAND, 5, "<B", 3), "kind", "got 3"),
        (patched(GOOD_COMMAND, 5, "<B", 0), "kind", "got 0"),
        (GOOD_COMMAND[:-1], "length", "truncated"),
        (GOOD_COMMAND + b"\0", "length", "too long"),
        (GOOD_STATE[:-4], "length", "truncated"),  # a state without last_command_seq
        (GOOD_COMMAND + b"\0\0\0\0", "length", "too long"),  # a command with a state's tail
        (GOOD_COMMAND[:10], "length", "header"),
        (b"", "length", "truncated"),
        (patched(GOOD_COMMAND, 6, "<H", 11), "n", "expected 12"),
        (reference_command(0, 1, 0, [0.0] * 11, [0.0] * 11), "n", "got 11"),
        (patched(GOOD_COMMAND, 6, "<H", 0), "n", "got 0"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_each_malformation_is_named(payload, field, words):
    with pytest.raises(WireError) as info:
        wire.decode(payload, expected_n=N)
    assert info.value.field == field
    assert str(info.value).startswith(f"{field}:")
    assert words in str(info.value)
    assert isinstance(info.value, InvalidInput)


def test_any_n_accepted_without_expected_n():
    msg = wire.decode(reference_command(0, 0, 0, [1.0, 2.0], [0.0, 0.0]))
    assert msg.n == 2 and list(msg.position) == [1.0, 2.0]


def test_kind_specific_decoders():
    assert isinstance(wire.decode_command(GOOD_COMMAND, N), JointCommand)
    assert isinstance(wire.decode_state(GOOD_STATE, N), JointState)
    with pytest.raises(WireError, match="kind"):
        wire.decode_command(GOOD_STATE, N)
    with pytest.raises(WireError, match="kind"):
        wire.decode_state(GOOD_COMMAND, N)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"seq": -1}, "seq"),
        ({"seq": 2**32}, "seq"),
        ({"flags": 2**32}, "flags"),
        ({"stamp_ns": -5}, "stamp"),
        ({"position": np.zeros((2, 6))}, "position"),
        ({"position": np.zeros(0), "velocity": np.zeros(0)}, "position"),
        ({"velocity": np.zeros(N - 1)}, "velocity"),
    ],
)
def test_encode_rejects_what_does_not_fit(kwargs, field):
    args = {"seq": 1, "flags": 0, "stamp_ns": 0, "position": np.zeros(N), "velocity": np.zeros(N)}
    args.update(kwargs)
    with pytest.raises(WireError) as info:
        wire.encode_command(**args)
    assert info.value.field == field


# --- decode_state's way for well-formed states --------------------------------------------


@given(
    n=st.integers(1, 16).flatmap(lambda n: st.tuples(vectors(n), vectors(n))),
    seq=U32,
    flags=st.integers(0, 2**32 - 1),
    stamp=U64,
    last=U32,
)
def test_decode_state_gives_what_the_documented_layout_holds(n, seq, flags, stamp, last):
    """A state of `expected_n` joints takes `decode_state`'s own way (no `JointState` checks):
    the same fields as the layout packed by `struct`, read-only float64 views, typed flags."""
    q, dq = n
    payload = reference_state(seq, flags, stamp, q, dq, last)
    msg = wire.decode_state(payload, len(q))
    assert type(msg) is JointState and isinstance(msg.flags, Flags)
    assert (msg.seq, int(msg.flags), msg.stamp_ns, msg.last_command_seq) == (
        seq,
        flags,
        stamp,
        last,
    )
    assert msg.position.tobytes() == np.asarray(q, "<f8").tobytes()  # every bit, NaNs too
    assert msg.velocity.tobytes() == np.asarray(dq, "<f8").tobytes()
    for a in (msg.position, msg.velocity):
        assert a.dtype == np.float64 and a.shape == (len(q),) and not a.flags.writeable
    other = wire.decode(bytearray(payload), len(q))  # a bytearray: decode's own way
    assert (other.seq, other.flags, other.stamp_ns, other.last_command_seq) == (
        msg.seq,
        msg.flags,
        msg.stamp_ns,
        msg.last_command_seq,
    )
    assert other.position.tobytes() + other.velocity.tobytes() == payload[24:-4]


@pytest.mark.parametrize(
    "payload",
    [
        patched(GOOD_STATE, 0, "<4s", b"CRAN"),
        patched(GOOD_STATE, 4, "<B", 2),
        patched(GOOD_STATE, 5, "<B", 1),  # a command's kind at a state's length
        patched(GOOD_STATE, 5, "<B", 9),
        patched(GOOD_STATE, 6, "<H", 11),
        GOOD_STATE[:-1],
        GOOD_STATE + b"\0",
    ],
)
def test_decode_state_names_each_malformation_as_decode_does(payload):
    with pytest.raises(WireError) as general:
        wire.decode(payload, expected_n=N)
    with pytest.raises(WireError) as state:
        wire.decode_state(payload, N)
    assert state.value.field == general.value.field
