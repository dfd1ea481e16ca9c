"""What every route needs: the context and the client id as `Annotated` dependencies.

The context (`ApiContext`) is built by `create_app` and stored on `app.state.cram`; nothing
here is global. Routes call `ctx.check_lease(cid)` after their input is validated, so that an
invalid request is a 422 whoever holds the lease.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

from fastapi import Depends, Header, HTTPException
from starlette.requests import HTTPConnection

from cram_teleop.adapters.api.models import CLIENT_ID_PATTERN, StateOut
from cram_teleop.adapters.api.security import OriginPolicy
from cram_teleop.adapters.api.status_cache import StatusCache, StatusEntry, state_body
from cram_teleop.control.lease import ControlLease
from cram_teleop.control.ports import CONTROLLER_TIMEOUT_S, ControllerPort
from cram_teleop.core.robot import Robot

FRESH_S = CONTROLLER_TIMEOUT_S
"""A status older than this [s] means the controller is not running (or not reachable)."""
DEFAULT_CLIENT_ID = "api"


class StatusClock:
    """When the web process last received a controller status (monotonic [s])."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._last: float | None = None

    def __call__(self, status: dict) -> None:  # a status listener (bus thread): just a stamp
        now = self._clock()
        with self._lock:
            self._last = now

    def age(self) -> float | None:
        """Seconds since the newest status, or None before the first one."""
        with self._lock:
            last = self._last
        return None if last is None else max(0.0, self._clock() - last)


@dataclass
class ApiContext:
    """Everything the routes use, passed in by `create_app`.

    Attributes:
        client: the controller (through the `ControllerPort` Protocol).
        lease: the control lease shared with the viser scene.
        token: the bearer token.
        n_joints: number of joints of the robot.
        joint_names: their names, base to tip.
        validate_config: checks a full configuration patch (raises InvalidInput) or None.
        origins: the WebSocket Origin allow-list.
        viser_url: the 3D scene, or None when headless.
        clock: monotonic clock [s] (the lease's time base).
        robot: the robot (a new environment is checked against its configuration).
        urdf_path: the robot's URDF with its collision geometry (None: CRAM's).
    """

    client: ControllerPort
    lease: ControlLease
    token: str
    n_joints: int
    joint_names: tuple[str, ...]
    validate_config: Callable[[dict, dict], None] | None
    origins: OriginPolicy
    viser_url: str | None = None
    clock: Callable[[], float] = time.monotonic
    robot: Robot | None = None
    urdf_path: Path | None = None
    status_clock: StatusClock = field(init=False)
    status_cache: StatusCache = field(init=False)

    def __post_init__(self) -> None:
        self.status_clock = StatusClock(self.clock)
        self.status_cache = StatusCache()

    def status_entry(self) -> StatusEntry | None:
        """The newest controller status with its derived forms (built once per status)."""
        s = self.client.status
        return None if s is None else self.status_cache.entry(s)

    def status(self) -> dict | None:
        """The newest controller status, NaN-free, or None (shared: do not change it)."""
        entry = self.status_entry()
        return None if entry is None else entry.safe

    def check_lease(self, cid: str) -> None:
        """Allow a mutating call from `cid`: it holds the lease, or nobody does (then it takes
        an expiring one).

        Raises:
            LeaseHeld: another client holds it (answered as a 409 naming the holder).
        """
        now = self.clock()
        info = self.lease.info(now)
        if info is not None and info.holder == cid and info.expires_at is not None:
            self.lease.acquire(cid, now, expiring=True)  # activity restarts the idle timer
        else:
            self.lease.check(cid, now)

    def require_entry(self) -> StatusEntry:
        """The newest status's entry, or a 503 saying there is none."""
        entry = self.status_entry()
        if entry is None:
            raise HTTPException(
                status_code=503,
                detail="no status from the controller yet: is the controller process running?",
            )
        return entry

    def require_status(self) -> dict:
        """The newest status (shared: do not change it), or a 503 saying there is none."""
        return self.require_entry().safe

    def require_connected(self) -> dict:
        """The newest status of a running controller, or a 503 saying it is gone."""
        return self.require_connected_entry().safe

    def require_connected_entry(self) -> StatusEntry:
        """The newest status's entry of a running controller, or a 503 saying it is gone."""
        entry = self.require_entry()
        if entry.safe.get("controller_connected") is False:
            age = self.status_clock.age()
            since = "" if age is None else f" (no status for {age:.1f} s)"
            raise HTTPException(
                status_code=503,
                detail=f"the controller is gone{since}: it is restarting or not running; "
                "it comes back stopped and needs POST /api/v1/enable",
            )
        return entry

    def _per_request(self) -> dict:
        age = self.status_clock.age()
        return {
            "age_s": age,
            "fresh": age is not None and age <= FRESH_S,
            "lease_holder": self.lease.holder(self.clock()),
        }

    def state(self, status: dict) -> StateOut:
        """The state response for a status dict (the model; `state_json` is the fast path)."""
        return StateOut.model_validate({**status, **self._per_request()})

    def state_json(self, entry: StatusEntry) -> bytes:
        """The state response's JSON for a status entry: what `state(entry.safe)` serialises
        to, the status's part serialised once per status.

        Raises:
            pydantic.ValidationError: the status does not validate.
        """
        return state_body(entry.state_head(), **self._per_request())


def context_of(conn: HTTPConnection) -> ApiContext:
    """The `ApiContext` of the app serving this request or WebSocket."""
    return conn.app.state.cram


async def get_context(conn: HTTPConnection) -> ApiContext:
    """Dependency: the `ApiContext` (async: no thread-pool hop for a dict lookup)."""
    return context_of(conn)


Ctx = Annotated[ApiContext, Depends(get_context)]


async def client_id(
    x_client_id: Annotated[
        str,
        Header(
            alias="X-Client-Id",
            pattern=CLIENT_ID_PATTERN,
            description="who is calling (lease holder name); default 'api'",
        ),
    ] = DEFAULT_CLIENT_ID,
) -> str:
    """The caller's client id: the `X-Client-Id` header, 'api' without one."""
    return x_client_id


ClientId = Annotated[str, Depends(client_id)]


def require_enabled(ctx: ApiContext) -> dict:
    """The status, or a 409 when the controller would drop motion (stopped, drive lost), or
    a 503 when it is gone."""
    return require_enabled_entry(ctx).safe


def require_enabled_entry(ctx: ApiContext) -> StatusEntry:
    """The status's entry, or a 409 / 503 as `require_enabled`."""
    entry = ctx.require_connected_entry()
    s = entry.safe
    if not s.get("enabled", False):
        code = s.get("code")
        raise HTTPException(
            status_code=409,
            detail=f"the controller is not enabled (status {code}): "
            "POST /api/v1/enable first (after a stop or a drive loss)",
        )
    return entry
