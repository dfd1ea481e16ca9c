"""The bodies of `PATCH /config` and `GET /config`, generated from the table of tunables.

`config_patch_model()` and `config_out_model()` build the pydantic models from
`cram_teleop.control.tunables` as it is when they are called; `ConfigPatch` and `ConfigOut`
are the ones built at import (re-exported by `models`). A number's static range becomes the
field's bounds, so an out-of-range value is a 422 naming the field before the controller's
own check (`ControllerConfig.patched`, which also judges what depends on the robot or on a
start-up cap). Start-up caps are in `ConfigOut` only; former names of a tunable are accepted
in a patch, marked deprecated.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

from cram_teleop.control.tunables import Tunable, canonical, tunables
from cram_teleop.core.jsonsafe import json_safe

__all__ = ["ConfigOut", "ConfigPatch", "config_out_model", "config_patch_model"]

_Finite = Annotated[float, Field(allow_inf_nan=False)]
_NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
_Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
MAX_JOINTS = 64


class ConfigPatchBase(BaseModel):
    """A partial configuration; absent or null fields stay as they are. Validated as a whole.

    Unknown fields, non-finite floats and coercions are refused (as every request body).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    @model_validator(mode="after")
    def _one_name_each(self) -> ConfigPatchBase:
        given = [k for k, v in self if v is not None]
        for key in given:
            name = canonical(key)
            if name != key and name in given:
                raise ValueError(f"{key} is the former name of {name}: give only one of them")
        return self

    def to_patch(self) -> dict:
        """The fields that were given (not null), as the controller's patch dict (former
        names under the tunable's name)."""
        return {canonical(k): v for k, v in self.model_dump(mode="json", exclude_none=True).items()}


class ConfigOutBase(BaseModel):
    """The controller configuration, flat (the same keys PATCH /config takes, and the caps)."""

    model_config = ConfigDict(extra="ignore", populate_by_name=True)

    @classmethod
    def from_controller(cls, config: dict) -> Any:
        """From `ControllerConfig.to_json()` (IK parameters nested under "ik")."""
        flat = {k: v for k, v in config.items() if k != "ik"}
        flat.update(config.get("ik") or {})
        return cls.model_validate(json_safe(flat))


def _described(t: Tunable) -> str:
    unit = f" [{t.unit}]" if t.unit else ""
    return f"{t.doc}{unit}; valid: {t.range_text()}"


def _patch_type(t: Tunable) -> Any:
    if t.kind == "choice":
        return Annotated[t.choices, Field(strict=False)]
    if t.kind == "weights":
        return (
            Annotated[list[_NonNegative], Field(min_length=3, max_length=3)]
            | Annotated[
                list[Annotated[list[_Finite], Field(min_length=3, max_length=3)]],
                Field(min_length=3, max_length=3),
            ]
        )
    if t.kind == "per_joint":
        return Annotated[list[_Positive], Field(min_length=1, max_length=MAX_JOINTS)]
    bounds: dict[str, float] = {}
    if t.lo is not None:
        bounds["gt" if t.lo_open else "ge"] = t.lo
    if t.hi is not None and t.capped_by is None:
        bounds["le"] = t.hi
    return Annotated[float, Field(allow_inf_nan=False, **bounds)]


def _out_type(t: Tunable) -> Any:
    return {"choice": str, "weights": list[list[float]], "per_joint": list[float]}.get(
        t.kind, float
    )


def config_patch_model() -> type[ConfigPatchBase]:
    """The body of `PATCH /config`, from the table as it is now."""
    spec: dict[str, Any] = {}
    for t in tunables():
        if t.startup_only:
            continue
        spec[t.name] = (_patch_type(t) | None, Field(None, description=_described(t)))
        for old in t.aliases:
            spec[old] = (
                _patch_type(t) | None,
                Field(None, description=f"former name of {t.name}", deprecated=True),
            )
    return create_model("ConfigPatch", __base__=ConfigPatchBase, **spec)


def config_out_model() -> type[ConfigOutBase]:
    """The body of `GET /config`, from the table as it is now."""
    spec: dict[str, Any] = {}
    for t in tunables():
        what = _described(t)
        if t.startup_only:
            what += f"; fixed at start-up ({t.flag})"
        spec[t.name] = (_out_type(t), Field(description=what))
    return create_model("ConfigOut", __base__=ConfigOutBase, **spec)


ConfigPatch = config_patch_model()
ConfigOut = config_out_model()
