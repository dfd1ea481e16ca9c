"""Scripted sessions and the simulated session runner: the real control loop closing on the
simulated drive, in simulated time.

`run_session` builds a `Controller` and a `ControlLoop` with a simulated clock, and each tick
(500 Hz by default):

1. submits the scripted pose targets that are due (as the gamepad or the gizmo would, through
   `ControlLoop.submit_target`);
2. runs `ControlLoop.step_once` (mailboxes, `Controller.tick`, command sink, tick hooks: the
   same code path as the live loop thread, without the thread and the sleeping);
3. steps `DriveModel` (first-order lag servos with velocity and acceleration limits) by dt
   with the command, and submits its position as the measured state for the next tick.

Before the scenario's t = 0 the drive streams until the controller has enabled (it waits for a
steady state stream on a first connection); those pre-roll ticks are recorded but not in the
trace.

Simulated time runs as fast as the computer allows (for CRAM about 1.5-2x faster than real
time on the 2-core development machine when it is otherwise idle: 30 000 ticks in 35-40 s of
CPU); it is the same computation as in real time, only without the waiting. A
`SessionRecorder` can be attached (it then waits for room in its queue instead of dropping,
since the simulation outruns real time).

The scripted sessions start from chosen joint configurations. The gamepad session's
waypoints were checked reachable with `ik.solve`; the comparison's targets are forward
kinematics of configurations within the limits (reachable by construction) or deliberately
beyond reach (to drive the arm onto its workspace boundary, where it straightens and
becomes singular).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import Command, Controller, Status, TickInputs
from cram_teleop.control.loop import ControlLoop
from cram_teleop.core import measures
from cram_teleop.core.collision import CollisionChecker
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.drive_model import DriveModel
from cram_teleop.core.ik import StepPlan
from cram_teleop.core.inputs import PoseTarget, parse_pose
from cram_teleop.core.robot import Robot
from cram_teleop.core.transforms import matrix_to_wxyz, wxyz_to_matrix
from cram_teleop.research.trace import (
    Scenario,
    ScriptedTarget,
    SessionTrace,
    min_jerk,
    wxyz_to_rotvec,
    wxyz_to_rpy,
)
from cram_teleop.research.trace import slerp as _slerp

__all__ = [
    "GAMEPAD_WAYPOINTS",
    "MEASURE_NAMES",
    "Scenario",
    "ScriptedTarget",
    "SessionTrace",
    "block_measures",
    "comparison_scenarios",
    "gamepad_session",
    "min_jerk",
    "pose_of",
    "run_session",
    "trace_from_recording",
    "wxyz_to_rotvec",
    "wxyz_to_rpy",
]

MAX_PREROLL_S = 2.0
"""Longest wait for the controller to enable on the simulated drive [s]."""

_NAMED = {"CRAM_STRAIGHT": "straight", "HOME": "research_home"}
"""Module attributes read from CRAM's named configurations (`core.configurations`) when first
used: `CRAM_STRAIGHT`, the straight (singular) start pose of the paper's simulation
[m, rad x 11]; `HOME`, a well-conditioned configuration (Δ_H ≈ 0.65), the start of several
scenarios."""


def __getattr__(name: str) -> tuple[float, ...]:
    if name in _NAMED:
        return cram_configurations().q(_NAMED[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


MEASURE_NAMES = measures.Measures._fields
"""The manipulability measures a trace carries (`core.measures.Measures`), in its order."""


def pose_of(robot: Robot, q: Sequence[float]) -> PoseTarget:
    """The end-effector pose at q as a validated pose target."""
    T = robot.fk(np.asarray(q, dtype=float))
    return parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3]))


# --- the runner ----------------------------------------------------------------------------


class _SimClock:
    """The loop's clock in a simulation: the time is set by the runner."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class _NullSink:
    """CommandSink of the simulation: the runner hands `step_once`'s command to the drive."""

    def publish_command(self, position, velocity, flags) -> None:
        pass


class _Collector:
    """Tick hook keeping every (command, status)."""

    def __init__(self) -> None:
        self.commands: list[Command] = []
        self.statuses: list[Status] = []

    def __call__(self, cmd: Command, status: Status, inputs: TickInputs) -> None:
        self.commands.append(cmd)
        self.statuses.append(status)


def run_session(
    robot: Robot,
    config: ControllerConfig,
    scenario: Scenario,
    *,
    drive_time_constant_s: float = 0.02,
    record_to: str | Path | None = None,
    probe_ik: bool = False,
    actual_pose: bool = True,
    progress: Callable[[int], None] | None = None,
    progress_every: int = 500,
    checker: CollisionChecker | None = None,
) -> SessionTrace:
    """Run `scenario` through the control loop and the simulated drive in simulated time.

    Args:
        robot: the robot.
        config: the controller configuration (its `rate_hz` sets the tick period).
        scenario: start configuration, targets and length.
        drive_time_constant_s: the drive servos' lag [s].
        record_to: write the session to this MCAP file as the server would.
        probe_ik: also compute, every tick, the unconstrained IK step from the same state
            (`SessionTrace.ik_speed`): the velocity command the damping alone shapes.
        actual_pose: compute the FK of the drive's positions (`actual_position`).
        progress: called with the number of ticks done since the previous call.
        progress_every: ticks between `progress` calls.
        checker: an environment's pairs: the controller runs in it (`control.space`).

    Returns:
        The per-tick trace.
    """
    q0 = np.asarray(scenario.q0, dtype=float)
    controller = Controller(robot, config, q0, checker=checker)
    clock = _SimClock()
    loop = ControlLoop(controller, _NullSink(), clock=clock, status_every=1)
    collect = _Collector()
    loop.add_tick_hook(collect)
    recorder = None
    if record_to is not None:
        from cram_teleop.adapters.recorder import SessionRecorder, robot_info

        recorder = SessionRecorder(
            record_to,
            controller,
            robot_info(robot, None, None),
            source="simulation",
            notes={"scenario": scenario.name, "description": scenario.description},
            clock=clock,
            block_when_full=True,
            status_every=1,  # offline: every tick's status, for the figures
        ).start()
        loop.add_tick_hook(recorder.on_tick)
    drive = DriveModel(robot.limits, q0, time_constant_s=drive_time_constant_s)
    dt = config.dt
    n_ticks = round(scenario.duration_s / dt)
    actual = np.empty((n_ticks, robot.n))
    targets = scenario.targets
    next_target = 0
    seq = 0

    def tick(t: float):
        nonlocal seq
        clock.t = t
        cmd, status = loop.step_once()
        sample = drive.step(
            dt,
            cmd.position,
            command_velocity=cmd.velocity,
            enabled=cmd.enabled,
            stop=cmd.stop_latched,
        )
        seq += 1
        loop.submit_measured(sample.position, seq)
        return status, sample

    loop.submit_measured(drive.position, seq)
    try:
        # Pre-roll: the controller enables once the drive's state stream has been steady for
        # a moment; the scenario's clock starts on the first enabled tick.
        preroll = 0
        while True:
            preroll += 1
            status, _ = tick(preroll * dt)
            if status.enabled:
                break
            if preroll * dt > MAX_PREROLL_S:
                raise RuntimeError(f"the controller did not enable within {MAX_PREROLL_S} s")
        q_start = np.array(status.q_command)
        collect.commands.clear()
        collect.statuses.clear()
        t0 = preroll * dt
        for k in range(1, n_ticks + 1):
            while next_target < len(targets) and targets[next_target].t <= k * dt + 1e-9:
                clock.t = t0 + k * dt
                loop.submit_target(targets[next_target].target, "script")
                next_target += 1
            _, sample = tick(t0 + k * dt)
            actual[k - 1] = sample.position
            if progress is not None and k % progress_every == 0:
                progress(progress_every)
    finally:
        if recorder is not None:
            recorder.close()
    if progress is not None and n_ticks % progress_every:
        progress(n_ticks % progress_every)
    trace = _trace(robot, config, scenario, collect, actual, t0)
    trace.preroll_ticks = preroll
    if probe_ik:
        trace.ik_speed = _probe_ik(robot, config, trace, q_start)
    if actual_pose:
        trace.actual_position, trace.actual_wxyz = _fk_batch(robot, trace.q_actual)
    return trace


def _trace(robot, config, scenario, collect: _Collector, actual, t0: float) -> SessionTrace:
    st = collect.statuses
    n = len(st)
    nan3, nan4 = np.full(3, np.nan), np.full(4, np.nan)
    ms = {
        name: np.array([np.nan if s.measures is None else getattr(s.measures, name) for s in st])
        for name in MEASURE_NAMES
    }
    limits = robot.limits
    return SessionTrace(
        name=scenario.name,
        t=np.array([s.time for s in st]) - t0,
        q_command=np.array([c.position for c in collect.commands]).reshape(n, robot.n),
        q_actual=actual[:n],
        velocity_command=np.array([c.velocity for c in collect.commands]).reshape(n, robot.n),
        target_position=np.array([nan3 if s.target is None else s.target.position for s in st]),
        target_wxyz=np.array([nan4 if s.target is None else s.target.wxyz for s in st]),
        ee_position=np.array([s.ee_position for s in st]),
        ee_wxyz=np.array([s.ee_wxyz for s in st]),
        measures=ms,
        lam=np.array([s.lam for s in st]),
        error_position=np.array([s.error_position for s in st]),
        error_rotation=np.array([s.error_rotation for s in st]),
        code=[s.code.value for s in st],
        mode=[s.mode.value for s in st],
        ik_speed=np.full(n, np.nan),
        q_min=np.array(limits.q_min),
        q_max=np.array(limits.q_max),
        is_revolute=np.array(robot.is_revolute),
        dt=config.dt,
        steps=scenario.steps,
    )


def _probe_ik(robot: Robot, config: ControllerConfig, trace: SessionTrace, q0) -> np.ndarray:
    """Largest revolute joint speed of the unconstrained IK step at each tick's start state.

    The step is eq. (21) with the tick's damping and self-motion, bounded only by the
    position limits (no velocity, acceleration or end-effector speed limit): what the paper's
    Fig. 4 measures, and what the controller's limits then cut down.
    """
    params = config.tick_params()
    limits = config.joint_limits(robot)
    plan = StepPlan(robot.copy(), params, limits)
    rev = robot.is_revolute
    out = np.full(len(trace), np.nan)
    q_prev = np.clip(q0, limits.q_min, limits.q_max)
    T_cache: dict[bytes, np.ndarray] = {}
    for k in range(len(trace)):
        if trace.mode[k] == "TARGET" and not np.isnan(trace.target_position[k, 0]):
            key = trace.target_position[k].tobytes() + trace.target_wxyz[k].tobytes()
            T = T_cache.get(key)
            if T is None:
                T = np.eye(4)
                T[:3, :3] = wxyz_to_matrix(trace.target_wxyz[k])
                T[:3, 3] = trace.target_position[k]
                T_cache[key] = T
            r = plan.step(q_prev, T)
            out[k] = float(np.max(np.abs(r.dq[rev]))) / trace.dt
        q_prev = trace.q_command[k]
    return out


def _fk_batch(robot: Robot, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pos = np.empty((qs.shape[0], 3))
    wxyz = np.empty((qs.shape[0], 4))
    for i, q in enumerate(qs):
        T = robot.fk(q)
        pos[i] = T[:3, 3]
        wxyz[i] = matrix_to_wxyz(T[:3, :3])
    return pos, wxyz


def block_measures(robot: Robot, q: np.ndarray, W: np.ndarray | None = None) -> measures.Measures:
    """All measures of the translational x revolute block at q."""
    J = robot.kinematics(np.asarray(q, dtype=float)).J_base
    return measures.all_measures(measures.jacobian_block(J, robot.is_revolute), W)


# --- scripted sessions ---------------------------------------------------------------------

GAMEPAD_RATE_HZ = 50.0
"""How often the scripted gamepad sends the desired pose [Hz]."""

GAMEPAD_WAYPOINTS: tuple[
    tuple[float, float, tuple[float, float, float], tuple[float, ...]], ...
] = (
    # (move time [s], hold time [s], position [m], rotation vector from the start [rad])
    (0.0, 1.5, (0.0, 0.105, 1.719), (0.0, 0.0, 0.0)),  # the straight, singular start
    (4.0, 1.0, (0.35, 0.105, 1.45), (0.35, 0.0, 0.0)),  # out sideways, rolling
    (6.0, 1.0, (-0.35, 0.40, 1.25), (0.0, -0.5, 0.0)),  # across, pitching
    (6.0, 1.0, (0.45, 0.45, 0.95), (0.0, math.pi / 2, 0.0)),  # tool pointing sideways
    (6.0, 1.0, (0.35, -0.3, 0.55), (0.0, 2.6, 0.0)),  # down and curled back: folding
    (6.0, 1.0, (-0.3, 0.1, 0.6), (-2.0, 0.0, 0.0)),  # curled the other way
    (12.0, 1.5, (0.05, 0.105, 2.30), (0.0, 0.0, 0.0)),  # up to full extension: straightening
    (6.0, 1.0, (0.75, 0.105, 1.5), (0.0, 1.4, 0.0)),  # reaching out sideways
    (4.0, 1.0, (0.0, 0.105, 1.6), (0.0, 0.0, 0.0)),  # home
)


def _rotvec_to_wxyz(rv) -> np.ndarray:
    rv = np.asarray(rv, dtype=float)
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = rv / angle
    return np.r_[math.cos(angle / 2), math.sin(angle / 2) * axis]


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def gamepad_session(robot: Robot, duration_s: float | None = None) -> Scenario:
    """The Fig. 6 session: a gamepad-like stream of desired poses sweeping the workspace.

    Starts at the straight singular pose q = [0.65 m, 0, ..., 0]; the desired pose moves
    between `GAMEPAD_WAYPOINTS` along minimum-jerk profiles (position) and slerps
    (orientation, rotation vectors taken from the start orientation), holding at each, and is
    sent at `GAMEPAD_RATE_HZ`, as a gamepad integrating its sticks would. About 60 s.

    Args:
        robot: CRAM (the start orientation is its FK at the straight pose).
        duration_s: cut the session short (tests); default the whole script.
    """
    straight = cram_configurations().q("straight")
    T0 = robot.fk(np.asarray(straight, dtype=float))
    q_start = matrix_to_wxyz(T0[:3, :3])
    knots = []  # (t_start, t_end, p0, p1, q0, q1)
    t = 0.0
    prev_p = np.asarray(GAMEPAD_WAYPOINTS[0][2], dtype=float)
    prev_q = _quat_mul(_rotvec_to_wxyz(GAMEPAD_WAYPOINTS[0][3]), q_start)
    for move, hold, p, rv in GAMEPAD_WAYPOINTS:
        p = np.asarray(p, dtype=float)
        q = _quat_mul(_rotvec_to_wxyz(rv), q_start)
        knots.append((t, t + move, prev_p, p, prev_q, q))
        t += move + hold
        prev_p, prev_q = p, q
    total = t if duration_s is None else min(duration_s, t)
    period = 1.0 / GAMEPAD_RATE_HZ
    targets = []
    for i in range(math.floor(total / period) + 1):
        ti = i * period
        p, q = prev_p, prev_q
        for t0, t1, p0, p1, q0, q1 in knots:
            if ti < t0:
                break
            s = 1.0 if t1 <= t0 else float(min_jerk((ti - t0) / (t1 - t0)))
            p, q = p0 + s * (p1 - p0), _slerp(q0, q1, s)
        targets.append(ScriptedTarget(ti, parse_pose(p, q)))
    return Scenario(
        "gamepad",
        "gamepad-like sweep of the workspace from the straight singular pose (Fig. 6)",
        straight,
        total,
        tuple(targets),
    )


def _near_straight_zigzag(amplitude: float = 0.04) -> tuple[float, ...]:
    a = amplitude
    return (0.65, a, a, -a, -a, a, a, -a, -a, a, a, 0.0)


def comparison_scenarios(robot: Robot) -> list[Scenario]:
    """The damping comparison's target-step trajectories (section "Damping comparison" of
    docs/damping-comparison.md): one away from singularities and three that pass close to
    them, by straightening, folding and reaching the workspace boundary.
    """
    q_home = cram_configurations().q("research_home")  # `HOME` of this module
    home = np.asarray(q_home, dtype=float)
    rng = np.random.default_rng(3)
    mid = [
        pose_of(robot, home + np.r_[0.0, rng.uniform(-0.25, 0.25, robot.n - 1)]) for _ in range(3)
    ]
    # straightening: along the prismatic axis to and beyond full extension (z_max ~ 2.367 m)
    bent = (1.0, 0.3, 0.2, 0.3, -0.2, 0.3, 0.2, 0.3, -0.2, 0.2, 0.1, 0.0)
    up = np.array([1.0, 0.0, 0.0, 0.0])
    # folding: from nearly straight, pull the end effector back along the arm's own axis,
    # which the revolute joints can only do by folding out of the singularity
    zig = _near_straight_zigzag()
    p_zig = robot.fk(np.asarray(zig))[:3, 3]
    # boundary: stretch sideways to and beyond the reach, slide along it, come back
    lateral = pose_of(robot, (0.9, 0.0, -0.8, 0.0, -0.4, 0.0, -0.2, 0.0, -0.1, 0.0, 0.0, 0.0))
    beyond = lateral.position + np.array([0.15, 0.0, 0.0])

    def steps(*items):
        return tuple(ScriptedTarget(t, target) for t, target in items)

    out = [
        Scenario(
            "mid",
            "three steps between well-conditioned poses around HOME (away from singularities)",
            q_home,
            6.0,
            steps((0.2, mid[0]), (2.2, mid[1]), (4.2, mid[2])),
        ),
        Scenario(
            "straighten",
            "up the prismatic axis to full extension, beyond it (unreachable), and back",
            bent,
            6.5,
            steps(
                (0.2, parse_pose([0.0, 0.105, 2.30], up)),
                (2.7, parse_pose([0.0, 0.105, 2.40], up)),
                (4.7, parse_pose([0.05, 0.105, 2.30], up)),
            ),
        ),
        Scenario(
            "fold",
            "from nearly straight, 0.8 m back along the arm's axis (folds out of the singularity)",
            zig,
            8.0,
            steps(
                (0.2, parse_pose([p_zig[0], p_zig[1], 0.9], up)),
                (6.0, parse_pose([p_zig[0] + 0.1, p_zig[1], 0.9], up)),
            ),
        ),
        Scenario(
            "boundary",
            "sideways to the reach, 0.15 m beyond it, along it, and back inside",
            q_home,
            8.0,
            steps(
                (0.2, lateral),
                (3.2, parse_pose(beyond, lateral.wxyz)),
                (5.0, parse_pose(beyond + np.array([0.0, 0.0, 0.15]), lateral.wxyz)),
                (6.5, lateral),
            ),
        ),
    ]
    return [
        Scenario(
            s.name, s.description, s.q0, s.duration_s, s.targets, tuple(x.t for x in s.targets)
        )
        for s in out
    ]


def trace_from_recording(recording, robot: Robot | None = None) -> SessionTrace:
    """A `SessionTrace` of a recorded session (`adapters.recorder.Recording`).

    One row per tick with a recorded status (every tick of a simulated session; a live
    format-3 file has one every few ticks). `q_actual` is the measured state the controller
    had at each tick (NaN before the drive reported); with `robot`, `actual_position` /
    `actual_wxyz` are its forward kinematics.
    """
    ticks = [t for t in recording.ticks if t.status is not None]  # format 3: not on all
    info = recording.session.get("robot", {})
    n = int(info.get("n") or len(ticks[0].status["q_command"]))
    N = len(ticks)

    def num(x):
        return np.nan if x is None else float(x)

    st = [t.status for t in ticks]
    t0 = st[0]["time"] if st else 0.0
    q_meas = np.full((N, n), np.nan)
    for i, s in enumerate(st):
        if s["q_measured"] is not None:
            q_meas[i] = s["q_measured"]
    nan3, nan4 = [np.nan] * 3, [np.nan] * 4
    ms = {
        name: np.array([num((s["measures"] or {}).get(name)) for s in st]) for name in MEASURE_NAMES
    }
    trace = SessionTrace(
        name=recording.path.name,
        t=np.array([s["time"] for s in st]) - t0,
        q_command=np.array([s["q_command"] for s in st], dtype=float).reshape(N, n),
        q_actual=q_meas,
        velocity_command=np.array([t.command["velocity"] for t in ticks], dtype=float).reshape(
            N, n
        ),
        target_position=np.array(
            [nan3 if s["target"] is None else s["target"]["position"] for s in st], dtype=float
        ).reshape(N, 3),
        target_wxyz=np.array(
            [nan4 if s["target"] is None else s["target"]["wxyz"] for s in st], dtype=float
        ).reshape(N, 4),
        ee_position=np.array([s["ee"]["position"] for s in st], dtype=float).reshape(N, 3),
        ee_wxyz=np.array([s["ee"]["wxyz"] for s in st], dtype=float).reshape(N, 4),
        measures=ms,
        lam=np.array([num(s["lambda"]) for s in st]),
        error_position=np.array([num(s["error_position"]) for s in st]),
        error_rotation=np.array([num(s["error_rotation"]) for s in st]),
        code=[s["code"] for s in st],
        mode=[s["mode"] for s in st],
        ik_speed=np.full(N, np.nan),
        q_min=np.array(info.get("q_min") or [-np.inf] * n, dtype=float),
        q_max=np.array(info.get("q_max") or [np.inf] * n, dtype=float),
        is_revolute=np.array(info.get("is_revolute") or [True] * n, dtype=bool),
        dt=1.0 / float(recording.session.get("rate_hz") or 500.0),
    )
    if robot is not None:
        ok = ~np.isnan(q_meas[:, 0])
        pos, wxyz = np.full((N, 3), np.nan), np.full((N, 4), np.nan)
        if ok.any():
            pos[ok], wxyz[ok] = _fk_batch(robot, q_meas[ok])
        trace.actual_position, trace.actual_wxyz = pos, wxyz
    return trace
