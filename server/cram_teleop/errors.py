"""The package's exception hierarchy: one root, one subclass per failure."""


class CramError(Exception):
    """Root of every error raised on purpose by cram_teleop."""


class InvalidInput(CramError, ValueError):
    """An input from outside (operator, API, bus, file) is malformed or out of range."""


class RobotModelError(CramError, ValueError):
    """A robot description cannot be used (not serial, unsupported joint, bad table)."""


class FrameNotFound(RobotModelError, KeyError):
    """A frame name that the model does not have; the message lists the frames it has."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""
