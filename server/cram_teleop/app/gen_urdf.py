"""Regenerate the CRAM URDF from its DH table, and the shipped environments from their data."""

from __future__ import annotations

import argparse
from pathlib import Path

from cram_teleop.core import collision, description


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dh", type=Path, default=None, help="DH table TOML (default: CRAM's)")
    parser.add_argument("--out", type=Path, default=None, help="URDF path (default: CRAM's)")
    parser.add_argument(
        "--environment",
        type=Path,
        default=None,
        help="one environment data file (TOML) to write as URDF beside it (default: every "
        "robot_description/environments/*.toml)",
    )


def run(args: argparse.Namespace) -> int:
    path = description.write_urdf(description.read_dh_table(args.dh), args.out)
    print(f"wrote {path}")
    specs = (
        [args.environment]
        if args.environment is not None
        else sorted(collision.default_environments_dir().glob("*.toml"))
    )
    for spec in specs:
        print(f"wrote {collision.write_environment_urdf(spec)}")
    return 0
