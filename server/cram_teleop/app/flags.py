"""Command-line flags of the controller process and of `cram-teleop serve`.

Each flag sets the `ControllerSettings` / `ServeSettings` field of the same name (an absent
flag leaves it unset, `argparse.SUPPRESS`), so `settings_from_args` takes flags over the
`CRAM_*` environment, the TOML file and the defaults (`app.settings`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cram_teleop.app.settings import add_zenoh_arguments
from cram_teleop.control.config import (
    EE_ANGULAR_SPEED_CAP,
    EE_SPEED_CAP,
    RATE_MAX_HZ,
    RATE_MIN_HZ,
    SECURITY_DISTANCE_FLOOR_M,
)
from cram_teleop.control.tunables import RATE

__all__ = ["add_controller_arguments", "add_serve_arguments"]


def add_controller_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of the controller process (and of `serve`, which passes them on)."""
    add_zenoh_arguments(parser)
    sup = argparse.SUPPRESS
    g = parser.add_argument_group("controller")
    g.add_argument(
        "--rate-hz",
        type=float,
        default=sup,
        help=f"control rate [Hz], {RATE_MIN_HZ:g}..{RATE_MAX_HZ:g} ({RATE.default:g})",
    )
    g.add_argument("--status-rate-hz", type=float, default=sup, help="status rate [Hz] (100)")
    g.add_argument(
        "--no-realtime",
        dest="realtime",
        action="store_false",
        default=sup,
        help="do not ask for SCHED_FIFO",
    )
    g.add_argument(
        "--no-enable-on-connect",
        dest="enable_on_connect",
        action="store_false",
        default=sup,
        help="wait for an explicit enable even at start-up",
    )
    g.add_argument(
        "--ee-speed-cap",
        type=float,
        default=sup,
        metavar="M_PER_S",
        help="hard cap of the end-effector speed [m/s] that no config patch can lift "
        f"(default {EE_SPEED_CAP:g})",
    )
    g.add_argument(
        "--ee-angular-speed-cap",
        type=float,
        default=sup,
        metavar="RAD_PER_S",
        help="hard cap of the end-effector angular speed [rad/s] "
        f"(default {EE_ANGULAR_SPEED_CAP:g})",
    )
    g.add_argument(
        "--security-distance-floor",
        dest="security_distance_floor_m",
        type=float,
        default=sup,
        metavar="M",
        help="hard floor of the security distance d_s [m] that no config patch can lower "
        f"(default {SECURITY_DISTANCE_FLOOR_M:g})",
    )
    g.add_argument("--urdf", type=Path, default=sup, help="robot URDF (default: CRAM)")
    g.add_argument("--ee-frame", default=sup, help="end-effector frame of --urdf")
    g.add_argument(
        "--environment",
        type=Path,
        default=sup,
        metavar="FILE",
        help="environment URDF of fixed obstacles in the base frame (docs/space.md); default: none",
    )
    g.add_argument(
        "--initial-q",
        default=sup,
        help="joint positions until the drive reports [m, rad], comma-separated, or home "
        "(default, well-conditioned) or straight (the paper's singular start)",
    )
    g.add_argument(
        "--no-record",
        dest="record",
        action="store_false",
        default=sup,
        help="do not record the session (default: one MCAP file per session in --data-dir)",
    )
    g.add_argument(
        "--record-in-process",
        dest="record_process",
        action="store_false",
        default=sup,
        help="encode and write the recording in a writer thread of the controller process "
        "(default: in a recorder process of its own, fed through a pipe)",
    )
    g.add_argument(
        "--data-dir", type=Path, default=sup, help="folder of the session recordings (data)"
    )
    g.add_argument(
        "--record-max-file-mib",
        type=float,
        default=sup,
        help="start a new recording file past this size [MiB] (100)",
    )
    g.add_argument(
        "--record-max-total-mib",
        type=float,
        default=sup,
        help="delete the oldest recordings beyond this total in --data-dir [MiB] (1024)",
    )
    g.add_argument("--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"], default=sup)


def add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `cram-teleop serve`."""
    add_controller_arguments(parser)
    sup = argparse.SUPPRESS
    g = parser.add_argument_group("web")
    g.add_argument("--host", default=sup, help="interface to bind (default 127.0.0.1)")
    g.add_argument("--api-port", type=int, default=sup, help="API port (default 8000)")
    g.add_argument("--viser-port", type=int, default=sup, help="viser scene port (default 8080)")
    g.add_argument(
        "--token", default=sup, help="API bearer token (default: CRAM_TOKEN or generated)"
    )
    g.add_argument("--headless", action="store_true", default=sup, help="no browser scene")
    g.add_argument(
        "--with-drive-sim",
        action="store_true",
        default=sup,
        help="also start the simulated drive (what `make run` does)",
    )
    g.add_argument(
        "--allowed-origin",
        dest="allowed_origins",
        action="append",
        default=sup,
        help="extra Origin allowed on WebSockets, repeatable",
    )
