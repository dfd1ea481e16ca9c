"""Benchmark of two fixed rates: the drive simulator's states and the API's state stream.

The tests check these rates as behaviour (one state per tick, none lost, the median interval
of the stamps); how steadily they are kept on this machine is measured here:

- drive: `python -m cram_teleop.app.drive_sim` as a subprocess (500 Hz), joined by this
  process's Zenoh session on 127.0.0.1; intervals between consecutive states from the drive's
  own stamps (`stamp_ns`, taken when it publishes), and the sequence gaps (states lost);
- stream: `cram-teleop serve --headless --with-drive-sim` (`cram_teleop.testing.CramServer`)
  and its WebSocket `/stream` at `--stream-hz`; intervals between consecutive states from the
  controller clock they carry (`time`, of the newest status: at most 10 ms old) and from this
  process's receive times.

Prints the median, p99 and max interval in ms, and the achieved rate (states / time span).
The scene's frame rate under browser load is reported by `bench/bench_scene_load.py`.
Every process is bounded in time and stopped at the end.

    python bench/bench_rates.py [--seconds 10] [--stream-hz 20]
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import subprocess
import sys
import threading
import time

import numpy as np

N = 12


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def row(name: str, intervals_s: np.ndarray, span_s: float, count: int, extra: str = "") -> str:
    ms = intervals_s * 1e3
    rate = (count - 1) / span_s if span_s > 0 else float("nan")
    return (
        f"{name:<26} {np.median(ms):>8.3f} {np.percentile(ms, 99):>8.3f} {ms.max():>8.3f}"
        f" {rate:>9.2f}  {extra}"
    )


HEADER = f"{'interval':<26} {'p50[ms]':>8} {'p99[ms]':>8} {'max[ms]':>8} {'rate[Hz]':>9}"


def bench_drive(seconds: float) -> list[str]:
    """States of a drive-sim subprocess for `seconds`, by their stamps."""
    from cram_teleop.adapters.bus import JointBus, open_session

    endpoint = free_endpoint()
    lock = threading.Lock()
    states: list[tuple[int, int]] = []

    def on_state(state) -> None:
        with lock:
            states.append((state.seq, state.stamp_ns))

    env = {k: v for k, v in os.environ.items() if not k.startswith("CRAM_")}
    with open_session("peer", [endpoint], []) as session, JointBus(session, "rates", N) as bus:
        bus.on_state(on_state)
        drive = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cram_teleop.app.drive_sim",
                "--robot-id",
                "rates",
                "--zenoh-connect",
                endpoint,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
        try:
            deadline = time.monotonic() + 30.0
            while not states and time.monotonic() < deadline:
                time.sleep(0.05)
            if not states:
                raise SystemExit("the drive simulator published no state within 30 s")
            time.sleep(1.0)  # settle
            with lock:
                start = len(states)
            time.sleep(seconds)
            with lock:
                window = states[start:]
        finally:
            drive.terminate()
            try:
                drive.wait(5)
            except subprocess.TimeoutExpired:
                drive.kill()
                drive.wait(5)
    seqs = np.array([s for s, _ in window])
    stamps = np.array([t for _, t in window], dtype=float) * 1e-9
    lost = int(np.sum(np.diff(seqs) - 1))
    return [
        row(
            "drive states (stamps)",
            np.diff(stamps),
            stamps[-1] - stamps[0],
            len(window),
            f"{len(window)} states, {lost} lost",
        )
    ]


def bench_stream(seconds: float, rate_hz: float) -> list[str]:
    """States of the API stream at `rate_hz` for `seconds`."""
    from cram_teleop.testing import CramServer

    times: list[float] = []
    received: list[float] = []
    with CramServer() as server, server.client.open_stream(rate=rate_hz) as stream:
        for _ in range(int(rate_hz)):  # settle for about a second
            stream.next_state()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            state = stream.next_state()
            received.append(time.monotonic())
            times.append(state["time"])
    t = np.array(times)
    r = np.array(received)
    count = len(t)
    return [
        row("stream (controller clock)", np.diff(t), t[-1] - t[0], count, f"{count} states"),
        row("stream (received)", np.diff(r), r[-1] - r[0], count, f"at {rate_hz:g} Hz asked"),
    ]


def main(seconds: float = 10.0, stream_hz: float = 20.0) -> None:
    """Run both measurements and print one table."""
    print(
        f"python {platform.python_version()}, {os.cpu_count()} CPUs, load average "
        + " ".join(f"{v:.2f}" for v in os.getloadavg())
        + f"; {seconds:g} s per measurement"
    )
    lines = bench_drive(seconds) + bench_stream(seconds, stream_hz)
    print(HEADER)
    for line in lines:
        print(line)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each window [s]")
    parser.add_argument("--stream-hz", type=float, default=20.0, help="stream rate asked [Hz]")
    args = parser.parse_args()
    main(args.seconds, args.stream_hz)
