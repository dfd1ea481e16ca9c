"""Ellipsoid geometry against independent decompositions (SVD of J, eigh of J Jᵀ)."""

from __future__ import annotations

import numpy as np
import pytest

from cram_teleop.core import measures
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.ellipsoid import task_ellipsoid, velocity_ellipsoid
from cram_teleop.core.robot import load_robot


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    Q = Q * np.sign(np.diag(R))
    return Q if np.linalg.det(Q) > 0 else -Q


def assert_same_axis(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> None:
    """Unit vectors equal up to sign."""
    assert abs(abs(float(a @ b)) - 1.0) < atol, (a, b)


def assert_proper_rotation(U: np.ndarray) -> None:
    np.testing.assert_allclose(U.T @ U, np.eye(3), atol=1e-12)
    assert np.linalg.det(U) == pytest.approx(1.0, abs=1e-12)


def test_diagonal_JJt_gives_the_coordinate_axes_and_sqrt_of_the_diagonal():
    # J J^T = diag(4, 0.25, 9): radii 0.5, 2, 3 along y, x, z (ascending).
    J = np.zeros((3, 5))
    J[0, 0], J[1, 1], J[2, 3] = 2.0, 0.5, 3.0
    e = velocity_ellipsoid(J)
    np.testing.assert_allclose(e.radii, [0.5, 2.0, 3.0], atol=1e-15)
    assert_same_axis(e.axes[:, 0], np.array([0.0, 1.0, 0.0]))
    assert_same_axis(e.axes[:, 1], np.array([1.0, 0.0, 0.0]))
    assert_same_axis(e.axes[:, 2], np.array([0.0, 0.0, 1.0]))
    assert_same_axis(e.short_axis, np.array([0.0, 1.0, 0.0]))
    assert_proper_rotation(e.axes)


@pytest.mark.parametrize("seed", range(20))
def test_random_J_with_a_rotation_matches_svd_and_eigh(seed):
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    s = np.sort(rng.uniform(0.05, 2.0, 3))
    V = np.linalg.qr(rng.normal(size=(7, 7)))[0][:, :3]
    J = R @ np.diag(s) @ V.T  # (3, 7): singular values s, left singular vectors R
    e = velocity_ellipsoid(J)
    # radii: the singular values of J (independent: SVD), ascending
    np.testing.assert_allclose(e.radii, np.sort(np.linalg.svd(J, compute_uv=False)), rtol=1e-10)
    np.testing.assert_allclose(e.radii, s, rtol=1e-10)
    # axes: eigenvectors of J J^T (independent: eigh), and the constructed rotation's columns
    w, U = np.linalg.eigh(J @ J.T)
    for i in range(3):
        assert_same_axis(e.axes[:, i], U[:, i])
        assert_same_axis(e.axes[:, i], R[:, i])
        np.testing.assert_allclose(J @ J.T @ e.axes[:, i], w[i] * e.axes[:, i], atol=1e-10)
    np.testing.assert_allclose(e.matrix, J @ J.T, atol=1e-10)
    assert_same_axis(e.short_axis, R[:, 0])
    assert_proper_rotation(e.axes)


def test_singular_block_has_a_zero_radius_along_the_lost_direction():
    robot = load_robot()
    q = np.array(cram_configurations().q("straight"))  # the paper's straight start: singular
    _, J = robot.kinematics(q)
    block = measures.jacobian_block(J, robot.is_revolute)
    e = velocity_ellipsoid(block)
    # The block is exactly rank 2 but its entries carry FK rounding of ~eps |J| each; by Weyl's
    # bound the computed σ_min is at most |E|_F <= sqrt(3 n) eps max|J| + the SVD's own
    # ~eps |J|_2, about 1e-14 here. 1e-12 is that with a margin of 100, and 1e4 below the
    # sqrt(eps) |J| = 1.5e-8 that a square root of a rounded zero eigenvalue of J Jᵀ gives.
    assert e.radii[0] <= 1e-12
    assert e.radii[1] > 0.5
    # straight up the z axis: no translational velocity along z from the revolute joints
    assert_same_axis(e.short_axis, np.array([0.0, 0.0, 1.0]))
    # |Jᵀ u_min| = σ_min, the same bound
    assert np.linalg.norm(block.T @ e.short_axis) <= 1e-12


@pytest.mark.parametrize("seed", range(10))
def test_a_rotated_rank_2_block_has_a_lost_radius_at_rounding_level_not_sqrt_eps(seed):
    # J = R diag(0, s1, s2) Vᵀ in general position: J Jᵀ's zero eigenvalue comes out as
    # ±eps |J|² from eigh, whose square root would be ~1e-8. The SVD of J is accurate to
    # |E|_2 <= (rounding of J's product, ~3 n eps |J|) + the SVD's ~eps |J|_2: < 1e-14 for
    # |J| <= 2 and n = 7; the bound 1e-12 leaves a margin of 100.
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    V = np.linalg.qr(rng.normal(size=(7, 7)))[0][:, :3]
    J = R @ np.diag([0.0, *np.sort(rng.uniform(0.5, 2.0, 2))]) @ V.T
    e = velocity_ellipsoid(J)
    assert e.radii[0] <= 1e-12
    assert_same_axis(e.short_axis, R[:, 0])
    np.testing.assert_allclose(e.radii[1:], np.linalg.svd(J, compute_uv=False)[1::-1], rtol=1e-12)


def test_a_rank_deficient_task_weight_has_an_exactly_zero_radius():
    # W = R diag(0, 1, 10) Rᵀ: eigh's zero eigenvalue is ±(a few eps) |W|; eigenvalues below
    # 9 eps |W|_2 are zero within rounding, so the radius is exactly 0 (not ~1e-7).
    R = random_rotation(np.random.default_rng(3))
    W = R @ np.diag([0.0, 1.0, 10.0]) @ R.T
    e = task_ellipsoid(0.5 * (W + W.T))
    assert e.radii[0] == 0.0
    np.testing.assert_allclose(e.radii[1:], [1.0, np.sqrt(10.0)], rtol=1e-12)
    assert_same_axis(e.short_axis, R[:, 0])


def test_bent_configuration_radii_are_sqrt_of_the_eigenvalues_used_by_the_measures():
    robot = load_robot()
    q = np.array([0.65] + [0.3] * 11)
    _, J = robot.kinematics(q)
    block = measures.jacobian_block(J, robot.is_revolute)
    e = velocity_ellipsoid(block)
    w = np.linalg.eigvalsh(block @ block.T)
    np.testing.assert_allclose(e.radii**2, w, rtol=1e-10)
    # Δ_H from the radii equals the measures module's
    h = 9.0 / (np.sum(e.radii**2) * np.sum(1.0 / e.radii**2))
    assert h == pytest.approx(measures.harmonic_isotropy(block), rel=1e-9)


def test_task_ellipsoid_of_peg_in_hole_is_long_along_z():
    e = task_ellipsoid(cram_configurations().weights("peg_in_hole").matrix)
    np.testing.assert_allclose(e.radii, [1.0, 1.0, np.sqrt(10.0)], rtol=1e-12)
    assert_same_axis(e.axes[:, 2], np.array([0.0, 0.0, 1.0]))
    assert_proper_rotation(e.axes)


def test_task_ellipsoid_scaled_to_a_trace_coincides_with_a_matching_velocity_ellipsoid():
    rng = np.random.default_rng(7)
    R = random_rotation(rng)
    W = R @ np.diag([1.0, 2.0, 10.0]) @ R.T
    J = R @ np.diag(np.sqrt([0.3, 0.6, 3.0])) @ np.linalg.qr(rng.normal(size=(5, 5)))[0][:3]
    v = velocity_ellipsoid(J)  # J J^T = 0.3 W: Δ_W = 1
    t = task_ellipsoid(W, trace=float(np.trace(J @ J.T)))
    assert measures.whim(J, W) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(t.radii, v.radii, rtol=1e-10)
    np.testing.assert_allclose(t.matrix, v.matrix, atol=1e-10)


@pytest.mark.parametrize(
    "J", [np.zeros((2, 4)), np.zeros(3), np.full((3, 4), np.nan), np.array([[np.inf] * 3] * 3)]
)
def test_velocity_ellipsoid_rejects_bad_blocks(J):
    with pytest.raises(ValueError):
        velocity_ellipsoid(J)


@pytest.mark.parametrize(
    "W",
    [
        np.zeros((3, 3)),
        np.eye(2),
        np.diag([1.0, -1.0, 1.0]),
        np.array([[1, 2, 0], [0, 1, 0], [0, 0, 1.0]]),
    ],
)
def test_task_ellipsoid_rejects_bad_weights(W):
    with pytest.raises(ValueError):
        task_ellipsoid(W)
