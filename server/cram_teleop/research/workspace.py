"""A map of the workspace by the WHIM: the best and mean Δ_W reachable in each voxel.

Configurations are sampled uniformly within the joint limits (a seeded generator, in
vectorised batches); their end-effector positions and translational Jacobian blocks come from
`batch_kinematics`, a numpy forward-kinematics pass over the whole batch that follows the
Pinocchio model's joint placements (checked against `Robot.kinematics` in the tests). Δ_W
(eq. 18) of each block, for a given task ellipsoid W, is binned by the voxel of the end
effector: each voxel keeps the largest (the best configuration found for that position) and
the mean Δ_W, and the number of samples.

Output (docs/research.md, "Workspace map"): `workspace.npz` with

* ``points`` (M, 3) float64: voxel centres in the base frame {1} [m];
* ``colors`` (M, 3) uint8: the viridis colour of the best Δ_W (0 → dark blue, 1 → yellow);
* ``best``, ``mean`` (M,) float64: best and mean Δ_W; ``count`` (M,) int64: samples;
* ``voxel_size`` [m], ``W`` (3, 3), ``samples``, ``seed``: how it was made;

and `workspace.png`, heat maps of the best and mean Δ_W in three projections.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cram_teleop.core import measures
from cram_teleop.core.robot import Robot
from cram_teleop.errors import RobotModelError

_AXES = {"X": 0, "Y": 1, "Z": 2}


def _joint_kinds(robot: Robot) -> list[tuple[bool, int]]:
    """(revolute?, axis index) of each joint, from the Pinocchio joint model names."""
    out = []
    for i in range(1, robot.model.njoints):
        short = robot.model.joints[i].shortname()  # e.g. JointModelRZ, JointModelPX
        kind, axis = short[-2], short[-1]
        if kind not in "RP" or axis not in _AXES:
            raise RobotModelError(f"batch kinematics handles axis-aligned joints only, not {short}")
        out.append((kind == "R", _AXES[axis]))
    return out


def batch_kinematics(robot: Robot, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """End-effector positions and base-aligned Jacobians of a batch of configurations.

    T_i = T_(i-1) M_i X_i(q_i) down the chain (M_i: the joint placement in its parent,
    X_i: rotation about / translation along its axis); column i of J is
    [a_i × (p_ee - o_i); a_i] for a revolute joint and [a_i; 0] for a prismatic one, with a_i
    the joint axis and o_i its origin in the base frame.

    Args:
        robot: a serial chain of axis-aligned revolute and prismatic joints.
        qs: configurations (N, n) [m, rad].

    Returns:
        (p (N, 3) [m], J (N, 6, n)), equal to `Robot.kinematics` per configuration.
    """
    qs = np.asarray(qs, dtype=float)
    N, n = qs.shape
    model = robot.model
    T = np.broadcast_to(np.eye(4), (N, 4, 4)).copy()
    axes = np.empty((N, n, 3))
    origins = np.empty((N, n, 3))
    for i, (revolute, ax) in enumerate(_joint_kinds(robot)):
        T = (T.reshape(-1, 4) @ model.jointPlacements[i + 1].homogeneous).reshape(N, 4, 4)
        if revolute:  # right-multiply by the rotation about `ax`: mixes two columns
            c, s = np.cos(qs[:, i])[:, None], np.sin(qs[:, i])[:, None]
            a, b = ((1, 2), (2, 0), (0, 1))[ax]  # R_ax maps e_a -> c e_a + s e_b
            col_a, col_b = T[:, :, a].copy(), T[:, :, b].copy()
            T[:, :, a] = c * col_a + s * col_b
            T[:, :, b] = c * col_b - s * col_a
        else:
            T[:, :, 3] += qs[:, i, None] * T[:, :, ax]
        axes[:, i] = T[:, :3, ax]
        origins[:, i] = T[:, :3, 3]
    frame = model.frames[robot.ee_frame_id]
    T_ee = (T.reshape(-1, 4) @ frame.placement.homogeneous).reshape(N, 4, 4)
    p = T_ee[:, :3, 3]
    J = np.zeros((N, 6, n))
    rev = np.array([k[0] for k in _joint_kinds(robot)])
    lever = p[:, None, :] - origins
    J[:, :3, rev] = np.cross(axes[:, rev], lever[:, rev]).transpose(0, 2, 1)
    J[:, 3:, rev] = axes[:, rev].transpose(0, 2, 1)
    J[:, :3, ~rev] = axes[:, ~rev].transpose(0, 2, 1)
    return p, J


@dataclass
class WorkspaceMap:
    """Voxelised Δ_W: see the module docstring for the fields."""

    points: np.ndarray
    best: np.ndarray
    mean: np.ndarray
    count: np.ndarray
    voxel_size: float
    W: np.ndarray
    samples: int
    seed: int

    def colors(self) -> np.ndarray:
        """(M, 3) uint8 viridis colours of `best`."""
        import matplotlib

        rgba = matplotlib.colormaps["viridis"](np.clip(self.best, 0.0, 1.0))
        return np.round(rgba[:, :3] * 255.0).astype(np.uint8)


def workspace_map(
    robot: Robot,
    W,
    *,
    samples: int = 200_000,
    seed: int = 0,
    voxel_size: float = 0.05,
    batch: int = 20_000,
    progress: Callable[[int], None] | None = None,
) -> WorkspaceMap:
    """Sample `samples` configurations within the limits and bin Δ_W by end-effector voxel.

    Args:
        robot: the robot (translational rows x revolute columns block, as the paper).
        W: task ellipsoid (3, 3) of eq. (18), validated by `measures.validate_weight`.
        samples: configurations to sample.
        seed: of `numpy.random.default_rng`.
        voxel_size: voxel edge [m].
        batch: configurations per vectorised batch.
        progress: called with the number of samples done in each batch.
    """
    W = measures.validate_weight(W, 3)
    if voxel_size <= 0 or samples < 1:
        raise ValueError("voxel_size and samples must be positive")
    rng = np.random.default_rng(seed)
    keys_all, values_all = [], []
    done = 0
    while done < samples:
        k = min(batch, samples - done)
        qs = robot.random_q(rng, k)
        p, J = batch_kinematics(robot, qs)
        block = measures.jacobian_block(J, robot.is_revolute)
        values_all.append(np.asarray(measures.whim(block, W), dtype=float))
        keys_all.append(np.floor(p / voxel_size).astype(np.int64))
        done += k
        if progress is not None:
            progress(k)
    keys = np.concatenate(keys_all)
    values = np.concatenate(values_all)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    count = np.bincount(inverse, minlength=len(uniq))
    total = np.bincount(inverse, weights=values, minlength=len(uniq))
    best = np.full(len(uniq), -np.inf)
    np.maximum.at(best, inverse, values)
    return WorkspaceMap(
        points=(uniq + 0.5) * voxel_size,
        best=best,
        mean=total / count,
        count=count.astype(np.int64),
        voxel_size=float(voxel_size),
        W=np.array(W),
        samples=int(samples),
        seed=int(seed),
    )


def save_map(wmap: WorkspaceMap, out_dir: str | Path) -> list[Path]:
    """Write `workspace.npz` (the scene's point-cloud overlay) and `workspace.png`."""
    from cram_teleop.research import plots

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    npz = out / "workspace.npz"
    np.savez_compressed(
        npz,
        points=wmap.points,
        colors=wmap.colors(),
        best=wmap.best,
        mean=wmap.mean,
        count=wmap.count,
        voxel_size=wmap.voxel_size,
        W=wmap.W,
        samples=wmap.samples,
        seed=wmap.seed,
    )
    diag = ", ".join(f"{v:g}" for v in np.diag(wmap.W))
    png = plots.plot_workspace(
        wmap.points,
        wmap.best,
        wmap.mean,
        out / "workspace.png",
        voxel_size=wmap.voxel_size,
        title=f"Δ_W over the workspace: W = diag({diag}), {wmap.samples} samples, "
        f"{wmap.voxel_size * 100:g} cm voxels",
    )
    return [npz, png]
