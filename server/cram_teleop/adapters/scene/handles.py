"""Writes to viser handles that skip unchanged values (the scene thread's only writer)."""

from __future__ import annotations

import numpy as np


class HandleWriter:
    """Assigns a handle attribute only when it changed, so an unchanged value is not resent.

    Used from the scene thread only (not thread-safe).
    """

    def __init__(self) -> None:
        self._last: dict[tuple[int, str], object] = {}

    def set(self, handle, attr: str, value, eps: float = 1e-6) -> None:
        """Assign `handle.attr = value` unless it equals the last value written.

        Args:
            handle: a viser scene or GUI handle.
            attr: the attribute's name ("position", "content", "visible", ...).
            value: the new value; sequences of numbers are compared within `eps`.
            eps: tolerance for sequences of numbers (in the attribute's unit, e.g. [m]).
        """
        key = (id(handle), attr)
        last = self._last.get(key)
        if last is not None:
            if isinstance(value, (tuple, list, np.ndarray)) and isinstance(
                last, (tuple, list, np.ndarray)
            ):
                a, b = np.asarray(value, dtype=float), np.asarray(last, dtype=float)
                if a.shape == b.shape and np.all(np.abs(a - b) <= eps):
                    return
            elif last == value:
                return
        setattr(handle, attr, value)
        self._last[key] = value
