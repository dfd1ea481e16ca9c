"""The fixed-rate schedule shared by every periodic loop: absolute deadlines, one overrun policy.

`FixedRate.run` calls a tick function on absolute `time.perf_counter` deadlines (no drift)
until a stop event is set. Where a tick starts late, `next_tick_deadline` decides: a loop
behind by up to `CATCH_UP_S` runs the missed ticks back to back; further behind (a stopped or
starved process) it re-phases to now instead of bursting. The control loop
(`control.loop.ControlLoop`) and the simulated drive (`app.drive_sim`) run on it with that
window; the scene's frame loop (`adapters.scene.server`) with none (`catch_up_s=0`: a late
frame re-phases, frames are never burst).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

__all__ = ["CATCH_UP_S", "OWN_STALL_PERIODS", "SLEEP_MAX_S", "FixedRate", "next_tick_deadline"]

CATCH_UP_S = 0.1
"""How far behind its schedule a loop still catches up [s] (see `next_tick_deadline`)."""


OWN_STALL_PERIODS = 2.0
"""A gap between two ticks beyond this many periods is the process's own stall (it was not
scheduled): a watchdog of the other side's messages does not count it as their silence, the
messages sent meanwhile being still in flight (`Controller.drive_fresh`, the drive
simulator's command watchdog)."""


SLEEP_MAX_S = 0.05
"""The longest wait for the next tick spent in `time.sleep` [s] (`FixedRate.run`); a longer
one waits on the stop event. A sleep is one `clock_nanosleep`; `threading.Event.wait` with a
timeout takes a condition, a lock and a timed wait on it, several times the CPU per tick at
500 Hz. A stop set during a sleep is seen when it ends: within this long."""


def next_tick_deadline(
    deadline_s: float, now_s: float, period_s: float, catch_up_s: float = CATCH_UP_S
) -> tuple[float, bool]:
    """The next tick's deadline after the tick due at `deadline_s`, and whether it is late.

    A loop behind by up to `catch_up_s` (default `CATCH_UP_S`) runs the missed ticks back
    to back (late): every tick integrates one nominal period (a jog's twist, the approach
    to a target), so a loop that dropped them would move the arm slower than commanded in
    wall-clock time whenever the machine is busy (the operator's 3 s hold fell 15 % short).
    Further behind (a stopped or starved process) it re-phases to `now_s` rather than
    bursting.

    Args:
        deadline_s: when the tick just run was due [s].
        now_s: the clock after that tick [s].
        period_s: the nominal period [s].
        catch_up_s: how far behind the loop still catches up [s]; 0: never (a late tick
            re-phases: for a loop whose ticks do not integrate time, e.g. a render loop).

    Returns:
        (deadline of the next tick [s], whether it is already due).
    """
    deadline_s += period_s
    if deadline_s > now_s:
        return deadline_s, False
    if now_s - deadline_s > catch_up_s:
        return now_s, True
    return deadline_s, True


class FixedRate:
    """Runs a tick function every period on absolute deadlines (`next_tick_deadline`).

    Args:
        period_s: the nominal period [s], or a function returning it (read after every
            tick, so a loop whose period is configurable follows it).
        clock: monotonic clock [s].
        catch_up_s: how far behind its schedule the loop still catches up [s]
            (`next_tick_deadline`); 0: a late tick re-phases, ticks are never run back to back
            to catch up.
        sleep: how to wait up to `SLEEP_MAX_S` for the next tick (`time.sleep` on the
            default clock). None (the default with another clock, whose time only the stop
            event's owner moves): every wait is on the stop event.

    Attributes:
        ticks: ticks run so far (over every `run`).
        late: ticks that started after their deadline (caught up, or the one that re-phased).
    """

    def __init__(
        self,
        period_s: float | Callable[[], float],
        *,
        clock: Callable[[], float] = time.perf_counter,
        catch_up_s: float = CATCH_UP_S,
        sleep: Callable[[float], object] | None = None,
    ) -> None:
        if not catch_up_s >= 0.0:
            raise ValueError(f"catch_up_s must be >= 0, got {catch_up_s!r}")
        self._catch_up_s = float(catch_up_s)
        if callable(period_s):
            self._period_s = period_s
        else:
            if not period_s > 0.0:
                raise ValueError(f"period_s must be > 0, got {period_s!r}")
            fixed = float(period_s)
            self._period_s = lambda: fixed
        self._clock = clock
        if sleep is None and clock is time.perf_counter:
            sleep = time.sleep
        self._sleep = sleep
        self.ticks = 0
        self.late = 0

    def run(self, tick: Callable[[float], object], stop: threading.Event) -> None:
        """Call `tick(now_s)` at once and then every period until `stop` is set.

        `now_s` is the clock when the tick starts [s]. A tick that raises ends the run
        (catch what must not end the loop inside `tick`). Between ticks the loop sleeps (a
        wait up to `SLEEP_MAX_S`, with a `sleep`) and then checks `stop`, or waits on `stop`
        (a longer wait), so setting it ends a run within one period or `SLEEP_MAX_S`,
        whichever is shorter.
        """
        clock = self._clock
        sleep = self._sleep
        deadline = clock()
        while not stop.is_set():
            tick(clock())
            self.ticks += 1
            deadline, late = next_tick_deadline(
                deadline, clock(), self._period_s(), self._catch_up_s
            )
            if late:
                self.late += 1
                continue
            delay = deadline - clock()
            if delay <= 0.0:
                continue
            if sleep is not None and delay <= SLEEP_MAX_S:
                if stop.is_set():  # set during the tick: no sleep first
                    return
                sleep(delay)  # the while condition checks `stop` after it
            elif stop.wait(delay):
                return
