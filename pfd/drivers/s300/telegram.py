"""SICK S300 continuous-output telegrams: CRC, decoding and a resynchronising stream parser (sans-IO).

The S300 streams one telegram per 40 ms scan over a one-way RS-422 line, with no framing beyond a
header pattern, so a reader that starts mid-telegram, or loses bytes, must hunt for the next header.
:class:`S300Parser` takes whatever bytes the port delivered and returns every valid telegram, in order.
It never does I/O and never reads a clock, so it can be tested byte by byte.

Layout (all little-endian except the size): 4 zero bytes (outside the CRC), ``00 00``, size (BE u16,
words), ``FF``, device address, protocol version (0x0102 / 0x0103), status, scan number (u32),
telegram number (u16), block ID (``BB BB`` = distances), field ID, N measured-value words, CRC-16 LE.
"""

from __future__ import annotations

import binascii
import struct
from collections.abc import Collection
from dataclasses import dataclass
from functools import cached_property
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

HEADER_LEN = 24
"""Bytes before the first measured value."""
CRC_START = 4
"""The four leading zero bytes are not covered by the CRC."""
_PROBE = b"\x00" * 6
"""Four leading zeros plus the zero data-block number: where every candidate header starts."""
_PROBE_LEN = 12
"""Bytes needed to judge a candidate header: zeros, size, 0xFF, address, version."""

VERSION_102 = 0x0102
VERSION_103 = 0x0103
BLOCK_DISTANCES = 0xBBBB
FIELD_FULL_RANGE = 0x1111
STANDBY_WORD = 0x4004
"""In standby every measured value reads 0x4004 (4 cm inside the protective field)."""
STATUS_LOCKOUT = 0x0001

MAX_SIZE_WORDS = 700
"""Largest plausible size field; a full 541-value scan needs 552 at most."""
SCAN_NUMBER_MODULO = 1 << 32
RELOCK_AFTER = 2
"""Telegrams in a row of another size variant before the parser tries that variant first."""

_PLAN_CACHE = 64
"""Distinct candidate headers remembered (a real stream shows one or two)."""
_Array = TypeVar("_Array", bound=np.ndarray)
_HEADER = struct.Struct("<HHIHHH")
"""version, status, scan number, telegram number, block ID, field ID (offsets 10-23)."""


@dataclass(frozen=True)
class SizeRule:
    """How one protocol variant's size field gives the telegram length: T = 2 * s + extra."""

    name: str
    extra: int
    min_size: int

    def length(self, size_words: int) -> int:
        return 2 * size_words + self.extra


V102 = SizeRule("1.02", 4, 11)
"""Size counts from offset 4 through the CRC."""
V103_FIELDS = SizeRule("1.03-fields", 14, 6)
"""Size counts from offset 12 up to the byte before the CRC (an I/O or measuring field configured)."""
V103_NOFIELDS = SizeRule("1.03-nofields", 8, 9)
"""Size counts from offset 8 through the CRC (no I/O and no measuring field configured)."""
_RULES_BY_VERSION: dict[int, tuple[SizeRule, ...]] = {
    VERSION_102: (V102,),
    # Shorter first when nothing is locked: its bytes are complete sooner.
    VERSION_103: (V103_NOFIELDS, V103_FIELDS),
}


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout).

    ``binascii.crc_hqx`` is the same MSB-first, 256-entry-table CRC over poly 0x1021, run in C; only the
    initial value differs, so passing 0xFFFF gives CCITT-FALSE at the speed a 500 kBd stream needs.
    """
    return binascii.crc_hqx(data, 0xFFFF)


def _crc_ok(buf: bytearray, i: int, length: int) -> bool:
    """Whether the telegram of ``length`` bytes at ``i`` carries the CRC of its bytes 4 .. length-3."""
    crc = buf[i + length - 2] | (buf[i + length - 1] << 8)
    return crc16_ccitt_false(buf[i + CRC_START : i + length - 2]) == crc


@dataclass(frozen=True, eq=False)
class S300Telegram:
    """One CRC-checked telegram. ``words`` is a read-only uint16 array (a tuple would cost more than parsing)."""

    version: int
    variant: str
    size_words: int
    device_address: int
    status: int
    scan_number: int
    telegram_number: int
    block_id: int
    field_id: int
    words: NDArray[np.uint16]

    @property
    def is_lockout(self) -> bool:
        return bool(self.status & STATUS_LOCKOUT)

    @cached_property
    def distances_cm(self) -> NDArray[np.uint16]:
        return _read_only(self.words & np.uint16(0x1FFF))

    @cached_property
    def reflector(self) -> NDArray[np.bool_]:
        return self._bit(0x2000)

    @cached_property
    def protective(self) -> NDArray[np.bool_]:
        return self._bit(0x4000)

    @cached_property
    def warning(self) -> NDArray[np.bool_]:
        """Inside the warning field (firmware < 2.10 only; later firmware always sends 0)."""
        return self._bit(0x8000)

    @cached_property
    def is_standby(self) -> bool:
        """Standby looks like data: every word 0x4004. Checked before ranges are trusted."""
        return self.words.size > 0 and bool(np.all(self.words == STANDBY_WORD))

    def _bit(self, mask: int) -> NDArray[np.bool_]:
        return _read_only((self.words & np.uint16(mask)) != 0)


def _read_only(a: _Array) -> _Array:
    a.setflags(write=False)
    return a


@dataclass
class S300ParserCounters:
    """What the parser saw; a healthy 500 kBd stream only ever raises ``bytes_received`` and ``telegrams``."""

    bytes_received: int = 0
    bytes_discarded: int = 0
    """Bytes that belonged to no CRC-valid telegram."""
    crc_failures: int = 0
    """Candidate headers for which no size variant gave a matching CRC."""
    resyncs: int = 0
    """Runs of discarded bytes: each time the parser had to hunt for a header."""
    telegrams: int = 0
    """Distance telegrams emitted."""
    variant_changes: int = 0
    """Distance telegrams of another size variant than the one before."""
    scans_missed: int = 0
    """Scan numbers skipped between consecutive distance telegrams (counted modulo 2**32)."""
    scans_repeated: int = 0
    """Distance telegrams whose scan number equals the previous one (a duplicate on the line)."""
    foreign_blocks: int = 0
    """Valid telegrams with another block ID (I/O, reflector data), skipped."""
    refused_fields: int = 0
    """Distance telegrams with an unexpected field ID, skipped in strict mode."""


class S300Parser:
    """Turns an S300 byte stream into telegrams, hunting for headers and checking every size variant by CRC.

    A candidate header is six zero bytes, 0xFF at +8, version 0x0102/0x0103 at +10 and a plausible size.
    Each size rule of its version is checked by CRC, the locked variant first; on no match the parser moves
    one byte on, since a true header can start inside a false one. Every valid distance telegram is returned,
    never only the newest. The buffer holds at most one unfinished telegram between calls.
    """

    def __init__(self, strict: bool = False, field_ids: Collection[int] = (FIELD_FULL_RANGE,)) -> None:
        self.strict = strict
        self.field_ids = frozenset(field_ids)
        self.counters = S300ParserCounters()
        self._buf = bytearray()
        self._locked: SizeRule | None = None
        self._challenger: SizeRule | None = None
        self._challenger_streak = 0
        self._hunting = False
        self._last_scan: int | None = None
        self._last_size: int | None = None
        self._last_variant: SizeRule | None = None
        self._need = 0
        """Buffer length below which nothing new can be decided (a telegram is still arriving)."""
        self._plans: dict[bytes, tuple[tuple[SizeRule, int], ...]] = {}

    @property
    def variant(self) -> str | None:
        """The size variant tried first (detected from the stream), or None before the first telegram."""
        return self._locked.name if self._locked else None

    @property
    def pending(self) -> int:
        """Bytes held back: the start of a telegram whose end has not arrived."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[S300Telegram]:
        """Append bytes and return the distance telegrams completed by them, in stream order."""
        self.counters.bytes_received += len(data)
        buf = self._buf
        buf += data
        end = len(buf)
        if end < self._need:
            return []
        self._need = 0
        out: list[S300Telegram] = []
        pos = 0
        while True:
            i = buf.find(_PROBE, pos)
            if i < 0:
                # Keep a trailing run of zeros: it may be the start of the next header.
                keep = 0
                while keep < len(_PROBE) - 1 and end - keep > pos and buf[end - keep - 1] == 0:
                    keep += 1
                self._discard(end - keep - pos)
                pos = end - keep
                break
            if i > pos:
                self._discard(i - pos)
                pos = i
            if end - i < _PROBE_LEN:
                self._need = _PROBE_LEN
                break
            rule, length = self._check(buf, i, end)
            if rule is not None:
                telegram = self._accept(buf, i, length, rule)
                if telegram is not None:
                    out.append(telegram)
                pos = i + length
            elif length and self._usual(buf, i):
                self._need = length
                break
            elif length and not self._overtaken(buf, i, end):
                break  # an unusual size: look again at the next bytes
            else:
                self._discard(1)
                pos = i + 1
        del buf[:pos]
        return out

    def _check(self, buf: bytearray, i: int, end: int) -> tuple[SizeRule | None, int]:
        """Judge the candidate at ``i`` (six zeros found): ``(rule, length)`` on a CRC match.

        Otherwise ``(None, n)`` while a length of n bytes could still match once its bytes arrive, or
        ``(None, 0)`` for no telegram here (a header whose every length failed its CRC is counted).
        """
        plan = self._plan(bytes(buf[i + 6 : i + _PROBE_LEN]))
        short = 0
        for rule, length in plan:
            if length > end - i:
                short = min(short or length, length)
            elif _crc_ok(buf, i, length):
                # A valid telegram followed by the next header's zeros also passes at a length 6 bytes longer
                # whenever its two CRC bytes are equal (1 in 256). So a longer match loses to a shorter one
                # that matches too and is followed by a header.
                for other, shorter in plan:
                    if shorter < length and buf[i + shorter : i + shorter + 6] == _PROBE and _crc_ok(buf, i, shorter):
                        return other, shorter
                return rule, length
        if plan and not short:
            self.counters.crc_failures += 1
        return None, short

    def _usual(self, buf: bytearray, i: int) -> bool:
        """Whether the candidate at ``i`` announces the size of the last telegram (so it is most likely real)."""
        return ((buf[i + 6] << 8) | buf[i + 7]) == self._last_size

    def _overtaken(self, buf: bytearray, i: int, end: int) -> bool:
        """Whether the unfinished candidate at ``i`` is a corrupted header, shown by a complete telegram in its span.

        A flipped bit in a size field can announce up to 1414 bytes; waiting for them would hold back the
        telegrams behind it. Only candidates of an unusual size are checked, so a telegram still arriving
        costs nothing. A candidate given up this way counts as a CRC failure.
        """
        j = i + 1
        while (j := buf.find(_PROBE, j, end)) >= 0 and end - j >= _PROBE_LEN:
            for _, length in self._plan(bytes(buf[j + 6 : j + _PROBE_LEN])):
                if length <= end - j and _crc_ok(buf, j, length):
                    self.counters.crc_failures += 1
                    return True
            j += 1
        return False

    def _plan(self, head: bytes) -> tuple[tuple[SizeRule, int], ...]:
        """(rule, length) pairs to check for header bytes 6-11, the locked variant first; () if implausible.

        Memoised: a stream repeats the same few headers, and this is the per-telegram hot path.
        """
        plan = self._plans.get(head)
        if plan is not None:
            return plan
        size = (head[0] << 8) | head[1]
        rules: tuple[SizeRule, ...] = ()
        if head[2] == 0xFF and size <= MAX_SIZE_WORDS:
            rules = tuple(r for r in _RULES_BY_VERSION.get(head[4] | (head[5] << 8), ()) if size >= r.min_size)
        if self._locked in rules:
            rules = (self._locked, *(r for r in rules if r is not self._locked))
        plan = tuple((r, r.length(size)) for r in rules)
        if len(self._plans) >= _PLAN_CACHE:
            self._plans.clear()
        self._plans[head] = plan
        return plan

    def _accept(self, buf: bytearray, i: int, length: int, rule: SizeRule) -> S300Telegram | None:
        """Book a CRC-valid telegram; returns it if it is a distance telegram the caller wants."""
        self._hunting = False
        self._last_size = (buf[i + 6] << 8) | buf[i + 7]
        self._track_variant(rule)
        version, status, scan, number, block, field = _HEADER.unpack_from(buf, i + 10)
        if block != BLOCK_DISTANCES:
            self.counters.foreign_blocks += 1
            return None
        if self.strict and field not in self.field_ids:
            self.counters.refused_fields += 1
            return None
        words = np.frombuffer(buf[i + HEADER_LEN : i + length - 2], dtype="<u2")
        words.flags.writeable = False
        self._track_scan(scan)
        if self._last_variant is not None and rule is not self._last_variant:
            self.counters.variant_changes += 1
        self._last_variant = rule
        self.counters.telegrams += 1
        return S300Telegram(
            version=version,
            variant=rule.name,
            size_words=self._last_size,
            device_address=buf[i + 9],
            status=status,
            scan_number=scan,
            telegram_number=number,
            block_id=block,
            field_id=field,
            words=words,
        )

    def _track_variant(self, rule: SizeRule) -> None:
        """Lock the first variant seen; move the lock only after RELOCK_AFTER telegrams of another in a row.

        The lock only orders the CRC checks (the other rules are still tried, so a variant change loses
        nothing); re-detecting after repeated telegrams keeps one stray match from reordering them.
        """
        if rule is self._locked:
            self._challenger, self._challenger_streak = None, 0
            return
        if self._locked is None:
            self._lock(rule)
            return
        if rule is self._challenger:
            self._challenger_streak += 1
        else:
            self._challenger, self._challenger_streak = rule, 1
        if self._challenger_streak >= RELOCK_AFTER:
            self._lock(rule)

    def _lock(self, rule: SizeRule) -> None:
        self._locked = rule
        self._challenger, self._challenger_streak = None, 0
        self._plans.clear()

    def _track_scan(self, scan: int) -> None:
        """Count scan-number gaps; a step backwards (modulo 2**32) is a restart, not a gap."""
        last = self._last_scan
        self._last_scan = scan
        if last is None:
            return
        step = (scan - last) % SCAN_NUMBER_MODULO
        if step == 0:
            self.counters.scans_repeated += 1
        elif step < SCAN_NUMBER_MODULO // 2:
            self.counters.scans_missed += step - 1

    def _discard(self, n: int) -> None:
        if n <= 0:
            return
        self.counters.bytes_discarded += n
        if not self._hunting:
            self._hunting = True
            self.counters.resyncs += 1
