"""The controller's configuration: one validated, immutable value, patched as a whole.

A patch is judged on the whole configuration it produces, including what is derived from it
(the margin-shrunk joint limits, the IK parameters of a tick), so `patched` either returns a
configuration the controller can run with, or raises naming the field and the valid range.
The same check runs in the web process (before a patch is sent) and in the controller
(before it is applied).

Some bounds are not the operator's to change at run time (`SafetyCaps`): the robot's joint
ranges and drive limits, the end-effector speed caps and the floor of the security distance,
fixed when the process starts.

Names, units, ranges and defaults are the table of tunables (`control/tunables.py`): the
checks here are generated from it, except those that depend on the robot (joint limits and
margins) or on the whole configuration (what is derived must build).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from cram_teleop.control.tunables import RATE, Tunable, canonical, tunable, tunables
from cram_teleop.core.ik import IKParams
from cram_teleop.core.limits import JointLimits
from cram_teleop.core.robot import Robot
from cram_teleop.errors import InvalidInput

# Named bounds and defaults, all read from the table of tunables (`control/tunables.py`).
RATE_MIN_HZ = float(RATE.lo)
RATE_MAX_HZ = float(RATE.hi)
PLANNING_SPEED_FRACTION = 0.9
EE_SPEED_CAP = float(tunable("ee_speed_cap").default)
"""Default hard cap of the end-effector speed [m/s]: the reduced speed of ISO 10218."""
EE_ANGULAR_SPEED_CAP = float(tunable("ee_angular_speed_cap").default)
"""Default hard cap of the end-effector angular speed [rad/s]."""
LAMBDA_MAX_M2 = float(tunable("lambda_max").hi)
"""Upper bound of `lambda_max` and `constant_lambda` [m^2]."""
W_ENTRY_MAX = float(tunable("W").hi)
"""Upper bound of |W_ij| (weights are relative: only their ratios shape the ellipsoid)."""

SECURITY_DISTANCE_FLOOR_M = float(tunable("security_distance_floor_m").default)
"""Default hard floor of the security distance d_s [m] (the table's default d_s)."""

_CAP_ATTRS = {
    "ee_speed_cap": "ee_speed",
    "ee_angular_speed_cap": "ee_angular_speed",
    "security_distance_floor_m": "security_distance_floor",
}
"""The start-up caps (`startup_only` tunables) and their `SafetyCaps` attributes."""
_NOT_TUNABLES = ("ik", "caps", "extra")
"""Fields of `ControllerConfig` that are not rows of the table."""


@dataclass(frozen=True)
class SafetyCaps:
    """Bounds fixed at start-up: no configuration patch can lift them.

    Attributes:
        q_min: the robot's lower position limits (n,) [m, rad].
        q_max: its upper position limits (n,) [m, rad].
        revolute: which joints are revolute (n,).
        joint_names: names of the joints, base to tip (for messages).
        v_max: the drive's velocity limits (n,) [m/s, rad/s].
        a_max: the drive's acceleration limits (n,) [m/s^2, rad/s^2].
        ee_speed: the end-effector linear speed cap [m/s].
        ee_angular_speed: the end-effector angular speed cap [rad/s].
        security_distance_floor: the least security distance d_s a patch may set [m].
    """

    q_min: tuple[float, ...]
    q_max: tuple[float, ...]
    revolute: tuple[bool, ...]
    joint_names: tuple[str, ...]
    v_max: tuple[float, ...]
    a_max: tuple[float, ...]
    ee_speed: float = EE_SPEED_CAP
    ee_angular_speed: float = EE_ANGULAR_SPEED_CAP
    security_distance_floor: float = SECURITY_DISTANCE_FLOOR_M

    @classmethod
    def of(
        cls,
        robot: Robot,
        ee_speed: float = EE_SPEED_CAP,
        ee_angular_speed: float = EE_ANGULAR_SPEED_CAP,
        security_distance_floor: float = SECURITY_DISTANCE_FLOOR_M,
    ) -> SafetyCaps:
        """The caps of `robot` (its description's limits) with the given speed caps and
        security-distance floor.

        Raises:
            InvalidInput: a speed cap that is not a finite number > 0, a floor outside
                its range.
        """
        for name, v in (("ee_speed_cap", ee_speed), ("ee_angular_speed_cap", ee_angular_speed)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < math.inf:
                raise InvalidInput(f"{name}: expected a finite number > 0, got {v!r}")
        floor_row = tunable("security_distance_floor_m")
        _check_range(floor_row, _number(floor_row.name, security_distance_floor, " m"))
        lim = robot.limits
        return cls(
            q_min=tuple(lim.q_min.tolist()),
            q_max=tuple(lim.q_max.tolist()),
            revolute=tuple(bool(r) for r in robot.is_revolute),
            joint_names=tuple(robot.joint_names),
            v_max=tuple(lim.v_max.tolist()),
            a_max=tuple(lim.a_max.tolist()),
            ee_speed=float(ee_speed),
            ee_angular_speed=float(ee_angular_speed),
            security_distance_floor=float(security_distance_floor),
        )


def _number(name: str, v, unit: str = "") -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InvalidInput(f"{name}: expected a finite number{unit}, got {v!r}")
    return float(v)


def _check_range(t: Tunable, v: float) -> None:
    """Refuse `v` outside the static range of `t`, naming it and the range."""
    unit = f" {t.unit}" if t.unit else ""
    below = t.lo is not None and (v <= t.lo if t.lo_open else v < t.lo)
    above = t.hi is not None and v > t.hi
    if below or above:
        raise InvalidInput(f"{t.name}: {v:g}{unit} is out of range; valid: {t.range_text()}")


@dataclass(frozen=True)
class ControllerConfig:
    """Everything an operator may tune, in SI units. Construct via `from_robot` / `patched`.

    The fields, their ranges, defaults and meanings are the rows of the table of tunables
    (`control/tunables.py`); a row that is no field here is kept in `extra`.

    Attributes:
        rate_hz: loop rate [Hz].
        ik: the IK step's parameters (lambda_max, H_0, damping measure, null space, dead
            zone, W); its `alpha` is the per-tick gain `null_space_rate` x dt.
        v_max: per-joint velocity limits (n,) [m/s, rad/s], at most the drive's.
        a_max: per-joint acceleration limits (n,) [m/s^2, rad/s^2], at most the drive's.
        caps: the bounds fixed at start-up (not patchable).
        null_space_rate: the null-space gain as a rate [1/s] (formerly `alpha`).
        margin_revolute: position-limit margin of revolute joints [rad].
        margin_prismatic: position-limit margin of prismatic joints [m].
        ee_speed_max: end-effector linear speed limit [m/s], at most `caps.ee_speed`.
        ee_angular_speed_max: end-effector angular speed limit [rad/s], at most
            `caps.ee_angular_speed`.
        jog_timeout_s: hold-to-run timeout of a jog without refresh [s].
        drive_timeout_s: state stream silence that counts as drive lost [s].
        converged_position_m: position error under which a target counts as reached [m].
        converged_rotation_rad: orientation error under which a target counts as reached [rad].
        rest_velocity: joint speed under which the command counts as at rest [m/s or rad/s].
        settle_time_s: a target counts as reached after this long within the tolerances
            with the command at rest [s].
        stall_time_s: a target whose error has not shrunk by 2 % for this long is given up
            as unreachable and the arm brakes to rest [s].
        influence_distance_m: d_i, pairs nearer than this get the velocity damper [m].
        security_distance_m: d_s, no command brings a pair nearer than this [m].
        damper_gain: xi, the approach speed allowed at d_i [m/s] (`core.damper`).
        clearance_null_space_rate: k_c, the gain of the clearance self-motion [1/s]
            (`core.damper.clearance_null_step`); 0: off.
        extra: (name, value) of the tunables that are no field of this class or of
            `IKParams`, in table order.
    """

    rate_hz: float
    ik: IKParams
    v_max: tuple[float, ...]
    a_max: tuple[float, ...]
    caps: SafetyCaps
    null_space_rate: float
    margin_revolute: float
    margin_prismatic: float
    ee_speed_max: float
    ee_angular_speed_max: float
    jog_timeout_s: float
    drive_timeout_s: float
    converged_position_m: float
    converged_rotation_rad: float
    rest_velocity: float
    settle_time_s: float
    stall_time_s: float
    influence_distance_m: float
    security_distance_m: float
    damper_gain: float
    clearance_null_space_rate: float
    extra: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def from_robot(
        cls,
        robot: Robot,
        rate_hz: float = RATE.default,
        *,
        ee_speed_cap: float = EE_SPEED_CAP,
        ee_angular_speed_cap: float = EE_ANGULAR_SPEED_CAP,
        security_distance_floor_m: float = SECURITY_DISTANCE_FLOOR_M,
        **changes,
    ) -> ControllerConfig:
        """The table's defaults for a robot, with its drive limits.

        Args:
            robot: the robot (its description's limits become the hard caps).
            rate_hz: loop rate [Hz].
            ee_speed_cap: hard cap of `ee_speed_max` [m/s], fixed for this configuration's
                lifetime (the default speed is the smaller of the table's and the cap).
            ee_angular_speed_cap: hard cap of `ee_angular_speed_max` [rad/s].
            security_distance_floor_m: hard floor of `security_distance_m` [m] (the default
                d_s is the larger of the table's and the floor).
            **changes: a patch to apply (as `patched`).

        Raises:
            InvalidInput: a cap or a change is invalid (the message names it).
        """
        caps = SafetyCaps.of(robot, ee_speed_cap, ee_angular_speed_cap, security_distance_floor_m)
        own = {f.name for f in fields(cls)} - set(_NOT_TUNABLES)
        values: dict[str, Any] = {"v_max": caps.v_max, "a_max": caps.a_max}
        ik: dict[str, Any] = {}
        extra = []
        for t in tunables():
            if t.startup_only or t.default is None:
                continue
            if t.group == "ik":
                ik[t.name] = t.choices(t.default) if t.choices is not None else t.default
            elif t.name in own:
                values[t.name] = t.default
            else:
                extra.append((t.name, t.default))
        values["rate_hz"] = rate_hz
        for t in tunables():  # a default above its start-up cap comes down to the cap
            if t.capped_by is not None and t.name in values:
                values[t.name] = min(values[t.name], getattr(caps, _CAP_ATTRS[t.capped_by]))
            if t.floored_by is not None and t.name in values:  # and one below its floor up
                values[t.name] = max(values[t.name], getattr(caps, _CAP_ATTRS[t.floored_by]))
        base = cls(ik=IKParams(**ik), caps=caps, extra=tuple(extra), **values)
        return base.patched(changes) if changes else base._validated()

    @classmethod
    def from_json(cls, robot: Robot, d: dict) -> ControllerConfig:
        """The configuration of a `to_json` dict (caps included), for `robot`.

        Former names (a recording's `ik.alpha`) are read as their tunables.

        Raises:
            InvalidInput: a value is invalid for this robot (the message names it).
        """
        d = copy.deepcopy(d)
        caps = {k: d.pop(k) for k in _CAP_ATTRS if k in d}
        return cls.from_robot(robot, **caps).patched(d)

    def value(self, name: str) -> Any:
        """The value of the tunable `name` (an enum's as the enum).

        Raises:
            KeyError: no such tunable.
        """
        t = tunable(name)
        if t.startup_only:
            return getattr(self.caps, _CAP_ATTRS[name])
        if t.group == "ik":
            return getattr(self.ik, name)
        if name in self.__dataclass_fields__:
            return getattr(self, name)
        return dict(self.extra)[name]

    def __getattr__(self, name: str) -> Any:
        # Only reached for names that are no attribute: the tunables kept in `extra`.
        for key, v in self.__dict__.get("extra", ()):
            if key == name:
                return v
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")

    def _validated(self) -> ControllerConfig:
        """Check every tunable against the table and build what is derived from them.

        Returns:
            this configuration, its `ik.alpha` set to the per-tick `null_space_rate` x dt.

        Raises:
            InvalidInput: the first invalid field, named, with its valid range.
        """
        for t in tunables():
            if t.kind != "number" or t.startup_only:
                continue
            unit = f" {t.unit}" if t.unit else ""
            v = _number(t.name, self.value(t.name))
            if t.capped_by is not None:
                cap_row = tunable(t.capped_by)
                cap = self.value(t.capped_by)
                if v > cap:
                    raise InvalidInput(
                        f"{t.name}: {v:g}{unit} exceeds the cap of {cap:g}{unit} fixed at "
                        f"start-up (valid: (0, {cap:g}]{unit}; a higher cap needs "
                        f"{cap_row.flag} when the controller starts)"
                    )
            if t.floored_by is not None:
                floor_row = tunable(t.floored_by)
                floor = self.value(t.floored_by)
                if v < floor:
                    raise InvalidInput(
                        f"{t.name}: {v:g}{unit} is below the floor of {floor:g}{unit} fixed at "
                        f"start-up (valid: [{floor:g}, {t.hi:g}]{unit}; a lower floor needs "
                        f"{floor_row.flag} when the controller starts)"
                    )
            _check_range(t, v)
        self._check_joint_rates()
        self._check_margins()
        self._check_damper()
        W_max = float(np.abs(self.ik.W).max())
        if W_max > W_ENTRY_MAX:
            raise InvalidInput(
                f"W: an entry of magnitude {W_max:g} is out of range; valid: |W_ij| <= "
                f"{W_ENTRY_MAX:g} (only the ratios of the weights matter)"
            )
        try:  # what the controller derives: must build, whatever the fields were
            done = replace(self, ik=self.ik.with_changes(alpha=self.null_space_rate * self.dt))
            done._limits(np.asarray(self.caps.q_min), np.asarray(self.caps.q_max))
            done.tick_params()
        except (ValueError, ArithmeticError) as exc:
            raise InvalidInput(f"configuration: {exc}") from None
        return done

    def _check_joint_rates(self) -> None:
        for name, drive, units in (
            ("v_max", self.caps.v_max, (" m/s", " rad/s")),
            ("a_max", self.caps.a_max, (" m/s^2", " rad/s^2")),
        ):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (len(drive),):
                raise InvalidInput(f"{name}: expected {len(drive)} values, got {v.size}")
            for j, (x, cap) in enumerate(zip(v.tolist(), drive, strict=True)):
                if not (math.isfinite(x) and 0 < x <= cap * (1 + 1e-12)):
                    unit = units[self.caps.revolute[j]]
                    what = "exceeds the robot description's limit" if x > cap else "is invalid"
                    raise InvalidInput(
                        f"{name}[{j}] ({self.caps.joint_names[j]}) = {x:g}{unit} {what}; "
                        f"valid: (0, {cap:g}]{unit}"
                    )

    def _check_damper(self) -> None:
        """d_s < d_i, with room for one tick of the damper: xi dt < d_i - d_s (else one
        tick's allowed approach could cross d_s; core.damper)."""
        d_i, d_s = self.value("influence_distance_m"), self.value("security_distance_m")
        xi = self.value("damper_gain")
        if xi * self.dt >= d_i - d_s:
            raise InvalidInput(
                f"security_distance_m ({d_s:g} m) must be below influence_distance_m "
                f"({d_i:g} m) by more than damper_gain x dt ({xi:g} m/s x {self.dt:g} s = "
                f"{xi * self.dt:g} m)"
            )

    def _check_margins(self) -> None:
        span = np.asarray(self.caps.q_max) - np.asarray(self.caps.q_min)
        revolute = np.asarray(self.caps.revolute, dtype=bool)
        for name, mask, unit, kind in (
            ("margin_revolute", revolute, " rad", "revolute"),
            ("margin_prismatic", ~revolute, " m", "prismatic"),
        ):
            v = getattr(self, name)
            if not mask.any():
                continue
            j = int(np.flatnonzero(mask)[np.argmin(span[mask])])
            bound = 0.5 * float(span[j])
            if v >= bound:
                raise InvalidInput(
                    f"{name}: {v:g}{unit} leaves joint {self.caps.joint_names[j]} no range "
                    f"(it spans {span[j]:g}{unit}); valid: [0, {bound:g}){unit}, less than "
                    f"half the narrowest {kind} joint's range"
                )

    def patched(self, patch: dict) -> ControllerConfig:
        """A new validated config with `patch` applied.

        Keys as in `to_json` (the IK ones flat or nested under "ik"); a former name of a
        tunable (`alpha` for `null_space_rate`) is read as that tunable.

        Raises:
            InvalidInput: unknown key or invalid value; the message names the field.
        """
        flat: dict[str, Any] = {}
        nested = dict(patch.get("ik") or {})  # copies: the caller's dicts stay as they are
        for key, v in [*((k, v) for k, v in patch.items() if k != "ik"), *nested.items()]:
            name = canonical(key)
            if name in flat:
                raise InvalidInput(f"{key}: {name} given twice (under this name and another)")
            flat[name] = v
        known = {t.name: t for t in tunables()}
        fixed = sorted(k for k in flat if k in known and known[k].startup_only)
        if fixed:
            flags = ", ".join(str(known[k].flag) for k in fixed)
            raise InvalidInput(
                f"{', '.join(fixed)}: fixed when the controller starts ({flags}), not by a "
                "configuration patch"
            )
        unknown = sorted(set(flat) - set(known))
        if unknown:
            raise InvalidInput(f"unknown config field(s): {', '.join(unknown)}")
        own = {f.name for f in fields(self)} - set(_NOT_TUNABLES)
        ik_changes: dict[str, Any] = {}
        changes: dict[str, Any] = {}
        extra = dict(self.extra)
        for name, v in flat.items():
            t = known[name]
            v = _converted(t, v)
            if t.group == "ik":
                ik_changes[name] = v
            elif name in own:
                changes[name] = v
            else:
                extra[name] = v
        if extra != dict(self.extra):
            changes["extra"] = tuple((t.name, extra[t.name]) for t in tunables() if t.name in extra)
        try:
            ik = self.ik.with_changes(**ik_changes) if ik_changes else self.ik
            candidate = replace(self, ik=ik, **changes)
        except (TypeError, ValueError, ArithmeticError) as exc:
            raise InvalidInput(str(exc).removeprefix("IKParams.")) from None
        return candidate._validated()

    @property
    def dt(self) -> float:
        """Tick period [s]."""
        return 1.0 / self.rate_hz

    @property
    def space_distances(self) -> tuple[float, float, float]:
        """(d_i [m], d_s [m], xi [m/s]) of the velocity damper."""
        return (self.influence_distance_m, self.security_distance_m, self.damper_gain)

    def _limits(self, q_min: np.ndarray, q_max: np.ndarray) -> JointLimits:
        margin = np.where(self.caps.revolute, self.margin_revolute, self.margin_prismatic)
        return JointLimits(
            q_min + margin, q_max - margin, np.asarray(self.v_max), np.asarray(self.a_max)
        )

    def joint_limits(self, robot: Robot) -> JointLimits:
        """The robot's position limits shrunk by the margins, with this config's v/a limits.

        Raises:
            InvalidInput: `robot` is not the robot this configuration was made for.
        """
        lim = robot.limits
        if lim.q_min.shape != (len(self.caps.q_min),) or not (
            np.array_equal(lim.q_min, self.caps.q_min)
            and np.array_equal(lim.q_max, self.caps.q_max)
        ):
            raise InvalidInput("this configuration was made for a robot with other joint limits")
        return self._limits(lim.q_min, lim.q_max)

    def tick_params(self) -> IKParams:
        """IK parameters for one tick.

        The task step is clamped to 90 % of the EE speed limits x dt (the hard check on the
        true displacement then rarely has to intervene). The null-space gain is the rate
        `null_space_rate` [1/s] x dt per tick (kept so in `ik.alpha`): the paper's
        per-iteration alpha of eq. (21) would make self-motion 500 times faster at 500 Hz
        than in a 1-iteration-per-second reading, and its second-order drift would outrun
        the speed-limited task correction.
        """
        return self.ik.with_changes(
            max_linear_step=PLANNING_SPEED_FRACTION * self.ee_speed_max * self.dt,
            max_angular_step=PLANNING_SPEED_FRACTION * self.ee_angular_speed_max * self.dt,
        )

    def to_json(self) -> dict:
        """Plain JSON-able dict: every tunable by its name, the IK ones nested under "ik"
        (W as a 3x3 list, enums by value; the start-up caps as `ee_speed_cap`,
        `ee_angular_speed_cap` and `security_distance_floor_m`, which `from_json` reads back
        and `patched` refuses)."""
        d: dict[str, Any] = {}
        ik: dict[str, Any] = {}
        for t in tunables():
            v = self.value(t.name)
            if t.kind == "choice":
                v = v.value
            elif t.kind == "weights":
                v = np.asarray(v).tolist()
            elif t.kind == "per_joint":
                v = list(v)
            (ik if t.group == "ik" else d)[t.name] = v
        d["ik"] = ik
        return d


def _converted(t: Tunable, v: Any) -> Any:
    """A patch value of `t` as the configuration holds it (checked further by `_validated`).

    Raises:
        InvalidInput: not convertible; the message names the field.
    """
    if t.kind == "choice":
        try:
            return t.choices(v)
        except ValueError as exc:
            allowed = ", ".join(m.value for m in t.choices)
            raise InvalidInput(f"{t.name}: must be one of {allowed}") from exc
    if t.kind == "per_joint":
        try:
            return tuple(float(x) for x in v)
        except (TypeError, ValueError) as exc:
            raise InvalidInput(f"{t.name}: expected a list of numbers") from exc
    if t.kind == "weights":
        if (
            isinstance(v, (list, tuple))
            and len(v) == 3
            and all(isinstance(x, (int, float)) for x in v)
        ):
            W = np.diag(np.asarray(v, dtype=float))  # three diagonal weights
        else:
            try:
                W = np.asarray(v, dtype=float)
            except (TypeError, ValueError) as exc:
                raise InvalidInput("W: expected 3 weights or a 3x3 matrix") from exc
        W_abs = np.abs(W)
        if W_abs.size and not (np.all(np.isfinite(W_abs)) and W_abs.max() <= W_ENTRY_MAX):
            raise InvalidInput(
                f"W: every weight must be finite with |W_ij| <= {W_ENTRY_MAX:g} (only the "
                f"ratios of the weights matter), got a largest of {W_abs.max():g}"
            )
        return W
    v = _number(t.name, v, f" {t.unit}" if t.unit else "")
    _check_range(t, v)  # before IKParams checks it: the table's message, with the range
    return v


def upgraded_json(d: dict) -> dict:
    """A `to_json` dict with every former name under its tunable's name, where `to_json`
    puts it (a recording made before the rename has the rate `null_space_rate` as
    `ik.alpha`)."""
    d = copy.deepcopy(d)
    for group in (d, d.get("ik") or {}):
        for key in [k for k in group if canonical(k) != k]:
            t = tunable(canonical(key))
            (d["ik"] if t.group == "ik" else d)[t.name] = group.pop(key)
    return d


def scalar_keys() -> tuple[str, ...]:
    """The numeric keys a patch may set, flat as `ControllerConfig.patched` takes them (the
    table's numbers, start-up caps excepted)."""
    return tuple(t.name for t in tunables() if t.kind == "number" and not t.startup_only)
