"""Batched kinematics against Pinocchio; the voxel map and its point-cloud file."""

from __future__ import annotations

import numpy as np
import pytest

from cram_teleop import cli
from cram_teleop.core import measures
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.research.workspace import batch_kinematics, save_map, workspace_map

W = cram_configurations().weights("peg_in_hole").matrix


def test_batch_kinematics_matches_pinocchio(research_robot):
    rng = np.random.default_rng(7)
    qs = research_robot.random_q(rng, 64)
    p, J = batch_kinematics(research_robot, qs)
    for i, q in enumerate(qs):
        k = research_robot.kinematics(q)
        np.testing.assert_allclose(p[i], k.T_base_ee[:3, 3], atol=1e-12)
        np.testing.assert_allclose(J[i], k.J_base, atol=1e-12)


def test_workspace_map_bins_every_sample(research_robot):
    m = workspace_map(research_robot, W, samples=3000, seed=1, voxel_size=0.1, batch=1000)
    assert m.count.sum() == 3000
    assert np.all(m.best >= m.mean - 1e-12) and np.all((m.best >= 0) & (m.best <= 1))
    # voxel centres are on the grid, one per occupied voxel
    keys = np.round(m.points / 0.1 - 0.5).astype(int)
    assert len(np.unique(keys, axis=0)) == len(keys)
    # the same seed gives the same map; the best of a voxel is the largest Δ_W sampled there
    again = workspace_map(research_robot, W, samples=3000, seed=1, voxel_size=0.1, batch=3000)
    np.testing.assert_array_equal(again.best, m.best)
    rng = np.random.default_rng(1)
    qs = research_robot.random_q(rng, 1000)
    p, J = batch_kinematics(research_robot, qs)
    v = measures.whim(measures.jacobian_block(J, research_robot.is_revolute), W)
    k = int(np.argmax(v))
    voxel = np.floor(p[k] / 0.1)
    row = np.flatnonzero(np.all(keys == voxel, axis=1))[0]
    assert m.best[row] >= v[k]


def test_workspace_file_format(research_robot, tmp_path):
    m = workspace_map(research_robot, W, samples=2000, seed=0, voxel_size=0.1)
    npz, png = save_map(m, tmp_path)
    data = np.load(npz)
    n = len(data["points"])
    assert data["points"].shape == (n, 3) and data["points"].dtype == np.float64
    assert data["colors"].shape == (n, 3) and data["colors"].dtype == np.uint8
    assert data["best"].shape == data["mean"].shape == data["count"].shape == (n,)
    assert float(data["voxel_size"]) == 0.1 and data["W"].shape == (3, 3)
    assert int(data["samples"]) == 2000
    # viridis: low values dark blue-purple, high values yellow
    lo, hi = int(np.argmin(data["best"])), int(np.argmax(data["best"]))
    assert data["colors"][hi, 0] > data["colors"][lo, 0]
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_workspace_command(tmp_path, capsys):
    out = tmp_path / "ws"
    args = ["workspace", "--out", str(out), "--samples", "2000", "--voxel", "0.1"]
    assert cli.main([*args, "--W", "1,1,10"]) == 0
    assert (out / "workspace.npz").is_file() and (out / "workspace.png").is_file()
    assert "voxels; best Δ_W" in capsys.readouterr().out
    assert cli.main(["workspace", "--out", str(out), "--W", "1,2"]) == 2


@pytest.mark.parametrize("W_bad", [np.zeros((3, 3)), -np.eye(3)])
def test_invalid_weight(research_robot, W_bad):
    with pytest.raises(ValueError):
        workspace_map(research_robot, W_bad, samples=10)
