"""The wait between two ticks of `FixedRate`: on the stop event or in `time.sleep`, CPU per tick.

Issue 15: the controller at rest spends most of its samples waiting for the next tick. This
runs `FixedRate` at `--rate` Hz with an empty tick in this process for `--seconds`, the two
waits alternating `--repeats` times in the same run: `event` (`threading.Event.wait` with a
timeout: a condition, a lock, a timed wait) and `sleep` (`time.sleep`, one `clock_nanosleep`,
then a check of the stop flag). Same clock (`time.monotonic`) in both. It reports the CPU
time of the loop thread per tick (`time.thread_time`), the ticks run and late, and the
period error (|gap between two tick starts - period|: median, p99, max).

    python bench/bench_rate_wait.py [--rate 500] [--seconds 5] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import threading
import time

import numpy as np

from cram_teleop.control.rate import FixedRate


def run_once(wait: str, rate_hz: float, seconds: float) -> dict[str, float]:
    sleep = time.sleep if wait == "sleep" else None
    rate = FixedRate(1.0 / rate_hz, clock=time.monotonic, sleep=sleep)
    stop = threading.Event()
    starts: list[float] = []
    n = round(seconds * rate_hz)
    cpu: list[float] = []

    def tick(now_s: float) -> None:
        starts.append(now_s)
        if len(starts) == 1 or len(starts) == n:
            cpu.append(time.thread_time())
        if len(starts) == n:
            stop.set()

    rate.run(tick, stop)
    err = np.abs(np.diff(starts) - 1.0 / rate_hz)
    return {
        "cpu_us": 1e6 * (cpu[1] - cpu[0]) / (n - 1),
        "late": rate.late,
        "median_ms": 1e3 * float(np.median(err)),
        "p99_ms": 1e3 * float(np.percentile(err, 99)),
        "max_ms": 1e3 * float(np.max(err)),
    }


def main(rate_hz: float, seconds: float, repeats: int) -> int:
    print(f"{os.cpu_count()} CPUs, load average at the start {os.getloadavg()[0]:.1f}")
    print(f"FixedRate at {rate_hz:g} Hz, empty tick, {seconds:g} s a run, waits alternating")
    print(
        f"{'wait':6s} {'CPU/tick [µs]':>14s} {'late':>5s} {'err median':>11s} {'p99':>7s} {'max':>7s}"
    )
    rows: dict[str, list[dict[str, float]]] = {"event": [], "sleep": []}
    for _ in range(repeats):
        for wait in rows:
            r = run_once(wait, rate_hz, seconds)
            rows[wait].append(r)
            print(
                f"{wait:6s} {r['cpu_us']:14.1f} {r['late']:5.0f} {r['median_ms']:9.3f}ms "
                f"{r['p99_ms']:5.3f}ms {r['max_ms']:5.2f}ms"
            )
    ev = np.median([r["cpu_us"] for r in rows["event"]])
    sl = np.median([r["cpu_us"] for r in rows["sleep"]])
    print(f"median CPU/tick: event {ev:.1f} µs, sleep {sl:.1f} µs, ratio {ev / sl:.2f}")
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=500.0, help="tick rate [Hz] (500)")
    parser.add_argument("--seconds", type=float, default=5.0, help="a run [s] (5)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each wait (3)")
    a = parser.parse_args()
    raise SystemExit(main(a.rate, a.seconds, a.repeats))
