"""Request and response bodies of the HTTP and WebSocket API (pydantic, validated once here).

Every request model forbids unknown fields, is strict about types (no `"1"` for a number, no
`true` for a number) and accepts only finite floats: `NaN`, `Infinity` and `1e400` (which
JSON parsers read as infinity) are refused with a 422 naming the field. Units are SI:
metres, radians, seconds; poses are in the base frame {1}; quaternions are `wxyz`.
"""

from __future__ import annotations

import keyword
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    create_model,
    field_validator,
)

from cram_teleop.adapters.api.config_model import (  # generated from the table of tunables
    ConfigOut as ConfigOut,
)
from cram_teleop.adapters.api.config_model import (
    ConfigPatch as ConfigPatch,
)
from cram_teleop.control.loop import LOOP
from cram_teleop.control.status import POSE, Mode, Shape, StatusCode, WireField, status_wire
from cram_teleop.control.status_view import status_view_fields
from cram_teleop.core.inputs import MAX_JOG_DURATION_S, MAX_POSITION_M
from cram_teleop.core.jsonsafe import json_safe as json_safe  # the routes import it from here
from cram_teleop.core.transforms import QUAT_UNIT_TOLERANCE, normalize_wxyz

MAX_LINEAR_SPEED = 10.0  # [m/s] sanity bound of a jog request (the controller limits it further)
MAX_ANGULAR_SPEED = 100.0  # [rad/s]
MAX_JOINT_SPEED = 100.0  # [m/s or rad/s]
STREAM_MAX_JOG_DURATION_S = 0.2
"""Jogs sent over the WebSocket expire after at most this long without a refresh [s]."""
STREAM_JOG_DURATION_S = 0.1
"""Default hold time of a jog sent over the WebSocket [s]."""

Finite = Annotated[float, Field(allow_inf_nan=False)]
Coordinate = Annotated[float, Field(ge=-MAX_POSITION_M, le=MAX_POSITION_M, allow_inf_nan=False)]
LinearSpeed = Annotated[
    float, Field(ge=-MAX_LINEAR_SPEED, le=MAX_LINEAR_SPEED, allow_inf_nan=False)
]
AngularSpeed = Annotated[
    float, Field(ge=-MAX_ANGULAR_SPEED, le=MAX_ANGULAR_SPEED, allow_inf_nan=False)
]
JointSpeed = Annotated[float, Field(ge=-MAX_JOINT_SPEED, le=MAX_JOINT_SPEED, allow_inf_nan=False)]
JogDuration = Annotated[
    float,
    Field(
        gt=0.0,
        le=MAX_JOG_DURATION_S,
        allow_inf_nan=False,
        description="hold-to-run time [s]: the jog stops unless refreshed within it (<= 1 s)",
    ),
]
StreamJogDuration = Annotated[
    float,
    Field(
        gt=0.0,
        le=STREAM_MAX_JOG_DURATION_S,
        allow_inf_nan=False,
        description="hold-to-run time [s] of a jog over the stream (<= 0.2 s)",
    ),
]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]


def _joint_index(key: str) -> str:
    if not (key.isascii() and key.isdigit() and len(key) <= 3):
        raise ValueError(f"joint index {key!r}: expected a 0-based joint number such as '0'")
    return key


JointIndex = Annotated[str, AfterValidator(_joint_index)]
"""A joint's 0-based index as an object key: digits only ("-1" or "x" is refused)."""
CLIENT_ID_PATTERN = r"^[A-Za-z0-9_.:@-]{1,64}$"


class Strict(BaseModel):
    """Base of request bodies: unknown fields, non-finite floats and coercions refused."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class Out(BaseModel):
    """Base of response bodies (extra keys from a newer controller are ignored)."""

    model_config = ConfigDict(extra="ignore", populate_by_name=True)


# --- poses and jogs -----------------------------------------------------------------------


class Pose(Strict):
    """An end-effector pose in the base frame {1}.

    The quaternion is normalised when its norm is within 1e-3 of 1 and refused otherwise.
    """

    position: Annotated[
        list[Coordinate],
        Field(min_length=3, max_length=3, description="x, y, z [m] in the base frame {1}"),
    ]
    wxyz: Annotated[
        list[Finite],
        Field(
            min_length=4,
            max_length=4,
            description=f"unit quaternion (w, x, y, z); norm within {QUAT_UNIT_TOLERANCE:g} of 1",
        ),
    ]

    @field_validator("wxyz")
    @classmethod
    def _unit_quaternion(cls, value: list[float]) -> list[float]:
        return normalize_wxyz(value).tolist()  # InvalidInput is a ValueError: a 422

    def to_json(self) -> dict:
        return {"position": list(self.position), "wxyz": list(self.wxyz)}


class _TwistJson:
    """The twist in the controller port's form (a request body's and a stream message's)."""

    def to_json(self, duration: float | None = None) -> dict:
        """`duration` overrides the jog's own hold [s]."""
        return {
            "linear": list(self.linear),
            "angular": list(self.angular),
            "frame": self.frame,
            "duration": self.duration if duration is None else duration,
        }


class _JointsJson:
    """The joint jog in the controller port's form (a request body's and a stream message's)."""

    def to_json(self, duration: float | None = None) -> dict:
        """`duration` overrides the jog's own hold [s]."""
        velocity = self.velocity
        v: Any = dict(velocity) if isinstance(velocity, dict) else list(velocity)
        return {"velocity": v, "duration": self.duration if duration is None else duration}


class TwistJogIn(_TwistJson, Strict):
    """A hold-to-run Cartesian velocity; the controller bounds it by the EE speed limits."""

    linear: Annotated[list[LinearSpeed], Field(min_length=3, max_length=3, description="[m/s]")] = [
        0.0,
        0.0,
        0.0,
    ]
    angular: Annotated[
        list[AngularSpeed], Field(min_length=3, max_length=3, description="[rad/s]")
    ] = [0.0, 0.0, 0.0]
    frame: Literal["base", "tool"] = Field(
        "base", description="axes of the twist: base frame {1} or tool frame {13}"
    )
    duration: JogDuration = 0.1


def _velocity_form(value: Any) -> str | None:
    if isinstance(value, list):
        return "list"
    if isinstance(value, dict):
        return "object"
    return None


# The form is chosen by the JSON type, so an error names what is wrong with the form given
# (not both forms' errors, as a plain union reports them).
JointVelocities = Annotated[
    Annotated[list[JointSpeed], Field(min_length=1, max_length=64), Tag("list")]
    | Annotated[dict[JointIndex, JointSpeed], Field(min_length=1, max_length=64), Tag("object")],
    Discriminator(
        _velocity_form,
        custom_error_type="joint_velocities",
        custom_error_message="expected a list of velocities, one per joint, or an object "
        '{"<joint index>": velocity}',
    ),
]


class JointJogIn(_JointsJson, Strict):
    """A hold-to-run joint velocity: one value per joint, or {"<0-based index>": value}."""

    velocity: JointVelocities = Field(
        description="[m/s or rad/s]: a list with one value per joint (GET /info gives n), "
        'or an object {"<joint index>": velocity} for some joints'
    )
    duration: JogDuration = 0.1


# --- state --------------------------------------------------------------------------------


WebStatusCode = StatusCode
"""The controller's codes; `StatusCode.CONTROLLER_LOST` is the web process's own, shown while
no status comes from the controller."""


def _annotation(json: Any, nullable: bool) -> Any:
    """The pydantic type of a `WireField` type (a `Shape` becomes a model of its own)."""
    t = _model_of(json) if isinstance(json, Shape) else json
    return t | None if nullable else t


def _field(f: WireField) -> tuple[str, tuple[Any, Any]]:
    """(Python name, (annotation, FieldInfo)) of one key; a keyword key gets a ``_``."""
    name = f"{f.key}_" if keyword.iskeyword(f.key) else f.key
    kwargs: dict[str, Any] = {"description": f.description or None}
    if name != f.key:
        kwargs["alias"] = f.key
    if f.default:
        kwargs["default"] = f.default[0]
    elif f.default_factory is not None:
        kwargs["default_factory"] = f.default_factory
    return name, (_annotation(f.json, f.nullable), Field(**kwargs))


_MODELS: dict[tuple[str, Shape], type[Out]] = {}


def _model_of(shape: Shape, name: str | None = None, doc: str | None = None) -> type[Out]:
    """The response model of a `Shape` (named ``<Shape>Out`` by default), built once."""
    name = name or f"{shape.name}Out"
    if (name, shape) not in _MODELS:
        fields = dict(_field(f) for f in shape.fields)
        _MODELS[name, shape] = create_model(name, __base__=Out, __doc__=doc, **fields)
    return _MODELS[name, shape]


PoseOut = _model_of(POSE)


def status_model(fields: tuple[WireField, ...], name: str = "StatusOut") -> type[Out]:
    """The response model of a status's JSON form (`status_wire`): one field per key."""
    doc = "The controller's status: one field per key of `Status.to_json`, derived from it."
    return _model_of(Shape(name, fields), name, doc)


StatusOut = status_model(status_wire())


LoopOut = _model_of(LOOP)
"""The control loop's statistics (`cram_teleop.control.loop.LOOP`, derived from `LoopStats`)."""


class StateOut(status_model(status_view_fields(), "WebStatusOut")):
    """The controller's newest status, as seen by the web process: the keys of the status and
    those the web process's port adds (`status_view_fields`), then the API's own."""

    age_s: float | None = Field(None, description="time since the web process received it [s]")
    fresh: bool = Field(False, description="received within the last 0.5 s")
    lease_holder: str | None = Field(None, description="who holds the control lease")


def parse_status(status: dict) -> StatusOut | None:
    """A status dict from the controller as the typed `StatusOut`, or None when it does not
    validate (a controller of another version)."""
    try:
        return StatusOut.model_validate(status)
    except ValueError:  # pydantic's ValidationError
        return None


class HealthOut(Out):
    status: Literal["ok"] = "ok"
    controller: bool = Field(description="a controller status arrived within the last 0.5 s")
    drive_connected: bool = Field(description="the controller sees the drive")
    code: str | None = Field(None, description="the newest status code (e.g. IDLE, ESTOP)")
    version: str


class InfoOut(Out):
    version: str
    n_joints: int
    joint_names: list[str]
    viser_url: str | None = Field(description="the 3D scene, or null when headless")
    api_prefix: str


class TargetResult(Out):
    """Outcome of PUT /target. Without `wait`, `reached` is null (accepted, not awaited)."""

    accepted: bool = True
    target: PoseOut
    reached: bool | None = Field(description="converged on this target (null without wait)")
    reason: Literal[
        "converged",
        "unreachable",
        "blocked",
        "timeout",
        "stopped",
        "drive_lost",
        "superseded",
        "not_waited",
    ]
    code: StatusCode | None
    error_position: float | None = Field(description="final position error [m]")
    error_rotation: float | None = Field(description="final orientation error [rad]")
    elapsed_s: float = Field(description="time spent waiting [s]")


class Accepted(Out):
    accepted: bool = True
    duration: float | None = Field(None, description="hold time of the jog [s]")


class ControlOut(Out):
    """The controller's state after POST /stop or /enable."""

    code: WebStatusCode | None
    mode: Mode | None
    stop_latched: bool
    enabled: bool
    controller_connected: bool = Field(
        True,
        description="false: the controller is gone; a stop is then what it starts in (a "
        "restarted controller starts stopped, and the stop is sent again when it is back)",
    )


class LeaseOut(Out):
    holder: str | None = Field(description="client id holding the lease, or null")
    yours: bool = Field(description="the caller holds it")
    expires_in_s: float | None = Field(description="seconds left of an expiring lease [s]")
    released: bool | None = Field(None, description="DELETE: whether the caller's was released")


class ErrorOut(Out):
    detail: str
    holder: str | None = None


class ValidationIssue(Out):
    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorOut(Out):
    detail: list[ValidationIssue]
    message: str = Field(description="the issues on one line, each naming its field")


# --- WebSocket messages from the client ------------------------------------------------------


class HeartbeatMsg(Strict):
    type: Literal["heartbeat"]


class TwistMsg(_TwistJson, Strict):
    type: Literal["twist"]
    linear: Annotated[list[LinearSpeed], Field(min_length=3, max_length=3)] = [0.0, 0.0, 0.0]
    angular: Annotated[list[AngularSpeed], Field(min_length=3, max_length=3)] = [0.0, 0.0, 0.0]
    frame: Literal["base", "tool"] = "base"
    duration: StreamJogDuration = STREAM_JOG_DURATION_S

    def is_zero(self) -> bool:
        return not any(self.linear) and not any(self.angular)


class JointsMsg(_JointsJson, Strict):
    type: Literal["joints"]
    velocity: JointVelocities
    duration: StreamJogDuration = STREAM_JOG_DURATION_S

    def is_zero(self) -> bool:
        values = self.velocity.values() if isinstance(self.velocity, dict) else self.velocity
        return not any(values)


class StopMsg(Strict):
    type: Literal["stop"]


ClientMessage = Annotated[
    HeartbeatMsg | TwistMsg | JointsMsg | StopMsg, Field(discriminator="type")
]


# --- documented error responses ---------------------------------------------------------------

_RESPONSES: dict[int, dict[str, Any]] = {
    400: {"model": ErrorOut, "description": "unreadable request (e.g. a bad Content-Length)"},
    401: {"model": ErrorOut, "description": "missing or invalid bearer token"},
    409: {"model": ErrorOut, "description": "another client holds the lease (holder named)"},
    413: {"model": ErrorOut, "description": "request body over 64 KiB (1 MiB: an environment)"},
    415: {"model": ErrorOut, "description": "a body of a media type the endpoint does not read"},
    422: {"model": ValidationErrorOut, "description": "invalid input; each issue names its field"},
    503: {"model": ErrorOut, "description": "the controller is not reachable"},
    504: {"model": ErrorOut, "description": "the controller did not confirm in time"},
}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` for these error status codes."""
    return {code: _RESPONSES[code] for code in codes}
