"""Log measures: stream the controller state and write the manipulability measures to CSV.

Opens the WebSocket stream at a chosen rate and writes one row per state: the controller
tick and time, the status code, lambda, the position and orientation errors, the end-effector
position and every measure (yoshikawa, lci, isotropy, hmmi, harmonic_isotropy, whim)::

    .venv/bin/python examples/log_measures.py --url http://127.0.0.1:8000 --token TOKEN \\
        --rate 50 --seconds 10 --out measures.csv

Stop early with Ctrl-C; the rows written so far are kept.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

from cram_teleop.client import Client
from cram_teleop.core.measures import Measures
from cram_teleop.errors import CramError

MEASURES = Measures._fields  # yoshikawa, lci, isotropy, hmmi, harmonic_isotropy, whim
COLUMNS = (
    "tick",
    "time_s",
    "code",
    "lambda",
    "error_position_m",
    "error_rotation_rad",
    "ee_x_m",
    "ee_y_m",
    "ee_z_m",
    *MEASURES,
)


def row(state: dict) -> list:
    """One CSV row of a state (empty cells where a value is missing)."""
    m = state.get("measures") or {}
    x, y, z = state["ee"]["position"]
    values = [
        state["tick"],
        state["time"],
        state["code"],
        state.get("lambda"),
        state.get("error_position"),
        state.get("error_rotation"),
        x,
        y,
        z,
        *(m.get(name) for name in MEASURES),
    ]
    return ["" if v is None else v for v in values]


def main(argv: list[str] | None = None) -> int:
    """Stream and write until `--seconds` have passed (or Ctrl-C)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the CRAM Teleop server")
    parser.add_argument("--token", required=True, help="the API token `serve` printed")
    parser.add_argument("--rate", type=float, default=50.0, help="states per second, <= 100")
    parser.add_argument("--seconds", type=float, default=10.0, help="how long to log [s]")
    parser.add_argument("--out", type=Path, default=Path("measures.csv"), help="CSV file")
    args = parser.parse_args(argv)

    rows = 0
    try:
        with (
            Client(args.url, args.token, client_id="log-measures") as cram,
            args.out.open("w", newline="") as f,
        ):
            writer = csv.writer(f)
            writer.writerow(COLUMNS)
            deadline = time.monotonic() + args.seconds
            for state in cram.stream(rate=args.rate):
                writer.writerow(row(state))
                rows += 1
                if time.monotonic() >= deadline:
                    break
    except KeyboardInterrupt:
        pass
    except CramError as exc:
        print(f"log_measures: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {rows} rows to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
