"""The session recording's format: channels, JSON encodings and JSON Schemas (no I/O).

What `cram_teleop.adapters.recorder` writes and `cram_teleop.adapters.recording_reader` reads
back; the channels are listed in the recorder's docstring and in docs/research.md. The
``/cram/status`` message is `Status.to_json` and its schema `status_json_schema()`, both
derived from the `Status` type; the other channels' schemas are written out here.

Floats are written by Python's `json` (shortest repr), so every value read back is the same
float, bit for bit: the basis of bit-exact replay.
"""

from __future__ import annotations

import enum
import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from cram_teleop.control.config import ControllerConfig, upgraded_json
from cram_teleop.control.messages import Command, Event, EventKind, MeasuredState, TickInputs
from cram_teleop.control.status import Status, status_json_schema
from cram_teleop.core.inputs import JointJog, PoseTarget, TwistJog
from cram_teleop.core.jsonsafe import json_safe
from cram_teleop.core.robot import Robot
from cram_teleop.errors import CramError

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "SCHEMAS",
    "SCHEMA_NAMES",
    "TOPICS",
    "RecordingError",
    "command_to_json",
    "config_from_json",
    "finite_json",
    "json_default",
    "robot_info",
    "status_to_json",
    "tick_inputs_from_json",
    "tick_inputs_to_json",
]

FORMAT = "cram-teleop-session"
FORMAT_VERSION = 4
"""Version 4: ``/cram/tick`` writes the command only on the ticks with a status (and a
CRC-32 of the commands of the ticks between), the time and the measured position as the
error of a prediction from the ticks before (`recording_channels.TickEncoder`, lossless);
the other channels are as in version 3. Version 3: ``/cram/tick`` and ``/cram/status`` are
protobuf (schemas in `cram_teleop.adapters.recording_channels`, encoding in
`recording_proto`), and a status is written every few ticks and at every change (replay
recomputes the rest); they read back as the same dicts as before. Version 2: the
``/cram/status`` JSON Schema is generated from `Status`; its messages are as in version 1.
Files of all four versions read and replay."""
TOPICS = {
    "session": "/cram/session",
    "config": "/cram/config",
    "tick": "/cram/tick",
    "status": "/cram/status",
    "recorder": "/cram/recorder",
    "event": "/cram/event",
    "environment": "/cram/environment",
}


class RecordingError(CramError):
    """A file is not a readable CRAM session recording."""


# --- JSON encodings ------------------------------------------------------------------------


finite_json = json_safe
"""`value` with every non-finite float replaced by None (strict JSON, as Foxglove wants)."""


def status_to_json(status: Status) -> dict:
    """The `/cram/status` message: `Status.to_json` (strict JSON: NaN errors when not
    tracking, ... are None)."""
    return status.to_json()


def json_default(value: Any) -> Any:
    """numpy values and str enums in event payloads (`ControllerConfig.patched` converts the
    nested "ik" dict of a config event in place: W to an array, damping to an enum)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, enum.Enum):
        return value.value
    raise TypeError(f"cannot record a {type(value).__name__} as JSON")


def floats(a) -> list[float]:
    return np.asarray(a, dtype=float).tolist()


def tick_inputs_to_json(inputs: TickInputs) -> dict:
    """What the controller consumed in one tick, as JSON (the "inputs" of `/cram/tick`)."""
    target = twist = joint_jog = measured = None
    if inputs.target is not None:
        t, at, source = inputs.target
        target = {
            "position": floats(t.position),
            "wxyz": floats(t.wxyz),
            "received_at": at,
            "source": source,
        }
    if inputs.twist is not None:
        j, at, source = inputs.twist
        twist = {
            "linear": floats(j.linear),
            "angular": floats(j.angular),
            "frame": j.frame,
            "duration": j.duration,
            "received_at": at,
            "source": source,
        }
    if inputs.joint_jog is not None:
        j, at, source = inputs.joint_jog
        joint_jog = {
            "velocity": floats(j.velocity),
            "duration": j.duration,
            "received_at": at,
            "source": source,
        }
    if inputs.measured is not None:
        m = inputs.measured
        measured = {
            "position": floats(m.position),
            "seq": int(m.seq),
            "received_at": m.received_at,
            "flags": int(m.flags),
        }
    return {
        "target": target,
        "twist": twist,
        "joint_jog": joint_jog,
        "measured": measured,
        "drive_alive": inputs.drive_alive,
        "events": [
            {"kind": e.kind.value, "config": e.config, "reason": e.reason, "source": e.source}
            for e in inputs.events
        ],
    }


def _array(values) -> np.ndarray:
    a = np.array(values, dtype=float)
    a.setflags(write=False)
    return a


def tick_inputs_from_json(d: dict) -> TickInputs:
    """Rebuild the `TickInputs` of a tick exactly from its "inputs" JSON (values were
    validated when recorded, so they are not re-normalised: that could change the last bit)."""
    target = twist = joint_jog = measured = None
    if (t := d.get("target")) is not None:
        target = (
            PoseTarget(_array(t["position"]), _array(t["wxyz"])),
            t["received_at"],
            t["source"],
        )
    if (j := d.get("twist")) is not None:
        jog = TwistJog(_array(j["linear"]), _array(j["angular"]), j["frame"], j["duration"])
        twist = (jog, j["received_at"], j["source"])
    if (j := d.get("joint_jog")) is not None:
        joint_jog = (JointJog(_array(j["velocity"]), j["duration"]), j["received_at"], j["source"])
    if (m := d.get("measured")) is not None:
        measured = MeasuredState(
            np.array(m["position"], dtype=float), m["seq"], m["received_at"], m["flags"]
        )
    events = [
        Event(EventKind(e["kind"]), e.get("config"), e.get("reason", ""), e.get("source", ""))
        for e in d.get("events", ())
    ]
    return TickInputs(target, twist, joint_jog, measured, d.get("drive_alive"), events)


def command_to_json(cmd: Command) -> dict:
    """A command as JSON (the "command" of `/cram/tick`)."""
    return {
        "position": floats(cmd.position),
        "velocity": floats(cmd.velocity),
        "enabled": cmd.enabled,
        "stop_latched": cmd.stop_latched,
    }


_SPACE_KEYS = (
    "influence_distance_m",
    "security_distance_m",
    "damper_gain",
    "clearance_null_space_rate",
    "security_distance_floor_m",
)
"""Tunables of the velocity damper: a recording made before them ran with no environment,
where they change nothing (their defaults rebuild it)."""


def config_from_json(robot: Robot, d: dict) -> ControllerConfig:
    """The `ControllerConfig` of a recorded `to_json` dict, for `robot`.

    Raises:
        RecordingError: the rebuilt configuration does not give back the same JSON (a
            field this version cannot set, or limits beyond this robot's drive).
    """
    try:
        config = ControllerConfig.from_json(robot, d)
    except ValueError as exc:
        raise RecordingError(f"recorded configuration not valid for this robot: {exc}") from exc
    rebuilt = config.to_json()
    for key in ("ee_speed_cap", "ee_angular_speed_cap", *_SPACE_KEYS):
        if key not in d:  # not in recordings made before the caps or the confined space
            rebuilt.pop(key)
    if rebuilt != upgraded_json(d):  # a former name (ik.alpha) is read as its tunable
        raise RecordingError("recorded configuration cannot be rebuilt exactly")
    return config


def robot_info(robot: Robot, urdf: str | Path | None, ee_frame: str | None) -> dict:
    """What the session channel says about the robot: enough to load it again and to check
    that it is the same (SHA-256 of the URDF text; `urdf` None means CRAM's default)."""
    from cram_teleop.core import description

    path = Path(urdf) if urdf is not None else description.default_urdf_path()
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        digest = None
    lim = robot.limits
    return {
        "urdf": None if urdf is None else str(urdf),
        "ee_frame": ee_frame,
        "urdf_sha256": digest,
        "n": robot.n,
        "joint_names": list(robot.joint_names),
        "is_revolute": robot.is_revolute.tolist(),
        "q_min": floats(lim.q_min),
        "q_max": floats(lim.q_max),
        "v_max": floats(lim.v_max),
        "a_max": floats(lim.a_max),
    }


# --- JSON Schemas of the channels (for Foxglove) ------------------------------------------

_VEC = {"type": "array", "items": {"type": "number"}}
_OBJ = "object"


def _obj(props: dict, nullable: bool = False) -> dict:
    return {"type": [_OBJ, "null"] if nullable else _OBJ, "properties": props}


SCHEMAS: dict[str, dict] = {
    "session": _obj(
        {
            "format": {"type": "string"},
            "format_version": {"type": "integer"},
            "software_version": {"type": "string"},
            "source": {"type": "string"},
            "started_at_unix_s": {"type": "number"},
            "clock_offset_s": {"type": "number"},
            "rate_hz": {"type": "number"},
            "q_initial": _VEC,
            "enable_on_connect": {"type": "boolean"},
            "start_stopped": {"type": "boolean"},
            "tick": {"type": "string", "enum": ["compiled", "reference"]},
            "robot": {"type": "object"},
            "notes": {"type": "object"},
        }
    ),
    "config": _obj(
        {
            "tick": {"type": "integer"},
            "config_version": {"type": "integer"},
            "config": {"type": "object"},
        }
    ),
    "tick": _obj(
        {
            "tick": {"type": "integer"},
            "now": {"type": "number"},
            "inputs": _obj(
                {
                    "target": _obj(
                        {
                            "position": _VEC,
                            "wxyz": _VEC,
                            "received_at": {"type": "number"},
                            "source": {"type": "string"},
                        },
                        nullable=True,
                    ),
                    "twist": _obj(
                        {
                            "linear": _VEC,
                            "angular": _VEC,
                            "frame": {"type": "string"},
                            "duration": {"type": "number"},
                            "received_at": {"type": "number"},
                            "source": {"type": "string"},
                        },
                        nullable=True,
                    ),
                    "joint_jog": _obj(
                        {
                            "velocity": _VEC,
                            "duration": {"type": "number"},
                            "received_at": {"type": "number"},
                            "source": {"type": "string"},
                        },
                        nullable=True,
                    ),
                    "measured": _obj(
                        {
                            "position": _VEC,
                            "seq": {"type": "integer"},
                            "received_at": {"type": "number"},
                            "flags": {"type": "integer"},
                        },
                        nullable=True,
                    ),
                    "drive_alive": {"type": ["boolean", "null"]},
                    "events": {
                        "type": "array",
                        "items": _obj(
                            {
                                "kind": {"type": "string"},
                                "config": {"type": ["object", "null"]},
                                "reason": {"type": "string"},
                                "source": {"type": "string"},
                            }
                        ),
                    },
                }
            ),
            "command": _obj(
                {
                    "position": _VEC,
                    "velocity": _VEC,
                    "enabled": {"type": "boolean"},
                    "stop_latched": {"type": "boolean"},
                }
            ),
        }
    ),
    "status": status_json_schema(),  # derived from the `Status` type
    "event": _obj(
        {
            "kind": {"type": "string"},
            "tick": {"type": "integer"},
            "time": {"type": "number"},
            "reason": {"type": "string"},
            "source": {"type": "string"},
        }
    ),
    "environment": _obj(
        {
            "tick": {"type": "integer"},
            "environment_version": {"type": "integer"},
            "name": {"type": ["string", "null"]},
            "urdf": {"type": ["string", "null"]},
        }
    ),
    "recorder": _obj(
        {
            "written_ticks": {"type": "integer"},
            "dropped_ticks": {"type": "integer"},
            "flushed_ticks": {"type": "integer"},
            "queue_high_water": {"type": "integer"},
            "write_errors": {"type": "integer"},
            "final": {"type": "boolean"},
        }
    ),
}
SCHEMA_NAMES = {
    "session": "cram.Session",
    "config": "cram.ControllerConfig",
    "tick": "cram.Tick",
    "status": "cram.Status",
    "recorder": "cram.RecorderStats",
    "event": "cram.Transition",
    "environment": "cram.Environment",
}
