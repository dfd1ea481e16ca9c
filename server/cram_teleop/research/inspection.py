"""The inspection scenario: from HOME, under the access port, to every inspection point of an
environment, in three variants of the controller.

Each point is one simulated session (`scenarios.run_session`: the real `Controller` and
`ControlLoop` on the simulated drive, in simulated time) from the named HOME pose, driven the
way an operator would: the tip through the port and along a route into the bay, by pose
targets `WAYPOINT_S` apart and `STEP_M` apart along the route, and `HOLD_S` on the last.
The route (`route_tips`) goes beside HOME's tip, under the port (`PORT_BELOW_M`), then up
the point's witness configuration's joint centres (follow-the-leader: the witness's chain
passes through the port and around the ribs with every capsule 20 mm from everything) to
the point. Each waypoint's pose is the forward kinematics of a configuration found by the
witness search seeded from the previous waypoint's (`route`: a continuation, every pair at
least 20 mm apart), so that the targets are reachable in turn without a jump. The
variants:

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

import itertools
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

__all__ = [
    "CLEARANCE_RATE",
    "HOLD_S",
    "STEP_M",
    "VARIANTS",
    "WAYPOINT_S",
    "PointResult",
    "route",
    "route_tips",
    "run_inspection",
    "to_markdown",
]

HOLD_S = 2.5
"""Time on the last waypoint [s]: the approach gain brings a 0.3 m step to within 0.5 mm in
~2 s."""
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
"""Tip waypoint under the port, on the arm's first joint axis [m] (the floor's underside is
at 1.28 m)."""
STEP_M = 0.025
"""Spacing of the tip's waypoints along the route [m]."""
WAYPOINT_S = 0.25
"""Time per waypoint [s] (0.1 m/s along the route, under the 0.25 m/s speed limit)."""


def route_tips(robot: Robot, q0: np.ndarray, witness: np.ndarray) -> list[np.ndarray]:
    """The tip's route from q0 to the witness's tip [m] (base frame), every `STEP_M`.

    The corners: beside HOME's tip on the port axis' y, under the port (`PORT_BELOW_M`),
    then the witness's own joint centres above that, from the port up to the tip
    (follow-the-leader: the tip goes where the witness's chain lies, which passes through
    the port and keeps its capsules at least 20 mm from everything).
    """
    home = robot.fk(q0)[:3, 3]
    below = np.asarray(PORT_BELOW_M, dtype=float)
    corners = [home, np.array([home[0], below[1], below[2]]), below]
    for name, T in robot.frame_poses(witness).items():
        p = T[:3, 3]
        # zero-length links (universal joints, the wrist) share a centre: keep it once
        if name.startswith("frame_") and p[2] > below[2] and np.linalg.norm(p - corners[-1]) > 1e-6:
            corners.append(p)
    tips = []
    for a, b in itertools.pairwise(corners):
        k = max(1, math.ceil(float(np.linalg.norm(b - a)) / STEP_M))
        tips += [a + (b - a) * s for s in np.arange(1, k + 1) / k]
    return tips


def route(
    robot: Robot, checker: CollisionChecker, q0: np.ndarray, witness: np.ndarray
) -> list[np.ndarray]:
    """Configurations along `route_tips`, each found by `research.witness.find_witness`
    seeded from the previous one only (a continuation: consecutive configurations are near
    each other, every pair at least 20 mm apart). The last puts the tip on the point; it
    is not the witness (whose orientation may be far from the route's).

    Raises:
        ValueError: the search finds no configuration for a waypoint.
    """
    path, prev = [], np.asarray(q0, dtype=float)
    tips = route_tips(robot, prev, witness)
    for k, tip in enumerate(tips):
        q = find_witness(robot, checker, tip, (prev,), starts=0, iterations=100)
        if q is None:
            raise ValueError(f"no configuration for waypoint {k} of {len(tips)} at {tip}")
        path.append(q)
        prev = q
    return path


def _scenario(robot: Robot, name: str, q0: np.ndarray, path: list[np.ndarray]) -> Scenario:
    targets = tuple(ScriptedTarget(WAYPOINT_S * k, pose_of(robot, q)) for k, q in enumerate(path))
    duration = WAYPOINT_S * (len(path) - 1) + HOLD_S
    return Scenario(name, f"HOME to {name}", tuple(q0), duration, targets)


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
        witnesses: a configuration per inspection point that reaches it (the route follows
            its chain, `route_tips`).
        variants: which of `VARIANTS`.
        config: the controller configuration (default: the table's defaults).
    """
    base = ControllerConfig.from_robot(robot) if config is None else config
    q0 = np.asarray(cram_configurations().q("research_home"), dtype=float)
    oracle = CollisionChecker(robot, environment)
    results = []
    for name, witness in witnesses.items():
        path = route(robot, oracle, q0, np.asarray(witness, dtype=float))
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
