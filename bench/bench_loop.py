"""Control-loop benchmark: period error, target-to-command latency and drive tracking.

Runs the real controller and simulated drive as subprocesses on loopback Zenoh and measures
from a third process (this script):

* loop period error at 500 Hz and 1 kHz (median, p99, max over the controller's last 2000
  ticks, as it reports them in its status), idle and while tracking;
* latency from a target being published to the first motor command that reflects it (the
  first command with non-zero velocity after a converged hold), received here: p50 and p99;
* tracking: |commanded - measured| joint error of the simulated drive during a sweep.

Optional load (`--load`): `serve` with the viser scene, three headless Chromium clients on
the scene and ~200 requests/s on the API, to compare the loop's jitter with and without.

    python bench/bench_loop.py [--seconds 10] [--trials 40] [--load]
"""

from __future__ import annotations

import argparse
import os
import threading
import time

import numpy as np

from cram_teleop.adapters.bus import JointBus, open_session
from cram_teleop.adapters.ctrl_bus import ControllerClient
from cram_teleop.testing import free_port, launch_chromium
from cram_teleop.testing import spawn_cram as spawn


def row(name: str, r: dict) -> None:
    print(
        f"| {name} | {r['rate_hz']:.1f} | {r['median_ms']:.3f} | {r['p99_ms']:.3f} | {r['max_ms']:.3f} |"
    )


def sample_loop(client: ControllerClient, seconds: float) -> dict:
    """The controller's own timing statistics, sampled over `seconds` (worst of the samples)."""
    end = time.monotonic() + seconds
    med, p99, mx, rate = [], [], [], []
    while time.monotonic() < end:
        time.sleep(0.5)
        loop = (client.status or {}).get("loop") or {}
        if loop.get("period_error_p99_s") is not None:
            med.append(loop["period_error_median_s"])
            p99.append(loop["period_error_p99_s"])
            mx.append(loop["period_error_max_s"])
            rate.append(loop["rate_hz"])
    return {
        "rate_hz": float(np.median(rate)),
        "median_ms": 1e3 * float(np.median(med)),
        "p99_ms": 1e3 * float(np.max(p99)),
        "max_ms": 1e3 * float(np.max(mx)),
    }


class CommandWatch:
    def __init__(self, bus: JointBus):
        self.lock = threading.Lock()
        self.first_motion: float | None = None
        self.armed = False
        bus.on_command(self._on)

    def _on(self, cmd) -> None:
        if self.armed and self.first_motion is None and np.any(cmd.velocity != 0):
            with self.lock:
                self.first_motion = time.perf_counter()

    def arm(self) -> None:
        with self.lock:
            self.first_motion = None
            self.armed = True


BENT_Q = [0.65, 0.51, -0.54, -0.3, 0.67, -0.84, 0.74, -0.89, 0.01, -0.54, -0.3, 0.34]
"""A well-conditioned pose: at the straight start the controller reports NEAR_SINGULAR, never
CONVERGED, which the latency trials wait for."""


def go_bent(client: ControllerClient) -> None:
    from cram_teleop.core.robot import load_robot
    from cram_teleop.core.transforms import matrix_to_wxyz

    T = load_robot().fk(np.array(BENT_Q))
    pose = {"position": T[:3, 3].tolist(), "wxyz": matrix_to_wxyz(T[:3, :3]).tolist()}
    client.send_target(pose, "bench")
    if client.wait_status(lambda s: s["code"] == "CONVERGED", 30) is None:
        raise SystemExit(f"did not reach the bent pose: {client.status['code']}")


def latency(client: ControllerClient, bus: JointBus, trials: int) -> dict:
    watch = CommandWatch(bus)
    go_bent(client)
    st = client.status
    p0 = np.array(st["ee"]["position"])
    wxyz = st["ee"]["wxyz"]
    lat = []
    for k in range(trials):
        offset = np.array([0.0, 0.01 if k % 2 else -0.01, 0.0])
        client.send_target({"position": (p0 + offset).tolist(), "wxyz": wxyz}, "bench")
        client.wait_status(lambda s: s["code"] == "CONVERGED", 5)
        time.sleep(0.05)
        watch.arm()
        t0 = time.perf_counter()
        client.send_target({"position": (p0 - offset).tolist(), "wxyz": wxyz}, "bench")
        deadline = t0 + 1.0
        while watch.first_motion is None and time.perf_counter() < deadline:
            time.sleep(0.0002)
        if watch.first_motion is not None:
            lat.append(watch.first_motion - t0)
        client.wait_status(lambda s: s["code"] == "CONVERGED", 5)
    lat_ms = 1e3 * np.array(lat)
    return {
        "n": len(lat),
        "p50_ms": float(np.median(lat_ms)),
        "p99_ms": float(np.percentile(lat_ms, 99)),
    }


def tracking(client: ControllerClient, seconds: float) -> dict:
    st = client.status
    p0 = np.array(st["ee"]["position"])
    errs = []
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        target = p0 + 0.1 * np.array([np.sin(k), np.cos(k), 0.5 * np.sin(2 * k)])
        client.send_target({"position": target.tolist(), "wxyz": st["ee"]["wxyz"]}, "bench")
        k += 1
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            s = client.status
            if s and s["q_measured"] is not None:
                errs.append(np.abs(np.array(s["q_command"]) - np.array(s["q_measured"])))
            time.sleep(0.01)
    e = np.array(errs)
    return {
        "prismatic_mm_p99": 1e3 * float(np.percentile(e[:, 0], 99)),
        "revolute_deg_p99": float(np.degrees(np.percentile(e[:, 1:], 99))),
        "revolute_deg_max": float(np.degrees(e[:, 1:].max())),
    }


def start_load(api_port: int, viser_port: int, token: str, seconds: float):
    """Three headless Chromium clients on the scene and ~200 req/s on the API."""
    import httpx
    from playwright.sync_api import sync_playwright

    stop = threading.Event()

    def api_load():
        with httpx.Client(
            base_url=f"http://127.0.0.1:{api_port}", headers={"Authorization": f"Bearer {token}"}
        ) as c:
            next_t = time.perf_counter()
            while not stop.is_set():
                try:
                    c.get("/api/v1/state", timeout=1.0)
                except httpx.HTTPError:
                    pass
                next_t += 1 / 200
                time.sleep(max(0.0, next_t - time.perf_counter()))

    def browsers():
        with sync_playwright() as p:
            b = launch_chromium(p)
            pages = [b.new_page() for _ in range(3)]
            for page in pages:
                page.goto(f"http://127.0.0.1:{viser_port}")
            while not stop.is_set():
                time.sleep(0.2)
            b.close()

    threads = [
        threading.Thread(target=api_load, daemon=True),
        threading.Thread(target=browsers, daemon=True),
    ]
    for t in threads:
        t.start()
    return stop, threads


def main(seconds: float = 10.0, trials: int = 40, load: bool = False) -> None:
    print("| case | rate [Hz] | median [ms] | p99 [ms] | max [ms] |")
    print("|---|---|---|---|---|")
    results = {}
    for rate in (500, 1000):
        ep = f"tcp/127.0.0.1:{free_port()}"
        ctrl = spawn("controller", "--zenoh-listen", ep, "--rate-hz", str(rate))
        drive = spawn("drive-sim", "--zenoh-connect", ep)
        try:
            with open_session("peer", [], [ep]) as session:
                client = ControllerClient(session, "cram")
                bus = JointBus(session, "cram", 12)
                if client.wait_status(lambda s: s["drive_connected"] and s["enabled"], 20) is None:
                    raise SystemExit("controller/drive did not start")
                idle = sample_loop(client, seconds)
                print(
                    f"| {rate} Hz, idle | {idle['rate_hz']:.1f} | {idle['median_ms']:.3f} | {idle['p99_ms']:.3f} | {idle['max_ms']:.3f} |"
                )
                if rate == 500:
                    results["latency"] = latency(client, bus, trials)
                    results["tracking"] = tracking(client, seconds)
                th = threading.Thread(target=tracking, args=(client, seconds), daemon=True)
                th.start()
                busy = sample_loop(client, seconds)
                th.join()
                print(
                    f"| {rate} Hz, tracking targets | {busy['rate_hz']:.1f} | {busy['median_ms']:.3f} | {busy['p99_ms']:.3f} | {busy['max_ms']:.3f} |"
                )
                bus.close()
                client.close()
        finally:
            for p in (drive, ctrl):
                p.terminate()
                p.wait(5)
    if load:
        token = "benchtoken123"
        api, viser, zport = free_port(), free_port(), free_port()
        serve = spawn(
            "serve",
            "--with-drive-sim",
            "--api-port",
            str(api),
            "--viser-port",
            str(viser),
            "--zenoh-listen",
            f"tcp/127.0.0.1:{zport}",
            "--token",
            token,
            env=dict(os.environ),
        )
        try:
            with open_session("peer", [], [f"tcp/127.0.0.1:{zport}"]) as session:
                client = ControllerClient(session, "cram")
                client.wait_status(lambda s: s["drive_connected"] and s["enabled"], 30)
                base = sample_loop(client, seconds)
                print(
                    f"| 500 Hz, serve with scene, no clients | {base['rate_hz']:.1f} | {base['median_ms']:.3f} | {base['p99_ms']:.3f} | {base['max_ms']:.3f} |"
                )
                stop, threads = start_load(api, viser, token, seconds)
                time.sleep(3)
                loaded = sample_loop(client, seconds)
                stop.set()
                print(
                    f"| 500 Hz, 3 browsers + 200 req/s API | {loaded['rate_hz']:.1f} | {loaded['median_ms']:.3f} | {loaded['p99_ms']:.3f} | {loaded['max_ms']:.3f} |"
                )
                for t in threads:
                    t.join(10)
                client.close()
        finally:
            serve.terminate()
            serve.wait(10)
    lat = results["latency"]
    print(
        f"\ntarget -> first command (another process), {lat['n']} trials at 500 Hz: "
        f"p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms (target: <= 2 + 1 = 3 ms)"
    )
    tr = results["tracking"]
    print(
        f"drive tracking during a sweep: prismatic p99 {tr['prismatic_mm_p99']:.2f} mm, "
        f"revolute p99 {tr['revolute_deg_p99']:.3f} deg, max {tr['revolute_deg_max']:.3f} deg"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument(
        "--load", action="store_true", help="also run serve under browser + API load"
    )
    a = parser.parse_args()
    main(a.seconds, a.trials, a.load)
