"""The status's measures are computed when read (`DeferredMeasures`), and detail changes nothing
else: commands, codes and conditions are the same with and without it.

The loop asks for detail on every tick while a tick hook (the recorder) is on, and the
measures are then computed only for the statuses that are read. NEAR_SINGULAR depends on
Δ_H, which a tick with detail and a tick without take from the same place (the step's
kernel; the reference tick's own eager path): two controllers fed the same inputs, one with
detail on every tick and one on every fifth, must agree bit for bit on everything but the
measures of the ticks the second did not ask for.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import pickle
import threading

import numpy as np
import pytest

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import (
    Condition,
    Controller,
    MeasuredState,
    StatusCode,
    TickInputs,
)
from cram_teleop.control.status import DeferredMeasures, Status
from cram_teleop.core import measures as core_measures
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.inputs import parse_pose
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz

ROBOT = load_robot()
HOME = np.array(cram_configurations().q("research_home"))  # well-conditioned (Δ_H ~ 0.65)
STRAIGHT = np.array(cram_configurations().q("straight"))  # singular (Δ_H = 0)
# On the line between them, Δ_H rises from 0 to 0.65; the threshold (0.1) is near 0.38 of it
START, INTO, OUT = (STRAIGHT + f * (HOME - STRAIGHT) for f in (0.45, 0.3, 0.5))
FIELDS = [f.name for f in dataclasses.fields(Status)]


def pose_of(q):
    T = ROBOT.fk(q)
    return parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3]))


def run(compiled: bool, detail_every: int, ticks: int = 1200):
    """Ticks of a controller from just outside the singular region: a target inside it, then
    one outside again, an ideal drive; detail on every `detail_every`-th tick."""
    config = ControllerConfig.from_robot(ROBOT)
    ctrl = Controller(ROBOT, config, START, compiled=compiled)
    q, out = START.copy(), []
    for k in range(1, ticks + 1):
        t = k * config.dt
        inputs = TickInputs(measured=MeasuredState(q.copy(), k, t), drive_alive=True)
        if k == 160:
            inputs.target = (pose_of(INTO), t, "test")
        elif k == 160 + ticks // 2:
            inputs.target = (pose_of(OUT), t, "test")
        cmd, status = ctrl.tick(t, inputs, detail=k % detail_every == 0)
        if cmd.enabled:
            q = cmd.position.copy()
        out.append((cmd, status))
    return out


@pytest.fixture(scope="module", params=[True, False], ids=["compiled", "reference"])
def pair(request):
    return run(request.param, 1), run(request.param, 5)


def test_detail_changes_no_command_code_or_condition(pair):
    every, fifth = pair
    codes = [s.code for _, s in every]
    assert StatusCode.NEAR_SINGULAR in codes and StatusCode.TRACKING in codes  # both regions
    for (c1, s1), (c2, s2) in zip(every, fifth, strict=True):
        assert c1.position.tobytes() == c2.position.tobytes(), s1.tick
        assert c1.velocity.tobytes() == c2.velocity.tobytes(), s1.tick
        assert (c1.enabled, c1.stop_latched) == (c2.enabled, c2.stop_latched)
        for name in FIELDS:
            if name == "measures":
                continue
            a, b = getattr(s1, name), getattr(s2, name)
            if isinstance(a, np.ndarray):
                assert a.tobytes() == b.tobytes(), (s1.tick, name)
            elif hasattr(a, "to_json"):  # the target
                assert a.to_json() == b.to_json(), (s1.tick, name)
            elif isinstance(a, float):
                assert np.float64(a).tobytes() == np.float64(b).tobytes(), (s1.tick, name)
            else:
                assert a == b, (s1.tick, name)


def test_near_singular_follows_the_harmonic_isotropy_of_the_measures(pair):
    """The condition and the measures it is read from agree on every tick: Δ_H of the
    status's measures below the threshold exactly when NEAR_SINGULAR holds."""
    every, _ = pair
    threshold = ControllerConfig.from_robot(ROBOT).ik.threshold
    for _, s in every:
        singular = s.measures.harmonic_isotropy < threshold
        assert singular == (Condition.NEAR_SINGULAR in s.conditions), s.tick


def test_the_measures_are_the_same_with_and_without_detail_where_both_have_them(pair):
    every, fifth = pair
    changes = 0
    for (_, s1), (_, s2) in zip(every, fifth, strict=True):
        assert s1.measures is not None
        if s2.tick % 5 == 0 or s2.code is not fifth[s2.tick - 2][1].code:
            changes += s2.tick % 5 != 0
            assert np.array(s1.measures).tobytes() == np.array(s2.measures).tobytes(), s1.tick
        else:
            assert s2.measures is None, s2.tick  # not asked for, no change of code
    assert changes >= 1  # a change of code on a tick without detail carries its measures


def test_the_measures_are_those_of_the_ticks_start_configuration(pair):
    """Against Pinocchio's Jacobian at the configuration the tick started from (the
    command of the tick before), through the measures' own eager function."""
    every, _ = pair
    W = ControllerConfig.from_robot(ROBOT).ik.W
    for (c0, _), (_, s) in list(itertools.pairwise(every))[::25]:
        _, J = ROBOT.kinematics(c0.position)
        want = core_measures.all_measures(J[:3][:, ROBOT.is_revolute], W)
        np.testing.assert_allclose(tuple(s.measures), tuple(want), rtol=1e-12, atol=1e-15)


def deferred_status() -> tuple[Status, np.ndarray, np.ndarray]:
    _, J = ROBOT.kinematics(START)
    block, W = J[:3][:, ROBOT.is_revolute], ControllerConfig.from_robot(ROBOT).ik.W
    (_, status), *_ = run(True, 1, ticks=1)
    values = {name: getattr(status, name) for name in FIELDS}
    values["measures"] = DeferredMeasures(block, W)
    return Status.of(**values), block, W


def test_a_deferred_measure_reads_as_the_eager_one_and_is_computed_once():
    status, block, W = deferred_status()
    eager = core_measures.all_measures(block, W)
    first = status.measures
    assert np.array(first).tobytes() == np.array(eager).tobytes()
    assert status.measures is first  # kept after the first read
    values = {name: getattr(status, name) for name in FIELDS}
    assert Status(**values) == status
    assert status.to_json() == Status(**values).to_json()


def test_a_deferred_status_copies_pickles_and_replaces_with_its_measures():
    status, block, W = deferred_status()
    eager = tuple(core_measures.all_measures(block, W))
    for other in (
        copy.copy(status),
        copy.deepcopy(status),
        pickle.loads(pickle.dumps(status)),
        dataclasses.replace(status, tick=status.tick + 1),
    ):
        assert tuple(other.measures) == eager
    assert tuple(status.measures) == eager


def test_threads_reading_a_deferred_measure_at_once_read_the_same_value():
    status, block, W = deferred_status()
    eager = np.array(core_measures.all_measures(block, W)).tobytes()
    start, seen = threading.Barrier(4), []

    def read():
        start.wait()
        seen.append(np.array(status.measures).tobytes())

    threads = [threading.Thread(target=read) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen == [eager] * 4
