"""The S300 telegram codec and resynchronising parser, against the spec's byte vectors and hostile streams."""

from __future__ import annotations

import random
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pfd.drivers.s300.telegram import S300Parser, S300Telegram, crc16_ccitt_false

# -- an independent encoder (the spec's bitwise CRC, a table built from it, struct for the layout) ------


def _crc_bitwise_byte(value: int) -> int:
    crc = value << 8
    for _ in range(8):
        crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


REF_TABLE = [_crc_bitwise_byte(b) for b in range(256)]


def ref_crc(data: bytes) -> int:
    crc = 0xFFFF
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ REF_TABLE[(crc >> 8) ^ byte]
    return crc


EXTRA = {"1.02": 4, "1.03-fields": 14, "1.03-nofields": 8}


def build(
    words: list[int] | np.ndarray,
    *,
    variant: str = "1.03-fields",
    scan: int = 1,
    number: int = 1,
    address: int = 7,
    status: int = 0,
    block: int = 0xBBBB,
    field: int = 0x1111,
    version: int | None = None,
    crc_from: int = 4,
) -> bytes:
    words = [int(w) for w in words]
    total = 26 + 2 * len(words)
    size = (total - EXTRA[variant]) // 2
    if version is None:
        version = 0x0102 if variant == "1.02" else 0x0103
    body = (
        bytes(6)
        + size.to_bytes(2, "big")
        + bytes([0xFF, address])
        + struct.pack("<HHIHHH", version, status, scan, number, block, field)
        + struct.pack(f"<{len(words)}H", *words)
    )
    return body + ref_crc(body[crc_from:]).to_bytes(2, "little")


def parse(*chunks: bytes, parser: S300Parser | None = None) -> tuple[list[S300Telegram], S300Parser]:
    p = parser or S300Parser()
    out: list[S300Telegram] = []
    for chunk in chunks:
        out += p.feed(chunk)
    return out, p


# -- the spec's vectors, written out -------------------------------------------------------------------

FULL_HEADERS = {
    "1.02": "00 00 00 00 00 00 02 28 ff 07 02 01 00 00 78 56 34 12 42 00 bb bb 11 11",
    "1.03-fields": "00 00 00 00 00 00 02 23 ff 07 03 01 00 00 78 56 34 12 42 00 bb bb 11 11",
    "1.03-nofields": "00 00 00 00 00 00 02 26 ff 07 03 01 00 00 78 56 34 12 42 00 bb bb 11 11",
}
FULL_CRCS = {"1.02": "a1 63", "1.03-fields": "0e 18", "1.03-nofields": "70 d4"}
FULL_VECTORS = {
    v: bytes.fromhex(FULL_HEADERS[v]) + bytes.fromhex("e8 03") * 541 + bytes.fromhex(FULL_CRCS[v]) for v in FULL_HEADERS
}
STANDBY_VECTOR = bytes.fromhex(FULL_HEADERS["1.03-fields"]) + bytes.fromhex("04 40") * 541 + bytes.fromhex("bf 4e")
TINY_VECTORS = {
    "1.03-fields": bytes.fromhex(
        "00 00 00 00 00 00 00 09 ff 07 03 01 00 00 01 00 00 00 01 00 bb bb 11 11 64 00 fa 20 04 40 0f 3c"
    ),
    "1.02": bytes.fromhex("00 00 00 00 00 00 00 0e ff 07 02 01 00 00 01 00 00 00 01 00 bb bb 11 11 64 00 fa 20 04 40 ac 22"),
    "1.03-nofields": bytes.fromhex(
        "00 00 00 00 00 00 00 0c ff 07 03 01 00 00 01 00 00 00 01 00 bb bb 11 11 64 00 fa 20 04 40 09 dd"
    ),
}
ALL_VECTORS = [(f"full-{v}", b, v) for v, b in FULL_VECTORS.items()] + [
    (f"tiny-{v}", b, v) for v, b in TINY_VECTORS.items()
] + [("standby", STANDBY_VECTOR, "1.03-fields")]
GARBAGE = bytes.fromhex("55 aa 00 00 00 ff 13 00 00 00 00 00 00 01 ff 07 03 01 00 00 00 00 00 00 00")
"""Leading junk with zero runs and a header-like fragment, so the wrap really exercises the hunt."""


def test_crc_check_value_and_the_reference_table() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert REF_TABLE[:4] == [0x0000, 0x1021, 0x2042, 0x3063] and REF_TABLE[-1] == 0x1EF0
    assert ref_crc(b"123456789") == 0x29B1


@given(st.binary(max_size=2000))
def test_crc_matches_the_bitwise_definition(data: bytes) -> None:
    assert crc16_ccitt_false(data) == ref_crc(data)
    assert crc16_ccitt_false(bytearray(data)) == crc16_ccitt_false(memoryview(data))


def test_the_encoder_used_by_these_tests_reproduces_every_vector() -> None:
    for variant, vector in FULL_VECTORS.items():
        assert build([1000] * 541, variant=variant, scan=0x12345678, number=0x42) == vector
    assert build([0x4004] * 541, scan=0x12345678, number=0x42) == STANDBY_VECTOR
    for variant, vector in TINY_VECTORS.items():
        assert build([100, 0x20FA, 0x4004], variant=variant) == vector


@pytest.mark.parametrize("variant", list(FULL_VECTORS))
def test_full_vectors_decode(variant: str) -> None:
    (t,), p = parse(FULL_VECTORS[variant])
    assert (t.variant, t.version) == (variant, 0x0102 if variant == "1.02" else 0x0103)
    assert t.size_words == {"1.02": 552, "1.03-fields": 547, "1.03-nofields": 550}[variant]
    assert (t.device_address, t.status, t.scan_number, t.telegram_number) == (7, 0, 0x12345678, 0x42)
    assert (t.block_id, t.field_id) == (0xBBBB, 0x1111)
    assert t.words.shape == (541,) and np.all(t.distances_cm == 1000)
    assert not t.is_standby and not t.is_lockout
    assert p.variant == variant and p.pending == 0
    assert (p.counters.telegrams, p.counters.bytes_discarded, p.counters.crc_failures) == (1, 0, 0)


@pytest.mark.parametrize("variant", list(TINY_VECTORS))
def test_tiny_vectors_decode_bits(variant: str) -> None:
    (t,), _ = parse(TINY_VECTORS[variant])
    assert t.variant == variant and t.scan_number == 1 and t.telegram_number == 1
    assert t.words.tolist() == [100, 0x20FA, 0x4004]
    assert t.distances_cm.tolist() == [100, 250, 4]
    assert t.reflector.tolist() == [False, True, False]
    assert t.protective.tolist() == [False, False, True]
    assert t.warning.tolist() == [False, False, False]
    with pytest.raises(ValueError):
        t.words[0] = 1  # the telegram is immutable, its words too


def test_standby_vector() -> None:
    (t,), _ = parse(STANDBY_VECTOR)
    assert t.is_standby and bool(np.all(t.protective)) and np.all(t.distances_cm == 4)
    (almost,), _ = parse(build([0x4004] * 540 + [0x4005]))
    assert not almost.is_standby


def test_warning_bit_and_lockout_status() -> None:
    (t,), _ = parse(build([0x8000 | 123, 0xE000 | 5], status=1))
    assert t.is_lockout and t.warning.tolist() == [True, True] and t.distances_cm.tolist() == [123, 5]
    assert t.reflector.tolist() == [False, True] and t.protective.tolist() == [False, True]


def test_crc_computed_from_offset_zero_is_refused() -> None:
    body = TINY_VECTORS["1.03-fields"][:-2]
    assert crc16_ccitt_false(body) == 0x2604 and crc16_ccitt_false(body[4:]) == 0x3C0F
    bad = build([100, 0x20FA, 0x4004], crc_from=0)
    assert bad[-2:] == bytes.fromhex("04 26")
    out, p = parse(bad)
    assert out == [] and p.counters.crc_failures == 1 and p.counters.telegrams == 0


@pytest.mark.parametrize(("name", "vector", "variant"), ALL_VECTORS, ids=[n for n, _, _ in ALL_VECTORS])
def test_every_split_wrapped_in_garbage(name: str, vector: bytes, variant: str) -> None:
    stream = GARBAGE + vector + GARBAGE[::-1] + vector + GARBAGE
    for cut in range(1, len(stream)):
        out, p = parse(stream[:cut], stream[cut:])
        assert [t.variant for t in out] == [variant, variant], cut
        assert out[0].words.tobytes() == vector[24:-2]
        # The trailing zeros of the garbage are held back: they could start a header.
        assert p.pending == 7
        assert p.counters.bytes_discarded == len(stream) - 2 * len(vector) - 7
        assert (p.counters.resyncs, p.counters.crc_failures, p.counters.telegrams) == (3, 0, 2)


def test_every_vector_byte_by_byte() -> None:
    for _, vector, variant in ALL_VECTORS:
        p = S300Parser()
        got = [t for b in vector for t in p.feed(bytes([b]))]
        assert [t.variant for t in got] == [variant]


# -- hostile streams -------------------------------------------------------------------------------

HEADER_BITS = [b"\x00" * 6, b"\x00" * 8, b"\xff\x07\x03\x01", b"\xff\x08\x02\x01", b"\x02\x23", b"\x00\x09", b"\xbb\xbb\x11\x11"]


def _contains_valid_telegram(stream: bytes, t: S300Telegram) -> bool:
    encoded = build(t.words, variant=t.variant, scan=t.scan_number, number=t.telegram_number,
                    address=t.device_address, status=t.status, block=t.block_id, field=t.field_id, version=t.version)
    return encoded in stream


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(st.binary(max_size=64), st.sampled_from(HEADER_BITS)), max_size=60), st.integers(1, 97))
def test_random_bytes_never_raise_and_never_yield_a_bad_telegram(pieces: list[bytes], chunk: int) -> None:
    stream = b"".join(pieces)
    p = S300Parser()
    out = [t for i in range(0, len(stream), chunk) for t in p.feed(stream[i : i + chunk])]
    for t in out:
        assert _contains_valid_telegram(stream, t)
    c = p.counters
    assert c.bytes_received == len(stream)
    assert c.bytes_discarded + p.pending + sum(24 + 2 * t.words.size + 2 for t in out) == len(stream)
    assert p.pending <= 1414 + chunk


def _scene_words(rng: random.Random, n: int) -> list[int]:
    """Plausible distances with flags, no zero words (so no accidental header patterns)."""
    return [rng.randrange(20, 2996) | rng.choice((0, 0, 0, 0x2000, 0x4000)) for _ in range(n)]


def _corrupt(stream: bytes, rate: float, rng: random.Random) -> tuple[bytes, set[int]]:
    data = bytearray(stream)
    hit = set(rng.sample(range(len(data)), max(1, int(rate * len(data)))))
    for i in hit:
        data[i] ^= rng.randrange(1, 256)
    return bytes(data), hit


def _read_despite_damage(stream: bytes, start: int) -> tuple[int, int] | None:
    """(scan number, length) a damaged telegram at ``start`` is read as, if it still is a valid one: found
    (its sync, coordination flag and size plausible), its CRC matching at a length its header allows (the
    shortest), and a distance block; else None."""
    if stream[start : start + 6] != bytes(6) or stream[start + 20 : start + 22] != b"\xbb\xbb":
        return None
    for n in sorted(n for _, n in S300Parser()._plan(bytes(stream[start + 6 : start + 12]))):
        if start + n <= len(stream) and ref_crc(stream[start + 4 : start + n - 2]) == int.from_bytes(stream[start + n - 2 : start + n], "little"):
            return int.from_bytes(stream[start + 14 : start + 18], "little"), n
    return None


def _scans_read(stream: bytes, spans: list[tuple[int, int]], touched: set[int]) -> list[int]:
    """The scan numbers a correct reader gets from ``stream``: every untouched telegram, and the touched ones
    still valid (:func:`_read_despite_damage`), a valid one read longer than its own swallowing what it covers."""
    out: list[int] = []
    covered = 0
    for k, (a, _) in enumerate(spans):
        if a < covered:
            continue
        if k not in touched:
            out.append(1000 + k)
        elif (read := _read_despite_damage(stream, a)) is not None:
            out.append(read[0])
            covered = a + read[1]
    return out


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_one_percent_corruption_loses_only_touched_telegrams(seed: int) -> None:
    rng = random.Random(seed)
    spans: list[tuple[int, int]] = []
    parts: list[bytes] = []
    pos = 0
    for k in range(150):
        n = 541 if k % 25 == 0 else rng.randrange(0, 12)
        telegram = build(_scene_words(rng, n), variant=rng.choice(list(EXTRA)), scan=1000 + k, number=k)
        parts.append(telegram)
        spans.append((pos, pos + len(telegram)))
        pos += len(telegram)
    stream, hit = _corrupt(b"".join(parts), 0.01, rng)
    touched = {k for k, (a, b) in enumerate(spans) if any(a <= i < b for i in hit)}
    # CRC-16 lets one corruption in 65536 through, at each length a header's size field allows (the variants
    # of the protocol put the CRC 4, 8 or 14 bytes after the values): a damaged telegram whose CRC still
    # matches is a valid telegram to any reader, read as the scan its header now says. Over a run of this
    # test that happens some 5 % of the time (seed 215701 matched at a shorter length than its own, seed
    # 3430485236 with its scan number hit); everything else touched is lost, nothing untouched is.
    out, p = parse(*(stream[i : i + 64] for i in range(0, len(stream), 64)))
    expected = _scans_read(stream, spans, touched)
    assert [t.scan_number for t in out] == expected
    assert len(expected) > 50  # the test means something
    assert p.counters.telegrams == len(expected)


def test_one_bad_byte_per_full_telegram_costs_that_telegram_only() -> None:
    rng = random.Random(7)
    parts = [build(_scene_words(rng, 541), scan=k, number=k) for k in range(40)]
    bad = set(range(1, 39, 3))
    for k in bad:
        b = bytearray(parts[k])
        b[rng.randrange(4, len(b))] ^= 1 << rng.randrange(8)
        parts[k] = bytes(b)
    out, p = parse(b"".join(parts))
    assert [t.scan_number for t in out] == [k for k in range(40) if k not in bad]
    assert p.counters.scans_missed == len(bad)


@pytest.mark.parametrize("cut", [1, 4, 6, 8, 11, 12, 20, 24, 25, 100, 1000, 1106, 1107])
def test_truncated_telegram_followed_by_good_ones(cut: int) -> None:
    rng = random.Random(cut)
    good = [build(_scene_words(rng, 541), scan=k, number=k) for k in range(4)]
    stream = good[0] + good[1][:cut] + good[2] + good[3]
    for chunk in (64, len(stream)):
        out, p = parse(*(stream[i : i + chunk] for i in range(0, len(stream), chunk)))
        assert [t.scan_number for t in out] == [0, 2, 3]
        assert p.counters.bytes_discarded == cut
        assert p.counters.crc_failures == (1 if cut >= 12 else 0)


def _false_header(shifted: bool, size: int) -> list[int] | bytes:
    # three zero words, the size (read big-endian from the word's bytes), 0x07FF (0xFF at +8), version 0x0103
    words = [0, 0, 0, int.from_bytes(size.to_bytes(2, "big"), "little"), 0x07FF, 0x0103]
    return words if not shifted else b"\x01" + struct.pack("<6H", *words)


@pytest.mark.parametrize("size", [9, 547])
@pytest.mark.parametrize("shifted", [False, True])
def test_false_sync_inside_data_is_ignored_even_while_hunting(shifted: bool, size: int) -> None:
    rng = random.Random(3)
    pattern = _false_header(shifted, size)
    if shifted:  # the pattern starts mid-word: lay the data out as bytes
        before, after = struct.pack("<100H", *_scene_words(rng, 100)), struct.pack("<200H", *_scene_words(rng, 200))
        raw = before + pattern + b"\x02" + after
        words = list(struct.unpack(f"<{len(raw) // 2}H", raw))
    else:
        words = _scene_words(rng, 100) + pattern + _scene_words(rng, 300)
    telegrams = [build(words, scan=k, number=k) for k in range(3)]
    out, p = parse(b"".join(telegrams))
    assert [t.scan_number for t in out] == [0, 1, 2] and p.counters.crc_failures == 0
    # With the first header broken, the hunt walks through the false header: it fails its CRC, and the
    # next genuine telegram is still found.
    broken = bytes(4) + b"\x01" + telegrams[0][5:]
    out, p = parse(broken + telegrams[1] + telegrams[2])
    assert [t.scan_number for t in out] == [1, 2]
    assert p.counters.crc_failures == 1 and p.counters.resyncs == 1


def test_a_real_header_inside_a_false_one_is_found() -> None:
    """The false candidate overlaps the real header, so advancing by more than one byte would lose it."""
    real = build([1000] * 10, scan=5, number=5)
    stream = bytes(2) + real  # eight zeros: candidates at 0 and 1 fail (no 0xFF at +8), 2 is real
    out, p = parse(stream)
    assert [t.scan_number for t in out] == [5] and p.counters.bytes_discarded == 2
    # a false header whose 0xFF and version are right but whose CRC never matches, overlapping the real one
    fake = bytes(6) + b"\x00\x09\xff\x07\x03\x01" + bytes(2)
    out, p = parse(fake + real)
    assert [t.scan_number for t in out] == [5] and p.counters.crc_failures == 1


def test_implausible_sizes_and_versions_are_not_candidates() -> None:
    words = [500] * 3
    for telegram in (build(words, version=0x0104), build(words, version=0x0201)):
        out, p = parse(telegram + build(words, scan=2))
        assert [t.scan_number for t in out] == [2] and p.counters.crc_failures == 0
        assert p.counters.bytes_discarded == len(telegram)
    too_big = bytes(6) + (701).to_bytes(2, "big") + b"\xff\x07\x03\x01" + bytes(20)
    out, p = parse(too_big + build(words, scan=3))
    assert [t.scan_number for t in out] == [3] and p.counters.crc_failures == 0


def test_variant_change_loses_nothing_and_moves_the_lock() -> None:
    words = [700] * 541
    stream = [build(words, variant="1.03-fields", scan=k) for k in range(3)]
    stream += [build(words, variant="1.03-nofields", scan=k) for k in range(3, 6)]
    stream += [build(words, variant="1.02", scan=k) for k in range(6, 8)]
    p = S300Parser()
    seen = []
    for telegram in stream:
        seen += [(t.scan_number, t.variant, p.variant) for t in p.feed(telegram)]
    assert [s for s, _, _ in seen] == list(range(8))
    assert [v for _, v, _ in seen] == ["1.03-fields"] * 3 + ["1.03-nofields"] * 3 + ["1.02"] * 2
    assert [lock for _, _, lock in seen] == ["1.03-fields"] * 4 + ["1.03-nofields"] * 3 + ["1.02"]
    assert p.counters.variant_changes == 2 and p.counters.crc_failures == 0


def test_a_single_telegram_of_another_variant_does_not_move_the_lock() -> None:
    words = [700] * 20
    stream = [build(words, scan=0), build(words, variant="1.03-nofields", scan=1), build(words, scan=2)]
    out, p = parse(*stream)
    assert [t.variant for t in out] == ["1.03-fields", "1.03-nofields", "1.03-fields"]
    assert p.variant == "1.03-fields" and p.counters.variant_changes == 2


def test_foreign_blocks_are_skipped_and_counted() -> None:
    words = [900] * 30
    stream = build(words, scan=1) + build([1, 2, 3], block=0xAAAA, scan=1) + build(words, block=0xCCCC, scan=1)
    stream += build(words, scan=2)
    out, p = parse(stream)
    assert [t.scan_number for t in out] == [1, 2]
    assert (p.counters.foreign_blocks, p.counters.bytes_discarded, p.counters.scans_missed) == (2, 0, 0)


def test_strict_mode_refuses_other_field_ids() -> None:
    stream = build([900] * 5, scan=1) + build([900] * 5, field=0x2222, scan=2) + build([900] * 5, scan=3)
    out, p = parse(stream, parser=S300Parser(strict=True))
    assert [t.scan_number for t in out] == [1, 3] and p.counters.refused_fields == 1
    assert p.counters.scans_missed == 1  # scan 2 never reached the caller
    out, p = parse(stream)
    assert [t.field_id for t in out] == [0x1111, 0x2222, 0x1111] and p.counters.refused_fields == 0
    out, _ = parse(stream, parser=S300Parser(strict=True, field_ids={0x1111, 0x2222}))
    assert len(out) == 3


def test_scan_number_gaps_wraps_duplicates_and_restarts() -> None:
    scans = [2**32 - 3, 2**32 - 1, 0, 3, 3, 4, 2, 5]
    out, p = parse(b"".join(build([800], scan=s) for s in scans))
    assert [t.scan_number for t in out] == scans
    # gaps: -3 -> -1 (1), -1 -> 0 wraps (0), 0 -> 3 (2), 2 -> 5 (2); 3 -> 3 repeats; 4 -> 2 is a restart
    assert p.counters.scans_missed == 5
    assert p.counters.scans_repeated == 1


def test_memory_stays_flat_over_a_long_hostile_stream() -> None:
    rng = random.Random(11)
    p = S300Parser()
    emitted = 0
    for k in range(3000):
        piece = build(_scene_words(rng, 541), scan=k, number=k & 0xFFFF)
        if k % 7 == 0:
            piece = piece[: rng.randrange(1, len(piece))]
        piece += bytes(rng.randrange(0, 3)) + rng.randbytes(rng.randrange(0, 40))
        for i in range(0, len(piece), 64):
            emitted += len(p.feed(piece[i : i + 64]))
            assert p.pending <= 1414 + 64
    assert emitted >= 3000 * 6 // 7 - 1
    p.feed(rng.randbytes(200_000))
    assert p.pending < 1414


@pytest.mark.slow
def test_parses_more_than_20000_telegrams_per_second() -> None:
    import time

    rng = random.Random(5)
    stream = b"".join(build(_scene_words(rng, 541), scan=k, number=k & 0xFFFF) for k in range(200)) * 50
    p = S300Parser()
    t0 = time.perf_counter()
    n = sum(len(p.feed(stream[i : i + 4096])) for i in range(0, len(stream), 4096))
    rate = n / (time.perf_counter() - t0)
    assert n == 10_000 and rate > 20_000, rate
