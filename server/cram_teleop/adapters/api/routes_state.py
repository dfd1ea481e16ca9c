"""`GET /state` (the controller's newest status) and `GET /info` (the robot and the server)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, Response
from pydantic import ValidationError

from cram_teleop import __version__
from cram_teleop.adapters.api.deps import Ctx, context_of
from cram_teleop.adapters.api.models import InfoOut, StateOut, responses

API_PREFIX = "/api/v1"

router = APIRouter(tags=["state"], responses=responses(401))


@router.get("/state", response_model=StateOut, responses=responses(503))
async def get_state(request: Request) -> Response:
    """Commanded and measured joints, the end-effector pose, the target, every measure and
    lambda, the errors, status code and mode, drive connection, loop rate and tick count."""
    ctx = context_of(request)  # not the `Ctx` dependency: one fewer to solve per request
    entry = ctx.require_entry()
    try:  # the body as `StateOut` serialises it, the status's part built once per status
        return Response(content=ctx.state_json(entry), media_type="application/json")
    except ValidationError as exc:
        raise HTTPException(
            status_code=503,
            detail=f"malformed status from the controller: {exc.error_count()} "
            "issue(s); are the controller and the web process the same version?",
        ) from None


@router.get("/info", response_model=InfoOut)
async def get_info(ctx: Ctx) -> InfoOut:
    """The robot's joints, the viser scene URL (null when headless), the API version."""
    return InfoOut(
        version=__version__,
        n_joints=ctx.n_joints,
        joint_names=list(ctx.joint_names),
        viser_url=ctx.viser_url,
        api_prefix=API_PREFIX,
    )
