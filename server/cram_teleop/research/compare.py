"""The damping comparison: the same scripted trajectories for each damping choice, and the
null-space comparison (the paper's joint-limit self-motion against WHIM ascent).

Every run is `scenarios.run_session` (the control loop closing on the simulated drive at
500 Hz) with the default configuration patched by the method's settings; the IK step is
also probed every tick without the controller's limits (`SessionTrace.ik_speed`), since the
controller caps joint speeds at v_max and the end-effector speed at 0.25 m/s, which hides
the damping's effect on the velocity commands the paper discusses (its Fig. 4).

Metrics (per scenario and pooled over them):

* peak and 99th percentile of the largest revolute joint speed per tick, as commanded and
  as the unconstrained IK step asked [rad/s];
* RMS and max position error on ticks tracking a target [m];
* time to converge after each target step: from the step to the first tick with the
  position error ≤ `converged_position_m` and the orientation error ≤
  `converged_rotation_rad` (0.5 mm and 0.5°), within that step's window [s];
* share of ticks with λ > 0 (selectivity);
* joint-limit margin: the smallest distance of a commanded joint to its limit, revolute [rad]
  and prismatic [m];
* mean and minimum Δ_W for the comparison's W (null-space comparison).
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.ik import StepPlan
from cram_teleop.core.robot import Robot, load_robot
from cram_teleop.research.claims import FAR, ComparisonResult, evaluate_claims
from cram_teleop.research.claims import fmt as _f
from cram_teleop.research.claims import near_peak as _near_peak
from cram_teleop.research.metrics import convergence_times, summarise, trace_arrays
from cram_teleop.research.scenarios import Scenario, comparison_scenarios, run_session


def paper_weights() -> tuple[tuple[float, ...], ...]:
    """The task ellipsoid W of the paper's peg-in-hole example, eq. (19), as rows: CRAM's
    ``peg_in_hole`` task weights (`core.configurations`). Also the module attribute
    `W_PAPER` (read on first use, not at import)."""
    W = cram_configurations().weights("peg_in_hole").matrix
    return tuple(tuple(float(v) for v in row) for row in W)


def __getattr__(name: str) -> tuple[tuple[float, ...], ...]:
    if name == "W_PAPER":
        return paper_weights()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass(frozen=True)
class Method:
    """A labelled configuration patch (`ControllerConfig.patched` keys)."""

    label: str
    patch: dict
    key: str


def damping_methods(W=None) -> list[Method]:
    """The damping choices compared: none, constant λ (two values), LCI, Δ, Δ_H and Δ_W,
    all with λ_max = 0.02 and M₀ = 0.1 (the paper's values) and the paper's self-motion;
    W is the task ellipsoid (3, 3) of Δ_W, `paper_weights()` when None."""
    w = [list(r) for r in (paper_weights() if W is None else W)]
    return [
        Method("none (λ = 0)", {"damping": "none", "W": w}, "none"),
        Method(
            "constant λ = 0.005",
            {"damping": "constant", "constant_lambda": 0.005, "W": w},
            "constant_0.005",
        ),
        Method(
            "constant λ = 0.02",
            {"damping": "constant", "constant_lambda": 0.02, "W": w},
            "constant_0.02",
        ),
        Method("LCI", {"damping": "lci", "W": w}, "lci"),
        Method("Δ", {"damping": "isotropy", "W": w}, "isotropy"),
        Method("Δ_H", {"damping": "harmonic_isotropy", "W": w}, "harmonic_isotropy"),
        Method("Δ_W", {"damping": "whim", "W": w}, "whim"),
    ]


def null_space_methods(W=None) -> list[Method]:
    """Self-motion choices with Δ_H damping: the paper's eq. (23), WHIM ascent, none (W as
    in `damping_methods`)."""
    w = [list(r) for r in (paper_weights() if W is None else W)]
    return [
        Method("paper, eq. (23)", {"null_space": "paper", "W": w}, "ns_paper"),
        Method("WHIM ascent (∇Δ_W)", {"null_space": "whim_ascent", "W": w}, "ns_whim_ascent"),
        Method("none", {"null_space": "none", "W": w}, "ns_none"),
    ]


IK_MAX_ITERATIONS = 1000
IK_STEP_CLAMP = (0.05, 0.3)
"""Per-iteration task clamps [m, rad] of the IK-alone iteration (`IKParams` defaults)."""


def ik_convergence(
    robot: Robot,
    config: ControllerConfig,
    scenario: Scenario,
    max_iterations: int = IK_MAX_ITERATIONS,
) -> list[int | None]:
    """Iterations of the IK step alone (eq. 21, no controller) to converge on each target.

    The paper's scheme without the controller's velocity, acceleration and end-effector
    speed limits: from the scenario's start (then from where the previous target left it),
    the IK step with the configuration's damping and self-motion, task clamps of 5 cm and
    0.3 rad per iteration and the joint position limits, until the errors are within the
    convergence tolerances (None if not within `max_iterations`).
    """
    params = config.tick_params().with_changes(
        max_linear_step=IK_STEP_CLAMP[0], max_angular_step=IK_STEP_CLAMP[1]
    )
    limits = config.joint_limits(robot)
    plan = StepPlan(robot, params, limits)
    q = np.clip(np.asarray(scenario.q0, dtype=float), limits.q_min, limits.q_max)
    out: list[int | None] = []
    for step in scenario.targets:
        T = step.target.T_base_target
        done = None
        for i in range(max_iterations):
            r = plan.step(q, T)
            if (
                r.error_position <= config.converged_position_m
                and r.error_rotation <= config.converged_rotation_rad
            ):
                done = i
                break
            q = r.q
        out.append(done)
    return out


# --- running -------------------------------------------------------------------------------


def _copy(patch: dict) -> dict:
    """A deep copy (`ControllerConfig.patched` converts the values it is given in place)."""
    return json.loads(json.dumps(patch))


@functools.lru_cache(maxsize=1)
def _robot() -> Robot:
    return load_robot()


@functools.lru_cache(maxsize=4)
def _scenarios(duration_s: float | None) -> dict[str, Scenario]:
    out = {}
    for s in comparison_scenarios(_robot()):
        out[s.name] = s if duration_s is None else s.shortened(duration_s)
    return out


def _run_job(
    job: tuple[str, dict, str, float | None, bool],
) -> tuple[str, str, dict, dict, float]:
    """One (method, scenario) run; top-level so a process pool can call it."""
    key, patch, scenario_name, duration_s, probe = job
    robot = _robot()
    config = ControllerConfig.from_robot(robot).patched(_copy(patch))
    scenario = _scenarios(duration_s)[scenario_name]
    started = time.perf_counter()
    trace = run_session(robot, config, scenario, probe_ik=probe, actual_pose=False)
    conv = convergence_times(trace, config)
    ik_iter = ik_convergence(robot, config, scenario) if probe else []
    extra = {"conv": conv, "ik": ik_iter}
    return key, scenario_name, trace_arrays(trace), extra, time.perf_counter() - started


def run_comparison(
    *,
    scenario_names: Sequence[str] | None = None,
    methods: Sequence[Method] | None = None,
    ns_methods: Sequence[Method] | None = None,
    duration_s: float | None = None,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
    W=None,
) -> ComparisonResult:
    """Run every method on every scenario and gather the metrics.

    Args:
        scenario_names: subset of `comparison_scenarios` (default all).
        methods: damping methods (default `damping_methods()`).
        ns_methods: null-space methods (default `null_space_methods()`; [] to skip).
        duration_s: cut each scenario to this length (quick runs, tests).
        workers: processes (1: in this process).
        progress: called as progress(jobs done, jobs total).
        W: the task ellipsoid (3, 3) of the default methods and of the report;
            `paper_weights()` when None.
    """
    started = time.perf_counter()
    W = paper_weights() if W is None else W
    methods = list(damping_methods(W) if methods is None else methods)
    ns_methods = list(null_space_methods(W) if ns_methods is None else ns_methods)
    all_scen = _scenarios(duration_s)
    names = list(all_scen) if scenario_names is None else list(scenario_names)
    unknown = set(names) - set(all_scen)
    if unknown:
        raise ValueError(f"unknown scenario(s) {sorted(unknown)}; known: {list(all_scen)}")
    # one run per distinct configuration (the paper's self-motion with Δ_H damping is both
    # a damping method and a null-space method)
    robot = _robot()
    effective = {
        m.key: json.dumps(ControllerConfig.from_robot(robot).patched(_copy(m.patch)).to_json())
        for m in methods + ns_methods
    }
    probed = {m.key for m in methods}
    runs: dict[str, str] = {}  # effective config -> key that runs it
    for m in methods + ns_methods:
        runs.setdefault(effective[m.key], m.key)
    by_key = {m.key: m for m in methods + ns_methods}
    jobs = [(k, by_key[k].patch, n, duration_s, k in probed) for k in runs.values() for n in names]
    results: dict[tuple[str, str], tuple[dict, dict]] = {}
    if workers <= 1:
        for i, job in enumerate(jobs):
            key, name, arrays, extra, _ = _run_job(job)
            results[(key, name)] = (arrays, extra)
            if progress:
                progress(i + 1, len(jobs))
    else:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = [pool.submit(_run_job, job) for job in jobs]
            for i, fut in enumerate(as_completed(futures)):
                key, name, arrays, extra, _ = fut.result()
                results[(key, name)] = (arrays, extra)
                if progress:
                    progress(i + 1, len(jobs))

    for m in methods + ns_methods:  # share the run of an identical configuration
        for n in names:
            results[(m.key, n)] = results[(runs[effective[m.key]], n)]

    def rows(ms: Sequence[Method]) -> list[dict]:
        out = []
        for m in ms:
            per = {}
            for n in names:
                arrays, extra = results[(m.key, n)]
                per[n] = summarise([arrays], extra["conv"], extra["ik"])
            pooled = summarise(
                [results[(m.key, n)][0] for n in names],
                [c for n in names for c in results[(m.key, n)][1]["conv"]],
                [i for n in names for i in results[(m.key, n)][1]["ik"]],
            )
            out.append(
                {
                    "method": m.label,
                    "key": m.key,
                    "patch": m.patch,
                    "overall": pooled,
                    "per_scenario": per,
                }
            )
        return out

    result = ComparisonResult(
        [all_scen[n] for n in names],
        rows(methods),
        rows(ns_methods),
        tuple(tuple(float(v) for v in r) for r in np.asarray(W, dtype=float)),
        time.perf_counter() - started,
        duration_s,
    )
    result.claims = evaluate_claims(result)
    return result


# --- the report ----------------------------------------------------------------------------


def to_json(result: ComparisonResult, command: str) -> dict:
    return {
        "command": command,
        "W": [list(r) for r in result.W],
        "duration_cut_s": result.duration_cut_s,
        "wall_s": result.wall_s,
        "scenarios": [
            {
                "name": s.name,
                "description": s.description,
                "duration_s": s.duration_s,
                "steps_s": list(s.steps),
            }
            for s in result.scenarios
        ],
        "damping": result.damping,
        "null_space": result.null_space,
        "claims": result.claims,
    }


def result_from_json(d: dict) -> tuple[ComparisonResult, str]:
    """A result (and its command line) back from `to_json`, to render the report again.

    The claims are evaluated again from the metrics (so a change of the rules shows).
    """
    scenarios = [
        Scenario(s["name"], s["description"], (), s["duration_s"], (), tuple(s["steps_s"]))
        for s in d["scenarios"]
    ]
    result = ComparisonResult(
        scenarios,
        d["damping"],
        d["null_space"],
        tuple(tuple(r) for r in d["W"]),
        d["wall_s"],
        d["duration_cut_s"],
    )
    result.claims = evaluate_claims(result)
    return result, d["command"]


def _verdict(holds) -> str:
    return {True: "**holds**", False: "**does not hold**", None: "not decided"}[holds]


def to_markdown(result: ComparisonResult, command: str) -> str:
    def mm(x):
        return "—" if x is None else f"{x * 1e3:.1f}"

    def deg(x):
        return "—" if x is None else f"{math.degrees(x):.1f}"

    def pct(x):
        return "—" if x is None else f"{x * 100:.1f}"

    W = np.asarray(result.W)
    lines = [
        "# Damping comparison",
        "",
        "Made by:",
        "",
        "```",
        command,
        "```",
        "",
        f"({result.wall_s:.0f} s of wall time"
        + (f"; scenarios cut to {result.duration_cut_s:g} s" if result.duration_cut_s else "")
        + "). Every run is the control loop closing on the simulated drive at 500 Hz in",
        "simulated time (`cram_teleop.research.scenarios.run_session`), with the default",
        "configuration (λ_max = 0.02, M₀ = 0.1 for every measure, the paper's self-motion",
        "eq. (23) at α = 0.5 /s with a π/4 dead zone, joint speed ≤ v_max, end-effector speed",
        "≤ 0.25 m/s) and only the damping changed. Δ_W uses the paper's task ellipsoid, eq. (19),",
        f"W = diag({', '.join(f'{v:g}' for v in np.diag(W))}).",
        "",
        "## Verdicts: do the paper's claims hold here?",
        "",
        *[f"- {c['claim']}: {_verdict(c['holds'])}." for c in result.claims],
        "",
        "The evidence for each, and the rules, are at the end.",
        "",
        "Two joint speeds are reported: **IK** is the step the damped pseudoinverse (eq. 21)",
        "asks for at each tick's state with no velocity, acceleration or end-effector limit",
        "(what the paper's Fig. 4 is about); **cmd** is what the controller commands after its",
        "limits (what the drive gets). Both are the largest revolute joint speed of the tick.",
        "",
        "## Scenarios",
        "",
        "| name | what | length [s] | target steps at [s] |",
        "|---|---|---:|---|",
    ]
    for s in result.scenarios:
        lines.append(
            f"| {s.name} | {s.description} | {s.duration_s:g} | "
            + ", ".join(f"{t:g}" for t in s.steps)
            + " |"
        )
    lines += [
        "",
        "## Results, pooled over the scenarios",
        "",
        "| damping | IK peak near singularities [rad/s] | IK peak, all | IK p99 | cmd peak |"
        " cmd p99 | RMS error [mm] |"
        " max error [mm] | converged | median / max time to converge [s] | λ > 0 [%] |"
        " min margin revolute [°] / prismatic [mm] | IK alone: converged, median iterations |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    near = [sc.name for sc in result.scenarios if sc.name not in FAR]
    for r in result.damping:
        o = r["overall"]
        lines.append(
            f"| {r['method']} | {_f(_near_peak(r, near))} | {_f(o['ik_speed_peak'])} |"
            f" {_f(o['ik_speed_p99'])} |"
            f" {_f(o['speed_peak'])} | {_f(o['speed_p99'])} | {mm(o['error_rms_m'])} |"
            f" {mm(o['error_max_m'])} | {o['converged']} / {o['steps']} |"
            f" {_f(o['converge_median_s'])} / {_f(o['converge_max_s'])} |"
            f" {pct(o['damped_share'])} | {deg(o['margin_revolute_rad'])} /"
            f" {mm(o['margin_prismatic_m'])} | {o['ik_converged']} / {o['steps']},"
            f" {_f(o['ik_iterations_median'])} |"
        )
    lines += [
        "",
        "## Per scenario",
        "",
        "IK peak joint speed [rad/s] / share of ticks with λ > 0 [%] / time to converge after"
        " each step [s] (— : not within the step's window; the straighten step to z = 2.40 m and"
        " the boundary steps beyond the reach are unreachable by design).",
        "",
        "| damping | " + " | ".join(s.name for s in result.scenarios) + " |",
        "|---|" + "---|" * len(result.scenarios),
    ]
    for r in result.damping:
        cells = []
        for s in result.scenarios:
            o = r["per_scenario"][s.name]
            times = ", ".join(_f(c, 2) for c in o["converge_times_s"])
            cells.append(f"{_f(o['ik_speed_peak'])} / {pct(o['damped_share'])} / {times}")
        lines.append(f"| {r['method']} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"IK alone (eq. 21 iterated without the controller, task clamps {IK_STEP_CLAMP[0]:g} m"
        f" and {IK_STEP_CLAMP[1]:g} rad per iteration, position limits only): iterations to"
        f" converge on each step's target (— : not within {IK_MAX_ITERATIONS}).",
        "",
        "| damping | " + " | ".join(s.name for s in result.scenarios) + " |",
        "|---|" + "---|" * len(result.scenarios),
    ]
    for r in result.damping:
        cells = [
            ", ".join(
                "—" if i is None else str(i) for i in r["per_scenario"][s.name]["ik_iterations"]
            )
            for s in result.scenarios
        ]
        lines.append(f"| {r['method']} | " + " | ".join(cells) + " |")
    if result.null_space:
        lines += [
            "",
            "## Null-space optimisation: WHIM ascent against the paper's joint-limit self-motion",
            "",
            "Δ_H damping in all three; the self-motion term of eq. (21) is H = the paper's",
            "eq. (23) (push the farthest joint back when beyond π/4), H = -∇Δ_W (climb the WHIM",
            "with its analytic gradient, `NullSpace.WHIM_ASCENT`), or none; same gain α.",
            "",
            "| self-motion | mean Δ_W | min Δ_W | min Δ_H | min margin revolute [°] |"
            " ticks within 10° of a limit [%] | RMS error [mm] | converged |"
            " median time to converge [s] | λ > 0 [%] |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in result.null_space:
            o = r["overall"]
            lines.append(
                f"| {r['method']} | {_f(o['whim_mean'])} | {_f(o['whim_min'])} |"
                f" {_f(o['harmonic_min'])} | {deg(o['margin_revolute_rad'])} |"
                f" {pct(o['near_limit_share'])} | {mm(o['error_rms_m'])} |"
                f" {o['converged']} / {o['steps']} | {_f(o['converge_median_s'])} |"
                f" {pct(o['damped_share'])} |"
            )
        lines += ["", "Per scenario, mean Δ_W / min revolute margin [°]:", ""]
        lines += [
            "| self-motion | " + " | ".join(s.name for s in result.scenarios) + " |",
            "|---|" + "---|" * len(result.scenarios),
        ]
        for r in result.null_space:
            cells = [
                f"{_f(r['per_scenario'][s.name]['whim_mean'])} /"
                f" {deg(r['per_scenario'][s.name]['margin_revolute_rad'])}"
                for s in result.scenarios
            ]
            lines.append(f"| {r['method']} | " + " | ".join(cells) + " |")
    lines += ["", "## The paper's claims: evidence", ""]
    for c in result.claims:
        lines.append(f"- {c['claim']}: {_verdict(c['holds'])}. {c['evidence']}.")
    lines += [
        "",
        "How the verdicts are decided (`cram_teleop.research.compare.evaluate_claims`):",
        "",
        "1. peak velocity: the peak IK joint speed over the near-singular scenarios (all but"
        f" {', '.join(FAR)}) is more than 1 % lower with Δ_H than with the LCI and than with Δ;",
        "2. selectivity: Δ_H damps at most 5 % of the ticks of the well-conditioned scenario,"
        " more than 5 % of each near-singular one, and no more than the LCI away from"
        " singularities;",
        "3. convergence: against each constant λ, Δ_H converges faster after more of the steps"
        " both converged than slower, and converges after at least as many steps; judged"
        " separately in the controller (seconds) and for the IK iteration alone (iterations).",
        "",
        "Caveats: the commanded joint speeds are capped by the controller (joint v_max, 0.25 m/s"
        " at the end effector, 90 % of it planned per tick), so damping changes what the drive"
        " gets much less than what the IK asks; convergence in the controller is mostly the"
        " travel time at the end-effector speed limit. The scenarios are four scripted"
        " trajectories, not a statistical sample.",
        "",
    ]
    return "\n".join(lines)


def write_report(
    result: ComparisonResult, out_dir: str | Path, command: str, doc: str | Path | None = None
) -> list[Path]:
    """Write comparison.md, comparison.json and comparison.png to `out_dir` (and the markdown
    also to `doc`, e.g. docs/damping-comparison.md, when given)."""
    from cram_teleop.research import plots

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = to_markdown(result, command)
    paths = [out / "comparison.md", out / "comparison.json"]
    paths[0].write_text(md, encoding="utf-8")
    paths[1].write_text(json.dumps(to_json(result, command), indent=2), encoding="utf-8")
    near = [sc.name for sc in result.scenarios if sc.name not in FAR]
    rows = [
        dict(r["overall"], method=r["method"], ik_speed_peak_near=_near_peak(r, near))
        for r in result.damping
    ]
    paths.append(plots.plot_comparison(rows, out / "comparison.png"))
    if doc is not None:
        Path(doc).parent.mkdir(parents=True, exist_ok=True)
        Path(doc).write_text(md, encoding="utf-8")
        paths.append(Path(doc))
    return paths
