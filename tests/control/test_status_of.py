"""`Status.of`, the controller's per-tick constructor, is `Status(**values)` without its cost.

It writes the instance dict directly instead of going through the frozen dataclass's
`__init__`; these tests hold it to the dataclass's own constructor on real statuses.
"""

from __future__ import annotations

import dataclasses

import pytest

from cram_teleop.control.status import Status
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
