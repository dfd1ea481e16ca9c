"""The table of tunables is what the configuration holds, checks and documents."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from cram_teleop.control import tunables as table
from cram_teleop.control.config import ControllerConfig, upgraded_json
from cram_teleop.core.ik import IKParams
from cram_teleop.core.robot import load_robot
from cram_teleop.errors import InvalidInput

ROBOT = load_robot()
DOCS = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"
NUMBERS = [t for t in table.tunables() if t.kind == "number" and not t.startup_only]


def test_every_field_of_the_configuration_is_a_row_and_every_row_has_a_home():
    rows = {t.name: t for t in table.tunables()}
    own = {f.name for f in dataclasses.fields(ControllerConfig)} - {"ik", "caps", "extra"}
    assert own <= set(rows)
    ik_fields = {f.name for f in dataclasses.fields(IKParams)}
    for t in rows.values():
        if t.group == "ik":
            assert t.name in ik_fields, t.name
        elif not t.startup_only:
            assert t.name in own, f"{t.name} would live in `extra`"
    assert ControllerConfig.from_robot(ROBOT).extra == ()


def test_the_defaults_are_the_tables():
    config = ControllerConfig.from_robot(ROBOT)
    for t in table.tunables():
        if t.default is None:
            continue
        v = config.value(t.name)
        assert (v.value if t.kind == "choice" else v) == t.default, t.name


@pytest.mark.parametrize("t", NUMBERS, ids=lambda t: t.name)
def test_each_number_is_refused_just_outside_its_range_and_taken_at_its_bounds(t):
    base = ControllerConfig.from_robot(ROBOT)
    hi = base.value(t.capped_by) if t.capped_by else t.hi
    lo = base.value(t.floored_by) if t.floored_by else t.lo  # a floor is taken (closed)
    if lo is not None:
        if t.lo_open:
            with pytest.raises(InvalidInput) as info:
                base.patched({t.name: lo})
            assert str(info.value).startswith(f"{t.name}:")
        else:
            assert base.patched({t.name: lo}).value(t.name) == lo
        below = lo - max(1e-9, 1e-9 * abs(lo))
        with pytest.raises(InvalidInput) as info:
            base.patched({t.name: below})
        assert str(info.value).startswith(f"{t.name}:")
    if hi is not None:
        assert base.patched({t.name: hi}).value(t.name) == hi
        with pytest.raises(InvalidInput) as info:
            base.patched({t.name: hi * (1 + 1e-9)})
        assert str(info.value).startswith(f"{t.name}:")


@pytest.mark.parametrize("rate_hz", [50.0, 500.0, 1000.0])
def test_the_null_space_rate_becomes_rate_times_dt_per_tick(rate_hz):
    config = ControllerConfig.from_robot(ROBOT, rate_hz=rate_hz).patched({"null_space_rate": 2.0})
    assert config.null_space_rate == 2.0
    assert config.tick_params().alpha == pytest.approx(2.0 / rate_hz, rel=1e-15)


def test_the_former_name_alpha_is_read_as_the_rate_and_not_together_with_it():
    base = ControllerConfig.from_robot(ROBOT)
    assert base.patched({"alpha": 1.5}).null_space_rate == 1.5
    assert base.patched({"ik": {"alpha": 1.5}}).null_space_rate == 1.5
    with pytest.raises(InvalidInput, match="given twice"):
        base.patched({"alpha": 1.5, "null_space_rate": 1.0})


def test_a_configuration_recorded_before_the_rename_is_rebuilt():
    now = ControllerConfig.from_robot(ROBOT).patched({"null_space_rate": 0.7}).to_json()
    before = {k: v for k, v in now.items() if k != "null_space_rate"}
    before["ik"] = {**now["ik"], "alpha": 0.7}  # the layout of format-1 recordings
    assert upgraded_json(before) == now
    assert ControllerConfig.from_json(ROBOT, before).to_json() == now


def test_a_start_up_cap_is_not_patchable():
    for t in table.tunables():
        if t.startup_only:
            with pytest.raises(InvalidInput, match="fixed when the controller starts"):
                ControllerConfig.from_robot(ROBOT).patched({t.name: 0.1})


def test_the_docs_table_is_the_generated_one():
    text = DOCS.read_text(encoding="utf-8")
    assert table.rewrite_docs(text) == text, (
        "docs/configuration.md is out of date: run "
        "`python -m cram_teleop.control.tunables docs/configuration.md`"
    )
    for t in table.tunables():
        assert f"| `{t.name}` |" in text, t.name
