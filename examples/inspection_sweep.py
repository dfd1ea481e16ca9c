"""Inspection sweep: visit a grid of end-effector targets and print the errors at each.

A scripted sweep with the Python client: from the current pose, the end effector visits the
points of a small raster in the base frame's x-y plane (orientation kept), waiting at each
until the controller reports it reached (or the timeout), and prints the position and
orientation errors, the status code and the WHIM measure there::

    .venv/bin/python examples/inspection_sweep.py --url http://127.0.0.1:8000 --token TOKEN

Unreachable points are reported, not fatal. The arm goes back to the start pose at the end.
"""

from __future__ import annotations

import argparse
import sys

from cram_teleop.client import Client
from cram_teleop.errors import CramError


def raster(rows: int, cols: int, step: float) -> list[tuple[float, float]]:
    """Offsets (dx, dy) [m] of a boustrophedon raster centred on the start point."""
    points = []
    for i in range(rows):
        js = range(cols) if i % 2 == 0 else reversed(range(cols))
        for j in js:
            points.append(((i - (rows - 1) / 2) * step, (j - (cols - 1) / 2) * step))
    return points


def main(argv: list[str] | None = None) -> int:
    """Run the sweep; returns 0 if every point was reached, 1 otherwise."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the CRAM Teleop server")
    parser.add_argument("--token", required=True, help="the API token `serve` printed")
    parser.add_argument("--rows", type=int, default=3, help="raster rows (3)")
    parser.add_argument("--cols", type=int, default=3, help="raster columns (3)")
    parser.add_argument("--step", type=float, default=0.02, help="raster pitch [m] (0.02)")
    parser.add_argument("--timeout", type=float, default=5.0, help="wait per point [s] (5)")
    args = parser.parse_args(argv)

    try:
        with Client(args.url, args.token, client_id="inspection-sweep") as cram:
            cram.take_lease()
            try:
                start = cram.state()["ee"]
                x0, y0, z0 = start["position"]
                print(f"start: x={x0:.4f} y={y0:.4f} z={z0:.4f} m")
                print(
                    f"{'#':>3} {'x [m]':>8} {'y [m]':>8} {'reached':>8} "
                    f"{'e_pos [mm]':>10} {'e_rot [deg]':>11} {'code':<15} {'WHIM':>6}"
                )
                all_reached = True
                for k, (dx, dy) in enumerate(raster(args.rows, args.cols, args.step)):
                    target = {"position": [x0 + dx, y0 + dy, z0], "wxyz": start["wxyz"]}
                    result = cram.move_to(target, timeout=args.timeout)
                    whim = (cram.state().get("measures") or {}).get("whim")
                    e_p, e_r = result["error_position"], result["error_rotation"]
                    all_reached &= bool(result["reached"])
                    print(
                        f"{k:>3} {x0 + dx:>8.4f} {y0 + dy:>8.4f} {result['reached']!s:>8} "
                        f"{'-' if e_p is None else f'{1e3 * e_p:.3f}':>10} "
                        f"{'-' if e_r is None else f'{57.29578 * e_r:.3f}':>11} "
                        f"{result['code'] or '-':<15} {'-' if whim is None else f'{whim:.3f}':>6}"
                    )
                cram.move_to(start, timeout=args.timeout)
            finally:
                cram.release_lease()
    except CramError as exc:
        print(f"inspection_sweep: {exc}", file=sys.stderr)
        return 2
    return 0 if all_reached else 1


if __name__ == "__main__":
    raise SystemExit(main())
