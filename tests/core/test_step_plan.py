"""The step plan: the kernel's fixed arguments packed once, in the layouts `_kernels` defines.

* The plan's step agrees with the NumPy reference (`reference_ik.py`, computed here over random
  targets) and is bit-identical to the kernel called with arguments packed by hand, field by
  field, from the robot and the parameters (so the plan adds nothing and drops nothing);
* the layouts and the kernel agree: the kernel unpacks its plan in `StepArgs` order, and every
  slot of `StepScalars` is read as the parameter of that name (changing one parameter changes
  the step exactly as the reference says);
* a plan is immutable, and a step leaves nothing behind on `IKParams`.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap

import numpy as np
import pytest
import reference_ik as ref

from cram_teleop.core import _kernels
from cram_teleop.core.ik import DampingMeasure, IKParams, NullSpace, StepPlan, ik_step
from cram_teleop.core.robot import load_robot

ROBOT = load_robot()

PARAMS = [
    IKParams(),
    IKParams(damping=DampingMeasure.WHIM, W=np.diag([1.0, 2.0, 0.5])),
    IKParams(damping=DampingMeasure.LCI, threshold=0.3),
    IKParams(damping=DampingMeasure.CONSTANT, constant_lambda=0.003),
    IKParams(damping=DampingMeasure.NONE, null_space=NullSpace.NONE),
    IKParams(null_space=NullSpace.SMOOTH, alpha=0.4, dead_zone=0.3),
    IKParams(null_space=NullSpace.WHIM_ASCENT, alpha=0.05),
    IKParams(rows="all", cols="all", threshold=0.5, W=np.eye(6)),
]
# As in test_kernels: both sides solve the same damped system of at most 6 x 6, each
# backward-stably, so a step is within 2 * 6 eps kappa ||dq|| of the other, kappa <= 1.5e3
# for random configurations; q + dq adds one rounding of |q| <= 2.1.
STEP_RTOL = 2 * 6 * np.finfo(float).eps * 1.5e3
Q_ATOL = 4 * np.finfo(float).eps * 2.1


def _cases(seed: int, count: int):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        q = ROBOT.random_q(rng)
        T_goal = ROBOT.fk(ROBOT.random_q(rng)).copy()
        dq_prev = rng.uniform(-1, 1, ROBOT.n) * ROBOT.limits.v_max * 0.002
        yield q, T_goal, {}
        yield q, T_goal, {"dt": 0.002, "dq_prev": dq_prev}


def _reference(params, q, T_goal, kw):
    H = None
    if params.null_space is NullSpace.WHIM_ASCENT:
        from cram_teleop.core.ik import null_space_objective

        H = null_space_objective(ROBOT, q, None, params)
    return ref.ik_step(ROBOT, q, T_goal, params, H=H, **kw)


def _assert_near_reference(got, want):
    q_next, dq, lam, value, err_p, err_r, saturated, T, J = want
    np.testing.assert_allclose(got.T_base_ee, T, atol=1e-12)
    np.testing.assert_allclose(got.J_base, J, atol=1e-12)
    assert got.lam == pytest.approx(lam, abs=1e-14)
    assert got.saturated == saturated
    assert got.error_position == pytest.approx(err_p, abs=1e-12)
    assert got.error_rotation == pytest.approx(err_r, abs=1e-10)
    if np.isnan(value):
        assert np.isnan(got.measure)
    else:
        assert got.measure == pytest.approx(value, abs=1e-11)
    scale = max(float(np.abs(dq).max()), 1e-3)
    np.testing.assert_allclose(got.dq, dq, rtol=0, atol=STEP_RTOL * scale)
    np.testing.assert_allclose(got.q, q_next, rtol=0, atol=STEP_RTOL * scale + Q_ATOL)


def _packed_by_hand(params: IKParams) -> tuple:
    """The kernel's fixed arguments, packed field by field without StepPlan."""
    c, lim = ROBOT.chain, ROBOT.limits
    rows = {"translational": (0, 3), "rotational": (3, 6), "all": (0, 6)}[params.rows]
    damping = {
        DampingMeasure.HARMONIC: _kernels.DAMP_HARMONIC,
        DampingMeasure.WHIM: _kernels.DAMP_WHIM,
        DampingMeasure.LCI: _kernels.DAMP_LCI,
        DampingMeasure.ISOTROPY: _kernels.DAMP_ISOTROPY,
        DampingMeasure.CONSTANT: _kernels.DAMP_CONSTANT,
        DampingMeasure.NONE: _kernels.DAMP_NONE,
    }[params.damping]
    null_mode = {
        NullSpace.PAPER: _kernels.NULL_PAPER,
        NullSpace.SMOOTH: _kernels.NULL_SMOOTH,
        NullSpace.WHIM_ASCENT: _kernels.NULL_GIVEN,
        NullSpace.NONE: _kernels.NULL_NONE,
    }[params.null_space]
    fparams = np.empty(len(_kernels.StepScalars._fields))
    for name in _kernels.StepScalars._fields:
        fparams[getattr(_kernels.FLOAT, name)] = getattr(params, name)
    iparams = np.empty(len(_kernels.StepCodes._fields), dtype=np.int64)
    for name, v in dict(
        ee_joint=c.ee_joint, damping=damping, null_mode=null_mode, row0=rows[0], row1=rows[1]
    ).items():
        iparams[getattr(_kernels.CODE, name)] = v
    packed = np.empty((len(_kernels.LimitRows._fields), ROBOT.n))
    for name in _kernels.LimitRows._fields:
        packed[getattr(_kernels.ROW, name)] = getattr(lim, name)
    args = {
        "placements": np.concatenate([c.placements, c.M_ee[None]]),
        "axes": c.axes,
        "revolute": c.revolute,
        "lim": packed,
        "fparams": fparams,
        "iparams": iparams,
        "cols": c.columns[params.cols],
        "W": params.W,
    }
    return tuple(args[name] for name in _kernels.StepArgs._fields)


def _kernel_step(params, q, T_goal, kw):
    n = ROBOT.n
    H = np.zeros(0)
    if params.null_space is NullSpace.WHIM_ASCENT:
        from cram_teleop.core.ik import null_space_objective

        H = null_space_objective(ROBOT, q, None, params)
    out = np.empty(n), np.empty(n), np.empty((4, 4)), np.empty((6, n))
    dt = kw.get("dt", -1.0)
    dq_prev = kw.get("dq_prev", np.zeros(0))
    nothing = np.zeros(0)
    scalars = _kernels.ik_step(
        q, T_goal, _packed_by_hand(params), H, dt, dq_prev, nothing, nothing, *out
    )
    return out, scalars


@pytest.mark.parametrize("params", PARAMS, ids=lambda p: f"{p.damping.value}-{p.null_space.value}")
def test_the_plan_steps_as_the_reference_and_as_the_kernel_packed_by_hand(params):
    plan = StepPlan(ROBOT, params)
    for q, T_goal, kw in _cases(7, 30):
        got = plan.step(q, T_goal, **kw)
        _assert_near_reference(got, _reference(params, q, T_goal, kw))
        (q_next, dq, T, J), (lam, value, err_p, err_r, saturated) = _kernel_step(
            params, q, T_goal, kw
        )
        for a, b in ((got.q, q_next), (got.dq, dq), (got.T_base_ee, T), (got.J_base, J)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(
            [got.lam, got.measure, got.error_position, got.error_rotation, got.saturated],
            [lam, value, err_p, err_r, saturated],
        )
        once = ik_step(ROBOT, q, T_goal, params, **kw)  # builds its own plan: the same step
        np.testing.assert_array_equal(once.q, got.q)


def test_the_kernel_unpacks_its_plan_in_the_order_of_step_args():
    # ik_step computes the kinematics and hands the plan on to ik_step_at, which unpacks it
    src = textwrap.dedent(inspect.getsource(_kernels.ik_step_at.py_func))
    fn = ast.parse(src).body[0]
    unpack = next(
        s
        for s in fn.body
        if isinstance(s, ast.Assign) and isinstance(s.value, ast.Name) and s.value.id == "plan"
    )
    names = tuple(e.id for e in unpack.targets[0].elts)
    assert names == _kernels.StepArgs._fields
    (signature,) = _kernels.ik_step.signatures
    plan_type = signature[
        list(inspect.signature(_kernels.ik_step.py_func).parameters).index("plan")
    ]
    assert len(plan_type) == len(_kernels.StepArgs._fields)


def test_the_layouts_name_what_they_hold():
    fields = {f.name for f in dataclasses.fields(IKParams)}
    assert set(_kernels.StepScalars._fields) <= fields  # packed by IKParams' names
    assert set(_kernels.LimitRows._fields) <= set(dir(ROBOT.limits))
    packed = ROBOT.limits.packed
    for name in _kernels.LimitRows._fields:
        np.testing.assert_array_equal(
            packed[getattr(_kernels.ROW, name)], getattr(ROBOT.limits, name)
        )


# For each float parameter, a configuration in which it matters, and another value for it.
LIVE = {
    "lambda_max": (IKParams(threshold=1.0), 0.05),
    "threshold": (IKParams(threshold=1.0), 0.6),
    "constant_lambda": (IKParams(damping=DampingMeasure.CONSTANT), 0.05),
    "alpha": (IKParams(null_space=NullSpace.SMOOTH, dead_zone=0.1), 0.5),
    "dead_zone": (IKParams(null_space=NullSpace.SMOOTH, dead_zone=0.1, alpha=0.5), 0.4),
    "max_linear_step": (IKParams(), 0.01),
    "max_angular_step": (IKParams(), 0.05),
}


def test_every_scalar_slot_is_read_as_its_parameter():
    assert set(LIVE) == set(_kernels.StepScalars._fields)  # a new slot needs a case here
    rng = np.random.default_rng(23)
    q = ROBOT.random_q(rng) * 0.8
    T_goal = ROBOT.fk(ROBOT.random_q(rng)).copy()
    for name, (params, other) in LIVE.items():
        changed = params.with_changes(**{name: other})
        before = StepPlan(ROBOT, params).step(q, T_goal)
        after = StepPlan(ROBOT, changed).step(q, T_goal)
        assert np.abs(after.dq - before.dq).max() > 1e-6, f"{name} does not reach the step"
        _assert_near_reference(after, _reference(changed, q, T_goal, {}))


def test_a_plan_is_immutable_and_a_step_leaves_nothing_on_the_parameters():
    params = IKParams()
    plan = StepPlan(ROBOT, params, ROBOT.limits.shrunk(0.01))
    plan.step(ROBOT.random_q(np.random.default_rng(1)), ROBOT.fk(np.zeros(ROBOT.n) + 0.1))
    ik_step(ROBOT, np.zeros(ROBOT.n) + 0.65, ROBOT.fk(np.zeros(ROBOT.n) + 0.1), params)
    assert set(vars(params)) == {f.name for f in dataclasses.fields(IKParams)}
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.params = IKParams(alpha=0.0)
    for name, a in plan.args._asdict().items():
        assert not a.flags.writeable, name
