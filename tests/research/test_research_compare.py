"""The damping comparison: metrics on a synthetic trace, and a short run of the command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cram_teleop import cli
from cram_teleop.control.config import ControllerConfig
from cram_teleop.research import compare
from cram_teleop.research.scenarios import SessionTrace


def _trace(errors_p, errors_r, steps, dt=0.002):
    n = len(errors_p)
    z = np.zeros((n, 2))
    return SessionTrace(
        name="t",
        t=np.arange(1, n + 1) * dt,
        q_command=z,
        q_actual=z,
        velocity_command=z,
        target_position=np.zeros((n, 3)),
        target_wxyz=np.zeros((n, 4)),
        ee_position=np.zeros((n, 3)),
        ee_wxyz=np.zeros((n, 4)),
        measures={k: np.zeros(n) for k in ("whim", "harmonic_isotropy")},
        lam=np.zeros(n),
        error_position=np.asarray(errors_p, dtype=float),
        error_rotation=np.asarray(errors_r, dtype=float),
        code=["TRACKING"] * n,
        mode=["TARGET"] * n,
        ik_speed=np.full(n, np.nan),
        q_min=np.array([0.0, -1.0]),
        q_max=np.array([1.0, 1.0]),
        is_revolute=np.array([False, True]),
        dt=dt,
        steps=steps,
    )


def test_convergence_times_are_timed_from_each_step_within_its_window(research_robot):
    cfg = ControllerConfig.from_robot(research_robot)
    ok_p, ok_r = cfg.converged_position_m / 2, cfg.converged_rotation_rad / 2
    ep = [1.0] * 10 + [ok_p] * 5 + [1.0] * 10 + [1.0] * 5
    er = [ok_r] * 30
    # steps at t = 0.002 (tick 1) and t = 0.032 (tick 16): the first converges at tick 11,
    # the second never before the end
    times = compare.convergence_times(_trace(ep, er, (0.002, 0.032)), cfg)
    assert times[0] == pytest.approx(0.020)
    assert times[1] is None
    # orientation must converge too
    er2 = [1.0] * 30
    assert compare.convergence_times(_trace(ep, er2, (0.002,)), cfg) == [None]


def test_compare_damping_command_short(tmp_path, capsys):
    out = tmp_path / "cmp"
    doc = tmp_path / "docs" / "damping-comparison.md"
    args = [
        "compare-damping",
        "--out",
        str(out),
        "--doc",
        str(doc),
        "--duration",
        "0.4",
        "--scenarios",
        "mid,fold",
        "--methods",
        "none,constant_0.02,harmonic_isotropy",
        "--workers",
        "1",
    ]
    assert cli.main(args) == 0
    md = (out / "comparison.md").read_text()
    assert doc.read_text() == md
    assert "cram-teleop compare-damping --out" in md and "--methods" in md
    assert (out / "comparison.png").is_file()
    data = json.loads((out / "comparison.json").read_text())
    assert [s["name"] for s in data["scenarios"]] == ["mid", "fold"]
    rows = {r["key"]: r for r in data["damping"]}
    assert set(rows) == {"none", "constant_0.02", "harmonic_isotropy"}
    for r in rows.values():
        o = r["overall"]
        assert o["ticks"] == 2 * 200
        assert o["speed_peak"] >= o["speed_p99"] > 0
        assert o["ik_speed_peak"] >= o["ik_speed_p99"] > 0
        assert 0 <= o["damped_share"] <= 1
        assert 0 < o["margin_revolute_rad"] <= math.pi / 2
        assert o["error_max_m"] >= o["error_rms_m"] > 0
        assert len(o["converge_times_s"]) == o["steps"] == 2
    assert rows["none"]["overall"]["damped_share"] == 0.0
    # constant λ damps every tick that runs the IK (not the 0.2 s before the first target)
    assert rows["constant_0.02"]["per_scenario"]["mid"]["damped_share"] == pytest.approx(
        0.2 / 0.4, abs=0.01
    )
    # the fold starts nearly straight (Δ_H ≈ 1e-4): Δ_H damps there, not around HOME
    h = rows["harmonic_isotropy"]["per_scenario"]
    assert h["fold"]["damped_share"] > 0.5 and h["mid"]["damped_share"] == 0.0
    assert h["fold"]["harmonic_min"] < 0.01
    ns = {r["key"]: r for r in data["null_space"]}
    assert set(ns) == {"ns_paper", "ns_whim_ascent", "ns_none"}
    # the paper's self-motion with Δ_H damping is the Δ_H damping run (shared)
    assert ns["ns_paper"]["overall"] == rows["harmonic_isotropy"]["overall"]
    assert all(0 < r["overall"]["whim_mean"] <= 1 for r in ns.values())
    claims = data["claims"]
    assert len(claims) == 4 and "selectivity" in claims[1]["claim"]
    assert claims[0]["holds"] is None  # the LCI and Δ runs were left out
    assert "IK iteration alone" in claims[3]["claim"]
    for r in rows.values():  # the IK alone converges on the mid targets (reachable)
        its = r["per_scenario"]["mid"]["ik_iterations"]
        assert len(its) == 1 and its[0] is not None and its[0] > 0
    assert "## Verdicts: do the paper's claims hold here?" in md
    assert "## The paper's claims: evidence" in md
    # the report renders again from its JSON, identically
    again = tmp_path / "again"
    assert (
        cli.main(
            ["compare-damping", "--out", str(again), "--from-json", str(out / "comparison.json")]
        )
        == 0
    )
    assert (again / "comparison.md").read_text() == md


def test_unknown_scenario_or_method(tmp_path, capsys):
    assert cli.main(["compare-damping", "--out", str(tmp_path), "--methods", "nope"]) == 2
    assert "unknown method" in capsys.readouterr().out
    assert cli.main(["compare-damping", "--out", str(tmp_path), "--scenarios", "nope"]) == 2
