"""No DRIVE_LOST without a fault, under load; a real fault still detected fast.

Issue 11's check, as an operator's session would load the machine: `serve --with-drive-sim`
with the viser scene (recording on, into a temporary folder), three headless Chromium pages on
the scene and ~200 requests/s on the API (the load of `bench_loop.py --load`), while the
target moves around a 5 cm circle (sent at 10 Hz over the bus). Every status the controller
publishes is watched from this process over Zenoh; any status with the code DRIVE_LOST or
`drive_connected` false during the loaded phase is a false loss (nothing faulted the drive).

Then the faults, each from a status with the drive connected:

1. SIGSTOP the drive: the time from the signal to the first status saying the drive is lost;
   SIGCONT and wait for it to come back;
2. SIGKILL the drive: the same (`serve` restarts it afterwards).

Detection is timed from the signal, in this process, to the arrival of the status here, so it
includes the bus' delivery; the target is < 100 ms.

    python bench/bench_drive_lost.py [--seconds 600] [--browsers 3]
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path

from bench_idle_cpu import roles
from bench_loop import spawn_serve, start_load
from cram_teleop.adapters.bus import open_session
from cram_teleop.adapters.ctrl_bus import ControllerClient
from cram_teleop.testing import free_port

TOKEN = "benchtoken123"
ROBOT_ID = "cram"


class LossWatch:
    """Counts drive losses in the statuses (from a Zenoh thread) and stamps the first one."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.statuses = 0
        self.lost_statuses = 0
        self.losses = 0  # connected -> lost transitions
        self._was_lost = False
        self.first_lost_at = math.inf
        self.armed = False

    def __call__(self, status: dict) -> None:
        lost = status.get("code") == "DRIVE_LOST" or not status.get("drive_connected", True)
        now = time.monotonic()
        with self._lock:
            self.statuses += 1
            if lost:
                self.lost_statuses += 1
                if not self._was_lost:
                    self.losses += 1
                if self.armed and now < self.first_lost_at:
                    self.first_lost_at = now
            self._was_lost = lost

    def reset(self) -> None:
        with self._lock:
            self.statuses = self.lost_statuses = self.losses = 0
            self.first_lost_at = math.inf
            self.armed = False


def drive_pid(serve_pid: int) -> int:
    """The pid of serve's drive-sim child."""
    pid = roles(serve_pid).get("drive-sim")
    if pid is None:
        raise SystemExit(f"no drive-sim child of serve {serve_pid}")
    return pid


def circle(client: ControllerClient, home: dict, stop: threading.Event) -> None:
    t0 = time.monotonic()
    while not stop.wait(0.1):
        a = 2 * math.pi * 0.2 * (time.monotonic() - t0)
        p = list(home["position"])
        p[1] += 0.05 * math.cos(a) - 0.05
        p[2] += 0.05 * math.sin(a)
        client.send_target({"position": p, "wxyz": home["wxyz"]}, "bench")


def detect(client: ControllerClient, watch: LossWatch, pid: int, sig: int, name: str) -> float:
    """Send `sig` to the drive; the time [s] until a status says it is lost (inf: 5 s)."""
    if client.wait_status(lambda s: s.get("drive_connected"), 60) is None:
        raise SystemExit(f"{name}: the drive is not connected before the fault")
    watch.reset()
    watch.armed = True
    t0 = time.monotonic()
    os.kill(pid, sig)
    deadline = t0 + 5.0
    while time.monotonic() < deadline and not math.isfinite(watch.first_lost_at):
        time.sleep(0.001)
    return watch.first_lost_at - t0


def main(seconds: float, browsers: int) -> int:
    print(f"{os.cpu_count()} CPUs, load average at the start {os.getloadavg()[0]:.1f}")
    api, viser, zport = free_port(), free_port(), free_port()
    data = Path(tempfile.mkdtemp(prefix="cram-bench-"))
    serve = spawn_serve(api, viser, zport, TOKEN, "--data-dir", str(data))
    failed = False
    try:
        with open_session("peer", [], [f"tcp/127.0.0.1:{zport}"]) as session:
            client = ControllerClient(session, ROBOT_ID)
            if client.wait_status(lambda s: s["drive_connected"] and s["enabled"], 60) is None:
                raise SystemExit(f"serve did not start: {client.status}")
            home = client.status["ee"]
            watch = LossWatch()
            client.add_status_listener(watch)
            stop_load, threads = start_load(api, viser, TOKEN, seconds, browsers=browsers)
            stop_circle = threading.Event()
            mover = threading.Thread(target=circle, args=(client, home, stop_circle))
            mover.start()
            time.sleep(10)  # the browsers load the scene
            watch.reset()
            t0 = time.monotonic()
            time.sleep(seconds)
            loaded = (watch.statuses, watch.lost_statuses, watch.losses, time.monotonic() - t0)
            load_at_end = os.getloadavg()[0]
            stop_circle.set()
            mover.join()
            stop_load.set()
            for t in threads:
                t.join(30)
            n, lost, losses, span = loaded
            print(
                f"loaded phase: {span:.0f} s, {browsers} browsers on the scene + 200 req/s on "
                f"the API, target circling; load average at its end {load_at_end:.1f}"
            )
            print(
                f"  statuses {n} ({n / span:.0f}/s), saying the drive is lost: {lost}, "
                f"drive losses: {losses} (target: 0)"
            )
            failed |= losses > 0
            pid = drive_pid(serve.pid)
            t_stop = detect(client, watch, pid, signal.SIGSTOP, "SIGSTOP")
            os.kill(pid, signal.SIGCONT)
            t_kill = detect(client, watch, pid, signal.SIGKILL, "SIGKILL")
            for name, t in (("SIGSTOP", t_stop), ("SIGKILL", t_kill)):
                shown = f"{1e3 * t:.1f} ms" if math.isfinite(t) else "not within 5 s"
                print(f"  drive {name}: lost in the status after {shown} (target: < 100 ms)")
                failed |= not t < 0.1
            client.close()
    finally:
        serve.terminate()
        try:
            serve.wait(20)
        except subprocess.TimeoutExpired:
            serve.kill()
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 1 if failed else 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=600.0, help="loaded phase [s] (600)")
    parser.add_argument("--browsers", type=int, default=3, help="headless Chromium pages (3)")
    a = parser.parse_args()
    raise SystemExit(main(a.seconds, a.browsers))
