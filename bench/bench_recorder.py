"""Recording cost: CPU per tick and bytes per tick of format 2 (JSON) and format 4 (protobuf).

Runs the real controller and loop in simulated time against the drive model and keeps every
tick's (command, status, inputs), as the recorder's tick hook receives them: once with the arm
moving all the time (a new target every second, back and forth) and once at rest. Then feeds
the same ticks to a `SessionRecorder` of each encoding, in this thread: per tick, the CPU time
(`time.thread_time_ns`) of `on_tick` (the loop thread's part) plus the writer's `_write_item`
(serialise, add to the chunk, compress the chunk when it closes) plus, every 0.25 s of ticks,
the statistics message and flush the writer thread does (format 4 encodes and writes its
ticks there, all at once: its median is the queueing alone and its mean is the figure). That
is all the recorder costs the controller process per tick. Bytes: the file's size after its
summary, per tick and per hour at the session's rate.

`--variants` adds format 4 with parts of it undone, to show what each saves: "command every
tick" (the command written on every tick, as format 3 did; the prediction kept) and "no
prediction" (a key tick every tick: the time and measured position as doubles, as format 3
wrote them; the command still only on status ticks).

`--process` adds format 4 through `RecorderProcess` (the encoding and writing in a recorder
process): the CPU per tick is `on_tick`'s (the queue) plus, every 20 ms of ticks, its sender
thread's `drain` (frame the queued ticks, one pipe write): all it costs the controller
process; no tick may be dropped (a line says so if
any was). Its bytes are those of the recorder process's file. `--paced` feeds every row's
ticks at the session's rate (time.sleep after each, as the loop does; the caches are then
as cold as live), back to back without it.

    python bench/bench_recorder.py [--ticks 5000] [--repeats 3] [--variants] [--process]
        [--paced]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "server"))

from cram_teleop.adapters.recorder import SessionRecorder, robot_info
from cram_teleop.adapters.recorder_proc import RecorderProcess
from cram_teleop.adapters.recording_channels import TickEncoder
from cram_teleop.adapters.recording_format import floats
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller
from cram_teleop.control.loop import ControlLoop
from cram_teleop.core.drive_model import DriveModel
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz

HOME = np.array([0.65, 0.51, -0.54, -0.3, 0.67, -0.84, 0.74, -0.89, 0.01, -0.54, -0.3, 0.34])


class _Sink:
    def publish_command(self, position, velocity, flags) -> None:
        pass


def session(robot, ticks: int, moving: bool):
    """(controller, [(cmd, status, inputs)] of every tick) of a simulated session."""
    from cram_teleop.core.inputs import parse_pose

    config = ControllerConfig.from_robot(robot)
    ctrl = Controller(robot, config, HOME)
    clock = {"t": 0.0}
    loop = ControlLoop(ctrl, _Sink(), clock=lambda: clock["t"])
    items = []
    loop.add_tick_hook(lambda c, s, i: items.append((c, s, i)))
    drive = DriveModel(robot.limits, HOME)
    T = robot.fk(HOME)
    wxyz = matrix_to_wxyz(T[:3, :3])
    targets = [parse_pose(T[:3, 3] + d, wxyz) for d in ([0.06, -0.04, 0.03], [-0.05, 0.04, -0.02])]
    loop.submit_measured(drive.position, 0)
    every = round(config.rate_hz)  # a new target every second
    for k in range(1, ticks + 1):
        clock["t"] = k * config.dt
        if moving and k >= 200 and k % every == 0:
            loop.submit_target(targets[(k // every) % 2], "bench")
        cmd, _ = loop.step_once()
        s = drive.step(config.dt, cmd.position, enabled=cmd.enabled, stop=cmd.stop_latched)
        loop.submit_measured(s.position, k)
    return ctrl, items, config.rate_hz


class _CommandEveryTick(TickEncoder):
    def encode_batch(self, ticks):
        return super().encode_batch([(*t[:4], True) for t in ticks])


class _NoPrediction(TickEncoder):
    def encode_batch(self, ticks):
        out = []
        for t in ticks:
            self.reset()
            out.append(self.encode(*t))
        return out


VARIANTS = {"command every tick": _CommandEveryTick, "no prediction": _NoPrediction}


def _pace(rate_hz: float, paced: bool):
    """A function to call after each tick: sleeps until the next tick time when `paced`."""
    if not paced:
        return lambda: None
    dt, t_next = 1.0 / rate_hz, [time.monotonic()]

    def wait() -> None:
        t_next[0] += dt
        pause = t_next[0] - time.monotonic()
        if pause > 0:
            time.sleep(pause)

    return wait


def measure(robot, ctrl, items, rate_hz: float, encoding: str, folder: Path, paced=False):
    """(per-tick CPU [µs] array, on_tick CPU [µs] array, file bytes)."""
    path = folder / "s.mcap"
    variant = VARIANTS.get(encoding)
    rec = SessionRecorder(
        path,
        ctrl,
        robot_info(robot, None, None),
        encoding="json" if encoding == "json" else "protobuf",
    )
    if variant is not None:
        rec._tick_encoder = variant(len(ctrl.q))
    rec._open(ctrl.config, floats(HOME), 0, 0.0)  # what start() does, without the thread
    flush_every = max(1, round(0.25 * rate_hz))  # the writer's flush interval
    cpu = np.empty(len(items))
    hook = np.empty(len(items))
    now = time.thread_time_ns
    wait = _pace(rate_hz, paced)
    for k, (cmd, status, inputs) in enumerate(items):
        t0 = now()
        rec.on_tick(cmd, status, inputs)
        t1 = now()
        while rec._queue:
            rec._write_item(rec._queue.popleft())
        if (k + 1) % flush_every == 0:
            rec._write_stats()
        t2 = now()
        cpu[k], hook[k] = (t2 - t0) / 1e3, (t1 - t0) / 1e3
        wait()
    rec._closed = True
    rec._finish_file()
    return cpu, hook, path.stat().st_size


def measure_process(robot, ctrl, items, rate_hz: float, folder: Path, paced=False):
    """`measure` of `RecorderProcess`: (per-tick CPU [µs] array, on_tick CPU [µs] array, file
    bytes). Its sender thread's work (`drain`: frame the queued ticks, write the pipe) is
    done here every 10 ticks (20 ms at 500 Hz, as the thread wakes), its CPU counted in
    that tick's. Unpaced, the queue holds every tick (the recorder process cannot keep up
    with ticks fed as fast as this; it writes them all after)."""
    path = folder / "s.mcap"
    info = robot_info(robot, None, None)
    rec = RecorderProcess(path, ctrl, info, clock=lambda: 0.0, queue_ticks=2 * len(items))
    rec.start(thread=False)
    time.sleep(3.0)  # the recorder process started (imports, robot), as live before ticks
    cpu = np.empty(len(items))
    hook = np.empty(len(items))
    now = time.thread_time_ns
    wait = _pace(rate_hz, paced)
    every = max(1, round(0.02 * rate_hz))
    for k, (cmd, status, inputs) in enumerate(items):
        t0 = now()
        rec.on_tick(cmd, status, inputs)
        t1 = now()
        if (k + 1) % every == 0:
            rec.drain()
        t2 = now()
        cpu[k], hook[k] = (t2 - t0) / 1e3, (t1 - t0) / 1e3
        wait()
    rec.close(timeout_s=300)
    if rec.dropped_ticks:
        print(f"# recorder process: {rec.dropped_ticks} ticks dropped")
    return cpu, hook, path.stat().st_size


def main(
    ticks: int = 5000,
    repeats: int = 3,
    variants: bool = False,
    process: bool = False,
    paced: bool = False,
) -> None:
    robot = load_robot()
    import mcap

    print(
        f"# {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"mcap {getattr(mcap, '__version__', '?')}, load average at the start "
        f"{os.getloadavg()[0]:.1f}"
    )
    print(
        f"# {ticks} ticks per session, {repeats} repeats, "
        f"{'paced at the rate' if paced else 'back to back'}; CPU per tick [µs] of the recorder"
    )
    print(
        f"{'session':8} {'encoding':22} {'median':>7} {'p99':>7} {'mean':>7} "
        f"{'on_tick':>7} {'B/tick':>7} {'MB/h':>7}"
    )
    for moving in (True, False):
        ctrl, items, rate = session(robot, ticks, moving)
        rows = {}
        for _ in range(repeats):  # interleaved: both encodings see the same neighbours
            extra = (*(VARIANTS if variants else ()), *(("process",) if process else ()))
            for encoding in ("json", "protobuf", *extra):
                with tempfile.TemporaryDirectory() as d:
                    m = measure_process if encoding == "process" else measure
                    args = () if encoding == "process" else (encoding,)
                    rows.setdefault(encoding, []).append(
                        m(robot, ctrl, items, rate, *args, Path(d), paced=paced)
                    )
        for encoding, runs in rows.items():
            cpu = np.concatenate([r[0] for r in runs])
            hook = np.concatenate([r[1] for r in runs])
            size = statistics.median(r[2] for r in runs)
            label = {
                "json": "format 2 (JSON)",
                "protobuf": "format 4 (protobuf)",
                "process": "format 4, rec. process",
            }.get(encoding, encoding)
            per_tick = size / ticks
            print(
                f"{'moving' if moving else 'at rest':8} {label:22} {np.median(cpu):7.1f} "
                f"{np.percentile(cpu, 99):7.1f} {cpu.mean():7.1f} {np.median(hook):7.2f} "
                f"{per_tick:7.0f} {per_tick * rate * 3600 / 1e6:7.0f}"
            )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--variants", action="store_true", help="format 4 with parts undone")
    parser.add_argument("--process", action="store_true", help="format 4, recorder process")
    parser.add_argument("--paced", action="store_true", help="every row at the session's rate")
    a = parser.parse_args()
    main(a.ticks, a.repeats, a.variants, a.process, a.paced)
