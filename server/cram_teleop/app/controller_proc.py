"""The controller process: the fixed-rate loop, the joint bus and the controller endpoint.

Started and supervised by `cram-teleop serve`; can also run alone (`cram-teleop controller`),
for example on the robot's computer while the web side runs elsewhere. Wiring and lifetime
only: open the session, declare, start the loop; stop in reverse.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

import numpy as np

from cram_teleop.adapters.bus import JointBus, open_session
from cram_teleop.adapters.ctrl_bus import ControllerEndpoint
from cram_teleop.app.settings import (
    ControllerSettings,
    add_controller_arguments,
    settings_from_args,
)
from cram_teleop.app.signals import stop_on_signals
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller
from cram_teleop.control.loop import ControlLoop, try_realtime_priority
from cram_teleop.core.robot import load_robot

log = logging.getLogger("cram_teleop.controller")

GIL_SWITCH_INTERVAL_S = 0.0002


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_controller_arguments(parser)


def build_controller(settings: ControllerSettings) -> Controller:
    """The controller for `settings` (CRAM unless a URDF is configured)."""
    robot = load_robot(settings.urdf, settings.ee_frame) if settings.urdf else load_robot()
    config = ControllerConfig.from_robot(robot, rate_hz=settings.rate_hz)
    q0 = np.asarray(settings.initial_q, dtype=float)
    return Controller(robot, config, q0, enable_on_connect=settings.enable_on_connect)


def start_recorder(settings: ControllerSettings, controller: Controller):
    """A started `SessionRecorder` writing a new file in `settings.data_dir`."""
    from cram_teleop.adapters.recorder import SessionRecorder, new_session_path, robot_info

    path = new_session_path(settings.data_dir)
    info = robot_info(controller.robot, settings.urdf, settings.ee_frame)
    recorder = SessionRecorder(path, controller, info, notes={"robot_id": settings.robot_id})
    log.info("recording the session to %s", path)
    return recorder.start()


def serve_controller(settings: ControllerSettings, stop: threading.Event, ready=None) -> int:
    """Run the controller until `stop` is set. Returns an exit code."""
    controller = build_controller(settings)
    n = controller.robot.n
    # Other threads (Zenoh callbacks, the recorder's writer) hold the GIL for at most this
    # long before the loop thread can take it back (CPython's default is 5 ms).
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    if settings.realtime:
        # Before the session opens, so that Zenoh's receive threads inherit the priority too:
        # a state message stuck behind web-side work would look like a lost drive.
        try_realtime_priority()
    with open_session(
        settings.zenoh_mode, settings.zenoh_listen, settings.zenoh_connect, settings.zenoh_config
    ) as session:
        bus = JointBus(session, settings.robot_id, n)
        loop = ControlLoop(
            controller,
            bus,
            status_every=max(1, round(settings.rate_hz / settings.status_rate_hz)),
        )
        endpoint = ControllerEndpoint(session, settings.robot_id, loop, n)
        loop.add_status_sink(endpoint)

        def on_state(state) -> None:  # zenoh thread: hand over only
            loop.submit_measured(np.asarray(state.position), state.seq, state.flags)

        bus.on_state(on_state)
        bus.watch_alive("drive", loop.submit_drive_alive)
        bus.declare_alive("server")
        recorder = start_recorder(settings, controller) if settings.record else None
        if recorder is not None:
            loop.add_tick_hook(recorder.on_tick)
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
    settings = settings_from_args(ControllerSettings, args)
    logging.basicConfig(
        level=settings.log_level,
        format="%(asctime)s controller %(levelname)s %(name)s: %(message)s",
    )
    stop = threading.Event()
    restore = stop_on_signals(stop)
    started = time.monotonic()
    try:
        code = serve_controller(settings, stop)
    finally:
        restore()
    log.info("controller stopped after %.1f s", time.monotonic() - started)
    return code
