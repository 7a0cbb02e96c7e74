"""The daemon with the real Biclops and S300 drivers against their emulators (camera and base as twins).

It must follow as well as with the in-process twins: same completion, path error of the same size, no
collisions, and not one retry or CRC failure on the serial links. Runs in real time.
"""

import asyncio

import pytest

from pfd.config import with_overrides
from pfd.daemon.service import run_service
from pfd.evaluation.emulated import EmulatedBench
from pfd.evaluation.trials import TrialRecorder, run_trial
from pfd.pipeline import FollowPipeline
from pfd.sim_drivers.course import load_course

FAST_HOMING = {"pan_home_speed_deg": 180.0, "pan_home_accel_deg": 2000.0, "tilt_home_speed_deg": 120.0, "tilt_home_accel_deg": 2000.0}
"""Homing profiles quicker than the vendor's (same search), so the test spends its time following."""


def _run_emulated(course, cfg, seed, tmp_path):
    cfg = with_overrides(cfg, biclops={**FAST_HOMING, "home_file": str(tmp_path / "biclops.home")})

    async def main():
        bench = EmulatedBench(course, cfg, seed)
        pipeline = FollowPipeline(bench.cfg)
        try:
            await bench.start()
            recorder = TrialRecorder(course, bench.cfg, bench.sim.world, seed, lambda: pipeline.tracker.loss_events)
            control = await run_service(
                bench.devices, pipeline, bench.cfg, bench.clock, bench.before_tick, lambda out: recorder.record(out.v), handle_signals=False
            )
        finally:
            await bench.stop()
        return recorder.result(), control.stats, bench

    return asyncio.run(main())


def _check_against_twins(course, cfg, seed, tmp_path):
    twins = run_trial(course, cfg, seed)
    result, stats, bench = _run_emulated(course, cfg, seed, tmp_path)
    assert result.collisions == 0 and result.loss_of_track_events == 0
    assert result.completion_ratio == pytest.approx(twins.completion_ratio, abs=0.01)
    assert result.path_error_mean_m < max(2 * twins.path_error_mean_m, 0.05)
    assert result.path_error_max_m < max(2 * twins.path_error_max_m, 0.15)
    # The tick also steps and renders the world here; a late tick is tolerated, a missed one is not.
    assert stats.failures == 0 and stats.max_lateness < 1 / cfg.loop.rate_hz
    pan = bench.pan.health()
    assert pan["retries"] == 0 and pan["timeouts"] == 0 and not pan["errors"]
    laser = bench.laser.health()
    assert laser.crc_failures == 0 and laser.dropped_scans == 0 and laser.telegrams > 20 * result.sim_time_s
    assert bench.laser_emulator.host_bytes_written == 0  # the S300 driver only listens
    return result, twins


def test_short_course_with_the_real_serial_drivers(cfg, tmp_path):
    _check_against_twins(load_course("short"), cfg, 0, tmp_path)


@pytest.mark.slow
def test_slalom_with_the_real_serial_drivers(cfg, tmp_path):
    result, twins = _check_against_twins(load_course("slalom"), cfg, 0, tmp_path)
    print(f"\nemulated: {result}\ntwins: {twins}")
