"""Lever arms: a bound of how fast any point of a robot shape moves per unit of each joint.

For a point p fixed on a body moved by joint k, its velocity per unit of joint k is the
column k of its Jacobian J(p): the unit axis a_k (prismatic) or a_k x (p - o_k) (revolute,
o_k on the axis). So |J(p)[:, k]| <= 1, resp. <= |p - o_k|, and for p in a shape inside the
sphere of centre c and radius r in the frame of joint j (the last joint moving it), with no
prismatic joint between k and j,

    |p - o_k| <= sum of |t_i| over the joints i after k up to j + |c| + r

(t_i: joint i's placement translation in its parent's frame; the triangle inequality along
the chain), whatever the configuration. Then, for a step dq, |J(p) dq| <= sum_k |dq_k|
lever[g, k] for every point p of shape g: the first-order motion of any of its points.
Used by `core.collision.CollisionChecker.near_reach`, with `pair_reach` (compiled: the near
pairs and their bounds in one call).

Units: metres (lever of a revolute joint, [m/rad]) or 1 (prismatic, [m/m]).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numba import njit
from numba import types as nt

__all__ = [
    "LEVER_SLACK_M",
    "MET",
    "NOT_MET",
    "NOT_SHOWN",
    "joint_levers",
    "pair_reach",
    "pair_reach_met",
]

LEVER_SLACK_M = 1e-3
"""[m] added to each revolute lever: coal's nearest points lie on the shapes within its
tolerance (1e-6 m), which this covers many times over."""

_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}
_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}


def joint_levers(
    model: pin.Model, shape_joint: list[int], centre_local: np.ndarray, radius: np.ndarray
) -> np.ndarray | None:
    """Each shape's lever of each joint, (shapes, nv), as above (0 where the joint does not
    move the shape; every row 0 for a fixed shape).

    Args:
        model: the robot's model.
        shape_joint: each shape's joint (Pinocchio's index; 0: fixed).
        centre_local: each shape's bounding-sphere centre in its joint's frame, (shapes, 3).
        radius: each shape's bounding-sphere radius, (shapes,).

    Returns:
        The levers, or None when the model has a joint that is neither a one-axis revolute
        nor a prismatic one, or a prismatic joint after a revolute one on a chain (its
        extension would lengthen the lever: not bounded here).
    """
    levers = np.zeros((len(shape_joint), model.nv))
    for g, j in enumerate(shape_joint):
        if j == 0:
            continue
        chain = list(model.supports[j])[1:]
        kinds = [model.joints[k].shortname() for k in chain]
        if any(kind not in _PRISMATIC | _REVOLUTE for kind in kinds):
            return None
        for pos, (k, kind) in enumerate(zip(chain, kinds, strict=True)):
            joint = model.joints[k]
            axis = 1.0
            if kind.endswith("Unaligned"):
                axis = float(np.linalg.norm(joint.extract().axis))
            if kind in _PRISMATIC:
                levers[g, joint.idx_v] = axis
                continue
            later = chain[pos + 1 :]
            if any(kinds[pos + 1 + i] in _PRISMATIC for i in range(len(later))):
                return None
            reach = sum(float(np.linalg.norm(model.jointPlacements[i].translation)) for i in later)
            reach += float(np.linalg.norm(centre_local[g])) + float(radius[g]) + LEVER_SLACK_M
            levers[g, joint.idx_v] = axis * reach
    return levers


_F1 = nt.Array(nt.float64, 1, "A", readonly=True)
_F2 = nt.Array(nt.float64, 2, "A", readonly=True)
_I1 = nt.Array(nt.int64, 1, "A", readonly=True)
_W1 = nt.Array(nt.float64, 1, "A")


@njit(
    nt.int64(
        _I1,
        nt.int64,
        _F1,
        _F1,
        _F2,
        _I1,
        _I1,
        _F1,
        nt.float64,
        nt.float64,
        _W1,
        _W1,
        nt.Array(nt.int64, 1, "A"),
    ),
    cache=True,
    nogil=True,
)
def pair_reach(
    listed, n_listed, tight, exact, levers, pa, pb, dq, within_m, lower, d, reach, missing
):
    """The pairs nearer than `within_m` among the first `n_listed` of `listed` (the broad
    phase's candidates, every pair that can be), in that order: their exact distance
    `exact[k]` into `d` and the bound of their rate under the step `dq`, the sum of their
    shapes' `levers` @ |dq| (shapes `pa[k]`, `pb[k]`), into `reach`. A candidate whose tight
    bound is below `within_m` (or not positive) and whose exact distance is not known yet
    (NaN) goes into `missing` instead.

    With `lower` not NaN, such a candidate whose tight bound t is positive is taken with
    t - `lower` in `d` instead (a lower bound of its exact distance when `lower` is coal's
    tolerance: the damper's allowance of a row, increasing in the distance, is then no larger
    than its own), and `missing[0]` is set to the number of candidates so taken; only the
    ones whose bound is not positive are missing.

    Returns:
        The number of near pairs, or minus the number of missing ones (then `d` and `reach`
        are incomplete: compute those and call again).
    """
    n_v = dq.shape[0]
    m = n_missing = n_lower = 0
    for i in range(n_listed):
        k = listed[i]
        t = tight[k]
        if not (t < within_m or t <= 0.0):
            continue
        e = exact[k]
        if e != e:  # NaN: not computed at these placements
            if lower == lower and t > 0.0:
                e = t - lower  # its bound: below within_m
                n_lower += 1
            else:
                missing[n_missing] = k
                n_missing += 1
                continue
        if not e < within_m:
            continue
        r = 0.0
        for c in range(n_v):
            step = abs(dq[c])
            r += (levers[pa[k], c] + levers[pb[k], c]) * step
        d[m] = e
        reach[m] = r
        m += 1
    if n_missing:
        return -n_missing
    if lower == lower:
        missing[0] = n_lower
    return m


MET, NOT_MET, NOT_SHOWN = 1, 0, 2
"""`pair_reach_met`'s outcomes (beside minus the number of missing pairs)."""


@njit(
    nt.int64(
        _I1,
        nt.int64,
        _F1,
        _F1,
        _F2,
        _I1,
        _I1,
        _F1,
        nt.float64,
        nt.float64,
        nt.float64,
        nt.float64,
        nt.float64,
        nt.float64,
        nt.Array(nt.int64, 1, "A"),
    ),
    cache=True,
    nogil=True,
)
def pair_reach_met(
    listed,
    n_listed,
    tight,
    exact,
    levers,
    pa,
    pb,
    dq,
    within_m,
    lower,
    neg,
    span,
    security,
    grow,
    missing,
):
    """`pair_reach`'s pairs and bounds (the same arguments, the same values), tested as they
    come against the damper's allowance in the operations and order of
    `core.damper.met_within_rows` (`neg` = -xi dt, `span` = d_i - d_s, `security` = d_s,
    `grow` = 1 + REACH_ROUNDING): a near pair of distance d and reach r meets its row when
    r * grow <= -(neg * (d - security) / span).

    Returns:
        MET: every near pair meets it; NOT_MET: a pair of known exact distance does not (the
        exact test fails on it too); NOT_SHOWN: a pair taken by its bound (`lower`) does not
        (the exact test may pass); or minus the number of missing pairs (in `missing`:
        compute those and call again), as `pair_reach`.
    """
    n_missing = 0
    for i in range(n_listed):  # the pairs to measure first: no bound to take
        k = listed[i]
        t = tight[k]
        unmeasured = (t < within_m or t <= 0.0) and exact[k] != exact[k]
        if unmeasured and not (lower == lower and t > 0.0):
            missing[n_missing] = k
            n_missing += 1
    if n_missing:
        return -n_missing
    n_v = dq.shape[0]
    for i in range(n_listed):
        k = listed[i]
        t = tight[k]
        if not (t < within_m or t <= 0.0):
            continue
        e = exact[k]
        by_bound = e != e  # NaN: not computed at these placements, its bound (positive)
        if by_bound:
            e = t - lower
        if not e < within_m:
            continue
        r = 0.0
        for c in range(n_v):
            step = abs(dq[c])
            r += (levers[pa[k], c] + levers[pb[k], c]) * step
        if not r * grow <= -(neg * (e - security) / span):
            return NOT_SHOWN if by_bound else NOT_MET
    return MET
