"""The simulated CRAM drive: joint commands in over Zenoh, joint states out at a fixed rate.

Run it as `cram-teleop drive-sim` or `python -m cram_teleop.app.drive_sim`. It simulates
CRAM, or the robot of `--urdf` (its joints and limits; `serve --urdf` passes the same robot
to the controller and to this drive). It joins the bus in the drive role (peer mode by
default: it connects to the server's `tcp/127.0.0.1:7447`), with a short Zenoh lease
(500 ms) so the server notices within about that time when the drive dies, declares
`cram/<id>/alive/drive`, and then, every tick (500 Hz by default):

1. takes the newest command from a one-slot mailbox (the Zenoh callback only decodes and
   puts it there; older ones not yet taken are overwritten);
2. steps `core.drive_model.DriveModel` (lag servo, limits, watchdog, stop latch, command
   rejection) by the measured wall time since the previous tick;
3. publishes the joint state with the drive's flags and the seq of the last command applied.

Ticks run on `control.rate.FixedRate`, the control loop's schedule: absolute
`time.perf_counter` deadlines (no drift), deadlines missed by up to `CATCH_UP_S` caught up
back to back, a longer stall re-phased (no burst); late ticks are counted. Each tick steps
the model by the wall time since the previous one, so the simulated physics keeps the wall
clock whichever ticks ran late. The process runs in `app.harness`: SIGINT/SIGTERM stop the
loop; the bus and session are closed in reverse order of opening. Exit status: 0 after a
clean stop, 2 for bad settings (a `--initial-q` that does not fit the robot included), 1 when
the session cannot be opened (in client mode: no router reachable at start; in peer mode the
drive waits for the server instead).
"""

from __future__ import annotations

import argparse
import logging
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cram_teleop.adapters.wire import Flags
from cram_teleop.app.harness import EXIT_BAD_SETTINGS, freeze_startup_heap, join_bus, run_process
from cram_teleop.app.settings import (
    DriveSimSettings,
    add_zenoh_arguments,
    settings_from_args,
)
from cram_teleop.control.loop import Mailbox
from cram_teleop.control.rate import OWN_STALL_PERIODS, FixedRate
from cram_teleop.core.drive_model import DriveModel
from cram_teleop.errors import CramError

log = logging.getLogger("cram_teleop.drive_sim")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the drive-sim flags (each absent flag leaves its setting to env/file/default)."""
    add_zenoh_arguments(parser)
    sup = argparse.SUPPRESS
    group = parser.add_argument_group("drive")
    group.add_argument("--rate-hz", type=float, default=sup, help="loop rate [Hz] (500)")
    group.add_argument(
        "--time-constant-s", type=float, default=sup, help="servo lag time constant [s] (0.02)"
    )
    group.add_argument(
        "--watchdog-s",
        type=float,
        default=sup,
        help="stop after this long without a valid command [s] (0.1)",
    )
    group.add_argument(
        "--lease-ms", type=int, default=sup, help="Zenoh lease of the drive's session [ms] (500)"
    )
    group.add_argument(
        "--urdf", type=Path, default=sup, help="robot URDF to simulate (default: CRAM)"
    )
    group.add_argument("--ee-frame", default=sup, help="end-effector frame of --urdf")
    group.add_argument(
        "--initial-q",
        default=sup,
        metavar="Q1,...,Qn",
        help="start-up joint positions [m, rad], comma-separated, or home (default, "
        "well-conditioned) or straight (the paper's singular start 0.65,0,...,0)",
    )
    group.add_argument(
        "--log-level",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        default=sup,
        help="logging level (INFO)",
    )


def _flags(model: DriveModel) -> int:
    flags = Flags.NONE
    if model.following:
        flags |= Flags.ENABLED
    if model.stop_latched:
        flags |= Flags.STOP_LATCHED
    if model.watchdog_stop:
        flags |= Flags.WATCHDOG_STOP
    if model.command_rejected:
        flags |= Flags.COMMAND_REJECTED
    return int(flags)


def _loop(
    settings: DriveSimSettings, model: DriveModel, bus, mailbox: Mailbox, stop: threading.Event
) -> None:
    """The fixed-rate drive loop; returns when `stop` is set."""
    # no catch-up: a late tick re-phases, so the state stream is never burst (its samples
    # are of the present; the physics integrates the wall-clock dt either way), and a burst
    # of states cannot overflow the bus' drop-on-congestion queue
    rate = FixedRate(1.0 / settings.rate_hz, catch_up_s=0.0)
    last_applied = 0
    status = (False, False, False)
    t_prev: float | None = None

    def tick(now: float) -> None:
        nonlocal last_applied, status, t_prev
        # wall time: the physics keeps the clock over late ticks; the watchdog counts the
        # drive's own running time (a gap beyond two periods is this process's own stall,
        # the commands sent meanwhile still in flight, as the controller counts its own)
        dt = 1e-6 if t_prev is None else max(now - t_prev, 1e-6)
        t_prev = now
        watchdog_dt = min(dt, OWN_STALL_PERIODS / settings.rate_hz)
        command = mailbox.take()
        if command is None:
            sample = model.step(dt, watchdog_dt=watchdog_dt)
        else:
            sample = model.step(
                dt,
                command.position,
                command_velocity=command.velocity,
                enabled=bool(command.flags & Flags.ENABLED),
                stop=bool(command.flags & Flags.STOP_LATCHED),
                watchdog_dt=watchdog_dt,
            )
            if model.last_command_accepted:
                last_applied = command.seq
        bus.publish_state(sample.position, sample.velocity, _flags(model), last_applied)
        new_status = (model.watchdog_stop, model.stop_latched, model.command_rejected)
        if new_status != status:
            _log_status(status, new_status, model)
            status = new_status

    log.debug("froze %d start-up objects", freeze_startup_heap())
    rate.run(tick, stop)
    log.info(
        "stopped after %d ticks (%d late, caught up or re-phased; %d commands overwritten, "
        "%d malformed payloads dropped)",
        rate.ticks,
        rate.late,
        mailbox.overwritten,
        bus.dropped,
    )


def _log_status(old: tuple, new: tuple, model: DriveModel) -> None:
    names = ("watchdog stop", "stop latched", "command rejected")
    for name, was, now in zip(names, old, new, strict=True):
        if now and not was:
            detail = f": {model.reject_reason}" if name == "command rejected" else ""
            log.warning("%s%s", name, detail)
        elif was and not now:
            log.info("%s cleared", name)


def run(args: argparse.Namespace) -> int:
    """Run the simulated drive until SIGINT/SIGTERM.

    Returns:
        0 on a clean stop, 2 for bad settings, 1 when the bus cannot be opened.
    """
    return run_process("drive-sim", lambda: settings_from_args(DriveSimSettings, args), serve_drive)


def serve_drive(settings: DriveSimSettings, stop: threading.Event) -> int:
    """Simulate the drive until `stop` is set. Returns an exit code.

    Raises:
        BusError: the session cannot be opened.
    """
    # Imported here, not at module level: the CLI imports this module to build its parser,
    # and `import cram_teleop.cli` must not load zenoh or pinocchio.
    from cram_teleop.adapters.bus import JointBus
    from cram_teleop.core.robot import load_robot

    try:
        robot = load_robot(settings.urdf, settings.ee_frame) if settings.urdf else load_robot()
        model = DriveModel(
            robot.limits,
            np.asarray(settings.initial_q, dtype=float),
            settings.time_constant_s,
            settings.watchdog_s,
        )
    except CramError as exc:
        log.error("bad robot or --initial-q: %s", exc)
        return EXIT_BAD_SETTINGS
    # join_bus asks for SCHED_FIFO before the session opens, so Zenoh's threads inherit it:
    # the simulated drive keeps its rate on a busy machine (falls back with a warning).
    with (
        join_bus(settings, realtime=settings.realtime, lease_ms=settings.lease_ms) as session,
        JointBus(session, settings.robot_id, robot.n) as bus,
    ):
        mailbox: Mailbox = Mailbox()
        bus.on_command(mailbox.put)
        bus.watch_alive("server", lambda alive: log.info("server %s", "up" if alive else "gone"))
        bus.declare_alive("drive")
        log.info(
            "drive %r: %d joints (%s) at %g Hz, tau %g s, watchdog %g s",
            settings.robot_id,
            robot.n,
            settings.urdf or "CRAM",
            settings.rate_hz,
            settings.time_constant_s,
            settings.watchdog_s,
        )
        _loop(settings, model, bus, mailbox, stop)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m cram_teleop.app.drive_sim [flags]`."""
    parser = argparse.ArgumentParser(prog="drive-sim", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
