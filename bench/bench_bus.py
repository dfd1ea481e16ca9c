"""Benchmark of the joint bus latency: command published -> drive-side subscriber received.

The publisher (this process, the "server") sends 12-joint commands through
`cram_teleop.adapters.bus.JointBus` at a fixed rate with absolute deadlines, like the control
loop. A subscriber in a second process (the "drive", `JointBus.on_command`) takes, in the Zenoh
callback, `time.time_ns() - command.stamp_ns`: both stamps are the host's wall clock, so the
figure covers encode, `put`, the loopback TCP link (and the router), decode and the callback.
Two topologies, on 127.0.0.1 with multicast scouting off:

- peer: server listens, drive connects (the default deployment);
- router: a `zenohd`-like router session in a third process, server and drive both clients.

Also reported: the publisher-side cost of `publish_command` (encode + put). Every child process
is bounded by a timeout and killed at the end. Prints p50, p99 and max in µs.

    python bench/bench_bus.py [--count 2000] [--rate-hz 500] [--topology peer router]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np

N = 12
ROBOT_ID = "bench"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def percentiles(values_ns: list[int]) -> dict[str, float]:
    a = np.asarray(values_ns, dtype=float) / 1e3
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


# --- child roles ---------------------------------------------------------------------------


def run_router(listen: str) -> None:
    """A Zenoh router session until SIGTERM or stdin closes."""
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([listen]))
    config.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(config):
        print("ready", flush=True)
        threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
        stop.wait()


def run_subscriber(mode: str, connect: str, count: int, timeout_s: float) -> None:
    """Drive side: record latencies of measured (ENABLED) commands, print them as JSON."""
    from cram_teleop.adapters.bus import JointBus, open_session
    from cram_teleop.adapters.wire import Flags

    latencies: list[int] = []
    done = threading.Event()

    def on_command(command) -> None:  # zenoh thread: stamp and hand over only
        now = time.time_ns()
        if command.flags & Flags.ENABLED:
            latencies.append(now - command.stamp_ns)
            if len(latencies) >= count:
                done.set()

    with (
        open_session(mode, [], [connect], lease_ms=500) as session,
        JointBus(session, ROBOT_ID, N) as bus,
    ):
        bus.on_command(on_command)
        bus.declare_alive("drive")
        done.wait(timeout_s)
        result = {"received": len(latencies), "dropped": bus.dropped}
    result.update(percentiles(latencies[:count]) if latencies else {})
    print(json.dumps(result), flush=True)


# --- the publisher and the table -----------------------------------------------------------


def spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, __file__, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={k: v for k, v in os.environ.items() if not k.startswith("CRAM_")},
    )


def measure(topology: str, count: int, rate_hz: float) -> dict[str, float]:
    from cram_teleop.adapters.bus import JointBus, open_session
    from cram_teleop.adapters.wire import Flags
    from cram_teleop.core.configurations import cram_configurations

    endpoint = free_endpoint()
    timeout_s = count / rate_hz + 20.0
    children = []
    try:
        if topology == "router":
            router = spawn("--role", "router", "--endpoint", endpoint)
            children.append(router)
            if router.stdout.readline().strip() != "ready":
                raise RuntimeError("the router did not start")
            server_cfg = ("client", [], [endpoint])
            drive_mode = "client"
        else:
            server_cfg = ("peer", [endpoint], [])
            drive_mode = "peer"
        with open_session(*server_cfg) as session, JointBus(session, ROBOT_ID, N) as bus:
            alive = threading.Event()
            bus.watch_alive("drive", lambda up: alive.set() if up else None)
            sub = spawn(
                "--role",
                "sub",
                "--mode",
                drive_mode,
                "--endpoint",
                endpoint,
                "--count",
                str(count),
                "--timeout",
                str(timeout_s),
            )
            children.append(sub)
            if not alive.wait(20):
                raise RuntimeError("the subscriber did not come up")
            q = np.array(cram_configurations().q("straight"))
            dq = np.zeros(N)
            for _ in range(100):  # warm-up: let the subscription reach the publisher
                bus.publish_command(q, dq, Flags.NONE)
                time.sleep(0.005)
            period = 1.0 / rate_hz
            publish_ns = []
            deadline = time.perf_counter()
            for i in range(count + 50):  # a few spare in case the link drops some
                deadline += period
                q[3] = 0.1 * np.sin(i * period)
                t0 = time.perf_counter_ns()
                bus.publish_command(q, dq, Flags.ENABLED)
                publish_ns.append(time.perf_counter_ns() - t0)
                time.sleep(max(0.0, deadline - time.perf_counter()))
            out, _ = sub.communicate(timeout=timeout_s)
        result = json.loads(out.strip().splitlines()[-1])
        result["publish"] = percentiles(publish_ns)
        return result
    finally:
        for child in children:
            if child.poll() is None:
                child.terminate()
                try:
                    child.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait(timeout=5)


def main(count: int = 2000, rate_hz: float = 500.0, topologies=("peer", "router")) -> None:
    """Measure each topology and print a table of latencies [µs]."""
    from importlib.metadata import version

    print(f"# joint bus latency, {N}-joint commands at {rate_hz:g} Hz, {count} per topology")
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, eclipse-zenoh {version('eclipse-zenoh')}, "
        f"load average at the start {os.getloadavg()[0]:.1f}"
    )
    header = f"{'topology':<10}{'received':>10}{'p50 µs':>10}{'p99 µs':>10}{'max µs':>10}"
    header += f"{'put p50':>10}{'put p99':>10}"
    print(header)
    for topology in topologies:
        r = measure(topology, count, rate_hz)
        p = r["publish"]
        print(
            f"{topology:<10}{r['received']:>10}{r.get('p50', float('nan')):>10.0f}"
            f"{r.get('p99', float('nan')):>10.0f}{r.get('max', float('nan')):>10.0f}"
            f"{p['p50']:>10.1f}{p['p99']:>10.1f}"
        )


def cli() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=2000, help="measured messages")
    parser.add_argument("--rate-hz", type=float, default=500.0, help="publish rate [Hz]")
    parser.add_argument(
        "--topology", nargs="+", choices=["peer", "router"], default=["peer", "router"]
    )
    parser.add_argument(
        "--role", choices=["main", "router", "sub"], default="main", help=argparse.SUPPRESS
    )
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--mode", help=argparse.SUPPRESS)
    parser.add_argument("--timeout", type=float, default=60.0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "router":
        run_router(args.endpoint)
    elif args.role == "sub":
        run_subscriber(args.mode, args.endpoint, args.count, args.timeout)
    else:
        main(args.count, args.rate_hz, tuple(args.topology))


if __name__ == "__main__":
    cli()
