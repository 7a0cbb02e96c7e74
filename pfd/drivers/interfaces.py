"""Device interfaces of pfd.

Each device kind has one abstract interface; real drivers and simulated twins implement it. Interfaces are
latest-value: the control loop never blocks on a device, it asks for the newest reading and judges its age.
The readings themselves are in :mod:`pfd.core.readings`.
"""

from __future__ import annotations

import abc
from typing import TypeVar

from pfd.core.readings import BaseLimits, BaseStatus, DepthFrame, LaserScan, Odometry, PanState


_D = TypeVar("_D", bound="Device")


class Device(abc.ABC):  # noqa: B024 - the base of the interfaces below, which declare the abstract methods
    """Lifecycle shared by every device: start and stop are idempotent."""

    async def start(self) -> None:  # noqa: B027 - optional hook
        """Connect and begin producing readings."""

    async def stop(self) -> None:  # noqa: B027 - optional hook
        """Leave the device safe and release it."""

    async def __aenter__(self: _D) -> _D:
        """``async with device:`` starts it, and stops it however the block ends (diagnostics, tests)."""
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()


class PanUnit(Device):
    """A pan axis carrying the depth camera (tilt, where present, is held at 0)."""

    @abc.abstractmethod
    def state(self) -> PanState | None:
        """The newest pan reading, or None before the first."""

    @abc.abstractmethod
    def command_rate(self, rate: float) -> None:
        """Command a pan rate (rad/s); the unit clamps it to its limits."""

    @abc.abstractmethod
    def home(self) -> None:
        """Find the axis' zero (may take seconds on real hardware)."""

    @abc.abstractmethod
    def park(self) -> None:
        """Move to 0 rad and hold, without blocking; a :meth:`stop` after it waits (bounded) for the park to finish."""


class LaserScanner(Device):
    """A planar laser scanner."""

    @abc.abstractmethod
    def latest(self) -> LaserScan | None:
        """The newest scan, or None before the first."""


class DepthCamera(Device):
    """A depth camera."""

    @abc.abstractmethod
    def latest(self) -> DepthFrame | None:
        """The newest depth frame, or None before the first."""


class MobileBase(Device):
    """A differential-drive base commanded in (v, omega)."""

    @abc.abstractmethod
    def command(self, v: float, omega: float) -> None:
        """Command a body twist (m/s, rad/s); the base clamps to its limits."""

    @abc.abstractmethod
    def odometry(self) -> Odometry | None:
        """The newest odometry, or None before the first."""

    @abc.abstractmethod
    def status(self) -> BaseStatus:
        """Current base health."""

    @abc.abstractmethod
    def limits(self) -> BaseLimits:
        """Kinematic limits of the base."""
