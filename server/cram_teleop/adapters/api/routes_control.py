"""`POST /stop` (latching, never needs the lease) and `POST /enable`."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from cram_teleop.adapters.api.deps import ClientId, Ctx
from cram_teleop.adapters.api.models import ControlOut, json_safe, responses
from cram_teleop.control.ports import CONTROLLER_LOST

CONFIRM_TIMEOUT_S = 1.0

router = APIRouter(tags=["control"], responses=responses(401))


def _control_out(s: dict) -> ControlOut:
    s = json_safe(s)
    return ControlOut(
        code=s.get("code"),
        mode=s.get("mode"),
        stop_latched=bool(s.get("stop_latched")),
        enabled=bool(s.get("enabled")),
        controller_connected=s.get("controller_connected") is not False,
    )


def _stopped_while_gone(s: dict | None) -> ControlOut:
    """The answer to a stop while the controller is gone: it will start in that stop."""
    mode = (s or {}).get("mode")
    return ControlOut(
        code=CONTROLLER_LOST,
        mode=mode,
        stop_latched=True,
        enabled=False,
        controller_connected=False,
    )


@router.post("/stop", response_model=ControlOut, responses=responses(504))
def stop(ctx: Ctx, cid: ClientId) -> ControlOut:
    """Latch the software stop: the arm holds where it is until POST /enable.

    Anyone with the token may stop, whoever holds the lease. Returns once the controller
    reports the stop latched (504 if a running controller does not within 1 s). While the
    controller is gone (crashed, restarting), answers at once with `controller_connected`
    false: a restarted controller starts stopped, and the stop is sent again to whichever
    controller comes back until it reports it latched.
    """
    ctx.client.stop(cid)
    current = ctx.client.status
    if current is None or current.get("controller_connected") is False:
        return _stopped_while_gone(current)
    s = ctx.client.wait_status(lambda s: bool(s.get("stop_latched")), CONFIRM_TIMEOUT_S)
    if s is None:
        current = ctx.client.status
        if current is None or current.get("controller_connected") is False:
            return _stopped_while_gone(current)  # it died while we waited
        raise HTTPException(
            status_code=504,
            detail=f"stop sent, but the controller did not confirm it within "
            f"{CONFIRM_TIMEOUT_S:g} s: is the controller process running?",
        )
    return _control_out(s)


@router.post("/enable", response_model=ControlOut, responses=responses(409, 503, 504))
def enable(ctx: Ctx, cid: ClientId) -> ControlOut:
    """Clear a latched stop or a drive loss (needs the lease); starts no motion.

    409 when another client holds the lease or the controller refuses (drive not connected).
    """
    before = ctx.require_connected()
    ctx.check_lease(cid)
    if before.get("enabled"):
        return _control_out(before)
    rejected0 = before.get("rejected", 0)
    ctx.client.enable(cid)
    s = ctx.client.wait_status(
        lambda s: bool(s.get("enabled")) or s.get("rejected", 0) > rejected0, CONFIRM_TIMEOUT_S
    )
    if s is None:
        raise HTTPException(
            status_code=504,
            detail=f"the controller did not enable within {CONFIRM_TIMEOUT_S:g} s",
        )
    if not s.get("enabled"):
        reason = s.get("last_rejection") or "enable refused"
        raise HTTPException(status_code=409, detail=f"the controller refused: {reason}")
    return _control_out(s)
