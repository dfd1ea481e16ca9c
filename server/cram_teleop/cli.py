"""The `cram-teleop` command line: one subcommand per program.

Each subcommand lives in a module exposing `add_arguments(parser)` and `run(args) -> int`,
imported only when that subcommand runs, so `cram-teleop --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("cram_teleop.app.serve", "run the controller, the bus, the viser scene and the API"),
    "controller": ("cram_teleop.app.controller_proc", "run only the real-time controller process"),
    "drive-sim": ("cram_teleop.app.drive_sim", "run the simulated drive"),
    "gen-urdf": ("cram_teleop.app.gen_urdf", "regenerate robot_description/cram/cram.urdf"),
    "router": ("cram_teleop.app.router", "run a Zenoh router with our config"),
    "replay": ("cram_teleop.app.replay", "replay a recorded session through the controller"),
    "plot": ("cram_teleop.app.research_cli.plot", "plot a recorded session (Fig. 6/7 style)"),
    "figures": ("cram_teleop.app.research_cli.figures", "draw the paper's Figs. 3, 4, 6 and 7"),
    "compare-damping": (
        "cram_teleop.app.research_cli.compare_damping",
        "compare the damping choices on the same trajectories",
    ),
    "workspace": ("cram_teleop.app.research_cli.workspace", "map the WHIM over the workspace"),
    "inspect-bay": (
        "cram_teleop.app.research_cli.inspect_bay",
        "drive to every inspection point of an environment, with and without the damper",
    ),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser; with `only`, import just that subcommand's arguments."""
    parser = argparse.ArgumentParser(
        prog="cram-teleop", description=__doc__.splitlines()[0], allow_abbrev=False
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_text) in SUBCOMMANDS.items():
        # no abbreviations: `--rate` must not silently mean `--rate-hz` (a stable contract)
        p = sub.add_parser(name, help=help_text, description=help_text, allow_abbrev=False)
        if only is None or only == name:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of `cram-teleop`."""
    argv = sys.argv[1:] if argv is None else argv
    name = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(name if name in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    module = importlib.import_module(SUBCOMMANDS[args.command][0])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
