"""Settings of the cram-teleop processes: pydantic-settings models, loaded in one way.

Every value comes from, highest precedence first:

1. a command-line flag the user actually passed (`--robot-id cram2`);
2. an environment variable, `CRAM_` + the field name in capitals (`CRAM_ROBOT_ID=cram2`,
   `CRAM_ZENOH_MODE=client`; lists as `a,b` or JSON `["a", "b"]`);
3. the TOML file given with `--config FILE` (flat keys named like the fields:
   `robot_id = "cram2"`);
4. the field's default.

Models forbid unknown fields: a misspelt key in the TOML file is an error naming it (unknown
`CRAM_*` variables are ignored, since other processes have their own). To add the settings of
a new process, subclass `ZenohSettings`, set `role`, add fields with units in their names and
`Field(description=...)`, give them flags in an `add_arguments(parser)` next to the process
(`default=argparse.SUPPRESS`), and build them with `settings_from_args(Cls, args)`::

    class ServeSettings(ZenohSettings):
        role: ClassVar[Role] = "server"
        http_port: int = Field(8080, ge=1, le=65535, description="HTTP port")

Nothing is read at import time.
"""

from __future__ import annotations

import argparse
import json
import re
import tomllib
from contextvars import ContextVar
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, NamedTuple, TypeVar

from pydantic import BeforeValidator, Field, ValidationError, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    InitSettingsSource,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from cram_teleop.control.config import (
    EE_ANGULAR_SPEED_CAP,
    EE_SPEED_CAP,
    RATE_MAX_HZ,
    RATE_MIN_HZ,
    SECURITY_DISTANCE_FLOOR_M,
)
from cram_teleop.control.tunables import RATE, tunable
from cram_teleop.errors import InvalidInput

__all__ = [
    "DEFAULT_ENDPOINT",
    "CramSettings",
    "DriveSimSettings",
    "Endpoints",
    "ZenohSettings",
    "add_zenoh_arguments",
    "controller_values",
    "default_endpoints",
    "load_settings",
    "named_poses",
    "settings_from_args",
]

Role = Literal["server", "drive"]
Mode = Literal["peer", "client"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the server listens in peer mode, and where the router is expected in client mode."""

_LEGACY_POSES = {"CRAM_STRAIGHT_Q": "straight", "CRAM_HOME_Q": "home"}


def named_poses() -> dict[str, tuple[float, ...]]:
    """Names `--initial-q` accepts instead of numbers -> joint positions [m, rad x 11]: CRAM's
    named configurations (`robot_description/cram/configurations.toml`), such as "home"
    (the default start: bent, well-conditioned) and "straight" (the paper's singular start
    0.65, 0, ..., 0)."""
    from cram_teleop.core.configurations import cram_configurations

    configurations = cram_configurations()
    return {name: configurations.q(name) for name in configurations.names()}


def __getattr__(name: str) -> Any:
    """`CRAM_STRAIGHT_Q`, `CRAM_HOME_Q` and `NAMED_POSES` (the names of the poses before they
    moved into the robot description), read from it when first used: nothing is read at
    import time. New code calls `named_poses()`."""
    if name in _LEGACY_POSES:
        return named_poses()[_LEGACY_POSES[name]]
    if name == "NAMED_POSES":
        return named_poses()
    if name in ("add_controller_arguments", "add_serve_arguments"):  # moved to app.flags
        from cram_teleop.app import flags

        return getattr(flags, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _home_q() -> list[float]:
    return list(named_poses()["home"])


_ROBOT_ID = re.compile(r"[A-Za-z0-9_-]+")


class Endpoints(NamedTuple):
    """Zenoh endpoints of one process."""

    listen: list[str]
    connect: list[str]


def default_endpoints(role: Role, mode: Mode) -> Endpoints:
    """Endpoints a process uses when none are configured.

    Peer mode: the server listens on `DEFAULT_ENDPOINT` and the drive connects to it, so the
    two find each other with multicast scouting off and no flag. Client mode: both connect
    to a Zenoh router at `DEFAULT_ENDPOINT` and listen on nothing.

    Raises:
        InvalidInput: unknown role or mode.
    """
    if role not in ("server", "drive") or mode not in ("peer", "client"):
        raise InvalidInput(f"no default endpoints for role {role!r} in mode {mode!r}")
    if mode == "peer" and role == "server":
        return Endpoints(listen=[DEFAULT_ENDPOINT], connect=[])
    return Endpoints(listen=[], connect=[DEFAULT_ENDPOINT])


# --- the base model and its sources --------------------------------------------------------

_toml_values: ContextVar[dict[str, Any] | None] = ContextVar("_toml_values", default=None)


class CramSettings(BaseSettings):
    """Base of every settings model: `CRAM_` environment prefix, unknown fields forbidden.

    Build instances with `load_settings` (or `settings_from_args`), which adds the TOML file
    as the lowest-precedence source.
    """

    model_config = SettingsConfigDict(env_prefix="CRAM_", extra="forbid", validate_default=True)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        """Flags (init kwargs) > environment > TOML file; no .env file, no secrets dir."""
        toml = _toml_values.get()
        file_source = () if toml is None else (InitSettingsSource(settings_cls, toml),)
        return (init_settings, env_settings, *file_source)


def _split_list(value: Any) -> Any:
    """Accept `"a,b"` or `'["a", "b"]'` (environment) as well as a list; drop empty items."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            try:
                value = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ValueError(f"not a JSON list: {exc}") from None
        else:
            value = text.split(",")
    if isinstance(value, list | tuple):
        return [v.strip() if isinstance(v, str) else v for v in value if v != ""]
    return value


def _split_pose(value: Any) -> Any:
    """A joint list as `_split_list`, or a name of `named_poses()` ("home", "straight")."""
    if isinstance(value, str):
        poses = named_poses()
        if value.strip().lower() in poses:
            return list(poses[value.strip().lower()])
    return _split_list(value)


InitialQ = Annotated[list[float], NoDecode, BeforeValidator(_split_pose)]
"""A start-up joint configuration setting: comma-separated values or a pose's name."""


class ZenohSettings(CramSettings):
    """How a process joins the Zenoh bus.

    `zenoh_listen` / `zenoh_connect` left unset take `default_endpoints(role, zenoh_mode)`,
    except when a Zenoh config file is given: then they stay None and the file decides.

    Attributes:
        role: which process this is ("server" or "drive"); picks the default endpoints.
    """

    role: ClassVar[Role] = "server"

    robot_id: str = Field("cram", description="robot id in the key expressions cram/<id>/...")
    zenoh_mode: Mode = Field("peer", description="Zenoh session mode: peer or client")
    zenoh_listen: Annotated[list[str] | None, NoDecode] = Field(
        None, description="Zenoh endpoints to listen on, e.g. tcp/127.0.0.1:7447"
    )
    zenoh_connect: Annotated[list[str] | None, NoDecode] = Field(
        None, description="Zenoh endpoints to connect to"
    )
    zenoh_config: Path | None = Field(None, description="a Zenoh JSON5 config file to start from")

    @field_validator("robot_id")
    @classmethod
    def _check_robot_id(cls, value: str) -> str:
        if not _ROBOT_ID.fullmatch(value):
            raise ValueError(f"{value!r} may only contain letters, digits, '_' and '-'")
        return value

    @field_validator("zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _split_endpoints(cls, value: Any) -> Any:
        return _split_list(value)

    @field_validator("zenoh_config")
    @classmethod
    def _check_zenoh_config(cls, value: Path | None) -> Path | None:
        if value is not None and not value.is_file():
            raise ValueError(f"file not found: {value}")
        return value

    @model_validator(mode="after")
    def _default_endpoints(self) -> ZenohSettings:
        if self.zenoh_config is None:
            defaults = default_endpoints(self.role, self.zenoh_mode)
            if self.zenoh_listen is None:
                self.zenoh_listen = defaults.listen
            if self.zenoh_connect is None:
                self.zenoh_connect = defaults.connect
        return self


class DriveSimSettings(ZenohSettings):
    """The simulated drive (`cram-teleop drive-sim`)."""

    role: ClassVar[Role] = "drive"

    rate_hz: float = Field(500.0, gt=0.0, le=10_000.0, description="drive loop rate [Hz]")
    time_constant_s: float = Field(
        0.02, gt=0.0, description="first-order lag of each joint's position servo [s]"
    )
    watchdog_s: float = Field(
        0.1, gt=0.0, description="stop when no valid command arrived for this long [s]"
    )
    lease_ms: int = Field(
        500, ge=50, description="Zenoh lease [ms]: how fast peers notice this drive is gone"
    )
    urdf: Path | None = Field(None, description="robot URDF to simulate (default: CRAM)")
    ee_frame: str | None = Field(None, description="end-effector frame of --urdf")
    initial_q: InitialQ = Field(
        default_factory=_home_q,
        description="start-up joint positions [m or rad], comma-separated, or a name: "
        "home (default, well-conditioned) or straight (the paper's singular start)",
    )
    realtime: bool = Field(True, description="ask for SCHED_FIFO (falls back with a warning)")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field("INFO")


# --- loading -------------------------------------------------------------------------------

S = TypeVar("S", bound=CramSettings)


def _read_toml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InvalidInput(f"config file not found: {path}")
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise InvalidInput(f"config file {path}: not valid TOML: {exc}") from None


def _describe(cls: type[CramSettings], exc: ValidationError, config_file: Path | None) -> str:
    lines = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "(settings)"
        if err["type"] == "extra_forbidden":
            source = f" in {config_file}" if config_file else ""
            known = ", ".join(sorted(cls.model_fields))
            lines.append(f"unknown setting {where!r}{source}; known settings: {known}")
        else:
            msg = err["msg"].removeprefix("Value error, ")
            lines.append(f"{where}: {msg} (got {err.get('input')!r})")
    return f"invalid {cls.__name__}: " + "; ".join(lines)


def load_settings(
    cls: type[S], overrides: dict[str, Any] | None = None, config_file: Path | None = None
) -> S:
    """Build settings `cls` from flags, environment, TOML file and defaults, in that order.

    Args:
        cls: the settings model (a `CramSettings` subclass).
        overrides: values from command-line flags, only those the user actually passed.
        config_file: a TOML file with flat keys named like the fields, or None.

    Raises:
        InvalidInput: the file is missing or not TOML, a key is unknown (the message names it
            and lists the known ones), or a value is invalid (the message names the field).
    """
    toml = None if config_file is None else _read_toml(Path(config_file))
    token = _toml_values.set(toml)
    try:
        return cls(**(overrides or {}))
    except ValidationError as exc:
        raise InvalidInput(_describe(cls, exc, config_file)) from None
    finally:
        _toml_values.reset(token)


def settings_from_args(cls: type[S], args: argparse.Namespace) -> S:
    """`load_settings` from a namespace parsed with `argparse.SUPPRESS` defaults.

    Attributes named like `cls`'s fields are the overrides, `config` the TOML file; any other
    attribute (a sub-command's `func`, ...) is ignored.
    """
    values = vars(args)
    overrides = {k: v for k, v in values.items() if k in cls.model_fields}
    return load_settings(cls, overrides, values.get("config"))


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the Zenoh and `--config` flags; an absent flag leaves its attribute unset.

    Flags: `--robot-id ID`, `--zenoh-mode {peer,client}`, `--zenoh-listen ENDPOINT` and
    `--zenoh-connect ENDPOINT` (repeatable; `''` alone gives an empty list),
    `--zenoh-config FILE`, `--config FILE`.
    """
    sup = argparse.SUPPRESS
    group = parser.add_argument_group("zenoh")
    group.add_argument("--robot-id", default=sup, help="robot id in the keys (default: cram)")
    group.add_argument(
        "--zenoh-mode",
        choices=["peer", "client"],
        default=sup,
        help="Zenoh session mode (default: peer)",
    )
    group.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        default=sup,
        help=f"endpoint to listen on, repeatable (default: server in peer mode "
        f"{DEFAULT_ENDPOINT}, else none)",
    )
    group.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        default=sup,
        help=f"endpoint to connect to, repeatable (default: {DEFAULT_ENDPOINT}, "
        "except the server in peer mode: none)",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        default=sup,
        help="Zenoh JSON5 config file to start from",
    )
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        default=sup,
        help="TOML settings file (flags > CRAM_* environment > file > defaults)",
    )


# --- the controller and the web server ------------------------------------------------------


class ControllerSettings(ZenohSettings):
    """The controller process (`cram-teleop controller`, started by `serve`)."""

    role: ClassVar[Role] = "server"

    rate_hz: float = Field(
        RATE.default, ge=RATE_MIN_HZ, le=RATE_MAX_HZ, description="control loop rate [Hz]"
    )
    status_rate_hz: float = Field(
        100.0, gt=0.0, le=1000.0, description="status publication rate [Hz]"
    )
    realtime: bool = Field(True, description="ask for SCHED_FIFO (falls back with a warning)")
    enable_on_connect: bool = Field(
        True,
        description="enable when the drive is first seen (never after a loss, never after "
        "a restart)",
    )
    restarted: bool = Field(
        False,
        description="this start replaces a controller that died (set by serve's supervisor "
        "with --restarted): start with the stop latched",
    )
    ee_speed_cap: float = Field(
        EE_SPEED_CAP,
        gt=0.0,
        allow_inf_nan=False,
        description="hard cap of the end-effector speed [m/s]: PATCH /config cannot set "
        "ee_speed_max above it (default 0.25, the reduced speed of ISO 10218)",
    )
    ee_angular_speed_cap: float = Field(
        EE_ANGULAR_SPEED_CAP,
        gt=0.0,
        allow_inf_nan=False,
        description="hard cap of the end-effector angular speed [rad/s] (default 1.0)",
    )
    security_distance_floor_m: float = Field(
        SECURITY_DISTANCE_FLOOR_M,
        gt=0.0,
        le=float(tunable("security_distance_m").hi),
        allow_inf_nan=False,
        description="hard floor of the security distance d_s [m]: PATCH /config cannot set "
        "security_distance_m below it (default 0.005, the default d_s)",
    )
    urdf: Path | None = Field(None, description="robot URDF (default: CRAM)")
    ee_frame: str | None = Field(None, description="end-effector frame of --urdf")
    environment: Path | None = Field(
        None,
        description="environment URDF (fixed obstacles in the base frame, docs/space.md); "
        "None: no environment, no clearance constraint",
    )
    initial_q: InitialQ = Field(
        default_factory=_home_q,
        description="joint positions assumed until the drive reports [m or rad], or a name: "
        "home (default) or straight (the paper's singular start)",
    )
    record: bool = Field(True, description="record every tick to an MCAP file in data_dir")
    data_dir: Path = Field(Path("data"), description="folder of the session recordings")
    record_process: bool = Field(
        True,
        description="encode and write the recording in a recorder process of its own (the "
        "controller process only copies each tick's fields into a pipe); false: in a writer "
        "thread of the controller process",
    )
    record_max_file_mib: float = Field(
        100.0, gt=0.0, description="a recording goes on in a new file past this size [MiB]"
    )
    record_max_total_mib: float = Field(
        1024.0,
        gt=0.0,
        description="the oldest recordings in data_dir are deleted beyond this total [MiB]",
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field("INFO")

    @field_validator("environment")
    @classmethod
    def _absolute_environment(cls, value: Path | None) -> Path | None:
        # absolute, so that a child process started elsewhere reads the same file
        return None if value is None else value.expanduser().absolute()

    @model_validator(mode="after")
    def _recording_caps(self) -> ControllerSettings:
        if self.record_max_file_mib > self.record_max_total_mib:
            raise ValueError(
                f"record_max_file_mib ({self.record_max_file_mib:g}) must not exceed "
                f"record_max_total_mib ({self.record_max_total_mib:g})"
            )
        return self


def controller_values(settings: ControllerSettings) -> dict[str, Any]:
    """What a controller process is started with: every field of `ControllerSettings`, read
    from the model (so a new controller setting reaches the process without a list to keep)."""
    return {name: getattr(settings, name) for name in ControllerSettings.model_fields}


class ServeSettings(ControllerSettings):
    """`cram-teleop serve`: the web process (scene and API) plus the supervised controller."""

    host: str = Field("127.0.0.1", description="interface the API and the scene bind to")
    api_port: int = Field(8000, ge=1, le=65535, description="HTTP/WebSocket API port")
    viser_port: int = Field(8080, ge=1, le=65535, description="viser scene port")
    token: str | None = Field(
        None, min_length=8, description="API bearer token (generated if unset)"
    )
    headless: bool = Field(False, description="no browser scene (API only), e.g. for CI")
    with_drive_sim: bool = Field(False, description="also start the simulated drive")
    allowed_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="extra Origins allowed on WebSockets (the server's own are always allowed)",
    )
    lease_timeout_s: float = Field(
        3.0, gt=0.0, le=60.0, description="idle control-lease timeout [s]"
    )

    @field_validator("allowed_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: Any) -> Any:
        return _split_list(value)

    @model_validator(mode="after")
    def _exposed_needs_token(self) -> ServeSettings:
        if self.host not in ("127.0.0.1", "localhost", "::1") and self.token is None:
            raise ValueError(
                f"binding to {self.host!r} exposes the robot beyond this machine: "
                "pass --token (or CRAM_TOKEN) explicitly"
            )
        return self
