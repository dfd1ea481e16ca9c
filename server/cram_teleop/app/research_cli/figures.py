"""`cram-teleop figures --out DIR`: the paper's Figs. 3, 4, 6 and 7, with figures.md."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from cram_teleop.app.research_cli import progress_bars


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("figures"), help="output folder")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="cut the Fig. 6/7 session to S seconds (default: the whole ~60 s script)",
    )
    parser.add_argument(
        "--record",
        action="store_true",
        help="also record the session to OUT/fig6_session.mcap (replayable)",
    )


def run(args: argparse.Namespace) -> int:
    from cram_teleop.core.robot import load_robot
    from cram_teleop.research.figures import make_figures

    started = time.perf_counter()
    robot = load_robot()
    bars: dict = {}
    with progress_bars() as bar:

        def progress(task: str, n: int, total: int) -> None:
            if task not in bars:
                bars[task] = bar("Fig. 6/7 session (simulated ticks)", total)
            bars[task](n)

        result = make_figures(
            robot, args.out, duration_s=args.duration, progress=progress, record_session=args.record
        )
    for p in result.pngs:
        print(p)
    print(result.markdown)
    print(
        f"session: {result.session_s:.1f} s simulated in {result.session_wall_s:.1f} s; "
        f"total {time.perf_counter() - started:.1f} s"
    )
    return 0
