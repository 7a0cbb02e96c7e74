"""Device clocks to host time (pure): a Kinect's 0.125 ms frame ticks through jittery delivery, drift and a wrap."""

from __future__ import annotations

import numpy as np
import pytest

from pfd.config import PfdConfig
from pfd.drivers.device_clock import DeviceClock
from pfd.drivers.kinect import FIT_TICKS, TIMESTAMP_MODULO, TIMESTAMP_UNIT_S, KinectCamera
from pfd.sim_drivers.fake_pylibfreenect2 import TICKS_30HZ, FakeFreenect2, installed

LATENCY = 0.02


def kinect_frames(n: int, rng: np.random.Generator, drift: float = 100e-6, first_tick: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exposures on the host clock, the device's ticks for them, and arrivals after a processing delay
    that is 20 ms at least and often more (a busy depth pipeline, USB), now and then much more."""
    exposures = 50.0 + np.arange(n) * TICKS_30HZ * TIMESTAMP_UNIT_S / (1 + drift)  # the device clock runs fast
    ticks = (first_tick + np.arange(n) * TICKS_30HZ) % TIMESTAMP_MODULO
    delay = LATENCY + rng.exponential(0.006, n)
    late = rng.random(n) < 0.05
    delay[late] += rng.uniform(0.02, 0.08, late.sum())
    return exposures, ticks, exposures + delay


def test_kinect_ticks_give_the_exposure_through_jitter_and_drift() -> None:
    exposures, ticks, arrivals = kinect_frames(1200, np.random.default_rng(0))
    clock = DeviceClock(LATENCY, TIMESTAMP_UNIT_S, TIMESTAMP_MODULO, FIT_TICKS)
    stamps = np.array([clock.stamp(int(k), a) for k, a in zip(ticks, arrivals)])
    assert np.all(np.diff(stamps) > 0) and np.all(stamps <= arrivals - LATENCY + 1e-12)
    assert np.abs((arrivals - LATENCY - exposures)[300:]).max() > 0.05  # what arrival stamps would carry
    assert np.abs((stamps - exposures)[300:]).max() < 0.002
    assert clock.unit == pytest.approx(TIMESTAMP_UNIT_S / (1 + 100e-6), rel=2e-5)  # the drift, recovered


def test_across_the_32_bit_wrap_and_a_reopened_device() -> None:
    exposures, ticks, arrivals = kinect_frames(600, np.random.default_rng(1), drift=0.0, first_tick=TIMESTAMP_MODULO - 50 * TICKS_30HZ)
    clock = DeviceClock(LATENCY, TIMESTAMP_UNIT_S, TIMESTAMP_MODULO, FIT_TICKS)
    stamps = [clock.stamp(int(k), a) for k, a in zip(ticks, arrivals)]
    assert abs(stamps[-1] - exposures[-1]) < 0.003  # continuous through the wrap
    later = arrivals[-1] + 5.0
    assert clock.stamp(266, later) == pytest.approx(later - LATENCY)  # ticks went back: a new device clock


def test_the_driver_stamps_frames_no_later_than_their_arrival_less_the_latency() -> None:
    cfg = PfdConfig()
    with installed(FakeFreenect2(step=True)), KinectCamera(cfg) as camera:
        frames = [camera.read(1.0) for _ in range(20)]
        health = camera.health()
    assert all(f.received is not None and f.t <= f.received - cfg.kinect.latency_s + 1e-9 for f in frames)
    assert all(b.t > a.t for a, b in zip(frames, frames[1:]))
    assert health.latency_ms is not None and health.latency_ms >= cfg.kinect.latency_s * 1000
    assert health.arrival_jitter_ms is not None and health.arrival_jitter_ms >= 0
