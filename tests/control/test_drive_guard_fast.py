"""The drive guard's quick acceptance (`DriveStateGuard._plainly_good`) never accepts a state
that `state_fault` rejects, and takes the ordinary states: every check of the guard stays."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cram_teleop.control.drive_guard import DriveStateGuard, state_fault
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.robot import load_robot

ROBOT = load_robot()
LIM = ROBOT.limits
N = ROBOT.n
HOME = np.array(cram_configurations().q("research_home"))
TIMEOUT = 0.08


def guard() -> DriveStateGuard:
    return DriveStateGuard(LIM.q_min, LIM.q_max, ROBOT.is_revolute)


G = guard()
LO, HI = G.q_min, G.q_max


def edge_values(j: int):
    """Values of joint j at and around the acceptable range's ends (one ulp either side),
    the non-finite ones, a signed zero, and anything in between."""
    lo, hi = float(LO[j]), float(HI[j])
    return st.one_of(
        st.sampled_from(
            [
                lo,
                hi,
                math.nextafter(lo, -math.inf),
                math.nextafter(hi, math.inf),
                math.nextafter(lo, math.inf),
                math.nextafter(hi, -math.inf),
                math.nan,
                math.inf,
                -math.inf,
                -0.0,
            ]
        ),
        st.floats(lo - 1.0, hi + 1.0),
    )


positions = st.tuples(*(edge_values(j) for j in range(N))).map(np.array)
velocity_values = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0]),
    st.floats(allow_nan=True, allow_infinity=True, width=64),
)
velocities = st.none() | st.lists(velocity_values, min_size=N, max_size=N).map(np.array)


@settings(max_examples=400, deadline=None)
@given(p=positions, v=velocities)
def test_a_state_accepted_quickly_is_one_state_fault_finds_nothing_wrong_with(p, v):
    if G._plainly_good(p, v):
        assert state_fault(p, v, LO, HI) is None


@settings(max_examples=200, deadline=None)
@given(p=positions, v=velocities, dtype=st.sampled_from([np.float64, np.float32]))
def test_the_guard_judges_every_state_as_state_fault_does(p, v, dtype):
    """The verdict of `check` (accepted, or the kind of fault) is that of `state_fault`,
    whichever way the guard takes (float32 arrays and lists take the full check)."""
    p = p.astype(dtype)
    want = state_fault(p, v, LO, HI)
    for given_p in (p, p.tolist()):
        g = guard()
        report = g.check(given_p, v, 1, "a", 0.0, TIMEOUT)
        assert (report is None) == (want is None)
        if report is not None:
            assert report.kind is want[0] and report.reason == want[1]


def test_ordinary_states_take_the_quick_way():
    """What the drive sends (a decoded state: read-only float64 views) is accepted without
    `state_fault`: the speed-up is had."""
    buf = np.concatenate((HOME, np.zeros(N))).tobytes()
    p = np.frombuffer(buf, count=N)
    v = np.frombuffer(buf, offset=8 * N)
    assert G._plainly_good(p, v) and G._plainly_good(p, None)
    assert G._plainly_good(LO.copy(), v) and G._plainly_good(HI.copy(), v)  # ends included


def test_wrong_shapes_are_left_to_state_fault():
    assert not G._plainly_good(HOME[:-1], None)
    assert not G._plainly_good(HOME.reshape(1, N), None)
    assert not G._plainly_good(HOME, np.zeros(N - 1))
    assert guard().check(HOME[:-1], None, 1, "a", 0.0, TIMEOUT) is not None
