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


class CourseError(ConfigError):
    """A course file is malformed or describes an impossible course (e.g. a path through an obstacle)."""


class DataFormatError(PfdError):
    """A recorded data file (PCD capture, recording) cannot be decoded."""
