"""The arm's clearance at one configuration: a value type, without the collision machinery
(`core.collision` computes it; the status carries it)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Clearance"]


@dataclass(frozen=True)
class Clearance:
    """The arm's clearance at one configuration: the nearest pair.

    Attributes:
        min_m: the minimum signed distance over all pairs [m].
        pair: (robot link, robot link or obstacle) of the nearest pair.
        points_base: its two closest points in the base frame, (2, 3) [m], read-only.
    """

    min_m: float
    pair: tuple[str, str]
    points_base: np.ndarray
