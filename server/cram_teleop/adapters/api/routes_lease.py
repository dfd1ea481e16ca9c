"""`GET`, `POST` and `DELETE /lease`: the control lease, shared with the viser scene.

At most one client moves the arm. A mutating call from a client that does not hold the lease
takes an expiring one when nobody holds it (it lapses after the idle timeout), and gets a
409 naming the holder otherwise. `POST /lease` takes it until `DELETE /lease`. Stopping
never needs it.
"""

from __future__ import annotations

from fastapi import APIRouter

from cram_teleop.adapters.api.deps import ApiContext, ClientId, Ctx
from cram_teleop.adapters.api.models import LeaseOut, responses

router = APIRouter(tags=["lease"], responses=responses(401))


def lease_out(ctx: ApiContext, cid: str, released: bool | None = None) -> LeaseOut:
    now = ctx.clock()
    info = ctx.lease.info(now)
    return LeaseOut(
        holder=None if info is None else info.holder,
        yours=info is not None and info.holder == cid,
        expires_in_s=None
        if info is None or info.expires_at is None
        else max(0.0, info.expires_at - now),
        released=released,
    )


@router.get("/lease", response_model=LeaseOut)
async def get_lease(ctx: Ctx, cid: ClientId) -> LeaseOut:
    """Who holds the lease (null: nobody)."""
    return lease_out(ctx, cid)


@router.post("/lease", response_model=LeaseOut, responses=responses(409))
async def take_lease(ctx: Ctx, cid: ClientId) -> LeaseOut:
    """Take the lease for the caller (`X-Client-Id`) until it releases it; 409 if held."""
    ctx.lease.acquire(cid, ctx.clock(), expiring=False)
    return lease_out(ctx, cid)


@router.delete("/lease", response_model=LeaseOut)
async def release_lease(ctx: Ctx, cid: ClientId) -> LeaseOut:
    """Release the caller's lease (`released` false when it did not hold it)."""
    released = ctx.lease.release(cid, ctx.clock())
    return lease_out(ctx, cid, released)
