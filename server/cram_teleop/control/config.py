"""The controller's configuration: one validated, immutable value, patched as a whole."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from cram_teleop.core.ik import DampingMeasure, IKParams, NullSpace
from cram_teleop.core.limits import JointLimits
from cram_teleop.core.robot import Robot
from cram_teleop.errors import InvalidInput

RATE_MIN_HZ = 50.0
RATE_MAX_HZ = 1000.0
PLANNING_SPEED_FRACTION = 0.9
DEFAULT_NULL_SPACE_RATE = 0.5
"""Controller null-space gain [1/s]: a joint at 60 deg drifts back at ~0.5 rad/s x 1.05."""


@dataclass(frozen=True)
class ControllerConfig:
    """Everything an operator may tune, in SI units. Construct via `from_robot` / `patched`.

    Attributes:
        rate_hz: loop rate [Hz], 50..1000.
        ik: IK step parameters (lambda_max, H_0, damping measure, dead zone, W); here
            `ik.alpha` is a rate [1/s], applied as alpha x dt per tick.
        v_max: per-joint velocity limits (n,) [m/s, rad/s], at most the drive's.
        a_max: per-joint acceleration limits (n,) [m/s^2, rad/s^2], at most the drive's.
        margin_revolute: position-limit margin of revolute joints [rad].
        margin_prismatic: position-limit margin of prismatic joints [m].
        ee_speed_max: end-effector linear speed limit [m/s] (ISO 10218 reduced speed 0.25).
        ee_angular_speed_max: end-effector angular speed limit [rad/s].
        jog_timeout_s: hold-to-run timeout of a jog without refresh [s].
        drive_timeout_s: state stream silence that counts as drive lost [s].
        converged_position_m: position error under which a target counts as reached [m].
        converged_rotation_rad: orientation error under which a target counts as reached [rad].
    """

    rate_hz: float
    ik: IKParams
    v_max: tuple[float, ...]
    a_max: tuple[float, ...]
    margin_revolute: float = math.radians(1.0)
    margin_prismatic: float = 0.002
    ee_speed_max: float = 0.25
    ee_angular_speed_max: float = 1.0
    jog_timeout_s: float = 0.1
    drive_timeout_s: float = 0.08
    converged_position_m: float = 5e-4
    converged_rotation_rad: float = math.radians(0.5)
    _drive_v_max: tuple[float, ...] = field(default=(), repr=False, compare=False)
    _drive_a_max: tuple[float, ...] = field(default=(), repr=False, compare=False)

    @classmethod
    def from_robot(cls, robot: Robot, rate_hz: float = 500.0, **changes) -> ControllerConfig:
        """Defaults for a robot: its drive limits, the paper's IK parameters."""
        lim = robot.limits
        base = cls(
            rate_hz=rate_hz,
            ik=IKParams(alpha=DEFAULT_NULL_SPACE_RATE),
            v_max=tuple(lim.v_max.tolist()),
            a_max=tuple(lim.a_max.tolist()),
            _drive_v_max=tuple(lim.v_max.tolist()),
            _drive_a_max=tuple(lim.a_max.tolist()),
        )
        return base.patched(changes) if changes else base._validated()

    def _validated(self) -> ControllerConfig:
        for f in fields(self):
            if f.name in ("ik", "v_max", "a_max") or f.name.startswith("_"):
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InvalidInput(f"{f.name}: expected a finite number, got {v!r}")
            if v <= 0 and f.name not in ("margin_revolute", "margin_prismatic"):
                raise InvalidInput(f"{f.name}: must be > 0, got {v}")
            if v < 0:
                raise InvalidInput(f"{f.name}: must be >= 0, got {v}")
        if not RATE_MIN_HZ <= self.rate_hz <= RATE_MAX_HZ:
            raise InvalidInput(
                f"rate_hz: must be in [{RATE_MIN_HZ:g}, {RATE_MAX_HZ:g}], got {self.rate_hz}"
            )
        if self.jog_timeout_s > 1.0 or self.drive_timeout_s > 1.0:
            raise InvalidInput("jog_timeout_s and drive_timeout_s must be at most 1 s")
        for name, drive in (("v_max", self._drive_v_max), ("a_max", self._drive_a_max)):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (len(drive),):
                raise InvalidInput(f"{name}: expected {len(drive)} values, got {v.size}")
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise InvalidInput(f"{name}: every value must be finite and > 0")
            if np.any(v > np.asarray(drive) * (1 + 1e-12)):
                j = int(np.argmax(v - np.asarray(drive)))
                raise InvalidInput(f"{name}[{j}] = {v[j]:g} exceeds the drive's limit {drive[j]:g}")
        return self

    def patched(self, patch: dict) -> ControllerConfig:
        """A new validated config with `patch` applied (keys as in `to_json`).

        Raises:
            InvalidInput: unknown key or invalid value; the message names the field.
        """
        patch = dict(patch)
        ik_patch = dict(patch.pop("ik", None) or {})  # copies: the caller's dicts stay as they are
        for key in (
            "lambda_max",
            "threshold",
            "damping",
            "alpha",
            "dead_zone",
            "null_space",
            "W",
            "constant_lambda",
        ):
            if key in patch:
                ik_patch[key] = patch.pop(key)
        allowed = {
            f.name for f in fields(self) if f.name not in ("ik",) and not f.name.startswith("_")
        }
        unknown = set(patch) - allowed
        if unknown:
            raise InvalidInput(f"unknown config field(s): {', '.join(sorted(unknown))}")
        ik_allowed = {
            "lambda_max",
            "threshold",
            "damping",
            "constant_lambda",
            "alpha",
            "null_space",
            "dead_zone",
            "W",
        }
        unknown = set(ik_patch) - ik_allowed
        if unknown:
            raise InvalidInput(f"unknown ik field(s): {', '.join(sorted(unknown))}")
        if "W" in ik_patch:
            W = ik_patch["W"]
            if (
                isinstance(W, (list, tuple))
                and len(W) == 3
                and all(isinstance(x, (int, float)) for x in W)
            ):
                ik_patch["W"] = np.diag(np.asarray(W, dtype=float))  # three diagonal weights
            else:
                try:
                    ik_patch["W"] = np.asarray(W, dtype=float)
                except (TypeError, ValueError) as exc:
                    raise InvalidInput("W: expected 3 weights or a 3x3 matrix") from exc
        for key in ("damping", "null_space"):
            if key in ik_patch:
                enum = DampingMeasure if key == "damping" else NullSpace
                try:
                    ik_patch[key] = enum(ik_patch[key])
                except ValueError as exc:
                    allowed_values = ", ".join(m.value for m in enum)
                    raise InvalidInput(f"{key}: must be one of {allowed_values}") from exc
        ik = self.ik.with_changes(**ik_patch) if ik_patch else self.ik
        for key in ("v_max", "a_max"):
            if key in patch:
                try:
                    patch[key] = tuple(float(x) for x in patch[key])
                except (TypeError, ValueError) as exc:
                    raise InvalidInput(f"{key}: expected a list of numbers") from exc
        return replace(self, ik=ik, **patch)._validated()

    @property
    def dt(self) -> float:
        """Tick period [s]."""
        return 1.0 / self.rate_hz

    def joint_limits(self, robot: Robot) -> JointLimits:
        """The robot's position limits shrunk by the margins, with this config's v/a limits."""
        margin = np.where(robot.is_revolute, self.margin_revolute, self.margin_prismatic)
        shrunk = robot.limits.shrunk(margin)
        return JointLimits(
            shrunk.q_min, shrunk.q_max, np.asarray(self.v_max), np.asarray(self.a_max)
        )

    def tick_params(self) -> IKParams:
        """IK parameters for one tick.

        The task step is clamped to 90 % of the EE speed limits x dt (the hard check on the
        true displacement then rarely has to intervene), and the null-space gain, which
        the controller takes as a rate `ik.alpha` [1/s], becomes alpha x dt per tick: the
        paper's per-iteration alpha of eq. (21) would make self-motion 500 times faster at
        500 Hz than in a 1-iteration-per-second reading, and its second-order drift would
        outrun the speed-limited task correction.
        """
        return self.ik.with_changes(
            max_linear_step=PLANNING_SPEED_FRACTION * self.ee_speed_max * self.dt,
            max_angular_step=PLANNING_SPEED_FRACTION * self.ee_angular_speed_max * self.dt,
            alpha=self.ik.alpha * self.dt,
        )

    def to_json(self) -> dict:
        """Plain JSON-able dict (W as a 3x3 list)."""
        d = {k: v for k, v in asdict(self).items() if k != "ik" and not k.startswith("_")}
        d["v_max"] = list(self.v_max)
        d["a_max"] = list(self.a_max)
        ik = self.ik
        d["ik"] = {
            "lambda_max": ik.lambda_max,
            "threshold": ik.threshold,
            "damping": ik.damping.value,
            "constant_lambda": ik.constant_lambda,
            "alpha": ik.alpha,
            "null_space": ik.null_space.value,
            "dead_zone": ik.dead_zone,
            "W": ik.W.tolist(),
        }
        return d
