"""CRAM Teleop: web teleoperation of CRAM, a 12-DoF cable-driven remote access manipulator.

Importing this package has no side effects: nothing is loaded, opened or started. The public
face of the kinematics core is re-exported here::

    from cram_teleop import load_robot, ik_step, solve, IKParams, StepPlan
    from cram_teleop import measures
"""

from cram_teleop.errors import CramError, FrameNotFound, InvalidInput, RobotModelError

__all__ = [
    "CramError",
    "FrameNotFound",
    "IKParams",
    "InvalidInput",
    "Robot",
    "RobotModelError",
    "StepPlan",
    "ik_step",
    "load_robot",
    "measures",
    "solve",
]

__version__ = "0.1.0"


def __getattr__(name: str):  # lazy: keep `import cram_teleop` cheap (no pinocchio load)
    if name in ("Robot", "load_robot"):
        from cram_teleop.core import robot

        return getattr(robot, name)
    if name == "measures":
        from cram_teleop.core import measures

        return measures
    if name in ("IKParams", "StepPlan", "ik_step", "solve"):
        from cram_teleop.core import ik

        return getattr(ik, name)
    raise AttributeError(f"module 'cram_teleop' has no attribute {name!r}")
