"""Compiled kernels of the IK step (numba, nopython mode): the hot path of the controller.

One implementation of each piece, called from `ik.py`, `limits.py` and `measures.py`; nothing
here validates its input (the callers do, at the boundary). Arrays are float64, angles in rad,
lengths in m. The numbers follow the readable NumPy form kept in the tests
(`tests/core/reference_ik.py`), which they compare against this.

Why compiled: one step needs some 25 tiny array operations (pose error, measure, a 6 x 6
solve, null space, the step box); in NumPy each costs 1-3 µs of call overhead, so a step took
~200 µs. Here it is a few µs. `cache=True` stores the machine code beside this file (or in
`NUMBA_CACHE_DIR`), so only the first process on a machine pays the compile time.

Each packed argument has one layout, a named tuple below: callers pack by field name, kernels
index by field name (`fparams[FLOAT.alpha]`). They live here as numba checks its cache against
this file only: a layout changed elsewhere would leave stale machine code.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit
from numba import types as nt

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


def _ro(ndim: int, dtype=nt.float64):  # an input: any array of that dtype and ndim
    return nt.Array(dtype, ndim, "A", readonly=True)


def _rw(ndim: int):  # an output: a writable float64 array
    return nt.Array(nt.float64, ndim, "A")


# Entry points called from Python carry explicit signatures: they compile (or load from the
# cache) once, at import, and no call can trigger a compile later, in the middle of a loop.

# damping measure codes (ik.DampingMeasure)
DAMP_HARMONIC, DAMP_WHIM, DAMP_LCI, DAMP_ISOTROPY, DAMP_CONSTANT, DAMP_NONE = range(6)
# null-space codes (ik.NullSpace); NULL_GIVEN: H computed by the caller (WHIM ascent)
NULL_PAPER, NULL_SMOOTH, NULL_GIVEN, NULL_NONE = range(4)

# The layouts. The float parameters of a step (`fparams`), named as in `IKParams`:
StepScalars = namedtuple(
    "StepScalars",
    "lambda_max threshold constant_lambda alpha dead_zone max_linear_step max_angular_step",
)
# The integer parameters (`iparams`): the joint the end effector hangs on (-1: the base), the
# DAMP_* and NULL_* codes, and the rows [row0, row1) of J that the damping measure sees:
StepCodes = namedtuple("StepCodes", "ee_joint damping null_mode row0 row1")
# The rows of the packed limits (6, n): `JointLimits.packed`, and the step's `lim`, whose
# q_centre and angle_scale (of H(q), eq. 24) are always the robot's own:
LimitRows = namedtuple("LimitRows", "q_min q_max v_max a_max q_centre angle_scale")
# The step's fixed arguments (its `plan`): placements (n + 1, 4, 4), the joints' then the end
# effector's; axes (n, 3); revolute (n,); lim (6, n) as LimitRows; fparams as StepScalars;
# iparams (int64) as StepCodes; cols (int64): the columns of J the measure sees; W (m, m):
StepArgs = namedtuple("StepArgs", "placements axes revolute lim fparams iparams cols W")

# The index of each field (a global named tuple is a compile-time constant to numba).
FLOAT = StepScalars._make(range(len(StepScalars._fields)))
CODE = StepCodes._make(range(len(StepCodes._fields)))
ROW = LimitRows._make(range(len(LimitRows._fields)))

RANK_RTOL = 1e-14  # as measures._RANK_RTOL
LSTSQ_RCOND = 6 * np.finfo(np.float64).eps  # numpy's rcond=None for a 6 x 6 system
CHOLESKY_RTOL = 1e-13  # a pivot at or below this x tr(A): singular, solve by least squares


# --- kinematics of a serial chain ------------------------------------------------------------


@njit(**_JIT)
def chain_kinematics(q, placements, axes, revolute, ee_joint, M_ee, T, J):
    """Pose T (4, 4) and base-aligned Jacobian J (6, n) of a serial chain, written in place.

    Joint i sits at `placements[i]` (4, 4) in joint i-1's frame and moves about / along the
    unit `axes[i]` of its own frame; the end effector is `M_ee` in joint `ee_joint`'s frame
    (-1: the base). Columns of joints after `ee_joint` are zero.
    """
    n = q.shape[0]
    R = np.eye(3)
    p = np.zeros(3)
    origin = np.empty((n, 3))
    z = np.empty((n, 3))
    Rn = np.empty((3, 3))
    for i in range(ee_joint + 1):
        M = placements[i]
        pn = p.copy()
        for r in range(3):
            for c in range(3):
                Rn[r, c] = R[r, 0] * M[0, c] + R[r, 1] * M[1, c] + R[r, 2] * M[2, c]
            pn[r] += R[r, 0] * M[0, 3] + R[r, 1] * M[1, 3] + R[r, 2] * M[2, 3]
        ax, ay, az = axes[i, 0], axes[i, 1], axes[i, 2]
        for r in range(3):
            z[i, r] = Rn[r, 0] * ax + Rn[r, 1] * ay + Rn[r, 2] * az
        if revolute[i]:
            s, c = math.sin(q[i]), math.cos(q[i])
            v = 1.0 - c
            # Rodrigues: Rj = c I + s [a]x + (1 - c) a a^T
            j00, j01, j02 = c + v * ax * ax, v * ax * ay - s * az, v * ax * az + s * ay
            j10, j11, j12 = v * ax * ay + s * az, c + v * ay * ay, v * ay * az - s * ax
            j20, j21, j22 = v * ax * az - s * ay, v * ay * az + s * ax, c + v * az * az
            for r in range(3):
                a0, a1, a2 = Rn[r, 0], Rn[r, 1], Rn[r, 2]
                R[r, 0] = a0 * j00 + a1 * j10 + a2 * j20
                R[r, 1] = a0 * j01 + a1 * j11 + a2 * j21
                R[r, 2] = a0 * j02 + a1 * j12 + a2 * j22
            p[:] = pn
        else:
            R[:, :] = Rn
            for r in range(3):
                p[r] = pn[r] + z[i, r] * q[i]
        origin[i, :] = p
    for r in range(3):
        for c in range(3):
            T[r, c] = R[r, 0] * M_ee[0, c] + R[r, 1] * M_ee[1, c] + R[r, 2] * M_ee[2, c]
        T[r, 3] = p[r] + R[r, 0] * M_ee[0, 3] + R[r, 1] * M_ee[1, 3] + R[r, 2] * M_ee[2, 3]
    T[3, 0] = T[3, 1] = T[3, 2] = 0.0
    T[3, 3] = 1.0
    J[:, :] = 0.0
    for i in range(ee_joint + 1):
        if revolute[i]:
            dx = T[0, 3] - origin[i, 0]
            dy = T[1, 3] - origin[i, 1]
            dz = T[2, 3] - origin[i, 2]
            J[0, i] = z[i, 1] * dz - z[i, 2] * dy
            J[1, i] = z[i, 2] * dx - z[i, 0] * dz
            J[2, i] = z[i, 0] * dy - z[i, 1] * dx
            J[3, i], J[4, i], J[5, i] = z[i, 0], z[i, 1], z[i, 2]
        else:
            J[0, i], J[1, i], J[2, i] = z[i, 0], z[i, 1], z[i, 2]


# --- rotations --------------------------------------------------------------------------------


@njit(**_JIT)
def rotation_log(R, out):
    """Rotation vector of R (3, 3), angle in [0, pi], written to out[0:3]."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    wx = 0.5 * (R[2, 1] - R[1, 2])
    wy = 0.5 * (R[0, 2] - R[2, 0])
    wz = 0.5 * (R[1, 0] - R[0, 1])  # w = sin(theta) axis
    s = math.sqrt(wx * wx + wy * wy + wz * wz)
    theta = math.atan2(s, c)
    if c > -0.5:  # theta < 2 pi / 3: the skew part carries the axis accurately
        f = theta / s if s > 1e-8 else 1.0 + s * s / 6.0
        out[0], out[1], out[2] = f * wx, f * wy, f * wz
        return
    # near pi: axis from the symmetric part, B = (R + R^T) / 2 - c I = (1 - c) a a^T
    k = 0
    for i in range(1, 3):
        if R[i, i] > R[k, k]:
            k = i
    b0 = 0.5 * (R[0, k] + R[k, 0])
    b1 = 0.5 * (R[1, k] + R[k, 1])
    b2 = 0.5 * (R[2, k] + R[k, 2])
    if k == 0:
        b0 -= c
    elif k == 1:
        b1 -= c
    else:
        b2 -= c
    norm = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    if b0 * wx + b1 * wy + b2 * wz < 0.0:
        norm = -norm
    f = theta / norm
    out[0], out[1], out[2] = f * b0, f * b1, f * b2


@njit(**_JIT)
def pose_error(T_target, T, e):
    """e (6,) = [p_target - p; log(R_target R^T)], both in the base frame."""
    Rd = np.empty((3, 3))
    for r in range(3):
        e[r] = T_target[r, 3] - T[r, 3]
        for c in range(3):
            Rd[r, c] = (
                T_target[r, 0] * T[c, 0] + T_target[r, 1] * T[c, 1] + T_target[r, 2] * T[c, 2]
            )
    rotation_log(Rd, e[3:])


# --- measures ---------------------------------------------------------------------------------


@njit((_ro(2),), **_JIT)
def harmonic_isotropy3(J):
    """Delta_H of one 3 x k block (closed form, as measures.harmonic_isotropy); nan if J
    is not finite."""
    k = J.shape[1]
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for j in range(k):
        x, y, z = J[0, j], J[1, j], J[2, j]
        a00 += x * x
        a01 += x * y
        a02 += x * z
        a11 += y * y
        a12 += y * z
        a22 += z * z
    s1 = a00 + a11 + a22
    if not math.isfinite(s1):
        return math.nan
    if s1 == 0.0:
        return 0.0
    f = 1.0 / s1
    a00, a01, a02, a11, a12, a22 = a00 * f, a01 * f, a02 * f, a11 * f, a12 * f, a22 * f
    m00 = a11 * a22 - a12 * a12
    m11 = a00 * a22 - a02 * a02
    m22 = a00 * a11 - a01 * a01
    det = a00 * m00 + a01 * (a02 * a12 - a01 * a22) + a02 * (a01 * a12 - a02 * a11)
    return 9.0 * det / (m00 + m11 + m22) if det > RANK_RTOL else 0.0


@njit((_ro(2), _ro(2), nt.boolean), **_JIT)
def spectral_measures(J, W, weighted):
    """(mu, LCI, Delta, HMMI, Delta_H, Delta_W) of one block J (m, n), as measures._spectral
    computes them for one block; all nan when J J^T is not finite. Delta_W uses W (m, m) when
    `weighted`, else equals Delta_H."""
    m, n = J.shape
    A = np.empty((m, m))
    finite = True
    for a in range(m):
        for b in range(a, m):
            s = 0.0
            for j in range(n):
                s += J[a, j] * J[b, j]
            A[a, b] = s
            A[b, a] = s
            finite &= math.isfinite(s)
    if not finite:
        return math.nan, math.nan, math.nan, math.nan, math.nan, math.nan
    w, U = np.linalg.eigh(A)
    s1 = 0.0
    for i in range(m):
        w[i] = max(w[i], 0.0)
        s1 += w[i]
    if not w[0] > RANK_RTOL * s1:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    root = 1.0
    root_m = 1.0
    s_inv = 0.0
    for i in range(m):
        root *= w[i] ** 0.5
        root_m *= w[i] ** (1.0 / m)
        s_inv += 1.0 / w[i]
    harmonic = m * m / (s1 * s_inv)
    weighted_value = harmonic
    if weighted:
        trW = 0.0
        for i in range(m):
            trW += W[i, i]
        t = 0.0
        for j in range(m):
            bj = 0.0
            for r in range(m):
                wu = 0.0
                for c in range(m):
                    wu += W[r, c] * U[c, j]
                bj += wu * wu
            t += bj / w[j]
        weighted_value = trW * trW / (t * s1)
    return (
        root,
        (w[0] / w[m - 1]) ** 0.5,
        root_m * m / s1,
        s_inv**-0.5,
        harmonic,
        weighted_value,
    )


@njit((_ro(2), nt.int64, nt.int64, _ro(1, nt.int64), nt.int64, _ro(2)), **_JIT)
def block_measure(J_base, row0, row1, cols, code, W):
    """The damping measure `code` of the block J_base[row0:row1, cols] (as measures.py)."""
    m = row1 - row0
    k = cols.shape[0]
    B = np.empty((m, k))
    for a in range(m):
        for jj in range(k):
            B[a, jj] = J_base[row0 + a, cols[jj]]
    if code == DAMP_HARMONIC and m == 3:
        return harmonic_isotropy3(B)
    values = spectral_measures(B, W, code == DAMP_WHIM)
    if code == DAMP_LCI:
        return values[1]
    if code == DAMP_ISOTROPY:
        return values[2]
    if code == DAMP_WHIM:
        return values[5]
    return values[4]


# --- joint limits -----------------------------------------------------------------------------


@njit(**_JIT)
def _intersect(lo, hi, lo2, hi2):
    """Intersect [lo, hi] with the lower-priority [lo2, hi2]. Where they do not overlap, the
    result is the point of [lo, hi] nearest to [lo2, hi2]: the higher priority always holds."""
    new_lo = max(lo, lo2)
    new_hi = min(hi, hi2)
    if new_lo > new_hi:  # keep the higher-priority box: its point nearest to [lo2, hi2]
        nearest = lo if hi2 < lo else hi
        return nearest, nearest
    return new_lo, new_hi


@njit((_ro(1), _ro(2), nt.float64, _ro(1), nt.boolean, _rw(1), _rw(1)), **_JIT)
def step_bounds(q, lim, dt, dq_prev, has_prev, lo, hi):
    """The box [lo, hi] of one increment (see limits.step_bounds), written in place.

    `lim` is JointLimits' packed (6, n) array; dt <= 0 means no time constraints.
    """
    n = q.shape[0]
    for i in range(n):
        lo[i] = lim[ROW.q_min, i] - q[i]
        hi[i] = lim[ROW.q_max, i] - q[i]
    if dt <= 0.0:
        return
    for i in range(n):
        vdt = lim[ROW.v_max, i] * dt
        adt2 = lim[ROW.a_max, i] * dt * dt
        # Braking: after the step at speed dq/dt the stopping distance (dq/dt)^2 / (2 a) must
        # fit in what remains: dq^2 / (2 a dt^2) <= d - dq => dq <= adt2 (sqrt(1 + 2 d / adt2) - 1).
        # It can only bind within v_max^2 / (2 a_max) + v_max dt of a limit: skipped elsewhere.
        zone = vdt * vdt / (2.0 * adt2) + vdt
        l, h = lo[i], hi[i]
        if h < zone or l > -zone:
            brake_hi = adt2 * (math.sqrt(1.0 + 2.0 * max(h, 0.0) / adt2) - 1.0)
            brake_lo = -adt2 * (math.sqrt(1.0 + 2.0 * max(-l, 0.0) / adt2) - 1.0)
            h = min(h, brake_hi)
            l = max(l, brake_lo)
            if l > 0.0:  # outside the limits already: back in, no faster than v_max
                l = min(l, vdt)
            if h < 0.0:
                h = max(h, -vdt)
        l, h = _intersect(l, h, -vdt, vdt)
        if has_prev:
            l, h = _intersect(l, h, dq_prev[i] - adt2, dq_prev[i] + adt2)
        lo[i], hi[i] = l, h


@njit((_ro(1), _ro(2), nt.float64, nt.int64, _rw(1)), **_JIT)
def null_space(q, lim, dead_zone, code, H):
    """H(q) of eq. (21) for NULL_PAPER / NULL_SMOOTH into H; False when it is zero."""
    n = q.shape[0]
    H[:] = 0.0
    if code == NULL_PAPER:
        j = 0
        best = -1.0
        for i in range(n):
            s = abs((q[i] - lim[ROW.q_centre, i]) * lim[ROW.angle_scale, i])
            if s > best:
                best, j = s, i
        if best <= dead_zone:
            return False
        H[j] = (q[j] - lim[ROW.q_centre, j]) * lim[ROW.angle_scale, j]  # sgn(s_j) max|s| (23)
        return True
    if code == NULL_SMOOTH:
        any_ = False
        for i in range(n):
            s = (q[i] - lim[ROW.q_centre, i]) * lim[ROW.angle_scale, i]
            excess = abs(s) - dead_zone
            if excess > 0.0:
                H[i] = excess if s > 0.0 else -excess
                any_ = True
        return any_
    return False


# --- the damped step --------------------------------------------------------------------------


@njit(**_JIT)
def _direction(J, free, rhs, lam, alpha, H, use_h, dq):
    """dq[free] = J_f^T y - alpha H_f, y = (J_f J_f^T + lam I)^-1 (rhs + alpha J_f H_f).

    With k < 6 free joints the same dq comes from the k x k system (push-through identity)
    J_f^T (J_f J_f^T + lam I)^-1 = (J_f^T J_f + lam I)^-1 J_f^T, which is cheaper and, with
    lam = 0, is the least-squares solution that the singular 6 x 6 system would need lstsq
    for. Only if that system is singular too does it fall back to lstsq on the 6 x 6 one.
    """
    n = J.shape[1]
    b = rhs.copy()
    if use_h:
        for r in range(6):
            s = 0.0
            for j in range(n):
                if free[j]:
                    s += J[r, j] * H[j]
            b[r] += alpha * s
    idx = np.empty(n, dtype=np.int64)
    k = 0
    for j in range(n):
        if free[j]:
            idx[k] = j
            k += 1
    y = np.empty(6)
    if k < 6:
        G = np.empty((k, k))
        g = np.empty(k)
        for a in range(k):
            ja = idx[a]
            s = 0.0
            for r in range(6):
                s += J[r, ja] * b[r]
            g[a] = s
            for c in range(a, k):
                jc = idx[c]
                s = 0.0
                for r in range(6):
                    s += J[r, ja] * J[r, jc]
                G[a, c] = s
                G[c, a] = s
            G[a, a] += lam
        z = np.empty(k)
        if _cholesky_solve(G, g, z):
            for a in range(k):
                j = idx[a]
                dq[j] = z[a] - alpha * H[j] if use_h else z[a]
            return
    A = np.empty((6, 6))
    for r in range(6):
        for c in range(r, 6):
            s = 0.0
            for a in range(k):
                s += J[r, idx[a]] * J[c, idx[a]]
            A[r, c] = s
            A[c, r] = s
        A[r, r] += lam
    if k < 6 or not _cholesky_solve(A, b, y):
        y = np.linalg.lstsq(A, b, LSTSQ_RCOND)[0]
    for a in range(k):
        j = idx[a]
        s = 0.0
        for r in range(6):
            s += J[r, j] * y[r]
        dq[j] = s - alpha * H[j] if use_h else s


@njit(**_JIT)
def _cholesky_solve(A, b, y):
    """Solve A y = b (A symmetric) by Cholesky; False, y undefined, when a pivot is not
    above CHOLESKY_RTOL tr(A): A is singular (or indefinite) to working precision."""
    m = A.shape[0]
    L = np.zeros((m, m))
    tiny = 0.0
    for j in range(m):
        tiny += A[j, j]
    tiny *= CHOLESKY_RTOL
    for j in range(m):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > tiny:
            return False
        d = math.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, m):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    for i in range(m):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, m):
            s -= L[k, i] * y[k]
        y[i] = s / L[i, i]
    return True


MAX_SATURATION_ROUNDS = 4


@njit(**_JIT)
def _saturate(J, dx, lam, alpha, H, use_h, dq, lo, hi):
    """Fix the joints that leave [lo, hi] at its edge and re-solve dx with the others (as
    ik._saturate of the reference); returns how many joints are fixed."""
    n = dq.shape[0]
    free = np.ones(n, dtype=np.bool_)
    fixed = np.zeros(n)
    out = np.empty(n, dtype=np.bool_)
    for j in range(n):
        out[j] = dq[j] < lo[j] or dq[j] > hi[j]
    rest = np.empty(6)
    for _ in range(MAX_SATURATION_ROUNDS):
        any_free = False
        for j in range(n):
            if out[j]:
                fixed[j] = min(max(dq[j], lo[j]), hi[j])
                free[j] = False
            any_free |= free[j]
        if not any_free:
            break
        for r in range(6):
            s = dx[r]
            for j in range(n):
                if not free[j]:
                    s -= J[r, j] * fixed[j]
            rest[r] = s
        dq[:] = fixed
        _direction(J, free, rest, lam, alpha, H, use_h, dq)
        any_out = False
        for j in range(n):
            out[j] = free[j] and (dq[j] < lo[j] or dq[j] > hi[j])
            any_out |= out[j]
        if not any_out:
            break
    count = 0
    for j in range(n):
        if free[j]:
            dq[j] = min(max(dq[j], lo[j]), hi[j])
        else:
            dq[j] = fixed[j]
            count += 1
    return count


_STEP_ARGS = StepArgs(
    _ro(3), _ro(2), _ro(1, nt.boolean), _ro(2), _ro(1), _ro(1, nt.int64), _ro(1, nt.int64), _ro(2)
)
_IK_STEP_ARGS = (
    _ro(1),  # q (n,)
    _ro(2),  # T_target (4, 4)
    nt.Tuple(tuple(_STEP_ARGS)),  # plan: a StepArgs as a plain tuple
    _ro(1),  # H_given (n,) for NULL_GIVEN, else empty
    nt.float64,  # dt [s], <= 0: no time constraints
    _ro(1),  # dq_prev (n,), or empty: no acceleration constraint
    _ro(1),  # lo_given (n,), or empty: compute the box
    _ro(1),  # hi_given
    *(_rw(1), _rw(1), _rw(2), _rw(2)),  # out: q_next (n,), dq (n,), the current T and J
)


@njit(**_JIT)
def ik_step_at(q, T_target, plan, H_given, dt, dq_prev, lo_given, hi_given, q_next, dq, T, J):
    """`ik_step` with T and J at q already computed (by `chain_kinematics` of the plan)."""
    placements, axes, revolute, lim, fparams, iparams, cols, W = plan  # noqa: RUF059 (StepArgs' order)
    n = q.shape[0]
    damping, null_mode = iparams[CODE.damping], iparams[CODE.null_mode]
    row0, row1 = iparams[CODE.row0], iparams[CODE.row1]
    e = np.empty(6)
    pose_error(T_target, T, e)
    err_p = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    err_r = math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])
    max_lin, max_ang = fparams[FLOAT.max_linear_step], fparams[FLOAT.max_angular_step]
    if err_p > max_lin:
        for r in range(3):
            e[r] *= max_lin / err_p
    if err_r > max_ang:
        for r in range(3, 6):
            e[r] *= max_ang / err_r
    # damping, eqs. (9) / (20)
    value = math.nan
    if damping == DAMP_NONE:
        lam = 0.0
    elif damping == DAMP_CONSTANT:
        lam = fparams[FLOAT.constant_lambda]
    else:
        value = block_measure(J, row0, row1, cols, damping, W)
        lam = fparams[FLOAT.lambda_max] * max(0.0, 1.0 - value / fparams[FLOAT.threshold])
    # null space, eqs. (22)-(24)
    alpha = fparams[FLOAT.alpha]
    H = np.zeros(n)
    use_h = False
    if alpha != 0.0:
        if null_mode == NULL_GIVEN:
            H[:] = H_given
            use_h = True
        elif null_mode != NULL_NONE:
            use_h = null_space(q, lim, fparams[FLOAT.dead_zone], null_mode, H)
    free = np.ones(n, dtype=np.bool_)
    _direction(J, free, e, lam, alpha, H, use_h, dq)
    if lo_given.shape[0] == n:
        lo, hi = lo_given, hi_given
    else:
        lo = np.empty(n)
        hi = np.empty(n)
        step_bounds(q, lim, dt, dq_prev, dq_prev.shape[0] == n, lo, hi)
    saturated = 0
    for j in range(n):
        if dq[j] < lo[j] or dq[j] > hi[j]:
            saturated = _saturate(J, e, lam, alpha, H, use_h, dq, lo, hi)
            break
    for j in range(n):
        q_next[j] = q[j] + dq[j]
    return lam, value, err_p, err_r, saturated


@njit(_IK_STEP_ARGS, **_JIT)
def ik_step(q, T_target, plan, H_given, dt, dq_prev, lo_given, hi_given, q_next, dq, T, J):
    """One damped-least-squares step (eq. 21), see ik.StepPlan.step; `plan`: a plain-tuple StepArgs.
    Writes q_next, dq, T, J; returns (lam, measure, error_position, error_rotation, saturated)."""
    placements, axes, revolute = plan[0], plan[1], plan[2]
    n = q.shape[0]
    ee_joint = plan[5][CODE.ee_joint]
    chain_kinematics(q, placements[:n], axes, revolute, ee_joint, placements[n], T, J)
    return ik_step_at(q, T_target, plan, H_given, dt, dq_prev, lo_given, hi_given, q_next, dq, T, J)
