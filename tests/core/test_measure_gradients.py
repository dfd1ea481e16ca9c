"""Analytic gradients of Delta_H and Delta_W on the real CRAM model, against finite differences.

The chain: Robot.jacobian_derivative gives dJ/dq, the measures' gradients take the block of
it; the reference is a central difference of the measure of the FK Jacobian itself.
"""

from __future__ import annotations

import numpy as np
import pytest

from cram_teleop.core import measures
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.robot import load_robot

ROBOT = load_robot()
REV = np.flatnonzero(ROBOT.is_revolute)
W = np.diag([1.0, 1.0, 10.0])


def block(q):
    return ROBOT.kinematics(q).J_base[:3][:, REV]


def dblock(q):
    return ROBOT.jacobian_derivative(q)[:, :3][:, :, REV]


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("which", ["harmonic", "whim"])
def test_gradient_matches_finite_differences(seed, which):
    q = ROBOT.random_q(np.random.default_rng(seed)) * 0.8 + 0.2 * ROBOT.limits.q_centre
    if which == "harmonic":
        f = lambda x: measures.harmonic_isotropy(block(x))
        g = measures.harmonic_isotropy_gradient(block(q), dblock(q))
    else:
        f = lambda x: measures.whim(block(x), W)
        g = measures.whim_gradient(block(q), W, dblock(q))
    h = 1e-6
    fd = np.array([(f(q + h * e) - f(q - h * e)) / (2 * h) for e in np.eye(12)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)
    assert g[0] == pytest.approx(0.0, abs=1e-12)  # the prismatic base translates the arm only


def test_gradient_is_finite_at_the_straight_singular_pose():
    q = np.array(cram_configurations().q("straight"))
    g = measures.harmonic_isotropy_gradient(block(q), dblock(q))
    assert np.all(np.isfinite(g))
    gw = measures.whim_gradient(block(q), W, dblock(q))
    assert np.all(np.isfinite(gw))
