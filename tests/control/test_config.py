"""`ControllerConfig`: a patch is judged whole (derived limits included), caps cannot move."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cram_teleop.control.config import ControllerConfig, scalar_keys
from cram_teleop.core.robot import load_robot
from cram_teleop.errors import InvalidInput

ROBOT = load_robot()
LIM = ROBOT.limits
REV = np.asarray(ROBOT.is_revolute, dtype=bool)
# Half the narrowest range of each kind, straight from the robot description.
HALF_REV = 0.5 * float(np.min((LIM.q_max - LIM.q_min)[REV]))
HALF_PRI = 0.5 * float(np.min((LIM.q_max - LIM.q_min)[~REV]))

# Every scalar an operator can patch (the IK ones flat, as the API sends them).
SCALARS = scalar_keys()  # every numeric key a patch may set


@pytest.fixture
def base() -> ControllerConfig:
    return ControllerConfig.from_robot(ROBOT)


def refused(config: ControllerConfig, patch: dict) -> str:
    with pytest.raises(InvalidInput) as info:
        config.patched(patch)
    return str(info.value)


@pytest.mark.parametrize(
    ("field", "half"), [("margin_revolute", HALF_REV), ("margin_prismatic", HALF_PRI)]
)
def test_a_margin_that_leaves_a_joint_no_range_is_refused_naming_field_and_bound(base, field, half):
    msg = refused(base, {field: half})  # exactly half: a joint of zero width
    assert msg.startswith(f"{field}:") and "no range" in msg
    assert f"{half:g}" in msg  # the valid upper bound, in the operator's units
    ok = base.patched({field: 0.99 * half})  # just inside: every joint keeps a range
    lim = ok.joint_limits(ROBOT)
    assert np.all(lim.q_max - lim.q_min > 0)
    assert refused(base, {field: 2.0 * half + 1.0}).startswith(f"{field}:")


def test_the_issues_margin_of_2_rad_is_refused(base):
    assert refused(base, {"margin_revolute": 2.0}).startswith("margin_revolute:")


def test_a_refused_patch_changes_nothing(base):
    before = base.to_json()
    refused(base, {"lambda_max": 0.05, "margin_revolute": 2.0})
    assert base.to_json() == before


@pytest.mark.parametrize("field", SCALARS)
@pytest.mark.parametrize("value", [1e308, -1e308, math.inf, math.nan, -1.0])
def test_extreme_values_are_refused_or_yield_a_buildable_config(base, field, value):
    try:
        cfg = base.patched({field: value})
    except InvalidInput as exc:
        assert str(exc).startswith(field), exc
        return
    # accepted: everything the controller derives from it builds and is finite
    lim = cfg.joint_limits(ROBOT)
    params = cfg.tick_params()
    assert np.all(lim.q_min < lim.q_max)
    assert cfg.ee_speed_max <= 0.25 and cfg.ee_angular_speed_max <= 1.0
    assert math.isfinite(params.max_linear_step) and math.isfinite(params.alpha)
    assert params.alpha <= 100.0 * cfg.dt and params.lambda_max <= 1.0


def test_ee_speed_above_the_default_cap_is_refused_with_the_cap_and_how_to_raise_it(base):
    msg = refused(base, {"ee_speed_max": 5.0})
    assert msg.startswith("ee_speed_max:") and "0.25" in msg and "--ee-speed-cap" in msg
    assert base.patched({"ee_speed_max": 0.25}).ee_speed_max == 0.25
    msg = refused(base, {"ee_angular_speed_max": 1.5})
    assert msg.startswith("ee_angular_speed_max:") and "--ee-angular-speed-cap" in msg


def test_a_higher_cap_is_set_at_start_up_only():
    cfg = ControllerConfig.from_robot(ROBOT, ee_speed_cap=0.5, ee_angular_speed_cap=2.0)
    assert cfg.ee_speed_max == 0.25  # the default speed does not rise with the cap
    assert cfg.patched({"ee_speed_max": 0.5}).ee_speed_max == 0.5
    assert refused(cfg, {"ee_speed_max": 0.51}).startswith("ee_speed_max:")
    for key in ("ee_speed_cap", "ee_angular_speed_cap"):
        assert "fixed when the controller starts" in refused(cfg, {key: 10.0})


def test_a_cap_below_the_default_speed_lowers_the_default():
    cfg = ControllerConfig.from_robot(ROBOT, ee_speed_cap=0.1)
    assert cfg.ee_speed_max == 0.1
    assert refused(cfg, {"ee_speed_max": 0.25}).startswith("ee_speed_max:")


@pytest.mark.parametrize("cap", [0.0, -1.0, math.inf, math.nan])
def test_a_cap_must_be_a_finite_positive_speed(cap):
    with pytest.raises(InvalidInput, match="ee_speed_cap"):
        ControllerConfig.from_robot(ROBOT, ee_speed_cap=cap)


@pytest.mark.parametrize("key", ["v_max", "a_max"])
def test_joint_rates_never_exceed_the_robot_description(base, key):
    drive = getattr(LIM, key)
    j = 3
    above = drive.copy()
    above[j] *= 1.01
    msg = refused(base, {key: above.tolist()})
    assert msg.startswith(f"{key}[{j}]") and ROBOT.joint_names[j] in msg
    assert f"{drive[j]:g}" in msg
    halved = base.patched({key: (0.5 * drive).tolist()})
    assert np.allclose(getattr(halved, key), 0.5 * drive)
    assert refused(base, {key: drive.tolist()[:-1]}).startswith(key)


def test_to_json_and_from_json_round_trip_with_the_caps():
    cfg = ControllerConfig.from_robot(ROBOT, ee_speed_cap=0.4).patched(
        {"ee_speed_max": 0.3, "W": [1.0, 2.0, 3.0], "margin_revolute": 0.02}
    )
    d = cfg.to_json()
    assert d["ee_speed_cap"] == 0.4 and d["ee_angular_speed_cap"] == 1.0
    assert ControllerConfig.from_json(ROBOT, d).to_json() == d
    # the web process re-checks a patch on exactly this rebuilt configuration
    with pytest.raises(InvalidInput, match="ee_speed_max"):
        ControllerConfig.from_json(ROBOT, d).patched({"ee_speed_max": 0.45})


def test_joint_limits_refuse_a_robot_the_config_was_not_made_for(base):
    class OtherRobot:  # only what joint_limits reads: wider lower limits
        limits = type(LIM)(LIM.q_min - 0.1, LIM.q_max, LIM.v_max, LIM.a_max)
        is_revolute = ROBOT.is_revolute

    with pytest.raises(InvalidInput, match="other joint limits"):
        base.joint_limits(OtherRobot())


def test_no_patch_lowers_the_security_distance_below_its_start_up_floor(base):
    # the default floor is the default d_s (5 mm): d_s = 0 (contact) is refused, naming the flag
    for d_s in (0.0, 0.004):
        msg = refused(base, {"security_distance_m": d_s})
        assert msg.startswith("security_distance_m:") and "--security-distance-floor" in msg
    assert base.patched({"security_distance_m": 0.01}).security_distance_m == 0.01  # raising is
    assert "fixed when the controller starts" in refused(base, {"security_distance_floor_m": 0.0})


def test_a_lower_floor_is_set_at_start_up_and_survives_the_json_round_trip():
    cfg = ControllerConfig.from_robot(ROBOT, security_distance_floor_m=0.002)
    assert cfg.security_distance_m == 0.005  # the default d_s does not fall with the floor
    assert cfg.patched({"security_distance_m": 0.002}).security_distance_m == 0.002
    assert refused(cfg, {"security_distance_m": 0.0019}).startswith("security_distance_m:")
    d = cfg.to_json()
    assert d["security_distance_floor_m"] == 0.002
    with pytest.raises(InvalidInput, match="security_distance_m"):  # the web process's check
        ControllerConfig.from_json(ROBOT, d).patched({"security_distance_m": 0.001})


def test_a_floor_above_the_default_raises_the_default_d_s():
    assert (
        ControllerConfig.from_robot(ROBOT, security_distance_floor_m=0.01).value(
            "security_distance_m"
        )
        == 0.01
    )


@pytest.mark.parametrize("floor", [0.0, -0.001, 0.02, math.inf, math.nan])
def test_a_floor_must_be_in_its_range(floor):
    with pytest.raises(InvalidInput, match="security_distance_floor_m"):
        ControllerConfig.from_robot(ROBOT, security_distance_floor_m=floor)
