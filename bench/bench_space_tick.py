"""Benchmark of the controller tick in an environment: no environment, the wing bay, a wall.

Runs `Controller.tick` in this process on simulated time (an ideal drive: each command is
the next measured state), tracking the same cycle of pose targets from the same start, in
three scenarios side by side:

- (a) no environment;
- (b) the sample wing bay, the arm inside it far from its walls (every obstacle beyond the
  influence distance d_i over the whole cycle; CRAM's own rail and link 3 stay within d_i,
  so the damper's rows are built every tick, and met);
- (c) the bay with a wall added: a box across the tip's axis, its face `--wall-mm` (30 mm)
  in front of the tip sphere at the start, inside d_i; the cycle's first target lies behind
  it, so the damper binds.

The scenarios run interleaved in blocks of ticks (a, b, c, then b, c, a, ...), so that the
load of a shared machine falls on all three alike. Each tick is timed around `tick` alone,
by two clocks: wall time (`time.perf_counter_ns`) and this thread's CPU time
(`time.thread_time_ns`, CLOCK_THREAD_CPUTIME_ID), which leaves out what is not the tick's
own work: the time the thread waits while other processes run on the shared cores, and the
hypervisor's pauses of the virtual machine (its ~100 ms stalls, which dominate wall-clock
p99s here). The status detail (the measures) is asked on every 25th tick as the 500 Hz
loop asks for it at a 20 Hz status. Prints, per clock, per scenario the median, p99 and max
[µs], the differences of the median and p99 from (a) against issue 14's targets (median <=
+100 µs, p99 <= +250 µs) and as a share of (a)'s own median and p99 in the same run (the
machine's speed changes between sessions; the share does not follow it), the share of ticks on which the damper bound (NEAR_COLLISION: the step
changed) and on which the guard held, and a digest of every command (position and velocity
bytes): (b)'s must equal (a)'s (the paper's step, bit for bit, where no row binds), and a
change that keeps the commands keeps all three digests.

BLAS and OpenMP are pinned to one thread before numpy is imported, as in the control loop.

    python bench/bench_space_tick.py [--ticks 20000] [--block 250] [--wall-mm 30]
                                     [--profile b|c] [--capsule-peer]

`--capsule-peer` adds (c'), scenario (c) with the broad phase bounding the cylinders by
their capsules only (as before their own support bound), interleaved with the others.
`--profile b` (or c) also runs cProfile around that scenario's ticks alone (not the setup,
not the analysis after the run) and prints its functions by their own time, then by their
cumulative time (cProfile's overhead inflates every figure of that scenario: read the shares).
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse
import cProfile
import hashlib
import platform
import pstats
import time

import numpy as np
import pinocchio as pin

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Condition, Controller, MeasuredState, TickInputs
from cram_teleop.core import collision
from cram_teleop.core.inputs import parse_pose
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz

START_Q = np.array(
    [
        0.6886,
        0.0411,
        0.028,
        0.1263,
        -0.0227,
        -0.4112,
        -0.0595,
        -0.2495,
        0.2714,
        0.2901,
        0.2664,
        0.5184,
    ]
)
"""Inside the bay through its port, the tip 0.15 m under the ceiling: every obstacle about
79 mm away (link 9 and the port's edge), found offline by a local search that maximises the
least obstacle distance; the bench prints the least one its run saw."""
TIP_RADIUS_M = 0.02  # the tip's collision sphere (robot_description/cram/collision.toml)
DETAIL_EVERY = 25  # the loop's status decimation at 500 Hz and a 20 Hz status
TARGET_TICKS = 400  # each target of the cycle is held this long (0.8 s at 500 Hz)
LEAST_EVERY = 10  # the least obstacle distance is measured, after the run, every 10th command
MEDIAN_TARGET_US, P99_TARGET_US = 100.0, 250.0  # issue 14, over the tick without environment


class Rig:
    """A controller, an ideal drive, and the cycle of targets; times each tick."""

    def __init__(self, robot, config, q0, checker, targets):
        self.ctrl = Controller(robot, config, q0, checker=checker)
        self.dt = config.dt
        self.targets = targets
        self.t, self.seq, self.q = 0.0, 0, np.array(q0, dtype=float)
        self.times_ns: list[int] = []  # wall time of each timed tick
        self.cpu_ns: list[int] = []  # this thread's CPU time of each timed tick
        self.limited = self.held = self.ticks = 0
        self.digest = hashlib.sha256()
        self.sampled_q: list[np.ndarray] = []  # every LEAST_EVERY-th command, untimed
        self.profiler: cProfile.Profile | None = None  # set after the start: its ticks only
        while not self._tick(False).enabled:  # the drive settles, the controller enables
            pass

    def _tick(self, timed: bool, target=None):
        self.t += self.dt
        self.seq += 1
        inputs = TickInputs(target=target, measured=MeasuredState(self.q.copy(), self.seq, self.t))
        detail = (self.ctrl.ticks + 1) % DETAIL_EVERY == 0
        if timed and self.profiler is not None:
            self.profiler.enable()
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        cmd, status = self.ctrl.tick(self.t, inputs, detail=detail)
        elapsed = time.perf_counter_ns() - t0
        cpu = time.thread_time_ns() - c0
        if timed and self.profiler is not None:
            self.profiler.disable()
        if timed:
            self.times_ns.append(elapsed)
            self.cpu_ns.append(cpu)
            self.ticks += 1
            self.limited += Condition.NEAR_COLLISION in status.conditions
            self.held += Condition.COLLISION_STOP in status.conditions
            self.digest.update(cmd.position.tobytes())
            self.digest.update(cmd.velocity.tobytes())
            if self.ticks % LEAST_EVERY == 0:
                self.sampled_q.append(cmd.position.copy())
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


def wall_environment(bay_urdf: str, T_base_tip: np.ndarray, gap_m: float) -> str:
    """The bay's URDF with a 200 x 200 x 20 mm box across the tip's axis (its z), the face
    `gap_m` in front of the tip sphere."""
    axis = T_base_tip[:3, 2]
    centre = T_base_tip[:3, 3] + (TIP_RADIUS_M + gap_m + 0.01) * axis
    xyz = " ".join(f"{v:.9f}" for v in centre)
    rpy = " ".join(f"{v:.9f}" for v in pin.rpy.matrixToRpy(T_base_tip[:3, :3]))
    wall = (
        '  <link name="bench_wall"><collision><geometry><box size="0.2 0.2 0.02"/></geometry>'
        "</collision></link>\n"
        '  <joint name="bench_wall_joint" type="fixed"><parent link="wing_bay_base"/>'
        f'<child link="bench_wall"/><origin xyz="{xyz}" rpy="{rpy}"/></joint>\n'
    )
    head, tail = bay_urdf.rsplit("</robot>", 1)
    return head + wall + "</robot>" + tail


def target_cycle(T_base_tip: np.ndarray) -> list:
    """Tip positions about the start, its orientation kept: 40 mm along the tip's axis (behind
    the wall of (c)), back, 20 mm across it one way and the other, back."""
    R = T_base_tip[:3, :3]
    p0 = T_base_tip[:3, 3]
    wxyz = matrix_to_wxyz(R)
    offsets = [0.04 * R[:, 2], 0.0 * R[:, 2], 0.02 * R[:, 0], -0.02 * R[:, 1], 0.0 * R[:, 2]]
    return [parse_pose(p0 + d, wxyz) for d in offsets]


def capsules_only(checker: collision.CollisionChecker) -> collision.CollisionChecker:
    """The checker with its cylinders bounded by their capsules alone in the broad phase
    (as before the cylinders' own support bound): the peer of `--capsule-peer`."""
    args = list(checker._kernel_args)
    flags = np.zeros_like(args[-2])  # `seg_cylinder`, before the margin
    flags.setflags(write=False)
    args[-2] = flags
    checker._kernel_args = tuple(args)
    return checker


def main(
    ticks: int = 20000,
    block: int = 250,
    wall_mm: float = 30.0,
    profile: str | None = None,
    capsule_peer: bool = False,
) -> None:
    robot = load_robot()
    config = ControllerConfig.from_robot(robot)
    bay_path = collision.default_environments_dir() / "wing_bay.urdf"
    bay = collision.load_environment(bay_path, allow_meshes=False)
    T_tip = robot.fk(START_Q)
    walled = collision.parse_environment(
        wall_environment(bay_path.read_text(), T_tip, wall_mm * 1e-3)
    )
    targets = target_cycle(T_tip)
    rigs = {
        "(a) no environment": Rig(robot, config, START_Q, None, targets),
        "(b) wing bay, far from its walls": Rig(
            robot, config, START_Q, collision.CollisionChecker(robot, bay), targets
        ),
        f"(c) wing bay + a wall {wall_mm:g} mm in front of the tip": Rig(
            robot, config, START_Q, collision.CollisionChecker(robot, walled), targets
        ),
    }
    if capsule_peer:
        rigs["(c') as (c), cylinders bounded by their capsules only"] = Rig(
            robot,
            config,
            START_Q,
            capsules_only(collision.CollisionChecker(robot, walled)),
            targets,
        )
    order = list(rigs)
    profiled = None
    if profile is not None:
        profiled = next(r for n, r in rigs.items() if n.startswith(f"({profile})"))
        profiled.profiler = cProfile.Profile()
    done = 0
    while done < ticks:
        n = min(block, ticks - done)
        for name in order:
            rig = rigs[name]
            rig.run(n)
        order = order[1:] + order[:1]
        done += n

    d_i = config.influence_distance_m
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, load average {os.getloadavg()[0]:.1f}"
    )
    print(
        f"# {ticks} ticks per scenario at {1 / config.dt:.0f} Hz simulated, interleaved in "
        f"blocks of {block}; {len(targets)} targets, each held {TARGET_TICKS} ticks; "
        f"d_i = {d_i * 1e3:.0f} mm, d_s = {config.security_distance_m * 1e3:.0f} mm"
    )
    for clock, attr in (("wall time", "times_ns"), ("thread CPU time", "cpu_ns")):
        print(f"# {clock} of each tick [µs]; Δ: over (a) in this run, also as a share of (a)'s")
        print(
            "| scenario | median µs | p99 µs | max µs | Δ median µs | Δ p99 µs | "
            "Δ median / (a) | Δ p99 / (a) | damper bound | held |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|")
        ref = None
        for name, rig in rigs.items():
            t = np.asarray(getattr(rig, attr)) / 1e3
            med, p99 = float(np.median(t)), float(np.percentile(t, 99))
            if ref is None:
                ref = (med, p99)
                delta = "| — | — | — | —"
            else:
                dm, dp = med - ref[0], p99 - ref[1]
                ok_m = "met" if dm <= MEDIAN_TARGET_US else "missed"
                ok_p = "met" if dp <= P99_TARGET_US else "missed"
                delta = (
                    f"| {dm:+.1f} ({ok_m}) | {dp:+.1f} ({ok_p}) | "
                    f"{100 * dm / ref[0]:+.0f} % | {100 * dp / ref[1]:+.0f} %"
                )
            print(
                f"| {name} | {med:.1f} | {p99:.1f} | {t.max():.1f} {delta} | "
                f"{100 * rig.limited / rig.ticks:.1f} % | {100 * rig.held / rig.ticks:.1f} % |"
            )
    # the least obstacle distance of each scenario's commands: (a)'s and (b)'s in the bay,
    # (c)'s with its wall
    probes = [collision.CollisionChecker(robot, e) for e in (bay, bay, walled, walled)]
    obstacle_names = {o.name for o in walled.obstacles}
    for (name, rig), probe in zip(rigs.items(), probes[: len(rigs)], strict=True):
        near = min(
            (d for q in rig.sampled_q for d in probe.distances(q) if d.other in obstacle_names),
            key=lambda d: d.distance_m,
        )
        print(
            f"# {name}: command digest {rig.digest.hexdigest()[:16]}; least obstacle distance "
            f"(every {LEAST_EVERY}th command) {near.distance_m * 1e3:.1f} mm "
            f"({near.link}, {near.other})"
        )
    a, b = list(rigs.values())[:2]
    same = a.digest.digest() == b.digest.digest()
    print(f"# (b)'s commands identical to (a)'s, bit for bit: {'yes' if same else 'NO'}")
    if profiled is not None:
        print(f"# cProfile of ({profile})'s {profiled.ticks} timed ticks")
        stats = pstats.Stats(profiled.profiler)
        stats.sort_stats("tottime").print_stats(25)
        stats.sort_stats("cumulative").print_stats(25)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=20000)
    parser.add_argument("--block", type=int, default=250)
    parser.add_argument("--wall-mm", type=float, default=30.0)
    parser.add_argument("--profile", choices=("b", "c"), default=None)
    parser.add_argument(
        "--capsule-peer",
        action="store_true",
        help="also run (c) with its cylinders bounded by their capsules only (the peer)",
    )
    main(**vars(parser.parse_args()))
