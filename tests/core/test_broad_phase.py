"""The broad phase of `core.collision`: its segment distance against a dense sampling, and
its bounds leaving out no pair that the unfiltered `pin.computeDistances` finds near, on
free configurations, near the bay's walls and in collision."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from cram_teleop.core import collision
from cram_teleop.core._broad_phase import _segment_distance
from cram_teleop.core.collision import CollisionChecker
from cram_teleop.core.configurations import cram_configurations
from cram_teleop.core.robot import load_robot

BAY_URDF = collision.default_environments_dir() / "wing_bay.urdf"
SAMPLES = 201  # points per segment in the reference


def _sampled_distance(p1, q1, p2, q2) -> float:
    s = np.linspace(0.0, 1.0, SAMPLES)[:, None]
    a = p1 + s * (q1 - p1)
    b = p2 + s * (q2 - p2)
    return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)))


def test_segment_distance_matches_a_dense_sampling():
    rng = np.random.default_rng(3)
    cases = [rng.normal(size=(4, 3)) for _ in range(200)]
    p = rng.normal(size=3)
    cases += [np.array([p, p, p + 1, p + 2]), np.array([p, p, p, p])]  # points
    d = rng.normal(size=3)
    up = np.array([0.0, 0.0, 1.0])
    cases.append(np.array([p, p + d, p + up, p + up + 2 * d]))  # parallel
    for p1, q1, p2, q2 in cases:
        exact = _segment_distance(p1, q1, p2, q2)
        sampled = _sampled_distance(p1, q1, p2, q2)
        # the samples nearest the closest parameters are within half a step (1 / 400) of
        # them: the sampled minimum exceeds the true one by at most that times the lengths
        slack = (np.linalg.norm(q1 - p1) + np.linalg.norm(q2 - p2)) / (2 * (SAMPLES - 1))
        assert exact <= sampled + 1e-12
        assert sampled <= exact + slack + 1e-12


@pytest.mark.parametrize("within_m", [0.01, 0.05, 0.2])
def test_distances_within_finds_every_pair_the_unfiltered_call_finds(within_m):
    robot = load_robot()
    checker = CollisionChecker(robot, collision.load_environment(BAY_URDF))
    rng = np.random.default_rng(5)
    qs = robot.random_q(rng, 150)
    qs[:, 0] = rng.uniform(0.6, 1.3, size=len(qs))  # the carriage under the port: near walls
    near_walls = 0
    for q in qs:
        every = checker.distances_unfiltered(q)
        near = checker.distances(q, within_m)
        # coal's GJK stops at about 1e-6 m: pairs within 1e-5 m of the threshold may fall
        # either side between the two paths
        expect = np.sort(every[every < within_m - 1e-5])
        got = np.array([d.distance_m for d in near])  # nearest first
        assert len(got) >= len(expect)
        np.testing.assert_allclose(got[: len(expect)], expect, rtol=0, atol=1e-5)
        assert np.all(got < within_m)
        near_walls += bool(np.any((every > 0) & (every < 0.05)))
    assert near_walls > 10  # the sample covers configurations near the walls


def test_clearance_through_a_deep_penetration_is_the_unfiltered_minimum():
    # a 50 mm ball around the home tip: link 12's cylinder runs through it, and coal's EPA
    # gives a depth (82 mm) beyond what the bounding spheres allow (72 mm); the broad phase
    # must not trust its bounds there
    robot = load_robot()
    q = np.array(cram_configurations().q("home"), dtype=float)
    xyz = " ".join(f"{v:.6f}" for v in robot.fk(q)[:3, 3])
    text = (
        '<?xml version="1.0"?>\n<robot name="ball">\n  <link name="root"/>\n'
        '  <link name="ball"><collision><geometry><sphere radius="0.05"/></geometry>'
        "</collision></link>\n"
        '  <joint name="ball_j" type="fixed"><parent link="root"/><child link="ball"/>'
        f'<origin xyz="{xyz}"/></joint>\n</robot>\n'
    )
    checker = CollisionChecker(robot, collision.parse_environment(text))
    every = checker.distances_unfiltered(q)
    c = checker.clearance(q)
    assert c.min_m == every.min()  # the same coal call on the same placements
    near = checker.distances(q, 0.05)
    assert len(near) == np.count_nonzero(every < 0.05)


def _bay_configurations(robot, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    qs = robot.random_q(rng, n)
    qs[:, 0] = rng.uniform(0.6, 1.3, size=len(qs))  # the carriage under the port: near walls
    return qs


def test_the_candidate_list_is_the_pairs_below_the_cutoff_in_bound_order():
    robot = load_robot()
    checker = CollisionChecker(robot, collision.load_environment(BAY_URDF))
    listed_any = 0
    for q in _bay_configurations(robot, 60, 7):
        checker._update(q)
        lower, tight, cutoff = checker._lower, checker._tight, checker._cutoff_m
        # the definition, on the kernel's own bounds: below the cutoff or not positive,
        # by the spheres' bound with ties in pair order (a stable sort)
        want = np.flatnonzero((tight < cutoff) | (tight <= 0.0))
        want = want[np.argsort(lower[want], kind="stable")]
        got = checker._candidates[: checker._n_candidates]
        np.testing.assert_array_equal(got, want)
        assert checker._k_min == int(np.argmin(tight))
        assert np.all(tight >= lower)  # the tight bound is never below the spheres'
        listed_any += len(got) > 0
    assert listed_any > 30


def test_the_listed_candidates_give_the_same_results_as_the_whole_arrays():
    # the same checker twice: one with the default cutoff (the searches read the listed
    # pairs), one whose cutoff is below every distance (they take the whole arrays; its
    # `distances` does not raise it, as the damper's `near_rows` does)
    robot = load_robot()
    env = collision.load_environment(BAY_URDF)
    listed, whole = CollisionChecker(robot, env), CollisionChecker(robot, env)
    whole._cutoff_m = -1.0
    fast_paths = 0
    for q in _bay_configurations(robot, 80, 11):
        # coal's GJK and EPA start from a pair's previous result (a warm start): fresh
        # workspaces, so that both paths compute each pair from the same start
        for checker in (listed, whole):
            checker._gdata = pin.GeometryData(checker.geometry)
            checker._placed_at = None
        a, b = listed.clearance(q), whole.clearance(q)
        assert (a.min_m, a.pair) == (b.min_m, b.pair)
        np.testing.assert_array_equal(a.points_base, b.points_base)
        for within in (0.02, 0.05):
            rows = listed.near_rows(q, within)
            ref = whole.distances(q, within, gradients=True)
            np.testing.assert_array_equal(rows.distances_m, [d.distance_m for d in ref])
            np.testing.assert_array_equal(
                rows.gradients.reshape(-1), [g for d in ref for g in d.gradient]
            )
        fast_paths += a.min_m < listed._cutoff_m
    assert whole._cutoff_m == -1.0
    assert fast_paths > 30  # most of the sample took the listed path
