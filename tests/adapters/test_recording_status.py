"""`/cram/status` encoded from the `Status` object (`StatusEncoder`): the bytes of the
JSON path (`Status.to_json`, `status_to_proto`, the generic compiled encoder), for the
controller's statuses and for every kind of field value."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cram_teleop.adapters import recording_channels as channels
from cram_teleop.adapters import recording_proto as proto
from cram_teleop.adapters.recording_status import StatusEncoder
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Controller
from cram_teleop.control.messages import MeasuredState, TickInputs
from cram_teleop.control.status import Activity, Condition, Mode, Status, StatusCode
from cram_teleop.core.clearance import Clearance
from cram_teleop.core.inputs import PoseTarget
from cram_teleop.core.measures import Measures
from cram_teleop.core.robot import load_robot

SCHEMA = channels.status_schema(Status)
FAST = StatusEncoder(SCHEMA, Status)
_REFERENCE = proto.compile_encoder(SCHEMA)
_ROWS = channels.status_row_keys(Status)
Q0 = np.array([0.65, 0.51, -0.54, -0.3, 0.67, -0.84, 0.74, -0.89, 0.01, -0.54, -0.3, 0.34])


def reference(status: Status) -> bytes:
    """The JSON path the recorder took before: what the file's readers were tested with."""
    return _REFERENCE(channels.status_to_proto(status.to_json(), _ROWS))


def controller_statuses() -> list[Status]:
    """A session's statuses: before the drive reports, without and with detail (measures),
    tracking a target."""
    robot = load_robot()
    config = ControllerConfig.from_robot(robot)
    ctrl = Controller(robot, config, Q0)
    T = robot.fk(Q0)
    target = (PoseTarget(T[:3, 3] + 0.02, np.array([1.0, 0.0, 0.0, 0.0])), 0.0, "t")
    out = [ctrl.tick(0.002, TickInputs())[1]]
    for k in range(2, 400):
        inputs = TickInputs(measured=MeasuredState(ctrl.q.copy(), k, k * config.dt))
        if k == 200:
            inputs.target = target
        out.append(ctrl.tick(k * config.dt, inputs, detail=k % 2 == 0)[1])
    return out


BASE = controller_statuses()


def test_the_controller_s_statuses_encode_as_through_their_json_form():
    kinds = set()
    for s in BASE:
        assert FAST(s) == reference(s)
        kinds.add((s.q_measured is None, s.target is None, s.measures is None))
    assert {(True, True, False), (False, True, True), (False, False, False)} <= kinds


any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
int64 = st.integers(-(2**63), 2**63 - 1)
text = st.text(max_size=12)
vector3 = st.lists(finite, min_size=3, max_size=3).map(np.array)


@st.composite
def varied(draw) -> Status:
    """A controller status with any value in each kind of field: scalars non-finite too
    (null, so absent), empty and non-ASCII strings, any conditions, counts and nesting."""
    s = draw(st.sampled_from(BASE))
    measures = draw(st.none() | st.builds(Measures, *([any_float] * len(Measures._fields))))
    clearance = draw(
        st.none()
        | st.builds(
            Clearance,
            any_float,
            st.tuples(text, text),
            st.lists(finite, min_size=6, max_size=6).map(lambda v: np.array(v).reshape(2, 3)),
        )
    )
    target = draw(st.none() | st.builds(PoseTarget, vector3, vector3.map(lambda v: v / 2)))
    faults = draw(st.dictionaries(st.sampled_from(["non_finite", "sequence", "x"]), int64))
    return dataclasses.replace(
        s,
        tick=draw(int64),
        time=draw(any_float),
        code=draw(st.sampled_from(list(StatusCode))),
        activity=draw(st.sampled_from(list(Activity))),
        conditions=tuple(draw(st.lists(st.sampled_from(list(Condition)), max_size=4))),
        mode=draw(st.sampled_from(list(Mode))),
        source=draw(text),
        q_measured=draw(st.none() | st.just(s.q_command * 0.5)),
        target=target,
        measures=measures,
        lam=draw(any_float),
        error_position=draw(any_float),
        error_rotation=draw(any_float),
        drive_connected=draw(st.booleans()),
        enabled=draw(st.booleans()),
        stop_latched=draw(st.booleans()),
        rejected=draw(int64),
        last_rejection=draw(text),
        config_version=draw(int64),
        drive_fault=draw(text),
        drive_faults=faults,
        clearance=clearance,
        environment=draw(st.none() | text),
        environment_version=draw(int64),
    )


@settings(max_examples=300, deadline=None)
@given(s=varied())
def test_any_status_encodes_as_through_its_json_form(s):
    assert FAST(s) == reference(s)
    # and twice: the second time from the values kept (strings, conditions, counts)
    assert FAST(s) == reference(s)


def test_a_nan_inside_a_vector_is_written_as_its_bits():
    """The one difference (see the module doc of `recording_status`): the JSON path turns
    it into null, which a packed double field cannot hold, so the status was lost."""
    q = BASE[-1].q_command.copy()
    q[3] = math.nan
    s = dataclasses.replace(BASE[-1], q_command=q)
    got = proto.decode(SCHEMA, FAST(s))["q_command"]
    assert np.asarray(got).tobytes() == q.tobytes()
