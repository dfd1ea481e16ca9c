"""Matplotlib drawings of the figures (PNG, Agg canvas, no display, no pyplot state).

Each function takes arrays (or a `SessionTrace`) and a path and writes one PNG. They draw
only: the numbers come from `figures`, `compare` and `workspace`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from cram_teleop.research.scenarios import SessionTrace, wxyz_to_rotvec

LABELS = {
    "lci": "LCI (eq. 11)",
    "isotropy": "Δ (eq. 12)",
    "harmonic_isotropy": "Δ_H (eq. 17)",
    "whim": "Δ_W (eq. 18)",
    "undamped": "λ = 0",
}
COLOURS = {
    "lci": "tab:blue",
    "isotropy": "tab:orange",
    "harmonic_isotropy": "tab:green",
    "whim": "tab:purple",
    "undamped": "tab:gray",
}
DPI = 120


def _figure(rows: int = 1, cols: int = 1, size=(8.0, 4.5), **kw):
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def plot_fig3(omega: np.ndarray, curves: Mapping[str, np.ndarray], path: str | Path) -> Path:
    """Fig. 3: the normalised measures against the smallest eigenvalue ω₁ (ω₂ = ω₃ = 1)."""
    fig, ax = _figure()
    ax = ax[0, 0]
    for name, values in curves.items():
        ax.plot(omega, values, label=LABELS.get(name, name), color=COLOURS.get(name))
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("ω₁ (smallest eigenvalue of J Jᵀ), ω₂ = ω₃ = 1")
    ax.set_ylabel("measure")
    ax.set_title("Fig. 3: manipulability measures near a singularity")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_fig4(
    omega: np.ndarray,
    curves: Mapping[str, np.ndarray],
    path: str | Path,
    *,
    lambda_max: float,
    threshold: float,
) -> Path:
    """Fig. 4: det((J Jᵀ + λ I)⁻¹) against ω₁ with λ from each measure (eq. 9), and λ = 0.

    Two panels: ω₁ on [0, 1] (log y), and the neighbourhood of the singularity (log x).
    """
    fig, axes = _figure(1, 2, size=(11.0, 4.5))
    for ax, logx in zip(axes[0], (False, True), strict=True):
        for name, values in curves.items():
            ls = "--" if name == "undamped" else "-"
            ax.plot(
                omega, values, ls, label=LABELS.get(name, name), color=COLOURS.get(name), lw=1.4
            )
        ax.set_yscale("log")
        if logx:
            ax.set_xscale("log")
            ax.set_xlim(1e-6, 1.0)
            ax.set_title("near the singularity (log ω₁)")
        else:
            ax.set_xlim(0.0, 1.0)
            ax.set_title(f"Fig. 4: λ_max = {lambda_max:g}, threshold = {threshold:g}")
        ax.set_ylim(0.5, 1e4)
        ax.set_xlabel("ω₁, ω₂ = ω₃ = 1")
        ax.set_ylabel("det((J Jᵀ + λ I)⁻¹)")
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend()
    return _save(fig, path)


def plot_fig6(trace: SessionTrace, path: str | Path, title: str | None = None) -> Path:
    """Fig. 6: desired vs actual pose (top two panels), joint values with limits (bottom two).

    Actual is the forward kinematics of the drive's positions when the trace has it, else
    the commanded pose. Orientation as the rotation vector θ = log(R) in the base frame [rad]
    (the paper's pose vector (x, y, z, θx, θy, θz)).
    """
    fig, axes = _figure(4, 1, size=(11.0, 11.0), sharex=True)
    t = trace.t
    actual_p = trace.actual_position if trace.actual_position is not None else trace.ee_position
    actual_q = trace.actual_wxyz if trace.actual_wxyz is not None else trace.ee_wxyz
    ax = axes[0, 0]
    for i, (axis, c) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"), strict=True)):
        ax.plot(t, trace.target_position[:, i], "--", color=c, lw=1.2, label=f"{axis} desired")
        ax.plot(t, actual_p[:, i], "-", color=c, lw=1.0, alpha=0.8, label=f"{axis} actual")
    ax.set_ylabel("position [m]")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title(title or "Fig. 6: desired vs actual pose (top), joint values (bottom)")
    ax = axes[1, 0]
    rpy_d, rpy_a = wxyz_to_rotvec(trace.target_wxyz), wxyz_to_rotvec(actual_q)
    for i, (axis, c) in enumerate(
        zip(("θx", "θy", "θz"), ("tab:red", "tab:green", "tab:blue"), strict=True)
    ):
        ax.plot(t, rpy_d[:, i], "--", color=c, lw=1.2, label=f"{axis} desired")
        ax.plot(t, rpy_a[:, i], "-", color=c, lw=1.0, alpha=0.8, label=f"{axis} actual")
    ax.set_ylabel("orientation θ = log(R) [rad]")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax = axes[2, 0]
    rev = np.flatnonzero(trace.is_revolute)
    q = trace.q_actual
    import matplotlib

    colours = matplotlib.colormaps["tab20"].colors
    for k, j in enumerate(rev):  # 11 joints: distinct colours from tab20
        ax.plot(t, q[:, j], lw=0.9, color=colours[(2 * k) % 20 + (2 * k) // 20], label=f"θ{j + 1}")
    lo, hi = float(np.min(trace.q_min[rev])), float(np.max(trace.q_max[rev]))
    ax.axhline(lo, color="k", ls="--", lw=1.0)
    ax.axhline(hi, color="k", ls="--", lw=1.0, label="limits")
    ax.axhspan(-np.pi / 4, np.pi / 4, color="0.9", zorder=0, label="self-motion dead zone")
    ax.set_ylabel("revolute joints [rad]")
    ax.legend(ncol=2, fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax = axes[3, 0]
    for j in np.flatnonzero(~trace.is_revolute):
        ax.plot(t, q[:, j], color="tab:brown", label=f"d{j + 1}")
        ax.axhline(trace.q_min[j], color="k", ls="--", lw=1.0)
        ax.axhline(trace.q_max[j], color="k", ls="--", lw=1.0)
    ax.set_ylabel("prismatic joint [m]")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    for row in axes[:, 0]:
        row.grid(alpha=0.3)
    return _save(fig, path)


def plot_fig7(
    trace: SessionTrace,
    path: str | Path,
    *,
    threshold: float,
    names: Sequence[str] = ("lci", "isotropy", "harmonic_isotropy"),
    title: str | None = None,
) -> Path:
    """Fig. 7: LCI, Δ and Δ_H during the session, with the damping threshold; λ below."""
    fig, axes = _figure(2, 1, size=(11.0, 6.5), sharex=True, height_ratios=(3, 1))
    ax = axes[0, 0]
    for name in names:
        ax.plot(trace.t, trace.measures[name], label=LABELS.get(name, name), lw=1.0)
    ax.axhline(threshold, color="k", ls="--", lw=1.0, label=f"threshold {threshold:g}")
    ax.set_ylim(0.0, 1.0)
    ax.set_ylabel("measure")
    ax.set_title(title or "Fig. 7: manipulability measures during the session")
    ax.legend(ncol=4)
    ax = axes[1, 0]
    ax.plot(trace.t, trace.lam, color="tab:red", lw=1.0)
    ax.set_ylabel("λ [m²]")
    ax.set_xlabel("time [s]")
    for row in axes[:, 0]:
        row.grid(alpha=0.3)
    return _save(fig, path)


def plot_comparison(rows: Sequence[dict], path: str | Path) -> Path:
    """Bar charts of the damping comparison: peak IK joint speed, share of damped ticks,
    median convergence time, per method."""
    labels = [r["method"] for r in rows]
    x = np.arange(len(labels))
    fig, axes = _figure(1, 3, size=(14.0, 4.5))
    panels = (
        ("ik_speed_peak_near", "peak IK joint speed near singularities [rad/s]", True),
        ("damped_share", "share of ticks with λ > 0", False),
        ("converge_median_s", "median time to converge [s]", False),
    )
    for ax, (key, label, log) in zip(axes[0], panels, strict=True):
        vals = [np.nan if r[key] is None else r[key] for r in rows]
        ax.bar(x, vals, color="tab:blue")
        ax.set_xticks(x, labels, rotation=35, ha="right", fontsize=8)
        ax.set_title(label, fontsize=10)
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def plot_workspace(
    centres: np.ndarray,
    best: np.ndarray,
    mean: np.ndarray,
    path: str | Path,
    *,
    voxel_size: float,
    title: str,
) -> Path:
    """Heat maps of the best and mean Δ_W per voxel, projected on the xz, yz and xy planes
    (each pixel shows the largest value along the projection axis)."""
    fig, axes = _figure(2, 3, size=(15.0, 9.0))
    lo = centres.min(axis=0)
    idx = np.round((centres - lo) / voxel_size).astype(int)
    shape = idx.max(axis=0) + 1
    planes = ((0, 2, "x", "z"), (1, 2, "y", "z"), (0, 1, "x", "y"))
    image = None
    for row, (values, what) in enumerate(((best, "best"), (mean, "mean"))):
        for col, (a, b, la, lb) in enumerate(planes):
            grid = np.full((shape[b], shape[a]), -np.inf)
            np.maximum.at(grid, (idx[:, b], idx[:, a]), values)
            grid[np.isinf(grid)] = np.nan
            ax = axes[row, col]
            extent = (
                lo[a] - voxel_size / 2,
                lo[a] + (shape[a] - 0.5) * voxel_size,
                lo[b] - voxel_size / 2,
                lo[b] + (shape[b] - 0.5) * voxel_size,
            )
            image = ax.imshow(
                grid, origin="lower", extent=extent, cmap="viridis", vmin=0.0, vmax=1.0
            )
            ax.set_xlabel(f"{la} [m]")
            ax.set_ylabel(f"{lb} [m]")
            ax.set_title(
                f"{what} Δ_W, {la}{lb} projection (max along {'xyz'[3 - a - b]})", fontsize=9
            )
        fig.colorbar(image, ax=axes[row, :].tolist(), shrink=0.8, label=f"{what} Δ_W")
    fig.suptitle(title)
    return _save(fig, path)


def inspection_figure(results, path: str | Path, security_m: float = 0.005) -> Path:
    """The inspection scenario (`research.inspection`): per point and variant, the least
    clearance [mm] (with d_s) and the time to reach the point [s] (none: not reached)."""
    points = list(dict.fromkeys(r.point for r in results))
    variants = list(dict.fromkeys(r.variant for r in results))
    fig, axes = _figure(1, 2, size=(11.0, 4.5))
    width = 0.8 / max(len(variants), 1)
    x = np.arange(len(points))
    for k, v in enumerate(variants):
        by = {r.point: r for r in results if r.variant == v}
        clear = [by[p].min_clearance_m * 1e3 if p in by else np.nan for p in points]
        time = [by[p].time_s if p in by else np.nan for p in points]
        axes[0, 0].bar(x + k * width, clear, width, label=v)
        axes[0, 1].bar(x + k * width, time, width, label=v)
    axes[0, 0].axhline(security_m * 1e3, color="k", lw=0.8, ls="--", label="d_s")
    axes[0, 0].set_ylabel("least clearance [mm]")
    axes[0, 1].set_ylabel("time to reach [s] (no bar: not reached)")
    for ax in axes[0]:
        ax.set_xticks(x + 0.4 - width / 2, [p.removeprefix("inspection_") for p in points])
        ax.tick_params(axis="x", rotation=30, labelsize=8)
        ax.legend(fontsize=8)
    fig.suptitle("Inspection scenario: HOME to every inspection point through the port")
    return _save(fig, path)
