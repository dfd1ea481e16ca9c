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

* `GET /api/v1/state`: one `Authorization` header that the routes' own token check
  (`security.authorization_refusal`, all that their dependency `require_token` decides)
  accepts, a status whose state body validates. The query string is
  ignored, as the route does.
* `PUT /api/v1/target` without a query string (no `wait`): the same token, one
  `Content-Type: application/json` exactly, at most one `X-Client-Id` (validated by pydantic
  with `CLIENT_ID_PATTERN`, as the route's header parameter is), a body that `json.loads`
  reads (what FastAPI reads it with) and `Pose` validates, an enabled controller and the
  lease free or held by the caller.

The checks are the routes' own functions wherever one exists (the token check, the models,
`require_enabled_entry`, `check_lease`), not copies: a copy drifts (one compared the
header's raw bytes and let through a token the route refuses: with non-ASCII characters or
surrounding whitespace, which the route decodes as Latin-1 and strips).
The 202 body is `model_dump_json`, which is what FastAPI >= 0.130 renders a response model
with (before, `json.dumps`: `1e-05` where pydantic writes `0.00001`); pyproject requires it.

`tests/adapters/test_api_fast_path.py` checks that each answer is the route's, byte for byte.
It runs inside `BodyGuardMiddleware` (the body's size, deadline and JSON limits come first).

`EarlyState` gives the same answers earlier still, in the HTTP protocol itself
(`http_server.GuardedHttpToolsProtocol`), as soon as a request is parsed whole: no ASGI
task, scope, middleware or `send`. It takes the requests the fast path takes (minus some the
protocol leaves to the app: module doc of `http_server`), with the same functions (for PUT,
the body guard's JSON check first), and the protocol writes the headers uvicorn would write;
`tests/adapters/test_api_early_state.py` compares its answers, byte for byte, with the
routes' over a real socket.
"""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import HTTPException
from pydantic import Field, TypeAdapter, ValidationError
from starlette.types import ASGIApp, Receive, Scope, Send

from cram_teleop.adapters.api.deps import DEFAULT_CLIENT_ID, ApiContext, require_enabled_entry
from cram_teleop.adapters.api.jsonlimits import parse_json
from cram_teleop.adapters.api.models import CLIENT_ID_PATTERN, Pose
from cram_teleop.adapters.api.routes_target import not_waited
from cram_teleop.adapters.api.security import MAX_BODY_BYTES, authorization_refusal, replaying
from cram_teleop.control.lease import LeaseHeld

_CLIENT_ID = TypeAdapter(Annotated[str, Field(pattern=CLIENT_ID_PATTERN)])
"""The route's `X-Client-Id` check: pydantic's regex engine, whose `$` is the end of the
text (Python's `re` also matches it before a final newline: "ui\\n" would pass)."""
_JSON = b"application/json"


def _headers_once(headers: list[tuple[bytes, bytes]]) -> dict[bytes, bytes] | None:
    """The request's authorization, content-type and x-client-id headers, or None when one
    of them comes more than once (left to the route)."""
    found: dict[bytes, bytes] = {}
    for name, value in headers:
        if name in (b"authorization", b"content-type", b"x-client-id"):
            if name in found:
                return None
            found[name] = value
    return found


def _authorized(ctx: ApiContext, headers: dict[bytes, bytes]) -> bool:
    """Whether the routes' token check (`authorization_refusal`, what `require_token`
    runs) accepts the request's one Authorization header; when not, the route answers."""
    authorization = headers.get(b"authorization")
    if authorization is None:
        return False
    return authorization_refusal(authorization.decode("latin-1"), ctx.token) is None


def state_answer(ctx: ApiContext, headers: list[tuple[bytes, bytes]]) -> bytes | None:
    """The body of `GET /state`'s 200 for a request with these headers (lower-case names,
    as in an ASGI scope), or None when the route is to answer (a header repeated, not
    authorised, no status, a status that does not validate)."""
    once = _headers_once(headers)
    if once is None or not _authorized(ctx, once):
        return None
    entry = ctx.status_entry()
    if entry is None:
        return None
    try:
        return ctx.state_json(entry)
    except ValidationError:
        return None


def target_answer(
    ctx: ApiContext, headers: list[tuple[bytes, bytes]], document: object
) -> bytes | None:
    """`put_target`'s 202 body for a request with these headers and this parsed JSON body
    when every check passes (the target then sent), or None when the route is to answer
    (nothing done)."""
    once = _headers_once(headers)
    if once is None or once.get(b"content-type") != _JSON:
        return None
    if not _authorized(ctx, once):
        return None
    raw_cid = once.get(b"x-client-id")
    cid = DEFAULT_CLIENT_ID if raw_cid is None else raw_cid.decode("latin-1")
    if raw_cid is not None:
        try:
            _CLIENT_ID.validate_python(cid)
        except ValidationError:
            return None
    try:
        pose = Pose.model_validate(document)
    except (ValueError, ValidationError):
        return None
    try:
        status = require_enabled_entry(ctx).parsed
        ctx.check_lease(cid)
    except (HTTPException, LeaseHeld):
        return None
    target = pose.to_json()
    ctx.client.send_target(target, cid)
    return not_waited(target, status).model_dump_json(by_alias=True).encode()


class EarlyState:
    """`GET /state`'s 200 and `PUT /target`'s 202 as the HTTP protocol gives them, before
    any ASGI (module doc).

    Args:
        ctx: the API context the routes use.
        prefix: the API's path prefix (`/api/v1`).
        max_body_bytes: `BodyGuardMiddleware`'s limit for `PUT /target`'s body.

    Attributes:
        state_target: the request target of `GET /state` answered (no query), as bytes.
        target_target: that of `PUT /target` (no query: no `wait`).
        answered: how many requests have been answered here.
    """

    def __init__(self, ctx: ApiContext, prefix: str, max_body_bytes: int = MAX_BODY_BYTES) -> None:
        self.ctx = ctx
        self.state_target = (prefix + "/state").encode("ascii")
        self.target_target = (prefix + "/target").encode("ascii")
        self.max_body_bytes = max_body_bytes
        self.answered = 0

    def state(self, headers: list[tuple[bytes, bytes]]) -> bytes | None:
        """The 200's body for a `GET` of `state_target` with these headers (lower-case
        names, as uvicorn's scope has them), or None when the app is to answer."""
        body = state_answer(self.ctx, headers)
        if body is not None:
            self.answered += 1
        return body

    def target(self, headers: list[tuple[bytes, bytes]], body: bytes) -> bytes | None:
        """The 202's body for a `PUT` of `target_target` with these headers and this whole
        body (the target then sent), or None when the app is to answer (nothing done): also
        whenever `BodyGuardMiddleware` would not pass the body on as it is (too large, not
        UTF-8, beyond the JSON limits: its answer is then the app's)."""
        if len(body) > self.max_body_bytes:
            return None
        try:
            document = parse_json(body.decode("utf-8"))  # the body guard's own check
        except ValueError:  # UnicodeDecodeError, JsonLimitError, JSONDecodeError
            return None
        answer = target_answer(self.ctx, headers, document)
        if answer is not None:
            self.answered += 1
        return answer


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

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and not scope.get("root_path"):
            path, method = scope["path"], scope["method"]
            if path == self.state_path and method == "GET":
                body = state_answer(self.ctx, scope["headers"])
                if body is not None:
                    self.answered += 1
                    await _answer(send, 200, body)
                    return
            elif path == self.target_path and method == "PUT" and not scope["query_string"]:
                await self._target(scope, receive, send)
                return
        await self.app(scope, receive, send)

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
        try:
            document = json.loads(body)
        except ValueError:  # JSONDecodeError, UnicodeDecodeError too
            answer = None
        else:
            answer = target_answer(self.ctx, scope["headers"], document)
        if answer is not None:
            self.answered += 1
            await _answer(send, 202, answer)
            return
        await self.app(scope, replaying(body, receive), send)
