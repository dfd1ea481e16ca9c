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
    """Unit quaternion (w, x, y, z) of a rotation matrix (3, 3), with w >= 0.

    Shepperd's method: the largest of 4 w^2, 4 x^2, 4 y^2, 4 z^2 (the trace and the diagonal
    give them, e.g. 4 w^2 = 1 + tr R) is taken by its square root, the other three follow
    from the off-diagonal sums and differences divided by it, so no division is by a small
    number. Plain NumPy: `pinocchio.Quaternion(R)` leaks about 80 bytes of native memory per
    call (pinocchio 4.1), which at 500 status ticks a second is a leak of 40 KB/s.
    """
    m = np.asarray(R, dtype=float)
    r00, r01, r02 = float(m[0, 0]), float(m[0, 1]), float(m[0, 2])
    r10, r11, r12 = float(m[1, 0]), float(m[1, 1]), float(m[1, 2])
    r20, r21, r22 = float(m[2, 0]), float(m[2, 1]), float(m[2, 2])
    trace = r00 + r11 + r22
    if trace >= max(r00, r11, r22):  # 4 w^2 = 1 + trace is the largest
        s = 2.0 * math.sqrt(max(0.0, 1.0 + trace))
        wxyz = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 >= r11 and r00 >= r22:  # 4 x^2 = 1 + r00 - r11 - r22
        s = 2.0 * math.sqrt(max(0.0, 1.0 + r00 - r11 - r22))
        wxyz = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 >= r22:  # 4 y^2
        s = 2.0 * math.sqrt(max(0.0, 1.0 + r11 - r00 - r22))
        wxyz = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:  # 4 z^2
        s = 2.0 * math.sqrt(max(0.0, 1.0 + r22 - r00 - r11))
        wxyz = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    q = np.array(wxyz)
    q /= math.sqrt(float(q @ q))
    return -q if q[0] < 0 else q


def matrices_to_wxyz(Rs: np.ndarray) -> np.ndarray:
    """Unit quaternions (k, 4) (w, x, y, z), w >= 0, of rotation matrices (k, 3, 3).

    `matrix_to_wxyz` for a batch, in a fixed number of NumPy calls: for each matrix the
    largest of 4 w^2, 4 x^2, 4 y^2, 4 z^2 (from the trace and the diagonal) is taken by its
    square root and the other three components follow from the off-diagonal sums and
    differences divided by it (Shepperd's method).
    """
    m = np.asarray(Rs, dtype=float)
    d0, d1, d2 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    # 4 w^2, 4 x^2, 4 y^2, 4 z^2 as the rows of `big`; the off-diagonal combinations that
    # give 4 (w, x, y, z) * (that component), one row per choice of pivot
    big = np.stack((1 + d0 + d1 + d2, 1 + d0 - d1 - d2, 1 - d0 + d1 - d2, 1 - d0 - d1 + d2))
    a = m[:, 2, 1] - m[:, 1, 2]  # 4 w x
    b = m[:, 0, 2] - m[:, 2, 0]  # 4 w y
    c = m[:, 1, 0] - m[:, 0, 1]  # 4 w z
    e = m[:, 0, 1] + m[:, 1, 0]  # 4 x y
    f = m[:, 0, 2] + m[:, 2, 0]  # 4 x z
    g = m[:, 1, 2] + m[:, 2, 1]  # 4 y z
    k = np.argmax(big, axis=0)
    rows = np.arange(m.shape[0])
    table = np.stack(
        (
            np.stack((big[0], a, b, c), axis=1),
            np.stack((a, big[1], e, f), axis=1),
            np.stack((b, e, big[2], g), axis=1),
            np.stack((c, f, g, big[3]), axis=1),
        )
    )  # (pivot, k, 4): 4 q q_pivot
    q = table[k, rows]
    q /= np.sqrt(np.maximum(big[k, rows], 0.0))[:, None] * 2.0
    q /= np.linalg.norm(q, axis=1)[:, None]
    q *= np.where(q[:, 0] < 0, -1.0, 1.0)[:, None]
    return q


def pose_matrix(position, wxyz) -> np.ndarray:
    """Homogeneous transform (4, 4) from a position [m] and a quaternion (w, x, y, z)."""
    T = np.eye(4)
    T[:3, :3] = wxyz_to_matrix(wxyz)
    T[:3, 3] = position
    return T


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] of R: the log map, angle in [0, pi]."""
    return np.asarray(pin.log3(np.asarray(R, dtype=float)))


def interpolate_pose(T_from: np.ndarray, T_to: np.ndarray, fraction: float) -> np.ndarray:
    """The pose (4, 4) a `fraction` of the way from `T_from` to `T_to`.

    Position on the straight line, orientation on the geodesic, so that
    `pose_error(result, T_from) == fraction * pose_error(T_to, T_from)`.
    """
    T = np.eye(4)
    T[:3, 3] = T_from[:3, 3] + fraction * (T_to[:3, 3] - T_from[:3, 3])
    w = pin.log3(T_to[:3, :3] @ T_from[:3, :3].T)
    T[:3, :3] = pin.exp3(fraction * np.asarray(w)) @ T_from[:3, :3]
    return T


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
