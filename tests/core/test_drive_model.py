"""The simulated drive's physics and safety, stepped without a clock or a bus."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cram_teleop.core.drive_model import DriveModel
from cram_teleop.core.limits import JointLimits
from cram_teleop.core.robot import load_robot
from cram_teleop.errors import InvalidInput

DT = 0.002
TAU = 0.02


@pytest.fixture(scope="module")
def cram_limits() -> JointLimits:
    return load_robot().limits


def straight(n: int = 12) -> np.ndarray:
    return np.array([0.65] + [0.0] * (n - 1))


def wide_limits(n: int = 12) -> JointLimits:
    """Velocity and acceleration limits far away: the servo is a pure first-order lag."""
    return JointLimits(np.full(n, -10.0), np.full(n, 10.0), np.full(n, 1e6), np.full(n, 1e9))


def run(model: DriveModel, seconds: float, command=None, dt: float = DT, **flags):
    samples = []
    for _ in range(round(seconds / dt)):
        samples.append(model.step(dt, command, **flags))
    return samples


# --- motion ----------------------------------------------------------------------------------


@given(
    step=st.floats(-1.0, 1.0).filter(lambda x: abs(x) > 1e-6),
    dts=st.lists(st.floats(1e-4, 0.01), min_size=1, max_size=200),
)
def test_lag_follows_exp_closed_form_when_unsaturated(step, dts):
    q0 = straight()
    target = q0 + step
    model = DriveModel(wide_limits(), q0, time_constant_s=TAU, watchdog_s=10.0)
    t = 0.0
    q_prev = q0
    for i, dt in enumerate(dts):
        sample = model.step(dt, target if i == 0 else None)
        t += dt
        expected = target - (target - q0) * math.exp(-t / TAU)
        np.testing.assert_allclose(sample.position, expected, rtol=0, atol=1e-12)
        # the velocity reported is the step's mean
        np.testing.assert_allclose(sample.velocity * dt, sample.position - q_prev, atol=1e-12)
        q_prev = sample.position


def test_time_constant_is_tau_for_a_small_step_with_cram_limits(cram_limits):
    """A step small enough for CRAM's real limits: 63 % after tau, 95 % after 3 tau."""
    q0 = straight()
    target = q0.copy()
    target[3] += 2e-5  # revolute: v = 1e-3 rad/s << 1.5; first dv = 1e-3 <= a dt = 0.02
    model = DriveModel(cram_limits, q0, time_constant_s=TAU)
    samples = run(model, 3 * TAU, target)
    progress = [(s.position[3] - q0[3]) / 2e-5 for s in samples]
    assert progress[round(TAU / DT) - 1] == pytest.approx(1 - math.exp(-1), abs=1e-9)
    assert progress[-1] == pytest.approx(1 - math.exp(-3), abs=1e-9)


def test_large_step_saturates_at_v_max_and_settles_without_overshoot(cram_limits):
    q0 = straight()
    target = q0.copy()
    target[0] = 1.0  # 0.35 m at 0.2 m/s
    target[5] = 1.2  # rad
    model = DriveModel(cram_limits, q0, time_constant_s=TAU, watchdog_s=10.0)
    samples = run(model, 3.0, target)
    v = np.array([s.velocity for s in samples])
    q = np.array([s.position for s in samples])
    assert np.max(np.abs(v[:, 0])) == pytest.approx(0.2)
    assert np.max(np.abs(v[:, 5])) == pytest.approx(1.5)
    assert np.all(q[:, 0] <= target[0] + 1e-9) and np.all(q[:, 5] <= target[5] + 1e-9)
    np.testing.assert_allclose(q[-1], target, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(),
    dts=st.lists(st.floats(1e-4, 0.02), min_size=5, max_size=120),
)
def test_velocity_and_acceleration_limits_are_never_exceeded(cram_limits, data, dts):
    limits = cram_limits
    model = DriveModel(limits, straight(), time_constant_s=data.draw(st.floats(1e-3, 0.2)))
    v_prev = np.zeros(12)
    commands = st.one_of(
        st.none(),
        st.lists(st.floats(0.0, 1.0), min_size=12, max_size=12).map(
            lambda u: limits.q_min + np.array(u) * (limits.q_max - limits.q_min)
        ),
        st.just(np.full(12, np.nan)),
    )
    for dt in dts:
        command = data.draw(commands)
        stop = data.draw(st.booleans()) if command is not None else False
        enabled = data.draw(st.booleans()) if command is not None else True
        sample = model.step(dt, command, enabled=enabled, stop=stop)
        v = sample.velocity
        assert np.all(np.abs(v) <= limits.v_max * (1 + 1e-12)), v
        assert np.all(np.abs(v - v_prev) <= limits.a_max * dt * (1 + 1e-9) + 1e-15)
        v_prev = v


# --- safety ----------------------------------------------------------------------------------


def moving_model(cram_limits) -> tuple[DriveModel, np.ndarray]:
    """A model with joints 2..12 moving towards +1 rad, with CRAM limits."""
    q0 = straight()
    target = q0.copy()
    target[1:] = 1.0
    model = DriveModel(cram_limits, q0, time_constant_s=TAU, watchdog_s=0.1)
    run(model, 0.05, target)
    return model, target


def stopping_time(samples, dt: float = DT) -> float:
    for i, s in enumerate(samples):
        if np.all(s.velocity == 0.0):
            return (i + 1) * dt
    return math.inf


def test_watchdog_ramps_to_zero_within_acceleration_limits(cram_limits):
    model, target = moving_model(cram_limits)
    run(model, 0.1 - 2 * DT)  # no command: still within the watchdog, still following
    assert not model.watchdog_stop and model.following
    v0 = np.abs(model.velocity)
    assert v0.max() > 0.5
    samples = run(model, 0.2)
    assert model.watchdog_stop and not model.following
    # ramp at a_max from the speed it had: |v0| / a_max, plus the tick or two of the trip
    t_stop = stopping_time(samples)
    assert t_stop <= np.max(v0 / cram_limits.a_max) + 3 * DT + 1e-9
    held = model.position
    run(model, 0.1)
    np.testing.assert_array_equal(model.position, held)
    model.step(DT, target)  # a valid command clears it
    assert not model.watchdog_stop and model.following


def test_watchdog_trips_after_watchdog_s_exactly(cram_limits):
    model = DriveModel(cram_limits, straight(), watchdog_s=0.1)
    model.step(DT, straight())
    ticks = 1
    while not model.watchdog_stop:
        model.step(DT)
        ticks += 1
    assert 0.1 <= ticks * DT + 1e-12 <= 0.1 + 2 * DT


def test_the_watchdog_counts_watchdog_dt_not_the_physics_dt(cram_limits):
    """A step of 150 ms of wall time (the drive itself was not scheduled) with the watchdog
    counting 2 periods does not trip a 100 ms watchdog, while the physics integrates the
    150 ms; by default the watchdog counts the whole dt and trips."""
    forgiving = DriveModel(cram_limits, straight(), time_constant_s=TAU, watchdog_s=0.1)
    strict = DriveModel(cram_limits, straight(), time_constant_s=TAU, watchdog_s=0.1)
    target = straight()
    target[1] = 0.5
    for model in (forgiving, strict):
        model.step(DT, target)
    forgiving.step(0.15, watchdog_dt=2 * DT)
    strict.step(0.15)
    assert not forgiving.watchdog_stop and forgiving.following
    assert strict.watchdog_stop
    # the physics saw the whole step: the same position as a model that steps 0.15 s with
    # a watchdog that cannot trip
    reference = DriveModel(cram_limits, straight(), time_constant_s=TAU, watchdog_s=10.0)
    reference.step(DT, target)
    reference.step(0.15)
    np.testing.assert_array_equal(forgiving.position, reference.position)


def test_stop_latches_until_enabled_without_stop(cram_limits):
    model, target = moving_model(cram_limits)
    samples = run(model, 0.3, target, enabled=True, stop=True)
    assert model.stop_latched and not model.following
    assert stopping_time(samples) < 0.2
    assert model.last_command_accepted  # a stop is applied, whatever its position
    model.step(DT, np.full(12, np.nan), stop=True)
    assert model.stop_latched and not model.command_rejected
    held = model.position
    run(model, 0.1, target, enabled=False)  # valid, not enabled: still latched, holding
    assert model.stop_latched and not model.watchdog_stop
    np.testing.assert_array_equal(model.position, held)
    model.step(DT, np.full(12, np.nan), enabled=True)  # invalid: does not release
    assert model.stop_latched and model.command_rejected
    run(model, 0.5, target, enabled=True)
    assert not model.stop_latched and model.following
    assert np.all(np.abs(model.position - held)[1:] > 0.1)


@pytest.mark.parametrize(
    "bad",
    [
        lambda q, lim: np.where(np.arange(12) == 4, np.nan, q),
        lambda q, lim: np.where(np.arange(12) == 0, np.inf, q),
        lambda q, lim: np.where(np.arange(12) == 2, lim.q_max[2] + 0.01, q),
        lambda q, lim: np.where(np.arange(12) == 0, lim.q_min[0] - 0.01, q),
        lambda q, lim: q[:11],
    ],
    ids=["nan", "inf", "above-q_max", "below-q_min", "shape"],
)
def test_bad_command_is_rejected_and_joints_hold(cram_limits, bad):
    q0 = straight()
    model = DriveModel(cram_limits, q0, watchdog_s=10.0)
    run(model, 0.05, q0)
    held = model.position
    run(model, 0.2, bad(q0 + 0.3, cram_limits))
    assert model.command_rejected and not model.last_command_accepted
    assert model.reject_reason
    np.testing.assert_allclose(model.position, held, atol=1e-12)
    model.step(DT, q0, command_velocity=np.full(12, np.nan))
    assert model.command_rejected and "velocity" in model.reject_reason
    model.step(DT, q0)
    assert not model.command_rejected and model.last_command_accepted


def test_rejected_commands_do_not_feed_the_watchdog(cram_limits):
    model = DriveModel(cram_limits, straight(), watchdog_s=0.1)
    run(model, 0.2, np.full(12, np.nan))
    assert model.watchdog_stop and model.command_rejected


def test_constructor_validates(cram_limits):
    with pytest.raises(InvalidInput, match="initial position"):
        DriveModel(cram_limits, np.zeros(12) - 1)
    with pytest.raises(InvalidInput):
        DriveModel(cram_limits, straight(), time_constant_s=0.0)
    with pytest.raises(InvalidInput):
        DriveModel(cram_limits, straight(), watchdog_s=-1.0)
    with pytest.raises(InvalidInput, match="dt"):
        DriveModel(cram_limits, straight()).step(0.0)
