"""Operator inputs as validated value types. Construct them with `parse_*`; then trust them.

Everything that reaches the controller passes through here once: shapes, finiteness,
quaternion norms, frames and ranges are checked, and a specific `InvalidInput` says what was
wrong. Arrays are copied and made read-only.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from cram_teleop.core.transforms import normalize_wxyz, pose_matrix
from cram_teleop.errors import InvalidInput

TwistFrame = Literal["base", "tool"]
MAX_JOG_DURATION_S = 1.0
MAX_POSITION_M = 100.0  # far beyond any reach: a sanity bound on absolute coordinates


def _vector(value, n: int, name: str, bound: float | None = None) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"{name}: expected {n} numbers") from exc
    if a.shape != (n,):
        raise InvalidInput(f"{name}: expected {n} numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInput(f"{name}: contains non-finite values (NaN or infinity)")
    if bound is not None and np.any(np.abs(a) > bound):
        raise InvalidInput(f"{name}: magnitude above {bound:g}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class PoseTarget:
    """An absolute end-effector target in the base frame {1}.

    Attributes:
        position: (3,) [m].
        wxyz: unit quaternion (4,).
    """

    position: np.ndarray
    wxyz: np.ndarray

    @functools.cached_property
    def T_base_target(self) -> np.ndarray:
        """The target as a (4, 4) transform (computed once, read-only)."""
        T = pose_matrix(self.position, self.wxyz)
        T.setflags(write=False)
        return T

    def to_json(self) -> dict:
        return {"position": self.position.tolist(), "wxyz": self.wxyz.tolist()}


def parse_pose(position, wxyz) -> PoseTarget:
    """Validate a pose: finite position [m] within 100 m, quaternion within 1e-3 of unit."""
    p = _vector(position, 3, "position", MAX_POSITION_M)
    q = normalize_wxyz(wxyz)
    q.setflags(write=False)
    return PoseTarget(p, q)


@dataclass(frozen=True)
class TwistJog:
    """A hold-to-run Cartesian velocity command.

    Attributes:
        linear: (3,) [m/s].
        angular: (3,) [rad/s].
        frame: "base" (frame {1}) or "tool" (frame {13}) axes.
        duration: how long the jog holds without a refresh [s], at most 1 s.
    """

    linear: np.ndarray
    angular: np.ndarray
    frame: TwistFrame = "base"
    duration: float = 0.1


def _duration(value, name: str = "duration") -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise InvalidInput(f"{name}: expected a finite number of seconds")
    if not 0.0 < value <= MAX_JOG_DURATION_S:
        raise InvalidInput(f"{name}: must be in (0, {MAX_JOG_DURATION_S:g}] s, got {value}")
    return float(value)


def parse_twist(linear, angular, frame: str = "base", duration: float = 0.1) -> TwistJog:
    """Validate a twist jog. Speeds are bounded later by the controller's limits."""
    if frame not in ("base", "tool"):
        raise InvalidInput(f"frame: must be 'base' or 'tool', got {frame!r}")
    return TwistJog(
        _vector(linear, 3, "linear", 10.0),
        _vector(angular, 3, "angular", 100.0),
        frame,  # type: ignore[arg-type]
        _duration(duration),
    )


@dataclass(frozen=True)
class JointJog:
    """A hold-to-run joint velocity command.

    Attributes:
        velocity: (n,) [m/s or rad/s]; joints not jogged are 0.
        duration: how long the jog holds without a refresh [s], at most 1 s.
    """

    velocity: np.ndarray
    duration: float = 0.1


def parse_joint_jog(
    velocities: dict[int, float] | list[float], n: int, duration: float = 0.1
) -> JointJog:
    """Validate a joint jog given as a full vector or as {joint index (0-based): velocity}."""
    if isinstance(velocities, dict):
        v = np.zeros(n)
        for key, value in velocities.items():
            try:
                j = int(key)
            except (TypeError, ValueError) as exc:
                raise InvalidInput(f"joint index {key!r} is not an integer") from exc
            if not 0 <= j < n:
                raise InvalidInput(f"joint index {j} out of range 0..{n - 1}")
            v[j] = value
        vel = _vector(v, n, "velocity", 100.0)
    else:
        vel = _vector(velocities, n, "velocity", 100.0)
    return JointJog(vel, _duration(duration))


# --- from JSON-like dicts (the bus between the web process and the controller) -------------


def _fields(d, required: set[str], optional: set[str], what: str) -> dict:
    if not isinstance(d, dict):
        raise InvalidInput(f"{what}: expected a JSON object")
    unknown = set(d) - required - optional
    if unknown:
        raise InvalidInput(f"{what}: unknown field(s) {', '.join(sorted(map(str, unknown)))}")
    missing = required - set(d)
    if missing:
        raise InvalidInput(f"{what}: missing field(s) {', '.join(sorted(missing))}")
    return d


def pose_from_json(d) -> PoseTarget:
    """`{"position": [x, y, z], "wxyz": [w, x, y, z]}` (metres, base frame) -> PoseTarget."""
    d = _fields(d, {"position", "wxyz"}, set(), "pose")
    return parse_pose(d["position"], d["wxyz"])


def twist_from_json(d) -> TwistJog:
    """`{"linear": [..], "angular": [..], "frame": "base"|"tool", "duration": s}` -> TwistJog."""
    d = _fields(d, {"linear", "angular"}, {"frame", "duration"}, "twist")
    return parse_twist(d["linear"], d["angular"], d.get("frame", "base"), d.get("duration", 0.1))


def joint_jog_from_json(d, n: int) -> JointJog:
    """`{"velocity": [..n] | {"<index>": v}, "duration": s}` -> JointJog."""
    d = _fields(d, {"velocity"}, {"duration"}, "joint jog")
    return parse_joint_jog(d["velocity"], n, d.get("duration", 0.1))
