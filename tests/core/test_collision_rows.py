"""The damper's rows of the collision checker (`CollisionChecker.near_rows`, and the gradients
of `distances`): against the per-pair computation they replaced, and against finite
differences of the pair distances along random joint directions."""

from __future__ import annotations

import tomllib

import numpy as np
import pinocchio as pin
import pytest

from cram_teleop.core import collision, description
from cram_teleop.core.collision import CollisionChecker
from cram_teleop.core.robot import load_robot

BAY_TOML = description.robot_description_dir() / "environments" / "wing_bay.toml"
EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def cram():
    return load_robot()


@pytest.fixture(scope="module")
def bay_checker(cram):
    return CollisionChecker(cram, collision.load_environment(BAY_TOML.with_suffix(".urdf")))


def _witness_qs() -> list[np.ndarray]:
    spec = tomllib.loads(BAY_TOML.read_text(encoding="utf-8"))
    return [np.array(p["witness_q"], dtype=float) for p in spec["inspection_point"]]


def _reference_gradient(model, data, pair) -> np.ndarray:
    """The former per-pair loop: each point's Jacobian from its joint's Jacobian in the
    frame at the joint's origin aligned with the base, J_v - [r]x J_w, r = p - origin."""

    def point_jacobian(link: str, p: np.ndarray) -> np.ndarray:
        joint = model.frames[model.getFrameId(link)].parentJoint if model.existFrame(link) else 0
        if joint == 0:
            return np.zeros((3, model.nv))
        J = pin.getJointJacobian(model, data, joint, pin.LOCAL_WORLD_ALIGNED)
        r = p - np.array(data.oMi[joint].translation)
        return J[:3] - pin.skew(r) @ J[3:]

    J_a = point_jacobian(pair.link, pair.p_link_base)
    J_b = point_jacobian(pair.other, pair.p_other_base)
    return pair.normal_base @ (J_b - J_a)


def test_the_rows_equal_the_former_per_pair_rows(cram, bay_checker):
    model = cram.model
    data = model.createData()
    rng = np.random.default_rng(3)
    lo, hi = cram.limits.q_min, cram.limits.q_max
    qs = _witness_qs() + [np.clip(q + rng.normal(0, 0.05, q.shape), lo, hi) for q in _witness_qs()]
    kinds = set()
    for q in qs:
        near = bay_checker.distances(q, 0.3)  # no gradients: points and normals only
        rows = bay_checker.near_rows(q, 0.3)
        assert len(near) >= 3
        assert rows.gradients.shape == (len(near), model.nv)
        # the same pairs in the same order, the same distances (the same coal results)
        assert rows.distances_m.tolist() == [p.distance_m for p in near]
        with_gradients = bay_checker.distances(q, 0.3, gradients=True)
        pin.computeJointJacobians(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        for k, pair in enumerate(near):
            kinds.add(pair.kind)
            ref = _reference_gradient(model, data, pair)
            # Both sum the same few products (3 along the normal, 3 x 3 of the lever arm),
            # each bounded by max|J| (1 + |p|), in a different order and frame: they differ
            # by rounding, a few tens of eps times that bound, far below 1e-12 of it.
            scale = np.abs(data.J).max() * (1.0 + max(np.abs(pair.p_link_base).max(), 1.0))
            assert np.abs(rows.gradients[k] - ref).max() <= 1e-12 * scale
            np.testing.assert_array_equal(with_gradients[k].gradient, rows.gradients[k])
    assert kinds == {"self", "environment"}


def test_the_row_gradients_match_central_differences_along_random_directions(cram, bay_checker):
    """g . u against (d(q + h u) - d(q - h u)) / 2h for unit joint directions u.

    The difference's error is the truncation h^2/6 |d'''| plus twice the rounding of a
    distance, delta, over 2h. Sphere-box distances (the joint spheres and the tip against the
    bay's boxes) are closed forms in coal, rounded at ~50 eps of metre-sized coordinates:
    delta <= 1e-14 m, so delta / h <= 1e-8. |d'''| is estimated from a wide stencil (H =
    1e-2) and taken 10 times: tolerance 10 h^2/6 |d'''|_H + 1e-8.
    """
    h, H = 1e-6, 1e-2
    spheres = {"frame_13"} | {f"link_{j}" for j in (2, 4, 6, 8, 10, 11)}
    rng = np.random.default_rng(7)
    checked = 0
    for q in _witness_qs():
        rows = bay_checker.near_rows(q, 0.3)
        near = bay_checker.distances(q, 0.3)
        keys = [(p.link, p.other) for p in near]

        def distance(x, key):
            return {(p.link, p.other): p.distance_m for p in bay_checker.distances(x)}[key]

        for k, pair in enumerate(near):
            if pair.kind != "environment" or pair.link not in spheres:
                continue
            u = rng.normal(size=q.shape)
            u /= np.linalg.norm(u)
            key = keys[k]
            fd = (distance(q + h * u, key) - distance(q - h * u, key)) / (2 * h)
            d3 = (
                distance(q + 2 * H * u, key)
                - 2 * distance(q + H * u, key)
                + 2 * distance(q - H * u, key)
                - distance(q - 2 * H * u, key)
            ) / (2 * H**3)
            tol = 10 * h**2 / 6 * abs(d3) + 1e-8
            assert abs(float(rows.gradients[k] @ u) - fd) <= tol
            checked += 1
    assert checked >= 6
