"""The control lease: at most one client may move the arm at a time.

Shared by the viser scene and the HTTP API (both live in the web process). Stopping never
needs the lease. Thread-safe; time is passed in (monotonic seconds) so tests need no sleeps.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

from cram_teleop.errors import CramError


class LeaseHeld(CramError):
    """Another client holds the lease; `holder` names it."""

    def __init__(self, holder: str):
        super().__init__(f"the control lease is held by {holder!r}")
        self.holder = holder


@dataclass(frozen=True)
class LeaseInfo:
    """Who holds the lease and until when (None: held until released)."""

    holder: str
    expires_at: float | None


class ControlLease:
    """One holder at a time; a lease may expire (drag end + timeout) or last until released.

    Args:
        idle_timeout_s: how long a lease survives after its holder's last activity when it
            was taken with `expiring=True` (a gizmo drag that ended).
    """

    def __init__(self, idle_timeout_s: float = 3.0):
        self.idle_timeout_s = idle_timeout_s
        self._lock = threading.Lock()
        self._info: LeaseInfo | None = None

    def _current(self, now: float) -> LeaseInfo | None:
        info = self._info
        if info is not None and info.expires_at is not None and now >= info.expires_at:
            self._info = info = None
        return info

    def holder(self, now: float) -> str | None:
        """The current holder, or None."""
        with self._lock:
            info = self._current(now)
            return None if info is None else info.holder

    def acquire(self, client: str, now: float, *, expiring: bool = False) -> LeaseInfo:
        """Take (or refresh) the lease for `client`.

        Args:
            client: a client id (API token owner name, viser client id, ...).
            now: monotonic time [s].
            expiring: the lease lapses `idle_timeout_s` after this call unless refreshed.

        Raises:
            LeaseHeld: another client holds it.
        """
        with self._lock:
            info = self._current(now)
            if info is not None and info.holder != client:
                raise LeaseHeld(info.holder)
            expires = now + self.idle_timeout_s if expiring else None
            self._info = LeaseInfo(client, expires)
            return self._info

    def check(self, client: str, now: float) -> None:
        """Allow `client` to move the arm: it holds the lease, or nobody does (then it takes it
        as an expiring lease).

        Raises:
            LeaseHeld: another client holds it.
        """
        with self._lock:
            info = self._current(now)
            if info is not None and info.holder != client:
                raise LeaseHeld(info.holder)
            if info is None:
                self._info = LeaseInfo(client, now + self.idle_timeout_s)

    def release(self, client: str, now: float) -> bool:
        """Release if `client` holds it; returns whether it did."""
        with self._lock:
            info = self._current(now)
            if info is not None and info.holder == client:
                self._info = None
                return True
            return False

    def expire_soon(self, client: str, now: float) -> None:
        """Turn `client`'s lease into one that lapses after the idle timeout (drag end)."""
        with self._lock:
            info = self._current(now)
            if info is not None and info.holder == client:
                self._info = LeaseInfo(client, now + self.idle_timeout_s)

    def info(self, now: float) -> LeaseInfo | None:
        with self._lock:
            return self._current(now)
