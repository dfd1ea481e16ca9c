"""Request and response bodies of the HTTP and WebSocket API (pydantic, validated once here).

Every request model forbids unknown fields, is strict about types (no `"1"` for a number, no
`true` for a number) and accepts only finite floats: `NaN`, `Infinity` and `1e400` (which
JSON parsers read as infinity) are refused with a 422 naming the field. Units are SI:
metres, radians, seconds; poses are in the base frame {1}; quaternions are `wxyz`.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, field_validator

from cram_teleop.control.controller import Mode, StatusCode
from cram_teleop.core.ik import DampingMeasure, NullSpace
from cram_teleop.core.inputs import MAX_JOG_DURATION_S, MAX_POSITION_M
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
JointIndex = Annotated[str, StringConstraints(pattern=r"^[0-9]{1,3}$")]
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


class TwistJogIn(Strict):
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

    def to_json(self, duration: float | None = None) -> dict:
        return {
            "linear": list(self.linear),
            "angular": list(self.angular),
            "frame": self.frame,
            "duration": self.duration if duration is None else duration,
        }


JointVelocities = (
    Annotated[list[JointSpeed], Field(min_length=1, max_length=64)]
    | Annotated[dict[JointIndex, JointSpeed], Field(min_length=1, max_length=64)]
)


class JointJogIn(Strict):
    """A hold-to-run joint velocity: one value per joint, or {"<0-based index>": value}."""

    velocity: JointVelocities = Field(
        description="[m/s or rad/s]: a list with one value per joint (GET /info gives n), "
        'or an object {"<joint index>": velocity} for some joints'
    )
    duration: JogDuration = 0.1

    def to_json(self, duration: float | None = None) -> dict:
        v: Any = dict(self.velocity) if isinstance(self.velocity, dict) else list(self.velocity)
        return {"velocity": v, "duration": self.duration if duration is None else duration}


# --- configuration ------------------------------------------------------------------------


class ConfigPatch(Strict):
    """A partial configuration; absent or null fields stay as they are. Validated as a whole."""

    rate_hz: Annotated[float, Field(ge=50.0, le=1000.0, allow_inf_nan=False)] | None = Field(
        None, description="control loop rate [Hz], 50..1000"
    )
    lambda_max: NonNegative | None = Field(None, description="maximum damping factor [m^2]")
    threshold: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] | None = Field(
        None, description="H_0: damping starts below this measure value, in (0, 1]"
    )
    damping: Annotated[DampingMeasure, Field(strict=False)] | None = Field(
        None, description="measure that drives the damping"
    )
    constant_lambda: NonNegative | None = Field(
        None, description="damping with damping='constant' [m^2]"
    )
    alpha: NonNegative | None = Field(None, description="null-space gain, a rate [1/s]")
    null_space: Annotated[NullSpace, Field(strict=False)] | None = Field(
        None, description="form of the null-space term H(q)"
    )
    dead_zone: NonNegative | None = Field(
        None, description="no self-motion while every scaled |q| is below this [rad]"
    )
    W: (
        Annotated[list[NonNegative], Field(min_length=3, max_length=3)]
        | Annotated[
            list[Annotated[list[Finite], Field(min_length=3, max_length=3)]],
            Field(min_length=3, max_length=3),
        ]
        | None
    ) = Field(None, description="WHIM task weights: 3 diagonal weights or a 3x3 PSD matrix")
    v_max: Annotated[list[Positive], Field(min_length=1, max_length=64)] | None = Field(
        None, description="per-joint velocity limits [m/s, rad/s], at most the drive's"
    )
    a_max: Annotated[list[Positive], Field(min_length=1, max_length=64)] | None = Field(
        None, description="per-joint acceleration limits [m/s^2, rad/s^2], at most the drive's"
    )
    margin_revolute: NonNegative | None = Field(None, description="limit margin [rad]")
    margin_prismatic: NonNegative | None = Field(None, description="limit margin [m]")
    ee_speed_max: Positive | None = Field(None, description="EE linear speed limit [m/s]")
    ee_angular_speed_max: Positive | None = Field(
        None, description="EE angular speed limit [rad/s]"
    )
    jog_timeout_s: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] | None = Field(
        None, description="hold-to-run timeout of a jog [s]"
    )
    drive_timeout_s: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] | None = Field(
        None, description="drive silence that counts as drive lost [s]"
    )
    converged_position_m: Positive | None = Field(None, description="reached when below [m]")
    converged_rotation_rad: Positive | None = Field(None, description="reached when below [rad]")

    def to_patch(self) -> dict:
        """The fields that were given (not null), as the controller's patch dict."""
        return self.model_dump(mode="json", exclude_none=True)


class ConfigOut(Out):
    """The controller configuration, flat (the same keys PATCH /config takes)."""

    rate_hz: float = Field(description="[Hz]")
    lambda_max: float = Field(description="[m^2]")
    threshold: float = Field(description="H_0")
    damping: str
    constant_lambda: float = Field(description="[m^2]")
    alpha: float = Field(description="null-space gain [1/s]")
    null_space: str
    dead_zone: float = Field(description="[rad]")
    W: list[list[float]] = Field(description="3x3 WHIM weights")
    v_max: list[float] = Field(description="[m/s, rad/s]")
    a_max: list[float] = Field(description="[m/s^2, rad/s^2]")
    margin_revolute: float = Field(description="[rad]")
    margin_prismatic: float = Field(description="[m]")
    ee_speed_max: float = Field(description="[m/s]")
    ee_angular_speed_max: float = Field(description="[rad/s]")
    jog_timeout_s: float = Field(description="[s]")
    drive_timeout_s: float = Field(description="[s]")
    converged_position_m: float = Field(description="[m]")
    converged_rotation_rad: float = Field(description="[rad]")

    @classmethod
    def from_controller(cls, config: dict) -> ConfigOut:
        """From `ControllerConfig.to_json()` (IK parameters nested under "ik")."""
        flat = {k: v for k, v in config.items() if k != "ik"}
        flat.update(config.get("ik") or {})
        return cls.model_validate(json_safe(flat))


# --- state --------------------------------------------------------------------------------


class PoseOut(Out):
    position: list[float] = Field(description="[m], base frame {1}")
    wxyz: list[float] = Field(description="unit quaternion (w, x, y, z)")


class LoopOut(Out):
    rate_hz: float | None = Field(None, description="achieved loop rate [Hz]")
    period_error_p99_s: float | None = Field(None, description="p99 period error [s]")
    overruns: int | None = Field(None, description="ticks longer than the period")
    rate_setpoint_hz: float | None = Field(None, description="configured rate [Hz]")


class StateOut(Out):
    """The controller's newest status, as seen by the web process."""

    tick: int = Field(description="controller tick count")
    time: float = Field(description="controller clock [s] (monotonic, its own epoch)")
    code: StatusCode = Field(description="status code, e.g. TRACKING, CONVERGED, ESTOP")
    mode: Mode = Field(description="what drives the arm, e.g. TARGET, TWIST_JOG, STOPPED")
    source: str = Field(description="client id of the last motion input")
    q_command: list[float] = Field(description="commanded joint positions [m, rad]")
    q_measured: list[float] | None = Field(description="measured joint positions [m, rad]")
    ee: PoseOut = Field(description="commanded end-effector pose")
    target: PoseOut | None = Field(description="the pose target being tracked, if any")
    measures: dict[str, float | None] | None = Field(
        description="manipulability measures: yoshikawa, lci, isotropy, hmmi, "
        "harmonic_isotropy, whim"
    )
    lambda_: float | None = Field(alias="lambda", description="damping factor [m^2]")
    error_position: float | None = Field(description="target position error [m]")
    error_rotation: float | None = Field(description="target orientation error [rad]")
    drive_connected: bool
    enabled: bool
    stop_latched: bool
    rejected: int = Field(description="inputs rejected so far")
    last_rejection: str
    config_version: int
    loop: LoopOut | None = None
    age_s: float | None = Field(None, description="time since the web process received it [s]")
    fresh: bool = Field(False, description="received within the last 0.5 s")
    lease_holder: str | None = Field(None, description="who holds the control lease")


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
    reason: Literal["converged", "timeout", "stopped", "drive_lost", "superseded", "not_waited"]
    code: StatusCode | None
    error_position: float | None = Field(description="final position error [m]")
    error_rotation: float | None = Field(description="final orientation error [rad]")
    elapsed_s: float = Field(description="time spent waiting [s]")


class Accepted(Out):
    accepted: bool = True
    duration: float | None = Field(None, description="hold time of the jog [s]")


class ControlOut(Out):
    """The controller's state after POST /stop or /enable."""

    code: StatusCode | None
    mode: Mode | None
    stop_latched: bool
    enabled: bool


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


class TwistMsg(Strict):
    type: Literal["twist"]
    linear: Annotated[list[LinearSpeed], Field(min_length=3, max_length=3)] = [0.0, 0.0, 0.0]
    angular: Annotated[list[AngularSpeed], Field(min_length=3, max_length=3)] = [0.0, 0.0, 0.0]
    frame: Literal["base", "tool"] = "base"
    duration: StreamJogDuration = STREAM_JOG_DURATION_S

    def is_zero(self) -> bool:
        return not any(self.linear) and not any(self.angular)

    def to_json(self, duration: float | None = None) -> dict:
        return {
            "linear": list(self.linear),
            "angular": list(self.angular),
            "frame": self.frame,
            "duration": self.duration if duration is None else duration,
        }


class JointsMsg(Strict):
    type: Literal["joints"]
    velocity: JointVelocities
    duration: StreamJogDuration = STREAM_JOG_DURATION_S

    def is_zero(self) -> bool:
        values = self.velocity.values() if isinstance(self.velocity, dict) else self.velocity
        return not any(values)

    def to_json(self, duration: float | None = None) -> dict:
        v: Any = dict(self.velocity) if isinstance(self.velocity, dict) else list(self.velocity)
        return {"velocity": v, "duration": self.duration if duration is None else duration}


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
    413: {"model": ErrorOut, "description": "request body over 64 KiB"},
    422: {"model": ValidationErrorOut, "description": "invalid input; each issue names its field"},
    503: {"model": ErrorOut, "description": "the controller is not reachable"},
    504: {"model": ErrorOut, "description": "the controller did not confirm in time"},
}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` for these error status codes."""
    return {code: _RESPONSES[code] for code in codes}


# --- helpers ------------------------------------------------------------------------------


def json_safe(obj: Any) -> Any:
    """A copy with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj
