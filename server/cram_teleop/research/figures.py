"""The paper's figures 3, 4, 6 and 7, computed with this package's code, and their numbers.

* Fig. 3: LCI (eq. 11), Δ (eq. 12) and Δ_H (eq. 17) of J Jᵀ = diag(ω₁, 1, 1) against
  ω₁ ∈ [0, 1]. Closed forms: LCI = sqrt(ω₁), Δ = 3 ω₁^(1/3) / (ω₁ + 2),
  Δ_H = 9 ω₁ / ((1 + 2 ω₁)(ω₁ + 2)).
* Fig. 4: det((J Jᵀ + λ I)⁻¹) = 1 / ((ω₁ + λ)(1 + λ)²) with λ from each measure by eq. (9)
  (λ_max = 0.02, M₀ = 0.1), and λ = 0. For Δ_H the peak is at ω₁ → 0,
  1 / (λ_max (1 + λ_max)²); for the LCI it is 1 / M₀² at ω₁ = M₀² (when
  λ_max / (2 M₀) = M₀, as here); undamped it diverges as 1 / ω₁.
* Fig. 6 and 7: the scripted gamepad session (`scenarios.gamepad_session`) run through the
  control loop and the simulated drive (`scenarios.run_session`).

The measures are evaluated by `cram_teleop.core.measures` on the diagonal Jacobian
J = diag(sqrt(ω₁), 1, 1), not by the closed forms: the tests compare the two.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cram_teleop.control.config import ControllerConfig
from cram_teleop.core import measures
from cram_teleop.core.robot import Robot
from cram_teleop.research import plots
from cram_teleop.research.scenarios import SessionTrace, gamepad_session, run_session

LAMBDA_MAX = 0.02
THRESHOLD = 0.1
FIG3_MEASURES = ("lci", "isotropy", "harmonic_isotropy")


def omega_grid(points: int = 20001) -> np.ndarray:
    """ω₁ on [0, 1]: uniform, refined geometrically towards 0 (to resolve the peaks)."""
    return np.unique(np.concatenate([np.linspace(0.0, 1.0, points), np.geomspace(1e-9, 1.0, 4001)]))


def diagonal_blocks(omega: np.ndarray) -> np.ndarray:
    """Jacobian blocks J (N, 3, 3) with J Jᵀ = diag(ω₁, 1, 1)."""
    J = np.zeros((omega.shape[0], 3, 3))
    J[:, 0, 0] = np.sqrt(omega)
    J[:, 1, 1] = 1.0
    J[:, 2, 2] = 1.0
    return J


def fig3_curves(omega: np.ndarray) -> dict[str, np.ndarray]:
    """LCI, Δ and Δ_H of diag(ω₁, 1, 1), from `core.measures`."""
    m = measures.all_measures(diagonal_blocks(omega))
    return {name: np.asarray(getattr(m, name)) for name in FIG3_MEASURES}


def fig4_curves(
    omega: np.ndarray, lambda_max: float = LAMBDA_MAX, threshold: float = THRESHOLD
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """det((J Jᵀ + λ I)⁻¹) per damping measure (eq. 9), and λ = 0; and the λ's themselves.

    Returns:
        (curves, lambdas): name -> (N,) each; "undamped" is inf at ω₁ = 0.
    """
    J = diagonal_blocks(omega)
    A = J @ J.swapaxes(-1, -2)
    m = measures.all_measures(J)
    curves, lambdas = {}, {}
    eye = np.eye(3)
    for name in FIG3_MEASURES:
        lam = np.asarray(measures.damping_factor(getattr(m, name), lambda_max, threshold))
        lambdas[name] = lam
        curves[name] = np.linalg.det(np.linalg.inv(A + lam[:, None, None] * eye))
    with np.errstate(divide="ignore"):
        det = np.linalg.det(A)
        curves["undamped"] = np.where(det > 0.0, 1.0 / np.where(det > 0, det, 1.0), np.inf)
    return curves, lambdas


def fig4_peak_closed_forms(lambda_max: float = LAMBDA_MAX, threshold: float = THRESHOLD) -> dict:
    """The peaks of Fig. 4 that have a closed form: name -> (value, ω₁ at the peak)."""
    out = {"harmonic_isotropy": (1.0 / (lambda_max * (1.0 + lambda_max) ** 2), 0.0)}
    # LCI = sqrt(ω): (ω + λ) is smallest at sqrt(ω*) = λ_max / (2 M₀) if that is below M₀
    r = lambda_max / (2.0 * threshold)
    if r <= threshold:
        w = r * r
        lam = lambda_max * (1.0 - r / threshold)
        out["lci"] = (1.0 / ((w + lam) * (1.0 + lam) ** 2), w)
    return out


def damping_onsets(threshold: float = THRESHOLD) -> dict[str, float]:
    """ω₁ below which each measure of diag(ω₁, 1, 1) is under the threshold (bisection)."""
    out = {}
    for name in FIG3_MEASURES:
        lo, hi = 0.0, 1.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            value = float(getattr(measures.all_measures(diagonal_blocks(np.array([mid]))), name)[0])
            lo, hi = (mid, hi) if value < threshold else (lo, mid)
        out[name] = 0.5 * (lo + hi)
    return out


@dataclass
class Peak:
    value: float
    omega: float


def peaks(omega: np.ndarray, curves: dict[str, np.ndarray]) -> dict[str, Peak]:
    """The largest value of each curve on the grid and where it is."""
    out = {}
    for name, values in curves.items():
        k = int(np.argmax(values))
        out[name] = Peak(float(values[k]), float(omega[k]))
    return out


@dataclass
class MeasureStats:
    minimum: float
    median: float
    below: int
    ticks: int

    @property
    def share_below(self) -> float:
        return self.below / self.ticks if self.ticks else math.nan


def session_stats(trace: SessionTrace, threshold: float = THRESHOLD) -> dict[str, MeasureStats]:
    """Minimum, median and ticks below `threshold` of each measure of a session (Fig. 7)."""
    out = {}
    for name in ("lci", "isotropy", "harmonic_isotropy", "whim"):
        v = trace.measures[name]
        v = v[~np.isnan(v)]
        out[name] = MeasureStats(
            float(v.min()) if v.size else math.nan,
            float(np.median(v)) if v.size else math.nan,
            int(np.sum(v < threshold)),
            int(v.size),
        )
    return out


@dataclass
class FiguresResult:
    out_dir: Path
    pngs: list[Path]
    markdown: Path
    fig4_peaks: dict[str, Peak]
    fig7_stats: dict[str, MeasureStats]
    session_wall_s: float
    session_s: float
    extra: dict = field(default_factory=dict)


def tracking_summary(trace: SessionTrace) -> dict:
    """Position/orientation tracking of the actual pose against the desired one, and the
    joints' excursions (what Fig. 6 shows)."""
    p = trace.actual_position if trace.actual_position is not None else trace.ee_position
    ok = ~np.isnan(trace.target_position[:, 0])
    e = np.linalg.norm(trace.target_position[ok] - p[ok], axis=1)
    rev = trace.is_revolute
    q = trace.q_actual
    return {
        "position_error_rms_m": float(np.sqrt(np.mean(e**2))) if e.size else math.nan,
        "position_error_max_m": float(e.max()) if e.size else math.nan,
        "position_error_final_m": float(e[-1]) if e.size else math.nan,
        "max_abs_revolute_rad": float(np.max(np.abs(q[:, rev]))),
        "min_revolute_margin_rad": float(
            np.min(np.minimum(q[:, rev] - trace.q_min[rev], trace.q_max[rev] - q[:, rev]))
        ),
        "prismatic_range_m": (float(q[:, ~rev].min()), float(q[:, ~rev].max())),
        "damped_share": float(np.mean(trace.lam > 0.0)),
    }


def make_figures(
    robot: Robot,
    out_dir: str | Path,
    *,
    duration_s: float | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    record_session: bool = False,
) -> FiguresResult:
    """Compute and draw Figs. 3, 4, 6 and 7 into `out_dir`, with `figures.md` beside them.

    Args:
        robot: CRAM.
        out_dir: where the PNGs and figures.md go (created).
        duration_s: cut the Fig. 6/7 session short (tests); default the whole ~60 s.
        progress: called as progress(task, advance, total) while the session runs.
        record_session: also write the session to `out_dir/fig6_session.mcap`.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    omega = omega_grid()
    f3 = fig3_curves(omega)
    f4, _ = fig4_curves(omega)
    pk = peaks(omega, f4)
    pngs = [
        plots.plot_fig3(omega, f3, out / "fig3_measures.png"),
        plots.plot_fig4(
            omega, f4, out / "fig4_damping.png", lambda_max=LAMBDA_MAX, threshold=THRESHOLD
        ),
    ]
    config = ControllerConfig.from_robot(robot)
    scenario = gamepad_session(robot, duration_s)
    total = round(scenario.duration_s * config.rate_hz)
    started = time.perf_counter()
    cb = None if progress is None else (lambda n: progress("session", n, total))
    trace = run_session(
        robot,
        config,
        scenario,
        progress=cb,
        record_to=out / "fig6_session.mcap" if record_session else None,
    )
    wall = time.perf_counter() - started
    pngs.append(plots.plot_fig6(trace, out / "fig6_session.png"))
    pngs.append(plots.plot_fig7(trace, out / "fig7_measures.png", threshold=THRESHOLD))
    stats = session_stats(trace)
    track = tracking_summary(trace)
    md = out / "figures.md"
    md.write_text(_markdown(pk, stats, track, scenario.duration_s, wall, config), encoding="utf-8")
    return FiguresResult(out, pngs, md, pk, stats, wall, scenario.duration_s, {"tracking": track})


def _markdown(pk, stats, track, duration, wall, config) -> str:
    closed = fig4_peak_closed_forms()
    names = {
        "lci": "LCI",
        "isotropy": "Δ",
        "harmonic_isotropy": "Δ_H",
        "whim": "Δ_W (W = I)",
        "undamped": "λ = 0",
    }
    lines = [
        "# The paper's figures, recomputed",
        "",
        "Made by `cram-teleop figures`. Fig. 3 and 4 evaluate `cram_teleop.core.measures` on",
        "J Jᵀ = diag(ω₁, 1, 1); Fig. 6 and 7 run the scripted gamepad session through the",
        "control loop (`ControlLoop.step_once`, `Controller.tick`) closing on the simulated drive",
        "(`DriveModel`, lag 20 ms) at "
        f"{config.rate_hz:g} Hz in simulated time, in-process and as fast as the computer",
        f"allows: {duration:.1f} s of session took {wall:.1f} s of wall time.",
        "",
        "## Fig. 3 — measures against ω₁ (`fig3_measures.png`)",
        "",
        "LCI = sqrt(ω₁), Δ = 3 ω₁^(1/3) / (ω₁ + 2), Δ_H = 9 ω₁ / ((1 + 2 ω₁)(ω₁ + 2)). The",
        "slopes of the LCI and Δ are infinite at ω₁ = 0; Δ_H leaves 0 with slope 9/2 (= m²/2).",
        "",
        f"## Fig. 4 — det((J Jᵀ + λ I)⁻¹), λ_max = {LAMBDA_MAX:g}, M₀ = {THRESHOLD:g}"
        " (`fig4_damping.png`)",
        "",
        "| λ from | peak det((J Jᵀ + λ I)⁻¹) | at ω₁ | closed form |",
        "|---|---:|---:|---|",
    ]
    for name in ("harmonic_isotropy", "lci", "isotropy", "undamped"):
        p = pk[name]
        if name == "undamped":
            cf = "1 / ω₁ → ∞ as ω₁ → 0"
            val = "∞" if math.isinf(p.value) else f"{p.value:.4g}"
        else:
            val = f"{p.value:.4f}"
            cf = ""
            if name in closed:
                v, w = closed[name]
                cf = f"{v:.4f} at ω₁ = {w:g}"
        lines.append(f"| {names[name]} | {val} | {p.omega:.3g} | {cf} |")
    onset = damping_onsets()
    lines += [
        "",
        "Damping starts (the measure falls below M₀) at ω₁ = "
        + ", ".join(
            f"{onset[n]:.3g} ({names[n]})" for n in ("harmonic_isotropy", "lci", "isotropy")
        )
        + ". Δ_H gives the lowest peak: it damps fully at the singularity and falls",
        "linearly; with the LCI, λ reaches 0 at ω₁ = M₀² where the undamped 1/ω₁ is already",
        "1/M₀²; Δ stays above M₀ until ω₁ is tiny, so its damping starts too late.",
        "",
        "## Fig. 6 — the gamepad session (`fig6_session.png`)",
        "",
        f"- position tracking (FK of the drive's joints vs desired): RMS "
        f"{track['position_error_rms_m'] * 1e3:.1f} mm, max "
        f"{track['position_error_max_m'] * 1e3:.1f} mm, final "
        f"{track['position_error_final_m'] * 1e3:.2f} mm",
        f"- largest |θ| of the revolute joints: {math.degrees(track['max_abs_revolute_rad']):.1f}°"
        f" (limits ±90°; smallest margin {math.degrees(track['min_revolute_margin_rad']):.1f}°)",
        f"- prismatic joint between {track['prismatic_range_m'][0]:.3f} and "
        f"{track['prismatic_range_m'][1]:.3f} m (limits 0 and 1.3 m)",
        f"- ticks with λ > 0 (Δ_H damping): {track['damped_share'] * 100:.1f} %",
        "",
        f"## Fig. 7 — measures during the session (`fig7_measures.png`), threshold {THRESHOLD:g}",
        "",
        "| measure | minimum | median | ticks below threshold | share |",
        "|---|---:|---:|---:|---:|",
    ]
    for name in ("lci", "isotropy", "harmonic_isotropy"):
        s = stats[name]
        lines.append(
            f"| {names[name]} | {s.minimum:.4f} | {s.median:.4f} | {s.below} of {s.ticks} |"
            f" {s.share_below * 100:.1f} % |"
        )
    lines.append("")
    return "\n".join(lines)
