"""`cram-teleop workspace`: best and mean Δ_W per voxel of the workspace, as a heat map and
as a point cloud (`workspace.npz`) the viser scene can overlay."""

from __future__ import annotations

import argparse
from pathlib import Path

from cram_teleop.app.research_cli import parse_weight, progress_bars


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("data/workspace"), help="output folder")
    parser.add_argument("--samples", type=int, default=200_000, help="configurations (200000)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (0)")
    parser.add_argument("--voxel", type=float, default=0.05, help="voxel edge [m] (0.05)")
    parser.add_argument(
        "--W",
        default=None,
        help="task ellipsoid: 3 diagonal or 9 numbers (default: the peg-in-hole W)",
    )


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from cram_teleop.core.robot import load_robot
    from cram_teleop.research.workspace import save_map, workspace_map

    try:
        W = np.asarray(parse_weight(args.W))
    except ValueError as exc:
        print(f"cram-teleop workspace: {exc}")
        return 2
    robot = load_robot()
    with progress_bars() as bar:
        advance = bar("sampling configurations", args.samples)
        wmap = workspace_map(
            robot, W, samples=args.samples, seed=args.seed, voxel_size=args.voxel, progress=advance
        )
    for p in save_map(wmap, args.out):
        print(p)
    k = int(np.argmax(wmap.best))
    print(
        f"{len(wmap.points)} voxels; best Δ_W {wmap.best[k]:.3f} at "
        f"{np.round(wmap.points[k], 3).tolist()} m; median of the voxels' best "
        f"{np.median(wmap.best):.3f}, of their mean {np.median(wmap.mean):.3f}"
    )
    return 0
