"""The S300 emulator: the reference byte vectors, counters, fault hooks, scenes, and pacing over a real pty.

Telegrams are checked against the published bytes and against a small reference reader written here from the
telegram layout and the recommended resynchronisation (its CRC is the standard library's CRC-CCITT with init
0xFFFF), never against the driver.
"""

from __future__ import annotations

import binascii
import itertools
import math
import os
import re
import time
from collections.abc import Callable

import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from pfd.sim_drivers.inproc_link import InProcessLink
from pfd.sim_drivers.s300_emulator import (
    CRC_TABLE,
    STANDBY_WORD,
    VARIANTS,
    InProcessS300Emulator,
    PtyS300Emulator,
    S300Faults,
    S300StreamGenerator,
    constant_scene,
    crc16_ccitt_false,
    person_scene,
    replay_scene,
    room_scene,
    words_from_ranges,
)
from pfd.sim_drivers.virtual_clock import VirtualClock

VECTOR_WORDS = np.full(541, 1000, dtype=np.uint16)
TINY_WORDS = np.array([100, 0x20FA, 0x4004], dtype=np.uint16)


def bitwise_crc(data: bytes) -> int:
    """CRC-16/CCITT-FALSE by its definition, bit by bit."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def crc_ok(tel: bytes) -> bool:
    return binascii.crc_hqx(tel[4:-2], 0xFFFF) == int.from_bytes(tel[-2:], "little")


def field(tel: bytes, offset: int, size: int) -> int:
    """A little-endian field of a telegram."""
    return int.from_bytes(tel[offset : offset + size], "little")


def find_telegrams(data: bytes) -> list[bytes]:
    """Every telegram with a valid CRC, hunted for the recommended way: zeros, 0xFF at +8, a known version,
    each size rule of that version, and a step of one byte when nothing matches."""
    found, i = [], 0
    while (i := data.find(bytes(6), i)) >= 0 and i + 12 <= len(data):
        if data[i + 8] == 0xFF and data[i + 10 : i + 12] in (b"\x02\x01", b"\x03\x01"):
            s = int.from_bytes(data[i + 6 : i + 8], "big")
            for length in [2 * s + 4] if data[i + 10] == 2 else [2 * s + 14, 2 * s + 8]:
                tel = data[i : i + length]
                if len(tel) == length >= 26 and crc_ok(tel):
                    found.append(tel)
                    i += length
                    break
            else:
                i += 1
        else:
            i += 1
    return found


def distance_telegrams(data: bytes) -> list[bytes]:
    return [t for t in find_telegrams(data) if t[20:22] == b"\xbb\xbb"]


def split(data: bytes, length: int = 1108) -> list[bytes]:
    assert len(data) % length == 0
    return [data[i : i + length] for i in range(0, len(data), length)]


# --- CRC and the reference vectors -------------------------------------------------------------------


def test_crc_check_value_and_table() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert CRC_TABLE[:4] == [0x0000, 0x1021, 0x2042, 0x3063] and CRC_TABLE[-1] == 0x1EF0
    assert crc16_ccitt_false(b"") == 0xFFFF


@given(st.binary(max_size=3000))
@settings(max_examples=60, deadline=None)
def test_crc_matches_the_bitwise_definition(data: bytes) -> None:
    assert crc16_ccitt_false(data) == bitwise_crc(data)


@pytest.mark.parametrize(
    ("variant", "size", "version", "crc"),
    [("1.02", "02 28", "02 01", "a1 63"), ("1.03-fields", "02 23", "03 01", "0e 18"), ("1.03-nofields", "02 26", "03 01", "70 d4")],
)
def test_full_scan_vectors(variant: str, size: str, version: str, crc: str) -> None:
    tel = S300StreamGenerator(variant=variant).telegram(0x12345678, 0x0042, VECTOR_WORDS)
    assert len(tel) == 1108
    assert (tel[6:8].hex(" "), tel[10:12].hex(" "), tel[1106:1108].hex(" ")) == (size, version, crc)


def test_v102_vector_in_full() -> None:
    header = bytes.fromhex("00 00 00 00 00 00 02 28 ff 07 02 01 00 00 78 56 34 12 42 00 bb bb 11 11")
    expected = header + bytes.fromhex("e8 03") * 541 + bytes.fromhex("a1 63")
    assert S300StreamGenerator(variant="1.02").telegram(0x12345678, 0x42, VECTOR_WORDS) == expected


def test_standby_vector() -> None:
    tel = S300StreamGenerator().telegram(0x12345678, 0x42, np.full(541, STANDBY_WORD))
    assert tel[24:-2] == bytes.fromhex("04 40") * 541 and tel[-2:] == bytes.fromhex("bf 4e")


@pytest.mark.parametrize(
    ("variant", "expected"),
    [
        ("1.03-fields", "00 00 00 00 00 00 00 09 ff 07 03 01 00 00 01 00 00 00 01 00 bb bb 11 11 64 00 fa 20 04 40 0f 3c"),
        ("1.02", "00 00 00 00 00 00 00 0e ff 07 02 01 00 00 01 00 00 00 01 00 bb bb 11 11 64 00 fa 20 04 40 ac 22"),
        ("1.03-nofields", "00 00 00 00 00 00 00 0c ff 07 03 01 00 00 01 00 00 00 01 00 bb bb 11 11 64 00 fa 20 04 40 09 dd"),
    ],
)
def test_tiny_vectors(variant: str, expected: str) -> None:
    tel = S300StreamGenerator(variant=variant).telegram(1, 1, TINY_WORDS)
    assert tel == bytes.fromhex(expected)


def test_crc_covers_from_offset_4() -> None:
    tel = S300StreamGenerator().telegram(1, 1, TINY_WORDS)
    assert field(tel, 30, 2) == 0x3C0F == crc16_ccitt_false(tel[4:30]) != crc16_ccitt_false(tel[:30]) == 0x2604


@given(
    variant=st.sampled_from(VARIANTS),
    words=st.lists(st.integers(0, 0xFFFF), max_size=600),
    scan=st.integers(0, 2**32 - 1),
    number=st.integers(0, 2**16 - 1),
    address=st.sampled_from([7, 8]),
    field_id=st.sampled_from([0x1111, 0x2222, 0x5555]),
    status=st.sampled_from([0, 1]),
)
@settings(max_examples=80, deadline=None)
def test_layout_of_any_telegram(variant: str, words: list[int], scan: int, number: int, address: int, field_id: int, status: int) -> None:
    gen = S300StreamGenerator(variant=variant, address=address, field_id=field_id)
    tel = gen.telegram(scan, number, np.array(words, dtype=np.int64), status=status)
    n, s = len(words), int.from_bytes(tel[6:8], "big")
    assert len(tel) == 2 * n + 26 == {"1.02": 2 * s + 4, "1.03-fields": 2 * s + 14, "1.03-nofields": 2 * s + 8}[variant]
    assert tel[:6] == bytes(6) and tel[8] == 0xFF and tel[9] == address
    assert field(tel, 10, 2) == (0x0102 if variant == "1.02" else 0x0103)
    assert (field(tel, 12, 2), field(tel, 14, 4), field(tel, 18, 2)) == (status, scan, number)
    assert tel[20:22] == b"\xbb\xbb" and field(tel, 22, 2) == field_id
    assert np.frombuffer(tel[24:-2], dtype="<u2").tolist() == words
    assert field(tel, len(tel) - 2, 2) == bitwise_crc(tel[4:-2])


def test_words_out_of_range_are_refused() -> None:
    gen = S300StreamGenerator()
    with pytest.raises(ValueError, match="0..0xFFFF"):
        gen.telegram(0, 0, np.array([1, 70000]))
    with pytest.raises(ValueError, match="variant"):
        gen.variant = "1.04"


# --- counters ----------------------------------------------------------------------------------------


def test_stream_counters_wrap() -> None:
    gen = S300StreamGenerator(first_scan=2**32 - 3, first_telegram=2**16 - 2)
    tels = split(gen.stream(0.24))
    assert [field(t, 14, 4) for t in tels] == [2**32 - 3, 2**32 - 2, 2**32 - 1, 0, 1, 2]
    assert [field(t, 18, 2) for t in tels] == [2**16 - 2, 2**16 - 1, 0, 1, 2, 3]
    assert all(crc_ok(t) for t in tels)
    assert gen.stats["scans"] == gen.stats["telegrams"] == 6 and gen.stats["missed_scans"] == 0
    assert field(split(gen.stream(0.04))[0], 14, 4) == 3  # a second stream continues the first


def test_scan_number_follows_time_and_telegram_number_counts_telegrams() -> None:
    gen = S300StreamGenerator(first_scan=100)
    times = [1000.0, 1000.039, 1000.04, 1000.2, 1000.21, 1000.33]
    tels = [gen.next_scan(t) for t in times]
    assert [field(t, 14, 4) for t in tels] == [100, 100, 101, 105, 105, 108]
    assert [field(t, 18, 2) for t in tels] == [0, 1, 2, 3, 4, 5]
    assert gen.stats["missed_scans"] == 3 + 2
    with pytest.raises(ValueError, match="backwards"):
        gen.next_scan(1000.0)


def test_jump_counter_wraps_and_is_a_gap() -> None:
    gen = S300StreamGenerator(first_scan=10)
    gen.stream(0.04)
    gen.faults.jump_counter(2**32 - 20)
    jumped = split(gen.stream(0.08))
    assert [field(t, 14, 4) for t in jumped] == [2**32 - 9, 2**32 - 8]
    assert gen.stats["counter_jumps"] == 1
    gen.faults.jump_counter(50)
    gen.stream(0.04)
    assert gen.stats["missed_scans"] == 50


# --- fault hooks -------------------------------------------------------------------------------------


def scan_of(gen: S300StreamGenerator, tel: bytes) -> bytes:
    """The clean telegram the generator would have sent with this one's counters."""
    return gen.telegram(field(tel, 14, 4), field(tel, 18, 2), VECTOR_WORDS)


def test_flip_bits_flips_exactly_one_bit_after_the_header() -> None:
    gen = S300StreamGenerator(constant_scene(1000))
    gen.faults.flip_bits(3)
    for _ in range(3):
        bad = gen.next_scan(0.0 + gen.stats["scans"] * 0.04)
        clean = scan_of(gen, bad)
        diff = np.unpackbits(np.frombuffer(bad, np.uint8) ^ np.frombuffer(clean, np.uint8))
        assert diff.sum() == 1 and np.flatnonzero(diff)[0] >= 12 * 8
        assert not crc_ok(bad)
    assert crc_ok(gen.next_scan(0.2))
    assert (gen.stats["bit_flips"], gen.stats["telegrams"], gen.stats["missed_scans"]) == (3, 1, 0)


def test_truncate_gives_a_proper_prefix_and_the_next_follows() -> None:
    gen = S300StreamGenerator()
    gen.faults.truncate()
    cut = gen.next_scan(0.0)
    whole = gen.next_scan(0.04)
    clean = gen.telegram(0, 0, VECTOR_WORDS)
    assert 12 <= len(cut) < len(clean) and clean.startswith(cut)
    assert len(whole) == 1108 and crc_ok(whole) and field(whole, 18, 2) == 1
    assert distance_telegrams(cut + whole) == [whole]
    assert (gen.stats["truncated"], gen.stats["telegrams"]) == (1, 1)


def test_drop_and_duplicate() -> None:
    gen = S300StreamGenerator()
    gen.faults.drop(2)
    gen.faults.duplicate()
    assert gen.next_scan(0.0) == gen.next_scan(0.04) == b""
    twice = gen.next_scan(0.08)
    assert twice[:1108] == twice[1108:] and (field(twice, 14, 4), field(twice, 18, 2)) == (2, 2)
    assert crc_ok(twice[:1108])
    stats = gen.stats
    assert (stats["dropped"], stats["duplicated"], stats["telegrams"], stats["scans"]) == (2, 1, 2, 3)


def test_garbage_goes_before_the_next_telegram() -> None:
    gen = S300StreamGenerator()
    gen.faults.garbage(b"\x00\xff\x03\x01")
    gen.faults.garbage(10)
    out = gen.next_scan(0.0)
    assert len(out) == 4 + 10 + 1108 and out.startswith(b"\x00\xff\x03\x01")
    assert out[14:] == gen.telegram(0, 0, VECTOR_WORDS)
    assert gen.stats["garbage_bytes"] == 14 and distance_telegrams(out) == [out[14:]]


@pytest.mark.parametrize("shifted", [False, True])
def test_false_sync_plants_a_header_that_passes_the_header_tests(shifted: bool) -> None:
    gen = S300StreamGenerator(variant="1.03-fields")
    gen.faults.false_sync(2, shifted=shifted)
    for k in range(2):
        tel = gen.next_scan(0.04 * k)
        assert len(tel) == 1108 and crc_ok(tel)
        fakes = [m.start() + 24 for m in re.finditer(rb"(?=\x00{6}..\xff.[\x02\x03]\x01)", tel[24:-2], re.DOTALL)]
        assert len(fakes) == 1 and fakes[0] % 2 == int(shifted)
        assert int.from_bytes(tel[fakes[0] + 6 : fakes[0] + 8], "big") == 547  # a plausible size too
    assert gen.stats["false_syncs"] == gen.stats["telegrams"] == 2


def test_foreign_blocks_come_with_the_scans() -> None:
    gen = S300StreamGenerator()
    gen.faults.foreign_block(2, block_id=0xCCCC)
    out = gen.stream(0.12)
    tels = find_telegrams(out)
    assert [t[20:22].hex() for t in tels] == ["cccc", "bbbb", "cccc", "bbbb", "bbbb"]
    assert [field(t, 18, 2) for t in tels] == [0, 1, 2, 3, 4]
    assert (gen.stats["foreign"], gen.stats["telegrams"], gen.stats["missed_scans"]) == (2, 3, 0)


def test_wrong_version_lockout_standby() -> None:
    faults = S300Faults(lockout=True)
    gen = S300StreamGenerator(faults=faults)
    faults.wrong_version(1, 0x0104)
    odd = gen.next_scan(0.0)
    assert odd[10:12] == b"\x04\x01" and crc_ok(odd) and find_telegrams(odd) == []
    locked = gen.next_scan(0.04)
    assert locked[12:14] == b"\x01\x00"
    faults.standby, faults.lockout = True, False
    standby = gen.next_scan(0.08)
    assert standby[12:14] == b"\x00\x00" and standby[24:-2] == b"\x04\x40" * 541 and crc_ok(standby)
    stats = gen.stats
    assert (stats["wrong_version"], stats["lockout"], stats["standby"], stats["telegrams"]) == (1, 1, 1, 2)


def test_variant_change_mid_stream() -> None:
    gen = S300StreamGenerator(variant="1.02")
    first = gen.stream(0.08)
    gen.variant = "1.03-nofields"
    second = gen.stream(0.08)
    assert [t[6:8].hex() for t in distance_telegrams(first + second)] == ["0228", "0228", "0226", "0226"]
    assert gen.stats["variant_changes"] == 1


def test_random_faults_are_seeded_and_counted_as_a_reader_sees_them() -> None:
    def run(seed: int) -> tuple[bytes, dict[str, int]]:
        faults = S300Faults(
            garbage_probability=0.2,
            bit_flip_probability=0.1,
            truncate_probability=0.1,
            drop_probability=0.1,
            duplicate_probability=0.1,
            false_sync_probability=0.1,
        )
        gen = S300StreamGenerator(room_scene(4.0, 6.0), faults=faults, seed=seed)
        gen.faults.foreign_block(5)
        return gen.stream(20.0), gen.stats

    data, stats = run(3)
    assert data == run(3)[0] and data != run(4)[0]
    tels = distance_telegrams(data)
    scans = [field(t, 14, 4) for t in tels]
    assert len(tels) == stats["telegrams"] and stats["scans"] == 500
    assert len(find_telegrams(data)) - len(tels) == stats["foreign"] == 5
    assert sum(max(b - a - 1, 0) for a, b in itertools.pairwise(scans)) == stats["missed_scans"]
    unseen_ends = scans[0] + (stats["scans"] - 1 - scans[-1])  # lost before the first or after the last valid one
    assert stats["missed_scans"] + unseen_ends == stats["dropped"] + stats["bit_flips"] + stats["truncated"]
    assert min(stats[k] for k in ("bit_flips", "truncated", "dropped", "duplicated", "false_syncs")) > 20
    assert stats["bytes"] == len(data)


# --- scenes ------------------------------------------------------------------------------------------


def test_words_from_ranges() -> None:
    ranges = np.array([0.0, 1.234, 29.96, 29.97, 40.0, np.inf, np.nan, 2.5])
    reflector = np.array([0, 0, 0, 0, 0, 0, 0, 1], dtype=bool)
    words = words_from_ranges(ranges, reflector)
    assert words.dtype == np.uint16
    assert words.tolist() == [0, 123, 2996, 2996, 2996, 2996, 2996, 250 | 0x2000]
    assert words_from_ranges(np.array([5.0, np.inf]), cap_cm=1000).tolist() == [500, 1000]
    with pytest.raises(ValueError):
        words_from_ranges(np.array([-0.1]))
    with pytest.raises(ValueError):
        words_from_ranges(np.array([1.0]), cap_cm=9000)


@given(st.lists(st.tuples(st.floats(0.0, 29.94), st.booleans()), min_size=1, max_size=50))
def test_words_from_ranges_round_trips_to_the_cm(beams: list[tuple[float, bool]]) -> None:
    ranges, flags = np.array([b[0] for b in beams]), np.array([b[1] for b in beams])
    words = words_from_ranges(ranges, flags)
    assert np.all(np.abs((words & 0x1FFF) / 100.0 - ranges) <= 0.005 + 1e-9)
    assert np.array_equal((words & 0x2000) != 0, flags) and not np.any(words & 0xC000)


def test_constant_and_replay_scenes() -> None:
    assert constant_scene(1234, n=10)(5, 0.0).tolist() == [1234] * 10
    frames = [np.full(541, k, dtype=np.uint16) for k in (10, 20, 30)]
    replay = replay_scene(frames)
    assert [int(replay(0, 0.04 * k)[0]) for k in range(5)] == [10, 20, 30, 10, 20]
    gen = S300StreamGenerator(replay, first_scan=7)
    assert [field(t, 24, 2) for t in split(gen.stream(0.16))] == [10, 20, 30, 10]


def angle_index(deg: float) -> int:
    return round((deg + 135.0) / 0.5)


def test_room_distances_ahead_and_sideways() -> None:
    words = room_scene(4.0, 6.0)(0, 0.0)
    assert len(words) == 541 and angle_index(0) == 270
    assert abs(int(words[270]) - 300) <= 1 and abs(int(words[angle_index(90)]) - 200) <= 1
    assert abs(int(words[angle_index(-90)]) - 200) <= 1
    off = room_scene(4.0, 6.0, x=1.0, y=0.5)(0, 0.0)
    assert [int(off[angle_index(a)]) for a in (0, 90, -90)] == [200, 150, 250]
    corner = math.degrees(math.atan2(1.5, 2.0))  # toward the front-left corner from (1, 0.5)
    assert abs(int(off[angle_index(round(corner * 2) / 2)]) - 250) <= 3


def test_person_in_front_shows_up_near_beam_270() -> None:
    scene = person_scene(lambda t: (2.0, 0.5 * t), radius_m=0.2, room=(4.0, 8.0))
    empty = room_scene(4.0, 8.0)(0, 0.0)
    words = scene(0, 0.0)
    on_person = np.flatnonzero(words < empty)
    assert int(words[270]) == 180 and on_person.mean() == 270 and len(on_person) == 2 * 11 + 1  # asin(0.2 / 2) = 5.7 deg
    assert abs(int(words[angle_index(90)]) - 200) <= 1 and int(words[angle_index(-30)]) == 400  # the room around
    later = scene(50, 2.0)  # at (2, 1): to the left
    assert abs(np.flatnonzero(later < empty).mean() - angle_index(math.degrees(math.atan2(1.0, 2.0)))) <= 1
    assert int(later[270]) == 400  # the wall ahead is no longer hidden
    alone = person_scene(lambda t: (1.0, 0.0))(0, 0.0)
    assert int(alone[270]) == 80 and int(alone[0]) == 2996


# --- the line, through an in-process port on a virtual clock ------------------------------------------------


def read_for(ser: serial.SerialBase, seconds: float, clock: Callable[[], float] = time.monotonic) -> bytes:
    data = bytearray()
    deadline = clock() + seconds
    while clock() < deadline:
        data += ser.read(4096)
    return bytes(data)


@pytest.fixture
def clock() -> VirtualClock:
    return VirtualClock()


def open_inproc(emu: InProcessS300Emulator, baud: int = 500000) -> serial.SerialBase:
    ser = serial.serial_for_url(emu.port, baudrate=baud, timeout=0.02)
    emu.clock.sleep(0.05)
    ser.reset_input_buffer()  # what the scanner sent before the host listened
    return ser


def test_25_telegrams_per_second_at_500k(clock: VirtualClock) -> None:
    with InProcessS300Emulator(room_scene(4.0, 6.0), clock=clock, seed=1) as emu:
        with open_inproc(emu) as ser:
            data = read_for(ser, 1.0, clock)
        tels = distance_telegrams(data)
        assert len(tels) == 24  # scan k is sent by 40 ms * (k + 1) + 22 ms: 1-24 within (0.05, 1.05] s (0 was flushed half-sent)
        numbers = [field(t, 18, 2) for t in tels]
        scans = [field(t, 14, 4) for t in tels]
        assert numbers == scans == list(range(1, 25))
        assert emu.host_bytes_written == 0


@pytest.mark.parametrize(("chunking", "largest"), [("usb64", 64), ("whole", 1108), ("random", 256)])
def test_chunking(monkeypatch: pytest.MonkeyPatch, clock: VirtualClock, chunking: str, largest: int) -> None:
    pieces: list[tuple[float, int]] = []
    real_write = InProcessLink.write

    def spy(link: InProcessLink, data: bytes) -> int:
        pieces.append((clock(), len(data)))
        return real_write(link, data)

    monkeypatch.setattr(InProcessLink, "write", spy)
    with InProcessS300Emulator(chunking=chunking, clock=clock) as emu, open_inproc(emu) as ser:
        pieces.clear()
        data = read_for(ser, 0.25, clock)
    sizes = [n for _, n in pieces]
    assert len(distance_telegrams(data)) >= 5
    assert max(sizes) <= largest and (chunking != "whole" or set(sizes) == {1108})
    if chunking == "usb64":
        assert sizes.count(64) >= 5 * 17
        second = [t for t, _ in pieces if 0.08 < t < 0.11]  # scan 1 is ready at 80 ms: its 18 pieces
        ends = np.array([*range(64, 1108, 64), 1108])  # each piece once the line has carried it, 10 bits a byte
        assert np.allclose(second, 0.08 + ends * 10 / 500000)


def test_host_writes_are_counted(clock: VirtualClock) -> None:
    with InProcessS300Emulator(clock=clock) as emu, open_inproc(emu) as ser:
        ser.write(b"\x02hello")
        ser.flush()
        assert emu.host_bytes_written == 6


@pytest.mark.parametrize("mode", ["garbage", "silence"])
def test_baud_mismatch(clock: VirtualClock, mode: str) -> None:
    with InProcessS300Emulator(on_baud_mismatch=mode, clock=clock) as emu, open_inproc(emu, 115200) as ser:
        data = read_for(ser, 0.3, clock)
    assert distance_telegrams(data) == [] and emu.generator.stats["telegrams"] == 0
    if mode == "garbage":
        assert len(data) > 500
    else:
        assert data == b""


def test_lower_baud_sends_the_newest_scan_when_the_line_is_free(clock: VirtualClock) -> None:
    with InProcessS300Emulator(baud=115200, clock=clock) as emu, open_inproc(emu, 115200) as ser:
        data = read_for(ser, 0.8, clock)
    tels = distance_telegrams(data)
    assert len(tels) == 7  # one telegram per 96 ms of line time, the first flushed half-sent
    assert np.all(np.diff([field(t, 18, 2) for t in tels]) == 1)
    gaps = np.diff([field(t, 14, 4) for t in tels])
    assert set(gaps.tolist()) <= {2, 3} and 2.2 <= gaps.mean() <= 2.6  # 96.2 ms / 40 ms = 2.4


def test_unplug_and_replug(clock: VirtualClock) -> None:
    with InProcessS300Emulator(clock=clock) as emu:
        ser = open_inproc(emu)
        assert read_for(ser, 0.1, clock)
        emu.unplug()
        with pytest.raises(serial.SerialException):
            serial.serial_for_url(emu.port, baudrate=500000)  # the port is gone
        with pytest.raises(serial.SerialException):
            read_for(ser, 0.2, clock)
        ser.close()
        emu.replug()
        with open_inproc(emu) as again:
            assert len(distance_telegrams(read_for(again, 0.3, clock))) >= 6


def test_burst_sends_held_telegrams_at_once(clock: VirtualClock) -> None:
    with InProcessS300Emulator(clock=clock) as emu, open_inproc(emu) as ser:
        read_for(ser, 0.1, clock)
        emu.faults.burst(6)
        clock.sleep(0.35)  # six scans held, then written in one go
        backlog = read_for(ser, 0.02, clock)
        assert len(backlog) >= 6 * 1108  # far more than the line carries in 20 ms: the driver's stale warning
        assert len(distance_telegrams(backlog)) >= 6


def test_pause_silences_the_line_then_the_newest_scan_follows(clock: VirtualClock) -> None:
    with InProcessS300Emulator(clock=clock) as emu, open_inproc(emu) as ser:
        read_for(ser, 0.1, clock)
        emu.faults.pause(0.4)
        clock.sleep(0.1)
        read_for(ser, 0.02, clock)  # what the line carried before the pause began
        assert read_for(ser, 0.15, clock) == b""
        tels = distance_telegrams(read_for(ser, 0.4, clock))
    assert len(tels) >= 4 and emu.generator.stats["missed_scans"] >= 6


def test_pause_with_hangup_unplugs_and_replugs(clock: VirtualClock) -> None:
    with InProcessS300Emulator(clock=clock) as emu:
        emu.faults.pause(0.4, hangup=True)
        clock.sleep(0.1)
        with emu.lock:
            emu._link.sync()
            assert not emu._link.connected
        clock.sleep(0.4)
        with open_inproc(emu) as ser:
            assert len(distance_telegrams(read_for(ser, 0.3, clock))) >= 6


# --- over a pseudo-terminal, in real time ---------------------------------------------------------------


def open_host(port: str, baud: int = 500000) -> serial.Serial:
    ser = serial.Serial(port, baud, timeout=0.02)
    time.sleep(0.05)
    ser.reset_input_buffer()  # what the scanner sent before the host listened
    return ser


@pytest.mark.realtime
def test_pty_streams_25_telegrams_per_second_at_500k() -> None:
    with PtyS300Emulator(room_scene(4.0, 6.0), seed=1) as emu:
        with open_host(emu.port) as ser:
            data = read_for(ser, 1.0)
        tels = distance_telegrams(data)
        assert 22 <= len(tels) <= 27
        numbers = [field(t, 18, 2) for t in tels]
        scans = [field(t, 14, 4) for t in tels]
        assert np.all(np.diff(numbers) == 1) and np.all(np.diff(scans) == 1)
        assert emu.host_bytes_written == 0


@pytest.mark.realtime
def test_pty_unplug_and_replug_keep_the_port_path() -> None:
    with PtyS300Emulator() as emu:
        ser = open_host(emu.port)
        assert read_for(ser, 0.1)
        emu.unplug()
        assert not os.path.exists(emu.port)
        with pytest.raises(serial.SerialException):
            read_for(ser, 0.2)
        ser.close()
        emu.replug()
        assert os.path.exists(emu.port)
        with open_host(emu.port) as again:
            assert len(distance_telegrams(read_for(again, 0.3))) >= 5
