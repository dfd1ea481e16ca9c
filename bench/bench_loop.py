"""Control-loop benchmark: period error, target-to-command latency and drive tracking.

Runs the real controller and simulated drive as subprocesses on loopback Zenoh and measures
from a third process (this script):

* loop period error at 500 Hz and 1 kHz (median, p99, max over the controller's last 2000
  ticks, as it reports them in its status), idle and while tracking;
* latency from a target being published to the first motor command that moves toward it,
  received here: the commanded EE position (FK of the command) gets closer to the new target
  by more than half the first step the controller's own tick takes from that hold; p50, p99
  and max over every trial, timeouts counted as such. A control runs beside it: the watch
  armed, no target sent; it must not fire (the script exits with status 1 if it does);
* tracking: |commanded - measured| joint error of the simulated drive during a sweep.

Optional load (`--load`): `serve` with the viser scene, three headless Chromium clients on
the scene and ~200 requests/s on the API, to compare the loop's jitter with and without.

    python bench/bench_loop.py [--seconds 10] [--trials 40] [--controls 10] [--load]
        [--environment robot_description/environments/wing_bay.urdf]
        [--load-rates 500,1000] [--load-runs 3] [--load-only]

The loaded serve records its session (the default) into a temporary folder, removed at the
end: issue 15's full load is three browsers, ~200 requests/s and recording on. With
`--load-runs 3 --load-rates 500,1000` it runs three consecutive loaded runs at each rate
and prints each run's p99 and max at the end (issue 15: at 1 kHz p99 <= 0.25 ms and max <=
2 ms in each of three runs; at 500 Hz p99 <= 0.15 ms).

With `--environment FILE`, the load part runs twice in the same run: serve without an
environment, then serve in FILE (the clearance, the damper and the guard on every tick).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench_host_pauses import steal_ticks
from cram_teleop.adapters.bus import JointBus, open_session
from cram_teleop.adapters.ctrl_bus import ControllerClient
from cram_teleop.testing import free_port, launch_chromium
from cram_teleop.testing import spawn_cram as spawn


def steal_share(before: tuple[int, int], after: tuple[int, int]) -> float:
    """Percent of the CPU time between two `steal_ticks()` readings that was stolen."""
    return 100.0 * (after[0] - before[0]) / max(1, after[1] - before[1])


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
        "p99_median_ms": 1e3 * float(np.median(p99)),  # the typical sample's, beside the worst
        "max_ms": 1e3 * float(np.max(mx)),
    }


class CommandWatch:
    """Times the first received command that moves the commanded end effector toward a goal.

    `arm(goal_m, threshold_m)` takes the FK of the last command's joint positions (the
    commanded EE position) as the baseline; the watch then fires on the first command whose
    commanded EE position is closer to `goal_m` than the baseline by more than `threshold_m`,
    and keeps that command's stamp (the controller's wall clock at send) and its reception
    time here (same host, same clock). FK runs only while armed, so the callback stays cheap
    at 500 Hz on a loaded machine. A controller holding a converged target keeps stepping with
    velocities of about 1e-15, so "any non-zero velocity" fires on the next command whatever
    happens: that former criterion is recorded beside it (`first_nonzero_ns`) to show the
    difference, and is never the result.
    """

    def __init__(self, bus: JointBus):
        from cram_teleop.core.robot import load_robot

        self._robot_cb = load_robot().copy()  # the Zenoh callback thread's own copy
        self._robot = load_robot().copy()  # the arming thread's
        self.lock = threading.Lock()
        self.fired = threading.Event()
        self.armed = False
        self.first_progress_ns: tuple[int, int] | None = None  # (stamp, received) [ns]
        self.first_nonzero_ns: int | None = None  # received [ns]
        self._last_q: np.ndarray | None = None
        self._goal = np.zeros(3)
        self._d0 = 0.0
        self._threshold = math.inf
        bus.on_command(self._on)

    def _on(self, cmd) -> None:
        received = time.time_ns()
        with self.lock:
            if not self.armed:
                self._last_q = np.array(cmd.position, dtype=float)
                return
            if self.first_nonzero_ns is None and np.any(cmd.velocity != 0):
                self.first_nonzero_ns = received
            if self.first_progress_ns is not None:
                return
            goal, d0, threshold = self._goal, self._d0, self._threshold
        p = self._robot_cb.fk(np.asarray(cmd.position, dtype=float))[:3, 3]
        if d0 - float(np.linalg.norm(p - goal)) > threshold:
            with self.lock:
                if self.first_progress_ns is None:
                    self.first_progress_ns = (cmd.stamp_ns, received)
                    self.fired.set()

    def arm(self, goal_m: np.ndarray, threshold_m: float) -> None:
        """Start watching for progress toward `goal_m` (3,) [m] of more than `threshold_m`."""
        with self.lock:
            if self._last_q is None:
                raise SystemExit("no command received before arming the watch")
            self._goal = np.asarray(goal_m, dtype=float)
            p = self._robot.fk(self._last_q)[:3, 3]
            self._d0 = float(np.linalg.norm(p - self._goal))
            self._threshold = threshold_m
            self.first_progress_ns = None
            self.first_nonzero_ns = None
            self.fired.clear()
            self.armed = True

    def disarm(self) -> None:
        with self.lock:
            self.armed = False


BENT = "research_home"
"""The named configuration (`core.configurations`) of a well-conditioned pose: at the
straight start the controller reports NEAR_SINGULAR, never CONVERGED, which the latency
trials wait for."""

LATENCY_TIMEOUT_S = 1.0  # a trial without a moving command within this long is a timeout
CONTROL_WINDOW_S = 0.25  # how long a control trial (no target sent) watches: 125 periods


def go_bent(client: ControllerClient) -> None:
    from cram_teleop.core.configurations import cram_configurations
    from cram_teleop.core.robot import load_robot
    from cram_teleop.core.transforms import matrix_to_wxyz

    T = load_robot().fk(np.array(cram_configurations().q(BENT)))
    pose = {"position": T[:3, 3].tolist(), "wxyz": matrix_to_wxyz(T[:3, :3]).tolist()}
    client.send_target(pose, "bench")
    if wait_settled(client, T[:3, 3], 30) is None:
        raise SystemExit(f"did not reach the bent pose: {client.status['code']}")


def expected_first_progress(q_hold, goal_m, wxyz, rate_hz: float) -> float:
    """EE progress toward `goal_m` [m] of the first command after the target, from a hold.

    Runs the controller's own pure tick in this process (same default configuration as the
    controller process, at `rate_hz`): half a second of drive state at rest at `q_hold` so
    that it enables, then one tick with the target. From rest the first step is bounded by
    the controller's acceleration and speed limits, so it is small (tens of micrometres);
    the latency watch uses half of it as its threshold.
    """
    from cram_teleop.control.config import ControllerConfig
    from cram_teleop.control.controller import Controller, MeasuredState, TickInputs
    from cram_teleop.core.inputs import parse_pose
    from cram_teleop.core.robot import load_robot

    robot = load_robot()
    q_hold = np.asarray(q_hold, dtype=float)
    ctrl = Controller(robot, ControllerConfig.from_robot(robot, rate_hz=rate_hz), q_hold)
    dt = 1.0 / rate_hz
    t, seq = 0.0, 0
    status = None
    for seq in range(int(0.5 / dt)):
        t += dt
        state = MeasuredState(q_hold, seq, t)
        _, status = ctrl.tick(t, TickInputs(measured=state, drive_alive=True), detail=False)
    if status is None or not status.enabled:
        raise SystemExit("the offline controller did not enable")
    t += dt
    inputs = TickInputs(
        target=(parse_pose(goal_m, wxyz), t, "bench"),
        measured=MeasuredState(q_hold, seq + 1, t),
        drive_alive=True,
    )
    cmd, _ = ctrl.tick(t, inputs, detail=False)
    d0 = np.linalg.norm(robot.fk(q_hold)[:3, 3] - goal_m)
    d1 = np.linalg.norm(robot.fk(cmd.position)[:3, 3] - goal_m)
    return float(d0 - d1)


SETTLED_ERROR_M = 1e-6  # a hold counts as settled once the position error is below this


def wait_settled(client: ControllerClient, position_m: np.ndarray, timeout: float = 5.0):
    """Wait for a status that holds the target at `position_m` (3,) within SETTLED_ERROR_M.

    The status must name that target: right after `send_target` the newest status may still
    be the previous target's CONVERGED, and the arm then is still on its way. CONVERGED alone
    (within the controller's convergence tolerance, sub-millimetre) is not enough either: the
    arm still creeps toward the target then. Returns the status, or None on timeout.
    """

    def settled(s: dict) -> bool:
        target = s.get("target")
        return (
            target is not None
            and np.allclose(target["position"], position_m, rtol=0.0, atol=1e-12)
            and s["error_position"] is not None
            and s["error_position"] <= SETTLED_ERROR_M
        )

    return client.wait_status(settled, timeout)


def order_stat(values_s: list[float], pct: float) -> float:
    """Percentile [ms] by the nearest rank above (a timed-out trial, inf, stays inf)."""
    return 1e3 * float(np.percentile(np.array(values_s), pct, method="higher"))


def latency(
    client: ControllerClient, bus: JointBus, trials: int, controls: int, rate_hz: float
) -> dict:
    """Target -> first command moving toward it, and the control with no target sent.

    Each trial: settle on p0 + offset (`wait_settled`), arm the watch for p0 - offset, send
    p0 - offset (a 2 cm step), wait up to LATENCY_TIMEOUT_S. Every trial is kept: one without a moving
    command in time counts as a timeout (inf in the percentiles). Each control trial
    prepares the same way and arms the same watch, but sends nothing: the watch must not fire
    within CONTROL_WINDOW_S.
    """
    watch = CommandWatch(bus)
    go_bent(client)
    st = client.status
    p0 = np.array(st["ee"]["position"])
    wxyz = st["ee"]["wxyz"]
    lat, lat_stamp, unconverged, thresholds = [], [], 0, []
    ctrl_progress, ctrl_nonzero = 0, []
    for k in range(trials + controls):
        control = k >= trials
        offset = np.array([0.0, 0.01 if k % 2 else -0.01, 0.0])
        old, new = p0 + offset, p0 - offset
        client.send_target({"position": old.tolist(), "wxyz": wxyz}, "bench")
        unconverged += wait_settled(client, old) is None
        time.sleep(0.05)
        q_hold = client.status["q_command"]
        threshold = 0.5 * expected_first_progress(q_hold, new, wxyz, rate_hz)
        thresholds.append(threshold)
        watch.arm(new, threshold)
        t0 = time.time_ns()
        if not control:
            client.send_target({"position": new.tolist(), "wxyz": wxyz}, "bench")
        watch.fired.wait(CONTROL_WINDOW_S if control else LATENCY_TIMEOUT_S)
        if control:
            time.sleep(max(0.0, CONTROL_WINDOW_S - 1e-9 * (time.time_ns() - t0)))
        watch.disarm()
        fired = watch.first_progress_ns
        if control:
            ctrl_progress += fired is not None
            if watch.first_nonzero_ns is not None:
                ctrl_nonzero.append(1e-9 * (watch.first_nonzero_ns - t0))
        else:
            lat.append(math.inf if fired is None else 1e-9 * (fired[1] - t0))
            lat_stamp.append(math.inf if fired is None else 1e-9 * (fired[0] - t0))
    timed = [x for x in lat if math.isfinite(x)]
    return {
        "n": len(lat),
        "timeouts": len(lat) - len(timed),
        "unconverged": unconverged,
        "stamp_p50_ms": order_stat(lat_stamp, 50),
        "stamp_p99_ms": order_stat(lat_stamp, 99),
        "p50_ms": order_stat(lat, 50),
        "p99_ms": order_stat(lat, 99),
        "max_ms": 1e3 * max(lat),
        "threshold_um": (1e6 * min(thresholds), 1e6 * max(thresholds)),
        "controls": controls,
        "control_fired": ctrl_progress,
        "control_nonzero": ctrl_nonzero,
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


def spawn_serve(api_port: int, viser_port: int, zenoh_port: int, token: str, *extra: str):
    """`serve --with-drive-sim` with the scene, on loopback ports; this environment."""
    return spawn(
        "serve",
        "--with-drive-sim",
        "--api-port",
        str(api_port),
        "--viser-port",
        str(viser_port),
        "--zenoh-listen",
        f"tcp/127.0.0.1:{zenoh_port}",
        f"--token={token}",
        *extra,
        env=dict(os.environ),
    )


def start_load(api_port: int, viser_port: int, token: str, seconds: float, browsers: int = 3):
    """`browsers` headless Chromium clients on the scene and ~200 req/s on the API."""
    import httpx
    from playwright.sync_api import sync_playwright

    stop = threading.Event()
    opened: list = []  # the pages that loaded the scene (`stop.opened`)
    errors: list[str] = []  # why a page did not load (`stop.errors`)
    stop.opened, stop.errors = opened, errors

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

    def open_browsers():
        with sync_playwright() as p:
            b = launch_chromium(p)
            pages = [b.new_page() for _ in range(browsers)]
            for page in pages:
                for attempt in range(20):  # the scene's port may open after the controller
                    try:
                        page.goto(f"http://127.0.0.1:{viser_port}")
                        break
                    except Exception as e:  # playwright's Error: refused while not up yet
                        errors.append(str(e).splitlines()[0])
                        if attempt == 19 or stop.is_set():
                            raise
                        time.sleep(1.0)
                opened.append(page)
            while not stop.is_set():
                time.sleep(0.2)
            b.close()

    threads = [
        threading.Thread(target=api_load, daemon=True),
        threading.Thread(target=open_browsers, daemon=True),
    ]
    for t in threads:
        t.start()
    return stop, threads


def run_rate(rate: int, seconds: float, trials: int, controls: int, results: dict) -> bool:
    """Controller + drive at `rate`: idle and tracking rows (and, at 500 Hz, the latency
    trials and the tracking error into `results`). False if they did not come up in 60 s."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    ctrl = spawn("controller", "--zenoh-listen", ep, "--rate-hz", str(rate))
    drive = spawn("drive-sim", "--zenoh-connect", ep)
    try:
        with open_session("peer", [], [ep]) as session:
            client = ControllerClient(session, "cram")
            bus = JointBus(session, "cram", 12)
            if client.wait_status(lambda s: s["drive_connected"] and s["enabled"], 60) is None:
                bus.close()
                client.close()
                return False
            idle = sample_loop(client, seconds)
            print(
                f"| {rate} Hz, idle | {idle['rate_hz']:.1f} | {idle['median_ms']:.3f} | {idle['p99_ms']:.3f} | {idle['max_ms']:.3f} |"
            )
            if rate == 500:
                results["latency"] = latency(client, bus, trials, controls, rate)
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
            return True
    finally:
        for p in (drive, ctrl):
            p.terminate()
            p.wait(5)


def fmt_ms(value_ms: float) -> str:
    return f"{value_ms:.2f} ms" if math.isfinite(value_ms) else "timeout"


def run_load(seconds: float, env: str | None, rate: int = 500) -> dict:
    """serve at `rate` Hz, recording on (with `--environment env` if given): its loop at rest,
    then under three browsers on the scene and ~200 requests/s on the API. Returns the loaded
    phase's statistics."""
    token = "benchtoken123"
    api, viser, zport = free_port(), free_port(), free_port()
    extra = ("--environment", env) if env else ()
    data = tempfile.mkdtemp(prefix="bench-loop-")  # the recording, removed afterwards
    serve = spawn_serve(
        api, viser, zport, token, "--rate-hz", str(rate), "--data-dir", data, *extra
    )
    where = f", in {os.path.basename(env)}" if env else ""
    try:
        with open_session("peer", [], [f"tcp/127.0.0.1:{zport}"]) as session:
            client = ControllerClient(session, "cram")
            up = client.wait_status(lambda s: s["drive_connected"] and s["enabled"], 60)
            for _ in range(3):  # a host pause beyond the drive timeout at start: DRIVE_LOST,
                if up is not None:  # which waits for an explicit enable
                    break
                client.enable("bench")
                up = client.wait_status(lambda s: s["drive_connected"] and s["enabled"], 10)
            if up is None:
                raise SystemExit(f"serve did not start: {client.status}")
            st0 = steal_ticks()
            base = sample_loop(client, seconds)
            base["steal"] = steal_share(st0, steal_ticks())
            print(
                f"| {rate} Hz, serve with scene, recording, no clients{where}, steal {base['steal']:.1f} % | {base['rate_hz']:.1f} | {base['median_ms']:.3f} | {base['p99_ms']:.3f} | {base['max_ms']:.3f} |"
            )
            stop, threads = start_load(api, viser, token, seconds)
            ready = time.monotonic() + 90  # Chromium can take tens of seconds to start here
            while len(stop.opened) < 3 and time.monotonic() < ready:
                time.sleep(0.2)
            time.sleep(3)
            st0 = steal_ticks()
            loaded = sample_loop(client, seconds)
            loaded["steal"] = steal_share(st0, steal_ticks())
            loaded["browsers"] = len(stop.opened)
            stop.set()
            if loaded["browsers"] < 3:  # said in the row and in the summary: not the full load
                print(
                    f"only {loaded['browsers']} of 3 browsers loaded the scene in time "
                    f"({len(stop.errors)} failed attempts, the last: {stop.errors[-1:]})"
                )
            print(
                f"| {rate} Hz, {loaded['browsers']} browsers + 200 req/s API + recording{where}, steal {loaded['steal']:.1f} % | {loaded['rate_hz']:.1f} | {loaded['median_ms']:.3f} | {loaded['p99_ms']:.3f} | {loaded['max_ms']:.3f} |"
            )
            for t in threads:
                t.join(10)
            client.close()
            recorded = sum(f.stat().st_size for f in Path(data).glob("**/*.mcap"))
            if not recorded:
                raise SystemExit("serve recorded nothing: the load was not the full load")
            return loaded
    finally:
        serve.terminate()
        serve.wait(10)
        shutil.rmtree(data, ignore_errors=True)


def main(
    seconds: float = 10.0,
    trials: int = 40,
    controls: int = 10,
    load: bool = False,
    environment: str | None = None,
    load_rates: tuple[int, ...] = (500,),
    load_runs: int = 1,
    skip_bare: bool = False,
) -> int:
    print(f"{os.cpu_count()} CPUs, load average at the start {os.getloadavg()[0]:.1f}\n")
    print("| case | rate [Hz] | median [ms] | p99 [ms] | max [ms] |")
    print("|---|---|---|---|---|")
    results = {}
    for rate in () if skip_bare else (500, 1000):
        for attempt in range(2):
            if run_rate(rate, seconds, trials, controls, results):
                break
            print(
                f"| {rate} Hz: controller/drive did not come up within 60 s (attempt {attempt + 1}) | | | | |"
            )
    if load:
        # with --environment: the same load on serve without it, then with it, in this run
        for run in range(load_runs):
            for rate in load_rates:
                for env in (None, environment) if environment else (None,):
                    r = run_load(seconds, env, rate)
                    results.setdefault("loaded", []).append((run + 1, rate, env, r))
        print(
            "\nloaded runs (worst 0.5 s sample of each): run, rate, p99 [ms], max [ms], the "
            "median over the samples of the p99 [ms] (each sample's p99 is over the "
            "controller's own window), and the share of the time the hypervisor stole "
            "(bench_host_pauses.py)"
        )
        for run, rate, env, r in results["loaded"]:
            where = f" in {os.path.basename(env)}" if env else ""
            print(
                f"  run {run}, {rate} Hz{where}: p99 {r['p99_ms']:.3f}, max {r['max_ms']:.3f}, "
                f"median sample's p99 {r['p99_median_ms']:.3f}, steal {r['steal']:.1f} %, "
                f"{r['browsers']} of 3 browsers"
            )
    if skip_bare:
        print(f"{os.cpu_count()} CPUs, load average at the end {os.getloadavg()[0]:.1f}")
        return 0
    if "latency" not in results:
        raise SystemExit("the 500 Hz controller/drive never came up: no latency trials")
    lat = results["latency"]
    lo, hi = lat["threshold_um"]
    print(
        f"\ntarget -> first command moving the commanded EE toward it (FK of the command, "
        f"received by another process), 500 Hz, {lat['n']} trials of a 2 cm step, every trial kept: "
        f"{lat['n'] - lat['timeouts']} timed, {lat['timeouts']} timed out (> {1e3 * LATENCY_TIMEOUT_S:.0f} ms), "
        f"{lat['unconverged']} not settled (error > {1e6 * SETTLED_ERROR_M:.0f} um) before the step; "
        f"p50 {fmt_ms(lat['p50_ms'])}, p99 {fmt_ms(lat['p99_ms'])}, max {fmt_ms(lat['max_ms'])} "
        f"(target: <= 2 + 1 = 3 ms); threshold: half the expected first step, {lo:.2f}-{hi:.2f} um; "
        f"that command's own stamp (controller's clock at send): p50 {fmt_ms(lat['stamp_p50_ms'])}, "
        f"p99 {fmt_ms(lat['stamp_p99_ms'])}"
    )
    nz = lat["control_nonzero"]
    nz_text = f", after p50 {1e3 * float(np.median(nz)):.2f} ms" if nz else ""
    print(
        f"control, watch armed and NO target sent, {lat['controls']} trials of "
        f"{1e3 * CONTROL_WINDOW_S:.0f} ms: fired {lat['control_fired']} of {lat['controls']} "
        f"({'FAILED: the latency above means nothing' if lat['control_fired'] else 'passed'}); "
        f"the former criterion (any non-zero velocity) fired {len(nz)} of {lat['controls']}{nz_text}"
    )
    tr = results["tracking"]
    print(
        f"drive tracking during a sweep: prismatic p99 {tr['prismatic_mm_p99']:.2f} mm, "
        f"revolute p99 {tr['revolute_deg_p99']:.3f} deg, max {tr['revolute_deg_max']:.3f} deg"
    )
    print(f"{os.cpu_count()} CPUs, load average at the end {os.getloadavg()[0]:.1f}")
    return 1 if lat["control_fired"] else 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--trials", type=int, default=40)
    parser.add_argument(
        "--controls", type=int, default=10, help="control trials: armed, no target sent"
    )
    parser.add_argument(
        "--load", action="store_true", help="also run serve under browser + API load"
    )
    parser.add_argument(
        "--environment",
        metavar="FILE",
        help="with --load: the load run again with serve --environment FILE, in the same run",
    )
    parser.add_argument(
        "--load-rates",
        default="500",
        help="with --load: the control rates [Hz] of the loaded serve, comma-separated",
    )
    parser.add_argument(
        "--load-runs", type=int, default=1, help="with --load: repeat the loaded runs N times"
    )
    parser.add_argument(
        "--load-only",
        action="store_true",
        help="with --load: skip the bare controller + drive rows and the latency trials",
    )
    a = parser.parse_args()
    rates = tuple(int(r) for r in a.load_rates.split(","))
    raise SystemExit(
        main(
            a.seconds,
            a.trials,
            a.controls,
            a.load,
            a.environment,
            rates,
            a.load_runs,
            a.load_only,
        )
    )
