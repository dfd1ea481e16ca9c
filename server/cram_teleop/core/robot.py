"""A serial robot loaded from URDF with Pinocchio: forward kinematics and Jacobians.

`load_robot()` gives CRAM; `load_robot(urdf_path, ee_frame)` any serial chain of 1-DoF
prismatic and revolute joints. All quantities are in the root link's frame ("base"), SI units.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from cram_teleop.core import description
from cram_teleop.core.limits import JointLimits
from cram_teleop.errors import FrameNotFound, InvalidInput, RobotModelError

__all__ = ["Chain", "JointLimits", "Kinematics", "Robot", "load_robot"]

_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}

DEFAULT_ACCEL_PER_VEL = 10.0
"""For a URDF (which carries no acceleration limit): a_max = this x v_max [1/s]."""


class Kinematics(NamedTuple):
    """End-effector pose and Jacobian at one configuration.

    Attributes:
        T_base_ee: pose of the end effector in the base frame, (4, 4).
        J_base: base-aligned geometric Jacobian (6, n): rows [v; omega] of the end-effector
            origin, columns per joint [m/s or rad/s per unit joint rate].
    """

    T_base_ee: np.ndarray
    J_base: np.ndarray


class Chain(NamedTuple):
    """The serial chain as flat read-only arrays, for the compiled kernels (`ik.StepPlan` packs
    them into the step's arguments; `_kernels.chain_kinematics` takes them as they are).

    Attributes:
        placements: (n, 4, 4) placement of joint i in joint i-1's frame (the base for i = 0).
        axes: (n, 3) unit axis of joint i in its own frame.
        revolute: (n,) True for revolute joints.
        ee_joint: index of the joint the end-effector frame hangs on (-1: the base).
        M_ee: (4, 4) placement of the end-effector frame in that joint's frame.
        columns: joint indices (int64) of the "revolute", "prismatic" and "all" columns.
    """

    placements: np.ndarray
    axes: np.ndarray
    revolute: np.ndarray
    ee_joint: int
    M_ee: np.ndarray
    columns: dict[str, np.ndarray]


def _chain(model: pin.Model, ee_frame_id: int, is_revolute: np.ndarray) -> Chain:
    n = model.nq
    data = model.createData()
    q0 = pin.neutral(model)
    pin.computeJointJacobians(model, data, q0)
    axes = np.empty((n, 3))
    for i in range(n):
        S = pin.getJointJacobian(model, data, i + 1, pin.LOCAL)[:, i]  # motion subspace [v; w]
        axes[i] = S[3:] if is_revolute[i] else S[:3]
    frame = model.frames[ee_frame_id]
    revolute = np.ascontiguousarray(is_revolute, dtype=np.bool_)
    chain = Chain(
        placements=np.ascontiguousarray(
            [model.jointPlacements[i].homogeneous for i in range(1, n + 1)]
        ),
        axes=np.ascontiguousarray(axes),
        revolute=revolute,
        ee_joint=int(frame.parentJoint) - 1,
        M_ee=np.ascontiguousarray(frame.placement.homogeneous),
        columns={
            "revolute": np.flatnonzero(revolute).astype(np.int64),
            "prismatic": np.flatnonzero(~revolute).astype(np.int64),
            "all": np.arange(n, dtype=np.int64),
        },
    )
    for a in (chain.placements, chain.axes, chain.revolute, chain.M_ee, *chain.columns.values()):
        a.setflags(write=False)
    return chain


class Robot:
    """A serial manipulator: model, end-effector frame and joint limits.

    Holds one `pinocchio.Data` workspace, so one `Robot` must not be used from two threads at
    once; `copy()` gives an independent one that shares the (immutable) model.

    Attributes:
        model: the Pinocchio model (not to be modified).
        ee_frame: name of the end-effector frame.
        n: number of joints.
        joint_names: names of the n joints, base to tip.
        is_revolute: bool mask (n,), True for revolute joints, False for prismatic.
        limits: joint position/velocity/acceleration limits.
        chain: the chain as flat arrays for the compiled IK step.
    """

    def __init__(self, model: pin.Model, ee_frame: str, limits: JointLimits | None = None):
        _check_serial(model)
        if not model.existFrame(ee_frame):
            names = [f.name for f in model.frames if f.name != "universe"]
            raise FrameNotFound(f"frame {ee_frame!r} not in the model; frames: {', '.join(names)}")
        self.model = model
        self.data = model.createData()
        self.ee_frame = ee_frame
        self.ee_frame_id = model.getFrameId(ee_frame)
        self.n = model.nq
        self.joint_names = tuple(model.names[1:])
        kinds = [model.joints[i].shortname() for i in range(1, model.njoints)]
        mask = np.array([k in _REVOLUTE for k in kinds])
        mask.setflags(write=False)
        self.is_revolute = mask
        self.chain = _chain(model, self.ee_frame_id, mask)
        if limits is None:
            v = np.array(model.velocityLimit, dtype=float)
            limits = JointLimits(
                model.lowerPositionLimit, model.upperPositionLimit, v, DEFAULT_ACCEL_PER_VEL * v
            )
        if limits.q_min.shape != (self.n,):
            raise RobotModelError(
                f"limits are for {limits.q_min.shape[0]} joints, robot has {self.n}"
            )
        self.limits = limits

    def copy(self) -> Robot:
        """An independent Robot (own Data) sharing the model and limits."""
        return Robot(self.model, self.ee_frame, self.limits)

    # --- input checks ------------------------------------------------------------------

    def check_q(self, q, name: str = "q") -> np.ndarray:
        """Validate a joint vector: shape (n,) and finite. Returns float64 array."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n,):
            raise InvalidInput(f"{name}: expected shape ({self.n},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise InvalidInput(f"{name}: contains non-finite values")
        return q

    # --- kinematics --------------------------------------------------------------------

    def kinematics(self, q: np.ndarray) -> Kinematics:
        """Pose and base-aligned Jacobian of the end effector, in one FK pass.

        Args:
            q: joint vector (n,) [m or rad]; trusted (validate with `check_q` at the boundary).
        """
        J = pin.computeFrameJacobian(
            self.model, self.data, q, self.ee_frame_id, pin.LOCAL_WORLD_ALIGNED
        )
        T = pin.updateFramePlacement(self.model, self.data, self.ee_frame_id).homogeneous
        return Kinematics(T, J)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Pose of the end effector in the base frame, (4, 4)."""
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self.ee_frame_id).homogeneous

    def frame_poses(self, q: np.ndarray, frames: list[str] | None = None) -> dict[str, np.ndarray]:
        """Poses (4, 4) in the base frame of the named frames (all body frames when None)."""
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        if frames is None:
            frames = [f.name for f in self.model.frames if f.type == pin.FrameType.BODY]
        out = {}
        for name in frames:
            if not self.model.existFrame(name):
                raise FrameNotFound(f"frame {name!r} not in the model")
            out[name] = self.data.oMf[self.model.getFrameId(name)].homogeneous.copy()
        return out

    def jacobian_derivative(self, q: np.ndarray, J_base: np.ndarray | None = None) -> np.ndarray:
        """Exact derivative of the base-aligned end-effector Jacobian, shape (n, 6, n).

        dJ[k, :, i] = dJ_i/dq_k. For a serial chain with angular columns w_j (zero for
        prismatic joints) and linear columns v_j:

            k < i:  dv_i/dq_k = w_k x v_i,   dw_i/dq_k = w_k x w_i
            k >= i: dv_i/dq_k = w_i x v_k,   dw_i/dq_k = 0

        (joint k upstream rotates everything after it; joint k downstream moves only the
        end-effector point).
        """
        if J_base is None:
            J_base = self.kinematics(q).J_base
        v = J_base[:3].T  # (n, 3)
        w = J_base[3:].T
        n = self.n
        dJ = np.zeros((n, 6, n))
        k_idx, i_idx = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        up = k_idx < i_idx  # joint k before joint i
        # k < i
        dv_up = np.cross(w[:, None, :], v[None, :, :])  # [k, i] = w_k x v_i
        dw_up = np.cross(w[:, None, :], w[None, :, :])
        # k >= i
        dv_down = np.cross(w[None, :, :], v[:, None, :])  # [k, i] = w_i x v_k
        dv = np.where(up[..., None], dv_up, dv_down)
        dw = np.where(up[..., None], dw_up, 0.0)
        dJ[:, :3, :] = dv.transpose(0, 2, 1)
        dJ[:, 3:, :] = dw.transpose(0, 2, 1)
        return dJ

    def random_q(self, rng: np.random.Generator, size: int | None = None) -> np.ndarray:
        """Uniform random joint vectors within the limits, shape (n,) or (size, n)."""
        shape = (self.n,) if size is None else (size, self.n)
        return rng.uniform(self.limits.q_min, self.limits.q_max, size=shape)


def _check_serial(model: pin.Model) -> None:
    if model.nq != model.nv or model.njoints - 1 != model.nq:
        raise RobotModelError(
            "only serial chains of 1-DoF joints are supported "
            f"(model has nq={model.nq}, nv={model.nv}, {model.njoints - 1} joints)"
        )
    for i in range(1, model.njoints):
        kind = model.joints[i].shortname()
        if kind not in _REVOLUTE | _PRISMATIC:
            raise RobotModelError(
                f"joint {model.names[i]!r} is {kind}; only revolute and prismatic are supported"
            )
        if model.parents[i] != i - 1:
            raise RobotModelError(f"joint {model.names[i]!r} branches: the chain must be serial")
    if not (
        np.all(np.isfinite(model.lowerPositionLimit))
        and np.all(np.isfinite(model.upperPositionLimit))
    ):
        raise RobotModelError("every joint needs finite position limits in the URDF")


def load_robot(urdf_path: str | Path | None = None, ee_frame: str | None = None) -> Robot:
    """Load a serial robot from URDF.

    Args:
        urdf_path: the URDF; CRAM (`robot_description/cram/cram.urdf`) when None.
        ee_frame: end-effector frame name; CRAM's frame {13} (`frame_13`) when None with the
            default URDF, else required.

    Returns:
        The robot. For CRAM the drive's velocity and acceleration limits come from `dh.toml`;
        for another URDF, velocity from `<limit velocity>` and a_max = 10 v_max.

    Raises:
        RobotModelError: the URDF is not a serial chain of prismatic/revolute joints.
        FrameNotFound: `ee_frame` does not exist (the message lists the frames).
    """
    limits = None
    if urdf_path is None:
        table = description.read_dh_table()
        urdf_path = description.default_urdf_path()
        ee_frame = ee_frame or table.ee_frame
        limits = JointLimits(
            [lk.q_min for lk in table.links],
            [lk.q_max for lk in table.links],
            table.v_max,
            table.a_max,
        )
    elif ee_frame is None:
        raise InvalidInput("ee_frame is required with a custom urdf_path")
    urdf_path = Path(urdf_path)
    if not urdf_path.is_file():
        raise RobotModelError(f"URDF not found: {urdf_path}")
    model = pin.buildModelFromUrdf(str(urdf_path))
    return Robot(model, ee_frame, limits)
