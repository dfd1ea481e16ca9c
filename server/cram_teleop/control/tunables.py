"""The table of tunables: every value an operator may set, written once.

Each row names a tunable, its unit, its valid range, its default and what it means, and says
whether it is a safety cap fixed when the controller starts. Generated from this table:

- the validation and the defaults of `ControllerConfig` (`control/config.py`);
- the API's `PATCH /config` and `GET /config` models (`adapters/api/config_model.py`);
- the scene's Tuning tab (the rows marked `tuning_tab`, `adapters/scene/tuning.py`);
- the table in `docs/configuration.md` (`markdown_table`; `python -m
  cram_teleop.control.tunables docs/configuration.md` rewrites it, a test checks it).

Adding a tunable is adding a row to `TUNABLES`: a row whose name is no field of
`ControllerConfig` or of `IKParams` is kept in `ControllerConfig.extra` and read as
`config.value(name)` (or `config.<name>`). Consumers read the table through `tunables()` when
they are built, so a test may add a row.
"""

from __future__ import annotations

import enum
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from cram_teleop.core.ik import DampingMeasure, IKParams, NullSpace

Kind = Literal["number", "choice", "weights", "per_joint"]
Group = Literal["config", "ik"]

_IK = IKParams()  # the paper's IK parameters: the IK rows' defaults


@dataclass(frozen=True)
class Tunable:
    """One row of the table.

    Attributes:
        name: the key in a patch and in `GET /config` (flat).
        unit: SI unit, as written after a number ("Hz", "m^2", "" when unitless).
        doc: what it means, one line.
        default: the default value (in `unit`); None when it comes from the robot
            description (`v_max`, `a_max`).
        lo: lower bound (None: none).
        hi: upper bound (None: none, or one that depends on the robot or a cap).
        lo_open: the lower bound itself is refused (`(lo, hi]`).
        kind: "number" (a float), "choice" (a value of `choices`), "weights" (W) or
            "per_joint" (one positive number per joint).
        choices: the enum of a "choice".
        group: "ik" for the IK step's parameters (nested under "ik" in
            `ControllerConfig.to_json`), else "config".
        startup_only: a safety cap fixed when the controller starts (a flag of its
            process), never changed by a patch.
        capped_by: name of the start-up cap bounding this one from above.
        floored_by: name of the start-up floor bounding this one from below.
        flag: the command-line flag of a start-up cap.
        aliases: former names a patch still accepts.
        valid: the valid range in words, when it is not `[lo, hi]` (docs).
        shown: the default as the docs show it, when not `default` formatted.
        label: a short name for a panel (e.g. the scene's Tuning tab); `name` if empty.
        tuning_tab: shown in the scene's Tuning tab (a number, a choice or W).
    """

    name: str
    unit: str
    doc: str
    default: float | str | None
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    kind: Kind = "number"
    choices: type[enum.Enum] | None = None
    group: Group = "config"
    startup_only: bool = False
    capped_by: str | None = None
    floored_by: str | None = None
    flag: str | None = None
    aliases: tuple[str, ...] = ()
    valid: str | None = None
    shown: str | None = None
    label: str = ""
    tuning_tab: bool = False

    def range_text(self) -> str:
        """The valid range as written in messages and docs, e.g. `(0, 1] s`."""
        if self.valid is not None:
            return self.valid
        if self.kind == "choice" and self.choices is not None:
            return "one of " + ", ".join(f"`{m.value}`" for m in self.choices)
        unit = f" {self.unit}" if self.unit else ""
        if self.lo is None and self.hi is None:
            return "any finite number"
        if self.hi is None:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}{unit}"
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]{unit}"

    def default_text(self) -> str:
        """The default as the docs show it."""
        if self.shown is not None:
            return self.shown
        if isinstance(self.default, float):
            return f"{self.default:g}"
        return f"`{self.default}`"


RATE = Tunable(
    "rate_hz", "Hz", "control loop rate", 500.0, lo=50.0, hi=1000.0, shown="500"
)  # also the `--rate-hz` bounds of the controller process

TUNABLES: tuple[Tunable, ...] = (
    RATE,
    Tunable(
        "lambda_max",
        "m^2",
        "maximum damping factor λ_max (eq. 20)",
        _IK.lambda_max,
        lo=0.0,
        hi=1.0,
        group="ik",
        label="maximum damping λ_max",
        tuning_tab=True,
    ),
    Tunable(
        "threshold",
        "",
        "H₀: damping starts below this measure value",
        _IK.threshold,
        lo=0.0,
        hi=1.0,
        lo_open=True,
        group="ik",
        label="damping threshold H₀",
        tuning_tab=True,
    ),
    Tunable(
        "damping",
        "",
        "measure that drives the damping λ",
        _IK.damping.value,
        kind="choice",
        choices=DampingMeasure,
        group="ik",
        label="damping measure",
        tuning_tab=True,
    ),
    Tunable(
        "constant_lambda",
        "m^2",
        "λ with `damping = constant`",
        _IK.constant_lambda,
        lo=0.0,
        hi=1.0,
        group="ik",
    ),
    Tunable(
        "null_space_rate",
        "1/s",
        "null-space gain as a rate: the per-tick α of eq. (21) is this x dt (formerly `alpha`)",
        0.5,  # a joint at 60 deg drifts back at ~0.5 rad/s x 1.05
        lo=0.0,
        hi=100.0,
        aliases=("alpha",),
        label="null-space gain α",
        tuning_tab=True,
    ),
    Tunable(
        "null_space",
        "",
        "form of the null-space term H(q) (`paper` is eq. 23)",
        _IK.null_space.value,
        kind="choice",
        choices=NullSpace,
        group="ik",
        label="null-space term",
    ),
    Tunable(
        "dead_zone",
        "rad",
        "no self-motion while every scaled |q| is below it",
        _IK.dead_zone,
        lo=0.0,
        hi=math.pi / 2,
        group="ik",
        shown="π/4",
        label="null-space dead zone",
        tuning_tab=True,
    ),
    Tunable(
        "W",
        "",
        "task ellipsoid of Δ_W: three diagonal weights (peg-in-hole: `[1, 1, 10]`) or a 3×3 matrix",
        None,
        lo=0.0,
        hi=1e3,
        kind="weights",
        group="ik",
        valid="PSD, |W_ij| <= 1000",
        shown="identity",
        label="task weights W",
        tuning_tab=True,
    ),
    Tunable(
        "v_max",
        "m/s, rad/s",
        "per-joint velocity limits",
        None,
        kind="per_joint",
        valid="(0, the description's] per joint",
        shown="the robot description's",
    ),
    Tunable(
        "a_max",
        "m/s^2, rad/s^2",
        "per-joint acceleration limits",
        None,
        kind="per_joint",
        valid="(0, the description's] per joint",
        shown="the robot description's",
    ),
    Tunable(
        "margin_revolute",
        "rad",
        "position-limit margin of revolute joints",
        math.radians(1.0),
        lo=0.0,
        valid=">= 0 rad, less than half the narrowest revolute joint's range",
        shown="1° (0.0174533)",
    ),
    Tunable(
        "margin_prismatic",
        "m",
        "position-limit margin of prismatic joints",
        0.002,
        lo=0.0,
        valid=">= 0 m, less than half the narrowest prismatic joint's range",
    ),
    Tunable(
        "ee_speed_max",
        "m/s",
        "end-effector linear speed limit",
        0.25,
        lo=0.0,
        lo_open=True,
        capped_by="ee_speed_cap",
        valid="(0, `ee_speed_cap`] m/s",
    ),
    Tunable(
        "ee_angular_speed_max",
        "rad/s",
        "end-effector angular speed limit",
        1.0,
        lo=0.0,
        lo_open=True,
        capped_by="ee_angular_speed_cap",
        valid="(0, `ee_angular_speed_cap`] rad/s",
    ),
    Tunable(
        "ee_speed_cap",
        "m/s",
        "hard cap of `ee_speed_max` (the reduced speed of ISO 10218 by default)",
        0.25,
        lo=0.0,
        lo_open=True,
        startup_only=True,
        flag="--ee-speed-cap",
    ),
    Tunable(
        "ee_angular_speed_cap",
        "rad/s",
        "hard cap of `ee_angular_speed_max`",
        1.0,
        lo=0.0,
        lo_open=True,
        startup_only=True,
        flag="--ee-angular-speed-cap",
    ),
    Tunable(
        "jog_timeout_s",
        "s",
        "hold-to-run timeout of a jog without refresh",
        0.1,
        lo=0.0,
        hi=1.0,
        lo_open=True,
    ),
    Tunable(
        "drive_timeout_s",
        "s",
        "state-stream silence that counts as drive lost",
        0.08,
        lo=0.0,
        hi=1.0,
        lo_open=True,
    ),
    Tunable(
        "converged_position_m",
        "m",
        "position error under which a target counts as reached (coarser would call a move "
        "done cm away)",
        5e-4,
        lo=0.0,
        hi=0.05,
        lo_open=True,
    ),
    Tunable(
        "converged_rotation_rad",
        "rad",
        "orientation error under which a target counts as reached",
        math.radians(0.5),
        lo=0.0,
        hi=math.radians(10.0),
        lo_open=True,
        shown="0.5° (0.00872665)",
    ),
    Tunable(
        "rest_velocity",
        "m/s or rad/s",
        "joint speed under which the command counts as at rest",
        1e-3,
        lo=0.0,
        hi=0.05,
        lo_open=True,
    ),
    Tunable(
        "settle_time_s",
        "s",
        "a target counts as reached (`CONVERGED`) after this long within the tolerances "
        "with the command at rest",
        0.1,
        lo=0.0,
        hi=1.0,
        lo_open=True,
    ),
    Tunable(
        "stall_time_s",
        "s",
        "a target whose error has not shrunk by 2 % for this long is given up "
        "(`UNREACHABLE`) and the arm brakes to rest; at most 1.5 s so that it is answered "
        "within 2 s",
        0.5,
        lo=0.0,
        hi=1.5,
        lo_open=True,
    ),
    Tunable(
        "influence_distance_m",
        "m",
        "d_i: pairs nearer than this get the velocity damper (docs/space.md); above "
        "`security_distance_m` by more than `damper_gain` x dt",
        0.05,
        lo=0.02,
        hi=0.3,
        label="influence distance d_i",
        tuning_tab=True,
    ),
    Tunable(
        "security_distance_m",
        "m",
        "d_s: no published command brings a pair nearer than this",
        0.005,
        lo=0.0,
        hi=0.015,
        floored_by="security_distance_floor_m",
        valid="[`security_distance_floor_m`, 0.015] m",
        label="security distance d_s",
        tuning_tab=True,
    ),
    Tunable(
        "security_distance_floor_m",
        "m",
        "hard floor of `security_distance_m`: no client can bring the guard's distance below it",
        0.005,
        lo=0.0,
        hi=0.015,
        lo_open=True,
        startup_only=True,
        flag="--security-distance-floor",
    ),
    Tunable(
        "damper_gain",
        "m/s",
        "ξ: approach speed a pair may have at d_i, falling linearly to 0 at d_s",
        0.25,  # the default ee speed cap: the tip entering d_i at full speed need not brake
        lo=0.0,
        hi=1.0,
        lo_open=True,
        label="damper gain ξ",
        tuning_tab=True,
    ),
    Tunable(
        "clearance_null_space_rate",
        "1/s",
        "k_c: gain of the self-motion that increases the clearance of the pairs within "
        "`influence_distance_m` (docs/space.md); 0 = off",
        0.0,
        lo=0.0,
        hi=100.0,
        label="clearance null-space gain k_c",
    ),
)


def tunables() -> tuple[Tunable, ...]:
    """The table, as it is now (read it when building, not at import: a test may add a row)."""
    return TUNABLES


def tunable(name: str) -> Tunable:
    """The row named `name`.

    Raises:
        KeyError: no such tunable.
    """
    for t in tunables():
        if t.name == name:
            return t
    raise KeyError(name)


def canonical(name: str) -> str:
    """`name`, or the tunable it is a former name of."""
    for t in tunables():
        if name in t.aliases:
            return t.name
    return name


# --- the docs' table --------------------------------------------------------------------------

DOCS_BEGIN = "<!-- tunables:begin (generated by python -m cram_teleop.control.tunables) -->"
DOCS_END = "<!-- tunables:end -->"


def markdown_table() -> str:
    """The docs' table of the tunables (docs/configuration.md), one row per tunable."""

    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    lines = [
        "| key | unit | default | valid | meaning |",
        "|---|---|---|---|---|",
    ]
    for t in tunables():
        meaning = t.doc
        if t.startup_only:
            meaning += f"; fixed at start-up (`{t.flag}`), not by a patch"
        lines.append(
            f"| `{t.name}` | {cell(t.unit)} | {cell(t.default_text())} | "
            f"{cell(t.range_text())} | {cell(meaning)} |"
        )
    return "\n".join(lines) + "\n"


def rewrite_docs(text: str) -> str:
    """`text` with the generated table between the markers.

    Raises:
        ValueError: the markers are missing.
    """
    head, sep, rest = text.partition(DOCS_BEGIN + "\n")
    _, sep2, tail = rest.partition(DOCS_END)
    if not sep or not sep2:
        raise ValueError(f"markers {DOCS_BEGIN!r} ... {DOCS_END!r} not found")
    return head + DOCS_BEGIN + "\n" + markdown_table() + DOCS_END + tail


def main(argv: list[str] | None = None) -> int:
    """Print the table, or rewrite it in the given Markdown file."""
    args = sys.argv[1:] if argv is None else argv
    if not args:
        print(markdown_table(), end="")
        return 0
    path = Path(args[0])
    path.write_text(rewrite_docs(path.read_text(encoding="utf-8")), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
