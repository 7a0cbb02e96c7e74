"""The all-emulated bench: the daemon with every real driver (Biclops and S300 over pseudo-terminals, robuLAB10
over UDP, Kinect through the libfreenect2 binding's emulator) against emulators tied to one world in its own
process. It must follow as well as with the in-process twins, with clean links. Runs in real time.
"""

import asyncio

import pytest

from pfd.config import with_overrides
from pfd.daemon.service import run_service
from pfd.evaluation.emulated import FAST_HOMING, EmulatedBench
from pfd.evaluation.trials import run_trial
from pfd.pipeline import FollowPipeline
from pfd.sim_drivers.course import load_course


def _run_emulated(course, cfg, seed, tmp_path):
    cfg = with_overrides(cfg, biclops={**FAST_HOMING, "home_file": str(tmp_path / "biclops.home")})

    async def main():
        bench = EmulatedBench(course, cfg, seed)
        try:
            await bench.start()
            pipeline = FollowPipeline(bench.cfg)
            control = await run_service(bench.devices, pipeline, bench.cfg, bench.clock, after_tick=bench.running, handle_signals=False)
            health = {name: device.health() for name, device in zip(("pan", "laser", "camera", "base"), bench.devices.all())}
        finally:
            await bench.stop()
        return bench.result(pipeline.tracker.loss_events, pipeline.stall_events), control.stats, health, bench.cpu_fraction

    return asyncio.run(main())


def _check_against_twins(course, cfg, seed, tmp_path):
    twins = run_trial(course, cfg, seed)
    result, stats, health, cpu = _run_emulated(course, cfg, seed, tmp_path)
    assert result is not None, "the world did not finish the course"
    assert result.collisions == 0 and result.loss_of_track_events == 0
    assert result.completion_ratio == pytest.approx(twins.completion_ratio, abs=0.01)
    assert result.path_error_mean_m < max(2 * twins.path_error_mean_m, 0.05)
    assert result.path_error_max_m < max(2 * twins.path_error_max_m, 0.15)
    assert stats.failures == 0 and stats.max_lateness < 1 / cfg.loop.rate_hz  # late ticks tolerated, missed ones not
    assert health["pan"]["retries"] == 0 and health["pan"]["timeouts"] == 0 and not health["pan"]["errors"]
    laser = health["laser"]
    assert laser.crc_failures == 0 and laser.dropped_scans == 0 and laser.telegrams > 20 * result.sim_time_s
    base = health["base"]
    assert base["link_losses"] == 0 and base["bad_datagrams"] == 0 and base["timeouts"] == 0
    camera = health["camera"]
    assert camera.dropped_frames == 0 and camera.frames > 25 * result.sim_time_s
    assert cpu is not None and 0 < cpu < 1.5
    return result, twins, stats, cpu


@pytest.mark.realtime
def test_short_course_with_every_real_driver_on_time_on_an_idle_machine(cfg, tmp_path):
    _check_against_twins(load_course("short"), cfg, 0, tmp_path)


@pytest.mark.slow
def test_slalom_with_every_real_driver(cfg, tmp_path):
    result, twins, stats, cpu = _check_against_twins(load_course("slalom"), cfg, 0, tmp_path)
    print(f"\nemulated: {result}\ntwins: {twins}\nloop: {stats.ticks} ticks, {stats.overruns} overruns; daemon CPU {cpu:.1%}")
