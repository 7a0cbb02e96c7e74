"""The S300 driver reading its emulator through an in-process port on a held virtual clock, for tests.

The driver's reader thread is the only one moving the clock, and only as far as the test lets it
(:meth:`S300Rig.run`); the test then takes what has arrived, so every count is exact and no wall time is
waited for.
"""

from __future__ import annotations

from collections.abc import Callable

from pfd.config import S300Config
from pfd.drivers.sick_s300 import S300Laser, S300Scan
from pfd.errors import DeviceConnectionError, DeviceTimeoutError
from pfd.sim_drivers.s300_emulator import InProcessS300Emulator, Scene
from pfd.sim_drivers.virtual_clock import VirtualClock

STEP_S = 0.01
"""Virtual time let run between looks for a scan."""


class S300Rig:
    """An emulator and a driver on one virtual clock; a context manager (opens the driver, then closes all)."""

    def __init__(self, scene: Scene | None = None, cfg: S300Config | None = None, **emulator: object) -> None:
        self.clock = VirtualClock()
        self.clock.hold()
        self.emu = InProcessS300Emulator(scene, clock=self.clock, **emulator)  # type: ignore[arg-type]
        self.laser = self.driver(cfg or S300Config())

    def driver(self, cfg: S300Config) -> S300Laser:
        """Another driver on the emulator's port and this clock (not opened)."""
        return S300Laser(cfg, port=self.emu.port, clock=self.clock, sleeper=self.clock)

    def reopen(self, cfg: S300Config) -> None:
        """Close the driver (its reader let go of the clock first) and open another with ``cfg``."""
        self.clock.release()
        self.laser.close()
        self.clock.hold()
        self.laser = self.driver(cfg)
        self.laser.open()

    def __enter__(self) -> S300Rig:
        self.laser.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.clock.release()
        self.laser.close()
        self.emu.stop()

    def run(self, seconds: float) -> None:
        """Let the reader run on for ``seconds`` of virtual time."""
        self.clock.advance(seconds)

    def arrived(self) -> list[S300Scan]:
        """The scans the driver holds and no read has taken yet, in order."""
        out = []
        while True:
            try:
                out.append(self.laser.read(0.0))
            except DeviceTimeoutError:
                return out

    def read(self, timeout: float = 1.0) -> S300Scan:
        """The next scan, letting virtual time run up to ``timeout``; the driver's errors as :meth:`S300Laser.read`."""
        deadline = self.clock() + timeout
        while True:
            try:
                return self.laser.read(0.0)
            except DeviceTimeoutError:
                if self.clock() >= deadline:
                    raise
            self.run(STEP_S)

    def read_until(self, done: Callable[[S300Scan], bool], timeout: float = 3.0) -> list[S300Scan]:
        """Scans until one is ``done``, reading through timeouts and connection losses; AssertionError
        after ``timeout`` of virtual time."""
        out: list[S300Scan] = []
        deadline = self.clock() + timeout
        while True:
            try:
                out.append(self.laser.read(0.0))
            except (DeviceTimeoutError, DeviceConnectionError):
                if self.clock() >= deadline:
                    raise AssertionError("the driver did not get there in time") from None
                self.run(STEP_S)
                continue
            if done(out[-1]):
                return out
