"""Rotations and poses. Quaternions are (w, x, y, z) everywhere in this package (viser's order).

This is the one module that talks to Pinocchio's (x, y, z, w) convention.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from cram_teleop.errors import InvalidInput

QUAT_UNIT_TOLERANCE = 1e-3
"""A quaternion within this distance of unit norm is normalised; beyond it, it is refused."""


def normalize_wxyz(
    wxyz, *, tolerance: float = QUAT_UNIT_TOLERANCE, name: str = "wxyz"
) -> np.ndarray:
    """Validate a (w, x, y, z) quaternion and return it normalised, as float64 (4,).

    Raises:
        InvalidInput: wrong shape, non-finite, or norm farther than `tolerance` from 1.
    """
    q = np.asarray(wxyz, dtype=float)
    if q.shape != (4,):
        raise InvalidInput(f"{name}: expected 4 numbers (w, x, y, z), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise InvalidInput(f"{name}: quaternion has non-finite entries")
    norm = math.sqrt(float(q @ q))
    if abs(norm - 1.0) > tolerance:
        raise InvalidInput(
            f"{name}: quaternion norm is {norm:.6g}, expected 1 within {tolerance:g}"
        )
    return q / norm


def wxyz_to_matrix(wxyz) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, with w >= 0."""
    xyzw = pin.Quaternion(np.asarray(R, dtype=float)).coeffs()
    wxyz = np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
    return -wxyz if wxyz[0] < 0 else wxyz


def pose_matrix(position, wxyz) -> np.ndarray:
    """Homogeneous transform (4, 4) from a position [m] and a quaternion (w, x, y, z)."""
    T = np.eye(4)
    T[:3, :3] = wxyz_to_matrix(wxyz)
    T[:3, 3] = position
    return T


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] of R: the log map, angle in [0, pi]."""
    return np.asarray(pin.log3(np.asarray(R, dtype=float)))


def pose_error(T_base_target: np.ndarray, T_base_current: np.ndarray) -> np.ndarray:
    """6-D pose error in the base frame: [p_target - p_current; log(R_target R_current^T)].

    The orientation part is the rotation vector [rad] that takes the current orientation to
    the target one, expressed in the base frame: the quantity a base-aligned Jacobian maps to.
    Returns shape (6,).
    """
    e = np.empty(6)
    e[:3] = T_base_target[:3, 3] - T_base_current[:3, 3]
    e[3:] = pin.log3(T_base_target[:3, :3] @ T_base_current[:3, :3].T)
    return e
