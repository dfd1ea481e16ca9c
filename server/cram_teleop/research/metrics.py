"""Metrics of simulated sessions for the damping comparison (see `compare`): convergence
times after target steps, the per-tick arrays the pooled metrics need, and their summary."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.research.scenarios import SessionTrace


def convergence_times(trace: SessionTrace, config: ControllerConfig) -> list[float | None]:
    """Seconds from each target step to convergence, None when not within its window."""
    steps = list(trace.steps)
    out: list[float | None] = []
    ok = (trace.error_position <= config.converged_position_m) & (
        trace.error_rotation <= config.converged_rotation_rad
    )
    for i, ts in enumerate(steps):
        end = steps[i + 1] if i + 1 < len(steps) else math.inf
        window = (trace.t >= ts - 1e-9) & (trace.t < end - 1e-9)
        hit = np.flatnonzero(window & ok)
        out.append(float(trace.t[hit[0]] - ts) if hit.size else None)
    return out


def trace_arrays(trace: SessionTrace) -> dict[str, np.ndarray]:
    """The per-tick quantities the pooled metrics need."""
    rev = trace.is_revolute
    tracking = np.array([m == "TARGET" for m in trace.mode])
    q = trace.q_command
    margin = np.minimum(q - trace.q_min, trace.q_max - q)
    return {
        "speed": np.abs(trace.velocity_command[:, rev]).max(axis=1),
        "ik_speed": trace.ik_speed,
        "error": trace.error_position[tracking & ~np.isnan(trace.error_position)],
        "damped": trace.lam > 0.0,
        "whim": trace.measures["whim"],
        "harmonic": trace.measures["harmonic_isotropy"],
        "margin_revolute": margin[:, rev].min(axis=1),
        "margin_prismatic": margin[:, ~rev].min(axis=1)
        if (~rev).any()
        else np.full(len(q), np.inf),
    }


def summarise(
    arrays: Sequence[dict[str, np.ndarray]],
    conv: Sequence[float | None],
    ik_iterations: Sequence[int | None] = (),
) -> dict:
    """Pooled metrics of one or more runs (JSON-able; None where undefined)."""

    def cat(key):
        return np.concatenate([a[key] for a in arrays])

    speed, ik, err = cat("speed"), cat("ik_speed"), cat("error")
    whim = cat("whim")
    ik = ik[~np.isnan(ik)]
    done = [c for c in conv if c is not None]
    mr, mp = cat("margin_revolute"), cat("margin_prismatic")

    def f(x):
        return None if x is None or not math.isfinite(x) else float(x)

    return {
        "ticks": int(speed.size),
        "speed_peak": f(speed.max()),
        "speed_p99": f(np.percentile(speed, 99)),
        "ik_speed_peak": f(ik.max()) if ik.size else None,
        "ik_speed_p99": f(np.percentile(ik, 99)) if ik.size else None,
        "error_rms_m": f(np.sqrt(np.mean(err**2))) if err.size else None,
        "error_max_m": f(err.max()) if err.size else None,
        "steps": len(conv),
        "converged": len(done),
        "converge_median_s": f(float(np.median(done))) if done else None,
        "converge_max_s": f(max(done)) if done else None,
        "converge_times_s": [None if c is None else round(c, 4) for c in conv],
        "ik_converged": sum(i is not None for i in ik_iterations),
        "ik_iterations": list(ik_iterations),
        "ik_iterations_median": f(float(np.median(ik_done)))
        if (ik_done := [i for i in ik_iterations if i is not None])
        else None,
        "damped_share": f(float(np.mean(cat("damped")))),
        "margin_revolute_rad": f(mr.min()),
        "margin_prismatic_m": f(mp.min()),
        "near_limit_share": f(float(np.mean(mr < math.radians(10.0)))),
        "whim_mean": f(float(np.nanmean(whim))),
        "whim_min": f(float(np.nanmin(whim))),
        "harmonic_min": f(float(np.nanmin(cat("harmonic")))),
    }
