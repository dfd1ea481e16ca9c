"""`status_view`: the web side's typed, read-only view of a status dict.

It carries every key `status_wire` declares (a field added to `Status` is there without a
hand edit), typed (Enum members, tuples, read-only maps), plus the port's extras; a missing
key is its declared default or None; a CONTROLLER_LOST status from `controller_gone` reads
like any other. Expected values come from the real `Status` objects (their attributes), not
from the view's code.
"""

from __future__ import annotations

import dataclasses
import math
from enum import Enum
from types import MappingProxyType

import numpy as np
import pytest

from cram_teleop.control.loop import LOOP, LoopStats
from cram_teleop.control.ports import controller_gone
from cram_teleop.control.status import (
    Activity,
    Condition,
    Mode,
    Shape,
    Status,
    StatusCode,
    status_wire,
    wire,
)
from cram_teleop.control.status_view import (
    WEB_FIELDS,
    object_view,
    status_view,
    status_view_class,
    status_view_fields,
)
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.measures import Measures
from cram_teleop.core.robot import load_robot
from real_statuses import tracking_statuses

ROBOT = load_robot()
HOME = np.array(cram_configurations().q("research_home"))


@pytest.fixture(scope="module")
def statuses() -> list[Status]:
    """Real statuses: holding without a target (NaN errors), then tracking one."""
    return list(tracking_statuses())


def expected(value):
    """A `Status` attribute as the view must type it (written here, not taken from it)."""
    if value is None or isinstance(value, Enum | bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return tuple(None if not math.isfinite(x) else float(x) for x in value)
    if isinstance(value, tuple) and not isinstance(value, Measures):
        return tuple(value)
    if isinstance(value, dict):
        return value
    raise AssertionError(f"no expectation for {type(value).__name__}")


def read(view, f: dataclasses.Field):
    """A field's value in the view: top level by the field's name, a dotted key nested."""
    key = f.metadata["wire"].key or f.name
    if "." in key:
        group, member = key.split(".")
        return getattr(getattr(view, group), member)
    return getattr(view, f.name)


def test_the_view_exposes_every_field_status_wire_declares_with_its_value(statuses):
    for s in (statuses[0], statuses[-1]):
        view = status_view(s.to_json())
        for f in dataclasses.fields(Status):
            value = getattr(s, f.name)
            got = read(view, f)
            if f.name == "target":
                assert (got is None) == (value is None)
                if value is not None:
                    assert got.position == expected(np.asarray(value.position))
                    assert got.wxyz == expected(np.asarray(value.wxyz))
            elif f.name == "clearance":
                assert got.min_m == value.min_m
                assert got.pair == tuple(value.pair)
                assert got.points == tuple(expected(p) for p in value.points_base)
            elif f.name == "measures":
                for name in Measures._fields:
                    assert getattr(got, name) == expected(float(getattr(value, name))), name
            else:
                assert got == expected(value), f.name
    # and nothing else than those keys and the port's extras: the view's attributes are
    # exactly the declared tree (nested objects included)
    tree = {  # attribute names: the JSON keys, but `Status.lam` for "lambda" (a keyword)
        ("lam" if f.key == "lambda" else f.key): (
            {g.key for g in f.json.fields} if isinstance(f.json, Shape) else None
        )
        for f in status_wire()
    }
    view = status_view(statuses[-1].to_json() | {"loop": {}})
    have = {
        a.name: (
            {g.name for g in dataclasses.fields(getattr(view, a.name))}
            if dataclasses.is_dataclass(getattr(view, a.name))
            else None
        )
        for a in dataclasses.fields(view)
    }
    assert {k: v for k, v in have.items() if k not in {w.key for w in WEB_FIELDS}} == tree


def test_a_field_added_to_the_status_reaches_the_view_without_a_hand_edit(statuses):
    @dataclasses.dataclass(frozen=True)
    class Extended(Status):
        grip_force: float = dataclasses.field(
            default=0.0, metadata=wire("gripper force [N]", nullable=True)
        )
        grip_mode: Mode = dataclasses.field(default=Mode.HOLD, metadata=wire("a mode"))
        tool_position: np.ndarray | None = dataclasses.field(
            default=None, metadata=wire("[m]", json=list[float], key="tool.position")
        )

    base = statuses[-1]
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(Status)}
    ext = Extended(
        **fields, grip_force=2.5, grip_mode=Mode.TARGET, tool_position=np.array([1.0, 2.0, 3.0])
    )
    view = status_view(ext.to_json(), Extended)
    assert view.grip_force == 2.5
    assert view.grip_mode is Mode.TARGET
    assert view.tool.position == (1.0, 2.0, 3.0)
    assert view.ee.position == expected(base.ee_position)
    # the field's declared default when a controller without it sends its status
    old = status_view(base.to_json(), Extended)
    assert old.grip_force == 0.0 and old.grip_mode is Mode.HOLD and old.tool is None
    assert "grip_force" not in {f.name for f in dataclasses.fields(status_view_class())}


def test_values_are_typed_enums_tuples_and_read_only_maps(statuses):
    s = statuses[-1]
    d = s.to_json() | {"conditions": ["NEAR_SINGULAR", "JOINT_LIMIT"]}
    view = status_view(d)
    assert view.code is s.code and isinstance(view.code, StatusCode)
    assert view.activity is s.activity and isinstance(view.activity, Activity)
    assert view.mode is s.mode
    assert view.conditions == (Condition.NEAR_SINGULAR, Condition.JOINT_LIMIT)
    assert all(type(c) is Condition for c in view.conditions)
    assert isinstance(view.q_command, tuple) and isinstance(view.ee.wxyz, tuple)
    assert isinstance(view.drive_faults, MappingProxyType)
    # an enum value given as the enum (an in-process port) is the same member
    assert status_view({**d, "code": StatusCode.TRACKING}).code is StatusCode.TRACKING


def test_the_view_is_frozen_and_does_not_follow_the_dict(statuses):
    d = statuses[-1].to_json()
    view = status_view(d)
    with pytest.raises(dataclasses.FrozenInstanceError):
        view.code = StatusCode.ESTOP
    with pytest.raises(dataclasses.FrozenInstanceError):
        view.ee.position = (0.0, 0.0, 0.0)
    with pytest.raises(TypeError):
        view.drive_faults["x"] = 1
    before = view.q_command
    d["q_command"][0] = 123.0
    d["drive_faults"]["x"] = 1
    assert view.q_command == before and "x" not in view.drive_faults


def test_a_controller_of_another_version_reads_as_none_or_the_declared_default(statuses):
    view = status_view({})
    fields = {f.name: getattr(view, f.name) for f in dataclasses.fields(view)}
    defaults = {
        "drive_fault": "",
        "drive_faults": {},
        "controller_connected": True,
        "environment_version": 0,  # a controller before environments were replaceable
    }
    assert {k: v for k, v in fields.items() if v is not None} == defaults
    # a code this version does not know stays the string that came; other keys are kept
    newer = status_view(statuses[-1].to_json() | {"code": "NEW_CODE", "extra": 1})
    assert newer.code == "NEW_CODE" and not isinstance(newer.code, StatusCode)
    assert newer.mode is statuses[-1].mode


def test_a_controller_lost_status_reads_as_the_last_one_marked_lost(statuses):
    s = statuses[-1]
    d = s.to_json() | {"loop": {"rate_hz": 499.5, "rate_setpoint_hz": 500.0}}
    alive = status_view(d)
    gone = status_view(controller_gone(d))
    assert alive.controller_connected is True  # absent: true
    assert gone.code is StatusCode.CONTROLLER_LOST
    assert gone.controller_connected is False and gone.enabled is False
    assert gone.ee == alive.ee and gone.q_command == alive.q_command
    assert gone.loop.rate_hz == 499.5 and gone.loop.overruns is None


def test_the_port_extras_and_nested_objects_are_declared_once():
    keys = [f.key for f in status_view_fields()]
    assert keys == [*(f.key for f in status_wire()), "loop", "controller_connected"]
    from cram_teleop.control.status import MEASURES

    m = object_view(MEASURES, {"hmmi": 0.2})
    assert m.hmmi == 0.2 and m.whim is None
    assert object_view(MEASURES, m) is m and object_view(MEASURES, None) is None
    view = status_view({"code": "IDLE"})
    assert status_view(view) is view
    with pytest.raises(TypeError, match="mapping"):
        status_view(["IDLE"])


def test_the_loop_statistics_are_declared_once_by_loop_stats():
    """`LOOP` (the status's ``loop`` object) has one key per `LoopStats` field, then the
    configured rate; `LoopStats.to_json` writes exactly those keys, NaN as null, and the
    view reads them back."""
    stats = LoopStats(
        rate_hz=499.5,
        period_error_median_s=1e-6,
        period_error_p99_s=2e-5,
        period_error_max_s=math.nan,
        overruns=3,
    )
    names = [f.name for f in dataclasses.fields(LoopStats)]
    assert [f.key for f in LOOP.fields] == [*names, "rate_setpoint_hz"]
    d = stats.to_json(500.0)
    assert list(d) == [f.key for f in LOOP.fields]
    assert d["period_error_max_s"] is None and d["rate_setpoint_hz"] == 500.0
    view = object_view(LOOP, d)
    assert view.rate_hz == stats.rate_hz and view.overruns == stats.overruns
    assert view.period_error_p99_s == stats.period_error_p99_s
