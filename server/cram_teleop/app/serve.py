"""`cram-teleop serve`: the web process, plus the supervised controller (and drive) processes.

Start in order, stop in reverse:

1. the controller process (own process: its 500 Hz loop must not share the GIL with the web
   side), supervised and restarted if it crashes (with `--restarted`: stopped until an
   explicit enable), with the environment of `--environment` (checked here first: a bad
   file or a start in collision exits with 2 before anything starts);
2. optionally the simulated drive (`--with-drive-sim`, what `make run` uses), of the same
   robot (`--urdf`, `--ee-frame`) and start pose as the controller;
3. this process's Zenoh session and the controller client;
4. the viser scene (unless `--headless`);
5. the FastAPI app under uvicorn, in the main thread, until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import secrets
import threading
import time
from pathlib import Path

from cram_teleop.app.flags import add_serve_arguments
from cram_teleop.app.harness import freeze_startup_heap
from cram_teleop.app.settings import (
    ControllerSettings,
    ServeSettings,
    controller_values,
    settings_from_args,
)
from cram_teleop.app.supervisor import Supervised, child_env, cram_command
from cram_teleop.errors import CramError

log = logging.getLogger("cram_teleop.serve")

WEB_ASSETS = Path(__file__).resolve().parents[3] / "web_assets"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_serve_arguments(parser)


def web_assets_dir() -> Path:
    """`web_assets/` of the checkout, or the copy installed in the package."""
    for candidate in (WEB_ASSETS, Path(__file__).resolve().parents[1] / "web_assets"):
        if candidate.is_dir():
            return candidate
    raise CramError("web_assets/ not found")


def _connectable(endpoint: str) -> str:
    """A listen endpoint as another local process would connect to it."""
    return endpoint.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")


def web_endpoints(settings: ServeSettings) -> tuple[list[str], list[str]]:
    """(listen, connect) of the web process's own session.

    Peer mode: connect to what the controller listens on. Client mode: the router.
    """
    if settings.zenoh_mode == "peer":
        return [], [_connectable(e) for e in (settings.zenoh_listen or [])] or list(
            settings.zenoh_connect or []
        )
    return [], list(settings.zenoh_connect or [])


def start_children(settings: ServeSettings) -> list[Supervised]:
    """Start the controller (and drive simulator) processes."""
    values = controller_values(settings)
    # A restarted controller starts with the stop latched: whoever was connected, nothing
    # moves again without an explicit enable (docs/safety.md).
    controller = Supervised(
        "controller",
        cram_command("controller"),
        child_env(values),
        restart_args=["--restarted"],
    )
    children = [controller]
    if settings.with_drive_sim:
        _, connect = web_endpoints(settings)
        drive_values = {
            "robot_id": settings.robot_id,
            "zenoh_mode": settings.zenoh_mode,
            "zenoh_listen": [],
            "zenoh_connect": connect,
            "zenoh_config": settings.zenoh_config,
            "initial_q": settings.initial_q,
            "urdf": settings.urdf,  # the same robot as the controller's (None: CRAM)
            "ee_frame": settings.ee_frame,
            "log_level": settings.log_level,
            "realtime": settings.realtime,  # --no-realtime: neither child asks for SCHED_FIFO
        }
        env = child_env(drive_values)
        # the drive has its own settings; do not leak the controller's
        for name in ControllerSettings.model_fields:
            if name not in drive_values:
                env.pop(f"CRAM_{name.upper()}", None)
        children.append(Supervised("drive-sim", cram_command("drive-sim"), env))
    for child in children:
        child.start()
    return children


def run(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(ServeSettings, args)
        if settings.environment is not None:
            # checked here too: a controller child exiting with 2 would only be restarted
            from cram_teleop.app.controller_proc import build_controller

            build_controller(settings)
    except CramError as exc:
        print(f"cram-teleop serve: {exc}")
        return 2
    logging.basicConfig(
        level=settings.log_level, format="%(asctime)s serve %(levelname)s %(name)s: %(message)s"
    )
    token = settings.token or secrets.token_urlsafe(24)
    return serve(settings, token)


def serve(settings: ServeSettings, token: str, ready: threading.Event | None = None) -> int:
    """Run everything until interrupted. `ready` is set once the API accepts requests."""
    from cram_teleop.core.robot import load_robot  # its imports are the settings' own

    robot = load_robot(settings.urdf, settings.ee_frame) if settings.urdf else load_robot()
    # the children first: their imports (about 4 s each) overlap this process's own (1 s)
    children = start_children(settings)
    scene = None
    session = None
    client = None
    try:
        import uvicorn

        from cram_teleop.adapters.api import create_app
        from cram_teleop.adapters.api.http_server import uvicorn_config
        from cram_teleop.adapters.bus import open_session
        from cram_teleop.adapters.ctrl_bus import ControllerClient
        from cram_teleop.control.lease import ControlLease
        from cram_teleop.core.environment import LoadedEnvironment, load_environment

        listen, connect = web_endpoints(settings)
        session = open_session(settings.zenoh_mode, listen, connect, settings.zenoh_config)
        client = ControllerClient(session, settings.robot_id)
        if settings.environment is not None:  # checked in `run`: the in-force copy
            environment = load_environment(settings.environment)
            client.set_environment(LoadedEnvironment(environment, settings.environment.name))
        lease = ControlLease(settings.lease_timeout_s)
        viser_url = None
        if not settings.headless:
            from cram_teleop.adapters.scene import SceneServer

            scene = SceneServer(
                client,
                lease,
                robot,
                host=settings.host,
                port=settings.viser_port,
                urdf_path=settings.urdf,
            )
            scene.start()
            viser_url = f"http://{settings.host}:{settings.viser_port}"
        app = create_app(
            client=client,
            lease=lease,
            token=token,
            robot=robot,
            allowed_origins=settings.allowed_origins,
            viser_url=viser_url,
            web_assets=web_assets_dir(),
            host=settings.host,
            api_port=settings.api_port,
            urdf_path=settings.urdf,
        )
        config = uvicorn_config(app, settings.host, settings.api_port, log_level="warning")
        server = uvicorn.Server(config)
        console = f"http://{settings.host}:{settings.api_port}/?token={token}"
        print(f"CRAM Teleop console: {console}", flush=True)
        if viser_url:
            print(f"3D scene (viser):    {viser_url}", flush=True)
        print(f"API docs:            http://{settings.host}:{settings.api_port}/docs", flush=True)
        if ready is not None:
            threading.Thread(target=_signal_ready, args=(server, ready), daemon=True).start()
        freeze_startup_heap()  # a full collection would hold the status stream (harness doc)
        try:
            server.run()
        except KeyboardInterrupt:  # Ctrl-C: uvicorn has shut down (asyncio re-raises it)
            log.info("interrupted: stopping")
        return 0
    finally:
        if scene is not None:
            scene.stop()
        if client is not None:
            client.close()
        if session is not None:
            session.close()
        for child in reversed(children):
            child.stop()


def _signal_ready(server, ready: threading.Event) -> None:
    while not server.started:
        time.sleep(0.05)
    ready.set()
