"""Strict JSON values: JSON has no NaN or infinity, so they become null.

The one place that does this for the package: the status the controller publishes and
records, the API's responses and the recording's events all pass through `json_safe`.
"""

from __future__ import annotations

import math
from typing import Any


def json_safe(value: Any) -> Any:
    """A copy of `value` with every non-finite float replaced by None.

    Dicts, lists and tuples are walked (tuples become lists, as JSON has no tuple); every
    other value is returned as it is.
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


__all__ = ["json_safe"]
