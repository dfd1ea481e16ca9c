"""`create_app`: the FastAPI application, built from its collaborators (no globals, no I/O)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path

from fastapi import Depends, FastAPI

from cram_teleop import __version__
from cram_teleop.adapters.api import (
    errors,
    routes_config,
    routes_control,
    routes_environment,
    routes_health,
    routes_jog,
    routes_lease,
    routes_state,
    routes_target,
    stream,
)
from cram_teleop.adapters.api.deps import ApiContext
from cram_teleop.adapters.api.fast_path import EarlyState, FastPathMiddleware
from cram_teleop.adapters.api.routes_console import mount_console
from cram_teleop.adapters.api.routes_state import API_PREFIX
from cram_teleop.adapters.api.security import (
    MAX_BODY_BYTES,
    BodyGuardMiddleware,
    OriginPolicy,
    require_token,
)
from cram_teleop.control.lease import ControlLease
from cram_teleop.control.ports import ControllerPort
from cram_teleop.core.robot import Robot

DESCRIPTION = """\
Teleoperation API of CRAM (12-DoF cable-driven manipulator).

* Units: metres, radians, seconds. Poses are in the base frame {1}, quaternions `wxyz`.
* Auth: `Authorization: Bearer <token>` everywhere except `/api/v1/health`; the WebSocket
  `/api/v1/stream` takes `?token=` or the subprotocol `bearer.<token>`.
* Mutating calls need the control lease (taken implicitly when free); `POST /stop` never does.
"""


NO_TELEMETRY = {"tracing": False, "metrics": False, "logs": False}
"""FastAPI's `telemetry` setting of the app: no spans, metrics or logs of its own."""


def create_app(
    *,
    client: ControllerPort,
    lease: ControlLease,
    token: str,
    robot: Robot,
    allowed_origins: Iterable[str] = (),
    viser_url: str | None = None,
    web_assets: Path | None = None,
    host: str = "127.0.0.1",
    api_port: int = 8000,
    clock: Callable[[], float] = time.monotonic,
    validate_config: bool = True,
    urdf_path: Path | None = None,
    fast_path: bool = True,
) -> FastAPI:
    """Build the API application.

    Args:
        client: the controller (any `ControllerPort`, e.g. the Zenoh `ControllerClient`).
        lease: the control lease shared with the viser scene.
        token: the bearer token clients must present.
        robot: the robot (joint count and names, drive limits for config validation).
        allowed_origins: extra browser Origins allowed on the WebSocket.
        viser_url: the viser scene's URL (embedded by the console), None when headless.
        web_assets: the console's directory (index.html, console.js, console.css), or None.
        host: the interface the API is served on (for the Origin allow-list).
        api_port: its port.
        clock: monotonic clock [s] shared with the lease.
        validate_config: pre-check config patches against the robot's drive limits.
        urdf_path: the robot's URDF with its collision geometry (CRAM's when None), for the
            check of a new environment against the current configuration.
        fast_path: answer the plain success of GET /state and PUT /target before FastAPI's
            routing (`fast_path`; the same answers, cheaper), and let `uvicorn_config`'s
            protocol answer them itself (`app.state.early_state`, an `EarlyState`).
            Off: the routes answer all.

    Returns:
        The FastAPI app; the API is under /api/v1, OpenAPI at /openapi.json and /docs.
    """
    if not token:
        raise ValueError("create_app: an empty token would let anyone in")
    ctx = ApiContext(
        client=client,
        lease=lease,
        token=token,
        n_joints=robot.n,
        joint_names=tuple(robot.joint_names),
        validate_config=routes_config.config_validator(robot) if validate_config else None,
        origins=OriginPolicy(host, api_port, viser_url, allowed_origins),
        viser_url=viser_url,
        clock=clock,
        robot=robot,
        urdf_path=urdf_path,
    )
    client.add_status_listener(ctx.status_clock)
    app = FastAPI(
        title="CRAM Teleop API",
        version=__version__,
        description=DESCRIPTION,
        docs_url="/docs",
        redoc_url=None,
        openapi_url="/openapi.json",
        # FastAPI's own OpenTelemetry hooks (FastAPI >= 0.16x; an older one ignores this):
        # nothing here configures a provider, and finding that out read three environment
        # variables on every request (~20 us; docs/benchmarks.md)
        telemetry=NO_TELEMETRY,
    )
    app.state.cram = ctx
    errors.install(app)
    env_path = API_PREFIX + routes_environment.PATH
    if fast_path:  # added first: inside BodyGuardMiddleware, which sees the body before it
        app.add_middleware(FastPathMiddleware, ctx=ctx, prefix=API_PREFIX)
        app.state.early_state = EarlyState(ctx, API_PREFIX, MAX_BODY_BYTES)
    app.add_middleware(
        BodyGuardMiddleware,
        max_bytes=MAX_BODY_BYTES,
        path_limits={env_path: routes_environment.MAX_URDF_BYTES},
    )
    app.include_router(routes_health.router, prefix=API_PREFIX)
    protected = [Depends(require_token)]
    for module in (
        routes_state,
        routes_target,
        routes_jog,
        routes_control,
        routes_config,
        routes_lease,
        routes_environment,
    ):
        app.include_router(module.router, prefix=API_PREFIX, dependencies=protected)
    app.include_router(stream.router, prefix=API_PREFIX)  # checks its token in the handshake
    if web_assets is not None:
        mount_console(app, Path(web_assets), viser_url)
    return app
