"""Error responses: one JSON shape, never a non-finite number echoed back.

FastAPI's default 422 handler echoes the offending input; with `NaN` in the body that makes
the response itself invalid JSON and turns the 422 into a 500. These handlers report each
issue's location, message and type only.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from cram_teleop.control.lease import LeaseHeld


def _loc(loc: Iterable[Any]) -> list[str | int]:
    return [p if isinstance(p, int) and not isinstance(p, bool) else str(p) for p in loc]


def issues(errors: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """pydantic/FastAPI error dicts reduced to {loc, msg, type} (no input, no context)."""
    out = []
    for err in errors:
        msg = str(err.get("msg", "invalid"))
        kind = str(err.get("type", "value_error"))
        loc = _loc(err.get("loc", ()))
        if kind == "json_invalid":
            reason = (err.get("ctx") or {}).get("error")
            at = f" at character {loc[1]}" if len(loc) > 1 and isinstance(loc[1], int) else ""
            msg = f"malformed JSON{at}: {reason}" if reason else f"malformed JSON{at}"
            loc = loc[:1]
        out.append({"loc": loc, "msg": msg, "type": kind})
    return out


def one_line(items: Iterable[Mapping[str, Any]]) -> str:
    """`position.0: Input should be a finite number; wxyz: ...` (the 'body' prefix dropped)."""
    parts = []
    for item in items:
        loc = list(item["loc"])
        if loc and loc[0] in ("body", "query", "header", "path"):
            where = ".".join(str(p) for p in loc[1:]) or str(loc[0])
            if loc[0] != "body":
                where = f"{loc[0]} {where}"
        else:
            where = ".".join(str(p) for p in loc) or "message"
        parts.append(f"{where}: {item['msg']}")
    return "; ".join(parts)


async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    items = issues(exc.errors())
    return JSONResponse(status_code=422, content={"detail": items, "message": one_line(items)})


async def lease_held(request: Request, exc: LeaseHeld) -> JSONResponse:
    return JSONResponse(status_code=409, content={"detail": str(exc), "holder": exc.holder})


def install(app: FastAPI) -> None:
    """Register the handlers on `app`."""
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(LeaseHeld, lease_held)
