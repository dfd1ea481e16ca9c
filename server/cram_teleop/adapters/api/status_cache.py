"""What the routes derive from one controller status, computed once per status.

The controller publishes ~100 statuses a second; a client may ask `GET /state` far more
often. Walking the status for non-finite floats (`json_safe`), validating it (`StatusOut`,
`StateOut`) and serialising it cost about 0.3 ms each time; they depend on the status only,
so `StatusCache` does them once per status, on first use, and keeps the result until the
next status arrives.

A status is recognised by identity: `ControllerPort.status` returns the same dict until a
new one arrives (`ControllerClient` stores each received status as a new dict and never
changes it; `controller_gone` builds a new dict each time), so a new status always misses
the cache. The cache holds a reference to the dict it was built from, so its id cannot be
reused by another while the entry is alive.

The state body's per-request keys (`age_s`, `fresh`, `lease_holder`: the last fields of
`StateOut`) are not cached: `state_body` serialises the cached part without them, once, and
appends them to every answer.
"""

from __future__ import annotations

import pydantic_core

from cram_teleop.adapters.api.models import StateOut, StatusOut, parse_status
from cram_teleop.core.jsonsafe import json_safe

PER_REQUEST_KEYS = ("age_s", "fresh", "lease_holder")
"""The keys of `StateOut` that depend on when the request comes (the model's last fields)."""


def _check_per_request_keys_last() -> None:
    last = tuple(f.alias or name for name, f in StateOut.model_fields.items())[-3:]
    if last != PER_REQUEST_KEYS:  # the body is the cached part, then these, in this order
        raise TypeError(f"StateOut must end with {PER_REQUEST_KEYS}, not {last}")


_check_per_request_keys_last()


class StatusEntry:
    """The derived forms of one status (each built on first use, then kept).

    Args:
        source: the status dict as `ControllerPort.status` returned it (not changed).
    """

    __slots__ = ("_head", "_parsed", "_safe", "source")

    def __init__(self, source: dict) -> None:
        self.source = source
        self._safe: dict | None = None
        self._parsed: tuple[StatusOut | None] | None = None
        self._head: bytes | None = None

    @property
    def safe(self) -> dict:
        """`json_safe(source)`: non-finite floats as None. Shared: do not change it."""
        if self._safe is None:
            self._safe = json_safe(self.source)
        return self._safe

    @property
    def parsed(self) -> StatusOut | None:
        """`parse_status(safe)`: the typed status, None when it does not validate."""
        if self._parsed is None:
            self._parsed = (parse_status(self.safe),)
        return self._parsed[0]

    def state_head(self) -> bytes:
        """The `StateOut` JSON of this status without the per-request keys and without its
        closing brace: ``{"q_command":[...],...,"controller_connected":true``.

        Raises:
            pydantic.ValidationError: the status does not validate (not cached: rare).
        """
        if self._head is None:
            placeholders = {"age_s": None, "fresh": False, "lease_holder": None}  # excluded
            model = StateOut.model_validate({**self.safe, **placeholders})
            body = model.model_dump_json(by_alias=True, exclude=set(PER_REQUEST_KEYS))
            self._head = body.encode()[:-1]
        return self._head


class StatusCache:
    """The `StatusEntry` of the newest status (one entry: the previous one is dropped)."""

    def __init__(self) -> None:
        self._entry: StatusEntry | None = None

    def entry(self, status: dict) -> StatusEntry:
        """The entry of `status`, built when `status` is not the one cached."""
        entry = self._entry  # one read: another thread may swap it meanwhile
        if entry is None or entry.source is not status:
            entry = StatusEntry(status)
            self._entry = entry
        return entry


def state_body(head: bytes, age_s: float | None, fresh: bool, lease_holder: str | None) -> bytes:
    """The whole `StateOut` JSON: a `StatusEntry.state_head` and the per-request keys, as
    pydantic serialises them (`age_s` a float, `fresh` a bool, `lease_holder` a string)."""
    tail = pydantic_core.to_json(
        {
            "age_s": None if age_s is None else float(age_s),
            "fresh": bool(fresh),
            "lease_holder": None if lease_holder is None else str(lease_holder),
        }
    )
    if head == b"{":  # no other key (not CRAM's status; kept correct anyway)
        return tail
    return head + b"," + tail[1:]
