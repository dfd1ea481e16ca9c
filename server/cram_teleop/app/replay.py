"""`cram-teleop replay FILE`: feed a recorded session back through the controller.

The controller is deterministic: given the same configuration, initial state, inputs and tick
times it computes the same commands. Replay builds a `Controller` with the recorded
configuration and initial joint vector, gives it each tick's recorded `TickInputs` at the
recorded `now`, and compares what it commands with what was recorded. With the same code
the difference is 0, bit for bit; after a change to the controller, the report says where
and by how much the behaviour moved.

A version-4 file has the command of its status ticks only: replay compares those in full and,
on each, the CRC-32 of every replayed command since the one before with the CRC recorded
there; the recorder writes the command of the last tick of each flush too, so every tick's
command a file holds is still checked bit for bit (a file cut by a kill included); the
differences in size are those of the ticks with a command.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cram_teleop.errors import CramError

if TYPE_CHECKING:  # the heavy imports wait for `run` (keeps `cram-teleop --help` fast)
    from cram_teleop.adapters.recorder import Recording
    from cram_teleop.core.robot import Robot


@dataclass
class ReplayReport:
    """What a replay found.

    Attributes:
        file: the recording.
        ticks: ticks replayed.
        max_position_diff: largest |commanded position - recorded| [m or rad] (of the
            ticks with a recorded command: `commands_compared`).
        max_velocity_diff: largest |commanded velocity - recorded| [m/s or rad/s].
        max_lambda_diff: largest |λ - recorded λ| [m²].
        worst_tick: tick of the largest position difference (None if all 0).
        flag_mismatches: ticks whose enabled / stop flags differ.
        code_mismatches: ticks whose status code differs (of those with a recorded status).
        bit_exact: every command's position and velocity has the same bits as recorded
            (format 4: those written, and the CRC-32s of the others).
        missing_ticks: tick numbers absent from the file (dropped by the recorder); replay
            stops at the first, since the controller's state after it is unknown.
        truncated: the file was cut short (a killed writer).
        config_changes: configuration changes seen (each checked against the recording).
        warnings: anything else worth knowing (robot description differs, ...).
        clearance_mismatches: recorded statuses whose clearance (its least distance) differs
            from the replayed one (the recorded environments are put in force again).
        commands_compared: ticks whose recorded command was compared in full (every tick
            before format 4; the status ticks in format 4).
        crc_mismatches: format 4: recorded CRC-32s of the commands between those written in
            full that the replayed commands do not give (0 when all match).
        crc_checked: such CRCs compared (what `bit_exact` rests on between status ticks).
    """

    file: str
    ticks: int
    max_position_diff: float
    max_velocity_diff: float
    max_lambda_diff: float
    worst_tick: int | None
    flag_mismatches: int
    code_mismatches: int
    bit_exact: bool
    missing_ticks: int
    truncated: bool
    config_changes: int
    warnings: list[str]
    clearance_mismatches: int = 0
    commands_compared: int = 0
    crc_mismatches: int = 0
    crc_checked: int = 0


def robot_for(recording: Recording) -> tuple[Robot, list[str]]:
    """Load the recorded robot and list how it differs from the recording (if it does)."""
    import numpy as np

    from cram_teleop.adapters.recorder import robot_info
    from cram_teleop.core.robot import load_robot

    info = recording.session.get("robot", {})
    urdf, ee = info.get("urdf"), info.get("ee_frame")
    robot = load_robot(urdf, ee) if urdf else load_robot()
    warnings = []
    lim = robot.limits
    for key, have in (("q_min", lim.q_min), ("q_max", lim.q_max), ("v_max", lim.v_max)):
        want = info.get(key)
        if want is not None and not np.array_equal(np.asarray(want), have):
            warnings.append(f"robot {key} differs from the recording")
    digest = robot_info(robot, urdf, ee).get("urdf_sha256")
    if info.get("urdf_sha256") and digest != info["urdf_sha256"]:
        warnings.append("the URDF differs from the one recorded (SHA-256)")
    return robot, warnings


def _checker(robot: Robot, recording: Recording, message: dict | None, warnings: list[str]):
    """The `CollisionChecker` of a recorded `/cram/environment` message (None: none)."""
    from cram_teleop.core.collision import CollisionChecker, parse_environment

    if message is None or message.get("urdf") is None:
        return None
    try:
        env = parse_environment(message["urdf"], source=f"environment {message['name']!r}")
        urdf = recording.session.get("robot", {}).get("urdf")
        return CollisionChecker(robot, env, urdf_path=urdf)
    except CramError as exc:
        warnings.append(f"tick {message['tick']}: the recorded environment is not rebuilt: {exc}")
        return None


def replay_recording(recording: Recording) -> ReplayReport:
    """Replay `recording` through a fresh controller and compare the commands."""
    import numpy as np

    from cram_teleop.adapters.recorder import (
        RecordingError,
        config_from_json,
        tick_inputs_from_json,
    )
    from cram_teleop.adapters.recording_channels import commands_crc32
    from cram_teleop.control.controller import Controller

    if not recording.configs:
        raise RecordingError(f"{recording.path}: no configuration message")
    robot, warnings = robot_for(recording)
    config = config_from_json(robot, recording.configs[0]["config"])
    session = recording.session
    first_tick = recording.ticks[0].tick if recording.ticks else 1
    before = [e for e in recording.environments if e["tick"] < first_tick]
    later_environments = {e["tick"]: e for e in recording.environments if e["tick"] >= first_tick}
    controller = Controller(
        robot,
        config,
        np.asarray(session["q_initial"], dtype=float),
        enable_on_connect=bool(session["enable_on_connect"]),
        stopped=bool(session.get("start_stopped", False)),  # absent before it was recorded
        checker=_checker(robot, recording, before[-1] if before else None, warnings),
        # the tick that recorded it: files from before the compiled tick name none
        compiled=session.get("tick", "reference") == "compiled",
    )
    later_configs = {c["tick"]: c for c in recording.configs[1:]}
    missing = recording.missing_ticks()
    first_missing = missing[0] if missing else math.inf
    if recording.ticks and recording.ticks[0].tick != 1:
        warnings.append(f"the recording starts at tick {recording.ticks[0].tick}, not 1")
        first_missing = recording.ticks[0].tick
    dp = dv = dl = 0.0
    worst, worst_dp = None, 0.0
    flags = codes = changes = clearances = 0
    compared = crc_bad = crc_checked = 0
    crc = 0  # of the replayed commands since the last recorded one (format 4)
    predicted = recording.session.get("format_version", 0) >= 4  # commands on status ticks
    exact = True
    n = 0
    for rec in recording.ticks:
        if rec.tick >= first_missing:
            break
        if (env := later_environments.get(rec.tick)) is not None:  # as the loop does
            controller.replace_environment(rec.now, _checker(robot, recording, env, warnings))
        cmd, status = controller.tick(rec.now, tick_inputs_from_json(rec.inputs), detail=True)
        n += 1
        if predicted:
            crc = commands_crc32(cmd, crc)
            if rec.commands_crc32 is not None:
                crc_checked += 1
                crc_bad += crc != rec.commands_crc32
                crc = 0
        if rec.command is not None:  # format 4: only on the status ticks
            compared += 1
            want_p = np.asarray(rec.command["position"], dtype=float)
            want_v = np.asarray(rec.command["velocity"], dtype=float)
            e_p = float(np.max(np.abs(cmd.position - want_p)))
            e_v = float(np.max(np.abs(cmd.velocity - want_v)))
            if e_p > worst_dp:
                worst, worst_dp = rec.tick, e_p
            dp, dv = max(dp, e_p), max(dv, e_v)
            exact &= cmd.position.tobytes() == want_p.tobytes()
            exact &= cmd.velocity.tobytes() == want_v.tobytes()
            if (cmd.enabled, cmd.stop_latched) != (
                rec.command["enabled"],
                rec.command["stop_latched"],
            ):
                flags += 1
        st = rec.status  # None on the ticks a version-3 file wrote no status for
        if st is not None:
            codes += st["code"] != status.code.value
            if (lam := st.get("lambda")) is not None:
                dl = max(dl, abs(status.lam - lam))
            c, want = status.clearance, st.get("clearance")
            if c is None or want is None:
                clearances += (c is None) != (want is None)
            else:
                clearances += c.min_m != want["min_m"]
        if rec.tick in later_configs:
            changes += 1
            if controller.config.to_json() != later_configs[rec.tick]["config"]:
                warnings.append(f"tick {rec.tick}: the configuration differs from the recorded one")
    if not recording.ticks:
        warnings.append("the file holds no complete tick (an older format, or cut very early)")
    if missing:
        warnings.append(
            f"{len(missing)} ticks missing (dropped by the recorder), the first at tick "
            f"{missing[0]}: replay stopped there"
        )
    return ReplayReport(
        str(recording.path),
        n,
        dp,
        dv,
        dl,
        worst,
        flags,
        codes,
        exact and flags == 0 and crc_bad == 0,
        len(missing),
        recording.truncated,
        changes,
        warnings,
        clearances,
        compared,
        crc_bad,
        crc_checked,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="a session recording (.mcap)")
    parser.add_argument(
        "--tolerance",
        type=float,
        default=0.0,
        help="largest command difference accepted, in position [m, rad] and in velocity "
        "[m/s, rad/s] (default 0: exact)",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    """Exit code 0 when the replayed commands match within the tolerance, 1 when not, 2 when
    the file cannot be replayed."""
    from cram_teleop.adapters.recorder import read_recording

    try:
        report = replay_recording(read_recording(args.file))
    except CramError as exc:
        print(f"cram-teleop replay: {exc}")
        return 2
    ok = (
        report.max_position_diff <= args.tolerance
        and report.max_velocity_diff <= args.tolerance
        and report.flag_mismatches == 0
        and report.ticks > 0
        and (report.crc_mismatches == 0 or args.tolerance > 0)  # a CRC has no size
    )
    if args.json:
        print(json.dumps(asdict(report), indent=2))
    else:
        print(f"replayed {report.ticks} ticks of {report.file}")
        print(f"  largest position difference: {report.max_position_diff:.3g} [m or rad]")
        print(f"  largest velocity difference: {report.max_velocity_diff:.3g} [m/s or rad/s]")
        print(f"  largest λ difference:        {report.max_lambda_diff:.3g} [m²]")
        print(f"  bit-exact commands:          {'yes' if report.bit_exact else 'no'}")
        if report.crc_checked:
            print(
                f"  commands compared in full:   {report.commands_compared}, the others by "
                f"{report.crc_checked} CRC-32s ({report.crc_mismatches} differ)"
            )
        if report.worst_tick is not None:
            print(f"  worst tick:                  {report.worst_tick}")
        if report.clearance_mismatches:
            print(f"  clearance mismatches:        {report.clearance_mismatches}")
        if report.flag_mismatches or report.code_mismatches:
            print(
                f"  flag mismatches: {report.flag_mismatches}, "
                f"status code mismatches: {report.code_mismatches}"
            )
        if report.truncated:
            print("  the file was cut short (its writer was killed); replayed what was flushed")
        for w in report.warnings:
            print(f"  warning: {w}")
    return 0 if ok else 1
