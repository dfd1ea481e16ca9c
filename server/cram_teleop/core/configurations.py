"""CRAM's named joint configurations and task weights, as data beside the robot.

`robot_description/cram/configurations.toml` is the single source of truth for the straight
and home poses, the scene's presets, the research scenarios' start poses and the peg-in-hole
task weights W (eq. (19) of the CRAM paper). :func:`read_configurations` reads it in SI units
(q_1 [m], q_2..q_12 [rad]) and checks every configuration against the joint limits of the DH
table (`core.description`); :func:`cram_configurations` is the checked CRAM file, read once.
"""

from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cram_teleop.core.description import DHTable, default_configurations_path, read_dh_table
from cram_teleop.errors import InvalidInput, RobotModelError

__all__ = [
    "NamedConfiguration",
    "RobotConfigurations",
    "TaskWeights",
    "cram_configurations",
    "read_configurations",
]


@dataclass(frozen=True)
class NamedConfiguration:
    """A joint configuration with a name.

    Attributes:
        name: its key in the file ("home", "straight", ...).
        q: the joint positions [m, rad], shape (n,).
        description: what it is, in words.
        preset: the scene's Presets label for it, or None when it is not a preset.
    """

    name: str
    q: tuple[float, ...]
    description: str
    preset: str | None


@dataclass(frozen=True)
class TaskWeights:
    """A diagonal task-space weight W of the WHIM (eq. (18)).

    Attributes:
        name: its key in the file ("peg_in_hole").
        diagonal: W's diagonal (3,), each > 0 [1].
        description: what it is, in words.
    """

    name: str
    diagonal: tuple[float, float, float]
    description: str

    @property
    def matrix(self) -> np.ndarray:
        """W as a read-only (3, 3) array."""
        W = np.diag(np.asarray(self.diagonal, dtype=float))
        W.setflags(write=False)
        return W


@dataclass(frozen=True)
class RobotConfigurations:
    """The named configurations and task weights of one robot, in file order.

    Attributes:
        configurations: the named joint configurations.
        task_weights: the named task weights.
    """

    configurations: tuple[NamedConfiguration, ...]
    task_weights: tuple[TaskWeights, ...]

    def names(self) -> tuple[str, ...]:
        """Names of the configurations, in file order."""
        return tuple(c.name for c in self.configurations)

    def configuration(self, name: str) -> NamedConfiguration:
        """The configuration called `name`.

        Raises:
            InvalidInput: no configuration has that name (the message lists those that do).
        """
        for c in self.configurations:
            if c.name == name:
                return c
        raise InvalidInput(
            f"no configuration named {name!r}; the named configurations are: "
            + ", ".join(self.names())
        )

    def q(self, name: str) -> tuple[float, ...]:
        """The joint positions [m, rad] of the configuration called `name` (see
        `configuration`)."""
        return self.configuration(name).q

    def presets(self) -> dict[str, tuple[float, ...]]:
        """Preset label -> joint positions [m, rad], in file order."""
        return {c.preset: c.q for c in self.configurations if c.preset is not None}

    def weights(self, name: str) -> TaskWeights:
        """The task weights called `name`.

        Raises:
            InvalidInput: none have that name (the message lists those that exist).
        """
        for w in self.task_weights:
            if w.name == name:
                return w
        raise InvalidInput(
            f"no task weights named {name!r}; the named task weights are: "
            + ", ".join(w.name for w in self.task_weights)
        )


def _numbers(value: Any, where: str) -> tuple[float, ...]:
    if not isinstance(value, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    ):
        raise RobotModelError(f"{where}: expected a list of numbers, got {value!r}")
    out = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in out):
        raise RobotModelError(f"{where}: every value must be finite, got {value!r}")
    return out


def _text(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise RobotModelError(f"{where}: expected a string, got {value!r}")
    return value


def read_configurations(
    path: str | Path | None = None, table: DHTable | None = None
) -> RobotConfigurations:
    """Read a named-configurations TOML file and check it against the robot's joint limits.

    Args:
        path: the file; CRAM's `configurations.toml` when None.
        table: the robot's DH table (its joint count and limits); CRAM's when None.

    Returns:
        The configurations [m, rad] and task weights, in file order.

    Raises:
        RobotModelError: the file is missing, not TOML, or has no configuration; a
            configuration does not have one value per joint or leaves the joint limits (the
            message names it, the joint and the limit); task weights are not 3 numbers > 0.
    """
    path = Path(path) if path is not None else default_configurations_path()
    table = table if table is not None else read_dh_table()
    try:
        with path.open("rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise RobotModelError(f"named configurations not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise RobotModelError(f"{path.name}: not valid TOML: {exc}") from None
    unknown = set(raw) - {"configuration", "task_weights"}
    if unknown:
        raise RobotModelError(
            f"{path.name}: unknown section(s) {sorted(unknown)}; expected "
            "[configuration.<name>] and [task_weights.<name>]"
        )
    configurations = []
    for name, entry in raw.get("configuration", {}).items():
        where = f"{path.name} configuration {name!r}"
        if not isinstance(entry, dict):
            raise RobotModelError(f"{where}: expected a table [configuration.{name}]")
        q = _numbers(entry.get("q"), f"{where} q")
        if len(q) != table.n:
            raise RobotModelError(f"{where}: q has {len(q)} values, the robot {table.n} joints")
        for j, (v, link) in enumerate(zip(q, table.links, strict=True), start=1):
            if not link.q_min <= v <= link.q_max:
                raise RobotModelError(
                    f"{where}: q_{j} = {v:g} is outside the joint limits "
                    f"[{link.q_min:g}, {link.q_max:g}]"
                )
        preset = entry.get("preset")
        configurations.append(
            NamedConfiguration(
                name,
                q,
                _text(entry.get("description", ""), f"{where} description"),
                None if preset is None else _text(preset, f"{where} preset"),
            )
        )
    if not configurations:
        raise RobotModelError(f"{path.name}: no [configuration.<name>] section")
    weights = []
    for name, entry in raw.get("task_weights", {}).items():
        where = f"{path.name} task_weights {name!r}"
        if not isinstance(entry, dict):
            raise RobotModelError(f"{where}: expected a table [task_weights.{name}]")
        diagonal = _numbers(entry.get("diagonal"), f"{where} diagonal")
        if len(diagonal) != 3 or not all(v > 0.0 for v in diagonal):
            raise RobotModelError(f"{where}: diagonal must be 3 numbers > 0, got {diagonal}")
        weights.append(
            TaskWeights(
                name,
                (diagonal[0], diagonal[1], diagonal[2]),
                _text(entry.get("description", ""), f"{where} description"),
            )
        )
    return RobotConfigurations(tuple(configurations), tuple(weights))


@functools.cache
def cram_configurations() -> RobotConfigurations:
    """CRAM's named configurations and task weights (`read_configurations()`, read once)."""
    return read_configurations()
