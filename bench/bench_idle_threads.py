"""CPU use of the controller process at rest, per thread (the loop, Zenoh's, the others).

Issue 15: the controller process at 500 Hz, idle, at most 15 % of one core. This starts one
`cram-teleop controller` and one `cram-teleop drive-sim` on a free loopback port (no web
process, no real-time priority), waits until the drive is enabled and the arm holds still,
with a Zenoh subscriber to its status in this process (standing in for the web process, so
that the statuses do go out), and reads each thread's CPU time (user + system, /proc/PID/task/TID/stat) over `--seconds`.
It prints the loop's period error too (median, worst p99 and max of the statistics the
controller reports in the statuses received over the span). Threads are grouped by their name: Zenoh's Tokio workers carry theirs (`rx-0`, `tx-0`,
`net-0`, `acc-0`, `app-0`, ...); Python's threads are all named after the process on
Python 3.11, so the busiest of them is reported as the loop when it is the one that runs the
ticks (`--py-spy` confirms it with a `py-spy dump`).

    python bench/bench_idle_threads.py [--seconds 10] [--record [--record-in-process]]
        [--py-spy] [--profile FILE]

With `--record` the controller records in a recorder process of its own (its default): that
process's CPU is printed on a line of its own, outside the controller process's total;
`--record-in-process` records in the controller process's writer thread instead.

`--profile FILE` samples the controller with `py-spy record --nonblocking --threads` over the
measured span instead (py-spy reads the process from outside at 250 Hz; the CPU figures of
that run include its reads; use it for the split, not the total).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from cram_teleop.adapters.bus import open_session
from cram_teleop.adapters.ctrl_bus import ctrl_keys
from cram_teleop.testing import free_port

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def thread_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """{tid: (name, user + system CPU time [s])} of the threads of `pid`."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            text = (task / "stat").read_text()
        except OSError:
            continue  # the thread ended
        name = text[text.index("(") + 1 : text.rindex(")")]
        parts = text.rsplit(")", 1)[1].split()
        out[int(task.name)] = (name, (int(parts[11]) + int(parts[12])) / TICKS_PER_S)
    return out


def group(name: str) -> str:
    """Zenoh's numbered worker threads (`rx-3`) as one group (`rx-*`)."""
    head, _, tail = name.rpartition("-")
    return f"{head}-*" if head and tail.isdigit() else name


def wait_enabled(proc_out: Path, deadline_s: float) -> None:
    while time.monotonic() < deadline_s:
        if "controller running" in proc_out.read_text(errors="replace"):
            return
        time.sleep(0.2)
    raise SystemExit(f"the controller did not start; its log:\n{proc_out.read_text()}")


def children(pid: int) -> list[int]:
    """The processes whose parent is `pid`."""
    out = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                text = (proc / "stat").read_text()
            except OSError:
                continue
            if int(text.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(proc.name))
    return out


def process_cpu(pids: list[int]) -> float:
    """User + system CPU time [s] of the threads of `pids` so far."""
    total = 0.0
    for pid in pids:
        try:
            total += sum(cpu for _, cpu in thread_cpu(pid).values())
        except OSError:
            pass
    return total


def main(
    seconds: float,
    warmup: float,
    record: bool,
    py_spy: bool,
    profile: str | None,
    in_process: bool = False,
) -> int:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    tmp = Path(tempfile.mkdtemp(prefix="cram-idle-"))
    env = {**os.environ, "CRAM_REALTIME": "false"}
    cli = [sys.executable, "-m", "cram_teleop.cli"]
    ctrl_args = ["controller", "--zenoh-listen", endpoint, "--data-dir", str(tmp / "data")]
    if not record:
        ctrl_args.append("--no-record")
    elif in_process:
        ctrl_args.append("--record-in-process")
    log_c, log_d = tmp / "controller.log", tmp / "drive.log"
    with log_c.open("w") as fc, log_d.open("w") as fd:
        ctrl = subprocess.Popen([*cli, *ctrl_args], stdout=fc, stderr=subprocess.STDOUT, env=env)
        drive = subprocess.Popen(
            [*cli, "drive-sim", "--zenoh-connect", endpoint],
            stdout=fd,
            stderr=subprocess.STDOUT,
            env=env,
        )
        statuses = [0]
        loops: list[dict] = []  # the loop's timing statistics from statuses, during the span

        def on_status(sample) -> None:
            statuses[0] += 1
            if measuring[0] and statuses[0] % 25 == 0:
                loop = json.loads(sample.payload.to_bytes()).get("loop") or {}
                if loop.get("period_error_p99_s") is not None:
                    loops.append(loop)

        measuring = [False]

        session = open_session("peer", [], [endpoint])
        sub = session.declare_subscriber(ctrl_keys("cram")["status"], on_status)
        try:
            wait_enabled(log_c, time.monotonic() + 60.0)
            time.sleep(warmup)  # imports done, the drive settled and enabled, the arm at rest
            before = thread_cpu(ctrl.pid)
            proc_before = thread_cpu(drive.pid)
            kids = children(ctrl.pid)  # the recorder process, if any
            kids_before = process_cpu(kids)
            t0, n0 = time.monotonic(), statuses[0]
            measuring[0] = True
            if profile:
                spy = [
                    "py-spy",
                    "record",
                    "--nonblocking",
                    "--threads",
                    "--format",
                    "raw",
                    "-r",
                    "250",
                ]
                subprocess.run(
                    [*spy, "-d", str(round(seconds)), "-o", profile, "-p", str(ctrl.pid)],
                    check=True,
                    capture_output=True,
                )
            else:
                time.sleep(seconds)
            span = time.monotonic() - t0
            measuring[0] = False
            status_hz = (statuses[0] - n0) / span
            after = thread_cpu(ctrl.pid)
            proc_after = thread_cpu(drive.pid)
            kids_cpu = process_cpu(kids) - kids_before
            dump = ""
            if py_spy and shutil.which("py-spy"):
                dump = subprocess.run(
                    ["py-spy", "dump", "--pid", str(ctrl.pid)], capture_output=True, text=True
                ).stdout
        finally:
            sub.undeclare()
            session.close()
            for p in (drive, ctrl):
                p.terminate()
            for p in (drive, ctrl):
                p.wait(10)
    shares = {
        tid: (name, (cpu - before[tid][1] if tid in before else cpu) / span)
        for tid, (name, cpu) in after.items()
    }
    py_threads = sorted(
        ((s, tid) for tid, (name, s) in shares.items() if name.startswith("python")),
        reverse=True,
    )
    groups: dict[str, float] = defaultdict(float)
    for tid, (name, s) in shares.items():
        if py_threads and tid == py_threads[0][1]:
            groups["python: busiest (the loop)"] += s
        elif name.startswith("python"):
            groups["python: the others"] += s
        else:
            groups[group(name)] += s
    total = sum(s for _, s in shares.values())
    drive_total = sum(
        cpu - proc_before.get(tid, ("", 0.0))[1] for tid, (_, cpu) in proc_after.items()
    )
    where = "" if not record else " (in process)" if in_process else " (recorder process)"
    print(
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; recording {record}{where}"
    )
    print(f"controller process at rest over {span:.1f} s: {100 * total:.1f} % of one core")
    for name, s in sorted(groups.items(), key=lambda kv: -kv[1]):
        print(f"  {name:28s} {100 * s:6.1f} %")
    print(f"statuses received: {status_hz:.0f} Hz")
    if loops:
        med = 1e3 * float(np.median([lp["period_error_median_s"] for lp in loops]))
        p99 = 1e3 * float(np.max([lp["period_error_p99_s"] for lp in loops]))
        mx = 1e3 * float(np.max([lp["period_error_max_s"] for lp in loops]))
        hz = float(np.median([lp["rate_hz"] for lp in loops]))
        print(
            f"loop period error over {len(loops)} statuses: median {med:.3f} ms, "
            f"p99 (worst) {p99:.3f} ms, max {mx:.3f} ms; rate {hz:.0f} Hz, "
            f"process CPU per tick {1e6 * total / hz:.0f} µs"
        )
    print(f"drive-sim process: {100 * drive_total / span:.1f} % of one core")
    if kids:
        print(
            f"controller's child processes ({len(kids)}): {100 * kids_cpu / span:.1f} % of one core"
        )
    if dump:
        print(dump)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measured span [s] (10)")
    parser.add_argument("--warmup", type=float, default=4.0, help="after start-up [s] (4)")
    parser.add_argument("--record", action="store_true", help="record the session too")
    parser.add_argument(
        "--record-in-process", action="store_true", help="with --record: the writer thread"
    )
    parser.add_argument("--py-spy", action="store_true", help="print a py-spy dump after")
    parser.add_argument("--profile", metavar="FILE", help="py-spy record into FILE (raw)")
    a = parser.parse_args()
    raise SystemExit(main(a.seconds, a.warmup, a.record, a.py_spy, a.profile, a.record_in_process))
