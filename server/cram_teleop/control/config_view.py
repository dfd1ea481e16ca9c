"""The controller configuration as a client reads it: a frozen view derived from the table.

`GET /api/v1/config` answers the configuration flat (the keys `PATCH /config` takes, and the
start-up caps). `config_view(flat)` turns that mapping into a `ConfigView`, a frozen dataclass
whose fields are the rows of `control.tunables` as they are when it is called (a row added to
the table is a field, with nothing else to write): a number is a `float` in the row's SI unit,
a choice its enum (`DampingMeasure`, `NullSpace`), the weights and per-joint rows tuples. Keys
that are not rows (the configuration's version, a newer server's rows) are kept in `extra`.
Each field's metadata carries its row's `unit` and `doc`::

    cfg = cram.config_view()
    cfg.lambda_max            # 0.02 (unitless)
    cfg.damping               # DampingMeasure.WHIM
    fields(cfg)[0].metadata   # {"unit": "Hz", "doc": "control loop rate"}
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import field, make_dataclass
from types import MappingProxyType
from typing import Any

from cram_teleop.control.tunables import Tunable, tunables
from cram_teleop.errors import InvalidInput

__all__ = ["config_view", "config_view_type"]


def _python_type(t: Tunable) -> Any:
    if t.kind == "choice" and t.choices is not None:
        return t.choices
    if t.kind in ("weights", "per_joint"):
        return tuple
    return float


def _tupled(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return tuple(_tupled(v) for v in value)
    return float(value)


def _value(t: Tunable, value: Any) -> Any:
    if value is None:
        return None
    if t.kind == "choice" and t.choices is not None:
        try:
            return t.choices(value)
        except ValueError as exc:
            raise InvalidInput(f"configuration: {t.name} = {value!r}: {t.range_text()}") from exc
    if t.kind in ("weights", "per_joint"):
        if not isinstance(value, (list, tuple)):
            raise InvalidInput(f"configuration: {t.name} = {value!r} is not a list")
        return _tupled(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidInput(f"configuration: {t.name} = {value!r} is not a number")
    if not math.isfinite(value):
        raise InvalidInput(f"configuration: {t.name} = {value!r} is not finite")
    return float(value)


@functools.cache
def _view_type(rows: tuple[Tunable, ...]) -> type:
    specs: list[Any] = [
        (
            t.name,
            _python_type(t) | None,
            field(default=None, metadata=MappingProxyType({"unit": t.unit, "doc": t.doc})),
        )
        for t in rows
    ]
    specs.append(("extra", Mapping, field(default_factory=lambda: MappingProxyType({}))))
    cls = make_dataclass("ConfigView", specs, frozen=True)
    cls.__doc__ = "The controller configuration, one field per tunable (`control.config_view`)."
    cls.__module__ = __name__
    return cls


def config_view_type() -> type:
    """The `ConfigView` dataclass of the table as it is now."""
    return _view_type(tunables())


def config_view(flat: Mapping[str, Any]) -> Any:
    """The typed view of a flat configuration (`GET /config`'s body).

    A row missing from `flat` (an older server) is None.

    Raises:
        InvalidInput: a value of the wrong kind (a string for a number, an unknown choice, a
            non-finite number).
    """
    rows = tunables()
    values: dict[str, Any] = {t.name: _value(t, flat[t.name]) for t in rows if t.name in flat}
    names = {t.name for t in rows}
    extra = MappingProxyType({k: v for k, v in flat.items() if k not in names})
    return _view_type(rows)(**values, extra=extra)
