"""Benchmark of the controller's tick: compiled, today's NumPy reference, and the floor.

Issue 15's target: the controller's tick (inputs, step, limits, end-effector speed limiter,
status), from inputs to command, median <= 25 µs and p99 <= 60 µs, on the CRAM model with the
null space and the end-effector speed limit active. Beside it in the same run:

- the reference tick (`Controller(..., compiled=False)`: the motion written in NumPy and
  Pinocchio calls, as the controller ran it before; the oracle of the tests);
- Pinocchio's FK + Jacobian of the end effector (`Robot.kinematics`), the floor.

Both controllers track the same cycle of pose targets from the same start on simulated time
with an ideal drive (each command is the next measured state), a new state every tick, the
status detail (the measures) on every 25th tick as the 500 Hz loop asks for it at 20 Hz.
The end-effector speed limiter is on and runs every tick
(`limit_ee_speed`, a full evaluation of the step's tip displacement); the target cycle moves
the tip at up to about 0.9 of that limit, the task step's planning clamp
(`PLANNING_SPEED_FRACTION`), which the approach reaches only briefly (the script prints the
tip's peak speed and the ticks at the clamp); and the null space (joint-limit avoidance,
eqs. 21-24) is on (the default). The
cases run interleaved in blocks, so that a shared machine's load falls on all alike; each
tick's wall time is taken around `tick` alone. Prints median, p99 and max [µs] and the ratio
of each median to the floor's, and checks that the two controllers' commands agree.

BLAS and OpenMP are pinned to one thread before numpy is imported, as in the control loop.

    python bench/bench_tick.py [--ticks 20000] [--block 500]
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse
import platform
import time

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Condition, Controller, MeasuredState, TickInputs
from cram_teleop.core.inputs import parse_pose
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz

DETAIL_EVERY = 25  # the loop's status decimation at 500 Hz and a 20 Hz status
TARGET_TICKS = 400  # each target of the cycle is held this long (0.8 s at 500 Hz)
Q0 = np.array([0.65] + [0.1, -0.1] * 5 + [0.1])


class Rig:
    """A controller, an ideal drive and the target cycle; times each tick."""

    def __init__(self, robot, config, targets, compiled: bool):
        self.ctrl = Controller(robot, config, Q0, compiled=compiled)
        self.dt = config.dt
        self.targets = targets
        self.t, self.seq, self.q = 0.0, 0, Q0.copy()
        self.times_ns: list[int] = []
        self.commands: list[np.ndarray] = []
        self.ticks = self.limited = self.speed_bound = 0
        while not self._tick(False).enabled:  # the drive settles, the controller enables
            pass

    def _tick(self, timed: bool, target=None):
        self.t += self.dt
        self.seq += 1
        inputs = TickInputs(target=target, measured=MeasuredState(self.q.copy(), self.seq, self.t))
        detail = (self.ctrl.ticks + 1) % DETAIL_EVERY == 0
        t0 = time.perf_counter_ns()
        cmd, status = self.ctrl.tick(self.t, inputs, detail=detail)
        elapsed = time.perf_counter_ns() - t0
        if timed:
            self.times_ns.append(elapsed)
            self.ticks += 1
            self.commands.append(cmd.position)
            self.limited += Condition.JOINT_LIMIT in status.conditions
        if cmd.enabled:
            self.q = cmd.position.copy()
        return cmd

    def run(self, ticks: int) -> None:
        for _ in range(ticks):
            k = self.ticks
            target = None
            if k % TARGET_TICKS == 0:
                pose = self.targets[(k // TARGET_TICKS) % len(self.targets)]
                target = (pose, self.t, "bench")
            self._tick(True, target)


class Floor:
    """Pinocchio's FK + Jacobian at the configurations the compiled rig commanded."""

    def __init__(self, robot, rig: Rig):
        self.robot, self.rig = robot, rig
        self.times_ns: list[int] = []

    def run(self, ticks: int) -> None:
        qs = self.rig.commands[-ticks:]
        kinematics = self.robot.kinematics
        for q in qs:
            t0 = time.perf_counter_ns()
            kinematics(q)
            self.times_ns.append(time.perf_counter_ns() - t0)


def target_cycle(robot) -> list:
    """Tip positions about the start's, its orientation kept: 150 mm out along x, back, 100 mm
    along y and z, back: far enough that the approach nears the planning clamp on the way."""
    T0 = robot.fk(Q0)
    p0, wxyz = T0[:3, 3], matrix_to_wxyz(T0[:3, :3])
    offsets = [(0.15, 0, 0), (0, 0, 0), (0, 0.1, 0.05), (0, -0.05, -0.1), (0, 0, 0)]
    return [parse_pose(p0 + np.asarray(d), wxyz) for d in offsets]


def main(ticks: int = 20000, block: int = 500) -> None:
    robot = load_robot()
    config = ControllerConfig.from_robot(robot)
    targets = target_cycle(robot)
    compiled = Rig(robot, config, targets, compiled=True)
    reference = Rig(robot, config, targets, compiled=False)
    cases = {
        "compiled tick (the controller's)": compiled,
        "reference tick (NumPy + Pinocchio, as before)": reference,
        "floor: Pinocchio FK + Jacobian": Floor(robot, compiled),
    }
    order = list(cases)
    done = 0
    while done < ticks:
        n = min(block, ticks - done)
        for name in order[:2]:  # the floor needs the compiled rig's commands of this block
            cases[name].run(n)
        cases[order[2]].run(n)
        order[:2] = order[1::-1]
        done += n
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}"
    )
    print(
        f"# {ticks} ticks per case at {1 / config.dt:.0f} Hz simulated, interleaved in blocks "
        f"of {block}; {len(targets)} targets, each held {TARGET_TICKS} ticks; null space "
        f"{config.ik.null_space.value}, EE speed limit {config.ee_speed_max} m/s"
    )
    print("| case | median µs | p99 µs | max µs | median / floor |")
    print("|---|---|---|---|---|")
    floor = float(np.median(np.asarray(cases[order[2]].times_ns)))
    for name, case in cases.items():
        t = np.asarray(case.times_ns) / 1e3
        med = float(np.median(t))
        print(
            f"| {name} | {med:.1f} | {np.percentile(t, 99):.1f} | {t.max():.1f} "
            f"| {med * 1e3 / floor:.1f} |"
        )
    a, b = np.asarray(compiled.commands), np.asarray(reference.commands)
    print(f"# largest |compiled - reference| command over the run: {np.abs(a - b).max():.1e}")
    tip = np.array([robot.fk(q)[:3, 3] for q in compiled.commands])
    tip_speed = np.linalg.norm(np.diff(tip, axis=0), axis=1) / config.dt
    clamp = config.tick_params().max_linear_step / config.dt
    print(
        f"# tip speed (compiled): max {tip_speed.max():.4f} m/s, EE limit "
        f"{config.ee_speed_max} m/s; ticks at >= 99 % of the planning clamp ({clamp:.4f} m/s): "
        f"{int((tip_speed >= 0.99 * clamp).sum())} of {compiled.ticks}"
    )
    target = "met" if (floor and np.median(compiled.times_ns) <= 25e3) else "not met"
    print(f"# issue 15's median target (<= 25 µs, absolute): {target} in this run")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=20000)
    parser.add_argument("--block", type=int, default=500)
    main(**vars(parser.parse_args()))
