"""`control.config_view`: the configuration typed from the one table of tunables."""

from __future__ import annotations

import math
from dataclasses import fields

import pytest

from cram_teleop.control import tunables as table
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.config_view import config_view
from cram_teleop.core.robot import load_robot
from cram_teleop.errors import InvalidInput

ROBOT = load_robot()


def flat_config() -> dict:
    """The flat form `GET /config` answers: `ControllerConfig.to_json`, IK keys lifted."""
    d = ControllerConfig.from_robot(ROBOT).to_json()
    flat = {k: v for k, v in d.items() if k != "ik"}
    flat.update(d.get("ik") or {})
    return flat


def test_every_row_is_a_field_with_the_configuration_s_value():
    flat = flat_config()
    view = config_view(flat)
    for t in table.tunables():
        got = getattr(view, t.name)
        if t.name not in flat:
            assert got is None
        elif t.kind == "choice":
            assert got is t.choices(flat[t.name])
        elif t.kind in ("weights", "per_joint"):
            assert isinstance(got, tuple)
        else:
            assert got == float(flat[t.name])


def test_a_row_added_to_the_table_is_a_field_without_anything_else(monkeypatch):
    row = table.Tunable("test_gain", "1/s", "a gain added by the test", 0.5, 0.0, 10.0)
    monkeypatch.setattr(table, "TUNABLES", (*table.TUNABLES, row))
    view = config_view({**flat_config(), "test_gain": 2.0})
    assert view.test_gain == 2.0
    meta = next(f.metadata for f in fields(view) if f.name == "test_gain")
    assert meta["unit"] == "1/s" and meta["doc"] == "a gain added by the test"


def test_keys_that_are_not_rows_go_to_extra_and_the_view_is_frozen():
    view = config_view({**flat_config(), "version": 3})
    assert view.extra["version"] == 3
    with pytest.raises(AttributeError):
        view.lambda_max = 1.0  # frozen dataclass
    with pytest.raises(TypeError):
        view.extra["version"] = 4  # read-only mapping


@pytest.mark.parametrize(
    "key, value", [("lambda_max", "big"), ("lambda_max", math.inf), ("damping", "x")]
)
def test_a_value_of_the_wrong_kind_is_refused_naming_the_key(key, value):
    with pytest.raises(InvalidInput, match=key):
        config_view({**flat_config(), key: value})
