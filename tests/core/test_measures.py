"""Manipulability measures (eqs. 9-20): closed forms, bounds, singularities, Figure 4, gradients.

Expected values come from closed forms of the paper's equations or from independent numpy
computations in this file, never from numbers printed by the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cram_teleop.core import measures
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.measures import (
    Measures,
    all_measures,
    damping_factor,
    harmonic_isotropy,
    harmonic_isotropy_gradient,
    hmmi,
    isotropy,
    jacobian_block,
    lci,
    validate_weight,
    whim,
    whim_gradient,
    yoshikawa,
)

SCALE_FREE = (lci, isotropy, harmonic_isotropy)  # bounded in [0, 1]
UNWEIGHTED = (yoshikawa, lci, isotropy, hmmi, harmonic_isotropy)
W_PEG = cram_configurations().weights("peg_in_hole").matrix  # eq. (19)
BOUND = 1.0 + 1e-12  # rounding allowance on the upper bound 1
SEEDS = st.integers(0, 2**32 - 1)


# --- helpers -------------------------------------------------------------------------------------


def orthogonal(rng: np.random.Generator, k: int) -> np.ndarray:
    """A random k × k orthogonal matrix (QR of a Gaussian matrix)."""
    q, r = np.linalg.qr(rng.standard_normal((k, k)))
    return q * np.sign(np.diag(r))


def block_with_spectrum(omega, rng: np.random.Generator | None = None, n: int = 11) -> np.ndarray:
    """J (m, n) with J Jᵀ = U diag(omega) Uᵀ: [diag(sqrt ω) | 0], rotated when `rng` is given.

    A random orthogonal U on the left and a random orthogonal n × n on the right (whose first m
    rows are orthonormal) leave the eigenvalues of J Jᵀ equal to omega.
    """
    omega = np.asarray(omega, dtype=float)
    m = omega.size
    J = np.zeros((m, n))
    J[:, :m] = np.diag(np.sqrt(omega))
    if rng is None:
        return J
    return orthogonal(rng, m) @ J @ orthogonal(rng, n)


def random_weight(rng: np.random.Generator, m: int) -> np.ndarray:
    """A random symmetric positive-definite m × m weight."""
    A = rng.standard_normal((m, m))
    return A @ A.T + 0.1 * np.eye(m)


def sqrtm_psd(W: np.ndarray) -> np.ndarray:
    w, U = np.linalg.eigh(W)
    return (U * np.sqrt(np.maximum(w, 0.0))) @ U.T


def reference_spectrum(J: np.ndarray) -> np.ndarray:
    """Eigenvalues of J Jᵀ from numpy directly."""
    return np.linalg.eigvalsh(J @ J.T)


def reference_harmonic(J: np.ndarray) -> float:
    """Δ_H of eq. (17) from the inverse of J Jᵀ (independent of the code under test)."""
    A = J @ J.T
    m = A.shape[0]
    return m * m / (np.trace(A) * np.trace(np.linalg.inv(A)))


def reference_whim(J: np.ndarray, W: np.ndarray) -> float:
    """Δ_W of eq. (18) from the inverse of J Jᵀ."""
    A = J @ J.T
    return np.trace(W) ** 2 / (np.trace(W @ W @ np.linalg.inv(A)) * np.trace(A))


FINITE = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False, allow_subnormal=False)
NOT_TINY = st.floats(-3.0, 3.0, allow_subnormal=False).filter(lambda x: x == 0.0 or abs(x) > 1e-3)


def jacobians(m: int, n: int) -> st.SearchStrategy[np.ndarray]:
    """Arbitrary finite J (m, n), and rank-deficient ones built as products of thin matrices."""
    dense = hnp.arrays(np.float64, (m, n), elements=FINITE)
    thin = st.integers(1, m - 1).flatmap(
        lambda r: st.tuples(
            hnp.arrays(np.float64, (m, r), elements=FINITE),
            hnp.arrays(np.float64, (r, n), elements=FINITE),
        )
    )
    return st.one_of(dense, thin.map(lambda pq: pq[0] @ pq[1]))


def weights(m: int) -> st.SearchStrategy[np.ndarray]:
    """Random PSD weights W = A Aᵀ (singular ones included), not all zero."""
    return (
        hnp.arrays(np.float64, (m, m), elements=NOT_TINY)
        .filter(lambda A: bool(np.any(A)))
        .map(lambda A: A @ A.T)
    )


def shaped(m: int, n: int) -> st.SearchStrategy[tuple[np.ndarray, np.ndarray]]:
    return st.tuples(jacobians(m, n), weights(m))


# --- closed forms on J Jᵀ = diag(ω₁, 1, 1) --------------------------------------------------------


@pytest.mark.parametrize("rotated", [False, True])
@given(omega1=st.floats(1e-6, 1.0), seed=SEEDS)
def test_measures_match_their_closed_forms_on_diag_omega1_1_1(rotated, omega1, seed):
    rng = np.random.default_rng(seed) if rotated else None
    J = block_with_spectrum([omega1, 1.0, 1.0], rng)
    expected = {
        yoshikawa: math.sqrt(omega1),
        lci: math.sqrt(omega1),
        isotropy: omega1 ** (1 / 3) / ((omega1 + 2) / 3),
        hmmi: math.sqrt(1 / (1 / omega1 + 2)),
        harmonic_isotropy: 9 * omega1 / ((1 + 2 * omega1) * (omega1 + 2)),
    }
    every = all_measures(J)
    for fn, value in expected.items():
        assert fn(J) == pytest.approx(value, rel=1e-8), fn.__name__
        assert getattr(every, fn.__name__) == pytest.approx(value, rel=1e-8), fn.__name__
    assert whim(J, np.eye(3)) == pytest.approx(expected[harmonic_isotropy], rel=1e-8)
    assert every.whim == every.harmonic_isotropy


@pytest.mark.parametrize("m", [3, 6])
def test_harmonic_isotropy_slope_at_the_singularity(m):
    """With the other eigenvalues 1, Δ_H = m² ω / ((ω + m - 1)(1 + (m - 1) ω)).

    Its slope at ω₁ → 0 is m² / (m - 1): the paper's m²/2 = 4.5 for m = 3. Δ_H is linear there,
    unlike LCI and Δ, whose slopes blow up.
    """
    rng = np.random.default_rng(3)
    U, V = orthogonal(rng, m), orthogonal(rng, 12)

    def at(omega1: float, fn=harmonic_isotropy) -> float:
        J = np.zeros((m, 12))
        J[:, :m] = np.diag(np.sqrt([omega1] + [1.0] * (m - 1)))
        return fn(U @ J @ V)

    h = 1e-6
    assert at(0.0) == 0.0
    assert (at(h) - at(0.0)) / h == pytest.approx(m * m / (m - 1), rel=1e-5)
    if m == 3:
        assert (at(h) - at(0.0)) / h == pytest.approx(4.5, rel=1e-5)
    for steep in (lci, isotropy):  # slopes ~ ω^(-1/2), ω^(-2/3): far steeper than Δ_H
        assert (at(h, steep) - at(0.0, steep)) / h > 100 * m * m / (m - 1)


# --- bounds and identities (hypothesis) -----------------------------------------------------------


@pytest.mark.parametrize("m, n", [(3, 11), (6, 12)])
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_normalised_measures_are_bounded_in_0_1(m, n, data):
    J, W = data.draw(shaped(m, n))
    every = all_measures(J, W)
    bounded = [lci(J), isotropy(J), harmonic_isotropy(J), whim(J, W)]
    bounded += [every.lci, every.isotropy, every.harmonic_isotropy, every.whim]
    for v in bounded:
        assert 0.0 <= v <= BOUND
    for v in (yoshikawa(J), hmmi(J), every.yoshikawa, every.hmmi):
        assert math.isfinite(v) and v >= 0.0


@pytest.mark.parametrize("m, n", [(3, 11), (6, 12)])
@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_whim_with_identity_weight_is_harmonic_isotropy(m, n, data):
    J = data.draw(jacobians(m, n))
    eig_path = all_measures(J).harmonic_isotropy
    assert whim(J, np.eye(m)) == pytest.approx(eig_path, rel=1e-9, abs=1e-12)
    # The m = 3 closed form is exact up to its documented resolution (zeroes Δ_H < 5e-7).
    assert harmonic_isotropy(J) == pytest.approx(eig_path, rel=1e-6, abs=1e-6)


@pytest.mark.parametrize("m, n", [(3, 11), (6, 12)])
@settings(max_examples=100, deadline=None)
@given(data=st.data(), c=st.floats(1e-3, 1e3))
def test_whim_is_invariant_to_scaling_the_weight(m, n, data, c):
    J, W = data.draw(shaped(m, n))
    assert whim(J, c * W) == pytest.approx(whim(J, W), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("m, n", [(3, 11), (6, 12)])
@given(seed=SEEDS, s=st.floats(1e-2, 1e2))
def test_whim_is_one_when_the_velocity_ellipsoid_matches_the_task(m, n, seed, s):
    rng = np.random.default_rng(seed)
    W = random_weight(rng, m)
    Q = orthogonal(rng, n)[:m]  # orthonormal rows
    J = s * sqrtm_psd(W) @ Q  # J Jᵀ = s² W
    assert whim(J, W) == pytest.approx(1.0, rel=1e-9)
    assert whim(J, W) <= BOUND


@pytest.mark.parametrize("m, n", [(3, 11), (6, 12)])
@given(seed=SEEDS)
def test_measures_match_independent_numpy(m, n, seed):
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((m, n)) * rng.uniform(0.1, 10.0, size=(m, 1))
    W = random_weight(rng, m)
    omega = reference_spectrum(J)
    every = all_measures(J, W)
    assert yoshikawa(J) == pytest.approx(math.sqrt(np.linalg.det(J @ J.T)), rel=1e-10)
    assert lci(J) == pytest.approx(math.sqrt(omega[0] / omega[-1]), rel=1e-10)
    assert isotropy(J) == pytest.approx(np.prod(omega) ** (1 / m) / omega.mean(), rel=1e-10)
    assert hmmi(J) == pytest.approx(1 / math.sqrt(np.trace(np.linalg.inv(J @ J.T))), rel=1e-10)
    assert harmonic_isotropy(J) == pytest.approx(reference_harmonic(J), rel=1e-10)
    assert every.harmonic_isotropy == pytest.approx(reference_harmonic(J), rel=1e-10)
    assert whim(J, W) == pytest.approx(reference_whim(J, W), rel=1e-10)
    assert every.whim == pytest.approx(reference_whim(J, W), rel=1e-10)


@given(seed=SEEDS)
def test_m3_closed_form_equals_the_eigvalsh_path(seed):
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((3, 11)) * rng.uniform(0.1, 10.0, size=(3, 1))
    closed = harmonic_isotropy(J)
    assert closed == pytest.approx(all_measures(J).harmonic_isotropy, rel=1e-10)
    omega = reference_spectrum(J)
    assert closed == pytest.approx(9 / (omega.sum() * (1 / omega).sum()), rel=1e-10)
    batch = harmonic_isotropy(J[None])
    assert batch[0] == pytest.approx(all_measures(J[None]).harmonic_isotropy[0], rel=1e-10)


# --- single blocks and batches -----------------------------------------------------------------


def mixed_stack(m: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """(2, 4, m, n): random, rank-deficient, zero and nearly singular blocks."""
    blocks = [rng.standard_normal((m, n)) for _ in range(4)]
    zero_row = rng.standard_normal((m, n))
    zero_row[-1] = 0.0
    thin = rng.standard_normal((m, m - 1)) @ rng.standard_normal((m - 1, n))
    nearly = block_with_spectrum([1e-18] + [1.0] * (m - 1), rng, n)
    blocks += [zero_row, thin, np.zeros((m, n)), nearly]
    return np.stack(blocks).reshape(2, 4, m, n)


@pytest.mark.parametrize("m, n", [(3, 11), (6, 12)])
def test_batched_results_equal_the_per_block_results(m, n):
    rng = np.random.default_rng(7)
    Js = mixed_stack(m, n, rng)
    W = random_weight(rng, m)
    dJs = rng.standard_normal((2, 4, n, m, n))
    per_block = [(i, j) for i in range(2) for j in range(4)]

    def check(batched, single):
        assert isinstance(batched, np.ndarray)
        for i, j in per_block:
            value = single(Js[i, j])
            assert np.isfinite(value).all()
            np.testing.assert_allclose(batched[i, j], value, rtol=1e-9, atol=1e-12)

    for fn in UNWEIGHTED:
        check(fn(Js), fn)
        assert type(fn(Js[0, 0])) is float
    check(whim(Js, W), lambda J: whim(J, W))
    assert type(whim(Js[0, 0], W)) is float
    every = all_measures(Js, W)
    for name in Measures._fields:
        check(getattr(every, name), lambda J, name=name: getattr(all_measures(J, W), name))
        assert type(getattr(all_measures(Js[0, 0], W), name)) is float
    grad_h, grad_w = harmonic_isotropy_gradient(Js, dJs), whim_gradient(Js, W, dJs)
    assert grad_h.shape == grad_w.shape == (2, 4, n)
    for i, j in per_block:
        single_h = harmonic_isotropy_gradient(Js[i, j], dJs[i, j])
        single_w = whim_gradient(Js[i, j], W, dJs[i, j])
        np.testing.assert_allclose(grad_h[i, j], single_h, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(grad_w[i, j], single_w, rtol=1e-9, atol=1e-12)


def test_a_large_m3_batch_matches_eigvalsh():
    rng = np.random.default_rng(11)
    Js = rng.standard_normal((1000, 3, 11))
    omega = np.linalg.eigvalsh(Js @ Js.transpose(0, 2, 1))
    expected = 9 / (omega.sum(axis=-1) * (1 / omega).sum(axis=-1))
    np.testing.assert_allclose(harmonic_isotropy(Js), expected, rtol=1e-10)


# --- singular and degenerate blocks ------------------------------------------------------------


def singular_blocks(m: int, n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(5)
    J = rng.standard_normal((m, n))
    zero_row = J.copy()
    zero_row[1] = 0.0
    parallel = J.copy()
    parallel[-1] = 2.5 * parallel[0]
    dependent = J.copy()
    dependent[-1] = 0.3 * J[0] - 0.7 * J[1]
    return {
        "zero row": zero_row,
        "parallel rows": parallel,
        "dependent rows": dependent,
        "fewer columns than rows": J[:, : m - 1],
        "thin product": rng.standard_normal((m, 1)) @ rng.standard_normal((1, n)),
        "J = 0": np.zeros((m, n)),
    }


@pytest.mark.parametrize("m, n", [(3, 11), (6, 12)])
def test_rank_deficient_blocks_give_zero_never_nan(m, n):
    blocks = singular_blocks(m, n)
    W = random_weight(np.random.default_rng(0), m)
    for name, J in blocks.items():
        for fn in UNWEIGHTED:
            assert fn(J) == 0.0, (name, fn.__name__)
        assert whim(J, W) == 0.0, name
        assert all_measures(J, W) == (0.0,) * 6, name
        assert all_measures(J) == (0.0,) * 6, name
    same_n = np.stack([J for J in blocks.values() if J.shape == (m, n)])
    for fn in UNWEIGHTED:
        assert np.array_equal(fn(same_n), np.zeros(len(same_n))), fn.__name__
    assert np.array_equal(whim(same_n, W), np.zeros(len(same_n)))
    for values in all_measures(same_n, W):
        assert np.array_equal(values, np.zeros(len(same_n)))


@pytest.mark.parametrize("m, n", [(3, 11), (6, 12)])
def test_nearly_singular_blocks_are_finite(m, n):
    rng = np.random.default_rng(9)
    J = block_with_spectrum([1e-18] + [1.0] * (m - 1), rng, n)
    every = all_measures(J, random_weight(rng, m))
    for v in (*every, *(fn(J) for fn in UNWEIGHTED)):
        assert math.isfinite(v) and v >= 0.0
    assert max(every.lci, every.isotropy, every.harmonic_isotropy, every.whim) <= 1e-6
    assert max(every.yoshikawa, every.hmmi, harmonic_isotropy(J)) <= 2e-9
    assert np.isfinite(harmonic_isotropy_gradient(J, rng.standard_normal((n, m, n)))).all()


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # numpy, for 1e200
@pytest.mark.parametrize("fn", [*UNWEIGHTED, lambda J: whim(J, np.eye(J.shape[-2]))])
@pytest.mark.parametrize("shape", [(3, 11), (6, 12), (4, 3, 11), (2, 6, 12)])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e200])
def test_non_finite_jacobians_are_rejected(fn, shape, bad):
    J = np.ones(shape)
    J[..., 0, 1] = bad
    with pytest.raises(ValueError, match="J must be finite"):
        fn(J)


def test_jacobians_of_the_wrong_rank_are_rejected():
    for J in (np.ones(3), 1.0, np.ones((0, 4))):
        with pytest.raises(ValueError, match=r"J must have shape \(m, n\)"):
            harmonic_isotropy(J)


# --- weights -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "W, message",
    [
        (np.diag([1.0, math.nan, 1.0]), "non-finite"),
        (np.diag([1.0, math.inf, 1.0]), "non-finite"),
        (np.ones(3), "2-D square"),
        (np.ones((3, 2)), "2-D square"),
        (np.ones((3, 3, 3)), "2-D square"),
        (np.eye(2), r"wrong size: expected 3×3"),
        (np.eye(6), r"wrong size: expected 3×3"),
        (np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "not symmetric"),
        (np.diag([1.0, -1.0, 1.0]), "not positive semi-definite"),
        (np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "not positive semi-def"),
        (np.zeros((3, 3)), r"all zero \(trace 0\)"),
    ],
)
def test_bad_weights_are_rejected_with_the_reason(W, message):
    J = np.random.default_rng(0).standard_normal((3, 11))
    with pytest.raises(ValueError, match=message):
        validate_weight(W, 3)
    with pytest.raises(ValueError, match=message):
        whim(J, W)
    with pytest.raises(ValueError, match=message):
        all_measures(J, W)
    with pytest.raises(ValueError, match=message):
        whim_gradient(J, W, np.zeros((11, 3, 11)))


def test_validate_weight_returns_a_symmetric_read_only_copy():
    W = W_PEG.copy()
    W[0, 1] = 1e-13  # asymmetric within the tolerance
    out = validate_weight(W, 3)
    assert out.dtype == np.float64 and not out.flags.writeable
    assert np.array_equal(out, out.T)
    W[2, 2] = 99.0
    assert out[2, 2] == 10.0
    assert np.array_equal(validate_weight([[2, 0], [0, 0]], 2), np.diag([2.0, 0.0]))  # PSD is fine


# --- the Jacobian block ------------------------------------------------------------------------


def test_jacobian_block_selects_rows_and_columns():
    rng = np.random.default_rng(2)
    J_base = rng.standard_normal((6, 12))
    is_revolute = np.array([False] + [True] * 11)
    expected_rows = {"translational": J_base[:3], "rotational": J_base[3:], "all": J_base}
    expected_cols = {"revolute": is_revolute, "prismatic": ~is_revolute, "all": slice(None)}
    for rows, sub in expected_rows.items():
        for cols, keep in expected_cols.items():
            block = jacobian_block(J_base, is_revolute, rows, cols)
            assert np.array_equal(block, sub[:, keep]), (rows, cols)
    assert np.array_equal(jacobian_block(J_base, is_revolute), J_base[:3, 1:])  # paper default
    batch = np.stack([J_base, 2 * J_base])
    assert np.array_equal(jacobian_block(batch, is_revolute)[1], 2 * J_base[:3, 1:])


def test_jacobian_block_rejects_bad_arguments():
    J_base, mask = np.zeros((6, 4)), np.ones(4, dtype=bool)
    with pytest.raises(
        ValueError,
        match=r"rows must be one of \['translational', 'rotational', 'all'\], got 'linear'",
    ):
        jacobian_block(J_base, mask, rows="linear")
    with pytest.raises(
        ValueError, match=r"cols must be one of \['revolute', 'prismatic', 'all'\], got 'joints'"
    ):
        jacobian_block(J_base, mask, cols="joints")
    with pytest.raises(ValueError, match="bool array of shape"):
        jacobian_block(J_base, np.ones(4, dtype=int))
    with pytest.raises(ValueError, match="bool array of shape"):
        jacobian_block(J_base, np.ones(5, dtype=bool))
    with pytest.raises(ValueError, match=r"J_base must have shape \(6, n\)"):
        jacobian_block(np.zeros((3, 4)), mask)


# --- damping factor ----------------------------------------------------------------------------


@given(
    M=st.floats(0.0, 2.0),
    lambda_max=st.floats(0.0, 1.0),
    threshold=st.floats(1e-3, 1.0),
)
def test_damping_factor_is_eq_9(M, lambda_max, threshold):
    expected = lambda_max * (1 - M / threshold) if threshold >= M else 0.0
    assert damping_factor(M, lambda_max, threshold) == pytest.approx(expected, abs=1e-15)
    assert type(damping_factor(M, lambda_max, threshold)) is float
    batch = damping_factor(np.array([M, M]), lambda_max, threshold)
    np.testing.assert_allclose(batch, [expected, expected], atol=1e-15)


def test_damping_factor_end_points():
    assert damping_factor(0.0, 0.02, 0.1) == 0.02
    assert damping_factor(0.1, 0.02, 0.1) == 0.0
    assert damping_factor(0.5, 0.02, 0.1) == 0.0
    assert damping_factor(np.float64(0.05), 0.02, 0.1) == pytest.approx(0.01)


@pytest.mark.parametrize(
    "args, message",
    [
        ((0.5, -0.01, 0.1), "lambda_max"),
        ((0.5, math.nan, 0.1), "lambda_max"),
        ((0.5, 0.02, 0.0), "threshold"),
        ((0.5, 0.02, -0.1), "threshold"),
        ((0.5, 0.02, math.inf), "threshold"),
        ((math.nan, 0.02, 0.1), "measure_value"),
        ((np.array([0.1, math.nan]), 0.02, 0.1), "measure_value"),
    ],
)
def test_damping_factor_rejects_bad_arguments(args, message):
    with pytest.raises(ValueError, match=message):
        damping_factor(*args)


# --- Figure 4 ----------------------------------------------------------------------------------


def test_figure_4_harmonic_isotropy_damps_best():
    """det((J Jᵀ + λ I)⁻¹) over ω₁ with ω₂ = ω₃ = 1, λ from eq. (9), λ_max = 0.02, H₀ = 0.1.

    Closed forms of the three peaks: with Δ_H, λ → λ_max as ω₁ → 0, so the peak is
    1 / (λ_max (1 + λ_max)²) ≈ 48; with the LCI damping stops at LCI = H₀, ω₁ = H₀², where the
    undamped 1/ω₁ = 100; with Δ it stops at the root of Δ(ω₁) = H₀, ω₁ ≈ 3e-4, so ≈ 3400.
    """
    lambda_max, h0 = 0.02, 0.1
    omega1 = np.unique(
        np.concatenate([np.geomspace(1e-6, 1.0, 40001), np.linspace(1e-6, 1, 40001)])
    )
    Js = np.zeros((omega1.size, 3, 11))
    Js[:, 0, 0] = np.sqrt(omega1)
    Js[:, 1, 1] = Js[:, 2, 2] = 1.0
    every = all_measures(Js)
    np.testing.assert_allclose(harmonic_isotropy(Js), every.harmonic_isotropy, rtol=1e-10)

    def peak(measure: np.ndarray) -> tuple[float, float]:
        lam = damping_factor(measure, lambda_max, h0)
        f = 1.0 / ((omega1 + lam) * (1.0 + lam) ** 2)  # det of diag(ω + λ)⁻¹
        return float(f.max()), float(omega1[f.argmax()])

    peak_h, at_h = peak(every.harmonic_isotropy)
    peak_lci, at_lci = peak(every.lci)
    peak_iso, at_iso = peak(every.isotropy)

    # Δ(ω₁) = H₀ by bisection on the closed form ω^(1/3) / ((ω + 2) / 3), increasing on (0, 1].
    lo, hi = 1e-8, 1e-2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mid ** (1 / 3) / ((mid + 2) / 3) < h0 else (lo, mid)
    omega_iso = 0.5 * (lo + hi)

    assert peak_h == pytest.approx(1 / (lambda_max * (1 + lambda_max) ** 2), rel=1e-3)
    assert at_h == omega1[0]  # Δ_H damps hardest right at the singularity
    assert peak_lci == pytest.approx(1 / h0**2, rel=1e-3)
    assert at_lci == pytest.approx(h0**2, rel=1e-2)
    assert peak_iso == pytest.approx(1 / omega_iso, rel=1e-3)
    assert at_iso == pytest.approx(omega_iso, rel=1e-2)
    assert peak_h < peak_lci < peak_iso
    assert peak_lci > 2 * peak_h  # LCI: about twice the velocity peak
    assert peak_iso > 60 * peak_h  # Δ: about 70 times
    assert 1.0 / omega1[0] > 100 * peak_iso  # undamped (λ = 0): 1/ω₁ grows without bound


# --- gradients ---------------------------------------------------------------------------------


def central_difference(f, J0: np.ndarray, E: np.ndarray, q: np.ndarray, h: float = 1e-6):
    """∂f(J0 + Σ q_i E_i)/∂q_i by central differences."""

    def at(q):
        return f(J0 + np.tensordot(q, E, axes=1))

    return np.array([(at(q + h * e) - at(q - h * e)) / (2 * h) for e in np.eye(q.size)])


@pytest.mark.parametrize("m, n", [(3, 11), (6, 12)])
@settings(max_examples=25, deadline=None)
@given(seed=SEEDS)
def test_gradients_match_central_differences(m, n, seed):
    rng = np.random.default_rng(seed)
    J0 = rng.standard_normal((m, n))
    E = rng.standard_normal((n, m, n))  # dJ/dq_i = E_i exactly on J(q) = J0 + Σ q_i E_i
    q = 0.1 * rng.standard_normal(n)
    W = random_weight(rng, m)
    J = J0 + np.tensordot(q, E, axes=1)
    assume(np.linalg.cond(J) < 30)  # keeps the finite-difference error well below rtol
    fd_h = central_difference(harmonic_isotropy, J0, E, q)
    fd_w = central_difference(lambda J: whim(J, W), J0, E, q)
    scale_h, scale_w = np.abs(fd_h).max(), np.abs(fd_w).max()
    np.testing.assert_allclose(
        harmonic_isotropy_gradient(J, E), fd_h, rtol=1e-6, atol=1e-7 * scale_h
    )
    np.testing.assert_allclose(whim_gradient(J, W, E), fd_w, rtol=1e-6, atol=1e-7 * scale_w)
    np.testing.assert_allclose(
        whim_gradient(J, np.eye(m), E), harmonic_isotropy_gradient(J, E), rtol=1e-9, atol=1e-12
    )


@pytest.mark.parametrize("m, n", [(3, 11), (6, 12)])
def test_gradients_are_finite_at_rank_deficiency(m, n):
    """Δ falls like σ_min² near a singularity, so its gradient there is finite (and ≈ 0)."""
    rng = np.random.default_rng(4)
    E = rng.standard_normal((n, m, n))
    W = random_weight(rng, m)
    for name, J in singular_blocks(m, n).items():
        if J.shape != (m, n):
            continue
        for grad, f in (
            (harmonic_isotropy_gradient(J, E), harmonic_isotropy),
            (whim_gradient(J, W, E), lambda J: whim(J, W)),
        ):
            assert np.isfinite(grad).all(), name
            assert np.abs(grad).max() <= 1e-9, name
            fd = central_difference(f, J, E, np.zeros(n))
            np.testing.assert_allclose(grad, fd, atol=1e-7, err_msg=name)
    assert np.array_equal(harmonic_isotropy_gradient(np.zeros((m, n)), E), np.zeros(n))
    assert np.array_equal(whim_gradient(np.zeros((m, n)), W, E), np.zeros(n))


def test_gradient_shapes_are_checked():
    J = np.ones((3, 11))
    for dJ in (np.ones((3, 11)), np.ones((5, 3, 10)), np.ones((2, 5, 3, 11))):
        with pytest.raises(ValueError, match="dJ must have shape"):
            harmonic_isotropy_gradient(J, dJ)
    dJ = np.ones((5, 3, 11))
    dJ[0, 0, 0] = math.nan
    with pytest.raises(ValueError, match="dJ must be finite"):
        harmonic_isotropy_gradient(J, dJ)


def test_module_exports():
    assert set(measures.__all__) >= {"Rows", "Cols", "Measures", "jacobian_block", "whim"}
