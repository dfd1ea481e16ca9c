"""`cram-teleop plot FILE --out DIR`: Fig. 6 and Fig. 7 style plots of a recorded session."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="a session recording (.mcap)")
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (default: beside FILE)"
    )
    parser.add_argument(
        "--threshold", type=float, default=None, help="damping threshold line (default: recorded)"
    )


def run(args: argparse.Namespace) -> int:
    from cram_teleop.adapters.recorder import RecordingError, read_recording
    from cram_teleop.app.replay import robot_for
    from cram_teleop.errors import CramError
    from cram_teleop.research import plots
    from cram_teleop.research.scenarios import trace_from_recording

    try:
        rec = read_recording(args.file)
    except RecordingError as exc:
        print(f"cram-teleop plot: {exc}")
        return 2
    if not rec.ticks:
        print(f"cram-teleop plot: {args.file} has no complete tick")
        return 2
    try:
        robot, warnings = robot_for(rec)
    except CramError as exc:
        robot, warnings = None, [f"robot not loaded ({exc}): actual pose = commanded pose"]
    for w in warnings:
        print(f"warning: {w}")
    trace = trace_from_recording(rec, robot)
    threshold = args.threshold
    if threshold is None:
        threshold = rec.configs[-1]["config"]["ik"]["threshold"] if rec.configs else 0.1
    out = args.out or args.file.parent
    stem = args.file.stem
    paths = [
        plots.plot_fig6(
            trace, out / f"{stem}_fig6.png", title=f"{args.file.name}: pose and joints"
        ),
        plots.plot_fig7(
            trace,
            out / f"{stem}_fig7.png",
            threshold=threshold,
            title=f"{args.file.name}: measures",
        ),
    ]
    for p in paths:
        print(p)
    if rec.truncated:
        print("note: the file was cut short (its writer was killed); plotted what was flushed")
    return 0
