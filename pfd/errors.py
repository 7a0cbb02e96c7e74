"""One error hierarchy for pfd: every failure a user can act on is a PfdError with a message saying what to do."""

from __future__ import annotations


class PfdError(Exception):
    """Base of every error pfd raises on purpose."""


class ConfigError(PfdError):
    """A configuration or course file is unusable; the message names the file, the key and the reason."""

    def __init__(self, source: str, key: str, reason: str) -> None:
        self.source = source
        self.key = key
        self.reason = reason
        super().__init__(f"{source}: {key}: {reason}" if key else f"{source}: {reason}")

    def __reduce__(self) -> tuple[type, tuple[str, str, str]]:
        # Trials run in worker processes: the error must cross back with its parts.
        return type(self), (self.source, self.key, self.reason)


class CourseError(ConfigError):
    """A course file is malformed or describes an impossible course (e.g. a path through an obstacle)."""


class OutputPathError(ConfigError):
    """An output the user named cannot be written as asked (a folder where a file is meant, a missing
    folder, a link planted where pfd writes): refused before anything is written."""


class MissingExtraError(PfdError):
    """A command or option needs a package of one of pfd's extras that is not installed; the message
    names the ``pip install`` that brings it."""


class DataFormatError(PfdError):
    """A recorded data file (PCD capture, recording) cannot be decoded."""


class DeviceError(PfdError):
    """A device cannot be used as asked; the message names the device, the port and what to check."""


class DeviceTimeoutError(DeviceError, TimeoutError):
    """A device did not answer (or sent nothing valid) within its timeout, after every retry."""


class DeviceConnectionError(DeviceError, ConnectionError):
    """A device's port is missing or vanished, or no line setting reaches the device."""


class ChecksumError(DeviceError):
    """Replies kept failing their checksum after every retry."""


class DeviceStatusError(DeviceError):
    """A device answered with a non-zero status code (carried with its name)."""

    def __init__(self, message: str, code: int, name: str) -> None:
        self.code = code
        self.name = name
        super().__init__(message)

    def __reduce__(self) -> tuple[type, tuple[str, int, str]]:
        return type(self), (str(self), self.code, self.name)


class DeviceInitError(DeviceError):
    """A device is not the one expected (version, axis count) or its configuration failed."""


class MotionError(DeviceError):
    """An axis stopped itself on a position error (stall, hard stop); carries the axis name."""

    def __init__(self, message: str, axis: str) -> None:
        self.axis = axis
        super().__init__(message)

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return type(self), (str(self), self.axis)


class NotHomedError(DeviceError):
    """A motion command before homing, or after the device lost its zero (a chip reset)."""


class EStopError(DeviceError):
    """The device reports its emergency stop engaged."""
