"""The research subcommands of `cram-teleop`: `figures`, `compare-damping`, `workspace`,
`plot`. One module per subcommand (each with `add_arguments(parser)` and `run(args)`, as
`cram_teleop.cli` expects); the work is in `cram_teleop.research`.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def progress_bars() -> Iterator:
    """A rich progress display; yields `bar(description, total) -> advance(n)`.

    Falls back to no display when stderr is not a terminal and rich is missing.
    """
    try:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
    except ImportError:  # pragma: no cover - rich is a dependency of the research tools
        yield lambda description, total: lambda n=1: None
        return
    from rich.console import Console

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(file=sys.stderr),
        transient=False,
    ) as progress:

        def bar(description: str, total: int):
            task = progress.add_task(description, total=total)

            def advance(n: int = 1) -> None:
                progress.advance(task, n)

            return advance

        yield bar


def parse_weight(text: str | None):
    """`1,1,10` (diagonal) or nine numbers (row-major 3 x 3) -> a (3, 3) list; None: the
    paper's peg-in-hole W (CRAM's ``peg_in_hole`` task weights, `core.configurations`)."""
    if text is None:
        from cram_teleop.core.configurations import cram_configurations

        return cram_configurations().weights("peg_in_hole").matrix.tolist()
    values = [float(v) for v in text.replace(" ", "").split(",") if v]
    if len(values) == 3:
        return [[values[0], 0.0, 0.0], [0.0, values[1], 0.0], [0.0, 0.0, values[2]]]
    if len(values) == 9:
        return [values[0:3], values[3:6], values[6:9]]
    raise ValueError(f"W: expected 3 (diagonal) or 9 numbers, got {len(values)}")
