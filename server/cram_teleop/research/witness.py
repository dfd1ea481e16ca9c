"""Witness configurations for inspection points: a local search for a q that puts the tip at a
point with every pair of shapes at least a margin apart.

Damped Gauss-Newton (Levenberg-Marquardt) on the residuals

    r(q) = [ p_tip(q) - p*,  w_c (m - d_k(q)) for every pair k nearer than m ]

with the Jacobian [J_p; -w_c dd_k/dq] (the tip's translational Jacobian and the pairs'
distance gradients of `CollisionChecker.distances`), each iterate clipped to the joint limits
shrunk by a small margin. From several starts (the given seeds, then random configurations
with the carriage high on the rail), the first that converges wins. The tip's orientation is
free. `python -m cram_teleop.research.witness ENV.toml` prints a `witness_q` for every
inspection point of an environment's data file.

Units: metres, radians.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import numpy as np

from cram_teleop.core.collision import CollisionChecker, parse_environment
from cram_teleop.core.environment import generate_environment_urdf, read_environment_spec
from cram_teleop.core.robot import Robot, load_robot

__all__ = ["find_witness", "main"]

MARGIN_M = 0.025
"""Clearance the search asks for [m] (the witnesses must keep 20 mm: 5 mm to spare)."""
TIP_TOL_M = 5e-5
"""Tip error at which a search has converged [m] (a witness is written to 0.1 mrad)."""


def _solve(
    robot: Robot,
    checker: CollisionChecker,
    point: np.ndarray,
    q: np.ndarray,
    margin_m: float,
    iterations: int,
) -> tuple[np.ndarray, float, float]:
    """One local search from `q`; returns (q, tip error [m], clearance [m])."""
    lo = robot.limits.q_min + 1e-3
    hi = robot.limits.q_max - 1e-3
    mu = 1e-2
    for _ in range(iterations):
        T, J = robot.kinematics(q)
        e = T[:3, 3] - point
        near = checker.distances(q, margin_m, gradients=True)
        rows = [J[:3]] + [-np.asarray(p.gradient)[None] for p in near]
        res = [e] + [np.array([margin_m - p.distance_m]) for p in near]
        A, r = np.vstack(rows), np.concatenate(res)
        step = -np.linalg.solve(A.T @ A + mu * np.eye(q.shape[0]), A.T @ r)
        norm = float(np.linalg.norm(step))
        if norm > 0.2:
            step *= 0.2 / norm
        q = np.clip(q + step, lo, hi)
        if not near and np.linalg.norm(e) < TIP_TOL_M:
            break
    err = float(np.linalg.norm(robot.fk(q)[:3, 3] - point))
    return q, err, checker.clearance(q).min_m


def find_witness(
    robot: Robot,
    checker: CollisionChecker,
    point: Sequence[float],
    seeds: Sequence[Sequence[float]] = (),
    *,
    margin_m: float = MARGIN_M,
    keep_m: float = 0.02,
    starts: int = 40,
    iterations: int = 300,
    seed: int = 0,
) -> np.ndarray | None:
    """A configuration with the tip at `point` [m] (base frame) and every pair at least
    `keep_m` apart, or None when none of the starts gets there.

    Args:
        robot: the robot.
        checker: its pairs in the environment.
        point: the tip's position (3,) [m].
        seeds: starts tried first (n,) each.
        margin_m: the clearance the penalty asks for [m] (> `keep_m`).
        keep_m: the clearance a witness must have [m].
        starts: random starts after the seeds.
        iterations: Gauss-Newton iterations per start.
        seed: the random generator's seed.
    """
    p = np.asarray(point, dtype=float)
    rng = np.random.default_rng(seed)
    lim = robot.limits
    tries = [np.asarray(s, dtype=float) for s in seeds]
    for _ in range(starts):
        q = rng.uniform(-0.6, 0.6, robot.n)
        q[0] = rng.uniform(0.9, lim.q_max[0])
        tries.append(q)
    for q0 in tries:
        q, err, clearance = _solve(robot, checker, p, q0.copy(), margin_m, iterations)
        if err < TIP_TOL_M and clearance >= keep_m:
            return q
    return None


def main(argv: list[str] | None = None) -> int:
    """Print a `witness_q` for every inspection point of an environment data file (TOML)."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m cram_teleop.research.witness ENV.toml", file=sys.stderr)
        return 2
    spec = read_environment_spec(args[0])
    robot = load_robot()
    checker = CollisionChecker(robot, parse_environment(generate_environment_urdf(spec)))
    found = 0
    for name, xyz in spec.inspection_points.items():
        q = find_witness(robot, checker, xyz)
        if q is None:
            print(f"{name}: no witness found")
            continue
        found += 1
        values = ", ".join(f"{v:.4f}" for v in q)
        print(f"{name}: clearance {checker.clearance(q).min_m * 1e3:.1f} mm")
        print(f"witness_q = [{values}]")
    return 0 if found == len(spec.inspection_points) else 1


if __name__ == "__main__":
    raise SystemExit(main())
