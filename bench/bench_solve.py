"""IK solve benchmark: 500 seeded reachable targets, cram_teleop.solve beside its peers.

Targets are FK of random joint vectors within the limits; every solver starts from
q0 = [650 mm, 0.1 rad x 11]. Success, the same test for every solver, judged here on the
returned q: position error <= 0.1 mm, orientation error <= 0.1 deg and q within the joint
limits. Two tables, like for like:

* single start: `solve` with `max_restarts=0`, plain DLS, pink (one start by design) and the
  Robotics Toolbox's `ik_LM` with `slimit=1`;
* multi-start: `solve` with its default 3 random restarts against `ik_LM` with as many
  searches (4) and with its default (100).

The RTB model is built from the same DH table and checked against our FK to 1e-9 first.
Prints success rate, median and p99 time per solve, and median iterations, for each solver
in the same run (compare ratios: the machine is noisy).

    python bench/bench_solve.py [--targets 500] [--seed 0] [--no-peers]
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


def rtb_model(robot):
    """CRAM in the Robotics Toolbox (its ETS), built from the same DH table as ours (dh.toml).

    Checks that its FK reproduces ours to 1e-9 on 1000 random configurations within the
    limits before anything is timed.
    """
    import roboticstoolbox as rtb

    from cram_teleop.core.description import read_dh_table

    links = []
    for L in read_dh_table().links:
        qlim = [L.q_min, L.q_max]
        if L.joint == "prismatic":
            links.append(
                rtb.PrismaticDH(theta=L.theta, a=L.a, alpha=L.alpha, offset=L.d, qlim=qlim)
            )
        else:
            links.append(rtb.RevoluteDH(d=L.d, a=L.a, alpha=L.alpha, offset=L.theta, qlim=qlim))
    # The robot's ETS, built once: DHRobot.ik_LM rebuilds it on every call (about 20 ms here).
    model = rtb.DHRobot(links, name="cram").ets()
    rng = np.random.default_rng(1)
    worst = max(
        float(np.max(np.abs(model.fkine(q).A - robot.fk(q)))) for q in robot.random_q(rng, 1000)
    )
    if not worst <= 1e-9:
        raise SystemExit(f"the RTB model does not reproduce our FK: max |dT| = {worst:.1e}")
    return model, worst


def run_rtb(robot, model, q0, targets, searches, max_iter=100):
    """Robotics Toolbox `ik_LM` (C++, Chan's damping), first search from q0.

    `searches` is its `slimit` (1 = a single start; each further search starts from a random
    configuration); `joint_limits=True` rejects a solution outside the limits and searches on.
    Its stopping rule is E = 0.5 |e|^2 <= 0.5 TOL_P^2, which implies both of our tolerances.
    """
    tol = 0.5 * TOL_P**2
    times, ok, iters, used = [], 0, [], []
    for T in targets:
        t = time.perf_counter()
        sol = model.ik_LM(T, q0=q0, ilimit=max_iter, slimit=searches, tol=tol, joint_limits=True)
        times.append(time.perf_counter() - t)
        iters.append(sol.iterations)
        used.append(sol.searches)
        ok += success(robot, np.asarray(sol.q, dtype=float), T)[1]
    return times, ok, iters, sum(min(s, searches) > 1 for s in used)  # s = slimit + 1 on failure


def row(name, times, ok, n, iters, extra=""):
    t = np.array(times) * 1e3
    print(
        f"| {name} | {100 * ok / n:6.1f} % | {np.median(t):8.3f} | {np.percentile(t, 99):8.3f} "
        f"| {np.median(iters):5.0f} | {extra} |"
    )


def header(title: str) -> None:
    print(f"\n{title}\n")
    print("| solver | success (0.1 mm, 0.1 deg, in limits) | median | p99 | iters | note |")
    print("|---|---|---|---|---|---|")


def main(targets: int = 500, seed: int = 0, with_peers: bool = True) -> None:
    robot = load_robot()
    rng = np.random.default_rng(seed)
    q0 = np.array([0.65] + [0.1] * 11)
    Ts = [robot.fk(q) for q in robot.random_q(rng, targets)]
    no_null = IKParams(max_linear_step=0.3, max_angular_step=1.0, null_space=NullSpace.NONE)
    print(
        f"{targets} targets, seed {seed}; every solver starts from q0; times in ms per solve; "
        f"{os.cpu_count()} CPUs, load average at the start {os.getloadavg()[0]:.1f}"
    )
    model = None
    if with_peers:
        import pink
        import roboticstoolbox as rtb

        model, worst = rtb_model(robot)
        print(
            f"pink {pink.__version__}, roboticstoolbox {rtb.__version__}; "
            f"RTB model from dh.toml, FK max |dT| against ours {worst:.1e} over 1000 q"
        )

    header("single start (no restarts)")
    times, ok, iters, _ = run_cram(robot, q0, Ts, max_restarts=0)
    row("cram_teleop.solve, max_restarts=0", times, ok, targets, iters)
    times, ok, iters, _ = run_cram(robot, q0, Ts, no_null, max_restarts=0)
    row("cram_teleop.solve, no null space, max_restarts=0", times, ok, targets, iters)
    times, ok, iters, bad = run_plain_dls(robot, q0, Ts)
    row(
        "plain DLS (no limits, no null space)",
        times,
        ok,
        targets,
        iters,
        f"{bad} reached but out of limits",
    )
    if with_peers:
        times, ok, iters = run_pink(robot, q0, Ts)
        row("pink + daqp (FrameTask + ConfigurationLimit)", times, ok, targets, iters)
        times, ok, iters, _ = run_rtb(robot, model, q0, Ts, searches=1)
        row("RTB ik_LM, slimit=1", times, ok, targets, iters)

    header("multi-start (q0, then random restarts within the limits)")
    times, ok, iters, restarts = run_cram(robot, q0, Ts)
    row(
        "cram_teleop.solve, max_restarts=3 (default)",
        times,
        ok,
        targets,
        iters,
        f"{restarts} restarted",
    )
    times, ok, iters, restarts = run_cram(robot, q0, Ts, no_null)
    row(
        "cram_teleop.solve, no null space, max_restarts=3",
        times,
        ok,
        targets,
        iters,
        f"{restarts} restarted",
    )
    if with_peers:
        for searches in (4, 100):
            times, ok, iters, restarts = run_rtb(robot, model, q0, Ts, searches=searches)
            row(f"RTB ik_LM, slimit={searches}", times, ok, targets, iters, f"{restarts} restarted")
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--no-peers", dest="with_peers", action="store_false", help="skip pink and the RTB"
    )
    a = parser.parse_args()
    main(a.targets, a.seed, a.with_peers)
