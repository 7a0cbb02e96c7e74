"""Where the drivers' threads wait: the wall clock by default, a simulated clock in tests.

A driver that sleeps between polls or waits on a stop event does so through a :class:`Sleeper`, so that a
test can run it against an in-process emulator on a virtual clock (see
:mod:`pfd.sim_drivers.virtual_clock`), where a wait advances simulated time instead of taking real time.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Sleeper(Protocol):
    """Sleeping, and waiting for an event with a timeout, on some clock."""

    def sleep(self, seconds: float) -> None: ...

    def wait(self, event: threading.Event, timeout: float) -> bool:
        """Wait until ``event`` is set or ``timeout`` seconds pass; whether it is set."""
        ...


class WallSleeper:
    """The host's own waits (``time.sleep``, ``Event.wait``)."""

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)

    def wait(self, event: threading.Event, timeout: float) -> bool:
        return event.wait(timeout)


WALL = WallSleeper()
