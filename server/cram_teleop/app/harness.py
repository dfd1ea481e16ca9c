"""The process harness: what every long-running cram-teleop process does around its work.

The controller (`app.controller_proc`), the simulated drive (`app.drive_sim`) and the Zenoh
router (`app.router`) each run as::

    def run(args):
        return run_process("drive-sim", lambda: settings_from_args(Cls, args), body)

    def body(settings, stop):                  # returns the exit code
        ...                                    # build what needs no bus
        with join_bus(settings, realtime=settings.realtime) as session:
            ...                                # declare, then FixedRate(...).run(tick, stop)
        return 0

`run_process`, in order: loads the settings (a `CramError` prints `<name>: <message>` on
stderr and exits with 2); sets up logging (the process's name on every line); turns
SIGINT/SIGTERM into the `stop` event (`app.signals`); runs the body; restores the signal
handlers. A `CramError` out of the body (e.g. `BusError`: the session cannot be opened) is
logged and exits with 1. `join_bus` asks for real-time priority before it opens the session,
so that Zenoh's threads inherit it. The fixed-rate loop itself is `control.rate.FixedRate`.
`freeze_startup_heap`, called once everything is built and before the loop starts, keeps the
start-up heap out of the garbage collector's full collections (see its doc).
"""

from __future__ import annotations

import gc
import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

from cram_teleop.app.signals import stop_on_signals
from cram_teleop.errors import CramError

if TYPE_CHECKING:
    from cram_teleop.app.settings import ZenohSettings

__all__ = [
    "EXIT_BAD_SETTINGS",
    "EXIT_FAILED",
    "freeze_startup_heap",
    "join_bus",
    "run_process",
    "setup_logging",
]

log = logging.getLogger("cram_teleop.harness")

EXIT_BAD_SETTINGS = 2
"""Exit status for settings (flags, environment, file) that do not validate."""
EXIT_FAILED = 1
"""Exit status when the process cannot do its work (e.g. the Zenoh session does not open)."""

S = TypeVar("S")


def setup_logging(level: str, name: str) -> None:
    """Log to stderr at `level`, each line stamped and marked with the process `name`."""
    logging.basicConfig(
        level=level, format=f"%(asctime)s {name} %(levelname)s %(name)s: %(message)s"
    )


def freeze_startup_heap() -> int:
    """Collect once, then move every object alive now to the collector's permanent
    generation (`gc.freeze`); returns how many were frozen.

    A process that has imported NumPy, Pinocchio, Zenoh, FastAPI and viser holds some 150 000
    objects that live as long as it does. CPython's full (generation 2) collection visits
    every one of them, about 80 ms on an idle core of this machine and several times that
    under load: all Python threads wait, so a controller tick, a drive state or a status
    stream pauses that long (the suite saw half-second pauses in its own process). Frozen,
    they are no longer visited; objects made afterwards are collected as usual. Call it once,
    after start-up and before the fixed-rate loop: what is frozen is never freed, so garbage
    made before the call (collected first) is not kept.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def run_process(
    name: str,
    load: Callable[[], S],
    body: Callable[[S, threading.Event], int],
    *,
    log_level: Callable[[S], str] = lambda settings: settings.log_level,
) -> int:
    """Run one process's `body` inside the harness; returns its exit status.

    Args:
        name: the process's name in log lines and error messages ("controller").
        load: builds and validates the settings (e.g. `settings_from_args(Cls, args)`);
            raises `CramError` when they are invalid.
        body: `body(settings, stop)`: does the work until `stop` is set (SIGINT, SIGTERM)
            and returns the exit status.
        log_level: the logging level of the settings (default: their `log_level`).

    Returns:
        The body's status; `EXIT_BAD_SETTINGS` when `load` fails; `EXIT_FAILED` when the body
        raises a `CramError`.
    """
    try:
        settings = load()
    except CramError as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return EXIT_BAD_SETTINGS
    setup_logging(log_level(settings), name)
    stop = threading.Event()
    restore = stop_on_signals(stop)
    started = time.monotonic()
    try:
        return body(settings, stop)
    except CramError as exc:
        log.error("%s: %s", name, exc)
        return EXIT_FAILED
    finally:
        restore()
        log.info("%s stopped after %.1f s", name, time.monotonic() - started)


@contextmanager
def join_bus(
    settings: ZenohSettings, *, realtime: bool, lease_ms: int | None = None
) -> Iterator[Any]:
    """The process's Zenoh session (closed on exit), opened as `settings` say.

    Args:
        settings: mode, endpoints and config file of the session.
        realtime: first ask for SCHED_FIFO for the whole process (logs a warning and goes on
            where refused), so that Zenoh's receive threads inherit it: a state message
            stuck behind other work would look like a lost drive.
        lease_ms: the session's Zenoh lease [ms], or None for Zenoh's default.

    Raises:
        BusError: the session cannot be opened.
    """
    # Imported here: the CLI imports the process modules to build its parser, and
    # `import cram_teleop.cli` must not load zenoh.
    from cram_teleop.adapters.bus import open_session
    from cram_teleop.control.loop import try_realtime_priority

    if realtime:
        try_realtime_priority()
    log.info(
        "opening zenoh %s session: listen %s, connect %s",
        settings.zenoh_mode,
        settings.zenoh_listen,
        settings.zenoh_connect,
    )
    with open_session(
        settings.zenoh_mode,
        settings.zenoh_listen,
        settings.zenoh_connect,
        settings.zenoh_config,
        lease_ms,
    ) as session:
        yield session
