"""`Status.of`, the controller's per-tick constructor, is `Status(**values)` without its cost
(and `Command.of` is `Command(...)`; `classify`'s lookup is its computation).

It writes the instance dict directly instead of going through the frozen dataclass's
`__init__`; these tests hold it to the dataclass's own constructor on real statuses.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from cram_teleop.control import status as status_module
from cram_teleop.control.messages import Command
from cram_teleop.control.status import Activity, Condition, Status, classify
from real_statuses import tracking_statuses

FIELD_NAMES = [f.name for f in dataclasses.fields(Status)]


def values_of(status: Status) -> dict:
    """Every field of a status by name, the objects themselves."""
    return {name: getattr(status, name) for name in FIELD_NAMES}


@pytest.fixture(scope="module")
def statuses() -> tuple[Status, ...]:
    return tracking_statuses()


def test_of_holds_the_same_objects_as_the_dataclass_constructor(statuses):
    for status in (statuses[0], statuses[-1]):  # without a target, then tracking one
        values = values_of(status)
        built, reference = Status.of(**values), Status(**values)
        assert type(built) is Status
        for name in FIELD_NAMES:
            assert getattr(built, name) is getattr(reference, name), name
        assert built.to_json() == reference.to_json()


def test_a_status_made_by_of_stays_frozen(statuses):
    built = Status.of(**values_of(statuses[-1]))
    with pytest.raises(dataclasses.FrozenInstanceError):
        built.tick = 0  # type: ignore[misc]
    changed = dataclasses.replace(built, tick=built.tick + 1)  # the dataclass path still works
    assert changed.tick == built.tick + 1 and built.tick == statuses[-1].tick


def test_of_refuses_a_missing_field_by_name(statuses):
    values = values_of(statuses[-1])
    del values["lam"], values["clearance"]  # one without a default, one with
    with pytest.raises(TypeError, match=r"missing fields \['clearance', 'lam'\]"):
        Status.of(**values)


def test_of_refuses_an_unknown_field_by_name(statuses):
    values = values_of(statuses[-1]) | {"speed": 1.0}
    with pytest.raises(TypeError, match=r"unknown \['speed'\]"):
        Status.of(**values)


def test_command_of_is_the_dataclass_constructor():
    position, velocity = np.array([0.1, -0.2]), np.array([0.0, 1.5])
    for enabled, stop_latched in ((True, False), (False, True)):
        built = Command.of(position, velocity, enabled, stop_latched)
        reference = Command(position, velocity, enabled, stop_latched)
        assert type(built) is Command and built == reference
        assert built.position is position and built.velocity is velocity
        assert (built.enabled, built.stop_latched) == (enabled, stop_latched)
        with pytest.raises(dataclasses.FrozenInstanceError):
            built.enabled = not enabled  # type: ignore[misc]


def test_classify_looks_up_the_code_it_computes():
    """`classify` keeps what it computed: the same code as the computation, every time."""
    for activity in Activity:
        for r in range(len(Condition) + 1):
            for conditions in itertools.combinations(Condition, r):
                want = status_module._classify(activity, conditions)
                assert classify(activity, conditions) is want
                assert classify(activity, conditions) is want  # the second, looked up
                assert classify(activity, list(conditions)) is want  # unhashable: computed
