"""CPU of one drive state's way into the controller: decode, source, drive guard, mailbox.

Issue 15: at 500 Hz the state subscriber's callback runs 500 times a second in the
controller process (`JointBus.on_state` -> `ControlLoop.submit_measured`). This times its
Python parts one call at a time, in CPU time (`time.thread_time_ns` around each call: what a
core pays, without the time the process waits for one; every figure includes the timer's
own cost, printed first), on real payloads: `wire.decode_state` of a
12-joint state, `bus.sample_source` of a Zenoh sample received from a publisher that
attaches its id (two peer sessions on loopback in this process), `DriveStateGuard.check`
and `ControlLoop.submit_measured` (the guard, the clock, the mailbox) of states in
sequence, and the two together as the callback runs them (decode, source, submit).

It imports `cram_teleop` from the path it is given, so the same script times another tree:

    PYTHONPATH=server python bench/bench_state_path.py [--n 20000]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from cram_teleop.adapters import wire
from cram_teleop.adapters.bus import JointBus, open_session, sample_source
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller
from cram_teleop.control.drive_guard import DriveStateGuard
from cram_teleop.control.loop import ControlLoop
from cram_teleop.core.robot import load_robot
from cram_teleop.testing import free_port

HOME = np.array([0.65, 0.51, -0.54, -0.3, 0.67, -0.84, 0.74, -0.89, 0.01, -0.54, -0.3, 0.34])


class _Sink:
    def publish_command(self, position, velocity, flags) -> None:
        pass


def timed(f, n: int) -> np.ndarray:
    """Per-call CPU time [µs] of `f(k)` for k = 1..n."""
    now = time.thread_time_ns
    out = np.empty(n)
    for k in range(n):
        t0 = now()
        f(k + 1)
        out[k] = now() - t0
    return out / 1e3


def real_samples(n: int, count: int = 200) -> list:
    """`count` Zenoh samples of 12-joint states from a `JointBus` publisher (with its id)."""
    port = free_port()
    listen = [f"tcp/127.0.0.1:{port}"]
    got: list = []
    with (
        open_session("peer", listen, None) as a,
        open_session("peer", None, listen) as b,
    ):
        drive = JointBus(a, "bench", n)
        key = drive.keys.state
        sub = b.declare_subscriber(key, got.append)
        deadline = time.monotonic() + 10.0
        while len(got) < count and time.monotonic() < deadline:
            drive.publish_state(HOME, np.zeros(n), 1, 0)
            time.sleep(0.002)
        sub.undeclare()
    if len(got) < count:
        raise SystemExit(f"only {len(got)} of {count} samples arrived in 10 s")
    return got[:count]


def main(n_calls: int) -> None:
    robot = load_robot()
    n = robot.n
    print(
        f"# {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"load average at the start {os.getloadavg()[0]:.1f}"
    )
    print(f"# {n_calls} calls each, {n} joints; times in µs per call (timer included)")
    payloads = [
        wire.encode_state(k, 1, time.time_ns(), HOME, np.zeros(n), k) for k in range(n_calls + 1)
    ]
    samples = real_samples(n)
    bytes_of = [s.payload.to_bytes() for s in samples]
    states = [wire.decode_state(p, n) for p in payloads]
    source = sample_source(samples[0])
    lo, hi = robot.limits.q_min, robot.limits.q_max
    revolute = robot.is_revolute
    guard = DriveStateGuard(lo, hi, revolute)
    config = ControllerConfig.from_robot(robot)
    clock = {"t": 0.0}
    loop = ControlLoop(Controller(robot, config, HOME), _Sink(), clock=lambda: clock["t"])

    def submit(k: int) -> None:
        clock["t"] = k * 0.002
        s = states[k]
        loop.submit_measured(s.position, s.seq, s.flags, velocity=s.velocity, source=source)

    def callback(k: int) -> None:  # what bus._subscribe's handler and on_state do
        clock["t"] = k * 0.002
        s = wire.decode_state(payloads[k], n)
        src = sample_source(samples[k % len(samples)])
        loop.submit_measured(s.position, s.seq, s.flags, velocity=s.velocity, source=src)

    rows = [
        ("timer alone", lambda k: None),
        ("wire.decode_state", lambda k: wire.decode_state(payloads[k], n)),
        ("sample.payload.to_bytes()", lambda k: samples[k % len(samples)].payload.to_bytes()),
        ("bus.sample_source", lambda k: sample_source(samples[k % len(samples)])),
        (
            "DriveStateGuard.check",
            lambda k: guard.check(
                states[k].position, states[k].velocity, states[k].seq, source, k * 0.002, 0.1
            ),
        ),
        ("ControlLoop.submit_measured", submit),
        ("callback: decode + source + submit", callback),
    ]
    assert all(wire.decode_state(b, n).seq > 0 for b in bytes_of)
    print(f"{'part':38} {'median':>8} {'p99':>8}")
    for name, f in rows:
        if "submit" in name or "callback" in name:  # a fresh stream each time (seq from 1)
            loop = ControlLoop(Controller(robot, config, HOME), _Sink(), clock=lambda: clock["t"])
        guard = DriveStateGuard(lo, hi, revolute)
        t = timed(f, n_calls)
        print(f"{name:38} {np.median(t):8.2f} {np.percentile(t, 99):8.2f}")
    assert loop.drive_guard.counts() == {k: 0 for k in loop.drive_guard.counts()}, "rejected"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20000)
    main(parser.parse_args().n)
