"""The compiled tick (`tick_motion.compiled_motion`, `core._tick`) against the NumPy and
Pinocchio tick it replaced (`tick_motion.reference_motion`, `Controller(compiled=False)`).

Two controllers get the same inputs at the same times, tick by tick, over hypothesis-generated
sessions (targets reachable or not, twist and joint jogs in either frame, stops, enables, a
silent drive, configuration patches) and over the recorded session in the test data.

Over the generated sessions the reference starts every tick from the compiled controller's
state (`Pair(synced=True)`): each tick is then one comparison of the two implementations from
the same state, and every command, the status's numbers and its codes must agree to 1e-12.
Why 1e-12: the two compute the same formulas in another order (a numba loop instead of a BLAS
product, the chain's own FK instead of Pinocchio's, Rodrigues instead of `pin.exp3`), so one
tick's results differ by a few ulps of O(1) values: ~1e-15 [m, rad]; the status's pose values
are the FK of the same q (a few ulps too).

Run free, without that sync, the two trajectories drift apart by those ulps: tracking contracts
the difference along the task, but self-motion in the null space of this redundant arm has no
restoring force, so a per-tick difference there adds up (about 1e-12 after 500 ticks of one
generated session). The recorded session (46 ticks) is compared free-running, to 1e-12.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from cram_teleop.adapters.recorder import read_recording, tick_inputs_from_json
from cram_teleop.control.config import ControllerConfig
from cram_teleop.control.controller import (
    Controller,
    Event,
    EventKind,
    MeasuredState,
    TickInputs,
)
from cram_teleop.core import _kernels, _tick, description
from cram_teleop.core.collision import CollisionChecker, parse_environment
from cram_teleop.core.inputs import JointJog, TwistJog, parse_pose
from cram_teleop.core.robot import load_robot
from cram_teleop.core.transforms import matrix_to_wxyz

ROBOT = load_robot()
CONFIG = ControllerConfig.from_robot(ROBOT)
N = ROBOT.n
DT = CONFIG.dt
TOL = 1e-12  # see the module docstring
POSE_TOL = 20 * TOL  # the status's pose values: the FK's Lipschitz bound x TOL
WIDE_ANGLE_RAD = 2 * math.pi / 3
U = np.finfo(float).eps / 2  # unit roundoff
PIN_SWITCH_RAD = math.acos(-1 + np.finfo(float).eps ** (1 / 3))
"""`pin.log3` (the installed Pinocchio 4) first re-orthonormalises R, then takes acos of
(tr R - 1) / 2 and theta / sin(theta) times the skew part while (tr R - 1) / 2 >= -1 + eps^(1/3),
that is, below this angle (pi - 3.5e-3); beyond it, the angle as 2 atan2 of a quaternion."""
ROT_ERR_FROB = (12 * (2 * 9 + 15) + 9 + 15 + 9) * U
"""Bound on ||R - R_exact||_F of the rotation error R_target R_ee^T as either tick computes it,
R_exact being the same product in exact arithmetic on the same model (both ticks read
Pinocchio's joint placements). A 3x3 product of rotations rounds by at most
gamma_3 ||A||_F ||B||_F ~ 3u * 3 = 9u in Frobenius norm (Higham, Accuracy and Stability,
eq. 3.13), and errors already in A or B pass through a product with a rotation unchanged in
that norm. Per joint: two products (parent x placement, x joint motion) and the joint's
rotation from cos/sin (<= 5u per entry, 15u); then the EE placement (9u), the target's matrix
from its quaternion (15u) and the product R_target R_ee^T (9u)."""


def log_angle_tol(theta_c: float, rot_err: float = ROT_ERR_FROB) -> float:
    """Beyond 2 pi / 3 `pin.log3`, which the reference's pose error calls, loses digits (its
    acos is ill-conditioned near pi, `test_pinocchios_log3_loses_digits_beyond_two_thirds_pi`);
    the kernel's log keeps them. A status's rotation error that large is compared to this bound
    on |theta_c - theta_r|: the compiled tick's angle against the reference's |pin.log3(R)|,
    theta_c >= 2 pi / 3, both matrices within rot_err (Frobenius) of the same exact rotation of
    angle theta*.

    - The kernel takes atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2): d theta = c ds - s dc, so
      |theta_c - theta*| <= (1 / sqrt 2 + sqrt 3 / 2) rot_err + 8u, below 2 rot_err + 8u.
    - pin re-orthonormalises R (two column normalisations, each at most doubling a column's
      error, and two cross products): its matrix is within e = 12 rot_err + 16u of R_exact.
    - It takes theta' = acos(x), x = (tr R - 1) / 2, |x - cos theta*| <= dx = (sqrt 3 e + 8u)
      / 2 (|tr E| <= sqrt 3 ||E||_F; two additions, a subtraction, a halving). acos is
      1/2-Hoelder, |acos a - acos b| <= (pi / 2) sqrt|a - b|, which places theta' and theta*
      below theta_hi; on [pi / 2, pi] sin decreases, so the mean value theorem gives
      |theta' - theta*| <= dth = min((pi / 2) sqrt dx, dx / sin theta_hi).
    - Below PIN_SWITCH_RAD, theta_r = theta' |vee(R - R^T) / 2| / sin theta', the vee part
      within e / sqrt 2 + 2u of sin theta*: g(t) = t sin theta* / sin t moves by
      |g'| <= (1 + dth / sin t_hi)(1 + t_hi |cot t_hi|) per radian of theta', and the vee
      error adds t_hi (e / sqrt 2 + 2u) / sin t_hi, plus 4u pi.
    - Beyond it, the angle is 2 atan2(|v|, w) of the quaternion (w, v) read off the largest
      diagonal entry (whose square root is >= 1 there): |d theta| <= 4 e + 16u pi.
    """
    own = 2 * rot_err + 8 * U  # the kernel's error, and the bound on |theta* - theta_c|
    e = 12 * rot_err + 16 * U
    dx = (math.sqrt(3) * e + 8 * U) / 2
    holder = math.pi / 2 * math.sqrt(dx)
    theta_hi = min(math.pi, theta_c + own + holder)
    s = math.sin(theta_hi)
    dth = min(holder, dx / s)
    bounds = []
    if theta_hi >= PIN_SWITCH_RAD:  # pin's quaternion formula may have run
        bounds.append(4 * e + 16 * U * math.pi)
    if theta_c - own - dth < PIN_SWITCH_RAD:  # its skew formula may have run
        t_hi = min(theta_hi, PIN_SWITCH_RAD + dth)  # theta' and theta* lie below this
        s_far = math.sin(t_hi)
        gain = (1 + dth / s_far) * (1 + t_hi * abs(math.cos(t_hi)) / s_far)
        vee = t_hi * (e / math.sqrt(2) + 2 * U) / s_far
        bounds.append(gain * dth + vee + 4 * U * math.pi)
    return own + max(bounds)


Q0 = np.array([0.65] + [0.1, -0.1] * 5 + [0.1])
DATA = Path(__file__).parents[1] / "adapters" / "data"


def _same(a, b, tol: float = TOL) -> bool:
    """Equal to tol, nan where the other is nan."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return bool(np.all((np.abs(a - b) <= tol) | (np.isnan(a) & np.isnan(b))))


def assert_ticks_agree(k, c, r) -> None:
    """Tick k's (command, status) of the compiled (c) and reference (r) controllers."""
    (cc, sc), (cr, sr) = c, r
    where = f"tick {k}"
    assert (cc.enabled, cc.stop_latched) == (cr.enabled, cr.stop_latched), where
    assert _same(cc.position, cr.position), (where, np.abs(cc.position - cr.position).max())
    assert _same(cc.velocity * DT, cr.velocity * DT), where  # as a step [m, rad]
    assert (sc.code, sc.mode, sc.activity, sc.conditions) == (
        sr.code,
        sr.mode,
        sr.activity,
        sr.conditions,
    ), where
    assert _same(sc.lam, sr.lam), where
    for name in ("ee_position", "ee_wxyz", "error_position"):
        assert _same(getattr(sc, name), getattr(sr, name), POSE_TOL), (where, name)
    e_c, e_r = sc.error_rotation, sr.error_rotation
    wide = max(e_c, e_r) > WIDE_ANGLE_RAD  # nan: both nan, below
    tol = POSE_TOL + log_angle_tol(e_c) if wide else POSE_TOL  # POSE_TOL: q's difference
    assert (math.isnan(e_c) and math.isnan(e_r)) or abs(e_c - e_r) <= tol, (where, e_c, e_r)
    assert (sc.measures is None) == (sr.measures is None), where
    if sc.measures is not None:
        assert _same(sc.measures.harmonic_isotropy, sr.measures.harmonic_isotropy), where


class Pair:
    """A compiled and a reference controller, fed the same inputs; an ideal drive follows
    the compiled one's commands (both read the same measured state)."""

    def __init__(
        self, config: ControllerConfig = CONFIG, q0: np.ndarray = Q0, synced=True, env=None
    ):
        self.synced = synced
        checkers = [None if env is None else CollisionChecker(ROBOT, env) for _ in range(2)]
        self.c = Controller(ROBOT, config, q0, compiled=True, checker=checkers[0])
        self.r = Controller(ROBOT, config, q0, compiled=False, checker=checkers[1])
        self.t, self.seq, self.q, self.k = 0.0, 0, q0.copy(), 0
        self.silent = 0
        self.enabled = False

    def tick(self, **inputs) -> None:
        self.t += DT
        self.k += 1
        measured = None
        if self.silent > 0:
            self.silent -= 1
        else:
            self.seq += 1
            measured = MeasuredState(self.q.copy(), self.seq, self.t)
        detail = self.k % 5 == 0
        out = []
        for ctrl in (self.c, self.r):
            out.append(ctrl.tick(self.t, TickInputs(measured=measured, **inputs), detail=detail))
        assert_ticks_agree(self.k, *out)
        if self.synced:  # the next tick of both from the compiled one's state
            self.r._s = copy.deepcopy(self.c._s)
        self.enabled = out[0][0].enabled
        if self.enabled:
            self.q = np.array(out[0][0].position)

    def settle(self) -> None:
        while not self.enabled:
            assert self.k < 1000, "the controllers never enabled"
            self.tick()


# --- the kernels' pieces against their NumPy / Pinocchio forms ----------------------------------


@settings(deadline=None)  # the first call compiles the kernel from Python
@given(
    st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    st.sampled_from([1.0, 1e-3, 1e-5, 1e-9, 0.0]),
)
def test_exp3_is_pinocchios(w, scale):
    w = np.asarray(w) * scale
    R = np.empty((3, 3))
    _tick._exp3(w, R)
    # entries O(1): Rodrigues' and Pinocchio's series agree to a few ulps
    np.testing.assert_allclose(R, pin.exp3(w), rtol=0, atol=1e-15 * 8)


@settings(deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1)
)
def test_the_quaternion_is_the_numpy_one(v):
    R = pin.Quaternion(*np.asarray(v) / np.linalg.norm(v)).toRotationMatrix()  # x, y, z, w
    T = np.eye(4)
    T[:3, :3] = R
    out = np.empty(4)
    _tick._matrix_to_wxyz(T, out)
    np.testing.assert_allclose(out, matrix_to_wxyz(R), rtol=0, atol=1e-15 * 4)
    assert out[0] >= 0 and math.isclose(float(out @ out), 1.0, abs_tol=4e-16 * 4)


def test_pinocchios_log3_loses_digits_beyond_two_thirds_pi():
    """The bound `log_angle_tol`: rotation angles recovered from exp3 of known vectors,
    against the angle itself; the kernel's log (the compiled tick's) within its own part of the
    bound throughout."""
    # exp3's R: Rodrigues (<= 5u per entry, 15u) of a vector whose norm is theta within 4u
    # theta (its scaling), which moves R by sqrt 2 times that
    exp3_err = (15 + 4 * math.sqrt(2) * math.pi) * U
    rng = np.random.default_rng(7)
    worst_pin = worst_pin_below = 0.0
    out = np.empty(3)
    for _ in range(20000):
        axis = rng.normal(size=3)
        theta = rng.uniform(0.1, math.pi - 1e-6)
        w = theta * axis / np.linalg.norm(axis)
        R = pin.exp3(w)
        err_pin = abs(float(np.linalg.norm(pin.log3(R))) - theta)
        _kernels.rotation_log(R, out)
        err_kernel = abs(float(np.linalg.norm(out)) - theta)
        assert err_kernel <= 2 * exp3_err + 8 * U, (theta, err_kernel)
        if theta > WIDE_ANGLE_RAD:
            assert err_pin <= log_angle_tol(theta, exp3_err), (theta, err_pin)
            worst_pin = max(worst_pin, err_pin)
        else:
            worst_pin_below = max(worst_pin_below, err_pin)
    assert worst_pin_below < TOL / 10  # where the tick compares to POSE_TOL, both are exact
    assert worst_pin > 1e3 * U  # beyond, pin's error is real: far above rounding


@pytest.mark.parametrize(
    "value, ok",
    [(0.0, True), (0.5, True), (-0.5, True), (math.nan, False), (math.inf, False), (2.0, False)],
)
def test_state_in_bounds_refuses_non_finite_and_out_of_range(value, ok):
    lo, hi = np.full(N, -1.0), np.full(N, 1.0)
    p = np.zeros(N)
    p[7] = value
    assert _tick.state_in_bounds(p, lo, hi) is ok
    p[7] = 1.0  # the bounds themselves are inside
    assert _tick.state_in_bounds(p, lo, hi)


# --- whole sessions ------------------------------------------------------------------------------

reachable_q = st.lists(st.floats(-1.2, 1.2), min_size=N - 1, max_size=N - 1).map(
    lambda qs: np.array([0.65, *qs])
)
offset = st.lists(st.floats(-0.4, 0.4), min_size=3, max_size=3).map(np.asarray)
vec3 = st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3).map(np.asarray)

step = st.one_of(
    st.tuples(st.just("target_q"), reachable_q, st.integers(20, 150)),
    st.tuples(st.just("target_offset"), offset, st.integers(20, 150)),
    st.tuples(
        st.just("twist"),
        st.tuples(vec3, vec3, st.sampled_from(["base", "tool"])),
        st.integers(5, 80),
    ),
    st.tuples(
        st.just("joint_jog"),
        st.lists(st.floats(-0.6, 0.6), min_size=N, max_size=N).map(np.asarray),
        st.integers(5, 60),
    ),
    st.tuples(st.just("idle"), st.none(), st.integers(1, 40)),
    st.tuples(st.just("stop_enable"), st.none(), st.integers(1, 5)),
    st.tuples(st.just("silence"), st.none(), st.integers(30, 60)),
    st.tuples(
        st.just("config"),
        st.sampled_from(
            [
                {"null_space": "smooth"},
                {"null_space": "none"},
                {"null_space": "whim_ascent"},
                {"damping": "whim"},
                {"damping": "constant"},
                {"ee_speed_max": 0.05},
                {"null_space": "paper", "damping": "harmonic_isotropy", "ee_speed_max": 0.25},
            ]
        ),
        st.just(1),
    ),
)


@settings(
    max_examples=50,
    deadline=None,
    derandomize=True,  # the same sessions every run: a failure reproduces as it is
    phases=[Phase.explicit, Phase.generate],  # no shrinking: a session's shrink takes minutes
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(st.lists(step, min_size=1, max_size=6))
def test_the_compiled_tick_matches_the_reference_over_generated_sessions(steps):
    pair = Pair()
    pair.settle()
    for kind, arg, ticks in steps:
        src = "test"
        if kind == "target_q":
            T = ROBOT.fk(arg)
            pair.tick(target=(parse_pose(T[:3, 3], matrix_to_wxyz(T[:3, :3])), pair.t, src))
        elif kind == "target_offset":
            T = ROBOT.fk(pair.q)
            pose = parse_pose(T[:3, 3] + arg, matrix_to_wxyz(T[:3, :3]))
            pair.tick(target=(pose, pair.t, src))
        elif kind == "twist":
            linear, angular, frame = arg
            for _ in range(ticks):
                pair.tick(twist=(TwistJog(linear, 2 * angular, frame, 0.1), pair.t, src))
            ticks = 60  # then it expires and brakes
        elif kind == "joint_jog":
            for _ in range(ticks):
                pair.tick(joint_jog=(JointJog(arg, 0.1), pair.t, src))
            ticks = 60
        elif kind == "stop_enable":
            pair.tick(events=[Event(EventKind.STOP)])
            for _ in range(ticks):
                pair.tick()
            pair.tick(events=[Event(EventKind.ENABLE)])
        elif kind == "silence":  # no state: the drive is lost; then back, and enabled
            pair.silent = ticks
            for _ in range(ticks + 200):
                pair.tick()
            pair.tick(events=[Event(EventKind.ENABLE)])
            ticks = 5
        elif kind == "config":
            pair.tick(events=[Event(EventKind.CONFIG, config=arg)])
        for _ in range(ticks):
            pair.tick()


@pytest.mark.parametrize("name", ["session-v1.mcap"])
def test_the_compiled_tick_matches_the_reference_over_a_recorded_session(name):
    recording = read_recording(DATA / name)
    session = recording.session
    assert "tick" not in session  # recorded before the compiled tick (replayed with the reference)
    from cram_teleop.adapters.recorder import config_from_json

    config = config_from_json(ROBOT, recording.configs[0]["config"])
    q0 = np.asarray(session["q_initial"], dtype=float)
    kw = {"enable_on_connect": bool(session["enable_on_connect"])}
    c = Controller(ROBOT, config, q0, compiled=True, **kw)
    r = Controller(ROBOT, config, q0, compiled=False, **kw)
    for rec in recording.ticks:
        out = [
            ctrl.tick(rec.now, tick_inputs_from_json(rec.inputs), detail=True) for ctrl in (c, r)
        ]
        assert_ticks_agree(rec.tick, *out)
    assert len(recording.ticks) > 0


HOME = np.array([0.65, 0.51, -0.54, -0.3, 0.67, -0.84, 0.74, -0.89, 0.01, -0.54, -0.3, 0.34])


def _bay_and_wall() -> str:
    """The sample wing bay with a 300 x 300 x 20 mm plate across the tip's axis at HOME,
    its face 100 mm in front of the tip (80 mm from the tip sphere)."""
    T = ROBOT.fk(HOME)
    xyz = " ".join(f"{v:.9f}" for v in T[:3, 3] + 0.11 * T[:3, 2])
    rpy = " ".join(f"{v:.9f}" for v in pin.rpy.matrixToRpy(T[:3, :3]))
    wall = (
        '  <link name="wall"><collision><geometry><box size="0.3 0.3 0.02"/></geometry>'
        "</collision></link>\n"
        '  <joint name="wall_j" type="fixed"><parent link="wing_bay_base"/>'
        f'<child link="wall"/><origin xyz="{xyz}" rpy="{rpy}"/></joint>\n'
    )
    bay = (description.robot_description_dir() / "environments" / "wing_bay.urdf").read_text()
    head, tail = bay.rsplit("</robot>", 1)
    return head + wall + "</robot>" + tail


def test_the_compiled_tick_matches_the_reference_in_an_environment():
    """With the bay and a wall, the space guard (Python, shared by both) on the compiled and
    on the reference motion, from the same state every tick: a target behind the wall (the
    damper binds), twist and joint jogs into it, free ticks; commands, codes and conditions
    (NEAR_COLLISION, COLLISION_STOP) agree to TOL on every tick."""
    pair = Pair(q0=HOME, env=parse_environment(_bay_and_wall()))
    pair.settle()
    T = ROBOT.fk(pair.q)
    behind = T[:3, 3] + 0.2 * T[:3, 2]  # beyond the plate
    pair.tick(target=(parse_pose(behind, matrix_to_wxyz(T[:3, :3])), pair.t, "test"))
    limited = 0
    for _ in range(400):
        pair.tick()
        limited += pair.c._s.damper_limited
    into = TwistJog(T[:3, 2] * 0.1, np.zeros(3), "base", 0.1)
    for _ in range(300):
        pair.tick(twist=(into, pair.t, "test"))
        limited += pair.c._s.damper_limited
    for _ in range(300):
        pair.tick(joint_jog=(JointJog(np.full(N, 0.3), 0.1), pair.t, "test"))
        limited += pair.c._s.damper_limited
    for _ in range(100):
        pair.tick()
    assert limited > 50  # the damper acted: the comparison covered its projection and jogs


def test_the_pair_compares_the_two_implementations():
    """The oracle's own check: a reference that differs (a changed approach fraction) is caught."""
    pair = Pair()
    pair.settle()
    pair.r._motion_plan = dataclasses.replace(pair.r._motion_plan, approach=0.5)
    T = ROBOT.fk(pair.q)
    pose = parse_pose(T[:3, 3] + np.array([0.05, 0.0, 0.0]), matrix_to_wxyz(T[:3, :3]))
    with pytest.raises(AssertionError, match="tick"):
        pair.tick(target=(pose, pair.t, "test"))
        for _ in range(20):
            pair.tick()
    assert pair.c.tick_implementation == "compiled" and pair.r.tick_implementation == "reference"
