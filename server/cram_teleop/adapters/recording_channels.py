"""The recording's protobuf channels (formats 3 and 4): `/cram/tick` and `/cram/status`.

`tick_schema` is what replay feeds back (the tick's time and `TickInputs`) and the command;
`status_schema` is derived from `Status` (`status_wire`), as its JSON Schema is. `TickEncoder`
writes a tick with precomputed tags: the fixed part (tick, time, command, measured state) is a
few ``struct.pack``, ``ndarray.tobytes`` and NumPy integer operations; the rare parts (a new
target, a jog, events) go through the compiled generic encoders of
`cram_teleop.adapters.recording_proto`. Format 4 writes the command only on the ticks it is
told to (the status ticks) with a CRC-32 of those between, and the time and measured
position as the error of a prediction from the ticks before, bit for bit (`TickEncoder`);
`TickDecoder` reads them back in file order. `tick_from_proto` and `status_from_proto` turn
decoded messages into the dicts of formats 1 and 2, which replay and the research tools read.
"""

from __future__ import annotations

import json
import operator
import struct
import typing
import zlib
from collections.abc import Callable
from enum import Enum
from typing import Any

import numpy as np

from cram_teleop.adapters.recording_proto import (
    EnumType,
    Field,
    Message,
    ProtoError,
    Schema,
    decode,
    field_encoder,
    tag,
    varint,
)
from cram_teleop.control.messages import Command, TickInputs
from cram_teleop.control.status import Shape, Status, status_wire

__all__ = [
    "TickDecoder",
    "TickEncoder",
    "bits_float",
    "commands_crc32",
    "float_bits",
    "status_change_key",
    "status_from_proto",
    "status_row_keys",
    "status_schema",
    "status_to_proto",
    "tick_from_proto",
    "tick_schema",
    "wrap64",
]


# --- the channels' schemas -----------------------------------------------------------------


def _msg(name: str, *fields: tuple, map_entry: bool = False) -> Message:
    return Message(name, tuple(Field(*f) for f in fields), map_entry)


_TICK_MESSAGES = (
    _msg(
        "Tick",
        ("tick", 1, "sfixed64"),
        ("now", 2, "double"),
        ("command", 3, "Command"),
        ("measured", 4, "Measured"),
        ("drive_alive", 5, "bool"),
        ("target", 6, "Target"),
        ("twist", 7, "Twist"),
        ("joint_jog", 8, "JointJog"),
        ("events", 9, "Event", True),
        ("now_delta", 10, "sfixed64"),
        ("commands_crc32", 11, "int64"),
    ),
    _msg(
        "Command",
        ("position", 1, "double", True),
        ("velocity", 2, "double", True),
        ("enabled", 3, "bool"),
        ("stop_latched", 4, "bool"),
    ),
    _msg(
        "Measured",
        ("position", 1, "double", True),
        ("seq", 2, "sfixed64"),
        ("received_at", 3, "double"),
        ("flags", 4, "sfixed64"),
        ("position_delta", 5, "sfixed64", True),
        ("received_at_delta", 6, "sfixed64"),
    ),
    _msg(
        "Target",
        ("position", 1, "double", True),
        ("wxyz", 2, "double", True),
        ("received_at", 3, "double"),
        ("source", 4, "string"),
    ),
    _msg(
        "Twist",
        ("linear", 1, "double", True),
        ("angular", 2, "double", True),
        ("frame", 3, "string"),
        ("duration", 4, "double"),
        ("received_at", 5, "double"),
        ("source", 6, "string"),
    ),
    _msg(
        "JointJog",
        ("velocity", 1, "double", True),
        ("duration", 2, "double"),
        ("received_at", 3, "double"),
        ("source", 4, "string"),
    ),
    _msg(
        "Event",
        ("kind", 1, "string"),
        ("config_json", 2, "string"),  # the config patch as JSON text (free-form, rare)
        ("reason", 3, "string"),
        ("source", 4, "string"),
    ),
)


def tick_schema() -> Schema:
    """`/cram/tick`: what replay feeds back (the tick's time and inputs) and the command."""
    return Schema("Tick", {m.name: m for m in _TICK_MESSAGES}, {})


_ROW = "values"  # the one field of a row message: a list of lists' inner list


def _status_type(wf, messages: dict, enums: dict) -> tuple[str, bool]:
    """(protobuf type, repeated) of one `WireField`, adding nested types to the dicts."""
    j = wf.json
    if isinstance(j, Shape):
        fields = []
        for k, sub in enumerate(j.fields, 1):
            t, rep = _status_type(sub, messages, enums)
            fields.append(Field(sub.key, k, t, rep, rep and sub.nullable))
        messages[j.name] = Message(j.name, tuple(fields))
        return j.name, False
    if isinstance(j, type) and issubclass(j, Enum):
        enums[j.__name__] = EnumType(j.__name__, tuple(m.value for m in j))
        return j.__name__, False
    if j in (int, float, str, bool):
        return {int: "int64", float: "double", str: "string", bool: "bool"}[j], False
    origin = typing.get_origin(j)
    if origin is list:
        (item,) = typing.get_args(j)
        t, rep = _status_type(type(wf)(wf.key, item), messages, enums)
        if rep:  # protobuf has no list of lists: each row a message (`_ROW`)
            name = "".join(p.capitalize() for p in wf.key.split("_")) + "Row"
            messages[name] = _msg(name, (_ROW, 1, t, True))
            return name, True
        return t, True
    if origin is dict:
        key, value = typing.get_args(j)
        kt, _ = _status_type(type(wf)(wf.key, key), messages, enums)
        vt, _ = _status_type(type(wf)(wf.key, value), messages, enums)
        name = "".join(p.capitalize() for p in wf.key.split("_")) + "Entry"
        messages[name] = _msg(name, ("key", 1, kt), ("value", 2, vt), map_entry=True)
        return name, True
    raise TypeError(f"no protobuf type for the status field {wf.key}: {j!r}")


def status_schema(cls: type = Status) -> Schema:
    """`/cram/status`, derived from `status_wire` (field numbers in the JSON's key order;
    each file carries its own, so a later `Status` still reads older files)."""
    messages: dict[str, Message] = {}
    enums: dict[str, EnumType] = {}
    fields = []
    for k, wf in enumerate(status_wire(cls), 1):
        t, rep = _status_type(wf, messages, enums)
        fields.append(Field(wf.key, k, t, rep, rep and wf.nullable))
    messages = {cls.__name__: Message(cls.__name__, tuple(fields)), **messages}
    return Schema(cls.__name__, messages, enums)


# --- the tick: the fast path ---------------------------------------------------------------


_F8 = np.dtype("<f8")


def _f8(a) -> bytes:
    """The little-endian doubles of `a` (`tobytes` alone when `a` is already of them)."""
    if type(a) is np.ndarray and a.dtype is _F8:  # numpy's built-in dtypes are singletons
        return a.tobytes()
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


_I8 = np.dtype("<i8")
_PACK_F = struct.Struct("<d").pack
_UNPACK_F = struct.Struct("<d").unpack
_PACK_I = struct.Struct("<q").pack
_UNPACK_I = struct.Struct("<q").unpack
_HALF, _MASK = 1 << 63, (1 << 64) - 1


def float_bits(x: float) -> int:
    """The IEEE 754 bits of the double `x` as a signed 64-bit integer."""
    return _UNPACK_I(_PACK_F(x))[0]


def bits_float(b: int) -> float:
    """The double whose IEEE 754 bits are the signed 64-bit integer `b`."""
    return _UNPACK_F(_PACK_I(b))[0]


def wrap64(v: int) -> int:
    """`v` modulo 2**64 as a signed 64-bit integer (what int64 arithmetic gives)."""
    return ((v + _HALF) & _MASK) - _HALF


def _bits_array(a) -> np.ndarray:
    """The IEEE bits of the doubles of `a` (a copy) as int64."""
    return np.array(a, dtype=_F8).view(_I8)


def commands_crc32(cmd: Command, crc: int = 0) -> int:
    """CRC-32 (`zlib.crc32`) of one command, continuing `crc`: its position's and velocity's
    little-endian doubles, then one byte each for ``enabled`` and ``stop_latched``. Format 4
    writes the CRC of every command since the last one it wrote in full (`TickEncoder`)."""
    crc = zlib.crc32(_f8(cmd.position), crc)
    crc = zlib.crc32(_f8(cmd.velocity), crc)
    return zlib.crc32(_FLAG_BYTES[bool(cmd.enabled), bool(cmd.stop_latched)], crc)


_FLAG_BYTES = {(e, s): bytes((e, s)) for e in (0, 1) for s in (0, 1)}


class TickEncoder:
    """Encodes `/cram/tick` messages for a robot of `n` joints (the layout of `tick_schema`).

    Format 4 (lossless, a message per tick; docs/research.md, "/cram/tick"):

    - the command in full only when `encode` is told so (``command=True``: the recorder's
      status ticks), with ``commands_crc32``, the CRC-32 of every command since the one
      written before (`commands_crc32`, this tick's included); on the other ticks nothing
      of the command (replay recomputes it and checks the CRC);
    - ``now`` and the measured position predicted by linear extrapolation of their IEEE bit
      patterns as 64-bit integers (``2 b[k-1] - b[k-2]``, wrapping), the prediction's
      error written instead (``now_delta``, ``measured.position_delta``: sfixed64, whose
      high bytes are zero while the values move smoothly, which zstd packs); integer
      arithmetic on the bits, so every double (-0.0, subnormals, inf, NaN payloads) comes
      back bit for bit on any machine; ``measured.received_at`` as its bits minus those of
      ``now`` (``received_at_delta``);
    - a key tick (the first after `reset`: the recorder resets at each new chunk, so every
      chunk decodes on its own; and the first after a tick not encoded, so a predicted tick
      always follows the tick it is predicted from) writes ``now`` and the measured
      position as doubles.

    A tick with only a command and (maybe) a measured state costs a few ``struct.pack``,
    ``tobytes`` and NumPy integer operations; a new target, jog or events go through the
    generic encoders. The decoder is `TickDecoder`.

    Args:
        n: joints.
        json_default: for an event's config patch (`json.dumps`'s ``default``).
    """

    def __init__(self, n: int, json_default: Callable[[Any], Any] | None = None) -> None:
        self._schema = tick_schema()
        self._json_default = json_default
        vec = varint(8 * n)
        self._n = n
        self._shape = (n,)
        inner_cmd = 2 * (1 + len(vec) + 8 * n) + 4
        self._cmd_head = tag(3, 2) + varint(inner_cmd) + tag(1, 2) + vec
        self._cmd_vel = tag(2, 2) + vec
        self._flags = {
            (e, s): bytes((0x18, e, 0x20, s)) for e in (0, 1) for s in (0, 1)
        }  # fields 3, 4 (bool, varint)
        self._crc_tag = tag(11, 0)
        inner_meas = 1 + len(vec) + 8 * n + 3 * 9
        self._meas_raw = tag(4, 2) + varint(inner_meas) + tag(1, 2) + vec  # position
        self._meas_delta = tag(4, 2) + varint(inner_meas) + tag(5, 2) + vec  # position_delta
        # seq (2), received_at_delta (6), flags (4)
        self._meas_tail = struct.Struct("<BqBqBq")
        self._head_raw = struct.Struct("<BqBd")  # tick (1, sfixed64), now (2, double)
        self._head_delta = struct.Struct("<BqBq")  # tick (1), now_delta (10, sfixed64)
        self._alive = {True: b"\x28\x01", False: b"\x28\x00", None: b""}
        self._encoders = {
            f.name: field_encoder(self._schema, f) for f in self._schema.messages["Tick"].fields
        }
        self.crc = 0
        """CRC-32 of the commands encoded since the last one written in full."""
        self.reset(file=True)

    def reset(self, file: bool = False) -> None:
        """The next tick is a key tick (``now`` and the measured position as doubles);
        `file`: also restart the commands' CRC (a new file)."""
        # the prediction 2 b[k-1] - b[k-2] as b[k-1] + d[k-1], d the difference of the bits
        # (None after a key tick: a prediction of b[k-1] alone)
        self._now_prev = self._now_d = None
        self._m_prev = self._m_d = None  # int64 arrays (n,)
        self._tick = None  # the tick encoded last
        if file:
            self.crc = 0

    def encode(
        self, tick: int, now: float, cmd: Command, inputs: TickInputs, command: bool = True
    ) -> bytes:
        """The `/cram/tick` message of one tick (`tick`, its time `now` [s]); `command`:
        write the command in full (and the CRC since the last one written)."""
        position, velocity, shape = cmd.position, cmd.velocity, self._shape
        if position.shape != shape or velocity.shape != shape:
            raise ProtoError(f"command of {position.shape} joints, expected {self._n}")
        if self._tick is None or tick != self._tick + 1:  # the first, or after dropped ticks
            self.reset()
        self._tick = tick
        nb = _UNPACK_I(_PACK_F(now))[0]
        prev = self._now_prev
        if prev is None:
            head = self._head_raw.pack(0x09, tick, 0x11, now)
            self._now_d = 0
        else:
            d = ((nb - prev + _HALF) & _MASK) - _HALF
            r = ((d - self._now_d + _HALF) & _MASK) - _HALF
            head = self._head_delta.pack(0x09, tick, 0x51, r)
            self._now_d = d
        self._now_prev = nb
        pb, vb = _f8(position), _f8(velocity)
        flags = bool(cmd.enabled), bool(cmd.stop_latched)
        crc = zlib.crc32(b"".join((pb, vb, _FLAG_BYTES[flags])), self.crc)
        if command:
            parts = [
                head,
                self._cmd_head,
                pb,
                self._cmd_vel,
                vb,
                self._flags[flags],
                self._crc_tag,
                varint(crc),
            ]
            self.crc = 0
        else:
            parts = [head]
            self.crc = crc
        m = inputs.measured
        if m is not None:
            if m.position.shape == shape:
                parts.append(self._measured(m, nb))
            else:  # never from the loop (the drive guard checks the shape): still recorded
                parts.append(self._generic("measured", _measured_json(m)))
                self._m_prev = self._m_d = None
        parts.append(self._alive[inputs.drive_alive])
        if inputs.target is not None or inputs.twist is not None or inputs.joint_jog is not None:
            parts.append(self._rare_inputs(inputs))
        if inputs.events:
            parts.append(self._generic("events", [self._event(e) for e in inputs.events]))
        return b"".join(parts)

    def _measured(self, m, now_bits: int) -> bytes:
        p = m.position
        # the bits, without a copy: the recorder's items are not touched after the tick
        b = p.view(_I8) if type(p) is np.ndarray and p.dtype is _F8 else _bits_array(p)
        prev = self._m_prev
        if prev is None:
            body = self._meas_raw + b.tobytes()  # the doubles' own bytes
        else:
            d = b - prev  # int64: wraps
            r = d if self._m_d is None else d - self._m_d
            body = self._meas_delta + r.tobytes()
            self._m_d = d
        self._m_prev = b
        ra = ((_UNPACK_I(_PACK_F(m.received_at))[0] - now_bits + _HALF) & _MASK) - _HALF
        return body + self._meas_tail.pack(0x11, m.seq, 0x31, ra, 0x21, m.flags)

    def encode_batch(self, ticks: list[tuple]) -> list[bytes]:
        """`encode` of each of `ticks` ((tick, now, cmd, inputs, command) each), in order:
        the same bytes, with the NumPy work done once for the batch when its ticks follow
        one another and each has a measured state and nothing rare (the loop's ticks);
        else tick by tick."""
        n, shape = self._n, self._shape
        if len(ticks) < 2:
            return [self.encode(*t) for t in ticks]
        first = ticks[0][0]
        for j, (tick, _, cmd, inputs, _) in enumerate(ticks):
            m = inputs.measured
            if (
                tick != first + j
                or m is None
                or m.position.shape != shape
                or cmd.position.shape != shape
                or cmd.velocity.shape != shape
                or inputs.target is not None
                or inputs.twist is not None
                or inputs.joint_jog is not None
                or inputs.events
            ):
                return [self.encode(*t) for t in ticks]
        if self._tick is None or first != self._tick + 1:
            self.reset()
        self._tick = ticks[-1][0]
        count = len(ticks)
        now_bits = np.array([t[1] for t in ticks], dtype=_F8).view(_I8)
        meas = [t[3].measured for t in ticks]
        m_bits = np.array([m.position for m in meas], dtype=_F8).view(_I8)
        ra = np.array([m.received_at for m in meas], dtype=_F8).view(_I8) - now_bits
        now_r = self._residuals(now_bits, "_now_prev", "_now_d", 0)
        m_r = self._residuals(m_bits, "_m_prev", "_m_d", None)
        rows = np.empty((count, 16 * n + 2), dtype=np.uint8)
        rows[:, : 8 * n] = np.array([t[2].position for t in ticks], dtype=_F8).view(np.uint8)
        rows[:, 8 * n : 16 * n] = np.array([t[2].velocity for t in ticks], dtype=_F8).view(np.uint8)
        rows[:, 16 * n] = [bool(t[2].enabled) for t in ticks]
        rows[:, 16 * n + 1] = [bool(t[2].stop_latched) for t in ticks]
        cmd_bytes = rows.tobytes()
        row, half = 16 * n + 2, 8 * n
        m_raw = m_bits.tobytes()
        now_list, ra_list = now_r, ra.tolist()
        head_raw, head_delta, tail = self._head_raw.pack, self._head_delta.pack, self._meas_tail
        crc, since = self.crc, 0
        out = []
        for j, (tick, now, cmd, inputs, command) in enumerate(ticks):
            r = now_list[j]
            parts = [
                head_raw(0x09, tick, 0x11, now) if r is None else head_delta(0x09, tick, 0x51, r)
            ]
            if command:
                a = j * row
                crc = zlib.crc32(cmd_bytes[since * row : a + row], crc)
                since = j + 1
                parts += (
                    self._cmd_head,
                    cmd_bytes[a : a + half],
                    self._cmd_vel,
                    cmd_bytes[a + half : a + 2 * half],
                    self._flags[bool(cmd.enabled), bool(cmd.stop_latched)],
                    self._crc_tag,
                    varint(crc),
                )
                crc = 0
            m = meas[j]
            body = m_raw[j * half : (j + 1) * half] if m_r[j] is None else m_r[j]
            parts += (
                self._meas_raw if m_r[j] is None else self._meas_delta,
                body,
                tail.pack(0x11, m.seq, 0x31, ra_list[j], 0x21, m.flags),
                self._alive[inputs.drive_alive],
            )
            out.append(b"".join(parts))
        self.crc = zlib.crc32(cmd_bytes[since * row :], crc)
        return out

    def _residuals(self, bits: np.ndarray, prev_name: str, d_name: str, key_d) -> list:
        """Per tick of the batch: None (written as is: a key) or the prediction's error of
        `bits` (int64 of shape (N,) or (N, n)): what `encode` gives tick by tick, with the
        encoder's state (`prev_name`, `d_name`) taken and left as it leaves it."""
        prev, d_prev = getattr(self, prev_name), getattr(self, d_name)
        out: list = []
        if prev is None:  # the batch's first value is a key
            out.append(None)
            d_prev, prev, bits_rest = key_d, bits[0], bits[1:]
        else:
            bits_rest = bits
        if len(bits_rest):
            ext = np.concatenate((np.asarray(prev)[None], bits_rest))  # int64: wraps
            d = np.diff(ext, axis=0)
            dd = d.copy()
            if d_prev is not None:
                dd[0] -= d_prev
            dd[1:] -= d[:-1]
            if dd.ndim == 1:
                out += dd.tolist()
            else:
                raw = dd.tobytes()
                w = dd.shape[1] * 8
                out += [raw[i * w : (i + 1) * w] for i in range(len(dd))]
            d_prev = d[-1] if d.ndim > 1 else int(d[-1])
        setattr(self, prev_name, bits[-1] if bits.ndim > 1 else int(bits[-1]))
        setattr(self, d_name, d_prev)
        return out

    def _generic(self, name: str, value) -> bytes:
        return self._encoders[name](value)

    def _event(self, e) -> dict:
        config = None
        if e.config is not None:
            config = json.dumps(
                e.config, separators=(",", ":"), allow_nan=False, default=self._json_default
            )
        return {"kind": e.kind.value, "config_json": config, "reason": e.reason, "source": e.source}

    def _rare_inputs(self, inputs: TickInputs) -> bytes:
        out = b""
        if inputs.target is not None:
            t, at, source = inputs.target
            d = {"position": t.position, "wxyz": t.wxyz, "received_at": at, "source": source}
            out += self._generic("target", d)
        if inputs.twist is not None:
            j, at, source = inputs.twist
            d = {
                "linear": j.linear,
                "angular": j.angular,
                "frame": j.frame,
                "duration": j.duration,
                "received_at": at,
                "source": source,
            }
            out += self._generic("twist", d)
        if inputs.joint_jog is not None:
            j, at, source = inputs.joint_jog
            d = {"velocity": j.velocity, "duration": j.duration, "received_at": at}
            out += self._generic("joint_jog", {**d, "source": source})
        return out


def _measured_json(m) -> dict:
    return {
        "position": np.asarray(m.position, dtype=float).ravel().tolist(),
        "seq": int(m.seq),
        "received_at": m.received_at,
        "flags": int(m.flags),
    }


class TickDecoder:
    """Decodes the `/cram/tick` messages of one file, in file order (formats 3 and 4): a
    format-4 tick's predicted fields (`TickEncoder`) need the ticks before it since the
    last key tick. Calling it gives `tick_from_proto`'s dict.

    Args:
        schema: the file's tick schema (`recording_proto.schema_from_descriptor_set`).

    Raises (when called):
        ProtoError: the bytes do not decode, or a predicted field comes without the key
            tick before it (a message lost): the ticks up to the next key tick raise too.
    """

    def __init__(self, schema: Schema) -> None:
        self._schema = schema
        self._now_prev = self._now_d = None  # as `TickEncoder` keeps them
        self._m_prev = self._m_d = None
        self._tick = None  # the tick decoded last

    def __call__(self, data: bytes) -> dict:
        d = decode(self._schema, data)
        delta, tick = d.get("now_delta"), d["tick"]
        follows = self._tick is not None and tick == self._tick + 1
        self._tick = None  # until this one has decoded
        if d["now"] is not None:  # a key tick, or format 3
            nb = float_bits(d["now"])
            self._now_d = 0
        elif delta is not None and self._now_prev is not None and follows:
            self._now_d = wrap64(delta + self._now_d)
            nb = wrap64(self._now_prev + self._now_d)
            d["now"] = bits_float(nb)
        else:  # a message lost before it (or cut): nothing decodes until the next key tick
            self._now_prev = self._now_d = self._m_prev = self._m_d = None
            raise ProtoError("a predicted tick without the tick it is predicted from")
        self._now_prev = nb
        m = d.get("measured")
        if m is not None:
            self._measured(m, nb)
        self._tick = tick
        return tick_from_proto(d)

    def _measured(self, m: dict, now_bits: int) -> None:
        r = m.pop("position_delta", None)
        if r:
            if self._m_prev is None or len(r) != len(self._m_prev):
                self._m_prev = self._m_d = None
                raise ProtoError("a measured position_delta without the key tick before it")
            d = np.array(r, dtype=_I8)
            if self._m_d is not None:
                d += self._m_d  # wraps as the encoder's did
            b = self._m_prev + d
            m["position"] = b.view(_F8).tolist()
            self._m_d = d
        else:  # as written (a key tick, format 3)
            b = _bits_array(m["position"]) if m["position"] else None
            self._m_d = None
        self._m_prev = b
        ra = m.pop("received_at_delta", None)
        if m["received_at"] is None and ra is not None:
            m["received_at"] = bits_float(wrap64(ra + now_bits))


def tick_from_proto(d: dict) -> dict:
    """A decoded `/cram/tick` message in the JSON form of formats 1 and 2: ``{"tick",
    "now", "inputs": {...}, "command": {...}}`` (`recording_format.tick_inputs_from_json`
    reads its "inputs"), and ``"commands_crc32"`` (format 4; None before). Format 4's
    predicted fields are rebuilt by `TickDecoder` (which calls this); a format-4 tick
    without its command has ``"command"`` None."""
    events = [
        {
            "kind": e["kind"],
            "config": None if e["config_json"] is None else json.loads(e["config_json"]),
            "reason": e["reason"] or "",
            "source": e["source"] or "",
        }
        for e in d["events"]
    ]
    inputs = {
        "target": d["target"],
        "twist": d["twist"],
        "joint_jog": d["joint_jog"],
        "measured": d["measured"],
        "drive_alive": d["drive_alive"],
        "events": events,
    }
    return {
        "tick": d["tick"],
        "now": d["now"],
        "inputs": inputs,
        "command": d["command"],
        "commands_crc32": d.get("commands_crc32"),
    }


status_change_key = operator.attrgetter(
    "code",
    "activity",
    "mode",
    "conditions",
    "enabled",
    "stop_latched",
    "drive_connected",
    "config_version",
)
"""What of a status format 3 writes a status at every change of (a tuple of them)."""


def _list_of_lists(fields) -> dict[str, Any]:
    """{key: None, or the same for a nested Shape} of the list-of-lists keys of `fields`."""
    out: dict[str, Any] = {}
    for wf in fields:
        if isinstance(wf.json, Shape):
            if inner := _list_of_lists(wf.json.fields):
                out[wf.key] = inner
        elif typing.get_origin(wf.json) is list:
            (item,) = typing.get_args(wf.json)
            if typing.get_origin(item) is list:
                out[wf.key] = None
    return out


def _rows(d: dict | None, keys: dict, wrap: bool) -> dict | None:
    """`d` with its lists of lists as row messages (`wrap`) or back; a copy where changed."""
    if d is None or not keys:
        return d
    d = dict(d)
    for k, inner in keys.items():
        v = d.get(k)
        if v is None:
            continue
        if inner is not None:
            d[k] = _rows(v, inner, wrap)
        else:
            d[k] = [{_ROW: r} for r in v] if wrap else [r[_ROW] for r in v]
    return d


def status_row_keys(cls: type = Status) -> dict[str, Any]:
    """Where `status_to_proto` finds the lists of lists of `cls`'s JSON form (built once)."""
    return _list_of_lists(status_wire(cls))


def status_to_proto(d: dict, row_keys: dict[str, Any]) -> dict:
    """`Status.to_json`'s dict in the shape of `status_schema` (its lists of lists, at
    `status_row_keys`, as row messages: a clearance's two closest points)."""
    return _rows(d, row_keys, wrap=True)


def _nullable_lists(fields) -> dict[str, Any]:
    """{key: None or the same for a nested Shape} of the nullable list keys of `fields`."""
    out: dict[str, Any] = {}
    for wf in fields:
        if isinstance(wf.json, Shape):
            if inner := _nullable_lists(wf.json.fields):
                out[wf.key] = inner
        elif wf.nullable and typing.get_origin(wf.json) is list:
            out[wf.key] = None
    return out


def _restore_nulls(d: dict | None, keys: dict) -> None:
    if d is None:
        return
    for k, inner in keys.items():
        if inner is None:
            if d.get(k) == []:
                d[k] = None
        else:
            _restore_nulls(d.get(k), inner)


def status_from_proto(d: dict, cls: type = Status) -> dict:
    """A decoded `/cram/status` message as `Status.to_json` gives it: an absent nullable list
    (``q_measured`` before the drive reports) is null, not [] (a descriptor has no nulls)."""
    _restore_nulls(d, _nullable_lists(status_wire(cls)))
    return _rows(d, _list_of_lists(status_wire(cls)), wrap=False)
