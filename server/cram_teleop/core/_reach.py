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
Used by `core.collision.CollisionChecker.near_reach`.

Units: metres (lever of a revolute joint, [m/rad]) or 1 (prismatic, [m/m]).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

__all__ = ["LEVER_SLACK_M", "joint_levers"]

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
