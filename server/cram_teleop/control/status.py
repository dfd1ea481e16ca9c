"""The controller's status: one typed message, and its JSON form, defined once here.

`Status` is what every tick reports. Each of its fields declares, with `wire`, what it is in
JSON: the key (a dotted key nests, e.g. ``ee.position``), the JSON value's type when the
Python one is not already plain (a numpy vector is ``list[float]``), whether it may be null
(a NaN error when there is no target), and a description with its unit. Everything else is
derived from that declaration, so a field added to `Status` reaches all of them:

* `Status.to_json`: the JSON dict published on the bus and recorded (strict JSON: non-finite
  numbers are null, via `cram_teleop.core.jsonsafe.json_safe`);
* `status_wire`: the JSON form as a tree of `WireField`s, from which the API builds its
  pydantic response model (`cram_teleop.adapters.api.models.StatusOut`);
* `status_json_schema`: the JSON Schema of the recording's ``/cram/status`` channel.

The status separates what the arm is doing (`Activity`) from what holds (`Condition`s);
`StatusCode` is the single most important of both (`classify`).
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from cram_teleop.core.clearance import Clearance
from cram_teleop.core.inputs import PoseTarget
from cram_teleop.core.jsonsafe import json_safe
from cram_teleop.core.measures import Measures, all_measures


class StatusCode(str, Enum):
    """The single most important fact of a tick (priority: `classify`)."""

    ESTOP = "ESTOP"
    DRIVE_LOST = "DRIVE_LOST"
    DRIVE_FAULT = "DRIVE_FAULT"
    INVALID_INPUT = "INVALID_INPUT"
    COLLISION_STOP = "COLLISION_STOP"
    HALTED_STALE_INPUT = "HALTED_STALE_INPUT"
    NEAR_COLLISION = "NEAR_COLLISION"
    JOINT_LIMIT = "JOINT_LIMIT"
    NEAR_SINGULAR = "NEAR_SINGULAR"
    TRACKING = "TRACKING"
    CONVERGED = "CONVERGED"
    UNREACHABLE = "UNREACHABLE"
    IDLE = "IDLE"
    CONTROLLER_LOST = "CONTROLLER_LOST"
    """Never from the controller: the web side's code while no status comes from it
    (`cram_teleop.control.ports.controller_gone`)."""


class Activity(str, Enum):
    """What the arm is doing: exactly one per tick."""

    STOPPED = "STOPPED"  # stop latched
    DRIVE_LOST = "DRIVE_LOST"  # no drive: holding until re-enabled
    DRIVE_FAULT = "DRIVE_FAULT"  # bad drive states: holding until re-enabled
    HOLDING = "HOLDING"  # enabled, nothing to do (or braking after a jog ended)
    JOGGING = "JOGGING"  # a twist or joint jog is running
    TRACKING = "TRACKING"  # moving toward a pose target
    CONVERGED = "CONVERGED"  # settled on the target: in tolerance, at rest for settle_time_s
    UNREACHABLE = "UNREACHABLE"  # the error stopped decreasing: given up, at rest


class Condition(str, Enum):
    """Facts that hold alongside the activity; any number per tick, none hides another."""

    INVALID_INPUT = "INVALID_INPUT"  # an input or config was refused in the last 0.25 s
    INPUT_STALE = "INPUT_STALE"  # a jog expired (hold-to-run): braking until at rest
    JOINT_LIMIT = "JOINT_LIMIT"  # a joint sits at its (margin-shrunk) limit
    NEAR_SINGULAR = "NEAR_SINGULAR"  # Delta_H below the damping threshold
    NEAR_COLLISION = "NEAR_COLLISION"
    """The velocity damper limited this tick's step (a pair within the influence distance
    approached too fast), or the target was given up while it did (blocked by a wall)."""
    COLLISION_STOP = "COLLISION_STOP"
    """The step would have brought a pair below the security distance: the command held."""


class Mode(str, Enum):
    """What is driving the arm."""

    HOLD = "HOLD"  # enabled, nothing to do
    TARGET = "TARGET"  # tracking an absolute pose target
    TWIST_JOG = "TWIST_JOG"
    JOINT_JOG = "JOINT_JOG"
    STOPPED = "STOPPED"  # stop latched
    DRIVE_LOST = "DRIVE_LOST"
    DRIVE_FAULT = "DRIVE_FAULT"  # bad drive states latched a hold


def classify(activity: Activity, conditions: tuple[Condition, ...]) -> StatusCode:
    """The single most important code: a refusal first; then a finished move (reached or
    given up), which no advisory condition hides; then the braking after an expired jog;
    then the advisory conditions while something drives the arm; then the activity. A
    collision stop ranks right after a refusal: the arm did not do what it was asked.

    A pure function of its arguments, looked up once computed (`_classify` computes it):
    the controller asks it every tick, almost always the same question."""
    try:
        return _classify_cached(activity, conditions)
    except TypeError:  # unhashable conditions (a list)
        return _classify(activity, conditions)


def _classify(activity: Activity, conditions: tuple[Condition, ...]) -> StatusCode:
    """`classify`, computed."""
    if Condition.INVALID_INPUT in conditions:
        return StatusCode.INVALID_INPUT
    if Condition.COLLISION_STOP in conditions:
        return StatusCode.COLLISION_STOP
    if activity is Activity.CONVERGED:
        return StatusCode.CONVERGED
    if activity is Activity.UNREACHABLE:
        return StatusCode.UNREACHABLE
    if Condition.INPUT_STALE in conditions:
        return StatusCode.HALTED_STALE_INPUT
    if activity in (Activity.TRACKING, Activity.JOGGING):
        if Condition.NEAR_COLLISION in conditions:
            return StatusCode.NEAR_COLLISION
        if Condition.JOINT_LIMIT in conditions:
            return StatusCode.JOINT_LIMIT
        if Condition.NEAR_SINGULAR in conditions:
            return StatusCode.NEAR_SINGULAR
        return StatusCode.TRACKING
    return StatusCode.IDLE


_classify_cached = functools.lru_cache(maxsize=1024)(_classify)
"""8 activities x the ordered condition tuples a controller makes: at most 512 keys."""


# --- the JSON form's vocabulary ------------------------------------------------------------


@dataclass(frozen=True)
class WireField:
    """One key of a JSON object.

    Attributes:
        key: the JSON key.
        json: the value's type: a plain Python type (`int`, `float`, `str`, `bool`, a `str`
            Enum, `list[...]`, `dict[str, ...]`) or a `Shape` (a nested object).
        nullable: the value may be null.
        description: what it is, with its unit.
        default: ``(value,)``, the value when absent; ``()``: none.
        default_factory: builds the value when absent; None: none.
    """

    key: str
    json: Any
    nullable: bool = False
    description: str = ""
    default: tuple = ()
    default_factory: Callable[[], Any] | None = None

    @property
    def required(self) -> bool:
        """No default: the key is always present."""
        return not self.default and self.default_factory is None


@dataclass(frozen=True)
class Shape:
    """A JSON object with known keys, nested in the status."""

    name: str
    fields: tuple[WireField, ...]


POSE = Shape(
    "Pose",
    (
        WireField("position", list[float], description="[m], base frame {1}"),
        WireField("wxyz", list[float], description="unit quaternion (w, x, y, z)"),
    ),
)
CLEARANCE = Shape(
    "Clearance",
    (
        WireField("min_m", float, description="the least signed distance over all pairs [m]"),
        WireField("pair", list[str], description="[robot link, robot link or obstacle]"),
        WireField(
            "points",
            list[list[float]],
            description="the pair's two closest points [[x, y, z], [x, y, z]] [m], base frame",
        ),
    ),
)
MEASURES = Shape(
    "Measures",
    tuple(
        WireField(k, float, nullable=True, description=f"`cram_teleop.core.measures.{k}`")
        for k in Measures._fields
    ),
)


@dataclass(frozen=True)
class _Wire:
    description: str
    json: Any
    key: str | None
    nullable: bool
    group: str


def wire(
    description: str,
    *,
    json: Any = None,
    key: str | None = None,
    nullable: bool = False,
    group: str = "",
) -> dict[str, Any]:
    """The metadata of a `Status` field that gives its JSON form (see the module
    docstring): ``field(metadata=wire(...))``.

    Args:
        description: what it is, with its unit.
        json: the JSON value's type; None: the field's own annotation (only for `int`,
            `float`, `str`, `bool` and Enum fields).
        key: the JSON key (default: the field's name); ``"a.b"`` is key ``b`` of object ``a``.
        nullable: the value may be null (None, or a non-finite float).
        group: the description of the object ``a`` of a dotted key (on its first field).
    """
    return {"wire": _Wire(description, json, key, nullable, group)}


# --- the status ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Status:
    """What the controller reports each tick (JSON via `to_json`; field order is JSON order)."""

    tick: int = field(metadata=wire("controller tick count"))
    time: float = field(metadata=wire("controller clock [s] (monotonic, its own epoch)"))
    code: StatusCode = field(
        metadata=wire(
            "the single most important fact, e.g. TRACKING, CONVERGED, ESTOP; "
            "CONTROLLER_LOST while the controller is gone"
        )
    )
    activity: Activity = field(
        metadata=wire(
            "what the arm does: STOPPED, DRIVE_LOST, DRIVE_FAULT, HOLDING, JOGGING, "
            "TRACKING, CONVERGED (settled on the target) or UNREACHABLE (given up, at rest)"
        )
    )
    conditions: tuple[Condition, ...] = field(
        metadata=wire(
            "what holds alongside: INVALID_INPUT, INPUT_STALE, JOINT_LIMIT, NEAR_SINGULAR, "
            "NEAR_COLLISION, COLLISION_STOP",
            json=list[Condition],
        )
    )
    mode: Mode = field(metadata=wire("what drives the arm, e.g. TARGET, TWIST_JOG, STOPPED"))
    source: str = field(metadata=wire("client id of the last motion input"))
    q_command: np.ndarray = field(
        metadata=wire("commanded joint positions (n,) [m, rad]", json=list[float])
    )
    q_measured: np.ndarray | None = field(
        metadata=wire("measured joint positions (n,) [m, rad]", json=list[float], nullable=True)
    )
    ee_position: np.ndarray = field(
        metadata=wire(
            "[m], base frame {1}",
            json=list[float],
            key="ee.position",
            group="commanded end-effector pose",
        )
    )
    ee_wxyz: np.ndarray = field(
        metadata=wire("unit quaternion (w, x, y, z)", json=list[float], key="ee.wxyz")
    )
    target: PoseTarget | None = field(
        metadata=wire("the pose target being tracked, if any", json=POSE, nullable=True)
    )
    measures: Measures | None = field(
        metadata=wire(
            "manipulability measures: yoshikawa, lci, isotropy, hmmi, harmonic_isotropy, "
            "whim (null on ticks without detail)",
            json=MEASURES,
            nullable=True,
        )
    )
    lam: float = field(metadata=wire("damping factor [m^2]", key="lambda", nullable=True))
    error_position: float = field(metadata=wire("target position error [m]", nullable=True))
    error_rotation: float = field(metadata=wire("target orientation error [rad]", nullable=True))
    drive_connected: bool = field(metadata=wire("new drive states within the drive timeout"))
    enabled: bool = field(
        metadata=wire("motion inputs are followed (no stop, drive loss or fault latched)")
    )
    stop_latched: bool = field(metadata=wire("the software stop is latched"))
    rejected: int = field(metadata=wire("inputs rejected so far"))
    last_rejection: str = field(metadata=wire("why the last input was rejected"))
    config_version: int = field(metadata=wire("configuration changes applied so far"))
    drive_fault: str = field(default="", metadata=wire("why DRIVE_FAULT is latched ('' when not)"))
    drive_faults: dict[str, int] = field(
        default_factory=dict,
        metadata=wire(
            "drive states rejected so far, by kind: non_finite, out_of_range, sequence, "
            "two_sources",
            json=dict[str, int],
        ),
    )
    clearance: Clearance | None = field(
        default=None,
        metadata=wire(
            "the commanded configuration's clearance: the nearest pair (null without an "
            "environment, and on ticks without detail whose code did not change)",
            json=CLEARANCE,
            nullable=True,
        ),
    )
    environment: str | None = field(
        default=None,
        metadata=wire(
            "name of the environment in force (null without one)", json=str, nullable=True
        ),
    )
    environment_version: int = field(
        default=0,
        metadata=wire(
            "environment changes applied since the controller started (PUT/DELETE /environment)"
        ),
    )

    @classmethod
    def of(cls, **values: Any) -> Status:
        """The status with these field values, every field given by name.

        The controller builds one status per tick: this skips the dataclass `__init__`'s
        per-field `object.__setattr__` of a frozen class (about 4 µs of the tick), and is
        otherwise `Status(**values)` (`tests/control/test_status_of.py` checks it).

        Raises:
            TypeError: a field is missing or a name is not a field.
        """
        if values.keys() != _STATUS_FIELDS:
            missing = sorted(_STATUS_FIELDS - values.keys())
            unknown = sorted(values.keys() - _STATUS_FIELDS)
            raise TypeError(f"Status.of: missing fields {missing}, unknown {unknown}")
        status = object.__new__(cls)
        d = status.__dict__
        d.update(values)  # frozen blocks __setattr__, not the instance dict
        if type(values["measures"]) is DeferredMeasures:
            d["_deferred_measures"] = d.pop("measures")  # `measures` computes it when read
        return status

    def to_json(self) -> dict:
        """The status as strict JSON (non-finite numbers are None), keys as `status_wire`."""
        d: dict[str, Any] = {}
        for name, path in _paths(type(self)):
            value = _plain(getattr(self, name))
            if len(path) == 1:
                d[path[0]] = value
            else:
                d.setdefault(path[0], {})[path[1]] = value
        return d


_STATUS_FIELDS = frozenset(f.name for f in dataclasses.fields(Status))


class DeferredMeasures:
    """The measures of a status, computed when first read: `Status.of` takes one as
    ``measures`` and the status's `measures` is then ``all_measures(J, W)``, computed on the
    first read (in whichever thread reads it) and kept.

    The controller asks for the measures on every tick a tick hook (the recorder) or a
    status sink may read them, but a recorder reads one status in `status_every`: the
    eigen-decomposition (about 10 µs) is then paid only for the statuses that are read.
    The value is the one an eager `all_measures(J, W)` gives, bit for bit (the same
    function of the same arrays); `J` and `W` must never be written afterwards (the
    controller's are the tick's own arrays).

    Args:
        J: the Jacobian block (m, n) of the measures.
        W: the task weight (m, m) for Δ_W, or None.
    """

    __slots__ = ("J", "W")

    def __init__(self, J: np.ndarray, W: np.ndarray | None) -> None:
        self.J, self.W = J, W

    def __call__(self) -> Measures:
        return all_measures(self.J, self.W)


class _MeasuresOnRead:
    """`Status.measures` when `Status.of` got a `DeferredMeasures` (a non-data descriptor:
    a value in the instance dict, as every other constructor leaves it, is read first)."""

    def __get__(self, status: Status | None, owner: type | None = None) -> Any:
        if status is None:
            raise AttributeError("measures")  # a field without a class default
        d = status.__dict__
        try:
            deferred = d["_deferred_measures"]
        except KeyError:
            raise AttributeError("measures") from None
        value = deferred()
        d["measures"] = value  # two threads reading at once compute the same value
        return value


Status.measures = _MeasuresOnRead()  # type: ignore[assignment]  # after @dataclass: no default


def _plain(value: Any) -> Any:
    """A status value as plain JSON (Enums by value, arrays as lists, NaN as None)."""
    if value is None or (isinstance(value, bool | int) and not isinstance(value, Enum)):
        return value
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, float):
        return json_safe(float(value))
    if isinstance(value, str):
        return value
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, PoseTarget):
        return value.to_json()
    if isinstance(value, Clearance):
        return {
            "min_m": json_safe(float(value.min_m)),
            "pair": list(value.pair),
            "points": json_safe(value.points_base.tolist()),
        }
    if isinstance(value, Measures):
        return {k: json_safe(float(v)) for k, v in value._asdict().items()}
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return _plain(value.item())
    raise TypeError(f"no JSON form for a {type(value).__name__} in the status")


@functools.cache
def _paths(cls: type) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """(attribute, JSON key path) of every field of `cls` (`Status` or a subclass), in order."""
    out = []
    for f in dataclasses.fields(cls):
        w: _Wire = f.metadata["wire"]
        path = tuple((w.key or f.name).split("."))
        if len(path) > 2:
            raise TypeError(f"{cls.__name__}.{f.name}: keys nest one level at most")
        out.append((f.name, path))
    return tuple(out)


def status_paths(cls: type = Status) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """(attribute, JSON key path) of every field of `cls`, in order: what `Status.to_json`
    walks (a path of two keys is a key of a nested object)."""
    return _paths(cls)


_PLAIN_JSON = (int, float, str, bool)


@functools.cache
def status_wire(cls: type = Status) -> tuple[WireField, ...]:
    """The JSON form of `Status` (or of a subclass that adds fields): its top-level keys in
    order, the fields of a dotted key gathered in a `Shape`."""
    hints = typing.get_type_hints(cls)
    order: list[WireField | str] = []  # a str: the place of the group of that name
    groups: dict[str, tuple[str, list[WireField]]] = {}
    for f in dataclasses.fields(cls):
        w: _Wire = f.metadata["wire"]
        json = w.json
        if json is None:
            t = hints[f.name]
            if not (t in _PLAIN_JSON or (isinstance(t, type) and issubclass(t, Enum))):
                raise TypeError(f"{cls.__name__}.{f.name}: give its JSON type (wire(json=...))")
            json = t
        *group, key = (w.key or f.name).split(".")
        default = () if f.default is dataclasses.MISSING else (f.default,)
        factory = None if f.default_factory is dataclasses.MISSING else f.default_factory
        wf = WireField(key, json, w.nullable, w.description, default, factory)
        if not group:
            order.append(wf)
            continue
        if group[0] not in groups:
            groups[group[0]] = (w.group, [])
            order.append(group[0])
        groups[group[0]][1].append(wf)
    out = []
    for item in order:
        if isinstance(item, str):
            doc, members = groups[item]
            item = WireField(item, Shape(item.capitalize(), tuple(members)), description=doc)
        out.append(item)
    return tuple(out)


def json_schema_of(json: Any, nullable: bool = False, description: str = "") -> dict:
    """The JSON Schema of one `WireField` type (objects list their properties inline)."""
    if isinstance(json, Shape):
        s: dict[str, Any] = {
            "type": "object",
            "properties": {
                f.key: json_schema_of(f.json, f.nullable, f.description) for f in json.fields
            },
            "required": [f.key for f in json.fields if f.required],
        }
    elif isinstance(json, type) and issubclass(json, Enum):
        s = {"type": "string", "enum": [m.value for m in json]}
    elif json in _PLAIN_JSON:
        s = {"type": {int: "integer", float: "number", str: "string", bool: "boolean"}[json]}
    elif typing.get_origin(json) is list:
        (item,) = typing.get_args(json)
        s = {"type": "array", "items": json_schema_of(item)}
    elif typing.get_origin(json) is dict:
        _, value = typing.get_args(json)
        s = {"type": "object", "additionalProperties": json_schema_of(value)}
    else:
        raise TypeError(f"no JSON Schema for {json!r}")
    if nullable:
        s["type"] = [s["type"], "null"]
        if "enum" in s:
            s["enum"] = [*s["enum"], None]
    if description:
        s["description"] = description
    return s


def status_json_schema(cls: type = Status) -> dict:
    """The JSON Schema of `Status.to_json` (the recording's ``/cram/status`` channel)."""
    return json_schema_of(Shape(cls.__name__, status_wire(cls)))


__all__ = [
    "CLEARANCE",
    "MEASURES",
    "POSE",
    "Activity",
    "Condition",
    "DeferredMeasures",
    "Mode",
    "Shape",
    "Status",
    "StatusCode",
    "WireField",
    "classify",
    "json_schema_of",
    "status_json_schema",
    "status_paths",
    "status_wire",
    "wire",
]
