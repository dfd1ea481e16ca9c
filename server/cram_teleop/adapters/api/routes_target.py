"""`PUT /target`: an absolute end-effector pose target, optionally awaited."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool

from cram_teleop.adapters.api.deps import ClientId, Ctx, require_enabled_entry
from cram_teleop.adapters.api.models import (
    Pose,
    StatusOut,
    TargetResult,
    json_safe,
    parse_status,
    responses,
)
from cram_teleop.adapters.ctrl_bus import same_pose
from cram_teleop.control.status import Activity, Condition

MAX_WAIT_S = 30.0

router = APIRouter(tags=["motion"], responses=responses(401))


def _on_target(s: StatusOut, target: dict) -> bool:
    """Whether the status is tracking `target`."""
    return s.target is not None and same_pose(s.target.model_dump(), target)


@router.put(
    "/target",
    response_model=TargetResult,
    status_code=202,
    responses={
        200: {"model": TargetResult, "description": "awaited (wait=true): reached or not"},
        **responses(400, 409, 413, 422, 503),
    },
)
async def put_target(
    pose: Pose,
    ctx: Ctx,
    cid: ClientId,
    response: Response,
    wait: Annotated[
        bool, Query(description="return only when converged on this target, or at timeout")
    ] = False,
    timeout: Annotated[
        float,
        Query(gt=0.0, le=MAX_WAIT_S, allow_inf_nan=False, description="wait at most this [s]"),
    ] = 10.0,
) -> TargetResult:
    """Track `pose` (metres, base frame {1}; the quaternion is normalised).

    Reached means the controller's activity is CONVERGED for this target: settled, with
    both errors within `converged_position_m` / `converged_rotation_rad` and the command at
    rest for `settle_time_s` (errors within tolerance alone are not enough: the command may
    still be moving). An unreachable target is accepted: the controller gets as close as it
    can, and once the error has stopped decreasing for `stall_time_s` it gives up and
    brakes to rest; the answer is then `"reached": false, "reason": "unreachable"`, or
    `"blocked"` when an obstacle held it back (a target inside or behind a wall, with an
    environment loaded: the arm gets as close as the space allows). The
    wait also ends early when the arm is stopped, the drive is lost, or another target or
    a jog supersedes this one. 202 without `wait`, 200 with it.
    """
    status = require_enabled_entry(ctx).parsed
    ctx.check_lease(cid)
    target = pose.to_json()
    ctx.client.send_target(target, cid)
    if not wait:
        return not_waited(target, status)
    response.status_code = 200
    t0 = time.monotonic()
    state = {"seen": False, "reason": "timeout"}

    def finished(d: dict) -> bool:
        s = parse_status(json_safe(d))
        if s is None:
            return False  # not a status this version reads: wait for the next
        if s.stop_latched:
            state["reason"] = "stopped"
            return True
        if not s.enabled:
            state["reason"] = "drive_lost"
            return True
        if _on_target(s, target):
            state["seen"] = True
            if s.activity is Activity.CONVERGED:
                state["reason"] = "converged"
                return True
            if s.activity is Activity.UNREACHABLE:
                # given up while the velocity damper held the arm back: a wall in the way
                blocked = Condition.NEAR_COLLISION in s.conditions
                state["reason"] = "blocked" if blocked else "unreachable"
                return True
        elif state["seen"]:
            state["reason"] = "superseded"
            return True
        return False

    final = await run_in_threadpool(ctx.client.wait_status, finished, timeout)
    if final is None:
        state["reason"] = "timeout"
        final = ctx.client.status
    last = None if final is None else parse_status(json_safe(final))
    on_target = last is not None and _on_target(last, target)
    return TargetResult(
        target=target,
        reached=state["reason"] == "converged",
        reason=state["reason"],
        code=None if last is None else last.code,
        error_position=last.error_position if on_target else None,
        error_rotation=last.error_rotation if on_target else None,
        elapsed_s=time.monotonic() - t0,
    )


def not_waited(target: dict, status) -> TargetResult:
    """The 202 of a target sent without `wait`: the code of the status it was sent under
    (`status`: the parsed status, or None). The fast path answers with it too."""
    return TargetResult(
        target=target,
        reached=None,
        reason="not_waited",
        code=None if status is None else status.code,
        error_position=None,
        error_rotation=None,
        elapsed_s=0.0,
    )
