"""Manipulability measures of a Jacobian block and the variable damping factor.

Sections 2.3-2.4 of the CRAM paper (eqs. 9-20). Every measure is a function of the eigenvalues
ω ≥ 0 of A = J Jᵀ, where J is one homogeneous block of the base Jacobian (eq. 6), by default its
translational rows and revolute columns, shape (m, n) = (3, n_revolute), units [m/rad] so ω is in
[m²/rad²]. Each measure takes a single block (m, n) and returns a Python float, or a batch
(..., m, n) and returns an array (...,).

Numerical rank:
    A = J Jᵀ is formed in floating point, so its eigenvalues carry an absolute error of about
    1e-16 · tr(A). Eigenvalues at or below ``1e-14 · tr(A)`` are treated as zero: the block is
    rank-deficient and μ, LCI, Δ, HMMI, Δ_H and Δ_W are all 0 (never NaN). The m = 3 closed form
    of Δ_H works from det(A), whose error is about 1e-16 · tr(A)³; it returns 0 when
    det(A) ≤ 1e-14 · tr(A)³, which zeroes values of Δ_H below about 5e-7 (reached only when two
    eigenvalues are small together).
"""

from __future__ import annotations

import math
import weakref
from typing import Literal, NamedTuple, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cram_teleop.core import _kernels

__all__ = [
    "Cols",
    "Measures",
    "Rows",
    "all_measures",
    "damping_factor",
    "harmonic_isotropy",
    "harmonic_isotropy_gradient",
    "hmmi",
    "isotropy",
    "jacobian_block",
    "lci",
    "validate_weight",
    "whim",
    "whim_gradient",
    "yoshikawa",
]

Rows = Literal["translational", "rotational", "all"]
Cols = Literal["revolute", "prismatic", "all"]

_ROW_SLICES = {"translational": slice(0, 3), "rotational": slice(3, 6), "all": slice(0, 6)}
_F64 = np.dtype(np.float64)
_RANK_RTOL = 1e-14  # eigenvalues <= this * tr(A) count as zero (see the module docstring)
_NO_WEIGHT = np.zeros((0, 0))
_NON_FINITE_J = (
    "J must be finite: it has NaN or infinite entries, or entries so large that J Jᵀ overflows"
)


class Measures(NamedTuple):
    """All the measures of one block (floats) or of a batch (arrays (...,)).

    Attributes:
        yoshikawa: μ, eq. (10) [(m/rad)^m].
        lci: local conditioning index, eq. (11), in [0, 1].
        isotropy: Δ, measure of isotropy, eq. (12), in [0, 1].
        hmmi: harmonic mean manipulability index, eq. (13) [m/rad].
        harmonic_isotropy: Δ_H, eq. (17), in [0, 1].
        whim: Δ_W, weighted harmonic isotropy measure, eq. (18), in [0, 1].
    """

    yoshikawa: float | NDArray[np.float64]
    lci: float | NDArray[np.float64]
    isotropy: float | NDArray[np.float64]
    hmmi: float | NDArray[np.float64]
    harmonic_isotropy: float | NDArray[np.float64]
    whim: float | NDArray[np.float64]


def jacobian_block(
    J_base: ArrayLike,
    is_revolute: ArrayLike,
    rows: Rows = "translational",
    cols: Cols = "revolute",
) -> NDArray[np.float64]:
    """The homogeneous block of a base Jacobian that a measure should see (section 2.3).

    Mixing prismatic and revolute columns, or translational and rotational rows, makes J Jᵀ
    non-homogeneous in units; the paper uses translational rows × revolute columns.

    Args:
        J_base: base-aligned Jacobian (6, n) or (..., 6, n); rows 0:3 linear [m/s per joint
            rate], rows 3:6 angular [rad/s per joint rate].
        is_revolute: bool mask (n,), True for revolute joints.
        rows: "translational" (rows 0:3), "rotational" (rows 3:6) or "all".
        cols: "revolute", "prismatic" or "all" (columns chosen with `is_revolute`).

    Returns:
        A new array (m, k) or (..., m, k).

    Raises:
        ValueError: `rows` or `cols` is not one of the allowed names, or a shape is wrong.
    """
    if rows not in _ROW_SLICES:
        raise ValueError(f"rows must be one of {list(get_args(Rows))}, got {rows!r}")
    if cols not in get_args(Cols):
        raise ValueError(f"cols must be one of {list(get_args(Cols))}, got {cols!r}")
    J_base = np.asarray(J_base, dtype=_F64)
    if J_base.ndim < 2 or J_base.shape[-2] != 6:
        raise ValueError(f"J_base must have shape (6, n) or (..., 6, n), got {J_base.shape}")
    mask = np.asarray(is_revolute)
    if mask.dtype != np.bool_ or mask.shape != J_base.shape[-1:]:
        raise ValueError(
            f"is_revolute must be a bool array of shape ({J_base.shape[-1]},), "
            f"got dtype {mask.dtype} and shape {mask.shape}"
        )
    if cols == "prismatic":
        mask = ~mask
    elif cols == "all":
        mask = np.ones_like(mask)
    return J_base[..., _ROW_SLICES[rows], :][..., mask]


def yoshikawa(J: ArrayLike) -> float | NDArray[np.float64]:
    """Yoshikawa's manipulability μ = sqrt(det(J Jᵀ)) = sqrt(ω_1 ⋯ ω_m), eq. (10).

    Args:
        J: block (m, n) or batch (..., m, n) [m/rad].

    Returns:
        μ [(m/rad)^m], proportional to the volume of the velocity ellipsoid; 0 at rank < m.

    Raises:
        ValueError: J is not finite or not at least 2-D.
    """
    return _spectral(_as_jacobian(J)).yoshikawa


def lci(J: ArrayLike) -> float | NDArray[np.float64]:
    """Local conditioning index sqrt(ω_min / ω_max), eq. (11).

    Args:
        J: block (m, n) or batch (..., m, n).

    Returns:
        LCI in [0, 1]; 0 at rank < m and when J = 0.

    Raises:
        ValueError: J is not finite or not at least 2-D.
    """
    return _spectral(_as_jacobian(J)).lci


def isotropy(J: ArrayLike) -> float | NDArray[np.float64]:
    """Measure of isotropy Δ = (Π ω)^(1/m) / (Σ ω / m), eq. (12).

    Args:
        J: block (m, n) or batch (..., m, n).

    Returns:
        Δ in [0, 1]: geometric over arithmetic mean of the eigenvalues; 0 at rank < m.

    Raises:
        ValueError: J is not finite or not at least 2-D.
    """
    return _spectral(_as_jacobian(J)).isotropy


def hmmi(J: ArrayLike) -> float | NDArray[np.float64]:
    """Harmonic mean manipulability index sqrt(1 / tr((J Jᵀ)⁻¹)), eq. (13).

    Args:
        J: block (m, n) or batch (..., m, n) [m/rad].

    Returns:
        HMMI [m/rad]; 0 at rank < m.

    Raises:
        ValueError: J is not finite or not at least 2-D.
    """
    return _spectral(_as_jacobian(J)).hmmi


def harmonic_isotropy(J: ArrayLike) -> float | NDArray[np.float64]:
    """Harmonic isotropy Δ_H = m² / (tr(J Jᵀ) · tr((J Jᵀ)⁻¹)), eqs. (14)-(17).

    The harmonic over the arithmetic mean of the eigenvalues; near a singularity it falls
    linearly in the smallest eigenvalue. For m = 3 it uses the closed form
    Δ_H = 9 det(A) / (tr(A) · tr(adj A)), A = J Jᵀ, with no eigen-decomposition.

    Args:
        J: block (m, n) or batch (..., m, n).

    Returns:
        Δ_H in [0, 1]; 0 at rank < m (see the module docstring for the numerical rank).

    Raises:
        ValueError: J is not finite or not at least 2-D.
    """
    J = np.asarray(J, dtype=_F64)
    if J.ndim == 2 and J.shape[0] == 3:  # one block: the same closed form, compiled
        value = _kernels.harmonic_isotropy3(J)
        if value != value:  # nan: J Jᵀ is not finite
            raise ValueError(_NON_FINITE_J)
        return value
    J = _as_jacobian(J)
    if J.shape[-2] != 3:
        return _spectral(J).harmonic_isotropy
    r0, r1, r2 = J[..., 0, :], J[..., 1, :], J[..., 2, :]
    pairs = ((r0, r0), (r0, r1), (r0, r2), (r1, r1), (r1, r2), (r2, r2))
    a = [np.einsum("...k,...k->...", x, y) for x, y in pairs]
    s1 = a[0] + a[3] + a[5]
    if not np.isfinite(s1).all():
        raise ValueError(_NON_FINITE_J)
    c2, det = _invariants3(_div(1.0, s1, s1 > 0.0), *a)
    return _div(9.0 * det, c2, det > _RANK_RTOL)


def whim(J: ArrayLike, W: ArrayLike) -> float | NDArray[np.float64]:
    """Weighted harmonic isotropy measure Δ_W, eq. (18).

    Δ_W = tr(W)² / (tr(W² (J Jᵀ)⁻¹) · tr(J Jᵀ)). W is the task ellipsoid (eq. 19); only its
    shape matters (Δ_W is invariant to scaling W), and Δ_W = 1 when J Jᵀ ∝ W. W = I gives Δ_H.
    Computed in the eigenbasis of J Jᵀ, tr(W² A⁻¹) = Σ_i |W u_i|² / ω_i, for every m: unlike
    the m = 3 form with adj(A), it stays accurate (and ≤ 1) when W is singular and J nearly so.

    Args:
        J: block (m, n) or batch (..., m, n).
        W: task weight (m, m), symmetric positive semi-definite, non-zero.

    Returns:
        Δ_W in [0, 1]; 0 at rank < m.

    Raises:
        ValueError: J is not finite or not at least 2-D, or W is not a valid weight
            (see `validate_weight`).
    """
    J = _as_jacobian(J)
    return _spectral(J, validate_weight(W, J.shape[-2])).whim


def all_measures(J: ArrayLike, W: ArrayLike | None = None) -> Measures:
    """Every measure of eqs. (10)-(18) from one eigen-decomposition of J Jᵀ.

    Args:
        J: block (m, n) or batch (..., m, n).
        W: task weight (m, m) for Δ_W; None means W = I, so `whim` equals `harmonic_isotropy`.

    Returns:
        The measures, floats for one block and arrays (...,) for a batch.

    Raises:
        ValueError: J is not finite or not at least 2-D, or W is not a valid weight.
    """
    J = _as_jacobian(J)
    return _spectral(J, None if W is None else validate_weight(W, J.shape[-2]))


_VALIDATED: weakref.WeakValueDictionary[int, np.ndarray] = weakref.WeakValueDictionary()
"""Arrays returned by `validate_weight`, so that passing one back costs nothing."""


def validate_weight(W: ArrayLike, m: int) -> NDArray[np.float64]:
    """Check a task weight matrix W for Δ_W (eq. 18) and return a read-only copy.

    Args:
        W: candidate weight (m, m): finite, symmetric (to 1e-9 relative), positive
            semi-definite (smallest eigenvalue ≥ -1e-12 · max|W|), not all zero.
        m: task-space dimension, the number of rows of the Jacobian block.

    Returns:
        The symmetrised float64 copy (W + Wᵀ) / 2 (m, m), read-only. Passing that copy back
        in (e.g. the W of `IKParams`, validated once) returns it at once: validate at the
        boundary, then trust.

    Raises:
        ValueError: naming the first failed check: non-finite entries, not a 2-D square matrix,
            wrong size, not symmetric, not positive semi-definite, or all zero (trace 0).
    """
    if _VALIDATED.get(id(W)) is W and W.shape == (m, m) and not W.flags.writeable:
        return W  # this very array was validated before (and is read-only): trust it
    W = np.array(W, dtype=_F64)
    if not np.isfinite(W).all():
        raise ValueError("W has non-finite entries (NaN or infinity)")
    if W.ndim != 2 or W.shape[0] != W.shape[1]:
        raise ValueError(f"W must be a 2-D square matrix, got shape {W.shape}")
    if W.shape != (m, m):
        raise ValueError(f"W has the wrong size: expected {m}×{m} (m = {m}), got {W.shape}")
    scale = float(np.abs(W).max())
    if scale == 0.0:
        raise ValueError("W is all zero (trace 0): the task ellipsoid needs a non-zero axis")
    asymmetry = float(np.abs(W - W.T).max())
    if asymmetry > 1e-9 * scale:
        raise ValueError(f"W is not symmetric: max |W - Wᵀ| = {asymmetry:.3g}")
    W = 0.5 * (W + W.T)
    lowest = float(np.linalg.eigvalsh(W)[0])
    if lowest < -1e-12 * scale:
        raise ValueError(f"W is not positive semi-definite: smallest eigenvalue {lowest:.3g}")
    W.setflags(write=False)
    _VALIDATED[id(W)] = W
    return W


def damping_factor(
    measure_value: ArrayLike, lambda_max: float, threshold: float
) -> float | NDArray[np.float64]:
    """Variable damping factor λ of the damped pseudoinverse, eqs. (9) and (20).

    λ = λ_max (1 - M / M_0) for M ≤ M_0, else 0.

    Args:
        measure_value: M, the manipulability measure (a float or an array), e.g. Δ_H.
        lambda_max: λ_max ≥ 0, the damping at M = 0, in the units of J Jᵀ (e.g. [m²]).
        threshold: M_0 > 0 (H_0 in eq. 20), the measure value below which damping starts.

    Returns:
        λ, a float for a scalar measure, else an array of its shape.

    Raises:
        ValueError: a non-finite input, λ_max < 0 or M_0 ≤ 0.
    """
    if not (math.isfinite(lambda_max) and lambda_max >= 0.0):
        raise ValueError(f"lambda_max must be finite and >= 0, got {lambda_max!r}")
    if not (math.isfinite(threshold) and threshold > 0.0):
        raise ValueError(f"threshold must be finite and > 0, got {threshold!r}")
    if isinstance(measure_value, (float, int)):  # the per-tick case, without numpy overhead
        if not math.isfinite(measure_value):
            raise ValueError(f"measure_value must be finite, got {measure_value!r}")
        return lambda_max * max(0.0, 1.0 - measure_value / threshold)
    M = np.asarray(measure_value, dtype=_F64)
    if not np.isfinite(M).all():
        raise ValueError("measure_value must be finite")
    lam = lambda_max * np.maximum(0.0, 1.0 - M / threshold)
    return float(lam) if lam.ndim == 0 else lam


def harmonic_isotropy_gradient(J: ArrayLike, dJ: ArrayLike) -> NDArray[np.float64]:
    """Gradient of Δ_H (eq. 17) with respect to the joint vector.

    dΔ_H/dq_i = tr(G dA_i) = 2 Σ (G J) ⊙ ∂J/∂q_i, with G = ∂Δ_H/∂A = U diag(g) Uᵀ,
    g_i = Δ_H / (ω_i² Σ_j 1/ω_j) - Δ_H / Σ_j ω_j. At rank deficiency the eigenvalues are
    floored at 1e-14 · tr(A), which gives the finite limit (the gradient tends to 0 there,
    since Δ_H falls like σ_min²).

    Args:
        J: block (m, n) or batch (..., m, n).
        dJ: ∂J/∂q (k, m, n) or (..., k, m, n); dJ[..., i, :, :] = ∂J/∂q_i, sliced by the caller
            out of the full ∂J_base/∂q the same way as J.

    Returns:
        ∂Δ_H/∂q (k,) or (..., k) [1/rad or 1/m per joint]; zeros when J = 0.

    Raises:
        ValueError: J or dJ is not finite, or their shapes do not match.
    """
    return _gradient(J, dJ, None)


def whim_gradient(J: ArrayLike, W: ArrayLike, dJ: ArrayLike) -> NDArray[np.float64]:
    """Gradient of Δ_W (eq. 18) with respect to the joint vector.

    As `harmonic_isotropy_gradient` with G = Δ_W (A⁻¹ W² A⁻¹ / tr(W² A⁻¹) - I / tr(A)),
    computed in the eigenbasis A = U diag(ω) Uᵀ: A⁻¹ W² A⁻¹ = U [B_ij / (ω_i ω_j)] Uᵀ with
    B = Uᵀ W² U.

    Args:
        J: block (m, n) or batch (..., m, n).
        W: task weight (m, m), see `validate_weight`.
        dJ: ∂J/∂q (k, m, n) or (..., k, m, n), as in `harmonic_isotropy_gradient`.

    Returns:
        ∂Δ_W/∂q (k,) or (..., k); zeros when J = 0.

    Raises:
        ValueError: J or dJ is not finite, their shapes do not match, or W is not valid.
    """
    return _gradient(J, dJ, W)


# --- internals ---------------------------------------------------------------------------------


def _as_jacobian(J: ArrayLike) -> NDArray[np.float64]:
    J = np.asarray(J, dtype=_F64)
    if J.ndim < 2 or J.shape[-2] == 0:
        raise ValueError(f"J must have shape (m, n) or (..., m, n) with m >= 1, got {J.shape}")
    return J


def _eig(
    J: NDArray[np.float64], vectors: bool
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """Ascending eigenvalues (..., m) of A = J Jᵀ, clipped at 0, and the eigenvectors or None."""
    A = J @ J.swapaxes(-1, -2)
    if not np.isfinite(A).all():
        raise ValueError(_NON_FINITE_J)
    w, U = np.linalg.eigh(A) if vectors else (np.linalg.eigvalsh(A), None)
    return np.maximum(w, 0.0), U


def _spectral(J: NDArray[np.float64], W: NDArray[np.float64] | None = None) -> Measures:
    """Every measure from the spectrum of A = J Jᵀ (and its eigenvectors U when W is given).

    One block (m, n) goes to the compiled `_kernels.spectral_measures`; a batch is computed
    here with the same formulas. Below the numerical rank the spectrum is replaced by ones
    and the results are multiplied by the full-rank mask, so no division can fail. Products
    are taken of ω^(1/2) and ω^(1/m), not of ω, so that they cannot underflow for small J.
    """
    if J.ndim == 2:
        weighted = W is not None
        values = _kernels.spectral_measures(J, W if weighted else _NO_WEIGHT, weighted)
        if values[0] != values[0]:  # nan: J Jᵀ is not finite
            raise ValueError(_NON_FINITE_J)
        return Measures(*values)
    w, U = _eig(J, vectors=W is not None)
    m = w.shape[-1]
    full = w[..., 0] > _RANK_RTOL * w.sum(axis=-1)
    safe = np.where(full[..., None], w, 1.0)
    lo, hi, s1 = safe[..., 0], safe[..., -1], safe.sum(axis=-1)
    root, root_m = np.sqrt(safe).prod(axis=-1), (safe ** (1.0 / m)).prod(axis=-1)
    s_inv = (1.0 / safe).sum(axis=-1)
    harmonic = m * m / (s1 * s_inv) * full
    whim = harmonic
    if W is not None:
        WU = W @ U
        b = np.einsum("...ij,...ij->...j", WU, WU)  # b_j = |W u_j|² = (Uᵀ W² U)_jj
        t = (b / safe).sum(axis=-1)  # tr(W² A⁻¹)
        whim = float(np.trace(W)) ** 2 / (t * s1) * full
    return Measures(
        yoshikawa=root * full,
        lci=(lo / hi) ** 0.5 * full,
        isotropy=root_m * m / s1 * full,
        hmmi=s_inv**-0.5 * full,
        harmonic_isotropy=harmonic,
        whim=whim,
    )


def _invariants3(k, a00, a01, a02, a11, a12, a22):
    """tr(adj(kA)) and det(kA) of a symmetric 3 × 3 A given by its upper triangle.

    With k = 1 / tr(A) the results are O(1) whatever the scale of J, and det(kA) > 1e-14 is the
    rank test. Plain arithmetic, so it serves Python floats (one block) and arrays (a batch).
    """
    a00, a01, a02, a11, a12, a22 = a00 * k, a01 * k, a02 * k, a11 * k, a12 * k, a22 * k
    m00 = a11 * a22 - a12 * a12
    m11 = a00 * a22 - a02 * a02
    m22 = a00 * a11 - a01 * a01
    det = a00 * m00 + a01 * (a02 * a12 - a01 * a22) + a02 * (a01 * a12 - a02 * a11)
    return m00 + m11 + m22, det


def _div(num, den, ok):
    """num / den where `ok`, else 0, without warnings."""
    return np.where(ok, num / np.where(ok, den, 1.0), 0.0)


def _gradient(J: ArrayLike, dJ: ArrayLike, W: ArrayLike | None) -> NDArray[np.float64]:
    """∂Δ_W/∂q (W = None: Δ_H) via G = ∂Δ/∂A in the eigenbasis of A = J Jᵀ."""
    J = _as_jacobian(J)
    dJ = np.asarray(dJ, dtype=_F64)
    if dJ.ndim != J.ndim + 1 or dJ.shape[:-3] != J.shape[:-2] or dJ.shape[-2:] != J.shape[-2:]:
        raise ValueError(
            f"dJ must have shape {(*J.shape[:-2], 'k', *J.shape[-2:])} for J of shape "
            f"{J.shape}, got {dJ.shape}"
        )
    if not np.isfinite(dJ).all():
        raise ValueError("dJ must be finite: it has NaN or infinite entries")
    m = J.shape[-2]
    if W is not None:
        W = validate_weight(W, m)
    w, U = _eig(J, vectors=True)
    s1 = w.sum(axis=-1, keepdims=True)
    w = np.maximum(w, _RANK_RTOL * np.where(s1 > 0.0, s1, 1.0))  # finite limit at rank < m
    s1 = w.sum(axis=-1, keepdims=True)
    if W is None:
        B, tr_w = np.eye(m), float(m)
    else:
        WU = W @ U
        B, tr_w = WU.swapaxes(-1, -2) @ WU, float(np.trace(W))
    t = (np.einsum("...ii->...i", B) / w).sum(axis=-1, keepdims=True)  # tr(W² A⁻¹)
    s = 1.0 / (w * t)
    value = tr_w**2 / (t * s1)
    core = (tr_w**2 / s1)[..., None] * B * s[..., :, None] * s[..., None, :]
    core = core - (value / s1)[..., None] * np.eye(m)
    G = U @ core @ U.swapaxes(-1, -2)
    return 2.0 * np.einsum("...ab,...kab->...k", G @ J, dJ)
