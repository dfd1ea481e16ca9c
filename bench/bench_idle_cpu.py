"""CPU use of `serve --headless --with-drive-sim` at rest, per process, with and without recording.

Issue 15's target: the controller process at 500 Hz, idle, at most 15 % of one core. Each
process's CPU time (user + system, all its threads, from /proc) over `--seconds`, after a
few seconds of warm-up, as a share of one core. The arm holds still, enabled.

    python bench/bench_idle_cpu.py [--seconds 10] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
import time

import numpy as np

from cram_teleop.testing import CramServer

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU time of all threads of `pid` [s]."""
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / TICKS_PER_S


def roles(serve_pid: int) -> dict[str, int]:
    out = subprocess.run(
        ["ps", "-o", "pid=,args=", "--ppid", str(serve_pid)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    found = {"serve": serve_pid}
    for line in out.splitlines():
        pid, _, args = line.strip().partition(" ")
        for role in ("controller", "drive-sim"):
            if f"cli {role}" in args:
                found[role] = int(pid)
    return found


def measure(record: bool, seconds: float) -> dict[str, float]:
    data = tempfile.mkdtemp(prefix="cram-bench-") if record else None
    with CramServer(record=record, data_dir=data) as server:
        time.sleep(4.0)  # warm-up: imports done, the drive settled, enabled
        pids = roles(server.proc.pid)
        before = {role: cpu_s(pid) for role, pid in pids.items()}
        t0 = time.monotonic()
        time.sleep(seconds)
        span = time.monotonic() - t0
        return {role: (cpu_s(pid) - before[role]) / span for role, pid in pids.items()}


def main(seconds: float, repeats: int) -> int:
    print(f"{os.cpu_count()} CPUs, load average at the start {os.getloadavg()[0]:.1f}")
    print(f"CPU share of one core at rest, median of {repeats} runs of {seconds:g} s")
    print(f"{'recording':10s} {'serve':>8s} {'controller':>11s} {'drive-sim':>10s}")
    for record in (False, True):
        runs = [measure(record, seconds) for _ in range(repeats)]
        med = {role: float(np.median([r[role] for r in runs])) for role in runs[0]}
        print(
            f"{'on' if record else 'off':10s} {100 * med['serve']:7.0f}% "
            f"{100 * med['controller']:10.0f}% {100 * med['drive-sim']:9.0f}%"
        )
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measured span [s] (10)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per case (3)")
    a = parser.parse_args()
    raise SystemExit(main(a.seconds, a.repeats))
