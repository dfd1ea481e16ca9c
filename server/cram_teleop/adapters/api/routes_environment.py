"""`GET`, `PUT` and `DELETE /environment`: the fixed obstacles the controller keeps clear of.

The environment in force is the controller client's (`ControllerPort.environment`: serve's
`--environment` at start-up, then each one the controller confirmed). A `PUT` takes the URDF
text as the body (`Content-Type: application/xml`, `text/xml` or `text/plain`, at most
`MAX_URDF_BYTES`, primitives only) and, in order: validates it (`parse_environment`, 422
naming the problem), checks the lease (409) and that the arm is not enabled (409: stop it
first), checks the commanded configuration against it (422 naming the pair nearer than the
security distance), sends it, and answers once the controller's status reports it in force
(`environment_version` incremented; 422 with its reason if it refused). Until then, and
after any refusal, the old environment stays in force.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from cram_teleop.adapters.api.deps import ApiContext, ClientId, Ctx
from cram_teleop.adapters.api.models import responses
from cram_teleop.core.collision import CollisionChecker
from cram_teleop.core.environment import (
    LoadedEnvironment,
    environment_json,
    parse_environment,
)
from cram_teleop.errors import InvalidInput

PATH = "/environment"
MAX_URDF_BYTES = 1024 * 1024
"""The largest environment URDF a PUT accepts (413 beyond)."""
URDF_MEDIA_TYPES = ("application/xml", "text/xml", "text/plain")
APPLY_TIMEOUT_S = 5.0
"""How long a PUT waits for the controller to report the new environment [s] (it builds the
pairs, 100 ms or more, in its own worker thread)."""
API_SOURCE = "api"

router = APIRouter(tags=["environment"], responses=responses(401))


class PoseModel(BaseModel):
    position: list[float] = Field(description="[m], base frame {1}")
    wxyz: list[float] = Field(description="unit quaternion (w, x, y, z)")


class ObstacleOut(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(description="the URDF link's name (`link_i` when it has several)")
    type: Literal["box", "cylinder", "sphere", "mesh"]
    size: list[float] = Field(
        description="box [x, y, z] edge lengths, cylinder [radius, length], sphere [radius] "
        "[m]; mesh [scale_x, scale_y, scale_z]"
    )
    pose: PoseModel = Field(description="the shape's frame in {1}; a cylinder's axis is its z")


class InspectionPointOut(BaseModel):
    name: str
    position: list[float] = Field(description="[m], base frame {1}")


class EnvironmentOut(BaseModel):
    name: str | None = Field(description="the environment's name; null: none loaded")
    source: str | None = Field(description="its file's name, or 'api'; null: none loaded")
    obstacles: list[ObstacleOut]
    inspection_points: list[InspectionPointOut]


def _invalid(message: str) -> RequestValidationError:
    return RequestValidationError([{"loc": ("body",), "msg": message, "type": "value_error"}])


async def _urdf_text(request: Request) -> str:
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media not in URDF_MEDIA_TYPES:
        raise HTTPException(
            status_code=415,
            detail=f"Content-Type {media or 'none'!r}: send the URDF text as "
            + ", ".join(URDF_MEDIA_TYPES),
        )
    body = await request.body()  # at most MAX_URDF_BYTES (BodyGuardMiddleware)
    try:
        return body.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _invalid(f"the URDF is not UTF-8 text (byte {exc.start})") from None


def _check_stopped(ctx: ApiContext, cid: str) -> dict:
    """The lease (409), then a connected controller (503) that is not enabled (409)."""
    ctx.check_lease(cid)
    s = ctx.require_connected()
    if s.get("enabled"):
        raise HTTPException(
            status_code=409,
            detail="the arm is enabled: POST /api/v1/stop first (the environment changes "
            "only while the arm is stopped)",
        )
    return s


def _check_configuration(ctx: ApiContext, loaded: LoadedEnvironment, status: dict) -> None:
    """422 when the commanded configuration is nearer than d_s to the new environment (or
    an obstacle has a robot link's name, or goes through the rail)."""
    if ctx.robot is None:
        return
    config = ctx.client.get_config(timeout=1.0) or {}
    d_s = config.get("security_distance_m", 0.0)
    try:
        checker = CollisionChecker(ctx.robot, loaded.environment, urdf_path=ctx.urdf_path)
        q = np.asarray(status.get("q_command"), dtype=float)
        checker.check_start(q, float(d_s) if isinstance(d_s, int | float) else 0.0)
    except InvalidInput as exc:
        raise _invalid(f"the current configuration: {exc}") from None


def _replace(ctx: ApiContext, cid: str, loaded: LoadedEnvironment | None, urdf: str | None):
    before = ctx.require_status()
    version0 = before.get("environment_version", 0)
    rejected0 = before.get("rejected", 0)
    ctx.client.send_environment(loaded, urdf, cid)
    s = ctx.client.wait_status(
        lambda s: s.get("environment_version", 0) > version0 or s.get("rejected", 0) > rejected0,
        APPLY_TIMEOUT_S,
    )
    if s is None:
        raise HTTPException(
            status_code=504,
            detail="the controller did not report the new environment within "
            f"{APPLY_TIMEOUT_S:g} s; a slow controller may still put it in force: GET "
            "/api/v1/environment shows the one in force",
        )
    if s.get("environment_version", 0) <= version0:
        raise _invalid(str(s.get("last_rejection") or "the controller refused the environment"))
    # in force now: the client made it its `environment` on this very status
    return EnvironmentOut.model_validate(environment_json(loaded))


@router.get(PATH, response_model=EnvironmentOut)
def get_environment(ctx: Ctx) -> EnvironmentOut:
    """The environment in force: name, source, every obstacle's type, size and pose, the
    inspection points; `{"name": null, "obstacles": [], ...}` without one."""
    return EnvironmentOut.model_validate(environment_json(ctx.client.environment))


@router.put(
    PATH,
    response_model=EnvironmentOut,
    responses=responses(409, 413, 415, 422, 503, 504),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {m: {"schema": {"type": "string"}} for m in URDF_MEDIA_TYPES},
        }
    },
)
async def put_environment(request: Request, ctx: Ctx, cid: ClientId) -> EnvironmentOut:
    """Replace the environment by the URDF in the body (primitives only, at most 1 MiB).

    Needs the lease and the arm stopped (not enabled). 422 names what is wrong (malformed
    XML, a moving joint, a mesh, a non-finite or non-positive size, the current
    configuration nearer than the security distance); the old environment then stays in
    force. Answers once the controller reports the new one.
    """
    text = await _urdf_text(request)
    return await run_in_threadpool(_put, ctx, cid, text)


def _put(ctx: ApiContext, cid: str, text: str) -> EnvironmentOut:
    try:
        environment = parse_environment(text, source="environment", allow_meshes=False)
    except InvalidInput as exc:
        raise _invalid(str(exc)) from None
    loaded = LoadedEnvironment(environment, API_SOURCE)
    status = _check_stopped(ctx, cid)
    _check_configuration(ctx, loaded, status)
    return _replace(ctx, cid, loaded, text)


@router.delete(PATH, response_model=EnvironmentOut, responses=responses(409, 422, 503, 504))
def delete_environment(ctx: Ctx, cid: ClientId) -> EnvironmentOut:
    """Remove the environment (no obstacles, no clearance constraint). Needs the lease and
    the arm stopped; answers once the controller reports it."""
    _check_stopped(ctx, cid)
    return _replace(ctx, cid, None, None)
