"""The simulated CRAM drive: joint commands in over Zenoh, joint states out at a fixed rate.

Run it as `cram-teleop drive-sim` or `python -m cram_teleop.app.drive_sim`. It joins the bus
in the drive role (peer mode by default: it connects to the server's `tcp/127.0.0.1:7447`),
with a short Zenoh lease (500 ms) so the server notices within about that time when the
drive dies, declares `cram/<id>/alive/drive`, and then, every tick (500 Hz by default):

1. takes the newest command from a one-slot mailbox (the Zenoh callback only decodes and
   puts it there; older ones not yet taken are overwritten);
2. steps `core.drive_model.DriveModel` (lag servo, limits, watchdog, stop latch, command
   rejection) by the measured wall time since the previous tick;
3. publishes the joint state with the drive's flags and the seq of the last command applied.

Ticks run on absolute `time.perf_counter` deadlines (no drift); a late tick does not cause a
burst: missed deadlines are skipped and counted. SIGINT/SIGTERM stop the loop; the bus and
session are closed in reverse order of opening. Exit status: 0 after a clean stop, 2 for bad
settings, 1 when the session cannot be opened (in client mode: no router reachable at start;
in peer mode the drive waits for the server instead).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Sequence

import numpy as np

from cram_teleop.adapters.wire import Flags
from cram_teleop.app.settings import (
    DriveSimSettings,
    add_zenoh_arguments,
    settings_from_args,
)
from cram_teleop.app.signals import stop_on_signals
from cram_teleop.control.loop import Mailbox, try_realtime_priority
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
        "--initial-q",
        default=sup,
        metavar="Q1,...,Q12",
        help="start-up joint positions [m, rad], comma-separated "
        "(default: the straight pose 0.65,0,...,0)",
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
    period = 1.0 / settings.rate_hz
    last_applied = 0
    ticks = skipped = 0
    status = (False, False, False)
    t_prev = time.perf_counter()
    deadline = t_prev + period
    while not stop.is_set():
        delay = deadline - time.perf_counter()
        if delay > 0 and stop.wait(delay):
            break
        now = time.perf_counter()
        dt = max(now - t_prev, 1e-6)  # wall time: a stalled drive's watchdog still counts
        t_prev = now

        command = mailbox.take()
        if command is None:
            sample = model.step(dt)
        else:
            sample = model.step(
                dt,
                command.position,
                command_velocity=command.velocity,
                enabled=bool(command.flags & Flags.ENABLED),
                stop=bool(command.flags & Flags.STOP_LATCHED),
            )
            if model.last_command_accepted:
                last_applied = command.seq
        bus.publish_state(sample.position, sample.velocity, _flags(model), last_applied)
        ticks += 1

        new_status = (model.watchdog_stop, model.stop_latched, model.command_rejected)
        if new_status != status:
            _log_status(status, new_status, model)
            status = new_status

        deadline += period
        late = time.perf_counter() - deadline
        if late > period:  # missed whole periods: skip them (no burst), keep the phase
            missed = int(late // period)
            deadline += missed * period
            skipped += missed
    log.info(
        "stopped after %d ticks (%d skipped deadlines, %d commands overwritten, "
        "%d malformed payloads dropped)",
        ticks,
        skipped,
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
    try:
        settings = settings_from_args(DriveSimSettings, args)
    except CramError as exc:
        print(f"drive-sim: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=settings.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    # Imported here, not at module level: the CLI imports this module to build its parser,
    # and `import cram_teleop.cli` must not load zenoh or pinocchio.
    from cram_teleop.adapters.bus import BusError, JointBus, open_session
    from cram_teleop.core.robot import load_robot

    robot = load_robot()
    try:
        model = DriveModel(
            robot.limits,
            np.asarray(settings.initial_q, dtype=float),
            settings.time_constant_s,
            settings.watchdog_s,
        )
    except CramError as exc:
        log.error("bad --initial-q: %s", exc)
        return 2

    stop = threading.Event()
    restore = stop_on_signals(stop)
    # Before the session opens, so Zenoh's threads inherit it: the simulated drive keeps its
    # rate on a busy machine (falls back with a warning where refused).
    try_realtime_priority()
    try:
        log.info(
            "opening zenoh %s session: listen %s, connect %s",
            settings.zenoh_mode,
            settings.zenoh_listen,
            settings.zenoh_connect,
        )
        with (
            open_session(
                settings.zenoh_mode,
                settings.zenoh_listen,
                settings.zenoh_connect,
                settings.zenoh_config,
                settings.lease_ms,
            ) as session,
            JointBus(session, settings.robot_id, robot.n) as bus,
        ):
            mailbox: Mailbox = Mailbox()
            bus.on_command(mailbox.put)
            bus.watch_alive(
                "server", lambda alive: log.info("server %s", "up" if alive else "gone")
            )
            bus.declare_alive("drive")
            log.info(
                "drive %r: %d joints at %g Hz, tau %g s, watchdog %g s",
                settings.robot_id,
                robot.n,
                settings.rate_hz,
                settings.time_constant_s,
                settings.watchdog_s,
            )
            _loop(settings, model, bus, mailbox, stop)
    except BusError as exc:
        log.error("%s", exc)
        return 1
    finally:
        restore()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m cram_teleop.app.drive_sim [flags]`."""
    parser = argparse.ArgumentParser(prog="drive-sim", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
