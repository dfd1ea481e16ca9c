"""Regenerate the CRAM URDF from its DH table."""

from __future__ import annotations

import argparse
from pathlib import Path

from cram_teleop.core import description


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dh", type=Path, default=None, help="DH table TOML (default: CRAM's)")
    parser.add_argument("--out", type=Path, default=None, help="URDF path (default: CRAM's)")


def run(args: argparse.Namespace) -> int:
    path = description.write_urdf(description.read_dh_table(args.dh), args.out)
    print(f"wrote {path}")
    return 0
