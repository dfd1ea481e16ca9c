"""`POST /jog/twist` and `POST /jog/joints`: hold-to-run velocities (at most 1 s each)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.exceptions import RequestValidationError

from cram_teleop.adapters.api.deps import ClientId, Ctx, require_enabled
from cram_teleop.adapters.api.models import Accepted, JointJogIn, TwistJogIn, responses

router = APIRouter(prefix="/jog", tags=["motion"], responses=responses(401))


def check_joint_velocity(velocity: list[float] | dict[str, float], n: int) -> None:
    """A joint jog names each of the n joints once (list) or valid indices (object).

    Raises:
        RequestValidationError: a 422 naming `velocity`.
    """
    if isinstance(velocity, list):
        if len(velocity) != n:
            msg = f"expected {n} values (one per joint), got {len(velocity)}"
            raise RequestValidationError(
                [{"loc": ("body", "velocity"), "msg": msg, "type": "value_error"}]
            )
        return
    for key in velocity:
        if not 0 <= int(key) < n:
            msg = f"joint index {key} out of range 0..{n - 1}"
            raise RequestValidationError(
                [{"loc": ("body", "velocity", key), "msg": msg, "type": "value_error"}]
            )


@router.post(
    "/twist", response_model=Accepted, status_code=202, responses=responses(400, 409, 413, 422, 503)
)
async def jog_twist(jog: TwistJogIn, ctx: Ctx, cid: ClientId) -> Accepted:
    """Move the end effector at `linear` [m/s] and `angular` [rad/s] for `duration` [s]
    (at most 1 s; send again to keep moving). The controller bounds the speed by its limits."""
    require_enabled(ctx)
    ctx.check_lease(cid)
    ctx.client.send_twist(jog.to_json(), cid)
    return Accepted(duration=jog.duration)


@router.post(
    "/joints",
    response_model=Accepted,
    status_code=202,
    responses=responses(400, 409, 413, 422, 503),
)
async def jog_joints(jog: JointJogIn, ctx: Ctx, cid: ClientId) -> Accepted:
    """Move joints at `velocity` [m/s or rad/s] for `duration` [s] (at most 1 s)."""
    check_joint_velocity(jog.velocity, ctx.n_joints)
    require_enabled(ctx)
    ctx.check_lease(cid)
    ctx.client.send_joint_jog(jog.to_json(), cid)
    return Accepted(duration=jog.duration)
