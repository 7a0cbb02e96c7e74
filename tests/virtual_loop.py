"""Virtual time for asyncio tests: an event loop whose clock jumps to the next timer when nothing is ready.

A test that runs a driver against its emulator on it, through an in-memory network
(:mod:`pfd.sim_drivers.loopback`), has nothing outside the loop that could make a callback ready: its
timeouts, keep-alives and watchdogs happen at exact virtual times, the same on every run and on a busy
machine, in milliseconds of real time.

(looptime on PyPI does this too, but its pytest plugin, loaded as soon as it is installed, fails every
fixture's setup unless pytest-asyncio is installed as well.)
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import selectors
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

T = TypeVar("T")

END_S = 600.0
"""A scenario still waiting at this virtual time fails, instead of spinning for ever through virtual time
(a wait for something that never comes while an emulator ticks on)."""


class VirtualTimeError(RuntimeError):
    """The loop has nothing left to wait for (a deadlock), or its virtual time ran out."""


class _JumpingSelector(selectors.DefaultSelector):
    """Polls without waiting; where the loop would have waited for its next timer, moves the clock there."""

    def __init__(self) -> None:
        super().__init__()
        self.now = 0.0

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = super().select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None:
            raise VirtualTimeError("nothing is scheduled and nothing can arrive: the tasks wait on each other")
        self.now += timeout  # the loop asks for exactly the time to its next timer
        if self.now > END_S:
            raise VirtualTimeError(f"virtual time passed {END_S} s: a scenario that never ends?")
        return ready


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An event loop at virtual time 0 whose time moves only when it would otherwise wait."""

    def __init__(self) -> None:
        self._jumping = _JumpingSelector()
        super().__init__(self._jumping)

    def time(self) -> float:
        return self._jumping.now


def run_virtual(coro: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(coro)`` on a :class:`VirtualTimeLoop`: the tasks it leaves are cancelled, the loop closed."""
    loop = VirtualTimeLoop()
    try:
        return loop.run_until_complete(coro)
    finally:
        try:
            tasks = asyncio.all_tasks(loop)
            for task in tasks:
                task.cancel()
            if tasks:
                loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            loop.close()


class InlineExecutor(concurrent.futures.Executor):
    """Runs what is submitted at once, in the calling thread: the control loop's step on a virtual-time
    loop, where a worker thread would let virtual time jump past a step that is still running."""

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future[T]:
        future: concurrent.futures.Future[T] = concurrent.futures.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # handed to whoever awaits the step, as a worker thread would
            future.set_exception(exc)
        return future


class LoopClock:
    """The control loop's clock (pfd.daemon.loop.Clock) read off the running event loop: virtual time on a
    VirtualTimeLoop."""

    def now(self) -> float:
        return asyncio.get_running_loop().time()

    async def sleep_until(self, t: float) -> None:
        await asyncio.sleep(max(0.0, t - self.now()))
