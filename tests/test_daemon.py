"""The asyncio daemon: fixed-rate loop, overrun accounting, and a safe stop on SIGTERM."""

import asyncio
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pfd.daemon.loop import ControlLoop, ScaledClock
from pfd.daemon.service import run_service
from pfd.evaluation.trials import build_bench
from pfd.pipeline import FollowPipeline
from virtual_loop import InlineExecutor


class SteppedClock:
    """A loop clock that jumps to each deadline at once; ticks cost what the pipeline says they cost."""

    def __init__(self):
        self.t = 0.0

    def now(self):
        return self.t

    async def sleep_until(self, t):
        self.t = max(self.t, t)
        await asyncio.sleep(0)


class SlowPipeline(FollowPipeline):
    """Every fifth tick costs 60 ms of loop time (almost two periods at 30 Hz), the others 5 ms."""

    def __init__(self, cfg, clock):
        super().__init__(cfg)
        self.clock = clock
        self.calls = 0

    def step(self, inp):
        self.calls += 1
        self.clock.t += 0.06 if self.calls % 5 == 0 else 0.005
        return super().step(inp)


def test_loop_runs_at_its_rate_and_counts_overruns(cfg, short_course):
    bench, devices = build_bench(short_course, cfg, 0)
    clock = SteppedClock()
    starts = []
    loop = ControlLoop(
        devices, SlowPipeline(cfg, clock), 30.0, clock, before_tick=lambda t: (starts.append(t), bench.advance(t - bench.t)), step_executor=InlineExecutor()
    )  # the step at once: a worker thread's step would be waited for on the wall clock
    stop = asyncio.Event()
    asyncio.run(_run_ticks(loop, stop, 50))
    assert loop.stats.ticks == 50
    assert loop.stats.overruns == 10  # every slow tick ends past the next deadline
    assert abs(loop.stats.max_lateness - (0.06 - 1 / 30)) < 1e-9
    gaps = np.diff(starts)
    assert np.allclose(gaps[gaps < 0.05], 1 / 30)  # on time otherwise, no drift and no bursts
    assert gaps.max() == pytest.approx(0.06)


async def _run_ticks(loop, stop, n):
    def count(out):
        return loop.stats.ticks < n

    loop.after_tick = count
    await loop.run(stop)


@pytest.mark.realtime
def test_sigterm_stops_the_base_and_parks_the_pan_after_100_ticks_on_an_idle_machine(cfg, short_course):
    bench, devices = build_bench(short_course, cfg, 0)
    moving = []

    def watch(out):
        moving.append(bench.world.robot_twist.v)
        return True

    async def main():
        asyncio.get_running_loop().call_later(4.0, os.kill, os.getpid(), signal.SIGTERM)
        return await run_service(devices, FollowPipeline(cfg), cfg, ScaledClock(1.0), lambda t: bench.advance(t - bench.t), watch)

    control = asyncio.run(main())
    assert max(moving) > 0.2  # it was following when the signal came
    assert control.stats.ticks >= 100
    bench.advance(1.0)  # let the world play out the last commands
    assert abs(bench.world.robot_twist.v) < 1e-9 and abs(bench.world.robot_twist.omega) < 1e-9
    assert abs(bench.world.pan_angle) < 1e-6


@pytest.mark.realtime
def test_pfd_sim_stopped_by_sigterm_reports_what_ran_and_exits_143():
    """Stopped before the course was done, the run says so and exits 128 + SIGTERM (it once exited 0,
    its figures printed as if it had finished)."""
    proc = subprocess.Popen([sys.executable, "-m", "pfd.cli", "--log-json", "sim", "--course", "slalom"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(5.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert '"event": "daemon stopped"' in err and '"event": "person acquired"' in err
    assert "completion" in out and "stopped by SIGTERM before the course was done" in out


class FailingPipeline(FollowPipeline):
    """Raises on ticks 10 to 19, as a bug or an unforeseen input would."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.calls = 0

    def step(self, inp):
        self.calls += 1
        if 10 <= self.calls < 20:
            raise ValueError("unforeseen input")
        return super().step(inp)


def test_a_failing_tick_stops_the_base_and_the_loop_goes_on(cfg, short_course):
    bench, devices = build_bench(short_course, cfg, 0)
    clock = SteppedClock()
    commands = []
    devices.base.command = lambda v, w: commands.append((v, w))
    loop = ControlLoop(
        devices, FailingPipeline(cfg), 30.0, clock, before_tick=lambda t: (setattr(clock, "t", clock.t + 0.001), bench.advance(t - bench.t)),
        step_executor=InlineExecutor(),
    )
    asyncio.run(_run_ticks(loop, asyncio.Event(), 40))
    assert loop.stats.failures == 10
    assert loop.stats.ticks == 40
    assert commands[9:19] == [(0.0, 0.0)] * 10  # each failed tick zeroed the base


class SlowEveryTenth(FollowPipeline):
    """A step that takes 150 ms every tenth tick, as a hard frame for the detector or a re-plan might."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.calls = 0

    def step(self, inp):
        self.calls += 1
        if self.calls % 10 == 0:
            time.sleep(0.15)  # releases the GIL, as numpy's heavy work does
        return super().step(inp)


@pytest.mark.realtime
def test_a_slow_step_does_not_hold_up_the_event_loop(cfg, short_course):
    """The base's keep-alive shares the daemon's event loop: a 150 ms step must not delay it, and the
    loop keeps its ticks, sending the last step's commands again while the slow one runs."""
    bench, devices = build_bench(short_course, cfg, 0)
    pipeline = SlowEveryTenth(cfg)
    lateness = []

    async def keepalive_like(stop):
        period = 0.05
        deadline = time.monotonic()
        while not stop.is_set():
            deadline += period
            await asyncio.sleep(max(0.0, deadline - time.monotonic()))
            lateness.append(time.monotonic() - deadline)

    async def main():
        stop = asyncio.Event()
        loop = ControlLoop(devices, pipeline, cfg.loop.rate_hz, ScaledClock(1.0), lambda t: bench.advance(t - bench.t))
        task = asyncio.create_task(keepalive_like(stop))
        await _run_ticks(loop, stop, 90)
        stop.set()
        await task
        return loop

    loop = asyncio.run(main())
    assert pipeline.calls >= 9  # the slow steps happened
    assert loop.stats.held_ticks >= 8  # ticks during them sent the previous commands
    assert max(lateness) < 0.075, max(lateness)  # a blocked loop would be 150 ms late


def test_slow_steps_are_logged_once_per_episode_with_their_count():
    """A step slow every tenth tick is one warning while it recurs, and one line with the count when it stops."""
    from structlog.testing import capture_logs

    from pfd.daemon.loop import EPISODE_QUIET_S, Episodes

    episodes = Episodes("slow", "on time")
    with capture_logs() as logs:
        for k in range(60):  # 2 s at 30 Hz: a held tick every tenth
            t = k / 30
            if k % 10 == 9:
                episodes.event(t)
            else:
                episodes.quiet(t)
        for k in range(60, 60 + int(EPISODE_QUIET_S * 30) + 2):
            episodes.quiet(k / 30)
    assert [(e["event"], e.get("count")) for e in logs] == [("slow", None), ("on time", 6)]
