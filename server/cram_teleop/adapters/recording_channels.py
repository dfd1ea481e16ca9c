"""The recording's protobuf channels (format version 3): `/cram/tick` and `/cram/status`.

`tick_schema` is what replay feeds back (the tick's time and `TickInputs`) and the command;
`status_schema` is derived from `Status` (`status_wire`), as its JSON Schema is. `TickEncoder`
writes a tick with precomputed tags: the fixed part (tick, time, command, measured state) is a
few ``struct.pack`` and ``ndarray.tobytes`` calls; the rare parts (a new target, a jog,
events) go through the compiled generic encoders of `cram_teleop.adapters.recording_proto`.
`tick_from_proto` and `status_from_proto` turn decoded messages into the dicts of formats 1
and 2, which replay and the research tools read.
"""

from __future__ import annotations

import json
import operator
import struct
import typing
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
    field_encoder,
    tag,
    varint,
)
from cram_teleop.control.messages import Command, TickInputs
from cram_teleop.control.status import Shape, Status, status_wire

__all__ = [
    "TickEncoder",
    "status_change_key",
    "status_from_proto",
    "status_row_keys",
    "status_schema",
    "status_to_proto",
    "tick_from_proto",
    "tick_schema",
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


class TickEncoder:
    """Encodes `/cram/tick` messages for a robot of `n` joints (the layout of `tick_schema`).

    A tick with only a command and (maybe) a measured state costs a few ``struct.pack`` and
    ``tobytes`` calls; a new target, jog or events go through `encode`.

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
        inner_meas = 1 + len(vec) + 8 * n + 3 * 9
        self._meas_head = tag(4, 2) + varint(inner_meas) + tag(1, 2) + vec
        self._meas_tail = struct.Struct("<BqBdBq")  # seq (2), received_at (3), flags (4)
        self._head = struct.Struct("<BqBd")  # tick (1, sfixed64), now (2, double)
        self._alive = {True: b"\x28\x01", False: b"\x28\x00", None: b""}
        self._encoders = {
            f.name: field_encoder(self._schema, f) for f in self._schema.messages["Tick"].fields
        }

    def encode(self, tick: int, now: float, cmd: Command, inputs: TickInputs) -> bytes:
        """The `/cram/tick` message of one tick (`tick`, its time `now` [s])."""
        position, velocity, shape = cmd.position, cmd.velocity, self._shape
        if position.shape != shape or velocity.shape != shape:
            raise ProtoError(f"command of {position.shape} joints, expected {self._n}")
        head = self._head.pack(0x09, tick, 0x11, now)
        flags = self._flags[bool(cmd.enabled), bool(cmd.stop_latched)]
        m = inputs.measured
        rare = (
            inputs.target is not None
            or inputs.twist is not None
            or inputs.joint_jog is not None
            or inputs.events
        )
        if m is not None and not rare and m.position.shape == shape:  # the loop's every tick
            return b"".join(
                (
                    head,
                    self._cmd_head,
                    _f8(position),
                    self._cmd_vel,
                    _f8(velocity),
                    flags,
                    self._meas_head,
                    _f8(m.position),
                    self._meas_tail.pack(0x11, m.seq, 0x19, m.received_at, 0x21, m.flags),
                    self._alive[inputs.drive_alive],
                )
            )
        parts = [head, self._cmd_head, _f8(position), self._cmd_vel, _f8(velocity), flags]
        if m is not None:
            if m.position.shape == shape:
                parts += (
                    self._meas_head,
                    _f8(m.position),
                    self._meas_tail.pack(0x11, m.seq, 0x19, m.received_at, 0x21, m.flags),
                )
            else:  # never from the loop (the drive guard checks the shape): still recorded
                parts.append(self._generic("measured", _measured_json(m)))
        parts.append(self._alive[inputs.drive_alive])
        if inputs.target is not None or inputs.twist is not None or inputs.joint_jog is not None:
            parts.append(self._rare_inputs(inputs))
        if inputs.events:
            parts.append(self._generic("events", [self._event(e) for e in inputs.events]))
        return b"".join(parts)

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


def tick_from_proto(d: dict) -> dict:
    """A decoded `/cram/tick` message in the JSON form of formats 1 and 2: ``{"tick",
    "now", "inputs": {...}, "command": {...}}`` (`recording_format.tick_inputs_from_json`
    reads its "inputs")."""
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
    return {"tick": d["tick"], "now": d["now"], "inputs": inputs, "command": d["command"]}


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
