"""The inspection scenario: from HOME, under the access port, to every inspection point of an
environment, in three variants of the controller.

Each point is one simulated session (`scenarios.run_session`: the real `Controller` and
`ControlLoop` on the simulated drive, in simulated time) from the named HOME pose. Its pose
targets, each `HOLD_S` after the previous, are the forward kinematics of three
configurations (`_waypoints`): the tip under the port's centre, above it in the bay, and on
the point (the point's `witness_q`, with its orientation). The variants:

* `free`: no environment in the controller (the paper's law alone; the walls are only
  measured afterwards);
* `damper`: the environment loaded: the velocity damper and the guard (`control.space`);
* `damper+clearance`: the same with the clearance null-space term
  (`clearance_null_space_rate` = `CLEARANCE_RATE`).

(The null-space term works on the pairs that the environment's checker sees, so it has no
variant without the damper.)

Per point and variant: reached (the position error on the last target below the
controller's `converged_position_m`), the time from the start to that, the least clearance
of every commanded configuration (measured afterwards by a second checker, all pairs), and
the least harmonic isotropy Delta_H (eq. 17) and the largest damping factor lambda along the
way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.core.collision import CollisionChecker, Environment
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.robot import Robot
from cram_teleop.research.scenarios import Scenario, ScriptedTarget, pose_of, run_session
from cram_teleop.research.witness import find_witness

__all__ = ["CLEARANCE_RATE", "HOLD_S", "VARIANTS", "PointResult", "run_inspection", "to_markdown"]

HOLD_S = 2.5
"""Time per waypoint [s]: the approach gain brings a 0.3 m step to within 0.5 mm in ~2 s."""
CLEARANCE_RATE = 2.0
"""k_c of the `damper+clearance` variant [1/s]."""
VARIANTS = ("free", "damper", "damper+clearance")


@dataclass(frozen=True)
class PointResult:
    """One inspection point in one variant.

    Attributes:
        point: the inspection point's name.
        variant: one of `VARIANTS`.
        reached: the last target's position error fell below `converged_position_m`.
        time_s: simulated time from the start to that [s] (nan when not reached).
        min_clearance_m: the least clearance over every commanded configuration [m]
            (negative: through a wall).
        final_error_m: the position error at the end [m].
        min_harmonic_isotropy: the least Delta_H along the way.
        max_lambda: the largest damping factor along the way [m^2].
        duration_s: the session's length [s].
    """

    point: str
    variant: str
    reached: bool
    time_s: float
    min_clearance_m: float
    final_error_m: float
    min_harmonic_isotropy: float
    max_lambda: float
    duration_s: float


PORT_BELOW_M = (0.0, 0.105, 1.20)
"""Tip waypoint under the port's centre [m] (the floor's underside is at 1.28 m)."""
PORT_ABOVE_M = (0.0, 0.105, 1.45)
"""Tip waypoint above the port's centre [m], inside the bay."""


def _waypoints(robot: Robot, checker: CollisionChecker, q0, witness) -> list[np.ndarray]:
    """Configurations with the tip under the port, above it, and on the point: each found by
    `research.witness.find_witness` seeded from the witness and from the previous one, so
    that consecutive targets are near each other in joint space; the joint-space
    interpolation where the search finds nothing."""
    path, prev = [], np.asarray(q0, dtype=float)
    for k, tip in enumerate((PORT_BELOW_M, PORT_ABOVE_M)):
        q = find_witness(robot, checker, tip, (prev, witness), starts=5)
        path.append(q if q is not None else q0 + (witness - q0) * (k + 1) / 3.0)
        prev = path[-1]
    return [*path, witness]


def _scenario(robot: Robot, name: str, q0: np.ndarray, path: list[np.ndarray]) -> Scenario:
    targets = tuple(ScriptedTarget(HOLD_S * k, pose_of(robot, q)) for k, q in enumerate(path))
    return Scenario(name, f"HOME to {name}", tuple(q0), HOLD_S * (len(path) + 1), targets)


def run_inspection(
    robot: Robot,
    environment: Environment,
    witnesses: dict[str, Sequence[float]],
    *,
    variants: Sequence[str] = VARIANTS,
    config: ControllerConfig | None = None,
) -> list[PointResult]:
    """Run every point of `witnesses` (name -> witness_q) in every variant.

    Args:
        robot: the robot.
        environment: the environment (its inspection points name the targets).
        witnesses: a configuration per inspection point that reaches it (the waypoints).
        variants: which of `VARIANTS`.
        config: the controller configuration (default: the table's defaults).
    """
    base = ControllerConfig.from_robot(robot) if config is None else config
    q0 = np.asarray(cram_configurations().q("research_home"), dtype=float)
    oracle = CollisionChecker(robot, environment)
    results = []
    for name, witness in witnesses.items():
        path = _waypoints(robot, oracle, q0, np.asarray(witness, dtype=float))
        scenario = _scenario(robot, name, q0, path)
        for variant in variants:
            if variant not in VARIANTS:
                raise ValueError(f"variant {variant!r}: expected one of {VARIANTS}")
            config = base
            if variant == "damper+clearance":
                config = base.patched({"clearance_null_space_rate": CLEARANCE_RATE})
            checker = None if variant == "free" else CollisionChecker(robot, environment)
            trace = run_session(robot, config, scenario, actual_pose=False, checker=checker)
            results.append(_result(name, variant, trace, oracle, config, scenario))
    return results


def _result(name, variant, trace, oracle, config, scenario) -> PointResult:
    last = trace.t >= scenario.targets[-1].t - 1e-9
    err = np.asarray(trace.error_position)
    hit = np.flatnonzero(last & (err < config.converged_position_m))
    clearance = min(float(oracle.clearance(q).min_m) for q in trace.q_command)
    return PointResult(
        point=name,
        variant=variant,
        reached=bool(hit.size),
        time_s=float(trace.t[hit[0]]) if hit.size else math.nan,
        min_clearance_m=clearance,
        final_error_m=float(err[-1]),
        min_harmonic_isotropy=float(np.nanmin(trace.measures["harmonic_isotropy"])),
        max_lambda=float(np.nanmax(trace.lam)),
        duration_s=scenario.duration_s,
    )


def to_markdown(results: Sequence[PointResult]) -> str:
    """The results as a Markdown table, and a line per variant with the totals."""
    lines = [
        "| point | variant | reached | time [s] | min clearance [mm] | final error [mm] "
        "| min Δ_H | max λ [m²] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        time = "–" if math.isnan(r.time_s) else f"{r.time_s:.2f}"
        lines.append(
            f"| {r.point} | {r.variant} | {'yes' if r.reached else 'no'} | {time} | "
            f"{r.min_clearance_m * 1e3:.1f} | {r.final_error_m * 1e3:.2f} | "
            f"{r.min_harmonic_isotropy:.3f} | {r.max_lambda:.4f} |"
        )
    lines.append("")
    for v in dict.fromkeys(r.variant for r in results):
        rs = [r for r in results if r.variant == v]
        lines.append(
            f"- `{v}`: {sum(r.reached for r in rs)} of {len(rs)} reached, least clearance "
            f"{min(r.min_clearance_m for r in rs) * 1e3:.1f} mm"
        )
    return "\n".join(lines) + "\n"
