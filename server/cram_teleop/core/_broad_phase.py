"""The collision checker's broad phase: lower bounds of every pair's distance, compiled.

One pass over the chain (the joint frames as in `_kernels.chain_kinematics`) places each
shape's bounding sphere and capsule; a pair's bound is the largest of: the spheres' distance,
the distance of a moving shape's sphere to a fixed shape's bounding box, the gap between that
box and the moving shape's capsule (and, for a cylinder, its own support box in the fixed
box's frame), the distance of two moving shapes' capsules. Every one is a lower bound of the
pair's true distance because each shape lies inside its sphere, box and capsule (a cylinder
inside its support box). Used by `core.collision.CollisionChecker`.

Units: metres, in the base frame {1}.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba import types as nt

__all__ = ["lower_bounds"]

_F1 = nt.Array(nt.float64, 1, "A", readonly=True)
_F2 = nt.Array(nt.float64, 2, "A", readonly=True)
_F3 = nt.Array(nt.float64, 3, "A", readonly=True)
_B1 = nt.Array(nt.boolean, 1, "A", readonly=True)
_I1 = nt.Array(nt.int64, 1, "A", readonly=True)


@njit(cache=True, nogil=True)
def _segment_distance(p1, q1, p2, q2):
    """Distance [m] between the segments p1-q1 and p2-q2, (3,) each (Ericson, Real-Time
    Collision Detection, 5.1.9: the closest parameters, clamped to [0, 1])."""
    a = e = f = c = b = 0.0
    for r in range(3):
        d1, d2, w = q1[r] - p1[r], q2[r] - p2[r], p1[r] - p2[r]
        a += d1 * d1
        e += d2 * d2
        f += d2 * w
        c += d1 * w
        b += d1 * d2
    eps = 1e-18
    if a <= eps and e <= eps:
        s = t = 0.0
    elif a <= eps:
        s, t = 0.0, min(max(f / e, 0.0), 1.0)
    elif e <= eps:
        s, t = min(max(-c / a, 0.0), 1.0), 0.0
    else:
        denom = a * e - b * b
        s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > eps else 0.0
        t = (b * s + f) / e
        if t < 0.0:
            s, t = min(max(-c / a, 0.0), 1.0), 0.0
        elif t > 1.0:
            s, t = min(max((b - c) / a, 0.0), 1.0), 1.0
    d2sum = 0.0
    for r in range(3):
        u = (p1[r] + (q1[r] - p1[r]) * s) - (p2[r] + (q2[r] - p2[r]) * t)
        d2sum += u * u
    return math.sqrt(d2sum)


@njit(
    nt.UniTuple(nt.int64, 2)(
        _F1,
        _F3,
        _F2,
        _B1,
        _I1,
        _F2,
        _I1,
        _I1,
        _F1,
        _I1,
        _I1,
        _F1,
        _F3,
        _F2,
        _F2,
        _F3,
        _F1,
        _B1,
        nt.float64,
        nt.float64,
        nt.Array(nt.float64, 1, "A"),
        nt.Array(nt.float64, 1, "A"),
        nt.Array(nt.int64, 1, "A"),
    ),
    cache=True,
    nogil=True,
)
def lower_bounds(
    q,
    placements,
    axes,
    revolute,
    shape_joint,
    centre_local,
    pa,
    pb,
    r_sum,
    box_of_pair,
    moving,
    r_moving,
    box_R,
    box_c,
    box_h,
    seg_local,
    seg_r,
    seg_cylinder,
    margin,
    cutoff,
    out,
    tight,
    candidates,
):
    """Two lower bounds of each pair's distance [m]: into `out`, the spheres' |c_a - c_b| -
    r_a - r_b; into `tight`, the same or, for a pair with a fixed shape (an obstacle or
    the rail: its box `box_of_pair[k]` >= 0), the distance from the other shape's centre
    (shape `moving[k]`) to the fixed one's bounding box minus its radius `r_moving[k]`, or
    the gap between that box and the box about the other's capsule segment (both in the
    fixed box's frame) minus the capsule's radius, whichever is largest; for a pair of two
    moving shapes, the distance of their capsules (shape g inside the capsule of radius
    `seg_r[g]` about the segment `seg_local[g]`, two points in its joint's frame) if larger.
    A moving shape that is a cylinder (`seg_cylinder[g]`: radius `seg_r[g]`, axis the
    segment) also bounds its pair with a fixed shape by the gap between that box and the
    cylinder's own box in the fixed box's frame: along each of its unit axes n, the
    cylinder spans its centre's coordinate +- (|a.n| h + r sqrt(1 - (a.n)^2)) (its support
    function; a its axis, h its half length), which at the caps is up to r less than the
    capsule's |a.n| h + r.
    The box and capsule bounds are lowered by `margin` [m], more than coal's distance
    tolerance, so that no pair the spheres' bound lets through is left out for a rounding.

    The chain's joint frames as in `_kernels.chain_kinematics` (joint i at `placements[i]` in
    joint i-1's frame, moving about / along `axes[i]`); shape g's bounding-sphere centre is
    `centre_local[g]` in the frame of joint `shape_joint[g]` (0: the base, else joint index
    + 1, Pinocchio's numbering). Box j: rotation `box_R[j]` (its axes in the base frame),
    centre `box_c[j]` and half extents `box_h[j]` [m]. Both are lower bounds because each
    shape lies inside its bounding sphere and box.

    A pair whose spheres' bound is at or beyond `cutoff` [m] keeps it as its tight bound
    (a lower bound still; its tighter ones are not computed). Into `candidates`: the pairs
    whose tight bound is below `cutoff` or not positive, in increasing order of the
    spheres' bound `out` (ties in pair order), so that the checker's searches need not
    mask and sort every pair.

    Returns:
        (the number of candidates, the pair of least tight bound: the first one on ties).
    """
    n = q.shape[0]
    R = np.zeros((n + 1, 3, 3))
    p = np.zeros((n + 1, 3))
    Rm = np.empty((3, 3))
    ends = np.empty((3, 2))  # a segment's ends in a box's frame
    for r in range(3):
        R[0, r, r] = 1.0
    for i in range(n):
        M = placements[i]
        for r in range(3):
            for c in range(3):
                Rm[r, c] = R[i, r, 0] * M[0, c] + R[i, r, 1] * M[1, c] + R[i, r, 2] * M[2, c]
            p[i + 1, r] = (
                p[i, r] + R[i, r, 0] * M[0, 3] + R[i, r, 1] * M[1, 3] + R[i, r, 2] * M[2, 3]
            )
        ax, ay, az = axes[i, 0], axes[i, 1], axes[i, 2]
        if revolute[i]:
            s, c = math.sin(q[i]), math.cos(q[i])
            v = 1.0 - c
            j00, j01, j02 = c + v * ax * ax, v * ax * ay - s * az, v * ax * az + s * ay
            j10, j11, j12 = v * ax * ay + s * az, c + v * ay * ay, v * ay * az - s * ax
            j20, j21, j22 = v * ax * az - s * ay, v * ay * az + s * ax, c + v * az * az
            for r in range(3):
                m0, m1, m2 = Rm[r, 0], Rm[r, 1], Rm[r, 2]
                R[i + 1, r, 0] = m0 * j00 + m1 * j10 + m2 * j20
                R[i + 1, r, 1] = m0 * j01 + m1 * j11 + m2 * j21
                R[i + 1, r, 2] = m0 * j02 + m1 * j12 + m2 * j22
        else:
            for r in range(3):
                for c2 in range(3):
                    R[i + 1, r, c2] = Rm[r, c2]
            for r in range(3):
                p[i + 1, r] += (Rm[r, 0] * ax + Rm[r, 1] * ay + Rm[r, 2] * az) * q[i]
    m = shape_joint.shape[0]
    centres = np.empty((m, 3))
    seg = np.empty((m, 2, 3))
    for g in range(m):
        j = shape_joint[g]
        cl = centre_local[g]
        for r in range(3):
            centres[g, r] = p[j, r] + R[j, r, 0] * cl[0] + R[j, r, 1] * cl[1] + R[j, r, 2] * cl[2]
        for e in range(2):
            sl = seg_local[g, e]
            for r in range(3):
                seg[g, e, r] = (
                    p[j, r] + R[j, r, 0] * sl[0] + R[j, r, 1] * sl[1] + R[j, r, 2] * sl[2]
                )
    for k in range(pa.shape[0]):
        a, b = pa[k], pb[k]
        dx = centres[a, 0] - centres[b, 0]
        dy = centres[a, 1] - centres[b, 1]
        dz = centres[a, 2] - centres[b, 2]
        out[k] = math.sqrt(dx * dx + dy * dy + dz * dz) - r_sum[k]
        tight[k] = out[k]
        if out[k] >= cutoff:
            continue  # not a candidate whatever its tighter bound
        j = box_of_pair[k]
        if j >= 0:
            # the centre in the box's frame, then its signed distance to the box (inside:
            # minus the depth; a shape in a ball of radius r penetrates by at most r more)
            g = moving[k]
            ex = centres[g, 0] - box_c[j, 0]
            ey = centres[g, 1] - box_c[j, 1]
            ez = centres[g, 2] - box_c[j, 2]
            s2 = 0.0
            inside = -math.inf
            for r in range(3):
                u = abs(box_R[j, 0, r] * ex + box_R[j, 1, r] * ey + box_R[j, 2, r] * ez)
                u -= box_h[j, r]
                if u > 0.0:
                    s2 += u * u
                inside = max(inside, u)
            signed = math.sqrt(s2) if s2 > 0.0 else inside
            bound = signed - r_moving[k] - margin
            # and the gap between the box and the box about the moving shape's segment,
            # both in the box's frame (the segment's capsule lies within that box grown by
            # its radius); only where there is a gap: a capsule whose segment enters the
            # box may penetrate by more than its radius
            s2 = 0.0
            axis2 = 0.0  # |segment|^2, the cylinder's full length squared
            for r in range(3):
                u0 = v0 = 0.0
                for c2 in range(3):
                    u0 += box_R[j, c2, r] * (seg[g, 0, c2] - box_c[j, c2])
                    v0 += box_R[j, c2, r] * (seg[g, 1, c2] - box_c[j, c2])
                ends[r, 0], ends[r, 1] = u0, v0
                axis2 += (v0 - u0) * (v0 - u0)
                gap = max(min(u0, v0) - box_h[j, r], -box_h[j, r] - max(u0, v0), 0.0)
                s2 += gap * gap
            if s2 > 0.0:
                bound = max(bound, math.sqrt(s2) - seg_r[g] - margin)
            if seg_cylinder[g]:
                # the cylinder's support along the box's axis r: (v0 - u0) = 2 h (a.n)
                s2 = 0.0
                for r in range(3):
                    u0, v0 = ends[r, 0], ends[r, 1]
                    an2 = (v0 - u0) * (v0 - u0) / axis2 if axis2 > 0.0 else 0.0
                    w = 0.5 * abs(v0 - u0) + seg_r[g] * math.sqrt(max(0.0, 1.0 - an2))
                    mid = 0.5 * (u0 + v0)
                    gap = max(mid - w - box_h[j, r], -box_h[j, r] - (mid + w), 0.0)
                    s2 += gap * gap
                if s2 > 0.0:
                    bound = max(bound, math.sqrt(s2) - margin)
            if bound > tight[k]:
                tight[k] = bound
        else:
            bound = _segment_distance(seg[a, 0], seg[a, 1], seg[b, 0], seg[b, 1])
            bound -= seg_r[a] + seg_r[b] + margin
            if bound > tight[k]:
                tight[k] = bound
    # the candidates, by insertion (stable: a pair goes after those of equal bound), and
    # the least tight bound
    n_cand, k_min = 0, -1
    t_min = math.inf
    for k in range(pa.shape[0]):
        t = tight[k]
        if t < t_min:
            t_min, k_min = t, k
        if t < cutoff or t <= 0.0:
            i = n_cand
            while i > 0 and out[candidates[i - 1]] > out[k]:
                candidates[i] = candidates[i - 1]
                i -= 1
            candidates[i] = k
            n_cand += 1
    return n_cand, k_min
