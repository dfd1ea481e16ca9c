"""Protobuf for the recording (format version 3): schemas, and an encoding without generated code.

The one adapter around `protobuf` (``google.protobuf``), used only for the schemas: a schema
is declared as plain `Message`s, written into the file as a ``FileDescriptorSet`` (what
Foxglove and every protobuf reader decode with) by `descriptor_set`, and read back from the
file by `schema_from_descriptor_set`, so a file is decoded by the field numbers it was
written with. The bytes are encoded (`compile_encoder`, `encode`) and decoded (`decode`) here,
from and to dicts of JSON values, without generated code or per-message protobuf objects. The
recording's channels and the fast per-tick encoder are in
`cram_teleop.adapters.recording_channels`.

Wire format (proto2, the protobuf encoding): each present field is a tag (its number << 3 |
wire type, as a varint) and its value; doubles are 8 little-endian bytes (wire type 1), so a
float read back is the same float, bit for bit (NaN payloads and -0.0 included); repeated
doubles are packed (wire type 2: a varint byte length, then the doubles); integers are
varints (``int64``, two's complement for negatives) or 8 fixed bytes (``sfixed64``); strings
and nested messages are length-delimited. A field that is absent reads as None (a null of the
JSON form), an absent repeated field as [] (as {} for a map).

Enum values are named ``<ENUM>_<VALUE>`` (protobuf scopes enum values by package, and
``DRIVE_LOST`` is both a `StatusCode` and an `Activity`); decoding strips the prefix.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2

__all__ = [
    "PACKAGE",
    "EnumType",
    "Field",
    "Message",
    "ProtoError",
    "Schema",
    "compile_encoder",
    "decode",
    "descriptor_set",
    "encode",
    "field_encoder",
    "schema_from_descriptor_set",
    "tag",
    "varint",
]

PACKAGE = "cram"
_SCALARS = {
    # type: (wire type, FieldDescriptorProto type)
    "double": (1, descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE),
    "sfixed64": (1, descriptor_pb2.FieldDescriptorProto.TYPE_SFIXED64),
    "int64": (0, descriptor_pb2.FieldDescriptorProto.TYPE_INT64),
    "int32": (0, descriptor_pb2.FieldDescriptorProto.TYPE_INT32),
    "bool": (0, descriptor_pb2.FieldDescriptorProto.TYPE_BOOL),
    "string": (2, descriptor_pb2.FieldDescriptorProto.TYPE_STRING),
}
_FDP = descriptor_pb2.FieldDescriptorProto


class ProtoError(ValueError):
    """Bytes or a descriptor that do not decode as the schema says."""


@dataclass(frozen=True)
class Field:
    """One field: `type` is a scalar (``double``, ``sfixed64``, ``int64``, ``bool``,
    ``string``) or the name of a `Message` or `EnumType` of the same `Schema`. `nullable`
    (repeated fields only): absent reads as None instead of []."""

    name: str
    number: int
    type: str
    repeated: bool = False
    nullable: bool = False


@dataclass(frozen=True)
class Message:
    """A message type; `map_entry`: the (key, value) entry of a map field, read as a dict."""

    name: str
    fields: tuple[Field, ...]
    map_entry: bool = False


@dataclass(frozen=True)
class EnumType:
    """An enum: `values` are the JSON strings, numbered from 0 in order."""

    name: str
    values: tuple[str, ...]

    @property
    def prefix(self) -> str:
        return "".join("_" + c if c.isupper() and i else c for i, c in enumerate(self.name)).upper()


@dataclass(frozen=True)
class Schema:
    """The types of one channel: `root` is its message (the MCAP schema's name, with
    `package`). A type named with dots (``google.protobuf.Timestamp``) is of that package
    (a file of its own in the descriptor set); the others are of `package`."""

    root: str
    messages: Mapping[str, Message]
    enums: Mapping[str, EnumType]
    package: str = PACKAGE
    syntax: str = "proto2"

    @property
    def full_name(self) -> str:
        return f"{self.package}.{self.root}"

    def qualified(self, name: str) -> str:
        """The full protobuf name of the type `name`, with a leading dot."""
        return f".{name}" if "." in name else f".{self.package}.{name}"


# --- descriptors ---------------------------------------------------------------------------


def descriptor_set(schema: Schema) -> bytes:
    """The serialized ``FileDescriptorSet`` of `schema` (the MCAP schema data for encoding
    ``protobuf``): one file for `schema.package` (``<package>/<root>.proto``) with every type
    at package level, after one file per other package it uses
    (``google.protobuf.Timestamp``: ``google/protobuf/timestamp.proto``)."""
    files: dict[str, descriptor_pb2.FileDescriptorProto] = {}

    def file_of(name: str) -> tuple[descriptor_pb2.FileDescriptorProto, str]:
        package, _, short = name.rpartition(".")
        package = package or schema.package
        if package not in files:
            stem = schema.root if package == schema.package else short.lower()
            files[package] = descriptor_pb2.FileDescriptorProto(
                name=f"{package.replace('.', '/')}/{stem}.proto",
                package=package,
                syntax=schema.syntax,
            )
        return files[package], short

    file_of(schema.root)
    for e in schema.enums.values():
        fd, short = file_of(e.name)
        ed = fd.enum_type.add(name=short)
        for k, v in enumerate(e.values):
            ed.value.add(name=f"{e.prefix}_{v}", number=k)
    for m in schema.messages.values():
        fd, short = file_of(m.name)
        md = fd.message_type.add(name=short)
        if m.map_entry:
            md.options.map_entry = True
        for f in m.fields:
            fdp = md.field.add(name=f.name, number=f.number)
            fdp.label = _FDP.LABEL_REPEATED if f.repeated else _FDP.LABEL_OPTIONAL
            if f.type in _SCALARS:
                fdp.type = _SCALARS[f.type][1]
                if f.repeated and f.type != "string":
                    fdp.options.packed = True
                continue
            fdp.type_name = schema.qualified(f.type)
            if fdp.type_name.rpartition(".")[0][1:] != fd.package:
                dep = file_of(f.type)[0].name
                if dep not in fd.dependency:
                    fd.dependency.append(dep)
            if f.type in schema.enums:
                fdp.type = _FDP.TYPE_ENUM
                if f.repeated:
                    fdp.options.packed = True
            else:
                fdp.type = _FDP.TYPE_MESSAGE
    root = files.pop(schema.package)
    ordered = [*files.values(), root]  # dependencies first
    return descriptor_pb2.FileDescriptorSet(file=ordered).SerializeToString()


_TYPE_NAMES = {v[1]: k for k, v in _SCALARS.items()}


def schema_from_descriptor_set(data: bytes, root: str) -> Schema:
    """The `Schema` a file's ``FileDescriptorSet`` describes (what its messages decode with).

    Raises:
        ProtoError: not a descriptor set, `root` is not in it, or a field type this reader
            does not know.
    """
    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    except Exception as exc:
        raise ProtoError(f"not a protobuf FileDescriptorSet: {exc}") from exc
    messages: dict[str, Message] = {}
    enums: dict[str, EnumType] = {}
    package, _, name = root.rpartition(".")
    package = package or PACKAGE

    def local(full: str) -> str:  # the Schema's name of a type: short in `package`
        full = full.removeprefix(".")
        return full.removeprefix(package + ".") if full.rpartition(".")[0] == package else full

    for fd in fds.file:
        for ed in fd.enum_type:
            prefix = EnumType(ed.name, ()).prefix + "_"
            by_number = sorted(ed.value, key=lambda v: v.number)
            key = local(f"{fd.package}.{ed.name}")
            enums[key] = EnumType(key, tuple(v.name.removeprefix(prefix) for v in by_number))
        for md in fd.message_type:
            fields = []
            for f in md.field:
                if f.type in _TYPE_NAMES:
                    t = _TYPE_NAMES[f.type]
                elif f.type in (_FDP.TYPE_ENUM, _FDP.TYPE_MESSAGE):
                    t = local(f.type_name)
                else:
                    raise ProtoError(f"{md.name}.{f.name}: field type {f.type} not read here")
                fields.append(Field(f.name, f.number, t, f.label == _FDP.LABEL_REPEATED))
            key = local(f"{fd.package}.{md.name}")
            messages[key] = Message(key, tuple(fields), md.options.map_entry)
    if name not in messages:
        raise ProtoError(f"the descriptor set has no message {root}")
    return Schema(name, messages, enums, package)


# --- generic encoding ------------------------------------------------------------------------


_SMALL = [bytes((k,)) for k in range(128)]


def varint(v: int) -> bytes:
    if 0 <= v < 128:
        return _SMALL[v]
    if v < 0:
        v += 1 << 64  # int64: two's complement in ten bytes
    out = bytearray()
    while v > 0x7F:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def tag(number: int, wire_type: int) -> bytes:
    return varint(number << 3 | wire_type)


_PACK_D = struct.Struct("<d").pack
_PACK_Q = struct.Struct("<q").pack


@functools.cache
def _doubles(n: int) -> Callable[..., bytes]:
    return struct.Struct(f"<{n}d").pack


def field_encoder(schema: Schema, f: Field) -> Callable[[Any], bytes]:
    """The bytes of field `f` holding a (not None) value, as a function of the value."""
    t = f.type
    ld = tag(f.number, 2)  # length-delimited

    def delimited(body: bytes) -> bytes:
        return ld + varint(len(body)) + body

    if t in schema.enums:
        number = {v: varint(k) for k, v in enumerate(schema.enums[t].values)}
        if f.repeated:
            return lambda v: delimited(b"".join(number[x] for x in v))
        head = tag(f.number, 0)
        return lambda v: head + number[v]
    if t in schema.messages:
        m = schema.messages[t]
        inner = _message_encoder(schema, m)
        if m.map_entry:
            key, value = (field_encoder(schema, g) for g in m.fields)
            return lambda v: b"".join(delimited(key(k) + value(x)) for k, x in v.items())
        if f.repeated:
            return lambda v: b"".join(delimited(inner(x)) for x in v)
        return lambda v: delimited(inner(v))
    if t not in _SCALARS:
        raise ProtoError(f"{f.name}: unknown type {t}")
    if f.repeated and t == "double":
        return lambda v: delimited(
            v.astype("<f8").tobytes() if isinstance(v, np.ndarray) else _doubles(len(v))(*v)
        )
    if f.repeated and t == "sfixed64":
        return lambda v: delimited(np.asarray(v, dtype="<i8").tobytes())
    if f.repeated and t in ("int64", "int32", "bool"):
        return lambda v: delimited(b"".join(varint(int(x)) for x in v))
    wt = _SCALARS[t][0]
    head = tag(f.number, wt)
    if t == "double":
        one = lambda x: head + _PACK_D(x)  # noqa: E731
    elif t == "sfixed64":
        one = lambda x: head + _PACK_Q(x)  # noqa: E731
    elif t == "bool":
        true, false = head + b"\x01", head + b"\x00"
        one = lambda x: true if x else false  # noqa: E731
    elif t in ("int64", "int32"):  # int32: the same varint (negatives sign-extended)
        one = lambda x: head + varint(int(x))  # noqa: E731
    else:
        one = lambda x: delimited(x.encode())  # noqa: E731
    if f.repeated:  # strings
        return lambda v: b"".join(one(x) for x in v)
    return one


def _message_encoder(schema: Schema, m: Message) -> Callable[[Mapping[str, Any]], bytes]:
    fields = [(f.name, field_encoder(schema, f)) for f in m.fields]

    def encode_message(value: Mapping[str, Any]) -> bytes:
        get = value.get
        return b"".join(enc(v) for name, enc in fields if (v := get(name)) is not None)

    return encode_message


def compile_encoder(
    schema: Schema, message: str | None = None
) -> Callable[[Mapping[str, Any]], bytes]:
    """`encode` for one message type, built once (what the recorder calls per message)."""
    return _message_encoder(schema, schema.messages[message or schema.root])


def encode(schema: Schema, value: Mapping[str, Any], message: Message | None = None) -> bytes:
    """`value` (a dict of JSON values keyed by field name; None or missing: absent) as the
    bytes of `message` (default: the schema's root)."""
    return _message_encoder(schema, message or schema.messages[schema.root])(value)


def _read_varint(buf: memoryview, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        if i >= len(buf):
            raise ProtoError("a varint runs past the end of the message")
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def _signed(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


def decode(schema: Schema, data: bytes, message: Message | None = None) -> dict:
    """The dict of `message` (default: the root) in `data`; unknown fields are skipped.

    Raises:
        ProtoError: the bytes are cut short or do not match the field types.
    """
    m = message or schema.messages[schema.root]
    by_number = {f.number: f for f in m.fields}
    out: dict[str, Any] = {}
    for f in m.fields:
        if f.repeated and not f.nullable:
            out[f.name] = {} if _is_map(schema, f) else []
        else:
            out[f.name] = None
    buf = memoryview(data)
    i, end = 0, len(buf)
    while i < end:
        key, i = _read_varint(buf, i)
        number, wt = key >> 3, key & 7
        f = by_number.get(number)
        if wt == 0:
            raw, i = _read_varint(buf, i)
            chunk = None
        elif wt == 1:
            chunk, i = buf[i : i + 8], i + 8
        elif wt == 5:
            chunk, i = buf[i : i + 4], i + 4
        elif wt == 2:
            size, i = _read_varint(buf, i)
            chunk, i = buf[i : i + size], i + size
        else:
            raise ProtoError(f"{m.name}: wire type {wt} not read here")
        if i > end:
            raise ProtoError(f"{m.name}: field {number} runs past the end of the message")
        if f is None:
            continue
        value = _decode_value(schema, f, wt, raw if chunk is None else chunk)
        if f.repeated:
            if out[f.name] is None:
                out[f.name] = {} if _is_map(schema, f) else []
            if isinstance(value, list):
                out[f.name].extend(value)
            elif isinstance(out[f.name], dict):
                out[f.name][value["key"]] = value["value"]
            else:
                out[f.name].append(value)
        else:
            out[f.name] = value
    return out


def _is_map(schema: Schema, f: Field) -> bool:
    m = schema.messages.get(f.type)
    return m is not None and m.map_entry


def _decode_value(schema: Schema, f: Field, wt: int, raw) -> Any:
    t = f.type
    if t in schema.enums:
        values = schema.enums[t].values
        if wt == 2:  # packed
            out, i = [], 0
            while i < len(raw):
                v, i = _read_varint(raw, i)
                out.append(values[v])
            return out
        return values[raw]
    if t in schema.messages:
        if wt != 2:
            raise ProtoError(f"{f.name}: a message with wire type {wt}")
        return decode(schema, bytes(raw), schema.messages[t])
    if t == "string":
        return bytes(raw).decode()
    if wt == 2:  # packed scalars
        if t == "double":
            return np.frombuffer(raw, dtype="<f8").tolist()
        if t == "sfixed64":
            return np.frombuffer(raw, dtype="<i8").tolist()
        out, i = [], 0
        while i < len(raw):
            v, i = _read_varint(raw, i)
            out.append(bool(v) if t == "bool" else _signed(v))
        return out
    if t == "double":
        (v,) = struct.unpack("<d", raw)
    elif t == "sfixed64":
        (v,) = struct.unpack("<q", raw)
    elif t == "bool":
        v = bool(raw)
    else:
        v = _signed(raw)
    return [v] if f.repeated else v
