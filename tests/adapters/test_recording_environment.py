"""The environment in force is in the recording (`/cram/environment`): its URDF text at the
start of each file and at every change the controller accepted, read back by
`read_recording`, so that replay can rebuild the clearance."""

from __future__ import annotations

import numpy as np
import pytest
from tests.adapters.test_recorder import ROBOT, record_session
from tests.control.test_space_replace import AT_TIP, FAR, _env

from cram_teleop.adapters.recorder import read_recording
from cram_teleop.app.replay import replay_recording
from cram_teleop.core.collision import CollisionChecker, parse_environment

NEAR_BASE = _env("near_base", '<box size="0.1 0.1 0.1"/>', [2.0, -2.0, 0.5])


def _checker(text: str) -> CollisionChecker:
    return CollisionChecker(ROBOT, parse_environment(text))


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_every_accepted_environment_change_is_recorded_with_its_urdf(tmp_path, encoding):
    """No environment at the start; FAR at tick 50 and none at tick 100 (the arm disabled
    until ~151: both accepted); AT_TIP at tick 300 (enabled: refused, not recorded)."""
    path = tmp_path / "s.mcap"
    changes = {50: _checker(FAR), 100: None, 300: _checker(AT_TIP)}
    record_session(path, 360, environments_at=changes, encoding=encoding)
    rec = read_recording(path)
    assert [
        (e["tick"], e["environment_version"], e["name"], e["urdf"]) for e in rec.environments
    ] == [(0, 0, None, None), (50, 1, "far", FAR), (100, 2, None, None)]
    by_tick = {t.tick: t.status for t in rec.ticks if t.status is not None}
    assert (by_tick[50]["environment"], by_tick[50]["environment_version"]) == ("far", 1)
    assert (by_tick[300]["environment"], by_tick[300]["environment_version"]) == (None, 2)
    assert by_tick[300]["rejected"] >= 1  # AT_TIP was refused (the arm was enabled)


def test_each_file_starts_with_the_environment_in_force_and_it_rebuilds(tmp_path):
    """The initial environment (the controller's `checker`) and a change, across rotated
    files: every file's first `/cram/environment` is the one in force when it opened, and its
    URDF parses into the same obstacles."""
    recorder = record_session(
        tmp_path / "session-20260101-000000.mcap",
        900,
        checker=_checker(FAR),
        environments_at={60: _checker(NEAR_BASE)},
        max_file_bytes=60_000,
        chunk_bytes=8192,
    )
    assert len(recorder.paths) >= 2
    first = read_recording(recorder.paths[0])
    assert [(e["tick"], e["environment_version"], e["name"]) for e in first.environments] == [
        (0, 0, "far"),
        (60, 1, "near_base"),
    ]
    for path in recorder.paths[1:]:
        rec = read_recording(path)
        (env,) = rec.environments
        assert (env["environment_version"], env["name"], env["urdf"]) == (1, "near_base", NEAR_BASE)
        assert env["tick"] == rec.configs[0]["tick"] > 60  # the tick the file opened at
        rebuilt = parse_environment(env["urdf"])
        original = parse_environment(NEAR_BASE)
        assert [(o.name, o.kind, o.size) for o in rebuilt.obstacles] == [
            (o.name, o.kind, o.size) for o in original.obstacles
        ]


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_statuses_with_a_clearance_are_written_and_read_back_exactly(tmp_path, encoding):
    """With an environment in force every status has a clearance (its two closest points a
    list of lists, which protobuf writes as rows): all of them are written, and each reads
    back as the clearance computed again at the status's commanded q, bit for bit (the
    same checker, a pure function of q)."""
    path = tmp_path / "s.mcap"
    checker = _checker(FAR)
    record_session(path, 60, checker=checker, encoding=encoding)
    rec = read_recording(path)
    assert rec.stats["write_errors"] == 0
    statuses = [t.status for t in rec.ticks if t.status is not None]
    assert [s["tick"] for s in statuses] == (
        [1, 10, 20, 30, 40, 50, 60] if encoding == "protobuf" else list(range(1, 61))
    )
    for s in statuses:
        c = checker.clearance(np.array(s["q_command"]))
        got = s["clearance"]
        assert (got["min_m"], tuple(got["pair"])) == (c.min_m, tuple(c.pair))
        assert got["points"] == c.points_base.tolist()


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_replay_puts_the_recorded_environments_in_force_again(tmp_path, encoding):
    """A session started in FAR and switched to NEAR_BASE replays bit for bit, with every
    recorded status's clearance equal to the replayed one; the same file without its
    `/cram/environment` messages (as older files) does not (its clearance is null)."""
    path = tmp_path / "s.mcap"
    record_session(
        path,
        260,
        checker=_checker(FAR),
        environments_at={60: _checker(NEAR_BASE)},
        encoding=encoding,
    )
    rec = read_recording(path)
    report = replay_recording(rec)
    assert report.bit_exact and report.ticks == 260
    assert report.clearance_mismatches == 0 and report.code_mismatches == 0
    rec.environments = []
    report = replay_recording(rec)
    assert report.clearance_mismatches == sum(t.status is not None for t in rec.ticks)
