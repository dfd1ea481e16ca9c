"""Replay of a recorded simulated session is bit-exact; a changed controller shows up; plot."""

from __future__ import annotations

import json

import numpy as np

from cram_teleop import cli
from cram_teleop.adapters.recorder import read_recording
from cram_teleop.app.replay import replay_recording


def test_replay_is_bit_exact(research_recording, capsys):
    path, trace = research_recording
    rec = read_recording(path)
    pre = trace.preroll_ticks
    assert len(trace) == 400 and 100 < pre < 300  # waiting for a steady drive first
    assert len(rec.ticks) == pre + 400
    # the recording holds what the simulation saw
    q = np.array([t.command["position"] for t in rec.ticks[pre:]])
    assert q.tobytes() == trace.q_command.tobytes()
    assert not rec.ticks[pre - 2].status["enabled"] and rec.ticks[pre - 1].status["enabled"]
    report = replay_recording(rec)
    assert report.bit_exact and report.ticks == pre + 400
    assert report.max_position_diff == 0.0 and report.max_velocity_diff == 0.0
    assert report.max_lambda_diff == 0.0 and report.code_mismatches == 0
    assert cli.main(["replay", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["bit_exact"] and out["max_position_diff"] == 0.0


def test_replay_reports_a_changed_controller(research_recording, capsys):
    path, _ = research_recording
    rec = read_recording(path)
    rec.configs[0]["config"]["ik"]["lambda_max"] = 0.03  # as if the code's damping changed
    report = replay_recording(rec)
    assert not report.bit_exact and report.max_position_diff > 0.0
    assert report.max_lambda_diff > 0.0 and report.worst_tick is not None


def test_replay_of_a_non_recording_fails_cleanly(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_text("nope")
    assert cli.main(["replay", str(bad)]) == 2
    assert "not an MCAP file" in capsys.readouterr().out


def test_plot_a_recording(research_recording, tmp_path, capsys):
    path, _ = research_recording
    out = tmp_path / "plots"
    assert cli.main(["plot", str(path), "--out", str(out)]) == 0
    for suffix in ("fig6", "fig7"):
        png = out / f"{path.stem}_{suffix}.png"
        assert png.is_file() and png.stat().st_size > 10_000
