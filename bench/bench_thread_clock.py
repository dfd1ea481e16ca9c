"""The thread CPU clock as a measure of a tick's own cost: its resolution, and what it leaves out.

`bench_space_tick.py` times each tick by this thread's CPU time (`time.thread_time_ns`,
CLOCK_THREAD_CPUTIME_ID) beside wall time. This script checks, on the machine at hand, the
two things that use rests on:

1. **Resolution.** The clock's declared resolution (`clock_getres`), and measured: the cost of
   one reading (the median difference of two consecutive readings: what a timed interval
   gains from the clock itself, the same in every scenario, so it cancels in differences)
   and its granularity (the least gap between two distinct such differences).
2. **What it leaves out.** One thread reads both clocks in a tight loop for `--seconds`;
   every gap of more than 2 ms of wall time between consecutive readings is a time the
   thread did not run (another process on the core, or the virtual machine paused by its
   host). For the largest gaps it prints the wall time and the thread CPU time that passed:
   a clock that charged those gaps to the thread would show about the same figure in both.

    python bench/bench_thread_clock.py [--seconds 20] [--pairs 200000]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

GAP_NS = 2_000_000  # [ns] a wall-time gap this long between two readings: the thread was not run


def reading_cost(clock, pairs: int) -> tuple[float, int, int]:
    """Over `pairs` pairs of consecutive readings of `clock`: the median difference [ns] (the
    cost of a reading), the smallest difference [ns], and the granularity [ns]: the least
    gap between two distinct differences (a clock that advanced in steps of s would show
    only multiples of s)."""
    d = np.empty(pairs, dtype=np.int64)
    for i in range(pairs):
        a = clock()
        d[i] = clock() - a
    distinct = np.unique(d)
    return float(np.median(d)), int(distinct[0]), int(np.diff(distinct).min())


def gaps(seconds: float) -> tuple[int, list[tuple[float, float]]]:
    """Readings of both clocks in a tight loop for `seconds`: the number of iterations and,
    per wall-time gap above `GAP_NS`, (wall [ms], thread CPU [ms]) across it."""
    end = time.perf_counter_ns() + int(seconds * 1e9)
    w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
    out, n = [], 0
    while True:
        w, c = time.perf_counter_ns(), time.thread_time_ns()
        n += 1
        if w - w0 > GAP_NS:
            out.append(((w - w0) / 1e6, (c - c0) / 1e6))
        w0, c0 = w, c
        if w > end:
            return n, out


def main(seconds: float = 20.0, pairs: int = 200000) -> None:
    print(
        f"# {os.cpu_count()} CPUs, load average at the start {os.getloadavg()[0]:.1f}; "
        f"thread_time: {time.get_clock_info('thread_time').implementation}, declared "
        f"resolution {time.clock_getres(time.CLOCK_THREAD_CPUTIME_ID) * 1e9:.0f} ns"
    )
    for name, clock in (
        ("thread_time_ns", time.thread_time_ns),
        ("perf_counter_ns", time.perf_counter_ns),
    ):
        med, least, grain = reading_cost(clock, pairs)
        print(
            f"{name}: one reading costs {med:.0f} ns (median of {pairs} pairs, least "
            f"{least} ns); granularity {grain} ns (the least gap between distinct differences)"
        )
    n, found = gaps(seconds)
    wall = sum(g[0] for g in found)
    cpu = sum(g[1] for g in found)
    print(
        f"{seconds:g} s of readings, {n} iterations: {len(found)} gaps > {GAP_NS / 1e6:g} ms "
        f"of wall time, {wall:.1f} ms in all, during which the thread's CPU time advanced "
        f"{cpu:.2f} ms"
    )
    print("largest gaps: wall [ms], thread CPU [ms]")
    for w, c in sorted(found, reverse=True)[:10]:
        print(f"  {w:8.2f}  {c:7.3f}")
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--pairs", type=int, default=200000)
    main(**vars(parser.parse_args()))
