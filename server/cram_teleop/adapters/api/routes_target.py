"""`PUT /target`: an absolute end-effector pose target, optionally awaited."""

from __future__ import annotations

import math
import time
from typing import Annotated

from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool

from cram_teleop.adapters.api.deps import ClientId, Ctx, require_enabled
from cram_teleop.adapters.api.models import Pose, TargetResult, json_safe, responses

MAX_WAIT_S = 30.0
POSE_MATCH_TOL = 1e-9  # the controller re-normalises the quaternion: allow a few ulps
TOLERANCE_QUERY_TIMEOUT_S = 0.5
DEFAULT_CONVERGED_POSITION_M = 5e-4  # ControllerConfig's defaults
DEFAULT_CONVERGED_ROTATION_RAD = math.radians(0.5)

router = APIRouter(tags=["motion"], responses=responses(401))


def same_pose(a: dict | None, b: dict, tol: float = POSE_MATCH_TOL) -> bool:
    """Whether two `{"position", "wxyz"}` dicts are the same pose (within `tol`)."""
    if not a:
        return False
    try:
        pairs = [*zip(a["position"], b["position"], strict=True)]
        pairs += [*zip(a["wxyz"], b["wxyz"], strict=True)]
        return all(math.isclose(x, y, rel_tol=0.0, abs_tol=tol) for x, y in pairs)
    except (KeyError, TypeError, ValueError):
        return False


def _tolerances(ctx) -> tuple[float, float]:
    """The controller's convergence thresholds ([m], [rad]), or its defaults."""
    config = ctx.client.get_config(timeout=TOLERANCE_QUERY_TIMEOUT_S) or {}
    return (
        float(config.get("converged_position_m", DEFAULT_CONVERGED_POSITION_M)),
        float(config.get("converged_rotation_rad", DEFAULT_CONVERGED_ROTATION_RAD)),
    )


def _within(s: dict, tol_p: float, tol_r: float) -> bool:
    """Errors inside the thresholds, whatever the code (near a singularity the controller
    reports NEAR_SINGULAR even on target)."""
    e_p, e_r = s.get("error_position"), s.get("error_rotation")
    if not isinstance(e_p, int | float) or not isinstance(e_r, int | float):
        return False
    return e_p <= tol_p and e_r <= tol_r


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

    Reached means the status says CONVERGED for this target, or its errors are within the
    controller's `converged_position_m` / `converged_rotation_rad`. An unreachable target is
    accepted: the controller gets as close as it can, and with
    `wait=true` the answer says `"reached": false` at the timeout. The wait ends early when
    the arm is stopped, the drive is lost, or another target or a jog supersedes this one.
    202 without `wait`, 200 with it.
    """
    status = require_enabled(ctx)
    ctx.check_lease(cid)
    target = pose.to_json()
    ctx.client.send_target(target, cid)
    if not wait:
        return TargetResult(
            target=target,
            reached=None,
            reason="not_waited",
            code=status.get("code"),
            error_position=None,
            error_rotation=None,
            elapsed_s=0.0,
        )
    response.status_code = 200
    t0 = time.monotonic()
    tol_p, tol_r = await run_in_threadpool(_tolerances, ctx)
    state = {"seen": False, "reason": "timeout"}

    def finished(s: dict) -> bool:
        if s.get("stop_latched"):
            state["reason"] = "stopped"
            return True
        if not s.get("enabled", True):
            state["reason"] = "drive_lost"
            return True
        if same_pose(s.get("target"), target):
            state["seen"] = True
            if s.get("code") == "CONVERGED" or _within(s, tol_p, tol_r):
                state["reason"] = "converged"
                return True
        elif state["seen"]:
            state["reason"] = "superseded"
            return True
        return False

    final = await run_in_threadpool(ctx.client.wait_status, finished, timeout)
    if final is None:
        state["reason"] = "timeout"
        final = ctx.client.status or {}
    final = json_safe(final)
    on_target = same_pose(final.get("target"), target)
    return TargetResult(
        target=target,
        reached=state["reason"] == "converged",
        reason=state["reason"],
        code=final.get("code"),
        error_position=final.get("error_position") if on_target else None,
        error_rotation=final.get("error_rotation") if on_target else None,
        elapsed_s=time.monotonic() - t0,
    )
