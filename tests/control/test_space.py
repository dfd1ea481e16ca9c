"""The controller in an environment: jogs into a wall stop at the security distance, jogs
away are free, a target behind a wall is blocked, and, where no pair is within the influence
distance, the commands are the same floats as without an environment.

Every published command is checked with a second, independent `CollisionChecker` through
its unfiltered path (`pin.computeDistances` on every pair, no broad phase). Tolerance: both
go through coal's GJK, whose distance is within its default tolerance, 1e-6 m, of the true
one (boxes, cylinders and spheres; the broad phase itself is exact), so a command the guard
admitted at >= d_s measures >= d_s - 2e-6 m there (`CLEARANCE_TOL_M`).
"""

from __future__ import annotations

import tomllib

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cram_teleop.control import tick_motion
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import (
    Activity,
    Condition,
    Controller,
    MeasuredState,
    StatusCode,
    TickInputs,
)
from cram_teleop.core import description
from cram_teleop.core.collision import CollisionChecker, parse_environment
from cram_teleop.core.inputs import parse_joint_jog, parse_pose, parse_twist
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz

ROBOT = load_robot()
HOME = np.array([0.65, 0.51, -0.54, -0.3, 0.67, -0.84, 0.74, -0.89, 0.01, -0.54, -0.3, 0.34])
TIP = ROBOT.fk(HOME)[:3, 3]
D_S = 0.005
CLEARANCE_TOL_M = 2e-6  # two GJK evaluations, each within 1e-6 m (module docstring)
BAY_TOML = description.robot_description_dir() / "environments" / "wing_bay.toml"


def _env(*links: tuple[str, str, np.ndarray, np.ndarray]) -> str:
    body = "".join(
        f'  <link name="{name}"><collision><geometry>{shape}</geometry></collision></link>\n'
        f'  <joint name="{name}_j" type="fixed"><parent link="root"/><child link="{name}"/>'
        f'<origin xyz="{" ".join(f"{v:.9f}" for v in xyz)}" '
        f'rpy="{" ".join(f"{v:.9f}" for v in rpy)}"/></joint>\n'
        for name, shape, xyz, rpy in links
    )
    return f'<?xml version="1.0"?>\n<robot name="test">\n  <link name="root"/>\n{body}</robot>\n'


R_TIP = ROBOT.fk(HOME)[:3, :3]
AXIS = R_TIP[:, 2]  # the tip's pointing direction (along its last segment)
NO_TURN = np.zeros(3)
# A plate 0.3 m x 0.3 m x 20 mm across the tip's axis, its face 100 mm in front of the tip
# (the tip sphere's radius is 20 mm: 80 mm clearance), clear of the rail and the other links.
WALL = _env(("wall", '<box size="0.3 0.3 0.02"/>', TIP + 0.11 * AXIS, pin.rpy.matrixToRpy(R_TIP)))
# A plate of the same size 100 mm above the tip: link 9 of the bent arm meets it first.
CEILING = _env(("ceiling", '<box size="0.3 0.3 0.02"/>', TIP + np.array([0.0, 0.0, 0.11]), NO_TURN))
FAR = _env(("far_ball", '<sphere radius="0.1"/>', np.array([3.0, 3.0, 3.0]), NO_TURN))


class Rig:
    """A controller in an environment, an ideal drive, and an independent checker that
    measures every command it publishes."""

    def __init__(self, env_text: str | None, q0=HOME, **config):
        self.config = ControllerConfig.from_robot(ROBOT, **config)
        env = None if env_text is None else parse_environment(env_text)
        checker = None if env is None else CollisionChecker(ROBOT, env)
        self.ctrl = Controller(ROBOT, self.config, q0, checker=checker)
        self.oracle = None if env is None else CollisionChecker(ROBOT, env)
        self.t = 0.0
        self.seq = 0
        self.drive_q = np.array(q0, dtype=float)
        self.commands, self.statuses = [], []
        while not self.tick()[1].enabled:
            pass

    def tick(self, **inputs):
        self.t += self.config.dt
        self.seq += 1
        inputs.setdefault("measured", MeasuredState(self.drive_q.copy(), self.seq, self.t))
        cmd, status = self.ctrl.tick(self.t, TickInputs(**inputs))
        if cmd.enabled:
            self.drive_q = cmd.position.copy()
        self.commands.append(cmd)
        self.statuses.append(status)
        return cmd, status

    def jog(self, linear, ticks: int):
        twist = parse_twist(linear, [0, 0, 0], "base", 0.1)
        for _ in range(ticks):
            self.tick(twist=(twist, self.t, "test"))

    def min_clearance(self, since: int = 0) -> float:
        """The least clearance of the enabled commands since `since`, measured unfiltered."""
        return min(
            float(self.oracle.distances_unfiltered(c.position).min())
            for c in self.commands[since:]
            if c.enabled
        )


def test_a_jog_into_a_wall_in_front_of_the_tip_slows_and_stops_approaching_at_d_s():
    rig = Rig(WALL)
    rig.jog(0.1 * AXIS, 2500)  # 5 s at 0.1 m/s: 0.5 m, far through the plate if unguarded
    codes = [s.code for s in rig.statuses]
    assert StatusCode.NEAR_COLLISION in codes
    assert rig.min_clearance() >= D_S - CLEARANCE_TOL_M
    final = rig.statuses[-1].clearance
    assert final.pair == ("frame_13", "wall")
    # stopped at d_s: the damper's approach decays as exp(-xi t / (d_i - d_s)); after the
    # last of 5 s (time constant 0.18 s), the rest of the 45 mm is far below 1 mm
    assert D_S <= final.min_m < D_S + 1e-3
    approach = [
        float(ROBOT.kinematics(c.position)[1][:3] @ c.velocity @ AXIS) for c in rig.commands[-100:]
    ]
    assert max(approach) < 1e-3  # [m/s] towards the wall: stopped (0.1 m/s asked)


def test_a_jog_up_under_a_ceiling_never_brings_a_link_below_the_security_distance():
    rig = Rig(CEILING)
    rig.jog([0, 0, 0.1], 2500)
    assert any(Condition.NEAR_COLLISION in s.conditions for s in rig.statuses)
    assert rig.min_clearance() >= D_S - CLEARANCE_TOL_M


def test_a_jog_away_from_the_wall_is_free():
    rig = Rig(WALL)
    rig.jog(0.1 * AXIS, 2500)
    p0 = ROBOT.fk(rig.drive_q)[:3, 3]
    start = len(rig.statuses)
    rig.jog(-0.1 * AXIS, 250)  # 0.5 s back
    p1 = ROBOT.fk(rig.drive_q)[:3, 3]
    # the jog ramps up within a_max and runs at 0.1 m/s: most of 50 mm
    assert (p0 - p1) @ AXIS > 0.03
    downward = rig.statuses[start:]
    assert not any(Condition.NEAR_COLLISION in s.conditions for s in downward[20:])
    assert all(s.clearance.min_m >= D_S for s in downward)


def test_a_target_behind_the_wall_is_accepted_blocked_and_given_up():
    rig = Rig(WALL)
    T = ROBOT.fk(HOME)
    T[:3, 3] += 0.2 * AXIS  # 80 mm behind the plate
    target = parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3]))
    rig.tick(target=(target, rig.t, "test"))
    for _ in range(4000):
        _, status = rig.tick()
        if status.activity is Activity.UNREACHABLE:
            break
    assert status.activity is Activity.UNREACHABLE, status.code
    assert Condition.NEAR_COLLISION in status.conditions  # blocked, not out of reach
    assert status.code is StatusCode.UNREACHABLE
    assert rig.min_clearance() >= D_S - CLEARANCE_TOL_M


def test_a_reachable_target_in_free_space_still_converges():
    rig = Rig(WALL)
    T = ROBOT.fk(HOME)
    T[:3, 3] += [0.03, 0.0, -0.02]
    rig.tick(target=(parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3])), rig.t, "test"))
    for _ in range(1500):
        _, status = rig.tick()
    assert status.code is StatusCode.CONVERGED


def _script(rig: Rig) -> None:
    """A target, a twist jog and a joint jog, with braking in between."""
    T = ROBOT.fk(HOME)
    T[:3, 3] += [0.03, 0.02, -0.02]
    rig.tick(target=(parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3])), rig.t, "test"))
    for _ in range(600):
        rig.tick()
    rig.jog([0.05, -0.03, 0.0], 200)
    for _ in range(100):
        rig.tick()
    jog = parse_joint_jog({4: 0.3, 7: -0.2}, 12, 0.1)
    for _ in range(200):
        rig.tick(joint_jog=(jog, rig.t, "test"))
    for _ in range(100):
        rig.tick()


@pytest.mark.parametrize("influence_m", [0.03, 0.05])
def test_far_from_everything_the_commands_are_the_same_floats(influence_m):
    """d_i = 30 mm: no pair of CRAM at HOME (the nearest, rail and link 3, is at 46 mm) and
    nothing of the far environment is within it; d_i = 50 mm (the default): the rail pair
    is, but the script never approaches it faster than the damper allows. Either way the
    damper changes nothing, and every command is the same float array."""
    plain = Rig(None, influence_distance_m=influence_m)
    spaced = Rig(FAR, influence_distance_m=influence_m)
    assert len(plain.commands) == len(spaced.commands)
    _script(plain)
    _script(spaced)
    assert not any(Condition.NEAR_COLLISION in s.conditions for s in spaced.statuses)
    moving = sum(bool(c.velocity.any()) for c in plain.commands)
    assert moving > 1000
    for a, b in zip(plain.commands, spaced.commands, strict=True):
        assert np.array_equal(a.position, b.position) and np.array_equal(a.velocity, b.velocity)
        assert a.enabled == b.enabled


# --- the sample bay under random targets and jogs --------------------------------------


@pytest.fixture(scope="module")
def bay_text() -> str:
    return (BAY_TOML.with_suffix(".urdf")).read_text(encoding="utf-8")


WITNESS = np.array(
    tomllib.loads(BAY_TOML.read_text(encoding="utf-8"))["inspection_point"][0]["witness_q"]
)

unit = st.floats(-1.0, 1.0, allow_nan=False)
action = st.one_of(
    st.tuples(st.just("target"), st.tuples(unit, unit, unit)),
    st.tuples(st.just("twist"), st.tuples(unit, unit, unit)),
    st.tuples(st.just("joints"), st.lists(unit, min_size=12, max_size=12)),
)


@settings(
    max_examples=12,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(start=st.sampled_from(["home", "witness"]), actions=st.lists(action, min_size=1, max_size=4))
def test_random_targets_and_jogs_in_the_wing_bay_never_publish_below_d_s(bay_text, start, actions):
    q0 = HOME if start == "home" else WITNESS
    rig = Rig(bay_text, q0=q0)
    for kind, v in actions:
        if kind == "target":  # up to 0.4 m away: often through a wall or out of reach
            T = ROBOT.fk(rig.drive_q)
            T[:3, 3] += 0.4 * np.asarray(v)
            pose = parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3]))
            rig.tick(target=(pose, rig.t, "test"))
            for _ in range(300):
                rig.tick()
        elif kind == "twist":
            rig.jog(0.25 * np.asarray(v), 300)
        else:
            jog = parse_joint_jog(list(np.asarray(v) * ROBOT.limits.v_max), 12, 0.1)
            for _ in range(300):
                rig.tick(joint_jog=(jog, rig.t, "test"))
    assert rig.min_clearance() >= D_S - CLEARANCE_TOL_M


# --- jogs stop at the wall instead of sliding along it ----------------------------------

REST_TICKS = 250  # the last 0.5 s of simulated ticks at 500 Hz
REST_PTP = 1e-9
"""[m or rad] Bound on the peak-to-peak of each commanded joint over the last 0.5 s of a jog
pressed into the wall for 5 s. A jog's step is shortened to s dq with s (g . dq) >= b, so
each tick's approach is at most |b| = xi dt (d - d_s) / (d_i - d_s): d - d_s shrinks by the
factor 1 - xi dt / (d_i - d_s) = 1 - 1/90 per tick once the tip is within d_i (after
< 0.5 s of the jog's 80 mm at up to 0.1 m/s ramped in), so after 4 s (2000 ticks) at most
45 mm x (89/90)^2000 ~ 1e-11 m is left to approach. A joint's motion is that approach times
|dq| / (g . dq) of the jog's own step (below 20 rad/m for these jogs at CRAM's lever arms,
~0.2-0.5 m): ~2e-10 over all the remaining ticks, within 1e-9."""


def _pressed(rig: Rig, press) -> None:
    """Press a jog (a callable run once per tick) for 5 s, then check that the commanded
    configuration has come to rest at >= d_s, and that the damper had to act."""
    for _ in range(2500):
        press()
    last = np.array([c.position for c in rig.commands[-REST_TICKS:]])
    assert np.ptp(last, axis=0).max() < REST_PTP
    assert any(Condition.NEAR_COLLISION in s.conditions for s in rig.statuses)
    assert rig.min_clearance() >= D_S - CLEARANCE_TOL_M
    tips = np.array([ROBOT.fk(q)[:3, 3] for q in last])
    assert np.ptp(tips, axis=0).max() < REST_PTP  # the tip does not slide along the wall


def test_a_twist_jog_into_the_wall_comes_to_rest_at_d_s_instead_of_sliding():
    rig = Rig(WALL)
    twist = parse_twist(0.1 * AXIS, [0, 0, 0], "base", 0.1)
    _pressed(rig, lambda: rig.tick(twist=(twist, rig.t, "test")))
    assert rig.statuses[-1].clearance.pair == ("frame_13", "wall")


def test_a_twist_jog_at_45_degrees_into_the_wall_also_stops_without_sliding():
    rig = Rig(WALL)
    side = np.cross(AXIS, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    twist = parse_twist(0.1 * (AXIS + side) / np.sqrt(2.0), [0, 0, 0], "base", 0.1)
    _pressed(rig, lambda: rig.tick(twist=(twist, rig.t, "test")))


def test_a_joint_jog_into_the_wall_comes_to_rest_at_d_s():
    rig = Rig(WALL)
    J = ROBOT.kinematics(HOME)[1]
    velocity = np.linalg.pinv(J[:3]) @ (0.1 * AXIS)  # joint rates that push the tip at 0.1 m/s
    jog = parse_joint_jog(list(velocity), 12, 0.1)
    _pressed(rig, lambda: rig.tick(joint_jog=(jog, rig.t, "test")))


def test_after_resting_against_the_wall_a_jog_away_is_free():
    rig = Rig(WALL)
    rig.jog(0.1 * AXIS, 2500)
    p0 = ROBOT.fk(rig.drive_q)[:3, 3]
    start = len(rig.statuses)
    rig.jog(-0.1 * AXIS, 250)
    # 0.5 s at up to 0.1 m/s, ramped within a_max: most of 50 mm; never limited after the
    # first ticks (the first step away may still see the rows of the resting state)
    assert (p0 - ROBOT.fk(rig.drive_q)[:3, 3]) @ AXIS > 0.03
    assert not any(s.code is StatusCode.NEAR_COLLISION for s in rig.statuses[start + 20 :])


# --- the clearance null-space term ----------------------------------------------------------


def _ball_beside_link_7(gap_m: float) -> str:
    """A 50 mm ball `gap_m` from the surface of link 7 (the segment from joint 6 to joint
    8, radius 32 mm) at HOME, beside the segment's middle, far from the tip."""
    P = ROBOT.frame_poses(HOME)
    a, b = P["frame_6"][:3, 3], P["frame_8"][:3, 3]
    axis = (b - a) / np.linalg.norm(b - a)
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    centre = 0.5 * (a + b) + side * (0.032 + gap_m + 0.05)
    return _env(("ball", '<sphere radius="0.05"/>', centre, NO_TURN))


def _ball_pair(rig: Rig, q: np.ndarray):
    """The nearest pair with the ball, measured by the rig's independent checker."""
    near = rig.oracle.distances(q, 0.2, gradients=True)
    return min((p for p in near if p.other == "ball"), key=lambda p: p.distance_m)


def _hold_target(rig: Rig, ticks: int) -> np.ndarray:
    """Hold a target at the current tip pose for `ticks`; returns the tip position."""
    T = ROBOT.fk(rig.drive_q)
    rig.tick(target=(parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3])), rig.t, "test"))
    for _ in range(ticks):
        rig.tick()
    return T[:3, 3]


def test_the_clearance_null_space_term_moves_the_closest_link_away_while_the_tip_holds():
    env = _ball_beside_link_7(0.025)
    still = Rig(env)
    start = still.ctrl.clearance
    assert start.pair == ("link_7", "ball") and start.min_m == pytest.approx(0.025, abs=1e-5)
    _hold_target(still, 1000)
    assert still.ctrl.clearance.min_m == pytest.approx(start.min_m, abs=CLEARANCE_TOL_M)  # off

    rig = Rig(env, clearance_null_space_rate=2.0)
    tip = _hold_target(rig, 1000)
    ball = [_ball_pair(rig, c.position).distance_m for c in rig.commands[-1001:]]
    # the pair opens: by > 10 mm in 2 s (k_c = 2/s, w ~ 0.3 at 25 mm, lever ~ 0.5 m), and
    # every tick's change is >= -2e-6 m (two GJK evaluations, module docstring)
    assert ball[-1] - ball[0] > 0.01
    assert min(np.diff(ball)) >= -CLEARANCE_TOL_M
    # the tip holds within the IK's convergence tolerance (the term is in the exact null
    # space of J; what leaks is second order in the step and the IK corrects it)
    worst = max(float(np.linalg.norm(ROBOT.fk(c.position)[:3, 3] - tip)) for c in rig.commands)
    assert worst < rig.config.converged_position_m


def test_the_clearance_null_space_step_follows_the_finite_difference_gradient():
    """The first moving step dq of the term: the ball pair's distance changes by g . dq
    (g from the checker, the closed form n' (J_b - J_a)) and, independently, by the finite
    difference d(q + dq) - d(q), to second order: |dq|^2 x 10 m/rad^2 (a sphere against a
    capsule 0.1 m apart, lever arms < 1 m) plus two GJK tolerances."""
    rig = Rig(_ball_beside_link_7(0.025), clearance_null_space_rate=2.0)
    n0 = len(rig.commands)
    _hold_target(rig, 20)
    qs = [c.position for c in rig.commands[n0 - 1 :]]
    k = next(i for i in range(1, len(qs)) if np.any(qs[i] != qs[i - 1]))
    q0, dq = qs[k - 1], qs[k] - qs[k - 1]

    predicted = float(_ball_pair(rig, q0).gradient @ dq)
    measured = _ball_pair(rig, q0 + dq).distance_m - _ball_pair(rig, q0).distance_m
    assert predicted > 0
    assert measured == pytest.approx(predicted, abs=10 * float(dq @ dq) + CLEARANCE_TOL_M)


# --- what the compiled motion reports of the guarded command ---------------------------------


def test_the_limit_flag_and_largest_step_are_those_of_the_published_command():
    """The compiled motion keeps its kernel's at-limit flag and max |dq| when the guard
    returns the step unchanged (the same arrays) and recomputes them when the damper changes
    it or the guard holds: either way they describe the command that is published. Checked
    here from each command itself, over a target behind the wall (the damper binds), a
    joint jog into joint 8's upper limit (at the limit, the step kept) and free ticks."""
    rig = Rig(WALL)
    seen = []
    motion = rig.ctrl._motion

    def recorded(*args):
        m = motion(*args)
        seen.append((m.q_next.copy(), m.dq.copy(), m.at_limit, m.dq_abs_max))
        return m

    rig.ctrl._motion = recorded
    T = ROBOT.fk(HOME)
    T[:3, 3] += 0.2 * AXIS  # 80 mm behind the plate
    rig.tick(target=(parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3])), rig.t, "test"))
    for _ in range(600):
        rig.tick()
    jog = parse_joint_jog({8: 1.5}, 12, 0.1)
    for _ in range(1500):  # the tip's speed limit holds it to ~0.8 rad/s: ~1.9 s to the limit
        rig.tick(joint_jog=(jog, rig.t, "test"))
    for _ in range(100):
        rig.tick()
    limits = rig.ctrl._limits
    for q_next, dq, at_limit, dq_abs_max in seen:
        low = q_next <= limits.q_min + tick_motion.AT_LIMIT_EPS
        high = q_next >= limits.q_max - tick_motion.AT_LIMIT_EPS
        assert at_limit == bool(low.any() or high.any())
        assert dq_abs_max == float(np.abs(dq).max())
    statuses = rig.statuses[-len(seen) :]
    assert any(Condition.NEAR_COLLISION in s.conditions for s in statuses)  # changed steps
    assert any(a for _, _, a, _ in seen)  # and steps at the limit, kept
    assert sum(Condition.NEAR_COLLISION not in s.conditions for s in statuses) > 500


def test_a_status_carries_the_exact_clearance_when_it_may_be_published_and_none_otherwise():
    """The guard computes the exact clearance only where its step needs it (the broad phase
    shows every pair >= d_s otherwise); the status carries it, as the measures, on ticks with
    detail and on changes of code (what the loop publishes), and null on the others. A jog
    into the wall 80 mm in front of the tip, every 4th tick with detail: each clearance
    carried is the oracle's unfiltered minimum (within CLEARANCE_TOL_M) with its pair."""
    rig = Rig(WALL)
    twist = parse_twist(0.1 * AXIS, [0, 0, 0], "base", 0.1)
    carried = nulls = 0
    last_code = rig.statuses[-1].code
    for i in range(1500):
        rig.t += rig.config.dt
        rig.seq += 1
        inputs = TickInputs(
            twist=(twist, rig.t, "test"),
            measured=MeasuredState(rig.drive_q.copy(), rig.seq, rig.t),
        )
        detail = i % 4 == 0
        cmd, st = rig.ctrl.tick(rig.t, inputs, detail=detail)
        rig.drive_q = cmd.position.copy()
        changed = st.code is not last_code
        last_code = st.code
        if detail or changed:
            every = rig.oracle.distances_unfiltered(st.q_command)
            k = int(np.argmin(every))
            assert st.clearance is not None
            assert abs(st.clearance.min_m - every[k]) <= CLEARANCE_TOL_M
            assert st.clearance.pair == rig.oracle.pair_names[k]
            carried += 1
        else:
            assert st.clearance is None
            nulls += 1
    near = rig.oracle.distances_unfiltered(rig.drive_q).min()
    assert near < 0.006  # the jog came to rest at d_s: certified and exact ticks both seen
    assert carried > 300 and nulls > 1000
