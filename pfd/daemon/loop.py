"""The fixed-rate control loop: read the latest readings, run one pipeline tick, send the commands.

The loop owns timing only. It never blocks on a device (drivers keep their latest reading) and it never
sleeps inside a tick. Ticks are scheduled on absolute deadlines so that lateness does not accumulate;
a tick that starts after its deadline is an overrun, counted with its lateness. A tick that starts more
than ``overrun_stop_s`` late commands zero motion: the commands before it have been held for longer
than the loop can vouch for.

On the daemon's event loop (:meth:`ControlLoop.run`) the pipeline's step runs in a worker thread, so a
slow step (a hard frame for the detector, a re-plan) never holds up what shares the event loop: the
base's keep-alive, the scanner's supervision, the status socket. The loop waits for the step for three
quarters of a period; a step that takes longer leaves the tick to send the newest completed step's commands again
(counted, logged once per episode), and commands older than ``overrun_stop_s`` become a stop. Numpy
releases the GIL in its heavy work, so the step and the event loop share the CPU rather than queue.
:meth:`ControlLoop.tick` is the same tick run inline, for trials on the simulated clock.
"""

from __future__ import annotations

import asyncio
import math
import signal
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from pfd.drivers.interfaces import DepthCamera, LaserScanner, MobileBase, PanUnit
from pfd.log import get_logger
from pfd.pipeline import FollowPipeline, TickInputs, TickOutputs

log = get_logger("loop")
_NO_PATH = np.zeros((0, 2))


@dataclass
class Devices:
    """The four devices the daemon drives, real or simulated."""

    pan: PanUnit
    laser: LaserScanner
    camera: DepthCamera
    base: MobileBase

    def all(self) -> tuple[PanUnit, LaserScanner, DepthCamera, MobileBase]:
        return (self.pan, self.laser, self.camera, self.base)


def read_inputs(devices: Devices, t: float) -> TickInputs:
    """The newest reading of each device, as the pipeline sees them at time ``t``."""
    return TickInputs(
        t=t,
        odometry=devices.base.odometry(),
        pan=devices.pan.state(),
        scan=devices.laser.latest(),
        frame=devices.camera.latest(),
        base=devices.base.status(),
    )


def send_outputs(devices: Devices, out: TickOutputs, motion: bool = True) -> None:
    """Send one tick's commands (zeros instead when ``motion`` is off: a dry run)."""
    devices.base.command(out.v if motion else 0.0, out.omega if motion else 0.0)
    devices.pan.command_rate(out.pan_rate if motion else 0.0)


def held(out: TickOutputs, reason: str) -> TickOutputs:
    """``out`` with the base held at zero for ``reason`` (the pan keeps tracking)."""
    return replace(out, v=0.0, omega=0.0, mode="stopped", stop_reason=reason)


def stop_motion(devices: Devices) -> None:
    """Zero the base and the pan rate (used on shutdown and on faults)."""
    devices.base.command(0.0, 0.0)
    devices.pan.command_rate(0.0)


class Clock(Protocol):
    """Where the loop gets its time: the host's monotonic clock, or a (scaled) simulated one."""

    def now(self) -> float: ...

    async def sleep_until(self, t: float) -> None: ...


class MonotonicClock:
    """The host's monotonic clock."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, t: float) -> None:
        await asyncio.sleep(max(0.0, t - time.monotonic()))


class ScaledClock:
    """Simulated time running ``speed_up`` times faster than the host's monotonic clock, from 0."""

    def __init__(self, speed_up: float = 1.0) -> None:
        if speed_up <= 0:
            raise ValueError("speed_up must be positive")
        self.speed_up = speed_up
        self._origin = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._origin) * self.speed_up

    async def sleep_until(self, t: float) -> None:
        await asyncio.sleep(max(0.0, (t - self.now()) / self.speed_up))


FAILURE_LOG_EVERY = 300  # a failing tick is logged the first time, then once every this many failures
STEP_WAIT = 0.75
"""A tick waits this share of the period for the pipeline's step before sending the last commands again
(the rest of the period is for sending them and the tick's bookkeeping)."""
STEP_DRAIN_S = 2.0
"""On stop, the step still running is waited for this long (it cannot be interrupted)."""
EPISODE_QUIET_S = 2.0
"""An episode of held ticks or overruns ends once none has come for this long (loop time)."""
RECENT_TICKS = 9000  # tick durations kept for percentiles: the last 5 minutes at 30 Hz


@dataclass
class LoopStats:
    """Timing of the loop: lateness in loop-clock seconds, tick durations in host seconds."""

    ticks: int = 0
    overruns: int = 0
    failures: int = 0
    held_ticks: int = 0  # ticks that sent the previous step's commands again: the step was still running
    max_lateness: float = 0.0
    total_lateness: float = 0.0
    tick_durations: deque[float] = field(default_factory=lambda: deque(maxlen=RECENT_TICKS))

    def record(self, lateness: float, duration: float) -> None:
        """Account one tick; ``lateness`` > 0 means it ended after the next tick's deadline."""
        self.ticks += 1
        self.tick_durations.append(duration)
        if lateness > 0:
            self.overruns += 1
            self.total_lateness += lateness
            self.max_lateness = max(self.max_lateness, lateness)


class Episodes:
    """Events of one kind (held ticks, overruns) logged by episode: a warning at an episode's first event,
    and its count once none has come for EPISODE_QUIET_S, so a recurring slow step is two lines, not two
    a second."""

    def __init__(self, started: str, ended: str, logger: Any = None) -> None:
        self.started, self.ended = started, ended
        self.log = logger if logger is not None else log
        self._count = 0
        self._last = -math.inf

    def event(self, t: float, **fields: object) -> None:
        if not self._count:
            self.log.warning(self.started, t=round(t, 3), **fields)
        self._count += 1
        self._last = t

    def quiet(self, t: float) -> None:
        if self._count and t - self._last >= EPISODE_QUIET_S:
            self.log.info(self.ended, t=round(t, 3), count=self._count)
            self._count = 0


TickHook = Callable[[float], None]
OutputHook = Callable[[TickOutputs], bool]


class ControlLoop:
    """Runs the pipeline at a fixed rate until stopped.

    ``before_tick(t)`` runs first in each tick (the simulated bench advances its world there);
    ``after_tick(outputs)`` runs last and returns False to end the loop (a finished trial). With
    ``motion`` off (a dry run) everything runs but the base and pan are sent zeros.
    """

    def __init__(
        self,
        devices: Devices,
        pipeline: FollowPipeline,
        rate_hz: float,
        clock: Clock | None = None,
        before_tick: TickHook | None = None,
        after_tick: OutputHook | None = None,
        *,
        overrun_stop_s: float = math.inf,
        motion: bool = True,
        step_executor: Executor | None = None,
    ) -> None:
        self.devices = devices
        self.step_executor = step_executor
        """Where the pipeline's step runs: a thread of the loop's own when None (tests on a virtual-time
        event loop hand an executor that runs it at once, so nothing outside the loop makes time pass)."""
        self.pipeline = pipeline
        self.period = 1.0 / rate_hz
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.before_tick = before_tick
        self.after_tick = after_tick
        self.overrun_stop_s = overrun_stop_s
        self.motion = motion
        self.stats = LoopStats()
        self.last: TickOutputs | None = None
        self.last_inputs: TickInputs | None = None
        self.requests: deque[str] = deque(maxlen=8)
        """Operators' requests (follow, release), each delivered with the next tick's inputs."""
        self.fresh = False
        """Whether the last tick's outputs came from a step of its own (False: the previous step's, held)."""
        self._step: tuple[TickInputs, asyncio.Future[TickOutputs]] | None = None
        self.interrupted_by: list[signal.Signals] = []
        """Signals (SIGINT, SIGTERM) that stopped the loop before its job was done; empty when it finished."""
        self._slow_steps = Episodes("pipeline step slower than the tick; sending the last commands again", "pipeline steps on time again")
        self._overruns = Episodes("loop overrun", "loop on time again")

    def tick(self, t: float, late_s: float = 0.0) -> TickOutputs:
        """One tick at loop time ``t``, started ``late_s`` after its deadline, its step run inline."""
        inputs = self._inputs(t)
        return self._send(self.pipeline.step(inputs), inputs, late_s)

    def _inputs(self, t: float) -> TickInputs:
        if self.before_tick is not None:
            self.before_tick(t)
        inputs = read_inputs(self.devices, t)
        if self.requests:
            inputs = replace(inputs, request=self.requests.popleft())
        return inputs

    def _send(self, out: TickOutputs, inputs: TickInputs, late_s: float) -> TickOutputs:
        if late_s > self.overrun_stop_s:
            out = held(out, f"loop overran: tick {late_s * 1000:.0f} ms late")
        send_outputs(self.devices, out, self.motion)
        self.last, self.last_inputs, self.fresh = out, inputs, True
        return out

    async def _threaded_tick(self, t: float, late_s: float, worker: Executor) -> TickOutputs:
        """A tick whose step runs in ``worker``: its own step's commands if that finishes within STEP_WAIT of
        the period, else the newest completed step's again (zero once they are older than overrun_stop_s)."""
        if self._step is None:
            inputs = self._inputs(t)
            future = asyncio.get_running_loop().run_in_executor(worker, self.pipeline.step, inputs)
            self._step = (inputs, future)
        elif self.before_tick is not None:
            self.before_tick(t)
        inputs, future = self._step
        speed = getattr(self.clock, "speed_up", 1.0)
        await asyncio.wait((future,), timeout=self.period * STEP_WAIT / speed)
        if future.done():
            self._step = None
            out = self._send(future.result(), inputs, late_s)  # a step that raised raises here
            self._slow_steps.quiet(t)
            return out
        return self._hold(t)

    def _hold(self, t: float) -> TickOutputs:
        """The step is still running: send the last commands again, or zeros once they are too old."""
        self.stats.held_ticks += 1
        self._slow_steps.event(t, period_s=round(self.period, 4))
        last = self.last
        if last is None:
            stop_motion(self.devices)
            self.fresh = False
            return TickOutputs(t, 0.0, 0.0, 0.0, "stopped", "first step still running", None, -1, _NO_PATH, 0.0, None)
        if t - last.t > self.overrun_stop_s:
            last = held(last, f"pipeline step running late: commands {(t - last.t) * 1000:.0f} ms old")
        send_outputs(self.devices, last, self.motion)
        self.last, self.fresh = last, False
        return last

    async def run(self, stop: asyncio.Event) -> None:
        """Tick on absolute deadlines until ``stop`` is set or ``after_tick`` says the job is done.

        A tick that ends after the next deadline is an overrun; the schedule then restarts from the
        end of that tick rather than bursting through the missed ticks.
        """
        deadline = self.clock.now()
        worker = self.step_executor or ThreadPoolExecutor(max_workers=1, thread_name_prefix="pfd-step")
        try:
            while not stop.is_set():
                await self.clock.sleep_until(deadline)
                if stop.is_set():
                    break
                started = time.perf_counter()
                now = self.clock.now()
                out = await self._guarded_tick(now, now - deadline, worker)
                duration = time.perf_counter() - started
                deadline += self.period
                lateness = self.clock.now() - deadline
                self.stats.record(lateness, duration)
                if lateness > 0:
                    self._overruns.event(now, lateness_s=round(lateness, 4), tick=self.stats.ticks)
                    deadline += lateness
                else:
                    self._overruns.quiet(now)
                if out is not None and self.after_tick is not None and not self.after_tick(out):
                    break
        finally:
            if self._step is not None:  # let the running step end before the devices stop
                await asyncio.wait((self._step[1],), timeout=STEP_DRAIN_S)
                self._step = None
            if worker is not self.step_executor:
                worker.shutdown(wait=False)

    async def _guarded_tick(self, t: float, late_s: float, worker: Executor) -> TickOutputs | None:
        """A tick that cannot take the daemon down: on any error the base is stopped and the loop goes on."""
        try:
            return await self._threaded_tick(t, late_s, worker)
        except Exception:
            self.stats.failures += 1
            if self.stats.failures == 1 or self.stats.failures % FAILURE_LOG_EVERY == 0:
                log.exception("tick failed; base commanded to zero", failures=self.stats.failures)
            try:
                stop_motion(self.devices)
            except Exception:
                log.exception("cannot command zero motion")
            return None
