"""The ordinary success of `GET /state` and `PUT /target` answered before FastAPI's routing.

These two are what a client polls and streams (hundreds a second). FastAPI's own work per
request (its exception and exit-stack middleware, the route table, the dependency solver,
the response class) costs more than the routes themselves. `FastPathMiddleware` answers the
plain, successful form of each directly, with the same checks and the same bytes; every
other request, and every request any check would refuse, goes on to FastAPI unchanged, so
that each error (401, 409, 422, 503, ...) is produced by the route and its dependencies,
exactly as without the fast path. Nothing has been done for a request when it is passed on:
the only side effects (the lease taken, the target sent) follow the last check.

Taken by the fast path (a subset of what the routes accept; the rest is the routes'):

* `GET /api/v1/state`: one `Authorization` header that the routes' own dependency
  (`require_token`) accepts, a status whose state body validates. The query string is
  ignored, as the route does.
* `PUT /api/v1/target` without a query string (no `wait`): the same token, one
  `Content-Type: application/json` exactly, at most one `X-Client-Id` (validated by pydantic
  with `CLIENT_ID_PATTERN`, as the route's header parameter is), a body that `json.loads`
  reads (what FastAPI reads it with) and `Pose` validates, an enabled controller and the
  lease free or held by the caller.

The checks are the routes' own functions wherever one exists (the token dependency, the
models, `require_enabled_entry`, `check_lease`), not copies: a copy drifts (one compared the
header's raw bytes and let through a token the route refuses: with non-ASCII characters or
surrounding whitespace, which the route decodes as Latin-1 and strips).
The 202 body is `model_dump_json`, which is what FastAPI >= 0.130 renders a response model
with (before, `json.dumps`: `1e-05` where pydantic writes `0.00001`); pyproject requires it.

`tests/adapters/test_api_fast_path.py` checks that each answer is the route's, byte for byte.
It runs inside `BodyGuardMiddleware` (the body's size, deadline and JSON limits come first).
"""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import HTTPException
from pydantic import Field, TypeAdapter, ValidationError
from starlette.requests import Request
from starlette.types import ASGIApp, Receive, Scope, Send

from cram_teleop.adapters.api.deps import DEFAULT_CLIENT_ID, ApiContext, require_enabled_entry
from cram_teleop.adapters.api.models import CLIENT_ID_PATTERN, Pose
from cram_teleop.adapters.api.routes_target import not_waited
from cram_teleop.adapters.api.security import replaying, require_token
from cram_teleop.control.lease import LeaseHeld

_CLIENT_ID = TypeAdapter(Annotated[str, Field(pattern=CLIENT_ID_PATTERN)])
"""The route's `X-Client-Id` check: pydantic's regex engine, whose `$` is the end of the
text (Python's `re` also matches it before a final newline: "ui\\n" would pass)."""
_JSON = b"application/json"


def _headers_once(scope: Scope) -> dict[bytes, bytes] | None:
    """The request's authorization, content-type and x-client-id headers, or None when one
    of them comes more than once (left to the route)."""
    found: dict[bytes, bytes] = {}
    for name, value in scope["headers"]:
        if name in (b"authorization", b"content-type", b"x-client-id"):
            if name in found:
                return None
            found[name] = value
    return found


async def _answer(send: Send, status: int, body: bytes) -> None:
    """A JSON response with the headers Starlette's `Response` gives it."""
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-length", str(len(body)).encode()),
                (b"content-type", _JSON),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class FastPathMiddleware:
    """Pure ASGI middleware: the fast path of `GET /state` and `PUT /target` (module doc).

    Args:
        app: the rest of the application (FastAPI's exception middleware and router).
        ctx: the API context the routes use.
        prefix: the API's path prefix (`/api/v1`).

    Attributes:
        answered: how many requests the fast path has answered (the rest went on).
    """

    def __init__(self, app: ASGIApp, ctx: ApiContext, prefix: str) -> None:
        self.app = app
        self.ctx = ctx
        self.state_path = prefix + "/state"
        self.target_path = prefix + "/target"
        self.answered = 0

    @staticmethod
    async def _authorized(scope: Scope, headers: dict[bytes, bytes]) -> bool:
        """Whether the routes' token dependency accepts the request (it raises a 401 when
        not: the route is then to answer)."""
        if b"authorization" not in headers:
            return False
        try:
            await require_token(Request(scope))
        except HTTPException:
            return False
        return True

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and not scope.get("root_path"):
            path, method = scope["path"], scope["method"]
            if path == self.state_path and method == "GET":
                body = await self._state(scope)
                if body is not None:
                    self.answered += 1
                    await _answer(send, 200, body)
                    return
            elif path == self.target_path and method == "PUT" and not scope["query_string"]:
                await self._target(scope, receive, send)
                return
        await self.app(scope, receive, send)

    async def _state(self, scope: Scope) -> bytes | None:
        """The state body, or None when the route is to answer."""
        headers = _headers_once(scope)
        if headers is None or not await self._authorized(scope, headers):
            return None
        entry = self.ctx.status_entry()
        if entry is None:
            return None
        try:
            return self.ctx.state_json(entry)
        except ValidationError:
            return None

    async def _target(self, scope: Scope, receive: Receive, send: Send) -> None:
        chunks: list[bytes] = []
        while True:  # BodyGuardMiddleware has read it already: one message, in memory
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        answer = await self._try_target(scope, body)
        if answer is not None:
            self.answered += 1
            await _answer(send, 202, answer)
            return
        await self.app(scope, replaying(body, receive), send)

    async def _try_target(self, scope: Scope, body: bytes) -> bytes | None:
        """`put_target`'s 202 body when every check passes (the target then sent), or None
        when the route is to answer (nothing done)."""
        headers = _headers_once(scope)
        if headers is None or headers.get(b"content-type") != _JSON:
            return None
        if not await self._authorized(scope, headers):
            return None
        raw_cid = headers.get(b"x-client-id")
        cid = DEFAULT_CLIENT_ID if raw_cid is None else raw_cid.decode("latin-1")
        if raw_cid is not None:
            try:
                _CLIENT_ID.validate_python(cid)
            except ValidationError:
                return None
        try:
            pose = Pose.model_validate(json.loads(body))
        except (ValueError, ValidationError):  # JSONDecodeError, UnicodeDecodeError too
            return None
        ctx = self.ctx
        try:
            status = require_enabled_entry(ctx).parsed
            ctx.check_lease(cid)
        except (HTTPException, LeaseHeld):
            return None
        target = pose.to_json()
        ctx.client.send_target(target, cid)
        return not_waited(target, status).model_dump_json(by_alias=True).encode()
