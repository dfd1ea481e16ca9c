"""Where the loop thread's CPU goes at rest: `ControlLoop.step_once` split into its parts.

Issue 15: the controller process at 500 Hz, idle, at most 15 % of one core. This runs the
real controller and loop in this process on simulated time (no Zenoh: the command goes to a
sink), the arm enabled and holding still, each command fed back as the next measured state,
and takes the CPU time (`time.thread_time_ns`) of each call of `step_once` and, wrapped
around the controller's methods, of `Controller.tick`, its motion (`_move`) and its status
(`_status`, called by `_move`), and of `ControlLoop.submit_measured` (the state callback's share). The
wrappers' own cost (two timer calls each) is in the outer figures. Prints median, mean and
p99 [µs] and the share of one core each would take at 500 Hz (mean x 500 / s).

`--stopped` holds the arm with the stop latched instead (the held path, as after a drive
loss: the kinematics at the drive's position, no motion).

    PYTHONPATH=server python bench/bench_rest_split.py [--ticks 5000] [--stopped]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_recorder import HOME, _Sink
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller
from cram_teleop.control.loop import ControlLoop
from cram_teleop.core.robot import load_robot


def _timed(obj, name: str, out: list[int]) -> None:
    """Replace `obj.name` by a wrapper that appends each call's CPU time [ns] to `out`."""
    f = getattr(obj, name)
    clock = time.thread_time_ns

    def wrapper(*args, **kwargs):
        t0 = clock()
        result = f(*args, **kwargs)
        out.append(clock() - t0)
        return result

    setattr(obj, name, wrapper)


def main(ticks: int, stopped: bool = False) -> None:
    robot = load_robot()
    config = ControllerConfig.from_robot(robot)
    ctrl = Controller(robot, config, HOME, stopped=stopped)
    clock = {"t": 0.0}
    loop = ControlLoop(ctrl, _Sink(), clock=lambda: clock["t"])
    loop.submit_measured(HOME, 0)
    k, cmd = 0, None
    for k in range(1, 1001):  # enable and settle
        clock["t"] = k * config.dt
        cmd, _ = loop.step_once()
        loop.submit_measured(cmd.position, k)
    if cmd.enabled == stopped:
        raise SystemExit("the controller did not enable" if not stopped else "not stopped")
    motion = "_hold" if stopped else "_move"
    parts: dict[str, list[int]] = {n: [] for n in ("step_once", "tick", motion, "_status")}
    for name in ("tick", motion, "_status"):
        _timed(ctrl, name, parts[name])
    parts["submit_measured"] = []
    now = time.thread_time_ns
    for j in range(k + 1, k + 1 + ticks):
        clock["t"] = j * config.dt
        t0 = now()
        cmd, _ = loop.step_once()
        t1 = now()
        loop.submit_measured(cmd.position, j)
        t2 = now()
        parts["step_once"].append(t1 - t0)
        parts["submit_measured"].append(t2 - t1)
    print(
        f"# {os.cpu_count()} CPUs, load average at the start {os.getloadavg()[0]:.1f}; "
        f"{ticks} ticks at rest, {'stopped' if stopped else 'enabled'}; CPU per call [µs]"
    )
    print(f"{'part':36} {'median':>7} {'mean':>7} {'p99':>7} {'% core at 500 Hz':>17}")
    rate = config.rate_hz
    for name, label in (
        ("step_once", "ControlLoop.step_once"),
        ("tick", "  Controller.tick"),
        (motion, f"    its motion and status ({motion})"),
        ("_status", "      of which the status (_status)"),
        ("submit_measured", "ControlLoop.submit_measured"),
    ):
        v = np.asarray(parts[name], dtype=float) / 1e3
        print(
            f"{label:36} {np.median(v):7.1f} {v.mean():7.1f} {np.percentile(v, 99):7.1f} "
            f"{v.mean() * rate / 1e4:16.1f}%"
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=5000)
    parser.add_argument("--stopped", action="store_true", help="the stop latched: held")
    a = parser.parse_args()
    main(a.ticks, a.stopped)
