"""Zenoh's `put` of a target alone: its wall and CPU time per call, beside a status stream.

The web process publishes each target (`ControllerClient.send_target`) from the event
loop's thread while Zenoh's callback thread delivers ~100 statuses a second to Python
(`_on_status`). This bench isolates that: this process opens a peer session on
tcp/127.0.0.1 (multicast scouting off, as `bus.build_config` sets) with the target's
publisher as `ControllerClient` declares it; a child process (the controller's stand-in)
subscribes to the target and publishes a status of `--status-bytes` at `--status-hz`. Each
variant times `--puts` puts (paced `--pace-ms` apart, as requests come) with
`time.perf_counter` (wall) and `time.thread_time` (this thread's CPU)::

    .venv/bin/python bench/bench_zenoh_put.py --puts 3000

Variants: the status subscriber's callback off (no subscriber), on with the work
`_on_status` does (`json.loads` of the status), and each with Python's switch interval at
its default (5 ms) and at 0.5 ms.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time

import zenoh

from cram_teleop.adapters.bus import build_config
from cram_teleop.adapters.ctrl_bus import ctrl_keys

ROBOT = "bench"


def _controller(endpoint: str, hz: float, size: int, stop) -> None:
    config = build_config("peer", [endpoint], None)
    with zenoh.open(config) as session:
        keys = ctrl_keys(ROBOT)
        got = [0]
        sub = session.declare_subscriber(keys["target"], lambda s: got.__setitem__(0, got[0] + 1))
        pub = session.declare_publisher(
            keys["status"], congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        body = json.dumps({"enabled": True, "q": [0.1] * 12, "pad": "x" * size})
        period = 1.0 / hz if hz > 0 else None
        while not stop.is_set():
            if period is None:
                time.sleep(0.05)
                continue
            pub.put(body)
            time.sleep(period)
        sub.undeclare()


def _percentile(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p / 100 * len(xs)))]


def run(args, subscribe: bool, switch_s: float) -> str:
    sys.setswitchinterval(switch_s)
    config = build_config("peer", None, [args.endpoint])
    with zenoh.open(config) as session:
        keys = ctrl_keys(ROBOT)
        pub = session.declare_publisher(
            keys["target"], congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        statuses = [0]

        def on_status(sample: zenoh.Sample) -> None:
            json.loads(sample.payload.to_bytes())
            statuses[0] += 1

        sub = session.declare_subscriber(keys["status"], on_status) if subscribe else None
        time.sleep(1.0)  # the peers meet
        body = json.dumps({"position": [0.1, 0.2, 0.3], "wxyz": [1, 0, 0, 0], "source": "api"})
        wall, cpu = [], []
        s0 = statuses[0]
        t_start = time.perf_counter()
        for _ in range(args.puts):
            c0, w0 = time.thread_time(), time.perf_counter()
            pub.put(body)
            w1, c1 = time.perf_counter(), time.thread_time()
            wall.append((w1 - w0) * 1e3)
            cpu.append((c1 - c0) * 1e3)
            if args.pace_ms > 0:
                time.sleep(args.pace_ms / 1e3)
        elapsed = time.perf_counter() - t_start
        rate = (statuses[0] - s0) / elapsed
        if sub is not None:
            sub.undeclare()
        pub.undeclare()
    return (
        f"{'on' if subscribe else 'off':<10} {switch_s * 1e3:>9.1f} {rate:>10.0f} "
        f"{statistics.median(wall):>9.3f} {_percentile(wall, 99):>9.3f} {max(wall):>9.2f} "
        f"{statistics.fmean(cpu):>9.3f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--puts", type=int, default=3000)
    parser.add_argument("--pace-ms", type=float, default=1.0, help="sleep between puts (1)")
    parser.add_argument("--status-hz", type=float, default=100.0)
    parser.add_argument("--status-bytes", type=int, default=3000)
    parser.add_argument("--endpoint", default="tcp/127.0.0.1:7491")
    args = parser.parse_args()
    stop = mp.Event()
    child = mp.Process(
        target=_controller, args=(args.endpoint, args.status_hz, args.status_bytes, stop)
    )
    child.start()
    time.sleep(1.0)
    try:
        print(
            f"{args.puts} puts paced {args.pace_ms} ms; status {args.status_bytes} B at "
            f"{args.status_hz:g} Hz; 2 CPUs, load average {os.getloadavg()[0]:.1f}"
        )
        print("status-sub switch[ms] status/s  p50 [ms]  p99 [ms]  max [ms] cpu [ms]")
        for subscribe in (False, True):
            for switch_s in (0.005, 0.0005):
                print(run(args, subscribe, switch_s), flush=True)
        print(f"# load average at the end {os.getloadavg()[0]:.1f}")
    finally:
        stop.set()
        child.join(5)


if __name__ == "__main__":
    main()
