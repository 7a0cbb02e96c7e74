"""A simulated monotonic clock shared by a driver and its in-process emulator.

Whoever waits on it (a read timeout, a sleep between polls, a worker's stop event) moves simulated time
forward at once, so a test runs as fast as the code does and gives the same result however loaded the
machine is. A test that runs a driver's own thread holds the clock at a *limit*: threads that want to go
past it block (in real time) until :meth:`VirtualClock.run_until` moves it, so the test acts at exact
simulated times while the driver thread is parked, and only one thread moves time at once.
"""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import Awaitable
from typing import TypeVar

from pfd.errors import DeviceTimeoutError

T = TypeVar("T")

STALL_S = 10.0
"""Real seconds :meth:`VirtualClock.run_until` waits for a thread to reach the limit before it gives up."""


class VirtualClock:
    """Simulated time: call it for the time, :meth:`sleep` / :meth:`wait` to let time pass (a Sleeper)."""

    def __init__(self, start: float = 0.0) -> None:
        self._now = start
        self._limit = math.inf
        self._held = 0
        self._cond = threading.Condition()

    def __call__(self) -> float:
        return self._now

    @property
    def limit(self) -> float:
        """Time does not pass beyond this (inf: free-running, the waiter moves it)."""
        return self._limit

    def sleep(self, seconds: float) -> None:
        with self._cond:
            self._pass(self._now + max(0.0, seconds), None)

    def sleep_until(self, t: float) -> None:
        with self._cond:
            self._pass(t, None)

    def wait(self, event: threading.Event, timeout: float) -> bool:
        """Until ``event`` is set (seen at once if it already is, or when a held waiter is let go) or the timeout."""
        with self._cond:
            return self._pass(self._now + max(0.0, timeout), event)

    def _pass(self, t: float, event: threading.Event | None) -> bool:
        while t > self._limit and not (event is not None and event.is_set()):
            self._now = max(self._now, self._limit)
            self._held += 1
            self._cond.notify_all()
            self._cond.wait()
            self._held -= 1
        if event is not None and event.is_set():
            return True
        self._now = max(self._now, t)
        self._cond.notify_all()
        return event is None

    def hold(self) -> None:
        """Stop time where it is: the next thread to wait blocks until :meth:`run_until`."""
        with self._cond:
            self._limit = self._now

    def run_until(self, t: float) -> None:
        """Let the waiting threads move time to ``t``; returns once one of them is held there (or the limit
        is moved by another thread, e.g. :meth:`release` once they are done).

        Raises DeviceTimeoutError if none gets there within STALL_S real seconds (a thread blocked on
        something else than this clock).
        """
        with self._cond:
            limit = self._limit = max(t, self._now)
            self._cond.notify_all()
            if not self._cond.wait_for(lambda: (self._held > 0 and self._now >= t) or self._limit != limit, STALL_S):
                raise DeviceTimeoutError(f"no thread on the virtual clock reached t={t:.3f} s (it is at {self._now:.3f} s)")

    def advance(self, seconds: float) -> None:
        """:meth:`run_until` ``seconds`` from now."""
        self.run_until(self._now + seconds)

    def release(self) -> None:
        """No limit any more: waiters move time freely again (a held one goes on at once)."""
        with self._cond:
            self._limit = math.inf
            self._cond.notify_all()

    async def pace(self, step: Awaitable[T], *, tick: float = 0.05, last: bool = False) -> T:
        """Await ``step`` (say a device's async start or stop, whose work runs in threads waiting on this
        clock), letting time run ``tick`` by ``tick`` until it is done.

        Afterwards the clock is held where the last tick ended, with the threads the step started waiting
        there; with ``last`` (no thread will wait on the clock any more) it is let go.
        """
        if math.isinf(self._limit):
            self.hold()
        task = asyncio.ensure_future(step)
        while True:
            ticker = asyncio.ensure_future(asyncio.to_thread(self.advance, tick))
            await asyncio.wait({task, ticker}, return_when=asyncio.FIRST_COMPLETED)
            if task.done():
                break
            await ticker
        if last or task.exception() is not None:
            self.release()
        await ticker
        return task.result()
