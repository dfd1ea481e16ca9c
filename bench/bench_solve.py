"""IK solve benchmark: 500 seeded reachable targets, cram_teleop.solve beside pink and plain DLS.

Targets are FK of random joint vectors within the limits; every solver starts from
q0 = [650 mm, 0.1 rad x 11]. Success means position error <= 0.1 mm, orientation error
<= 0.1 deg and the final q within the joint limits. Prints success rate, median and p99
time per solve, and iterations, for each solver in the same run (compare ratios: the
machine is noisy).

    python bench/bench_solve.py [--targets 500] [--seed 0] [--no-pink]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import math
import time

import numpy as np
import pinocchio as pin

from cram_teleop.core.ik import IKParams, NullSpace, solve
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import pose_error

TOL_P = 1e-4
TOL_R = math.radians(0.1)


def success(robot, q, T) -> tuple[bool, bool]:
    """(reached within tolerance, reached and within limits)."""
    e = pose_error(T, robot.fk(q))
    reached = np.linalg.norm(e[:3]) <= TOL_P and np.linalg.norm(e[3:]) <= TOL_R
    return bool(reached), bool(reached and robot.limits.contains(q, tol=1e-9))


def run_cram(robot, q0, targets, params=None, **kw):
    times, ok, iters, restarts = [], 0, [], 0
    for T in targets:
        t = time.perf_counter()
        r = solve(robot, q0, T, params, **kw)
        times.append(time.perf_counter() - t)
        ok += success(robot, r.q, T)[1]
        iters.append(r.iterations)
        restarts += r.restarts > 0
    return times, ok, iters, restarts


def run_plain_dls(robot, q0, targets, lam=1e-4, max_iter=100):
    """Textbook damped least squares, no limits, no null space (the issue's 'plain DLS')."""
    times, ok, in_limits_fail, iters = [], 0, 0, []
    for T in targets:
        t = time.perf_counter()
        q = q0.copy()
        k = 0
        for k in range(max_iter):  # noqa: B007 (k is reported)
            T_c, J = robot.kinematics(q)
            e = pose_error(T, T_c)
            if np.linalg.norm(e[:3]) <= TOL_P and np.linalg.norm(e[3:]) <= TOL_R:
                break
            q = q + J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e)
        times.append(time.perf_counter() - t)
        iters.append(k + 1)
        reached, good = success(robot, q, T)
        ok += good
        in_limits_fail += reached and not good
    return times, ok, iters, in_limits_fail


def run_pink(robot, q0, targets, dt=0.1, max_iter=200):
    import pink
    from pink.limits import ConfigurationLimit
    from pink.tasks import FrameTask

    model = robot.model
    limit = ConfigurationLimit(model)
    times, ok, iters = [], 0, []
    for T in targets:
        t = time.perf_counter()
        data = model.createData()
        conf = pink.Configuration(model, data, q0.copy())
        task = FrameTask(robot.ee_frame, position_cost=1.0, orientation_cost=1.0, lm_damping=1e-6)
        task.set_target(pin.SE3(T))
        k = 0
        for k in range(max_iter):  # noqa: B007
            e = pose_error(T, conf.get_transform_frame_to_world(robot.ee_frame).homogeneous)
            if np.linalg.norm(e[:3]) <= TOL_P and np.linalg.norm(e[3:]) <= TOL_R:
                break
            v = pink.solve_ik(conf, [task], dt, solver="daqp", limits=[limit], safety_break=False)
            conf.integrate_inplace(v, dt)
        times.append(time.perf_counter() - t)
        iters.append(k + 1)
        ok += success(robot, conf.q, T)[1]
    return times, ok, iters


def row(name, times, ok, n, iters, extra=""):
    t = np.array(times) * 1e3
    print(
        f"| {name:34s} | {100 * ok / n:6.1f} % | {np.median(t):8.3f} | {np.percentile(t, 99):8.3f} "
        f"| {np.median(iters):5.0f} | {extra} |"
    )


def main(targets: int = 500, seed: int = 0, with_pink: bool = True) -> None:
    robot = load_robot()
    rng = np.random.default_rng(seed)
    q0 = np.array([0.65] + [0.1] * 11)
    Ts = [robot.fk(q) for q in robot.random_q(rng, targets)]
    print(f"{targets} targets, seed {seed}; times in ms per solve\n")
    print("| solver | success (0.1 mm, 0.1 deg, in limits) | median | p99 | iters | note |")
    print("|---|---|---|---|---|---|")
    times, ok, iters, restarts = run_cram(robot, q0, Ts)
    row("cram_teleop.solve (paper, eq. 21)", times, ok, targets, iters, f"{restarts} restarted")
    times, ok, iters, restarts = run_cram(
        robot,
        q0,
        Ts,
        IKParams(max_linear_step=0.3, max_angular_step=1.0, null_space=NullSpace.NONE),
    )
    row("cram_teleop.solve, no null space", times, ok, targets, iters, f"{restarts} restarted")
    times, ok, iters, bad = run_plain_dls(robot, q0, Ts)
    row(
        "plain DLS (no limits, no null space)",
        times,
        ok,
        targets,
        iters,
        f"{bad} reached but out of limits",
    )
    if with_pink:
        times, ok, iters = run_pink(robot, q0, Ts)
        row("pink 4 + daqp (FrameTask + ConfigurationLimit)", times, ok, targets, iters, "")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-pink", dest="with_pink", action="store_false")
    a = parser.parse_args()
    main(a.targets, a.seed, a.with_pink)
