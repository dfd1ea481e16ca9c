"""`GET /config` and `PATCH /config`: the controller's tunables, validated as a whole.

The bodies are generated from the table of tunables (`adapters/api/config_model.py`);
`build_router()` builds the routes with models generated from the table as it is then
(`router` is the one built at import).
"""

import logging
import re
from collections.abc import Callable

from fastapi import APIRouter, HTTPException
from fastapi.exceptions import RequestValidationError

from cram_teleop.adapters.api.config_model import (
    ConfigOut,
    ConfigOutBase,
    ConfigPatch,
    ConfigPatchBase,
    config_out_model,
    config_patch_model,
)
from cram_teleop.adapters.api.deps import ClientId, Ctx
from cram_teleop.adapters.api.models import responses
from cram_teleop.control.config import ControllerConfig
from cram_teleop.core.robot import Robot
from cram_teleop.errors import InvalidInput

log = logging.getLogger(__name__)

CONFIG_QUERY_TIMEOUT_S = 1.0
APPLY_TIMEOUT_S = 2.0
_FIELD = re.compile(r"^(?:config: )?(?:IKParams\.)?([A-Za-z_]+)")


def config_validator(robot: Robot) -> Callable[[dict, dict], None]:
    """A check of `patch` applied to the controller's `current` config (its `to_json`).

    The configuration is rebuilt from the robot and the current values (the caps fixed at
    the controller's start-up included), then patched by `ControllerConfig.patched`, the
    very check the controller applies: the patch is judged exactly as the controller will
    judge it, derived limits and IK parameters included.

    Raises (from the returned function):
        InvalidInput: the patched configuration is invalid; the message names the field.
    """

    def validate(current: dict, patch: dict) -> None:
        try:
            full = ControllerConfig.from_json(robot, current)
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


def build_router(
    patch_model: type[ConfigPatchBase] | None = None, out_model: type[ConfigOutBase] | None = None
) -> APIRouter:
    """The config routes, with bodies generated from the table now unless given."""
    # Not postponed annotations (this module has no `from __future__ import annotations`):
    # FastAPI reads the body type of the closure below, a local.
    ConfigIn = patch_model or config_patch_model()
    Out = out_model or config_out_model()
    router = APIRouter(tags=["config"], responses=responses(401))

    @router.get("/config", response_model=Out, responses=responses(503))
    def get_config(ctx: Ctx) -> Out:
        """The controller's configuration (flat: the IK parameters next to the limits)."""
        return Out.from_controller(_current(ctx))

    @router.patch("/config", response_model=Out, responses=responses(400, 409, 413, 422, 503, 504))
    def patch_config(patch: ConfigIn, ctx: Ctx, cid: ClientId) -> Out:
        """Change some of lambda_max, threshold (H_0), null_space_rate, damping, W, the limits...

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
            return Out.from_controller(current)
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
                detail="the controller did not apply the configuration within "
                f"{APPLY_TIMEOUT_S:g} s",
            )
        if s.get("config_version", 0) <= version0:
            raise _invalid(str(s.get("last_rejection") or "configuration refused"), changes)
        return Out.from_controller(_current(ctx))

    return router


router = build_router(ConfigPatch, ConfigOut)
