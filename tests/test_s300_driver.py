"""The S300 driver against the byte-accurate emulator: through an in-process port on a virtual clock
(tests/s300_rig.py), and over a real pseudo-terminal in the ``realtime`` test and where a read times out."""

from __future__ import annotations

import asyncio
import itertools
import math
import time

import numpy as np
import pytest
from s300_rig import S300Rig

from pfd.config import PfdConfig, S300Config
from pfd.drivers.interfaces import LaserScan
from pfd.drivers.sick_s300 import S300Laser, S300LaserScanner, scan_clock
from pfd.errors import DeviceConnectionError, DeviceTimeoutError
from pfd.sim_drivers.pty_link import PtyLink
from pfd.sim_drivers.s300_emulator import (
    InProcessS300Emulator,
    PtyS300Emulator,
    person_scene,
    room_scene,
)
from pfd.sim_drivers.virtual_clock import VirtualClock

ROOM = room_scene(4.0, 6.0, x=0.5, y=0.5)
"""Off-centre in a 4 x 6 m room: the wall is 2.5 m ahead, 1.5 m to the left, 2.5 m to the right."""


def expected_ranges(words: np.ndarray, range_max: float = 29.5) -> np.ndarray:
    r = (np.asarray(words) & 0x1FFF) / 100.0
    return np.where(r > range_max, np.inf, r)


@pytest.mark.realtime
def test_over_a_real_pty_25_scans_per_second_in_order_and_the_driver_never_writes() -> None:
    with PtyS300Emulator(ROOM, seed=1) as emu, S300Laser(S300Config(), port=emu.port) as laser:
        scans = []
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            scans.append(laser.read(0.5))
        health = laser.health()
        numbers = [s.scan_number for s in scans]
        assert 46 <= len(scans) <= 54
        assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))
        assert 24.0 <= health.telegrams_per_s <= 26.0
        assert (health.dropped_scans, health.crc_failures, health.skipped_by_reader) == (0, 0, 0)
        assert emu.host_bytes_written == 0


def test_25_scans_per_second_in_order_and_the_driver_never_writes() -> None:
    with S300Rig(ROOM, seed=1) as rig:
        rig.run(2.0)
        scans = rig.arrived()
        health = rig.laser.health()
        numbers = [s.scan_number for s in scans]
        assert len(scans) == 49  # scan k is in at 40 ms * (k + 1) + its 22 ms on the line: 0..48 by 2 s
        assert numbers == list(range(49))
        assert np.all(np.diff([s.telegram_number for s in scans]) == 1)
        assert health.telegrams_per_s == pytest.approx(25.0)
        assert np.allclose(np.diff([s.received for s in scans]), 0.04)
        assert (health.dropped_scans, health.crc_failures, health.skipped_by_reader) == (0, 0, 0)
        assert health.connected and health.variant == "1.03-fields" and health.last_status == "ok"
        assert not health.stale and health.stale_reads == 0
        assert rig.emu.host_bytes_written == 0


def test_ten_seconds_without_a_drop() -> None:
    with S300Rig(ROOM, seed=2, chunking="random") as rig:
        rig.run(10.0)
        scans = rig.arrived()
        numbers = [s.scan_number for s in scans]
        assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))
        assert len(scans) >= 245 and rig.laser.health().dropped_scans == 0
        assert rig.emu.host_bytes_written == 0


def test_angles_and_ranges_match_the_room() -> None:
    with S300Rig(ROOM) as rig:
        scan = rig.read()
    assert scan.angles.shape == scan.ranges_m.shape == (541,)
    assert scan.angles[0] == pytest.approx(math.radians(-135)) and scan.angles[540] == pytest.approx(math.radians(135))
    assert scan.angles[270] == pytest.approx(0.0, abs=1e-12)
    assert scan.angle_increment == pytest.approx(math.radians(0.5)) and scan.scan_time == 0.04
    assert scan.time_increment == pytest.approx(0.025 / 540)
    np.testing.assert_array_equal(scan.ranges_m, expected_ranges(ROOM(0, 0.0)))
    assert scan.ranges_m[270] == pytest.approx(2.5)  # ahead
    assert scan.ranges_m[450] == pytest.approx(1.5)  # +90 deg: left
    assert scan.ranges_m[90] == pytest.approx(2.5)  # -90 deg: right
    assert not scan.intensities.any() and not scan.protective.any() and not scan.warning.any()
    assert not scan.lockout and not scan.standby and scan.field_id == 0x1111


def test_a_person_ahead_left_and_an_inverted_mount() -> None:
    scene = person_scene(lambda t: (1.5, 0.5), room=(4.0, 6.0))
    words = scene(0, 0.0)
    bearing_index = 270 + round(math.degrees(math.atan2(0.5, 1.5)) / 0.5)
    with S300Rig(scene) as rig:
        upright = rig.read()
        rig.reopen(S300Config(inverted=True))
        inverted = rig.read()
    np.testing.assert_array_equal(upright.ranges_m, expected_ranges(words))
    person = np.flatnonzero(upright.ranges_m < 1.9)
    assert abs(person.mean() - bearing_index) <= 1 and len(person) > 10
    assert float(upright.ranges_m.min()) == pytest.approx(math.hypot(1.5, 0.5) - 0.2, abs=0.02)
    # upside down, the same beams come in reverse order over the same angles: the person is on the right
    np.testing.assert_array_equal(inverted.ranges_m, upright.ranges_m[::-1])
    np.testing.assert_array_equal(inverted.angles, upright.angles)
    assert abs(np.flatnonzero(inverted.ranges_m < 1.9).mean() - (540 - bearing_index)) <= 1
    assert inverted.time_increment == -upright.time_increment


def test_reflector_protective_and_far_beams() -> None:
    words = np.full(541, 1000, dtype=np.uint16)
    words[10] |= 0x2000
    words[20] |= 0x4000
    words[30] = 2996  # 29.96 m: beyond range_max 29.5
    with S300Rig(lambda n, t: words) as rig:
        scan = rig.read()
    assert np.flatnonzero(scan.intensities).tolist() == [10] and scan.intensities.dtype == np.float32
    assert np.flatnonzero(scan.protective).tolist() == [20]
    assert math.isinf(scan.ranges_m[30]) and scan.ranges_m[10] == 10.0 and scan.ranges_m[20] == 10.0
    assert np.isfinite(np.delete(scan.ranges_m, 30)).all()


def test_stamps_follow_scan_numbers_not_usb_jitter() -> None:
    with S300Rig(ROOM, chunking="random", seed=3) as rig:
        rig.run(1.6)
        scans = rig.arrived()
    stamps = np.array([s.stamp for s in scans[5:]])
    received = np.array([s.received for s in scans[5:]])
    stamp_jitter, arrival_jitter = np.diff(stamps) - 0.04, np.diff(received) - 0.04
    assert np.all(np.diff(stamps) > 0)
    assert np.median(np.abs(stamp_jitter)) < 1e-6 and np.abs(stamp_jitter).max() < 0.001
    assert np.std(stamp_jitter) < np.std(arrival_jitter) / 3
    # a stamp is the scan start: before the arrival by at least the configured latency
    assert np.all(received - stamps >= 0.045 - 1e-9) and np.all(received - stamps < 0.1)


def test_read_latest_callbacks_and_iterator() -> None:
    with S300Rig(ROOM) as rig:
        laser = rig.laser
        seen: list[int] = []
        remove = laser.add_callback(lambda scan: seen.append(scan.scan_number))
        rig.run(0.15)
        assert seen == [0, 1, 2]  # called from the reader thread, in order
        remove()
        rig.run(0.2)
        assert seen == [0, 1, 2]
        first = [s.scan_number for s in itertools.islice(laser.scans(), 4)]
        assert first == [0, 1, 2, 3]
        newest = laser.read_latest(max_age=0.5)
        assert newest is not None and newest.scan_number == 7
        assert laser.read_latest(max_age=0.0) is None  # every scan is at least the latency old
    rig.clock.sleep(0.25)
    assert laser.read_latest(max_age=0.2) is None  # nothing new came
    assert list(laser.scans()) == []  # closed: the iterator ends


def test_a_silent_port_times_out_with_advice() -> None:
    with PtyLink("quiet") as link, S300Laser(S300Config(timeout_s=0.2), port=link.port) as laser:
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeoutError) as err:
            laser.read()
        assert 0.15 < time.monotonic() - t0 < 1.0
        message = str(err.value)
        assert link.port in message and "500000" in message and "continuous output at this baud" in message
        assert isinstance(err.value, TimeoutError)


def test_a_baud_mismatch_times_out_and_says_bytes_came() -> None:
    with S300Rig(baud=115200) as rig:
        with pytest.raises(DeviceTimeoutError, match="continuous output at this baud"):
            rig.read(0.5)
        assert rig.laser.health().bytes_received > 0 and rig.laser.health().telegrams == 0


def test_missing_or_busy_port() -> None:
    with pytest.raises(DeviceConnectionError, match="cannot open the S300 laser scanner on .*adapter plugged in"):
        S300Laser(S300Config(), port="/nonexistent/ttyUSB9").open()
    with S300Rig() as rig, pytest.raises(DeviceConnectionError, match="cannot open the S300 laser scanner on emu://"):
        rig.driver(S300Config()).open()  # opened exclusively


def test_read_before_open_says_so() -> None:
    with pytest.raises(DeviceConnectionError, match="closed"):
        S300Laser(S300Config(), port="/dev/null").read(0.1)


def test_laser_scanner_adapter_publishes_interface_scans() -> None:
    clock = VirtualClock()
    emu = InProcessS300Emulator(ROOM, clock=clock)

    async def run() -> tuple[LaserScan, LaserScan | None]:
        scanner = S300LaserScanner(PfdConfig(), port=emu.port, clock=clock, sleeper=clock)
        assert scanner.latest() is None
        await clock.pace(scanner.start())
        try:
            first = scanner.latest()
            assert first is not None and scanner.latest() is first  # the same scan is converted once
            emu.faults.standby = True
            clock.advance(0.2)
            blind = scanner.latest()
            health = scanner.health()
            assert health.last_status == "standby"
        finally:
            await clock.pace(scanner.stop(), last=True)
        return first, blind

    with emu:
        first, blind = asyncio.run(run())
    assert isinstance(first, LaserScan)
    np.testing.assert_array_equal(first.ranges, expected_ranges(ROOM(0, 0.0)))
    assert first.range_max == 29.5 and first.angles[270] == pytest.approx(0.0, abs=1e-12)
    assert blind is not None and blind.sequence > first.sequence and blind.t > first.t
    assert np.isinf(blind.ranges).all() and blind.fault == "standby"  # nothing is measured: the base stops
    assert first.fault == ""


def test_adapter_start_fails_fast_on_a_silent_port() -> None:
    with PtyLink("mute") as link:
        scanner = S300LaserScanner(PfdConfig(), port=link.port)
        with pytest.raises(DeviceTimeoutError):
            asyncio.run(scanner.start())
        assert not scanner.health().connected


# -- the scan clock, pure ------------------------------------------------------------------------------


def _arrivals(n: int, rng: np.random.Generator, drift: float = 80e-6, t0: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    starts = t0 + 0.04 * (1 + drift) * np.arange(n)
    delay = 0.045 + rng.exponential(0.003, n)
    burst = rng.random(n) < 0.05
    delay[burst] += rng.uniform(0.01, 0.06, burst.sum())  # an adapter holding data now and then
    return starts, starts + delay


def test_scan_clock_removes_jitter_and_tracks_drift() -> None:
    rng = np.random.default_rng(0)
    starts, arrivals = _arrivals(1500, rng)
    clock = scan_clock(latency_s=0.045)
    stamps = np.array([clock.stamp(k, a) for k, a in enumerate(arrivals)])
    err = stamps - starts
    assert np.all(np.diff(stamps) >= 0)
    assert np.abs(err[200:]).max() < 0.0015  # raw arrivals scatter by tens of ms
    assert np.abs((arrivals - 0.045 - starts)[200:]).max() > 0.02
    assert clock.unit == pytest.approx(0.04 * (1 + 80e-6), rel=2e-5)


def test_scan_clock_across_a_counter_wrap_and_a_restart() -> None:
    rng = np.random.default_rng(1)
    starts, arrivals = _arrivals(400, rng, drift=0.0)
    clock = scan_clock(latency_s=0.045)
    first = 2**32 - 100
    stamps = [clock.stamp((first + k) % 2**32, a) for k, a in enumerate(arrivals)]
    assert abs(stamps[-1] - starts[-1]) < 0.002  # continuous through the wrap
    later = arrivals[-1] + 5.0
    restarted = clock.stamp(3, later)  # the scanner restarted: numbers went back
    assert restarted == pytest.approx(later - 0.045)
