"""The velocity damper's projection, problem (2) of `core.damper`, in one compiled call.

    min_x  1/2 |S^-1 (x - dq)|^2 + 1/2 |A (x - dq)|^2   s.t.  G x >= b,  lo <= x <= hi

With H = S^-2 + A'A = L L' (Cholesky) and w = L' x, it is the projection of L' dq onto the
polytope (C L^-T) w >= c, C = (I; -I; G), c = (lo; -hi; b), solved by the dual active-set
method of Goldfarb and Idnani (1983) with an identity Hessian: start from the unconstrained
minimum, add the most violated row per iteration; the step direction is the new row's
normal projected off the active normals (a least-squares solve), and an active row whose
multiplier would become negative is dropped. It ends in a finite number of iterations, or
proves the problem infeasible. Used by `core.damper.project_step`.

Units: those of the step (metres, radians); rows (m, n).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba import types as nt

__all__ = ["FEASIBILITY_TOL", "MAX_ITERATIONS_PER_ROW", "project"]

FEASIBILITY_TOL = 1e-12
"""A row counts as satisfied within this [m or rad per tick: the rows' own units]."""
MAX_ITERATIONS_PER_ROW = 4

_F1 = nt.Array(nt.float64, 1, "A", readonly=True)
_F2 = nt.Array(nt.float64, 2, "A", readonly=True)


@njit(cache=True, nogil=True)
def _dual_active_set(y, C, c):
    """y := argmin 1/2 |y - y0|^2 s.t. C y >= c from y = y0 (Goldfarb and Idnani 1983,
    Hessian I), in place; False when infeasible (or the iterations run out)."""
    rows, n = C.shape
    active = np.empty(rows, dtype=np.int64)
    u = np.empty(rows)  # multipliers of the active rows
    n_active = 0
    eps = np.finfo(np.float64).eps
    for _ in range(MAX_ITERATIONS_PER_ROW * rows):
        p, worst = -1, np.inf
        for i in range(rows):
            s = -c[i]
            for j in range(n):
                s += C[i, j] * y[j]
            if s < worst:
                p, worst = i, s
        if worst >= -FEASIBILITY_TOL:
            return True
        u_p = 0.0
        while True:  # make row p active, dropping rows whose multiplier would go < 0
            n_p = C[p].copy()
            if n_active:
                N = np.empty((n, n_active))
                for j in range(n_active):
                    N[:, j] = C[active[j]]
                # numpy's lstsq default cutoff of small singular values (rcond=None)
                r = np.linalg.lstsq(N, n_p, rcond=eps * max(n, n_active))[0]
                z = n_p - N @ r  # n_p projected off the active normals
            else:
                r = np.zeros(0)
                z = n_p
            zn = z @ n_p
            s_p = n_p @ y - c[p]
            t2 = -s_p / zn if zn > 1e-14 else np.inf  # full step: row p becomes tight
            t1, drop = np.inf, -1  # partial step: an active multiplier reaches zero
            for j in range(n_active):
                if r[j] > 1e-14 and u[j] / r[j] < t1:
                    t1, drop = u[j] / r[j], j
            t = min(t1, t2)
            if not np.isfinite(t):
                return False  # row p cannot be met with the active rows: infeasible
            if np.isfinite(t2):
                for i in range(n):
                    y[i] += t * z[i]
            for j in range(n_active):
                u[j] -= t * r[j]
            u_p += t
            if t2 <= t1:
                active[n_active] = p
                u[n_active] = u_p
                n_active += 1
                break
            for j in range(drop, n_active - 1):
                active[j] = active[j + 1]
                u[j] = u[j + 1]
            n_active -= 1
    return False


@njit(
    nt.boolean(_F1, _F2, _F1, _F1, _F1, _F1, _F2, nt.Array(nt.float64, 1, "A")),
    cache=True,
    nogil=True,
)
def project(dq, G, b, lo, hi, scale, task, out):
    """Solve (2) for the step `dq` (n,), the rows `G` (m, n) >= `b` (m,), the box `lo`,
    `hi` (n,), the joints' units `scale` (n,) > 0 and the task term `task` (k, n) (k = 0:
    none). Writes the solution into `out` (n,) and returns True, or returns False when (2)
    has none (or, never seen, when the iterations run out)."""
    n, m = dq.shape[0], G.shape[0]
    H = np.zeros((n, n))  # A'A + S^-2
    for a in range(task.shape[0]):
        for i in range(n):
            for j in range(n):
                H[i, j] += task[a, i] * task[a, j]
    for i in range(n):
        H[i, i] += 1.0 / (scale[i] * scale[i])
    L = np.linalg.cholesky(H)
    # the rows in w: C L^-T, row by row a forward substitution (L z = C[i]')
    rows = 2 * n + m
    C = np.zeros((rows, n))
    c = np.empty(rows)
    for i in range(n):
        C[i, i] = 1.0
        C[n + i, i] = -1.0
        c[i] = lo[i]
        c[n + i] = -hi[i]
    for k in range(m):
        C[2 * n + k] = G[k]
        c[2 * n + k] = b[k]
    for i in range(rows):
        for r in range(n):
            s = C[i, r]
            for t in range(r):
                s -= L[r, t] * C[i, t]
            C[i, r] = s / L[r, r]
    y = np.empty(n)  # L' dq
    for r in range(n):
        s = 0.0
        for t in range(r, n):
            s += L[t, r] * dq[t]
        y[r] = s
    if not _dual_active_set(y, C, c):
        return False
    for r in range(n - 1, -1, -1):  # x = L^-T w, a back substitution
        s = y[r]
        for t in range(r + 1, n):
            s -= L[t, r] * out[t]
        out[r] = s / L[r, r]
    return True
