"""The status is defined once (`cram_teleop.control.status.Status`): the API's state model and
the recording's status schema carry exactly its JSON keys, and a field added to the type
reaches both. A recording made before the schema was derived (format version 1) still reads
and replays bit for bit.

`data/session-v1.mcap` was recorded by the version before this change (format version 1):
`research.scenarios.run_session` of the "straighten" scenario shortened to 0.6 s, at 50 Hz.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from cram_teleop.adapters.api.models import StateOut, StatusOut, status_model
from cram_teleop.adapters.recorder import FORMAT_VERSION, TOPICS, read_recording
from cram_teleop.app.replay import replay_recording
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.loop import LOOP
from cram_teleop.control.status import Status, status_json_schema, status_wire, wire
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.robot import load_robot
from cram_teleop.research.scenarios import comparison_scenarios, run_session
from real_statuses import tracking_statuses

ROBOT = load_robot()
HOME = np.array(cram_configurations().q("research_home"))
V1_RECORDING = Path(__file__).parent / "data" / "session-v1.mcap"
WEB_EXTRAS = {"loop", "controller_connected", "age_s", "fresh", "lease_holder"}
MAPS = {"drive_faults"}  # counts by kind: a map, not an object with fixed keys


def statuses() -> list[Status]:
    """Real statuses: holding before the drive settles (NaN errors, no target), then
    tracking a target (a target, finite errors, measures)."""
    return list(tracking_statuses())


def key_tree(d: dict) -> dict:
    """The keys of a JSON object, objects nested: {key: subtree or None}."""
    return {k: key_tree(v) if isinstance(v, dict) and k not in MAPS else None for k, v in d.items()}


def model_tree(model) -> dict:
    """The same of a pydantic model, by alias (the JSON keys)."""
    out = {}
    for name, f in model.model_fields.items():
        sub = [a for a in getattr(f.annotation, "__args__", (f.annotation,)) if a is not None]
        nested = next((a for a in sub if isinstance(a, type) and hasattr(a, "model_fields")), None)
        out[f.alias or name] = None if nested is None else model_tree(nested)
    return out


def schema_tree(schema: dict) -> dict:
    """The same of a JSON Schema object."""
    props = schema.get("properties", {})
    return {k: schema_tree(v) if "properties" in v else None for k, v in props.items()}


def validate(value, schema: dict, where: str = "$") -> None:
    """A small JSON Schema check (type, enum, properties, required, items,
    additionalProperties), written here independently of the schema's generator."""
    types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
    kinds = {
        "null": value is None,
        "boolean": isinstance(value, bool),
        "integer": isinstance(value, int) and not isinstance(value, bool),
        "number": isinstance(value, int | float) and not isinstance(value, bool),
        "string": isinstance(value, str),
        "array": isinstance(value, list),
        "object": isinstance(value, dict),
    }
    if not any(kinds[t] for t in types):
        raise ValueError(f"{where}: {value!r} is not {types}")
    if "enum" in schema and value not in schema["enum"]:
        raise ValueError(f"{where}: {value!r} not in {schema['enum']}")
    if isinstance(value, dict):
        for key in schema.get("required", ()):
            if key not in value:
                raise ValueError(f"{where}: {key} missing")
        for key, v in value.items():
            sub = schema.get("properties", {}).get(key) or schema.get("additionalProperties")
            if sub is None:
                raise ValueError(f"{where}: {key} not in the schema")
            validate(v, sub, f"{where}.{key}")
    if isinstance(value, list):
        for i, v in enumerate(value):
            validate(v, schema["items"], f"{where}[{i}]")


def test_api_model_and_recording_schema_carry_exactly_the_status_fields():
    sts = statuses()
    emitted = key_tree(sts[-1].to_json())  # with a target and measures: every nested key
    assert {"ee", "target", "measures", "lambda", "drive_faults", "clearance"} <= emitted.keys()
    assert emitted["clearance"] == {"min_m": None, "pair": None, "points": None}
    assert emitted["ee"] == {"position": None, "wxyz": None}
    assert model_tree(StatusOut) == emitted
    assert schema_tree(status_json_schema()) == emitted
    state = model_tree(StateOut)
    assert {k: v for k, v in state.items() if k not in WEB_EXTRAS} == emitted
    assert state.keys() - emitted.keys() == WEB_EXTRAS
    assert list(state["loop"]) == [f.key for f in LOOP.fields]  # every loop statistic
    # the recording's channel carries that schema
    assert [f.key for f in status_wire()] == list(emitted)


def test_every_status_fits_the_schema_and_the_api_model():
    schema = status_json_schema()
    for s in statuses()[::20] + statuses()[-3:]:
        d = s.to_json()
        json.dumps(d, allow_nan=False)  # strict JSON
        validate(d, schema)
        assert StatusOut.model_validate(d).model_dump(mode="json", by_alias=True) == d
    d = statuses()[-1].to_json()
    for key, bad in [("code", "BOGUS"), ("rejected", "3"), ("ee", None), ("conditions", ["X"])]:
        with pytest.raises(ValueError, match=key):
            validate({**d, key: bad}, schema)
    missing = dict(d)
    del missing["stop_latched"]
    with pytest.raises(ValueError, match="stop_latched"):
        validate(missing, schema)


def test_a_field_added_to_the_status_reaches_its_json_the_api_model_and_the_schema():
    @dataclasses.dataclass(frozen=True)
    class Extended(Status):
        grip_force: float = dataclasses.field(
            default=0.0, metadata=wire("gripper force [N]", nullable=True)
        )
        tool_pose_position: np.ndarray | None = dataclasses.field(
            default=None, metadata=wire("[m]", json=list[float], key="tool.position")
        )

    base = statuses()[-1]
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(Status)}
    ext = Extended(**fields, grip_force=2.5, tool_pose_position=np.array([1.0, 2.0, 3.0]))
    d = ext.to_json()
    assert d["grip_force"] == 2.5 and d["tool"] == {"position": [1.0, 2.0, 3.0]}
    schema = status_json_schema(Extended)
    assert schema["properties"]["grip_force"]["type"] == ["number", "null"]
    assert schema_tree(schema) == key_tree(d)
    model = status_model(status_wire(Extended), "ExtendedOut")
    assert model_tree(model) == key_tree(d)
    assert model.model_validate(d).grip_force == 2.5
    validate(d, schema)


def test_a_new_recording_is_version_4_with_the_derived_status_schema(tmp_path):
    """The status channel's protobuf schema is the one derived from `Status`, and what it
    reads back is the JSON form, valid against the derived JSON Schema."""
    from mcap.reader import make_reader

    from cram_teleop.adapters.recording_channels import status_schema
    from cram_teleop.adapters.recording_proto import descriptor_set

    path = tmp_path / "session.mcap"
    scenario = next(s for s in comparison_scenarios(ROBOT) if s.name == "straighten")
    config = ControllerConfig.from_robot(ROBOT).patched({"rate_hz": 50.0})
    run_session(ROBOT, config, scenario.shortened(0.6), record_to=path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert by_topic[TOPICS["status"]].encoding == "protobuf"
    assert by_topic[TOPICS["status"]].data == descriptor_set(status_schema())
    rec = read_recording(path)
    assert FORMAT_VERSION == 4 and rec.session["format_version"] == 4
    schema = status_json_schema()
    for t in rec.ticks:  # a simulated session records every tick's status
        validate(t.status, schema)
    assert any(t.status["target"] is not None for t in rec.ticks)
    assert replay_recording(rec).bit_exact


def test_a_version_1_recording_reads_and_replays_bit_exact():
    rec = read_recording(V1_RECORDING)
    assert rec.session["format_version"] == 1 and not rec.truncated
    assert len(rec.ticks) == 46 and rec.missing_ticks() == []
    moving = [t for t in rec.ticks if any(t.command["velocity"])]
    assert moving, "the fixture moves the arm (else bit-exact replay proves little)"
    for t in rec.ticks:  # its statuses read as today's type
        StatusOut.model_validate(t.status)
    report = replay_recording(rec)
    assert report.bit_exact and report.code_mismatches == 0 and report.ticks == 46
