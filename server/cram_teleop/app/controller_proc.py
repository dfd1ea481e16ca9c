"""The controller process: the fixed-rate loop, the joint bus and the controller endpoint.

Started and supervised by `cram-teleop serve`; can also run alone (`cram-teleop controller`),
for example on the robot's computer while the web side runs elsewhere. Wiring and lifetime
only, inside the process harness (`app.harness`: settings, logging, signals, real-time
priority, session): declare, start the loop; stop in reverse.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from typing import NamedTuple

import numpy as np

from cram_teleop.adapters.bus import JointBus
from cram_teleop.adapters.ctrl_bus import ControllerEndpoint
from cram_teleop.app.flags import add_controller_arguments
from cram_teleop.app.harness import freeze_startup_heap, join_bus, run_process
from cram_teleop.app.settings import ControllerSettings, settings_from_args
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller
from cram_teleop.control.loop import ControlLoop
from cram_teleop.control.transitions import TransitionKind
from cram_teleop.core.collision import (
    CollisionChecker,
    StartInCollision,
    load_environment,
    parse_environment,
)
from cram_teleop.core.robot import Robot, load_robot
from cram_teleop.errors import CramError, InvalidInput

log = logging.getLogger("cram_teleop.controller")

GIL_SWITCH_INTERVAL_S = 0.0002


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_controller_arguments(parser)
    parser.add_argument(
        "--restarted",
        action="store_true",
        default=argparse.SUPPRESS,
        help="this start replaces a controller that died (serve's supervisor passes it): "
        "start with the stop latched, no enable on connect",
    )


def load_checker(settings: ControllerSettings, robot: Robot) -> CollisionChecker | None:
    """The pairs of `robot` and `settings.environment` (None without an environment).

    Raises:
        InvalidInput: the file cannot be read or is no valid environment (malformed URDF, a
            missing mesh, a non-finite or non-positive size, ...); the message names the
            file and the problem.
    """
    path = settings.environment
    if path is None:
        return None
    try:
        return CollisionChecker(robot, load_environment(path), urdf_path=settings.urdf)
    except CramError as exc:
        raise InvalidInput(f"--environment {path}: {exc}") from exc


def checker_builder(settings: ControllerSettings):
    """`build(urdf_text)`: the checker of an environment sent over the bus (None: no
    environment), primitives only, on a robot of its own (built in the endpoint's worker
    thread, never sharing the loop's Pinocchio data).

    Raises (from the returned function):
        InvalidInput: the text is no valid environment, or it overlaps the rail.
    """

    def build(urdf: str | None) -> CollisionChecker | None:
        if urdf is None:
            return None
        environment = parse_environment(urdf, source="environment", allow_meshes=False)
        robot = load_robot(settings.urdf, settings.ee_frame) if settings.urdf else load_robot()
        return CollisionChecker(robot, environment, urdf_path=settings.urdf)

    return build


def build_controller(settings: ControllerSettings) -> Controller:
    """The controller for `settings` (CRAM unless a URDF is configured).

    Raises:
        InvalidInput: a bad environment file, or a start configuration in collision with it
            (nearer than the security distance); the message names the file and the problem.
    """
    robot = load_robot(settings.urdf, settings.ee_frame) if settings.urdf else load_robot()
    config = ControllerConfig.from_robot(
        robot,
        rate_hz=settings.rate_hz,
        ee_speed_cap=settings.ee_speed_cap,
        ee_angular_speed_cap=settings.ee_angular_speed_cap,
        security_distance_floor_m=settings.security_distance_floor_m,
    )
    q0 = np.asarray(settings.initial_q, dtype=float)
    checker = load_checker(settings, robot)
    try:
        return Controller(
            robot,
            config,
            q0,
            enable_on_connect=settings.enable_on_connect and not settings.restarted,
            stopped=settings.restarted,
            checker=checker,
        )
    except StartInCollision as exc:
        raise InvalidInput(f"--environment {settings.environment}: {exc}") from exc


class Prepared(NamedTuple):
    """What the controller process checks before it starts (a failure exits with 2)."""

    settings: ControllerSettings
    controller: Controller


def prepare(settings: ControllerSettings) -> Prepared:
    """The settings and the controller they build (the environment loaded and checked)."""
    return Prepared(settings, build_controller(settings))


def start_recorder(settings: ControllerSettings, controller: Controller):
    """A started recorder writing a new file in `settings.data_dir`: a `RecorderProcess`
    (the encoding and writing in a process of its own), or with `record_process` false a
    `SessionRecorder` (in a writer thread of this process)."""
    from cram_teleop.adapters.recorder import MIB, SessionRecorder, new_session_path, robot_info
    from cram_teleop.adapters.recorder_proc import RecorderProcess

    path = new_session_path(settings.data_dir)
    info = robot_info(controller.robot, settings.urdf, settings.ee_frame)
    cls = RecorderProcess if settings.record_process else SessionRecorder
    recorder = cls(
        path,
        controller,
        info,
        notes={"robot_id": settings.robot_id},
        max_file_bytes=round(settings.record_max_file_mib * MIB),
        max_total_bytes=round(settings.record_max_total_mib * MIB),
    )
    log.info(
        "recording the session to %s (%s)",
        path,
        "in a recorder process" if settings.record_process else "in process",
    )
    return recorder.start()


def start_reason(settings: ControllerSettings) -> str:
    """How this controller starts, in words (logged and recorded)."""
    if settings.restarted:
        return "restarted after the previous controller died: stopped until an explicit enable"
    if settings.enable_on_connect:
        return "first start: enables when the drive is first seen (enable_on_connect)"
    return "first start: waits for an explicit enable"


def serve_controller(
    settings: ControllerSettings,
    stop: threading.Event,
    ready=None,
    controller: Controller | None = None,
) -> int:
    """Run the controller (built from `settings` when None) until `stop` is set. Returns an
    exit code."""
    if controller is None:
        controller = build_controller(settings)
    n = controller.robot.n
    # Other threads (Zenoh callbacks, the recorder's writer) hold the GIL for at most this
    # long before the loop thread can take it back (CPython's default is 5 ms).
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    with join_bus(settings, realtime=settings.realtime) as session:
        bus = JointBus(session, settings.robot_id, n)
        loop = ControlLoop(
            controller,
            bus,
            status_every=max(1, round(settings.rate_hz / settings.status_rate_hz)),
        )
        endpoint = ControllerEndpoint(
            session, settings.robot_id, loop, n, build_checker=checker_builder(settings)
        )
        loop.add_status_sink(endpoint)

        def on_state(state, source) -> None:  # zenoh thread: validate, hand over only
            loop.submit_measured(
                state.position, state.seq, state.flags, velocity=state.velocity, source=source
            )

        def on_drive_alive(alive: bool) -> None:  # zenoh thread: hand over only
            log.info("the drive's liveliness token %s", "appeared" if alive else "vanished")
            loop.submit_drive_alive(alive)

        bus.on_state(on_state, with_source=True)
        bus.watch_alive("drive", on_drive_alive)
        bus.declare_alive("server")
        recorder = start_recorder(settings, controller) if settings.record else None
        if recorder is not None:
            loop.add_tick_hook(recorder.on_tick)
            loop.add_transition_sink(recorder.on_transition)
        loop.note(TransitionKind.CONTROLLER_START, start_reason(settings))
        if settings.environment is not None:
            log.info("environment %s: clearance constraint on", settings.environment)
        log.debug("froze %d start-up objects", freeze_startup_heap())
        loop.start()
        log.info(
            "controller running at %.0f Hz, robot id %r, zenoh %s listen=%s connect=%s",
            settings.rate_hz,
            settings.robot_id,
            settings.zenoh_mode,
            settings.zenoh_listen,
            settings.zenoh_connect,
        )
        if ready is not None:
            ready()
        try:
            while not stop.wait(1.0):
                stats = loop.stats()
                log.debug(
                    "rate %.1f Hz, p99 period error %.3f ms",
                    stats.rate_hz,
                    stats.period_error_p99_s * 1e3,
                )
        finally:
            loop.stop()
            if recorder is not None:
                recorder.close()
            endpoint.close()
            bus.close()
    return 0


def run(args: argparse.Namespace) -> int:
    """`cram-teleop controller`: 0 after a clean stop, 2 for bad settings (a bad environment
    or a start in collision included), 1 when the session cannot be opened."""
    return run_process(
        "controller",
        lambda: prepare(settings_from_args(ControllerSettings, args)),
        lambda p, stop: serve_controller(p.settings, stop, controller=p.controller),
        log_level=lambda p: p.settings.log_level,
    )
