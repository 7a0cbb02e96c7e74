"""The asyncio daemon: fixed-rate loop, overrun accounting, and a safe stop on SIGTERM."""

import asyncio
import os
import signal
import subprocess
import sys
import time

from pfd.daemon.loop import ControlLoop, ScaledClock
from pfd.daemon.service import run_service
from pfd.evaluation.trials import build_bench
from pfd.pipeline import FollowPipeline


class SlowPipeline(FollowPipeline):
    """A pipeline whose every fifth tick takes 60 ms of host time (two periods at 30 Hz)."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.calls = 0

    def step(self, inp):
        self.calls += 1
        if self.calls % 5 == 0:
            time.sleep(0.06)
        return super().step(inp)


def test_loop_runs_at_its_rate_and_counts_overruns(cfg, short_course):
    bench, devices = build_bench(short_course, cfg, 0)
    loop = ControlLoop(devices, SlowPipeline(cfg), 30.0, ScaledClock(1.0), before_tick=lambda t: bench.advance(t - bench.t))
    stop = asyncio.Event()

    async def main():
        asyncio.get_running_loop().call_later(1.0, stop.set)
        await loop.run(stop)

    asyncio.run(main())
    assert 20 <= loop.stats.ticks <= 31
    assert loop.stats.overruns >= 3  # each slow tick makes the next one late
    assert loop.stats.max_lateness > 0.02


def test_sigterm_stops_the_base_and_parks_the_pan(cfg, short_course):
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


def test_pfd_sim_exits_0_on_sigterm_and_reports():
    proc = subprocess.Popen([sys.executable, "-m", "pfd.cli", "--log-json", "sim", "--course", "slalom"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(5.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert '"event": "daemon stopped"' in err and '"event": "person acquired"' in err
    assert "completion" in out
