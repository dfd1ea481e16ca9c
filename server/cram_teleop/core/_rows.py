"""The distance gradients of the collision checker's near pairs (the damper's rows), compiled.

For a pair with nearest points p_a, p_b and unit normal n (from shape a towards shape b),
all in the base frame {1}, the gradient of its distance is

    g = n' (J_b(p_b) - J_a(p_a)),    n' J(p) = n' J_v + (p x n)' J_w

where J(p) = J_v - [p]x J_w is the Jacobian of the point p fixed on a shape's body, from the
world Jacobian (J_v; J_w) (Pinocchio's `data.J` after `computeJointJacobians`: the linear
velocity of the body point at the base origin, and the angular velocity) restricted to the
columns of the joints that move the shape (none for an obstacle or the rail). Used by
`core.collision.CollisionChecker`.

Units: metres, radians; one row per pair, (m, n).
"""

from __future__ import annotations

from numba import njit
from numba import types as nt

__all__ = ["pair_gradients"]

_F2 = nt.Array(nt.float64, 2, "A", readonly=True)
_F3 = nt.Array(nt.float64, 3, "A", readonly=True)
_I1 = nt.Array(nt.int64, 1, "A", readonly=True)


@njit((_F3, _F2, _F2, _I1, _I1, _I1, nt.Array(nt.float64, 2, "A")), cache=True, nogil=True)
def pair_gradients(geo, J, support, pa, pb, ks, out):
    """Into `out` (m, n): the gradient g of each pair `ks[i]` (its shapes `pa[k]`, `pb[k]`)
    from `geo[i]` = (p_a, p_b, n) (3, 3) [m], the world Jacobian `J` (6, n) and each shape's
    `support` (1.0 in the columns of the joints that move it, else 0.0), as above."""
    n = J.shape[1]
    for i in range(ks.shape[0]):
        k = ks[i]
        nx, ny, nz = geo[i, 2, 0], geo[i, 2, 1], geo[i, 2, 2]
        for c in range(n):
            out[i, c] = 0.0
        for side in range(2):
            g = pb[k] if side == 1 else pa[k]
            sign = 1.0 if side == 1 else -1.0
            px, py, pz = geo[i, side, 0], geo[i, side, 1], geo[i, side, 2]
            cx = py * nz - pz * ny
            cy = pz * nx - px * nz
            cz = px * ny - py * nx
            for c in range(n):
                if support[g, c] != 0.0:
                    out[i, c] += sign * (
                        nx * J[0, c]
                        + ny * J[1, c]
                        + nz * J[2, c]
                        + cx * J[3, c]
                        + cy * J[4, c]
                        + cz * J[5, c]
                    )
