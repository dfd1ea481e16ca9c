"""Rotations and poses against closed forms (Rodrigues' formula written out here), and the
native memory of matrix_to_wxyz stays flat."""

from __future__ import annotations

import ctypes
import ctypes.util
import math

import numpy as np
import pytest

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller, MeasuredState, TickInputs
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import interpolate_pose, matrix_to_wxyz, wxyz_to_matrix


def test_matrix_to_wxyz_inverts_the_closed_form_including_half_turns():
    rng = np.random.default_rng(7)
    quats = [rng.normal(size=4) for _ in range(500)]
    quats += [np.r_[0.0, rng.normal(size=3)] for _ in range(200)]  # 180 deg: w = 0
    quats += [np.eye(4)[i] for i in range(4)]
    for q in quats:
        q = q / np.linalg.norm(q)
        q = -q if q[0] < 0 else q
        got = matrix_to_wxyz(wxyz_to_matrix(q))
        assert got[0] >= 0 and abs(np.linalg.norm(got) - 1) < 1e-15 * 4
        if q[0] > 1e-9:
            np.testing.assert_allclose(got, q, atol=1e-14)
        else:  # q and -q are the same rotation
            assert min(np.abs(got - q).max(), np.abs(got + q).max()) < 1e-14


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in (
            "arena",
            "ordblks",
            "smblks",
            "hblks",
            "hblkhd",
            "usmblks",
            "fsmblks",
            "uordblks",
            "fordblks",
            "keepcost",
        )
    ]


def _malloc_in_use() -> int:
    """Bytes the C allocator has handed out and not got back (glibc's mallinfo2): native
    memory that tracemalloc does not see."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    libc.mallinfo2.restype = _MallInfo2
    info = libc.mallinfo2()
    return info.uordblks + info.hblkhd


def test_controller_ticks_do_not_leak_native_memory():
    """The controller leaked pinocchio quaternions: 80 bytes per status (40 KB/s at 500 Hz).
    Count-based: a few thousand ticks, and the C heap in use before and after."""
    robot = load_robot()
    q0 = np.array([0.65, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3, -0.3, 0.3])
    ctrl = Controller(robot, ControllerConfig.from_robot(robot), q0)

    def run(ticks: int, start: int) -> None:
        for i in range(start, start + ticks):
            t = i * 0.002
            ctrl.tick(t, TickInputs(measured=MeasuredState(q0, i, t)), detail=i % 5 == 0)

    run(2000, 1)  # warm-up: caches, the first connection
    before = _malloc_in_use()
    ticks = 5000
    run(ticks, 2001)
    grown = _malloc_in_use() - before
    # 80 bytes a tick would be 400 KB; allow 4 bytes a tick of allocator noise
    assert grown <= 4 * ticks, f"{grown / ticks:.1f} bytes per tick"


def test_matrix_to_wxyz_does_not_leak_native_memory():
    R = wxyz_to_matrix([math.cos(0.3), math.sin(0.3), 0.0, 0.0])
    for _ in range(1000):
        matrix_to_wxyz(R)
    before = _malloc_in_use()
    calls = 20000
    for _ in range(calls):
        matrix_to_wxyz(R)
    assert _malloc_in_use() - before <= calls  # the leak was 80 bytes a call


def rodrigues(axis, angle: float) -> np.ndarray:
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


@pytest.mark.parametrize("fraction", [0.0, 0.02, 0.5, 1.0])
def test_interpolate_pose_is_linear_in_position_and_geodesic_in_rotation(fraction):
    axis, angle = [0.3, -0.5, 0.8], 2.1
    T_from = np.eye(4)
    T_from[:3, :3] = rodrigues([1, 2, 3], 0.7)
    T_from[:3, 3] = [0.1, -0.2, 0.9]
    T_to = np.eye(4)
    T_to[:3, :3] = rodrigues(axis, angle) @ T_from[:3, :3]
    T_to[:3, 3] = [0.6, 0.4, 1.3]
    T = interpolate_pose(T_from, T_to, fraction)
    np.testing.assert_allclose(T[:3, 3], T_from[:3, 3] + fraction * (T_to[:3, 3] - T_from[:3, 3]))
    expected = rodrigues(axis, fraction * angle) @ T_from[:3, :3]
    np.testing.assert_allclose(T[:3, :3], expected, atol=1e-12)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
