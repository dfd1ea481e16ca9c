"""Pauses that no process on this machine causes: a real-time sleeper beside CPU hogs.

The control loop's worst periods under the full load of `bench_loop.py --load` (three
browsers, the API, recording) are about 100 ms, in every run, for the controller and the
simulated drive at once, with SCHED_FIFO. This script shows where such a pause comes from
without any of the product's code: one SCHED_FIFO thread (priority 60, above the
controller's 50) sleeps 1 ms at a time and records each wake-up gap, first alone, then
beside 1, 2 and 3 busy-looping processes (normal priority, which SCHED_FIFO always
pre-empts inside this machine). It prints the gaps' median, p99 and max, how many exceeded
20 ms, and the share of the wall time that the kernel counted as *steal* (`/proc/stat`: time
the hypervisor ran something else while this virtual machine wanted to run).

A pause that a SCHED_FIFO sleeper sees beside hogs it pre-empts, with steal time rising,
comes from outside the machine: the host stopped its virtual CPUs (a CPU quota or the
host's own load). Nothing in the guest, priority included, can avoid it but leaving the
CPUs unsaturated.

    python bench/bench_host_pauses.py [--seconds 10] [--hogs 0,1,2,3]

Needs SCHED_FIFO (root or CAP_SYS_NICE); without it the gaps measure the hogs too and the
script says so.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import threading
import time

SLEEP_S = 0.001
BIG_GAP_S = 0.020


def hog() -> None:
    """Spin until killed."""
    while True:
        pass


def steal_ticks() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs from /proc/stat."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    return fields[7], sum(fields[:8])  # user nice system idle iowait irq softirq steal


def sleeper(seconds: float, out: list[float], realtime: list[bool]) -> None:
    """Sleep SLEEP_S at a time for `seconds` at SCHED_FIFO 60; append each wake-up gap."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
        realtime.append(True)
    except (PermissionError, OSError):
        realtime.append(False)
    end = time.perf_counter() + seconds
    last = time.perf_counter()
    while last < end:
        time.sleep(SLEEP_S)
        now = time.perf_counter()
        out.append(now - last)
        last = now


def run_case(n_hogs: int, seconds: float) -> str:
    ctx = multiprocessing.get_context("spawn")
    hogs = [ctx.Process(target=hog, daemon=True) for _ in range(n_hogs)]
    for p in hogs:
        p.start()
    time.sleep(0.5)  # the hogs are running
    gaps: list[float] = []
    realtime: list[bool] = []
    s0, t0 = steal_ticks()
    th = threading.Thread(target=sleeper, args=(seconds, gaps, realtime))
    th.start()
    th.join()
    s1, t1 = steal_ticks()
    for p in hogs:
        p.kill()
        p.join()
    gaps.sort()
    n = len(gaps)
    steal = 100.0 * (s1 - s0) / max(1, t1 - t0)
    fifo = "SCHED_FIFO 60" if realtime and realtime[0] else "NORMAL (SCHED_FIFO refused)"
    return (
        f"| {n_hogs} | {fifo} | {n} | {1e3 * gaps[n // 2]:.3f} | {1e3 * gaps[int(0.99 * n)]:.3f} "
        f"| {1e3 * gaps[-1]:.3f} | {sum(g > BIG_GAP_S for g in gaps)} | {steal:.1f} % |"
    )


def main(seconds: float, hogs: list[int]) -> None:
    print(
        f"# {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"load average at the start {os.getloadavg()[0]:.1f}; {seconds:g} s per case; "
        f"sleeps of {1e3 * SLEEP_S:g} ms"
    )
    print(
        "| busy-looping processes | sleeper | wake-ups | gap median [ms] | p99 [ms] | max [ms] "
        f"| gaps > {1e3 * BIG_GAP_S:g} ms | steal |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for n in hogs:
        print(run_case(n, seconds), flush=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--hogs", default="0,1,2,3", help="numbers of hogs, comma-separated")
    a = parser.parse_args()
    main(a.seconds, [int(x) for x in a.hogs.split(",")])
