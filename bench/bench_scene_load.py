"""Benchmark of the control loop's period error while the viser scene pushes to browsers.

The controller runs as its own process (as `cram-teleop serve` starts it), with the simulated
drive; this process is the web side: a Zenoh session, a `ControllerClient`, and, in the later
phases, the `SceneServer` pushing at ~30 Hz to headless Chromium pages. Three phases of
`--seconds` each, in this order, with the same processes:

1. no scene (the baseline);
2. the scene running, no browser;
3. the scene and `--browsers` headless Chromium pages (one context each).

In every phase the bench moves the target around a 5 cm circle (0.2 Hz, sent at 30 Hz), so the
arm, the scene and the charts all move.

The period error is taken from the command stream: consecutive commands (sequence numbers one
apart) carry the controller's wall clock at send (`stamp_ns`), so |Δstamp - 1/rate| is the
loop's own timing, free of this process's scheduling. Also reported: the loop's self-measured
p99 from the status `loop` field (averaged over the phase), its overrun count in the phase, the
commands lost on the way (sequence gaps), the web process's CPU use and the scene frame rate.

    python bench/bench_scene_load.py [--seconds 10] [--browsers 3] [--rate-hz 500] [--realtime]
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import resource
import signal
import subprocess
import threading
import time

import numpy as np

N = 12


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


class CommandTimer:
    """Records (seq, stamp_ns) of every command, from a Zenoh thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[tuple[int, int]] = []
        self.recording = False

    def __call__(self, command) -> None:
        if self.recording:
            with self._lock:
                self._items.append((command.seq, command.stamp_ns))

    def take(self) -> list[tuple[int, int]]:
        with self._lock:
            items, self._items = self._items, []
        return items


def period_errors(items: list[tuple[int, int]], period_s: float) -> tuple[np.ndarray, int]:
    """|Δstamp - period| [s] of consecutive commands, and the number of sequence gaps."""
    errors, gaps = [], 0
    items = sorted(items)
    for (s0, t0), (s1, t1) in itertools.pairwise(items):
        if s1 - s0 == 1:
            errors.append(abs((t1 - t0) * 1e-9 - period_s))
        elif s1 != s0:
            gaps += 1
    return np.asarray(errors), gaps


class Mover:
    """Sends a target moving around a circle in a thread (source "bench")."""

    def __init__(self, client, centre: dict, radius: float = 0.05, hz: float = 0.2):
        self._client = client
        self._centre = np.asarray(centre["position"], dtype=float)
        self._wxyz = list(centre["wxyz"])
        self._radius, self._hz = radius, hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.wait(1 / 30):
            a = 2 * math.pi * self._hz * (time.monotonic() - t0)
            p = self._centre + self._radius * np.array([math.cos(a) - 1.0, math.sin(a), 0.0])
            self._client.send_target({"position": p.tolist(), "wxyz": self._wxyz}, "bench")

    def __enter__(self) -> Mover:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2)


def enable(client, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = client.status
        if st is not None and st["enabled"] and st["drive_connected"]:
            return
        client.enable("bench")
        time.sleep(0.3)
    raise RuntimeError(f"the controller did not enable: {client.status}")


def measure(name: str, seconds: float, client, timer: CommandTimer, rate_hz: float, scene=None):
    """One phase: record commands for `seconds` while the target moves."""
    enable(client)
    statuses: list[dict] = []
    overruns0 = (client.status or {}).get("loop", {}).get("overruns", 0)
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    frames0 = scene.frames if scene is not None else 0
    timer.take()
    timer.recording = True
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        time.sleep(0.5)
        if client.status is not None:
            statuses.append(client.status)
        if not client.status["enabled"]:
            enable(client)  # a drive loss under load: count it, carry on
    timer.recording = False
    wall = time.monotonic() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    errors, gaps = period_errors(timer.take(), 1.0 / rate_hz)
    loop_p99 = [s["loop"]["period_error_p99_s"] for s in statuses if s.get("loop")]
    loop_p99 = [v for v in loop_p99 if isinstance(v, float) and math.isfinite(v)]
    overruns = (client.status or {}).get("loop", {}).get("overruns", 0) - overruns0
    cpu = (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime) / wall
    frames = (scene.frames - frames0) / wall if scene is not None else 0.0
    lost = sum(1 for s in statuses if s["code"] == "DRIVE_LOST")
    return {
        "phase": name,
        "n": int(errors.size),
        "p50": float(np.percentile(errors, 50)) * 1e3 if errors.size else math.nan,
        "p99": float(np.percentile(errors, 99)) * 1e3 if errors.size else math.nan,
        "max": float(errors.max()) * 1e3 if errors.size else math.nan,
        "loop_p99": float(np.mean(loop_p99)) * 1e3 if loop_p99 else math.nan,
        "overruns": overruns,
        "gaps": gaps,
        "cpu": cpu * 100,
        "fps": frames,
        "drive_lost_samples": lost,
    }


def main(
    seconds: float = 10.0, browsers: int = 3, rate_hz: float = 500.0, realtime: bool = False
) -> int:
    from cram_teleop.adapters.bus import JointBus, open_session
    from cram_teleop.adapters.ctrl_bus import ControllerClient
    from cram_teleop.adapters.scene import SceneServer
    from cram_teleop.control.lease import ControlLease
    from cram_teleop.core.configurations import cram_configurations
    from cram_teleop.core.robot import load_robot
    from cram_teleop.core.transforms import matrix_to_wxyz
    from cram_teleop.testing import free_port, launch_chromium, spawn_cram

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["controller", "--zenoh-listen", endpoint, "--rate-hz", str(rate_hz)]
    if not realtime:
        args.append("--no-realtime")
    controller = spawn_cram(*args)
    drive = spawn_cram("drive-sim", "--zenoh-connect", endpoint)
    results = []
    scene = None
    try:
        with open_session("peer", [], [endpoint]) as session:
            client = ControllerClient(session, "cram")
            bus = JointBus(session, "cram", N)
            timer = CommandTimer()
            bus.on_command(timer)
            if client.wait_status(lambda s: s["drive_connected"], 40) is None:
                raise RuntimeError("the controller or the drive did not come up")
            enable(client)
            robot = load_robot()
            T = robot.fk(np.array(cram_configurations().q("home")))
            home = {"position": T[:3, 3].tolist(), "wxyz": matrix_to_wxyz(T[:3, :3]).tolist()}
            client.send_target(home, "bench")
            client.wait_status(
                lambda s: s["error_position"] is not None and s["error_position"] < 2e-3, 20
            )
            with Mover(client, home):
                results.append(measure("no scene", seconds, client, timer, rate_hz))
                scene = SceneServer(client, ControlLease(), robot, port=free_port())
                scene.start()
                time.sleep(2.0)
                results.append(measure("scene, 0 browsers", seconds, client, timer, rate_hz, scene))
                if browsers > 0:
                    from playwright.sync_api import sync_playwright

                    with sync_playwright() as p:
                        chromium = launch_chromium(p)
                        try:
                            for _ in range(browsers):
                                page = chromium.new_context(
                                    viewport={"width": 960, "height": 640}
                                ).new_page()
                                page.goto(scene.url, timeout=60_000)
                            if not scene.wait_clients(browsers, 60):
                                raise RuntimeError("the browsers did not connect")
                            time.sleep(3.0)  # past the pages' first-render work
                            results.append(
                                measure(
                                    f"scene, {browsers} browsers",
                                    seconds,
                                    client,
                                    timer,
                                    rate_hz,
                                    scene,
                                )
                            )
                        finally:
                            chromium.close()
            if scene is not None:
                scene.stop()
                scene = None
            bus.close()
            client.close()
    finally:
        if scene is not None:
            scene.stop()
        stop(drive)
        stop(controller)

    print(
        f"\ncontroller at {rate_hz:g} Hz ({'SCHED_FIFO requested' if realtime else 'no realtime'}),"
        f" {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; {seconds:g} s per phase"
    )
    print(
        "period error from command stamps [ms]        p50      p99      max  "
        "loop p99  overruns  gaps  web CPU  scene fps  DRIVE_LOST"
    )
    for r in results:
        print(
            f"  {r['phase']:<20} n={r['n']:<6}  {r['p50']:7.3f}  {r['p99']:7.3f}  {r['max']:7.3f}"
            f"  {r['loop_p99']:8.3f}  {r['overruns']:8d}  {r['gaps']:4d}  {r['cpu']:6.0f}%"
            f"  {r['fps']:9.1f}  {r['drive_lost_samples']:10d}"
        )
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each phase [s]")
    parser.add_argument("--browsers", type=int, default=3, help="headless Chromium pages")
    parser.add_argument("--rate-hz", type=float, default=500.0, help="controller rate [Hz]")
    parser.add_argument(
        "--realtime", action="store_true", help="let the controller ask for SCHED_FIFO"
    )
    a = parser.parse_args()
    raise SystemExit(main(a.seconds, a.browsers, a.rate_hz, a.realtime))
