"""The URDF's joint tree as parent -> child link transforms at a joint vector.

What a transform tree (Foxglove's `/tf`, ROS's tf2) needs to place every link: for each URDF
joint, the pose of its child link in its parent link, ``T_parent_child``. A fixed joint's is
constant; a movable joint i's is ``A_i liMi(q_i) B_i``, with ``liMi`` Pinocchio's placement
of joint i in its parent joint (joint placement times the joint's motion at q_i), ``A_i`` the
inverse of the parent link's placement in that parent joint and ``B_i`` the child link's
placement in joint i (Pinocchio merges fixed joints, so links sit at constant placements in
the joints they hang on).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pinocchio as pin

from cram_teleop.core.transforms import matrices_to_wxyz, matrix_to_wxyz
from cram_teleop.errors import RobotModelError

__all__ = ["FrameTree", "LinkTransforms"]


class LinkTransforms(NamedTuple):
    """Parent -> child transforms of some joints.

    Attributes:
        p_parent_child: (k, 3) origin of each child link in its parent link [m].
        wxyz_parent_child: (k, 4) orientation of each child link in its parent link, unit
            quaternions (w, x, y, z) with w >= 0.
    """

    p_parent_child: np.ndarray
    wxyz_parent_child: np.ndarray


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of two quaternions (w, x, y, z)."""
    w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
    return np.concatenate(([w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)))


class FrameTree:
    """The links and joints of a Pinocchio model built from a URDF, built once.

    A movable joint's ``T_parent_child = L_i M_i(q_i) B_i`` (``L_i = A_i`` times the joint
    placement) is written in closed form, so that a tick costs a dozen NumPy calls and no
    per-joint Python: with ``a`` the joint axis, a revolute joint rotates by ``q`` about
    ``a`` and a prismatic one translates by ``q a``, so

        p = C0 + cos(q) C1 + sin(q) C2 + q C3
            (revolute: C0 = p_L + R_L a a^T p_B, C1 = R_L (p_B - a a^T p_B),
             C2 = R_L (a x p_B), C3 = 0; prismatic: C0 = p_L + R_L p_B, C1 = C2 = 0,
             C3 = R_L a)
        wxyz = cos(h) U + sin(h) V,  h = q / 2 (revolute) or 0 (prismatic)
            (U = q_L (x) q_B, V = q_L (x) (0, a) (x) q_B: the product is linear in the joint's
             quaternion (cos h, sin h a))

    Attributes:
        root: name of the root link (the base frame).
        fixed: (parent, child) link names of the fixed joints, in model order.
        movable: (parent, child) link names of the movable joints, in joint order.
        fixed_transforms: their constant `LinkTransforms`, in the order of `fixed`.
    """

    def __init__(self, model: pin.Model) -> None:
        frames = model.frames
        data = model.createData()
        pin.framesForwardKinematics(model, data, pin.neutral(model))
        self.root = ""
        fixed: list[tuple[str, str]] = []
        fixed_T: list[np.ndarray] = []
        movable: dict[int, tuple[str, str]] = {}
        A: dict[int, np.ndarray] = {}
        B: dict[int, np.ndarray] = {}
        for b, f in enumerate(frames):
            if f.type != pin.FrameType.BODY:
                continue
            j = f.parentFrame  # the joint frame (fixed or movable) the link hangs on
            if j == 0 or frames[j].type not in (pin.FrameType.JOINT, pin.FrameType.FIXED_JOINT):
                self.root = self.root or f.name
                continue
            p = frames[j].parentFrame
            parent = frames[p]
            if frames[j].type == pin.FrameType.FIXED_JOINT:
                fixed.append((parent.name, f.name))
                fixed_T.append((data.oMf[p].inverse() * data.oMf[b]).homogeneous)
                continue
            i = f.parentJoint
            if parent.parentJoint != model.parents[i]:
                raise RobotModelError(f"link {parent.name} is not on joint {f.name}'s parent")
            movable[i] = (parent.name, f.name)
            A[i] = parent.placement.inverse().homogeneous
            B[i] = f.placement.homogeneous
        if sorted(movable) != list(range(1, model.njoints)):
            raise RobotModelError("every movable joint needs a child link")
        self.fixed = tuple(fixed)
        self.movable = tuple(movable[i] for i in sorted(movable))
        Ts = np.array(fixed_T).reshape(-1, 4, 4)
        self.fixed_transforms = LinkTransforms(Ts[:, :3, 3], matrices_to_wxyz(Ts[:, :3, :3]))
        self._model = model
        self._constants(model, A, B)

    def anchor(self, frame: str) -> tuple[str, LinkTransforms]:
        """The link `frame` is fixed to and its constant (1-row) transform in that link: the
        link itself and the identity for a link's frame."""
        f = self._model.frames[self._model.getFrameId(frame)]
        links = [
            g
            for g in self._model.frames
            if g.type == pin.FrameType.BODY and g.parentJoint == f.parentJoint
        ]
        link = next((g for g in links if g.name == frame), links[0])
        T = link.placement.inverse() * f.placement
        return link.name, LinkTransforms(T.translation[None], matrices_to_wxyz(T.rotation[None]))

    def _constants(self, model: pin.Model, A: dict, B: dict) -> None:
        n = model.njoints - 1
        C = np.zeros((4, n, 3))
        U, V = np.zeros((n, 4)), np.zeros((n, 4))
        revolute = np.zeros(n, dtype=bool)
        data = model.createData()
        pin.computeJointJacobians(model, data, pin.neutral(model))
        for i in range(1, n + 1):
            k = i - 1
            L = A[i] @ model.jointPlacements[i].homogeneous
            R_L, p_L, p_B = L[:3, :3], L[:3, 3], B[i][:3, 3]
            S = pin.getJointJacobian(model, data, i, pin.LOCAL)[:, k]  # motion subspace [v; w]
            revolute[k] = bool(np.any(S[3:]))
            a = S[3:] if revolute[k] else S[:3]
            q_L, q_B = matrix_to_wxyz(R_L), matrix_to_wxyz(B[i][:3, :3])
            U[k] = _qmul(q_L, q_B)
            if revolute[k]:
                along = a * (a @ p_B)
                C[:3, k] = (p_L + R_L @ along, R_L @ (p_B - along), R_L @ np.cross(a, p_B))
                V[k] = _qmul(_qmul(q_L, np.concatenate(([0.0], a))), q_B)
            else:
                C[0, k], C[3, k] = p_L + R_L @ p_B, R_L @ a
        self._C, self._U, self._V = C, U, V
        self._half = np.where(revolute, 0.5, 0.0)
        for arr in (*self.fixed_transforms, C, U, V, self._half):
            arr.setflags(write=False)

    def movable_transforms(self, q: np.ndarray) -> LinkTransforms:
        """Parent -> child transforms of the movable joints at `q` (n,) [m or rad]
        (trusted), in the order of `movable`."""
        C = self._C
        q = np.asarray(q, dtype=float)
        p = C[0] + np.cos(q)[:, None] * C[1] + np.sin(q)[:, None] * C[2] + q[:, None] * C[3]
        h = (self._half * q)[:, None]
        wxyz = np.cos(h) * self._U + np.sin(h) * self._V
        wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)
        return LinkTransforms(p, wxyz)
