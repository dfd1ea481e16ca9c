"""`GET /health`: liveness for Docker and load balancers (no token)."""

from __future__ import annotations

from fastapi import APIRouter

from cram_teleop import __version__
from cram_teleop.adapters.api.deps import FRESH_S, Ctx
from cram_teleop.adapters.api.models import HealthOut

router = APIRouter(tags=["health"])


@router.get("/health", response_model=HealthOut, summary="Liveness (no token needed)")
async def health(ctx: Ctx) -> HealthOut:
    """Always 200 while the web process runs; `controller` says whether a controller status
    arrived within the last 0.5 s, `drive_connected` whether the controller sees the drive."""
    age = ctx.status_clock.age()
    status = ctx.status()
    fresh = age is not None and age <= FRESH_S
    return HealthOut(
        controller=fresh,
        drive_connected=bool(fresh and status and status.get("drive_connected")),
        code=status.get("code") if status else None,
        version=__version__,
    )
