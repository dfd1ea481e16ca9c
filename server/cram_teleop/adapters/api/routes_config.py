"""`GET /config` and `PATCH /config`: the controller's tunables, validated as a whole."""

from __future__ import annotations

import logging
import re
from collections.abc import Callable

from fastapi import APIRouter, HTTPException
from fastapi.exceptions import RequestValidationError

from cram_teleop.adapters.api.deps import ClientId, Ctx
from cram_teleop.adapters.api.models import ConfigOut, ConfigPatch, responses
from cram_teleop.control.config import ControllerConfig
from cram_teleop.core.robot import Robot
from cram_teleop.errors import InvalidInput

log = logging.getLogger(__name__)

CONFIG_QUERY_TIMEOUT_S = 1.0
APPLY_TIMEOUT_S = 2.0
_FIELD = re.compile(r"^(?:config: )?(?:IKParams\.)?([A-Za-z_]+)")

router = APIRouter(tags=["config"], responses=responses(401))


def config_validator(robot: Robot) -> Callable[[dict, dict], None]:
    """A check of `patch` applied to the controller's `current` config (its `to_json`).

    The configuration is rebuilt from the robot's drive limits and the current values, then
    patched, so the patch is judged exactly as the controller will judge it.

    Raises (from the returned function):
        InvalidInput: the patched configuration is invalid; the message names the field.
    """

    def validate(current: dict, patch: dict) -> None:
        try:
            base = ControllerConfig.from_robot(robot, rate_hz=current["rate_hz"])
            full = base.patched({k: v for k, v in current.items() if k != "rate_hz"})
        except (InvalidInput, KeyError, TypeError) as exc:  # a controller with another robot
            log.warning("cannot rebuild the controller's configuration (%s); not pre-checking", exc)
            return
        full.patched(patch)

    return validate


def _invalid(message: str, patch: dict) -> RequestValidationError:
    m = _FIELD.match(message)
    name = m.group(1) if m else None
    loc = ("body", name) if name in patch else ("body",)
    return RequestValidationError([{"loc": loc, "msg": message, "type": "value_error"}])


def _current(ctx) -> dict:
    config = ctx.client.get_config(timeout=CONFIG_QUERY_TIMEOUT_S)
    if config is None:
        raise HTTPException(
            status_code=503,
            detail="the controller did not answer the configuration query: is it running?",
        )
    return config


@router.get("/config", response_model=ConfigOut, responses=responses(503))
def get_config(ctx: Ctx) -> ConfigOut:
    """The controller's configuration (flat: the IK parameters next to the limits)."""
    return ConfigOut.from_controller(_current(ctx))


@router.patch(
    "/config", response_model=ConfigOut, responses=responses(400, 409, 413, 422, 503, 504)
)
def patch_config(patch: ConfigPatch, ctx: Ctx, cid: ClientId) -> ConfigOut:
    """Change some of lambda_max, threshold (H_0), alpha, damping, W, the limits, the rate...

    The whole patched configuration is validated before anything is sent (422 naming the
    field); then the call waits until the controller applied it (its `config_version` in
    the status increments) and returns the new configuration. Needs the lease.
    """
    changes = patch.to_patch()
    current = _current(ctx)
    if ctx.validate_config is not None:
        try:
            ctx.validate_config(current, changes)
        except InvalidInput as exc:
            raise _invalid(str(exc), changes) from None
    ctx.check_lease(cid)
    if not changes:
        return ConfigOut.from_controller(current)
    before = ctx.require_status()
    version0 = before.get("config_version", 0)
    rejected0 = before.get("rejected", 0)
    ctx.client.configure(changes, cid)
    s = ctx.client.wait_status(
        lambda s: s.get("config_version", 0) > version0 or s.get("rejected", 0) > rejected0,
        APPLY_TIMEOUT_S,
    )
    if s is None:
        raise HTTPException(
            status_code=504,
            detail=f"the controller did not apply the configuration within {APPLY_TIMEOUT_S:g} s",
        )
    if s.get("config_version", 0) <= version0:
        raise _invalid(str(s.get("last_rejection") or "configuration refused"), changes)
    return ConfigOut.from_controller(_current(ctx))
