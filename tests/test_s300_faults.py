"""Every emulator fault against the S300 parser and driver: exactly the counters a perfect reader keeps, no valid
telegram lost. The sans-IO generator's ``stats`` say what a perfect parser must count."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
from s300_rig import S300Rig

from pfd.config import S300Config
from pfd.drivers.s300.telegram import S300Parser, S300Telegram
from pfd.drivers.sick_s300 import S300Laser, S300Scan
from pfd.errors import DeviceConnectionError, DeviceTimeoutError
from pfd.sim_drivers.s300_emulator import (
    PtyS300Emulator,
    S300Faults,
    S300StreamGenerator,
    person_scene,
    room_scene,
)

ROOM = room_scene(4.0, 6.0, x=0.5, y=-0.3)


def parse_stream(data: bytes, chunk: int = 64) -> tuple[list[S300Telegram], S300Parser]:
    parser = S300Parser()
    out = [t for i in range(0, len(data), chunk) for t in parser.feed(data[i : i + chunk])]
    return out, parser


def assert_counts_match(out: list[S300Telegram], parser: S300Parser, stats: dict[str, int]) -> None:
    """The parser's counters against the generator's; every valid telegram came out, in order."""
    c = parser.counters
    assert c.telegrams == len(out) == stats["telegrams"]
    assert c.crc_failures == stats["bit_flips"] + stats["truncated"]
    assert c.scans_missed == stats["missed_scans"]
    assert c.scans_repeated == stats["duplicated"]
    assert c.foreign_blocks == stats["foreign"]
    assert c.variant_changes == stats["variant_changes"]
    assert sum(t.is_lockout for t in out) == stats["lockout"] and sum(t.is_standby for t in out) == stats["standby"]
    assert parser.pending == 0


def stream_with(inject: Callable[[S300StreamGenerator], None], *, first_scan: int = 0) -> tuple[bytes, S300StreamGenerator]:
    """Clean scans, the fault, then clean scans again, so nothing is left half-received at the end."""
    gen = S300StreamGenerator(ROOM, first_scan=first_scan)
    data = gen.stream(0.2)
    inject(gen)
    data += gen.stream(0.8)
    return data, gen


FAULTS: dict[str, Callable[[S300StreamGenerator], None]] = {
    "bit_flips": lambda g: g.faults.flip_bits(5),
    "truncation": lambda g: g.faults.truncate(4),
    "garbage": lambda g: (g.faults.garbage(b"\x00\x00\x00\x00\x00\x00\x02\x23\xff\x07"), g.faults.garbage(300)),
    "false_sync": lambda g: g.faults.false_sync(3),
    "false_sync_shifted": lambda g: g.faults.false_sync(3, shifted=True),
    "foreign_block": lambda g: (g.faults.foreign_block(2), g.faults.foreign_block(1, block_id=0xCCCC)),
    "wrong_version": lambda g: (g.faults.wrong_version(1), g.faults.wrong_version(1, version=0x0201)),
    "drop": lambda g: g.faults.drop(3),
    "duplicate": lambda g: g.faults.duplicate(2),
    "counter_jump": lambda g: g.faults.jump_counter(1000),
    "counter_jump_back": lambda g: g.faults.jump_counter(-50),
    "lockout": lambda g: setattr(g.faults, "lockout", True),
    "standby": lambda g: setattr(g.faults, "standby", True),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_each_fault_gives_exactly_the_expected_counters(name: str) -> None:
    data, gen = stream_with(FAULTS[name])
    out, parser = parse_stream(data)
    assert_counts_match(out, parser, gen.stats)
    c = parser.counters
    if name == "garbage":
        assert c.bytes_discarded == gen.stats["garbage_bytes"] == 310 and c.resyncs == 1
    elif name == "wrong_version":
        assert gen.stats["wrong_version"] == 2 and c.bytes_discarded == 2 * 1108 and c.crc_failures == 0
    elif name in ("false_sync", "false_sync_shifted", "foreign_block", "duplicate", "drop", "counter_jump"):
        assert c.bytes_discarded == 0 and c.crc_failures == 0
    if name == "drop":
        assert c.scans_missed == 3
    if name == "counter_jump":
        assert c.scans_missed == 1000  # the next scan number is 1001 on
    if name == "false_sync" or name == "false_sync_shifted":
        assert gen.stats["false_syncs"] == 3


def test_every_fault_hits_the_counter_it_is_meant_to() -> None:
    """Guard against a vacuous comparison: each fault moved the generator's own count."""
    expect = {"bit_flips": "bit_flips", "truncation": "truncated", "foreign_block": "foreign", "drop": "dropped",
              "duplicate": "duplicated", "lockout": "lockout", "standby": "standby", "wrong_version": "wrong_version"}
    for name, key in expect.items():
        _, gen = stream_with(FAULTS[name])
        assert gen.stats[key] > 0, name


def test_scan_counter_wrap_is_no_gap() -> None:
    data, gen = stream_with(lambda g: None, first_scan=2**32 - 10)
    out, parser = parse_stream(data)
    numbers = [t.scan_number for t in out]
    assert numbers[0] == 2**32 - 10 and 0 in numbers and numbers[-1] == 14
    assert_counts_match(out, parser, gen.stats)
    assert parser.counters.scans_missed == 0


@pytest.mark.parametrize(
    "order", [("1.03-fields", "1.03-nofields", "1.02", "1.03-fields"), ("1.02", "1.03-nofields", "1.03-fields")]
)
def test_variant_changes_mid_stream(order: tuple[str, ...]) -> None:
    gen = S300StreamGenerator(ROOM, variant=order[0])
    data = gen.stream(0.2)
    for variant in order[1:]:
        gen.variant = variant
        data += gen.stream(0.2)
    out, parser = parse_stream(data)
    assert_counts_match(out, parser, gen.stats)
    assert parser.counters.variant_changes == len(order) - 1 and parser.counters.bytes_discarded == 0
    assert parser.variant == order[-1]


@pytest.mark.parametrize("seed", range(4))
def test_a_random_mixture_of_faults(seed: int) -> None:
    faults = S300Faults(
        garbage_probability=0.05,
        bit_flip_probability=0.05,
        truncate_probability=0.05,
        drop_probability=0.03,
        duplicate_probability=0.03,
        false_sync_probability=0.05,
    )
    gen = S300StreamGenerator(person_scene(lambda t: (1.0 + 0.3 * t, 0.2 * np.sin(t)), room=(5.0, 8.0)), faults=faults, seed=seed)
    data = gen.stream(12.0)
    for kind in ("garbage", "bit_flip", "truncate", "drop", "duplicate", "false_sync"):
        setattr(faults, f"{kind}_probability", 0.0)
    data += gen.stream(0.1)
    out, parser = parse_stream(data, chunk=61)
    assert_counts_match(out, parser, gen.stats)
    assert min(gen.stats[k] for k in ("bit_flips", "truncated", "dropped", "duplicated", "false_syncs")) > 0


# -- the driver, through an in-process port on a virtual clock -----------------------------------------------


def test_live_faults_are_counted_exactly_and_no_valid_scan_is_lost() -> None:
    with S300Rig(ROOM, seed=5) as rig:
        first = rig.read().scan_number
        f = rig.emu.faults
        f.flip_bits(2)
        f.truncate(2)
        f.garbage(200)
        f.foreign_block(2)
        f.duplicate(2)
        f.drop(2)
        f.false_sync(2)
        f.false_sync(2, shifted=True)
        f.wrong_version(1)
        f.jump_counter(100)
        scans = rig.read_until(lambda s: s.scan_number > first + 100 + 25)
        stats = dict(rig.emu.generator.stats)
        health = rig.laser.health()
        assert health.crc_failures == stats["bit_flips"] + stats["truncated"] == 4
        assert health.foreign_blocks == stats["foreign"] == 2
        assert health.repeated_scans == stats["duplicated"] == 2
        assert health.dropped_scans == stats["missed_scans"]
        assert health.telegrams == stats["telegrams"]
        numbers = [s.scan_number for s in scans]
        assert len(set(numbers)) == len(numbers)  # repeats are delivered once
        assert rig.emu.host_bytes_written == 0


def test_unplug_is_reported_and_the_driver_recovers() -> None:
    with S300Rig(ROOM) as rig:
        laser = rig.laser
        before = rig.read().scan_number
        rig.emu.unplug()
        rig.run(0.01)
        assert not laser.health().connected
        with pytest.raises(DeviceConnectionError, match="USB-RS422 adapter"):
            for _ in range(30):  # scans already queued come first
                rig.read(0.5)
        assert laser.health().losses == 1
        rig.run(0.3)  # the reader tries to reopen the port, backing off
        rig.emu.replug()
        after = rig.read_until(lambda s: s.scan_number > before + 5)
        health = laser.health()
        assert health.connected and health.reconnects == 1 and health.losses == 1
        assert after[-1].scan_number > before


def test_a_hangup_pause_is_survived() -> None:
    with S300Rig(ROOM) as rig:
        before = rig.read().scan_number
        rig.emu.faults.pause(0.3, hangup=True)
        rig.run(0.1)
        assert rig.laser.health().losses == 1
        rig.read_until(lambda s: s.scan_number > before + 12)
        assert rig.laser.health().reconnects == 1 and rig.laser.health().connected


def test_silence_times_out_then_scans_resume() -> None:
    with S300Rig(ROOM, S300Config(timeout_s=0.2)) as rig:
        first = rig.read()
        rig.emu.faults.pause(0.7)
        rig.run(0.1)
        assert rig.arrived() == []
        with pytest.raises(DeviceTimeoutError):
            rig.read(0.2)
        assert rig.laser.health().connected
        scan = rig.read(1.0)
        assert scan.scan_number > first.scan_number + 17 and rig.laser.health().losses == 0  # the newest one


def test_a_burst_is_flagged_stale_and_loses_nothing() -> None:
    with S300Rig(ROOM) as rig:
        first = rig.read().scan_number
        rig.emu.faults.burst(6)
        scans = rig.read_until(lambda s: s.scan_number >= first + 12)
        numbers = [s.scan_number for s in scans]
        assert numbers == list(range(first + 1, first + 1 + len(numbers)))
        health = rig.laser.health()
        assert health.stale_reads >= 1 and health.dropped_scans == 0


def test_lockout_is_reported() -> None:
    with S300Rig(ROOM) as rig:
        assert not rig.read().lockout
        rig.emu.faults.lockout = True
        scan = rig.read_until(lambda s: s.lockout)[-1]
        assert rig.laser.health().last_status == "lockout" and np.isfinite(scan.ranges_m).all()


def test_at_115200_the_newest_scan_is_sent_when_the_line_is_free() -> None:
    with S300Rig(ROOM, S300Config(baud=115200), baud=115200) as rig:
        scans = [rig.read() for _ in range(8)]
        steps = np.diff([s.scan_number for s in scans])
        assert np.all(np.diff([s.telegram_number for s in scans]) == 1)
        assert np.all(steps >= 2) and np.all(steps <= 3)  # 96 ms of line time per 40 ms scan
        assert rig.laser.health().dropped_scans == int(np.sum(steps - 1))


# -- the driver over a pseudo-terminal, in real time -------------------------------------------------------


def read_until(laser: S300Laser, done: Callable[[S300Scan], bool], timeout: float = 3.0) -> list[S300Scan]:
    out: list[S300Scan] = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            out.append(laser.read(0.3))
        except (DeviceTimeoutError, DeviceConnectionError):
            time.sleep(0.02)
            continue
        if done(out[-1]):
            return out
    raise AssertionError("the driver did not get there in time")


@pytest.mark.realtime
def test_a_late_emulator_thread_sends_every_scan_due_it_never_skips_one() -> None:
    """At 500 kBd the line carries every scan; an emulator woken late (a busy host) catches up instead."""
    with PtyS300Emulator(ROOM, seed=6) as emu, S300Laser(S300Config(), port=emu.port) as laser:
        sleep_until = emu._sleep_until
        calls = [0]

        def oversleeping(t: float) -> None:
            calls[0] += 1
            sleep_until(t + (0.09 if calls[0] % 7 == 0 else 0.0))  # now and then more than two scan periods late

        emu._sleep_until = oversleeping  # type: ignore[method-assign]
        first = laser.read(1.0).scan_number
        scans = read_until(laser, lambda s: s.scan_number >= first + 40)
        assert calls[0] > 40 and laser.health().dropped_scans == 0
        assert [s.scan_number for s in scans] == list(range(first + 1, scans[-1].scan_number + 1))
