"""`FixedRate`: the one fixed-rate runner (control loop, drive simulator) on a simulated clock.

The clock only moves when the runner waits (by the time it asks for) or when a tick says it
was delayed, so the schedule is checked exactly, without real time.
"""

from __future__ import annotations

import itertools
import threading

import numpy as np
import pytest

from cram_teleop.control.rate import CATCH_UP_S, SLEEP_MAX_S, FixedRate

PERIOD_S = 0.002


class SimClock:
    """A clock and a stop event on it: `wait(delay)` advances the clock by `delay`."""

    def __init__(self) -> None:
        self.now = 100.0
        self._set = False
        self.waits: list[float] = []

    def __call__(self) -> float:
        return self.now

    def is_set(self) -> bool:
        return self._set

    def set(self) -> None:
        self._set = True

    def wait(self, delay: float) -> bool:
        self.waits.append(delay)
        self.now += delay
        return self._set


def run(n_ticks: int, delays: dict[int, float], period=PERIOD_S) -> tuple[SimClock, list, int]:
    """Run `n_ticks` ticks; tick k starts `delays[k]` late. Returns the clock, the tick start
    times and the runner's late count."""
    clock = SimClock()
    rate = FixedRate(period, clock=clock)
    starts: list[float] = []

    def tick(now: float) -> None:
        starts.append(now)
        clock.now += delays.get(len(starts) - 1, 0.0)  # this tick overran by that much
        if len(starts) == n_ticks:
            clock.set()

    rate.run(tick, clock)  # type: ignore[arg-type]
    assert rate.ticks == n_ticks
    return clock, starts, rate.late


def test_on_time_ticks_start_one_period_apart_on_absolute_deadlines():
    _, starts, late = run(50, {})
    assert late == 0
    for k, t in enumerate(starts):
        assert t == pytest.approx(starts[0] + k * PERIOD_S, abs=1e-9)


@pytest.mark.parametrize("delay_s", [0.003, 0.021, 0.091])
def test_an_overrun_within_the_catch_up_window_loses_no_ticks(delay_s):
    """n ticks span n periods of wall time: the missed deadlines run back to back."""
    n = 1000
    _, starts, late = run(n, {300: delay_s})
    assert starts[-1] - starts[0] == pytest.approx((n - 1) * PERIOD_S, abs=1e-9)
    assert late == int(delay_s // PERIOD_S)  # the ticks that ran back to back


def test_a_stall_beyond_the_catch_up_window_re_phases_instead_of_bursting():
    stall = CATCH_UP_S + 0.5
    n = 1000
    _, starts, late = run(n, {300: stall})
    assert late == 1  # the tick after the stall starts at once, then the schedule restarts
    # tick 301 starts right after the stall (at 300 P + stall), so the stall took the place
    # of one period: tick k >= 301 starts at stall + (k - 1) P
    assert starts[-1] - starts[0] == pytest.approx(stall + (n - 2) * PERIOD_S, abs=1e-9)
    assert starts[302] - starts[301] == pytest.approx(PERIOD_S, abs=1e-9)  # no burst after


def test_a_period_function_is_followed_from_the_next_tick():
    clock = SimClock()
    periods = iter([0.002] * 5 + [0.01] * 5)
    rate = FixedRate(lambda: next(periods), clock=clock)
    starts: list[float] = []

    def tick(now: float) -> None:
        starts.append(now)
        if len(starts) == 10:
            clock.set()

    rate.run(tick, clock)  # type: ignore[arg-type]
    gaps = [b - a for a, b in itertools.pairwise(starts)]
    assert gaps == pytest.approx([0.002] * 5 + [0.01] * 4, abs=1e-9)


def test_setting_stop_ends_the_run_in_its_wait():
    stop = threading.Event()
    ticks = []

    def tick(now: float) -> None:
        ticks.append(now)
        threading.Timer(0.05, stop.set).start()

    runner = threading.Thread(target=FixedRate(3600.0).run, args=(tick, stop), daemon=True)
    runner.start()  # an hour between ticks: only `stop` can end the wait
    runner.join(30.0)
    assert not runner.is_alive() and len(ticks) == 1


def run_with_sleep(n_ticks: int, period_s: float) -> tuple[SimClock, list, list]:
    """`run` with a `sleep` that advances the simulated clock; `stop` set by tick n.
    Returns the clock, the tick start times and the sleeps asked for."""
    clock = SimClock()
    sleeps: list[float] = []

    def sleep(delay: float) -> None:
        sleeps.append(delay)
        clock.now += delay

    rate = FixedRate(period_s, clock=clock, sleep=sleep)
    starts: list[float] = []

    def tick(now: float) -> None:
        starts.append(now)
        if len(starts) == n_ticks:
            clock.set()  # set inside the tick: the run must end before the next one

    rate.run(tick, clock)  # type: ignore[arg-type]
    return clock, starts, sleeps


def test_a_short_wait_sleeps_and_a_stop_set_meanwhile_ends_the_run_before_the_next_tick():
    clock, starts, sleeps = run_with_sleep(20, PERIOD_S)
    assert len(starts) == 20
    assert clock.waits == []  # no wait on the stop event
    assert sleeps == pytest.approx([PERIOD_S] * 19, abs=1e-9)  # none after the stop
    for k, t in enumerate(starts):
        assert t == pytest.approx(starts[0] + k * PERIOD_S, abs=1e-9)


def test_a_wait_longer_than_the_sleep_cap_is_on_the_stop_event():
    period_s = 2.0 * SLEEP_MAX_S
    clock, starts, sleeps = run_with_sleep(5, period_s)
    assert sleeps == []
    # four waits between the ticks, the fifth (after the tick that set `stop`) ends the run
    assert clock.waits == pytest.approx([period_s] * 5, abs=1e-9)
    assert starts[-1] - starts[0] == pytest.approx(4 * period_s, abs=1e-9)


def test_on_the_default_clock_a_stop_ends_a_run_of_short_periods_within_a_period():
    """Real time: ticks 10 ms apart (slept); a stop set from another thread ends the run
    after at most the tick already started and one sleep."""
    stop = threading.Event()
    ticks: list[float] = []
    runner = threading.Thread(target=FixedRate(0.01).run, args=(ticks.append, stop), daemon=True)
    runner.start()
    while len(ticks) < 3:
        threading.Event().wait(0.01)
    stop.set()
    runner.join(30.0)
    n_at_stop = len(ticks)
    assert not runner.is_alive()
    assert n_at_stop == len(ticks)


def test_a_non_positive_period_is_refused():
    with pytest.raises(ValueError, match="period_s"):
        FixedRate(0.0)


def run_no_catch_up(n_ticks: int, delays: dict[int, float]) -> tuple[list, int]:
    """`run` with `catch_up_s=0` (the scene's render loop)."""
    clock = SimClock()
    rate = FixedRate(PERIOD_S, clock=clock, catch_up_s=0.0)
    starts: list[float] = []

    def tick(now: float) -> None:
        starts.append(now)
        clock.now += delays.get(len(starts) - 1, 0.0)
        if len(starts) == n_ticks:
            clock.set()

    rate.run(tick, clock)  # type: ignore[arg-type]
    return starts, rate.late


@pytest.mark.parametrize("delay_s", [0.003, 0.021, 0.091])
def test_without_catch_up_an_overrun_re_phases_and_never_bursts(delay_s):
    """The overrun that the default window would catch up re-phases instead: the tick after
    it starts at once, then one period apart again; no two ticks closer than a period after."""
    n = 1000
    starts, late = run_no_catch_up(n, {300: delay_s})
    assert late == 1
    assert starts[301] == pytest.approx(starts[300] + delay_s, abs=1e-9)  # at once
    gaps = np.diff(starts[301:])
    assert gaps == pytest.approx(np.full(gaps.shape, PERIOD_S), abs=1e-9)
    assert starts[-1] - starts[0] == pytest.approx(delay_s + (n - 2) * PERIOD_S, abs=1e-9)


def test_without_catch_up_on_time_ticks_keep_absolute_deadlines():
    starts, late = run_no_catch_up(50, {})
    assert late == 0
    for k, t in enumerate(starts):
        assert t == pytest.approx(starts[0] + k * PERIOD_S, abs=1e-9)


def test_a_negative_catch_up_window_is_refused():
    with pytest.raises(ValueError, match="catch_up_s"):
        FixedRate(PERIOD_S, catch_up_s=-0.1)
