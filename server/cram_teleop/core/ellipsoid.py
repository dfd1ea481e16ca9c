"""Velocity (manipulability) and task ellipsoids as axes and radii, for drawing and tests.

The velocity ellipsoid of a Jacobian block J (m, n) is {J dq : |dq| <= 1}: its principal axes
are the eigenvectors u_i of A = J Jᵀ and its radii the singular values σ_i = sqrt(ω_i) of J
(section 2.3 of the CRAM paper, after eq. 10), taken from the SVD of J rather than as square
roots of eigenvalues of J Jᵀ: at a singularity the SVD's lost radius is ~eps |J|, while the
root of a rounded zero eigenvalue would be ~sqrt(eps) |J| = 1.5e-8 |J|. By default J is the
translational rows x revolute columns block (`measures.jacobian_block`), so the radii are
in [m/rad].

The task ellipsoid W (eq. 19) is compared to J Jᵀ, not to J: Δ_W = 1 exactly when
J Jᵀ ∝ W (eq. 18). So its radii are sqrt(eig(W)), and to overlay it on the velocity
ellipsoid it is scaled so that tr(W) = tr(J Jᵀ); the two then coincide when the arm's
manipulability matches the task's.

Axes come as the columns of a (3, 3) rotation (right-handed, det +1), ordered by ascending
radius, so column 0 is the short axis: the direction that becomes singular first.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Ellipsoid", "task_ellipsoid", "velocity_ellipsoid"]


class Ellipsoid(NamedTuple):
    """A centre-free 3-D ellipsoid {axes @ diag(radii) @ s : |s| <= 1}.

    Attributes:
        axes: (3, 3) rotation whose columns are the unit principal axes, ordered by ascending
            radius; each column's largest component is positive except that column 2 is
            negated when needed to make det(axes) = +1.
        radii: (3,) ascending radii, >= 0 (units of the input: [m/rad] for a velocity
            ellipsoid of the translational x revolute block).
    """

    axes: NDArray[np.float64]
    radii: NDArray[np.float64]

    @property
    def short_axis(self) -> NDArray[np.float64]:
        """Unit direction (3,) of the smallest radius: where the ellipsoid is thinnest."""
        return self.axes[:, 0]

    @property
    def matrix(self) -> NDArray[np.float64]:
        """The quadratic form axes @ diag(radii²) @ axesᵀ (3, 3) (= J Jᵀ for a velocity one)."""
        return (self.axes * self.radii**2) @ self.axes.T


def _oriented(U: NDArray[np.float64], radii: NDArray[np.float64]) -> Ellipsoid:
    """Ellipsoid from unit axes U (3, 3) (columns, ascending radius) and radii (3,) >= 0.

    Each column's largest component is made positive, then column 2 is negated if needed so
    that det(U) = +1.
    """
    U = np.array(U, dtype=np.float64)
    signs = np.where(U[np.argmax(np.abs(U), axis=0), np.arange(3)] < 0.0, -1.0, 1.0)
    U = U * signs
    if np.linalg.det(U) < 0.0:
        U[:, 2] = -U[:, 2]
    U.setflags(write=False)
    radii = np.array(radii, dtype=np.float64)
    radii.setflags(write=False)
    return Ellipsoid(U, radii)


def _from_symmetric(A: NDArray[np.float64]) -> Ellipsoid:
    """Ellipsoid with squared radii the eigenvalues of the symmetric PSD A (3, 3).

    eigh is backward stable: each eigenvalue is exact for a matrix within about eps * |A|_2
    of A. An eigenvalue below 3 * 3 eps * |A|_2 (three rounding errors of an entry, in each of
    three rows) is therefore zero within rounding and is set to exactly 0, so that a
    rank-deficient A has an exactly zero radius instead of sqrt(eps) * |A|^(1/2) ~ 1.5e-8.
    """
    w, U = np.linalg.eigh(A)  # ascending
    noise = 9.0 * np.finfo(np.float64).eps * max(float(np.abs(w).max()), 0.0)
    w = np.where(w <= noise, 0.0, w)
    return _oriented(U, np.sqrt(w))


def velocity_ellipsoid(J_block: ArrayLike) -> Ellipsoid:
    """The velocity ellipsoid of a Jacobian block: its SVD J = U diag(σ) Vᵀ.

    The axes are the left singular vectors (the eigenvectors of J Jᵀ) and the radii the
    singular values σ_i = sqrt(ω_i), computed from J directly so that they are accurate to
    about eps * |J| even where J Jᵀ is singular.

    Args:
        J_block: (3, n) block of the base Jacobian, e.g. translational rows x revolute
            columns [m/rad].

    Returns:
        Axes (3, 3) and ascending radii (3,) [units of J], the short axis first. A rank-deficient
        block (a singular configuration) has a zero radius along the lost direction.

    Raises:
        ValueError: J_block is not (3, n) or not finite.
    """
    J = np.asarray(J_block, dtype=np.float64)
    if J.ndim != 2 or J.shape[0] != 3:
        raise ValueError(f"J_block must have shape (3, n), got {J.shape}")
    if not np.isfinite(J).all():
        raise ValueError("J_block has non-finite entries")
    # The radii are the singular values of J itself, which the SVD gives to about eps * |J|:
    # a lost direction has a radius of order 1e-16, not the sqrt(eps) ~ 1.5e-8 that the square
    # root of a rounded zero eigenvalue of J Jᵀ would give.
    U, sigma, _ = np.linalg.svd(J, full_matrices=True)  # descending, min(3, n) values
    radii = np.zeros(3)
    radii[: sigma.size] = sigma
    return _oriented(U[:, ::-1], radii[::-1])


def task_ellipsoid(W: ArrayLike, trace: float | None = None) -> Ellipsoid:
    """The task ellipsoid of a weight W (eq. 19): axes of W, radii sqrt(eig(W)).

    Args:
        W: (3, 3) symmetric positive semi-definite task weight, not all zero; e.g.
            diag(1, 1, 10) for the paper's peg-in-hole task.
        trace: if given, W is first scaled to have this trace, e.g. tr(J Jᵀ) of the velocity
            ellipsoid it is drawn against (Δ_W is invariant to the scale of W).

    Returns:
        Axes (3, 3) and ascending radii (3,).

    Raises:
        ValueError: W is not a finite symmetric PSD (3, 3) matrix with a positive trace, or
            `trace` is negative or not finite.
    """
    W = np.asarray(W, dtype=np.float64)
    if W.shape != (3, 3) or not np.isfinite(W).all():
        raise ValueError(f"W must be a finite (3, 3) matrix, got shape {W.shape}")
    scale = float(np.abs(W).max())
    if scale == 0.0 or float(np.abs(W - W.T).max()) > 1e-9 * scale:
        raise ValueError("W must be symmetric and not all zero")
    W = 0.5 * (W + W.T)
    if float(np.linalg.eigvalsh(W)[0]) < -1e-12 * scale:
        raise ValueError("W must be positive semi-definite")
    tr = float(np.trace(W))
    if trace is not None:
        if not (np.isfinite(trace) and trace >= 0.0):
            raise ValueError(f"trace must be finite and >= 0, got {trace!r}")
        W = W * (trace / tr)
    return _from_symmetric(W)
