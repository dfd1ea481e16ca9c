"""`/cram/status` (format version 3) encoded from the `Status` object, without its JSON form.

`StatusEncoder(schema)(status)` gives the bytes that
``compile_encoder(schema)(status_to_proto(status.to_json(), row_keys))`` gives, without
building the JSON dict first: each field's encoder reads the attribute and writes its tag and
value (an array's doubles with one ``tobytes``), and the values that rarely change between
statuses (the strings, the conditions, the fault counts) are encoded once and looked up
afterwards. It is compiled from the same declaration (`status_wire` and the schema derived
from it), so a field added to `Status` is encoded as well.

One difference, on values the controller does not produce: a non-finite number inside an
array (a joint vector, a closest point) is written as its 8 bytes here, where the JSON path
turns it into null and its protobuf encoding fails (a status lost). A non-finite scalar is
absent in both (read back as null).
"""

from __future__ import annotations

import math
import struct
import typing
from collections.abc import Callable
from typing import Any

import numpy as np

from cram_teleop.adapters.recording_proto import Field, Schema, tag, varint
from cram_teleop.control.status import Shape, Status, status_paths, status_wire

__all__ = ["StatusEncoder"]

_F8 = np.dtype("<f8")
_PACK_D = struct.Struct("<d").pack
_CACHE_LIMIT = 256  # distinct values kept per cached field (strings, condition sets, counts)
_ATTRIBUTES = {"Clearance": {"points": "points_base"}}
"""Where a nested object keeps a key of its JSON form under another attribute name."""

Encode = Callable[[Any], bytes]


def _cached(encode: Encode) -> Encode:
    """`encode` with its results kept for up to `_CACHE_LIMIT` distinct (hashable) values."""
    cache: dict = {}

    def cached(v):
        try:
            return cache[v]
        except KeyError:
            out = encode(v)
            if len(cache) < _CACHE_LIMIT:
                cache[v] = out
            return out
        except TypeError:  # not hashable
            return encode(v)

    return cached


def _doubles_bytes(v) -> bytes:
    if isinstance(v, np.ndarray) and v.dtype == _F8:
        return v.tobytes()
    return np.asarray(v, dtype=_F8).tobytes()


def _encoder(schema: Schema, f: Field, json: Any) -> Encode:
    """The bytes of field `f` (of JSON type `json`) holding the Python value `v` (not None)."""
    t, ld = f.type, tag(f.number, 2)
    if isinstance(json, Shape):
        return _object_encoder(schema, f, json)
    origin = typing.get_origin(json)
    if origin is list:
        (item,) = typing.get_args(json)
        if typing.get_origin(item) is list:  # rows: one message each (`recording_channels`)
            (values,) = schema.messages[t].fields
            row = _encoder(schema, values, item)
            return lambda v: b"".join(ld + varint(len(r)) + r for r in map(row, v))
        if t == "double":

            def doubles(v):
                b = _doubles_bytes(v)
                return ld + varint(len(b)) + b

            return doubles
        if t in schema.enums:
            number = {x: varint(k) for k, x in enumerate(schema.enums[t].values)}

            def enums(v):
                body = b"".join(number[x] for x in v)
                return ld + varint(len(body)) + body

            return _cached(lambda v: enums(tuple(v)) if isinstance(v, list) else enums(v))
        if t == "string":
            one = _encoder(schema, Field(f.name, f.number, t), str)
            return lambda v: b"".join(map(one, v))
        if t in ("int64", "bool"):

            def ints(v):
                body = b"".join(varint(int(x)) for x in v)
                return ld + varint(len(body)) + body

            return ints
        raise TypeError(f"{f.name}: no encoder for a list of {t}")
    if origin is dict:
        key_field, value_field = schema.messages[t].fields
        _, value_type = typing.get_args(json)
        key = _encoder(schema, key_field, str)
        value = _encoder(schema, value_field, value_type)

        def entries(items):
            out = []
            for k, x in items:
                e = key(k) + value(x)
                out.append(ld + varint(len(e)) + e)
            return b"".join(out)

        cached = _cached(entries)
        return lambda v: cached(tuple(v.items()))
    if t in schema.enums:
        head = tag(f.number, 0)
        number = {x: head + varint(k) for k, x in enumerate(schema.enums[t].values)}
        return number.__getitem__  # a str Enum member hashes as its value
    if t == "double":
        head = tag(f.number, 1)

        def double(v):
            x = float(v)
            return head + _PACK_D(x) if math.isfinite(x) else b""  # JSON null: absent

        return double
    if t in ("int64", "int32"):
        head = tag(f.number, 0)
        return lambda v: head + varint(int(v))
    if t == "sfixed64":
        head = tag(f.number, 1)
        return lambda v: head + struct.pack("<q", int(v))
    if t == "bool":
        true, false = tag(f.number, 0) + b"\x01", tag(f.number, 0) + b"\x00"
        return lambda v: true if v else false
    if t == "string":

        def string(v):
            b = v.encode()
            return ld + varint(len(b)) + b

        return _cached(string)
    raise TypeError(f"{f.name}: no encoder for {t}")


def _members(schema: Schema, m_name: str, fields) -> list[tuple[str, Encode]]:
    """(JSON key, encoder) of each field of message `m_name` (its `WireField`s `fields`)."""
    by_name = {g.name: g for g in schema.messages[m_name].fields}
    return [(wf.key, _encoder(schema, by_name[wf.key], wf.json)) for wf in fields]


def _object_encoder(schema: Schema, f: Field, shape: Shape) -> Encode:
    """A nested message from an object whose attributes are the shape's keys (a
    `PoseTarget`, `Measures`, `Clearance`)."""
    ld = tag(f.number, 2)
    alias = _ATTRIBUTES.get(shape.name, {})
    members = [(alias.get(k, k), e) for k, e in _members(schema, f.type, shape.fields)]

    def encode(obj) -> bytes:
        inner = b"".join(e(v) for a, e in members if (v := getattr(obj, a)) is not None)
        return ld + varint(len(inner)) + inner

    return encode


class StatusEncoder:
    """The `/cram/status` message of a `Status` (see the module docstring).

    Args:
        schema: `recording_channels.status_schema(cls)`.
        cls: the status class (`Status` or a subclass that adds fields).
    """

    def __init__(self, schema: Schema, cls: type = Status) -> None:
        wire = {wf.key: wf for wf in status_wire(cls)}
        root = {g.name: g for g in schema.messages[schema.root].fields}
        groups: dict[str, list[str]] = {}  # a dotted key's object: its attributes
        order: list[str] = []  # attributes and group keys, in JSON order
        for attr, path in status_paths(cls):
            if len(path) == 1:
                order.append(attr)
            elif path[0] not in groups:
                groups[path[0]] = [attr]
                order.append(path[0])
            else:
                groups[path[0]].append(attr)
        paths = dict(status_paths(cls))
        self._encoders: list[tuple[str | tuple[str, ...], Encode]] = []
        for name in order:
            if name in groups:
                f = root[name]
                members = _members(schema, f.type, wire[name].json.fields)
                encode = _group_encoder(tag(f.number, 2), [e for _, e in members])
                self._encoders.append((tuple(groups[name]), encode))
            else:
                key = paths[name][0]
                self._encoders.append((name, _encoder(schema, root[key], wire[key].json)))

    def __call__(self, status: Status) -> bytes:
        out = []
        for attr, encode in self._encoders:
            if type(attr) is tuple:
                out.append(encode([getattr(status, a) for a in attr]))
            elif (v := getattr(status, attr)) is not None:
                out.append(encode(v))
        return b"".join(out)


def _group_encoder(ld: bytes, encoders: list[Encode]) -> Encode:
    """The nested message of a dotted key (``ee.position``, ``ee.wxyz``): always present."""

    def encode(values) -> bytes:
        inner = b"".join(e(v) for e, v in zip(encoders, values, strict=True) if v is not None)
        return ld + varint(len(inner)) + inner

    return encode
