"""Where scenario (c)'s ticks of `bench_space_tick.py` spend their time: by kind, and by call.

Runs scenario (c) of `bench_space_tick.py` alone (the wing bay and a wall 30 mm in front of
the tip, the same start, targets and ideal drive) and times every tick by this thread's CPU
time (`time.thread_time_ns`). Each tick is classified by what the space guard ran:

- no coal: every decision from the broad phase's bounds (no exact distance);
- coal for the reach test only: some exact distances, no rows, no exact clearance;
- exact clearance: the guard's certificate failed, the exact clearance decided;
- rows, met or shortened: the damper's rows built (gradients), the step kept or scaled;
- rows, projected: the rows built and the step projected (`project_step`) and speed-checked.

Prints per kind the share of ticks, the median, p90 and p99 [µs], the exact distances per
tick, and how many of the ticks above the run's p99 are of that kind. Then, over the
projected ticks, the mean thread CPU time per tick of each guard and checker call (each
call wrapped by a timer: the wrappers add about a microsecond a call; nested calls are
counted in their callers too).

    python bench/bench_space_binding.py [--ticks 4000]
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse
import collections
import time

import numpy as np
import pinocchio as pin

from bench_space_tick import START_Q, Rig, target_cycle, wall_environment
from cram_teleop.control import space
from cram_teleop.control.config import ControllerConfig
from cram_teleop.core import collision
from cram_teleop.core.robot import load_robot

CALLS = {
    collision.CollisionChecker: (
        "reach_met",
        "near_rows",
        "_gradients",
        "_near",
        "least_bound",
        "clearance",
    ),
    space.SpaceGuard: ("step", "_project", "_within_speed"),
}
MODULE_CALLS = ("project_step", "damper_rows", "satisfied")  # as `control.space` calls them


def instrument(spent: collections.Counter, calls: collections.Counter) -> None:
    """Wrap the calls above with thread CPU timers into `spent` [ns] and counts `calls`."""

    def wrap(owner, name: str, tag: str) -> None:
        f = getattr(owner, name)

        def timed(*args, **kwargs):
            t0 = time.thread_time_ns()
            try:
                return f(*args, **kwargs)
            finally:
                spent[tag] += time.thread_time_ns() - t0
                calls[tag] += 1

        setattr(owner, name, timed)

    for owner, names in CALLS.items():
        for name in names:
            wrap(owner, name, f"{owner.__name__}.{name}")
    for name in MODULE_CALLS:
        wrap(space, name, name)
    wrap(pin, "computeDistance", "coal distance (pin.computeDistance)")  # read at each call


def kind_of(calls: collections.Counter) -> str:
    if calls["SpaceGuard._within_speed"] or calls["project_step"]:
        return "rows, projected"
    if calls["CollisionChecker.near_rows"]:
        return "rows, met or shortened"
    if calls["CollisionChecker.clearance"]:
        return "exact clearance"
    if calls["coal distance (pin.computeDistance)"]:
        return "coal for the reach test only"
    return "no coal"


def main(ticks: int = 4000) -> None:
    robot = load_robot()
    config = ControllerConfig.from_robot(robot)
    bay_path = collision.default_environments_dir() / "wing_bay.urdf"
    T_tip = robot.fk(START_Q)
    walled = collision.parse_environment(wall_environment(bay_path.read_text(), T_tip, 0.03))
    rig = Rig(
        robot, config, START_Q, collision.CollisionChecker(robot, walled), target_cycle(T_tip)
    )
    spent, calls = collections.Counter(), collections.Counter()
    instrument(spent, calls)
    kinds: dict[str, list[tuple[float, int]]] = collections.defaultdict(list)
    per_call, per_count, n_projected = collections.Counter(), collections.Counter(), 0
    for _ in range(ticks):
        spent.clear()
        calls.clear()
        rig.run(1)
        kind = kind_of(calls)
        kinds[kind].append((rig.cpu_ns[-1] / 1e3, calls["coal distance (pin.computeDistance)"]))
        if kind == "rows, projected":
            n_projected += 1
            per_call.update(spent)
            per_count.update(calls)
    t = np.asarray(rig.cpu_ns) / 1e3
    p99 = float(np.percentile(t, 99))
    print(
        f"# {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; scenario (c), "
        f"{ticks} ticks, thread CPU time [µs]; all ticks: median {np.median(t):.1f}, p99 {p99:.1f}"
    )
    print("| kind | ticks | median | p90 | p99 | exact distances a tick | ticks above p99 |")
    print("|---|---|---|---|---|---|---|")
    for kind, v in sorted(kinds.items(), key=lambda kv: np.median([x[0] for x in kv[1]])):
        k = np.array([x[0] for x in v])
        coal = float(np.mean([x[1] for x in v]))
        print(
            f"| {kind} | {100 * len(v) / ticks:.1f} % | {np.median(k):.1f} | "
            f"{np.percentile(k, 90):.1f} | {np.percentile(k, 99):.1f} | {coal:.1f} | "
            f"{int((k > p99).sum())} |"
        )
    if n_projected:
        print(f"# the {n_projected} projected ticks: thread CPU time per tick of each call [µs]")
        print("| call | µs a tick | calls a tick |")
        print("|---|---|---|")
        for tag, ns in per_call.most_common():
            print(f"| {tag} | {ns / n_projected / 1e3:.1f} | {per_count[tag] / n_projected:.2f} |")
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=4000)
    main(**vars(parser.parse_args()))
