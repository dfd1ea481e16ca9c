"""IK step benchmark: one IK step (`StepPlan.step`) on CRAM beside its parts and two peers.

One step = FK + Jacobian + damping measure + damped solve + null space + limits, computed by
the compiled kernel with a plan built once (as the controller does); `ik_step`, which builds
the plan on every call, is timed beside it. Peers in the same run: the same step in NumPy + Pinocchio (the test
suite's reference implementation, which the kernel matches to 1e-12), a bare numpy DLS step
(FK + J + 6x6 solve, nothing else), and one pink step (FrameTask + ConfigurationLimit, daqp).
Single-threaded BLAS. Prints median and p99 [us].

    python bench/bench_ik.py [--n 20000]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

from cram_teleop.core import _kernels, measures
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.ik import IKParams, StepPlan, ik_step
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import pose_error

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "core"))
import reference_ik


def timeit(fn, n: int) -> np.ndarray:
    for _ in range(min(1000, n)):
        fn()
    out = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t = clock()
        fn()
        out[i] = clock() - t
    return out / 1e3


def main(n: int = 20000) -> None:
    robot = load_robot()
    q = np.array(cram_configurations().q("research_home"))  # well-conditioned, Δ_H ≈ 0.65
    T_goal = robot.fk(q + 0.01)
    dt = 0.002
    tick = IKParams(max_linear_step=0.25 * dt, max_angular_step=1.0 * dt, alpha=0.5 * dt)
    solver = IKParams()
    T, J = robot.kinematics(q)
    block = measures.jacobian_block(J, robot.is_revolute)
    I6 = np.eye(6)

    def bare_dls():
        Tc, Jc = robot.kinematics(q)
        e = pose_error(T_goal, Tc)
        return Jc.T @ np.linalg.solve(Jc @ Jc.T + 1e-4 * I6, e)

    c = robot.chain
    T_out, J_out = np.empty((4, 4)), np.empty((6, 12))

    def kernel_fk():
        _kernels.chain_kinematics(
            q, c.placements, c.axes, c.revolute, c.ee_joint, c.M_ee, T_out, J_out
        )

    tick_plan, solver_plan = StepPlan(robot, tick), StepPlan(robot, solver)
    cases = {
        "ik_step (controller tick: dt, a_max, null space)": lambda: tick_plan.step(
            q, T_goal, dt=dt, dq_prev=np.zeros(12)
        ),
        "ik_step (solver: position box only)": lambda: solver_plan.step(q, T_goal),
        "  ik_step(robot, q, T, params): the plan built per call": lambda: ik_step(
            robot, q, T_goal, solver
        ),
        "  part: FK + Jacobian (kernel)": kernel_fk,
        "  part: FK + Jacobian (pinocchio)": lambda: robot.kinematics(q),
        "  for scale: pose error with pin.log3 in NumPy": lambda: pose_error(T_goal, T),
        "  part: Delta_H of the 3x11 block": lambda: measures.harmonic_isotropy(block),
        "peer: the same tick step in NumPy (reference_ik)": lambda: reference_ik.ik_step(
            robot, q, T_goal, tick, dt=dt, dq_prev=np.zeros(12)
        ),
        "peer: bare numpy DLS step": bare_dls,
    }
    try:
        import pink
        from pink.limits import ConfigurationLimit
        from pink.tasks import FrameTask

        conf = pink.Configuration(robot.model, robot.model.createData(), q.copy())
        task = FrameTask(robot.ee_frame, position_cost=1.0, orientation_cost=1.0)
        task.set_target(pin.SE3(T_goal))
        limit = ConfigurationLimit(robot.model)
        cases["peer: pink step (daqp)"] = lambda: pink.solve_ik(
            conf, [task], dt, solver="daqp", limits=[limit], safety_break=False
        )
    except ImportError:
        print("(pink not installed: `make bench` installs the bench extra)")
    print(
        f"{n} calls each, times in microseconds; {os.cpu_count()} CPUs, "
        f"load average at the start {os.getloadavg()[0]:.1f}\n"
    )
    print("| case | median | p99 |")
    print("|---|---|---|")
    for name, fn in cases.items():
        t = timeit(fn, n)
        print(f"| {name} | {np.median(t):.1f} | {np.percentile(t, 99):.1f} |")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20000)
    main(parser.parse_args().n)
