"""A typed, read-only view of a status as the web side receives it (a JSON dict).

The web side gets `Status.to_json` over the bus, plus the extras the port adds
(`WEB_FIELDS`: ``loop``, ``controller_connected``; `cram_teleop.control.ports`). Rather
than reading it by string keys, a reader (the scene) turns it once into a `status_view`:
a frozen object with one attribute per key, derived from the same declarations as the
JSON form (`status_wire`), so a field added to `Status` is there without a hand edit.

* Attributes are named as `Status`'s fields (``lam`` for the key ``lambda``); a nested
  object is a view of its own (``view.ee.position``, ``view.target.wxyz``,
  ``view.measures.hmmi``, ``view.loop.rate_hz``), None when null.
* Values are typed: an Enum field is its member (``view.code`` is a `StatusCode`, also
  CONTROLLER_LOST from `ports.controller_gone`); a value this version does not know (a
  controller of another version) stays the string that came. Lists are tuples (a
  non-finite number, null in JSON, is None), ``dict`` values are read-only mappings.
* A missing key (a controller of another version) is its declared default
  (``controller_connected``: true, ``drive_fault``: ``""``), else None. Values are not
  validated further: the API's `StatusOut` does that.

Building one costs a few microseconds (one pass over the declared keys), cheap at the
status rate.
"""

from __future__ import annotations

import dataclasses
import functools
import keyword
import typing
from collections.abc import Callable, Mapping
from enum import Enum
from types import MappingProxyType
from typing import Any

from cram_teleop.control.loop import LOOP
from cram_teleop.control.ports import CONTROLLER_TIMEOUT_S
from cram_teleop.control.status import MEASURES, POSE, Shape, Status, WireField, status_wire

WEB_FIELDS = (
    WireField(
        "loop", LOOP, nullable=True, description="the control loop's statistics", default=(None,)
    ),
    WireField(
        "controller_connected",
        bool,
        description=f"a status came from the controller within the last "
        f"{CONTROLLER_TIMEOUT_S:g} s (absent: true); false while it is gone (crashed, "
        "restarting, hung): then code is CONTROLLER_LOST, enabled false",
        default=(True,),
    ),
)
"""The keys the web side's port adds to `Status.to_json` (`ports.ControllerPort`)."""

_MISSING = object()


def status_view_fields(cls: type = Status) -> tuple[WireField, ...]:
    """The keys of a status as the web side has it: `status_wire(cls)` and `WEB_FIELDS`."""
    return (*status_wire(cls), *WEB_FIELDS)


def _convert(json: Any) -> Callable[[Any], Any]:
    """The function that makes one JSON value of type `json` typed and read-only."""
    if isinstance(json, Shape):
        return _reader(json, None)
    if isinstance(json, type) and issubclass(json, Enum):
        members = {m.value: m for m in json}

        def enum(v, members=members):
            return members.get(v, v) if isinstance(v, str) else v

        return enum
    origin = typing.get_origin(json)
    if origin is list:
        (item,) = typing.get_args(json)
        if item in (int, float, str, bool):
            return lambda v: tuple(v) if isinstance(v, list | tuple) else v
        each = _convert(item)
        return lambda v: tuple(map(each, v)) if isinstance(v, list | tuple) else v
    if origin is dict:
        return lambda v: MappingProxyType(dict(v)) if isinstance(v, Mapping) else v
    return lambda v: v


class _Reader:
    """Builds the view of one JSON object (a `Shape`) from a mapping."""

    def __init__(self, shape: Shape, names: Mapping[str, str] | None) -> None:
        names = names or {}
        attrs, items = [], []
        for f in shape.fields:
            attr = names.get(f.key, f.key)
            if not attr.isidentifier() or keyword.iskeyword(attr):
                raise TypeError(f"{shape.name}: key {f.key!r} is no attribute name")
            convert = _convert(f.json)
            if f.default:
                missing = convert(f.default[0])
            elif f.default_factory is not None:
                missing = convert(f.default_factory())
            else:
                missing = None
            attrs.append((attr, Any, dataclasses.field(default=None)))
            items.append((f.key, convert, missing))
        self.cls = dataclasses.make_dataclass(shape.name + "View", attrs, frozen=True, slots=True)
        self.cls.__module__ = __name__
        self.cls.__doc__ = f"A read-only view of a {shape.name} JSON object (`status_view`)."
        self._items = tuple(items)

    def __call__(self, d: Any) -> Any:
        if not isinstance(d, Mapping):
            return None if d is None else d
        get = d.get
        return self.cls(
            *[
                missing if (v := get(key, _MISSING)) is _MISSING else convert(v)
                for key, convert, missing in self._items
            ]
        )


@functools.cache
def _reader(shape: Shape, names: tuple[tuple[str, str], ...] | None) -> _Reader:
    return _Reader(shape, dict(names) if names else None)


@functools.cache
def _status_reader(cls: type) -> _Reader:
    # a top-level key is read as the field of `cls` that has it (lam for "lambda"); the
    # object of a dotted key by the key
    names = tuple(
        (path[0], name)
        for name, path in ((f.name, _key(f).split(".")) for f in dataclasses.fields(cls))
        if len(path) == 1
    )
    return _reader(Shape("Status", status_view_fields(cls)), names)


def _key(f: dataclasses.Field) -> str:
    return f.metadata["wire"].key or f.name


def status_view(status: Mapping | Any, cls: type = Status) -> Any:
    """The typed, read-only view of a status dict (see the module docstring).

    Args:
        status: the status as JSON (`Status.to_json` plus `WEB_FIELDS`); a view passes
            through unchanged.
        cls: `Status`, or a subclass that adds fields.

    Returns:
        A frozen object of class `status_view_class(cls)`.
    """
    if isinstance(status, Mapping):
        return _status_reader(cls)(status)
    if isinstance(status, _status_reader(cls).cls):
        return status
    raise TypeError(f"a status is a mapping, not a {type(status).__name__}")


def status_view_class(cls: type = Status) -> type:
    """The class of `status_view(..., cls)` (a frozen dataclass)."""
    return _status_reader(cls).cls


def object_view(shape: Shape, value: Mapping | None) -> Any:
    """The view of one nested object of a status (e.g. `MEASURES`, `POSE`, `LOOP`) given
    as JSON, as `status_view` builds it; None stays None, a view passes through."""
    return _reader(shape, None)(value)


StatusView = status_view_class(Status)
"""The view of a `Status` (`status_view`)."""

__all__ = [
    "LOOP",
    "MEASURES",
    "POSE",
    "WEB_FIELDS",
    "StatusView",
    "object_view",
    "status_view",
    "status_view_class",
    "status_view_fields",
]
