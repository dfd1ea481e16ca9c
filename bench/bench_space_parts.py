"""Benchmark of two parts of the space guard's tick, on the ticks of bench_space_tick's rigs.

Runs scenarios (b) (the wing bay, far from its walls) and (c) (the bay and a wall 30 mm in
front of the tip) of `bench_space_tick.py`, the same controller and targets, and records:

- how many ticks the guard's reach test (`SpaceGuard._met`: `CollisionChecker.reach_met`,
  the operations of `core.damper.met_within_rows` compiled) decides without the damper's
  rows, of the ticks that ask it (some pair may be within d_i);
- each problem the damper's projection (`core.damper.project_step`) solves and changes the
  step on (a binding tick), then, after the run, solves every recorded problem again with
  the compiled projection (`core._active_set`) and with its former NumPy implementation
  (copied here as the peer, `numpy_project_step`: one NumPy call or more per active-set
  iteration), alternating, `--repeats` times each, and prints both medians and p99 [µs]
  and the largest difference of their solutions.

BLAS and OpenMP are pinned to one thread before numpy is imported, as in the control loop.

    python bench/bench_space_parts.py [--ticks 4000] [--repeats 3]
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse
import platform
import time

import numpy as np

from bench_space_tick import START_Q, Rig, target_cycle, wall_environment
from cram_teleop.control import space
from cram_teleop.control.config import ControllerConfig
from cram_teleop.core import collision, damper
from cram_teleop.core.robot import load_robot

_FEASIBILITY_TOL = 1e-12
_MAX_ITERATIONS_PER_ROW = 4


def numpy_project_step(dq, rows, lo, hi, scale, task=None):
    """`core.damper.project_step` as it was in NumPy (before `core._active_set`)."""
    if rows.G.shape[0] == 0 or damper.satisfied(rows, dq):
        return damper.Projection(dq, False, True)
    n = dq.shape[0]
    H = np.diag(1.0 / scale**2)
    if task is not None:
        H += task.T @ task
    L = np.linalg.cholesky(H)
    C = np.vstack([np.eye(n), -np.eye(n), rows.G])
    c = np.concatenate([lo, -hi, rows.b])
    w = _dual_active_set(L.T @ dq, np.linalg.solve(L, C.T).T, c)
    if w is None:
        return damper.Projection(dq, False, False)
    return damper.Projection(np.linalg.solve(L.T, w), True, True)


def _dual_active_set(y0, C, c):
    y = y0.copy()
    active: list[int] = []
    u = np.zeros(0)
    for _ in range(_MAX_ITERATIONS_PER_ROW * C.shape[0]):
        slack = C @ y - c
        p = int(np.argmin(slack))
        if slack[p] >= -_FEASIBILITY_TOL:
            return y
        u_p = 0.0
        while True:
            n_p = C[p]
            if active:
                N = C[active].T
                r = np.linalg.lstsq(N, n_p, rcond=None)[0]
                z = n_p - N @ r
            else:
                r = np.zeros(0)
                z = n_p
            zn = float(z @ n_p)
            s_p = float(n_p @ y - c[p])
            t2 = -s_p / zn if zn > 1e-14 else np.inf
            t1, drop = np.inf, -1
            for j, rj in enumerate(r):
                if rj > 1e-14 and u[j] / rj < t1:
                    t1, drop = u[j] / rj, j
            t = min(t1, t2)
            if not np.isfinite(t):
                return None
            if np.isfinite(t2):
                y = y + t * z
            u = u - t * r
            u_p += t
            if t2 <= t1:
                active.append(p)
                u = np.append(u, u_p)
                break
            del active[drop]
            u = np.delete(u, drop)
    return None


def main(ticks: int = 4000, repeats: int = 3) -> None:
    counts = {"asked": 0, "met": 0}
    problems: list[tuple] = []
    met, project = space.SpaceGuard._met, space.project_step

    def counted_met(self, q, dq, dt, distances):
        out = met(self, q, dq, dt, distances)
        counts["asked"] += 1
        counts["met"] += out
        return out

    def recorded_project(dq, rows, lo, hi, scale, task=None, **kwargs):
        out = project(dq, rows, lo, hi, scale, task, **kwargs)
        if out.limited or not out.feasible:
            problems.append((dq.copy(), rows, lo.copy(), hi.copy(), scale.copy(), task))
        return out

    space.SpaceGuard._met = counted_met
    space.project_step = recorded_project
    robot = load_robot()
    config = ControllerConfig.from_robot(robot)
    bay_path = collision.default_environments_dir() / "wing_bay.urdf"
    bay = collision.load_environment(bay_path, allow_meshes=False)
    T_tip = robot.fk(START_Q)
    walled = collision.parse_environment(wall_environment(bay_path.read_text(), T_tip, 0.03))
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}"
    )
    print(f"# {ticks} ticks per scenario; the projection's problems solved {repeats} times each")
    print("| scenario | ticks asking the reach test | decided by it | binding projections |")
    print("|---|---|---|---|")
    recorded = []
    for name, env in (("(b) wing bay", bay), ("(c) wing bay + a wall 30 mm", walled)):
        rig = Rig(
            robot, config, START_Q, collision.CollisionChecker(robot, env), target_cycle(T_tip)
        )
        counts.update(asked=0, met=0)  # the rig's settling ticks not counted
        problems.clear()
        rig.run(ticks)
        share = 100 * counts["met"] / max(1, counts["asked"])
        print(f"| {name} | {counts['asked']} | {counts['met']} ({share:.1f} %) | {len(problems)} |")
        recorded += problems
    if not recorded:
        return
    compiled_us, numpy_us, worst = [], [], 0.0
    for args in recorded:
        for _ in range(repeats):
            t0 = time.perf_counter_ns()
            a = project(*args)
            t1 = time.perf_counter_ns()
            b = numpy_project_step(*args)
            t2 = time.perf_counter_ns()
            compiled_us.append((t1 - t0) / 1e3)
            numpy_us.append((t2 - t1) / 1e3)
        if a.feasible and b.feasible:
            worst = max(worst, float(np.max(np.abs(a.dq - b.dq))))
        assert a.feasible == b.feasible
    print()
    print("| project_step on the binding ticks' problems | median µs | p99 µs |")
    print("|---|---|---|")
    for label, t in (("compiled (core._active_set)", compiled_us), ("NumPy (peer)", numpy_us)):
        print(f"| {label} | {np.median(t):.1f} | {np.percentile(t, 99):.1f} |")
    print(f"# {len(recorded)} problems; largest |compiled - NumPy| of a solution: {worst:.2e}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=4000)
    parser.add_argument("--repeats", type=int, default=3)
    main(**vars(parser.parse_args()))
