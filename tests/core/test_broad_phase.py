"""The broad phase of `core.collision`: its segment distance against a dense sampling, and
its bounds leaving out no pair that the unfiltered `pin.computeDistances` finds near, on
free configurations, near the bay's walls and in collision."""

from __future__ import annotations

import coal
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


def _wall_checker(robot, gap_m: float):
    """The bay with a 200 x 200 x 20 mm box `gap_m` in front of the home tip sphere (20 mm
    radius), across its axis: configurations about home have pairs a few mm apart."""
    q = np.array(cram_configurations().q("home"), dtype=float)
    T = robot.fk(q)
    centre = T[:3, 3] + (0.02 + gap_m + 0.01) * T[:3, 2]
    xyz = " ".join(f"{v:.9f}" for v in centre)
    rpy = " ".join(f"{v:.9f}" for v in pin.rpy.matrixToRpy(T[:3, :3]))
    wall = (
        '  <link name="wall"><collision><geometry><box size="0.2 0.2 0.02"/></geometry>'
        "</collision></link>\n"
        '  <joint name="wall_j" type="fixed"><parent link="wing_bay_base"/>'
        f'<child link="wall"/><origin xyz="{xyz}" rpy="{rpy}"/></joint>\n'
    )
    head, tail = BAY_URDF.read_text().rsplit("</robot>", 1)
    return CollisionChecker(robot, collision.parse_environment(head + wall + "</robot>" + tail)), q


def test_every_positive_tight_bound_is_below_coals_distance_within_its_tolerance():
    """The guard's certificate (`least_bound` >= d_s + COAL_TOLERANCE_M: no coal call) rests
    on each positive tight bound t of a pair being at most coal's distance e + tol: t is a
    lower bound of the true distance (each shape inside its sphere, box and capsule; the box
    and capsule bounds lowered by 1e-4 m more), and coal's distance of separate shapes is
    within its GJK tolerance (1e-6, relative to the distance: at most 1e-6 m below 1 m) of
    the true one. Checked on every pair of random configurations in the bay (near its walls)
    and about a wall a few mm in front of the tip, against the unfiltered call; and the least
    bound against the exact clearance."""
    robot = load_robot()
    tol = collision.COAL_TOLERANCE_M
    rng = np.random.default_rng(11)
    bay = CollisionChecker(robot, collision.load_environment(BAY_URDF))
    walled, home = _wall_checker(robot, 0.003)
    cases = [(bay, q) for q in _bay_configurations(robot, 150, 12)]
    cases += [(walled, home + rng.normal(0.0, 0.01, size=home.shape)) for _ in range(150)]
    small = 0
    for checker, q in cases:
        q = np.clip(q, robot.limits.q_min, robot.limits.q_max)
        least = checker.least_bound(q)
        tight = checker._tight.copy()
        every = checker.distances_unfiltered(q)
        positive = tight > 0.0
        assert np.all(tight[positive] <= every[positive] + tol)
        if least > 0.0:
            assert least <= checker.clearance(q).min_m + tol
            small += least < 0.05
    assert small > 50  # many configurations with a pair within d_i (where it matters)


def test_a_certified_configuration_has_every_pair_at_least_the_threshold():
    """Where `least_bound(q)` >= d + tol for a positive d, no pair's coal distance is below
    d: over configurations about a wall 3 mm in front of the tip, with d from 1 to 10 mm."""
    robot = load_robot()
    tol = collision.COAL_TOLERANCE_M
    rng = np.random.default_rng(5)
    checker, home = _wall_checker(robot, 0.003)
    certified = 0
    for _ in range(200):
        q = np.clip(
            home + rng.normal(0.0, 0.005, size=home.shape), robot.limits.q_min, robot.limits.q_max
        )
        least = checker.least_bound(q)
        every = checker.distances_unfiltered(q)
        for d in (0.001, 0.003, 0.005, 0.01):
            if least > 0.0 and least >= d + tol:
                certified += 1
                assert every.min() >= d
    assert certified > 100


def test_compiled_entries_are_the_kernels_machine_code():
    """The checker calls the broad phase and the reach test through their compiled entries
    (`collision.compiled_entry`, no type matching); over random configurations and steps
    they return what the kernels' dispatchers return, bit for bit, and fill the same
    arrays; a joint vector of another dimension is refused before the call."""
    from cram_teleop.core import _broad_phase, _reach

    robot = load_robot()
    env = collision.load_environment(
        collision.default_environments_dir() / "wing_bay.urdf", allow_meshes=False
    )
    checker = collision.CollisionChecker(robot, env)
    rng = np.random.default_rng(7)
    lo, hi = robot.limits.q_min, robot.limits.q_max
    n = checker.n_pairs
    for q in rng.uniform(lo, hi, size=(40, lo.shape[0])):
        outs = []
        for kernel in (collision._lower_bounds, _broad_phase.lower_bounds):
            lower, tight, cand = np.empty(n), np.empty(n), np.zeros(n, dtype=np.int64)
            r = kernel(q, *checker._kernel_args, 0.05, lower, tight, cand)
            outs.append((r, lower, tight, cand[: r[0]]))
        (ra, la, ta, ca), (rb, lb, tb, cb) = outs
        assert ra == rb
        assert la.tobytes() == lb.tobytes() and ta.tobytes() == tb.tobytes()
        assert np.array_equal(ca, cb)
        dq = rng.normal(scale=1e-3, size=q.shape)
        checker._update(q)
        got = []
        for kernel in (collision._pair_reach_met, _reach.pair_reach_met):
            missing = np.zeros_like(checker._missing)
            args = (checker._candidates, checker._n_candidates, checker._tight)
            more = (checker._exact_m, checker._lever, checker._pa, checker._pb, dq, 0.05)
            r = kernel(*args, *more, 1e-6, -0.0002, 0.045, 0.005, 1.0 + 1e-9, missing)
            got.append((r, missing.tobytes()))
        assert got[0] == got[1]
    with pytest.raises(ValueError):
        checker.least_bound(np.zeros((2, lo.shape[0])))


def _sampled_cylinder_box_gap(cyl, M_cyl, box, M_box, n_angles: int) -> float:
    """The gap between a box and the box about a cylinder's rim points, in the box's frame,
    from `n_angles` points on each rim circle (the extremes of a cylinder along any
    direction lie on its rims): an independent, slightly smaller estimate of the cylinder's
    support-function bound. With `n_angles` 0: the box about its axis's two ends."""
    t = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
    r, h = (float(cyl.radius), float(cyl.halfLength)) if n_angles else (0.0, float(cyl.halfLength))
    t = t if n_angles else np.zeros(1)
    local = [np.stack([r * np.cos(t), r * np.sin(t), np.full_like(t, z)], axis=1) for z in (-h, h)]
    pts = np.concatenate(local) @ M_cyl.rotation.T + M_cyl.translation  # base frame
    aabb = box.aabb_local
    lo, hi = np.array(aabb.min_, dtype=float), np.array(aabb.max_, dtype=float)
    centre, half = M_box.act((lo + hi) / 2), (hi - lo) / 2
    u = (pts - centre) @ M_box.rotation  # coordinates along the box's axes
    gap = np.maximum.reduce([u.min(axis=0) - half, -half - u.max(axis=0), np.zeros(3)])
    return float(np.sqrt(gap @ gap))


def test_a_cylinders_bound_against_a_box_is_its_support_gap():
    """A cylinder against a fixed box is bounded by the gap between the box and the
    cylinder's own box in the fixed box's frame (its support function along each axis),
    lowered by the margin: at least the gap of its sampled rims' box less the margin and
    the sampling's shortfall r (1 - cos(pi / n)), and (the soundness, as for every bound) at
    most coal's distance + its tolerance. Over configurations about a wall in front of the
    tip and in the bay, on every cylinder-box pair with a positive distance whose spheres'
    bound is below the cutoff (the others keep it); the bound is tighter than the
    capsule's on some."""
    robot = load_robot()
    tol = collision.COAL_TOLERANCE_M
    margin = collision._BOUND_MARGIN_M
    rng = np.random.default_rng(3)
    walled, home = _wall_checker(robot, 0.003)
    bay = CollisionChecker(robot, collision.load_environment(BAY_URDF))
    cases = [(walled, home + rng.normal(0.0, 0.02, size=home.shape)) for _ in range(60)]
    cases += [(bay, q) for q in _bay_configurations(robot, 60, 4)]
    n_angles = 720
    checked = tighter = 0
    for checker, q in cases:
        q = np.clip(q, robot.limits.q_min, robot.limits.q_max)
        checker.least_bound(q)
        tight, spheres = checker._tight.copy(), checker._lower.copy()
        cutoff = checker._cutoff_m  # a pair beyond it by its spheres keeps their bound
        every = checker.distances_unfiltered(q)  # also places the shapes at q
        gm, gdata = checker.geometry, checker._gdata
        for k, p in enumerate(checker._pairs):
            a, b = p.a, p.b
            oa, ob = gm.geometryObjects[a], gm.geometryObjects[b]
            if oa.parentJoint == 0:
                a, b, oa, ob = b, a, ob, oa
            if not (isinstance(oa.geometry, coal.Cylinder) and ob.parentJoint == 0):
                continue
            if every[k] <= 0.0 or spheres[k] >= cutoff:
                continue
            sampled = _sampled_cylinder_box_gap(
                oa.geometry, gdata.oMg[a], ob.geometry, gdata.oMg[b], n_angles
            )
            shortfall = float(oa.geometry.radius) * (1 - np.cos(np.pi / n_angles))
            if sampled > 0.0:
                assert tight[k] >= sampled - margin - shortfall - 1e-12
                checked += 1
                # the capsule's bound: the gap of its axis's box less the radius
                axis_gap = _sampled_cylinder_box_gap(
                    oa.geometry, gdata.oMg[a], ob.geometry, gdata.oMg[b], 0
                )
                tighter += tight[k] > axis_gap - float(oa.geometry.radius)
            if tight[k] > 0.0:
                assert tight[k] <= every[k] + tol
    assert checked > 100
    assert tighter > 0
