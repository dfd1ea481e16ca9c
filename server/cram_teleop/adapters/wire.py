"""The joint bus wire format, version 1: a pure codec (struct + numpy, no I/O).

Both message kinds share one 24-byte header; everything is little-endian, so a payload can be
decoded with Python's `struct` alone (see `docs/protocol.md`)::

    offset  type        field
    0       4 bytes     magic b"CRAM"
    4       u8          version = 1
    5       u8          kind: 1 command, 2 state
    6       u16         n, number of joints
    8       u32         seq, +1 per message from that sender (wraps)
    12      u32         flags (`Flags`)
    16      u64         stamp, sender's wall clock [ns]
    24      n x f64     position [m or rad]
    24+8n   n x f64     velocity [m/s or rad/s]
    24+16n  u32         state only: seq of the last command applied

A command is 24 + 16 n bytes, a state 28 + 16 n. `decode` checks magic, version, kind, n and
the exact length and raises `WireError` naming the field that was wrong. It does not judge the
values (a NaN position decodes fine): deciding whether a command may be applied is the drive's
job.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

import numpy as np

from cram_teleop.errors import InvalidInput

__all__ = [
    "COMMAND",
    "HEADER",
    "MAGIC",
    "STATE",
    "VERSION",
    "Flags",
    "JointCommand",
    "JointState",
    "WireError",
    "command_size",
    "decode",
    "decode_command",
    "decode_state",
    "encode_command",
    "encode_state",
    "state_size",
]

MAGIC = b"CRAM"
VERSION = 1
COMMAND = 1
"""`kind` of a joint command (server -> drive)."""
STATE = 2
"""`kind` of a joint state (drive -> server)."""

HEADER = struct.Struct("<4sBBHIIQ")
"""magic, version, kind, n, seq, flags, stamp_ns: 24 bytes."""
_U32 = struct.Struct("<I")
_F64 = np.dtype("<f8")
_KIND_NAMES = {COMMAND: "command", STATE: "state"}
_MAX_N = 0xFFFF


class WireError(InvalidInput):
    """A payload (or the values to encode) does not follow the wire format.

    Attributes:
        field: what was wrong: "magic", "version", "kind", "n", "length", "seq", "flags",
            "stamp", "position" or "velocity".
    """

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


class Flags(enum.IntFlag):
    """The `flags` word.

    In a command, ENABLED means "the sender wants the joints to follow `position`" and
    STOP_LATCHED "the sender's stop latch is engaged: stop and stay stopped". In a state they
    report the drive's own view; bits 8-10 appear in states only.
    """

    NONE = 0
    ENABLED = 1 << 0
    STOP_LATCHED = 1 << 1
    WATCHDOG_STOP = 1 << 8
    """state only: the drive stopped because no valid command arrived in time."""
    COMMAND_REJECTED = 1 << 9
    """state only: the last command received was rejected (non-finite or out of limits)."""
    FAULT = 1 << 10
    """state only: the drive is in a fault."""


def command_size(n: int) -> int:
    """Length [bytes] of a command for n joints."""
    return HEADER.size + 16 * n


def state_size(n: int) -> int:
    """Length [bytes] of a state for n joints."""
    return HEADER.size + 16 * n + 4


def _readonly(a: np.ndarray) -> np.ndarray:
    """`a` as float64; a writable input is copied so the caller cannot change it later."""
    a = np.asarray(a, dtype=float)
    if a.flags.writeable:
        a = a.copy()
        a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True)
class JointCommand:
    """One joint command (server -> drive), kind 1.

    Attributes:
        seq: sender's message counter (u32, wraps).
        flags: ENABLED and/or STOP_LATCHED.
        stamp_ns: sender's wall clock when sent [ns since the Unix epoch].
        position: commanded joint positions (n,) [m or rad], read-only.
        velocity: feed-forward joint velocities (n,) [m/s or rad/s], read-only.
    """

    seq: int
    flags: Flags
    stamp_ns: int
    position: np.ndarray
    velocity: np.ndarray

    def __post_init__(self) -> None:
        _freeze_vectors(self)

    @property
    def n(self) -> int:
        """Number of joints."""
        return self.position.shape[0]


@dataclass(frozen=True, slots=True)
class JointState:
    """One joint state (drive -> server), kind 2.

    Attributes:
        seq: sender's message counter (u32, wraps).
        flags: any of `Flags`.
        stamp_ns: sender's wall clock when sent [ns since the Unix epoch].
        position: measured joint positions (n,) [m or rad], read-only.
        velocity: measured joint velocities (n,) [m/s or rad/s], read-only.
        last_command_seq: seq of the last command the drive applied (0: none yet).
    """

    seq: int
    flags: Flags
    stamp_ns: int
    position: np.ndarray
    velocity: np.ndarray
    last_command_seq: int

    def __post_init__(self) -> None:
        _freeze_vectors(self)

    @property
    def n(self) -> int:
        """Number of joints."""
        return self.position.shape[0]


def _freeze_vectors(msg: JointCommand | JointState) -> None:
    position = _readonly(msg.position)
    velocity = _readonly(msg.velocity)
    if position.ndim != 1 or velocity.shape != position.shape:
        raise WireError(
            "velocity",
            f"position and velocity must be 1-D of one length, got "
            f"{position.shape} and {velocity.shape}",
        )
    object.__setattr__(msg, "position", position)
    object.__setattr__(msg, "velocity", velocity)
    if not isinstance(msg.flags, Flags):
        object.__setattr__(msg, "flags", Flags(msg.flags))


# --- encoding ------------------------------------------------------------------------------


def _vectors(position, velocity) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(position, dtype=_F64)
    v = np.asarray(velocity, dtype=_F64)
    if p.ndim != 1 or not 0 < p.shape[0] <= _MAX_N:
        raise WireError("position", f"expected a 1-D array of 1..{_MAX_N} joints, got {p.shape}")
    if v.shape != p.shape:
        raise WireError("velocity", f"expected shape {p.shape} like position, got {v.shape}")
    return p, v


def _header(kind: int, n: int, seq: int, flags: int, stamp_ns: int) -> bytes:
    try:
        return HEADER.pack(MAGIC, VERSION, kind, n, seq, flags, stamp_ns)
    except struct.error:
        for field, value, bits in (("seq", seq, 32), ("flags", flags, 32), ("stamp", stamp_ns, 64)):
            if not 0 <= int(value) < 1 << bits:
                raise WireError(field, f"must fit in u{bits}, got {value}") from None
        raise


def encode_command(seq: int, flags: int, stamp_ns: int, position, velocity) -> bytes:
    """Encode a joint command (kind 1).

    Args:
        seq: message counter, 0 <= seq < 2**32.
        flags: `Flags` (ENABLED, STOP_LATCHED), or their int value.
        stamp_ns: sender's wall clock [ns], u64.
        position: (n,) joint positions [m or rad].
        velocity: (n,) feed-forward joint velocities [m/s or rad/s].

    Returns:
        The 24 + 16 n byte payload.

    Raises:
        WireError: a vector has the wrong shape or a header field does not fit its type.
    """
    p, v = _vectors(position, velocity)
    return b"".join((_header(COMMAND, p.shape[0], seq, flags, stamp_ns), p.tobytes(), v.tobytes()))


def encode_state(
    seq: int, flags: int, stamp_ns: int, position, velocity, last_command_seq: int
) -> bytes:
    """Encode a joint state (kind 2).

    Args:
        seq: message counter, 0 <= seq < 2**32.
        flags: any of `Flags`, or their int value.
        stamp_ns: sender's wall clock [ns], u64.
        position: (n,) joint positions [m or rad].
        velocity: (n,) joint velocities [m/s or rad/s].
        last_command_seq: seq of the last command applied, u32.

    Returns:
        The 28 + 16 n byte payload.

    Raises:
        WireError: a vector has the wrong shape or a header field does not fit its type.
    """
    p, v = _vectors(position, velocity)
    header = _header(STATE, p.shape[0], seq, flags, stamp_ns)
    try:
        tail = _U32.pack(last_command_seq)
    except struct.error:
        raise WireError(
            "seq", f"last_command_seq must fit in u32, got {last_command_seq}"
        ) from None
    return b"".join((header, p.tobytes(), v.tobytes(), tail))


# --- decoding ------------------------------------------------------------------------------


def decode(payload: bytes, expected_n: int | None = None) -> JointCommand | JointState:
    """Decode one payload of either kind.

    Args:
        payload: the bytes received.
        expected_n: number of joints the receiver works with; None accepts any n >= 1.

    Returns:
        A `JointCommand` (kind 1) or `JointState` (kind 2) with read-only arrays.

    Raises:
        WireError: wrong magic, version or kind, n (zero or not `expected_n`), or a length
            that does not match kind and n (truncated or too long). `field` names which.
    """
    if not isinstance(payload, bytes):
        payload = bytes(payload)  # a copy: the arrays below must not change under us
    size = len(payload)
    if size < HEADER.size:
        raise WireError("length", f"truncated: {size} bytes, the header alone is {HEADER.size}")
    magic, version, kind, n, seq, flags, stamp_ns = HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise WireError("magic", f"expected {MAGIC!r}, got {magic!r}")
    if version != VERSION:
        raise WireError("version", f"expected {VERSION}, got {version}")
    if kind not in _KIND_NAMES:
        raise WireError("kind", f"expected {COMMAND} (command) or {STATE} (state), got {kind}")
    if n == 0 or (expected_n is not None and n != expected_n):
        expected = "n >= 1" if expected_n is None else f"{expected_n}"
        raise WireError("n", f"expected {expected} joints, got {n}")
    want = command_size(n) if kind == COMMAND else state_size(n)
    if size != want:
        what = "truncated" if size < want else "too long"
        raise WireError(
            "length", f"{what}: a {_KIND_NAMES[kind]} for {n} joints is {want} bytes, got {size}"
        )
    values = np.frombuffer(payload, dtype=_F64, count=2 * n, offset=HEADER.size)
    position, velocity = values[:n], values[n:]
    if kind == COMMAND:
        return JointCommand(seq, Flags(flags), stamp_ns, position, velocity)
    (last,) = _U32.unpack_from(payload, HEADER.size + 16 * n)
    return JointState(seq, Flags(flags), stamp_ns, position, velocity, last)


def decode_command(payload: bytes, expected_n: int | None = None) -> JointCommand:
    """`decode`, and require a command (raises `WireError` on "kind" for a state)."""
    msg = decode(payload, expected_n)
    if not isinstance(msg, JointCommand):
        raise WireError("kind", f"expected {COMMAND} (command), got {STATE} (state)")
    return msg


_FLAGS: dict[int, Flags] = {}
_FLAGS_CACHED = 64  # distinct flags words kept (a drive sends a handful)
_new_object = object.__new__
_set_slot = object.__setattr__


def _flags(word: int) -> Flags:
    """`Flags(word)`, looked up after the first time (an IntFlag call costs about 1 µs)."""
    flags = _FLAGS.get(word)
    if flags is None:
        flags = Flags(word)
        if len(_FLAGS) < _FLAGS_CACHED:
            _FLAGS[word] = flags
    return flags


def decode_state(payload: bytes, expected_n: int | None = None) -> JointState:
    """`decode`, and require a state (raises `WireError` on "kind" for a command).

    A well-formed state of `expected_n` joints (every check of `decode` passed: magic,
    version, kind, n, length) is built without `JointState`'s own checks, which it meets by
    construction (read-only float64 views of `payload`, of one length); anything else goes
    through `decode` and its errors.
    """
    size = HEADER.size + 16 * expected_n + 4 if expected_n is not None else -1  # state_size
    if type(payload) is bytes and len(payload) == size:
        magic, version, kind, n, seq, flags, stamp_ns = HEADER.unpack_from(payload)
        if magic == MAGIC and version == VERSION and kind == STATE and n == expected_n:
            values = np.frombuffer(payload, dtype=_F64, count=2 * n, offset=HEADER.size)
            state = _new_object(JointState)
            _set_slot(state, "seq", seq)
            _set_slot(state, "flags", _flags(flags))
            _set_slot(state, "stamp_ns", stamp_ns)
            _set_slot(state, "position", values[:n])
            _set_slot(state, "velocity", values[n:])
            _set_slot(state, "last_command_seq", _U32.unpack_from(payload, size - 4)[0])
            return state
    msg = decode(payload, expected_n)
    if not isinstance(msg, JointState):
        raise WireError("kind", f"expected {STATE} (state), got {COMMAND} (command)")
    return msg
