"""Parsing JSON from clients within fixed limits, with a reason an operator can read.

Python's `json` raises `RecursionError` on nesting deeper than the interpreter's recursion
limit and `ValueError` on integers of more than 4300 digits: neither is a `JSONDecodeError`,
so FastAPI would answer 400 and a WebSocket handler would end. `parse_json` turns both, and
nesting beyond `MAX_DEPTH`, into one `JsonLimitError` naming the limit.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any

MAX_DEPTH = 32
"""Deepest nesting of arrays and objects accepted (the API's messages need 3)."""


class JsonLimitError(ValueError):
    """A JSON text that is malformed or beyond the limits; the message says which."""


def _depth_exceeds(obj: Any, limit: int) -> bool:
    stack = [(obj, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict):
            children = item.values()
        elif isinstance(item, list):
            children = item
        else:
            continue
        if depth > limit:
            return True
        stack.extend((child, depth + 1) for child in children)
    return False


def parse_json(
    raw: str | bytes,
    *,
    parse_constant: Callable[[str], Any] | None = None,
    max_depth: int = MAX_DEPTH,
) -> Any:
    """`json.loads(raw)` bounded in nesting depth and integer length.

    Args:
        raw: the JSON text.
        parse_constant: as for `json.loads` (called for NaN, Infinity, -Infinity).
        max_depth: deepest nesting of arrays/objects allowed.

    Raises:
        JsonLimitError: malformed JSON, nesting deeper than `max_depth`, or an integer with
            more digits than Python converts; the message names what and where possible.
        json.JSONDecodeError: from `json.loads` (it carries the position); also a ValueError.
    """
    try:
        obj = json.loads(raw, parse_constant=parse_constant)
    except RecursionError:
        raise JsonLimitError(f"malformed JSON: nested deeper than {max_depth} levels") from None
    except json.JSONDecodeError:
        raise
    except ValueError as exc:
        if "digits" in str(exc):
            digits = sys.get_int_max_str_digits()
            raise JsonLimitError(
                f"malformed JSON: an integer with more than {digits} digits"
            ) from None
        raise
    # each array or object opens with a bracket of the text (strings may hold more): with
    # no more brackets than the limit, no nesting can be deeper, and the walk is not needed
    opening = ("[", "{") if isinstance(raw, str) else (b"[", b"{")
    brackets = raw.count(opening[0]) + raw.count(opening[1])
    if brackets > max_depth and _depth_exceeds(obj, max_depth):
        raise JsonLimitError(f"malformed JSON: nested deeper than {max_depth} levels")
    return obj
