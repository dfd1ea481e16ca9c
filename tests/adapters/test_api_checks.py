"""Two checks the API runs on every request, against independent references.

* `authorization_refusal` (what `require_token` and the fast path decide) accepts exactly
  what FastAPI's own `HTTPBearer` parses as a bearer credential equal to the token.
* `parse_json`'s depth limit, which skips its walk when the text has no more brackets than
  the limit, refuses exactly the texts nested deeper than the limit.
"""

from __future__ import annotations

import asyncio
import json

import pytest
from fastapi.security import HTTPBearer
from starlette.requests import Request

from cram_teleop.adapters.api.jsonlimits import JsonLimitError, parse_json
from cram_teleop.adapters.api.security import authorization_refusal

TOKEN = "s3cret-T0ken"
SPELLINGS = [
    None,
    "",
    f"Bearer {TOKEN}",
    f"bearer {TOKEN}",
    f"BEARER {TOKEN}",
    f"Bearer  {TOKEN}",
    f"Bearer {TOKEN}  ",
    f"Bearer\t{TOKEN}",
    f"Bearer {TOKEN}x",
    f"Bearer {TOKEN[:-1]}",
    f"Basic {TOKEN}",
    f"Bearer{TOKEN}",
    "Bearer",
    "Bearer ",
    f" Bearer {TOKEN}",
    f"Bearer {TOKEN} extra",
    f"Bearer é{TOKEN}",
]


def fastapi_accepts(authorization: str | None) -> bool:
    """FastAPI's `HTTPBearer` (auto_error off) on a request with this header, then the
    credentials compared with the token."""
    headers = [] if authorization is None else [(b"authorization", authorization.encode("latin-1"))]
    request = Request({"type": "http", "headers": headers})
    credentials = asyncio.run(HTTPBearer(auto_error=False)(request))
    return credentials is not None and credentials.credentials == TOKEN


@pytest.mark.parametrize("authorization", SPELLINGS)
def test_the_token_check_accepts_what_fastapis_bearer_parsing_gives_as_the_token(authorization):
    refusal = authorization_refusal(authorization, TOKEN)
    assert (refusal is None) == fastapi_accepts(authorization)
    if refusal is not None:
        assert refusal.status_code == 401
        assert refusal.headers["WWW-Authenticate"].startswith("Bearer")


def nested(depth: int) -> str:
    """An array nested `depth` deep (depth 1: `[]`)."""
    return "[" * depth + "]" * depth


@pytest.mark.parametrize("as_bytes", [False, True])
@pytest.mark.parametrize("limit", [1, 3, 32])
def test_the_depth_limit_is_exact_with_and_without_the_walk(limit, as_bytes):
    def parse(text: str):
        return parse_json(text.encode() if as_bytes else text, max_depth=limit)

    assert parse(nested(limit)) == json.loads(nested(limit))  # as many brackets as the limit
    with pytest.raises(JsonLimitError, match=f"deeper than {limit}"):
        parse(nested(limit + 1))
    # more brackets than the limit, in strings and side by side: the walk runs and passes
    shallow = json.dumps({"s": "[" * (limit + 5), "a": [[] for _ in range(limit + 5)]})
    if limit >= 2:
        assert parse(shallow) == json.loads(shallow)
    else:
        with pytest.raises(JsonLimitError):
            parse(shallow)  # the list inside the object is at depth 2
