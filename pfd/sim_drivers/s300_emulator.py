"""A byte-accurate SICK S300 in continuous data output, for testing the real driver without a scanner.

Two faces. :class:`S300StreamGenerator` is sans-IO and deterministic for a seed: it builds telegrams (size
field big-endian, everything from the version on little-endian, CRC-16/CCITT-FALSE from offset 4, low byte
first) and a stream of them with faults injected, and it keeps in :attr:`~S300StreamGenerator.stats` exactly
what a perfect parser reading that stream should count. The scanner's line paces it: a scan every 40 ms,
each telegram taking its line time at the configured baud, delivered in USB-like pieces; that schedule is
sans-IO too, and served either behind a pseudo-terminal in real time (:class:`PtyS300Emulator`) or behind an
in-process ``emu://`` port on a virtual clock (:class:`InProcessS300Emulator`).

The bytes are built here with their own code, never with the driver's codec, so that a mistake in one
cannot hide behind its mirror image; published byte vectors pin both.
"""

from __future__ import annotations

import math
import struct
from abc import ABC, abstractmethod
import threading
import time
from collections import deque
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pfd.log import get_logger
from pfd.sim_drivers.inproc_link import InProcessLink
from pfd.sim_drivers.pty_link import PtyLink
from pfd.sim_drivers.s300_scenes import (
    SCAN_PERIOD_S,
    STANDBY_WORD,
    Scene,
    as_words,
    constant_scene,
    person_scene,
    replay_scene,
    room_scene,
    words_from_ranges,
)
from pfd.sim_drivers.virtual_clock import VirtualClock

__all__ = [
    "STANDBY_WORD",
    "VARIANTS",
    "InProcessS300Emulator",
    "PtyS300Emulator",
    "S300Faults",
    "S300StreamGenerator",
    "Scene",
    "constant_scene",
    "crc16_ccitt_false",
    "person_scene",
    "replay_scene",
    "room_scene",
    "words_from_ranges",
]

_log = get_logger("s300_emulator")

VARIANTS = ("1.02", "1.03-fields", "1.03-nofields")
"""Protocol variants, by the rule the size field follows: v1.02, v1.03 with and without a configured field."""
_VERSION = {"1.02": 0x0102, "1.03-fields": 0x0103, "1.03-nofields": 0x0103}
_SIZE_EXTRA = {"1.02": 11, "1.03-fields": 6, "1.03-nofields": 9}
"""Size field = number of values + this, per variant (2s + 4, 2s + 14 and 2s + 8 bytes in all)."""

FULL_SCAN_BYTES = 1108
"""Length of a telegram of 541 values, in every variant."""
STATUS_LOCKOUT = 0x0001
DISTANCE_BLOCK = 0xBBBB
HEADER_TESTED = 12
"""Bytes 0-11 (zeros, size, 0xFF, address, version) are what a parser tests to find a header; corruption
is put after them so that every corrupted telegram is still a candidate that fails its CRC."""
_BITS_PER_BYTE = 10
"""8N1 on the line: a start bit, 8 data bits, a stop bit."""
USB_PIECE = 64
_RANDOM_PIECE_MAX = 256
_RANDOM_JITTER_S = 0.002


def _shift_out(register: NDArray[np.integer[Any]], bits: int) -> NDArray[np.integer[Any]]:
    """Shift CRC registers ``bits`` times MSB first through polynomial 0x1021, with no data coming in."""
    for _ in range(bits):
        register = np.where(register & 0x8000, (register << 1) ^ 0x1021, register << 1) & 0xFFFF
    return register


CRC_TABLE: list[int] = _shift_out(np.arange(256, dtype=np.uint32) << 8, 8).tolist()
"""The usual byte-wise CRC-16/CCITT table (0x0000, 0x1021, 0x2042, ... 0x1EF0)."""
_CRC_TABLE = np.array(CRC_TABLE, dtype=np.uint16)


def _shift_byte(register: NDArray[np.uint16] | np.uint16) -> NDArray[np.uint16] | np.uint16:
    """CRC registers shifted through one zero byte."""
    return ((register << 8) & 0xFFFF) ^ _CRC_TABLE[register >> 8]


class _CrcContributions:
    """The CRC register is linear in the message, so a CRC needs no loop over the bytes: a byte b followed
    by j more bytes contributes its table entry shifted through j zero bytes, the initial 0xFFFF contributes
    itself shifted through all of them, and the CRC is the XOR of it all. The contributions are tabulated
    by j, growing to the longest message seen."""

    def __init__(self) -> None:
        self._tables = (_CRC_TABLE[None, :], np.array([0xFFFF, _shift_byte(np.uint16(0xFFFF))], dtype=np.uint16))
        self._lock = threading.Lock()

    def tables(self, length: int) -> tuple[NDArray[np.uint16], NDArray[np.uint16]]:
        """(by_distance (>= length, 256), initial (>= length + 1)); safe to call from several threads."""
        by_distance, initial = self._tables
        if len(by_distance) >= length:
            return by_distance, initial
        with self._lock:
            by_distance, initial = self._tables
            old, size = len(by_distance), max(length, 2 * len(by_distance), 1024)
            if old < size:
                by_distance = np.concatenate([by_distance, np.empty((size - old, 256), dtype=np.uint16)])
                initial = np.concatenate([initial, np.empty(size - old, dtype=np.uint16)])
                for j in range(old, size):
                    by_distance[j] = _shift_byte(by_distance[j - 1])
                    initial[j + 1] = _shift_byte(initial[j])
                self._tables = (by_distance, initial)
            return self._tables


_CONTRIBUTIONS = _CrcContributions()


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout) of a whole message."""
    message = np.frombuffer(data, dtype=np.uint8)
    n = len(message)
    by_distance, initial = _CONTRIBUTIONS.tables(n)
    return int(initial[n] ^ np.bitwise_xor.reduce(by_distance[np.arange(n - 1, -1, -1), message]))


def _payload(words: np.ndarray) -> bytes:
    return as_words(words).astype("<u2", copy=False).tobytes()


# Per-telegram faults, in the order they win when several are due: a telegram gets at most one, so that
# every telegram's fate (and what a parser must count for it) is unambiguous.
_TELEGRAM_FAULTS = ("drop", "wrong_version", "truncate", "bit_flip", "duplicate", "false_sync")
_DRAWS = 7
"""Uniform draws per scan, always made so a seed gives the same stream whichever faults fire: garbage, the
five per-telegram chances (wrong_version has none), and whether a false sync is shifted."""


@dataclass
class S300Faults:
    """Faults to inject: probabilities per telegram (drawn from the generator's seeded stream), one-shot
    queues filled by the methods, and two states. Safe to change from another thread while streaming.

    A scan's telegram gets at most one of drop, wrong version, truncation, bit flip, duplication and false
    sync (queued ones first, in that order), so what a parser must count for each telegram is unambiguous;
    garbage, foreign blocks and counter jumps come on top.
    """

    garbage_probability: float = 0.0
    garbage_max_len: int = 64
    bit_flip_probability: float = 0.0
    truncate_probability: float = 0.0
    drop_probability: float = 0.0
    duplicate_probability: float = 0.0
    false_sync_probability: float = 0.0
    lockout: bool = False
    standby: bool = False
    _queues: dict[str, deque[Any]] = field(
        default_factory=lambda: {k: deque() for k in (*_TELEGRAM_FAULTS, "garbage", "foreign", "jump", "pause", "burst")},
        init=False,
        repr=False,
        compare=False,
    )
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False, compare=False)

    def _push(self, kind: str, items: list[Any]) -> None:
        if not items:
            raise ValueError(f"{kind}: nothing to inject (n must be at least 1)")
        with self._lock:
            self._queues[kind].extend(items)

    def flip_bits(self, n: int = 1) -> None:
        """The next n telegrams get one flipped bit each, after the header fields a parser tests (CRC failures)."""
        self._push("bit_flip", [None] * n)

    def truncate(self, n: int = 1) -> None:
        """The next n telegrams are cut short (after their header), the next one follows at once."""
        self._push("truncate", [None] * n)

    def drop(self, n: int = 1) -> None:
        """The next n telegrams are lost on the line (their telegram numbers are used up)."""
        self._push("drop", [None] * n)

    def duplicate(self, n: int = 1) -> None:
        """The next n telegrams are sent twice, byte for byte."""
        self._push("duplicate", [None] * n)

    def garbage(self, data: bytes | int) -> None:
        """Bytes (or a count of random bytes) before the next telegram."""
        if isinstance(data, int) and data < 1:
            raise ValueError(f"garbage: the count must be at least 1, got {data}")
        self._push("garbage", [data])

    def false_sync(self, n: int = 1, shifted: bool = False) -> None:
        """The next n telegrams carry, in their data, a false header that passes the zero, 0xFF and version
        tests (word-aligned, or shifted by one byte); the telegrams themselves stay valid."""
        self._push("false_sync", [shifted] * n)

    def foreign_block(self, n: int = 1, block_id: int = 0xAAAA) -> None:
        """Before each of the next n scans, a valid-CRC telegram with another block ID (to be skipped)."""
        if not 0 <= block_id <= 0xFFFF or block_id == DISTANCE_BLOCK:
            raise ValueError(f"foreign_block: block_id must be a 16-bit value other than 0xBBBB, got {block_id:#x}")
        self._push("foreign", [block_id] * n)

    def wrong_version(self, n: int = 1, version: int = 0x0104) -> None:
        """The next n telegrams carry an unknown protocol version (valid CRC; a parser must not accept them)."""
        if not 0 <= version <= 0xFFFF or version in _VERSION.values():
            raise ValueError(f"wrong_version: {version:#06x} is a known version or not 16 bits")
        self._push("wrong_version", [version] * n)

    def jump_counter(self, delta: int) -> None:
        """The scan number jumps by delta from the next scan on (wrapping at 2**32)."""
        self._push("jump", [delta])

    def pause(self, seconds: float, hangup: bool = False) -> None:
        """Pseudo-terminal emulator only: the line goes silent (or the port is unplugged) for this long."""
        if seconds <= 0:
            raise ValueError(f"pause: seconds must be positive, got {seconds}")
        self._push("pause", [(seconds, hangup)])

    def burst(self, n: int) -> None:
        """Pseudo-terminal emulator only: hold the next n telegrams, then send them all at once."""
        if n < 1:
            raise ValueError(f"burst: n must be at least 1, got {n}")
        self._push("burst", [n])

    def _pop(self, kind: str) -> tuple[bool, Any]:
        with self._lock:
            queue = self._queues[kind]
            return (True, queue.popleft()) if queue else (False, None)

    def _pop_all(self, kind: str) -> list[Any]:
        with self._lock:
            items = list(self._queues[kind])
            self._queues[kind].clear()
            return items

    def _telegram_fault(self, draws: NDArray[np.float64]) -> tuple[str | None, Any]:
        """The fault for the next telegram: a queued one first, else the first probability drawn."""
        with self._lock:
            for kind in _TELEGRAM_FAULTS:
                if self._queues[kind]:
                    return kind, self._queues[kind].popleft()
        chances = {
            "drop": self.drop_probability,
            "truncate": self.truncate_probability,
            "bit_flip": self.bit_flip_probability,
            "duplicate": self.duplicate_probability,
            "false_sync": self.false_sync_probability,
        }
        for (kind, p), u in zip(chances.items(), draws[:-1]):
            if u < p:
                return kind, bool(draws[-1] < 0.5) if kind == "false_sync" else None  # the last draw: shifted?
        return None, None


STAT_KEYS = (
    "scans",  # scans generated, whatever became of their telegram
    "telegrams",  # valid distance telegrams in the stream: what a parser must emit (duplicates twice)
    "bytes",
    "bit_flips",
    "truncated",
    "dropped",
    "duplicated",
    "garbage_bytes",
    "foreign",
    "false_syncs",
    "wrong_version",
    "lockout",  # valid telegrams with the lockout status
    "standby",  # valid telegrams of all-0x4004 words
    "counter_jumps",
    "missed_scans",  # scan-number gaps between consecutive valid telegrams (backward jumps count none)
    "variant_changes",  # valid telegrams whose variant differs from the previous valid one's
)


class S300StreamGenerator:
    """S300 telegrams as bytes, with faults, deterministic for a seed; no I/O and no clock of its own.

    Time is whatever the caller passes: the first :meth:`next_scan` time (0 for :meth:`stream`) is the
    first scan, and the scan number is ``first_scan`` + whole 40 ms periods since then (+ counter jumps).
    Scenes are called with the scan number and the time of the scan since the first one.
    """

    def __init__(
        self,
        scene: Scene | None = None,
        *,
        variant: str = "1.03-fields",
        address: int = 7,
        field_id: int = 0x1111,
        faults: S300Faults | None = None,
        seed: int = 0,
        first_scan: int = 0,
        first_telegram: int = 0,
    ) -> None:
        self.scene = scene if scene is not None else constant_scene(1000)
        self.variant = variant
        self.address = address
        self.field_id = field_id
        self.faults = faults if faults is not None else S300Faults()
        self.stats: dict[str, int] = dict.fromkeys(STAT_KEYS, 0)
        self._rng = np.random.default_rng(seed)
        self._first_scan = first_scan
        self._telegram_number = first_telegram % (1 << 16)
        self._t0: float | None = None
        self._tick = -1
        self._jump = 0
        self._last_valid: tuple[int, str] | None = None

    @property
    def variant(self) -> str:
        """The size rule of the telegrams built from now on; may change mid-stream."""
        return self._variant

    @variant.setter
    def variant(self, value: str) -> None:
        if value not in VARIANTS:
            raise ValueError(f"unknown S300 protocol variant {value!r}; expected one of {VARIANTS}")
        self._variant = value

    def telegram(
        self,
        scan_number: int,
        telegram_number: int,
        words: np.ndarray,
        *,
        version: int | None = None,
        block_id: int = DISTANCE_BLOCK,
        status: int = 0,
    ) -> bytes:
        """One exact telegram of the current variant, no faults."""
        return bytes(self._build(scan_number, telegram_number, _payload(words), version, block_id, status))

    def _build(self, scan: int, number: int, payload: bytes | bytearray, version: int | None, block_id: int, status: int) -> bytearray:
        size = len(payload) // 2 + _SIZE_EXTRA[self._variant]
        out = bytearray(struct.pack(">6xHBB", size, 0xFF, self.address))
        version = _VERSION[self._variant] if version is None else version
        out += struct.pack("<HHIHHH", version, status, scan, number, block_id, self.field_id)
        out += payload
        out += struct.pack("<H", crc16_ccitt_false(memoryview(out)[4:]))
        return out

    def next_scan(self, t: float) -> bytes:
        """The bytes for the newest scan at time t (faults applied): garbage, foreign blocks, the telegram."""
        if self._t0 is None:
            self._t0 = t
        tick = math.floor((t - self._t0) / SCAN_PERIOD_S + 1e-6)
        if tick < self._tick:
            raise ValueError(f"time went backwards: scan {tick} after scan {self._tick}")
        return self._emit(tick)

    def stream(self, duration_s: float) -> bytes:
        """Consecutive scans at 25 Hz covering ``duration_s``, continuing after the last scan made."""
        if self._t0 is None:
            self._t0 = 0.0
        first = self._tick + 1
        return b"".join(self._emit(k) for k in range(first, first + round(duration_s / SCAN_PERIOD_S)))

    def _next_number(self) -> int:
        number = self._telegram_number
        self._telegram_number = (number + 1) % (1 << 16)
        return number

    def _emit(self, tick: int) -> bytes:
        faults, stats, rng = self.faults, self.stats, self._rng
        self._tick = tick
        for delta in faults._pop_all("jump"):
            self._jump += delta
            stats["counter_jumps"] += 1
        scan = (self._first_scan + tick + self._jump) % (1 << 32)
        stats["scans"] += 1
        words = as_words(self.scene(scan, tick * SCAN_PERIOD_S))
        standby = faults.standby
        if standby:
            words = np.full(len(words), STANDBY_WORD, dtype=np.uint16)
        draws = rng.random(_DRAWS)

        out = bytearray()
        for data in faults._pop_all("garbage"):
            out += self._garbage(data)
        if draws[0] < faults.garbage_probability:
            out += self._garbage(int(rng.integers(1, faults.garbage_max_len + 1)))
        payload = _payload(words)
        queued, block_id = faults._pop("foreign")
        if queued:
            out += self._build(scan, self._next_number(), payload, None, block_id, 0)
            stats["foreign"] += 1

        kind, arg = faults._telegram_fault(draws[1:])
        status = STATUS_LOCKOUT if faults.lockout else 0
        if kind == "false_sync":
            payload = self._with_false_header(payload, shifted=arg)
        tel = self._build(scan, self._next_number(), payload, arg if kind == "wrong_version" else None, DISTANCE_BLOCK, status)
        if kind == "drop":
            stats["dropped"] += 1
        elif kind == "wrong_version":
            stats["wrong_version"] += 1
            out += tel
        elif kind == "truncate":
            stats["truncated"] += 1
            out += tel[: rng.integers(HEADER_TESTED, len(tel))]
        elif kind == "bit_flip":
            bit = int(rng.integers(HEADER_TESTED * 8, len(tel) * 8))
            tel[bit >> 3] ^= 1 << (bit & 7)
            stats["bit_flips"] += 1
            out += tel
        else:
            copies = 2 if kind == "duplicate" else 1
            if kind == "duplicate":
                stats["duplicated"] += 1
            out += tel * copies
            self._count_valid(scan, copies, lockout=bool(status), standby=standby)
        stats["bytes"] += len(out)
        return bytes(out)

    def _garbage(self, data: bytes | int) -> bytes:
        chunk = self._rng.bytes(data) if isinstance(data, int) else bytes(data)
        self.stats["garbage_bytes"] += len(chunk)
        return chunk

    def _with_false_header(self, payload: bytes, shifted: bool) -> bytes:
        """The data with a header look-alike (three zero words, a plausible size, FF and the address, the
        version) written over it at a random word offset, plus one byte if shifted."""
        n = len(payload) // 2
        version = _VERSION[self._variant]
        fake = bytes(6) + struct.pack(">HBB", n + _SIZE_EXTRA[self._variant], 0xFF, self.address) + struct.pack("<H", version)
        room = n - len(fake) // 2 - int(shifted)
        if room < 0:
            return payload  # too few values to hide a header in
        at = 2 * int(self._rng.integers(0, room + 1)) + int(shifted)
        self.stats["false_syncs"] += 1
        return payload[:at] + fake + payload[at + len(fake) :]

    def _count_valid(self, scan: int, copies: int, *, lockout: bool, standby: bool) -> None:
        stats = self.stats
        stats["telegrams"] += copies
        if lockout:
            stats["lockout"] += copies
        if standby:
            stats["standby"] += copies
        if self._last_valid is not None:
            last_scan, last_variant = self._last_valid
            gap = (scan - last_scan) % (1 << 32)
            if 0 < gap < 1 << 31:
                stats["missed_scans"] += gap - 1
            if last_variant != self._variant:
                stats["variant_changes"] += 1
        self._last_valid = (scan, self._variant)


CHUNKINGS = ("whole", "usb64", "random")


Schedule = Generator[float, float, None]
"""The scanner's line as a coroutine: it yields the clock time it next has something to do and is sent the
clock time it is resumed at (later than asked, when a thread wakes late)."""


class _S300Line(ABC):
    """The generator paced like the scanner's line in clock time, sans-IO, shared by the pty and the
    in-process emulators: they differ only in how bytes reach the host and how time passes.

    A scan finishes every 40 ms; whenever the line is free the newest finished scan is sent, taking
    T * 10 / baud seconds, so below 500 kBd scan numbers jump while telegram numbers count on. Bytes are
    delivered as the line carries them: at the end of each piece (a whole telegram, 64-byte USB pieces, or
    random pieces with jittered gaps). If the host's line settings are at another baud, it sees garbage of
    the same duration instead (or silence), as from a real scanner; while unplugged or paused, nothing.
    """

    def __init__(
        self,
        scene: Scene | None,
        *,
        baud: int,
        variant: str,
        chunking: str,
        faults: S300Faults | None,
        seed: int,
        on_baud_mismatch: str,
    ) -> None:
        if baud <= 0:
            raise ValueError(f"baud must be positive, got {baud}")
        if chunking not in CHUNKINGS:
            raise ValueError(f"chunking must be one of {CHUNKINGS}, got {chunking!r}")
        if on_baud_mismatch not in ("garbage", "silence"):
            raise ValueError(f"on_baud_mismatch must be 'garbage' or 'silence', got {on_baud_mismatch!r}")
        self.baud = baud
        self.chunking = chunking
        self.on_baud_mismatch = on_baud_mismatch
        self.generator = S300StreamGenerator(scene, variant=variant, faults=faults, seed=seed)
        self.faults = self.generator.faults
        self.host_bytes_written = 0
        self._rng = np.random.default_rng([seed, 1])  # its own stream: pacing never changes the telegrams
        self._mismatched_scans = 0
        self._last_length = FULL_SCAN_BYTES  # until the first telegram says otherwise

    # what a transport provides

    @abstractmethod
    def _host_baud(self) -> int | None:
        """The baud rate the host set, None while unplugged."""

    @abstractmethod
    def _write(self, data: bytes) -> None:
        """Put bytes on the line to the host."""

    @abstractmethod
    def unplug(self) -> None:
        """Pull the adapter: the port vanishes and the host's open handle fails."""

    @abstractmethod
    def replug(self) -> None:
        """Plug the adapter back in at the same port."""

    # the line

    def _heard(self, written: bytes) -> None:
        """Count what the host wrote: the scanner only talks."""
        if written:
            self.host_bytes_written += len(written)
            _log.warning("s300 emulator: the host wrote to the scanner, which only listens", bytes=len(written), total=self.host_bytes_written)

    def _schedule(self, t0: float) -> Schedule:
        sent = -1  # newest scan handed to the line
        line_free = t0  # when the scanner's line is free, on the scanner's own schedule
        while True:
            # Scan k is finished at t0 + (k + 1) * 40 ms and goes out then if the line is free; on a line too
            # slow for every scan, the newest one finished when it frees goes instead. The schedule is the
            # scanner's, not the transport's: a late wake-up sends what was due, it never skips a scan.
            scan = sent + 1
            ready = t0 + (scan + 1) * SCAN_PERIOD_S
            if line_free > ready + 1e-9:
                scan = math.floor((line_free - t0) / SCAN_PERIOD_S + 1e-6) - 1
                ready = line_free
            now = yield ready
            queued, pause = self.faults._pop("pause")
            if queued:
                seconds, hangup = pause
                _log.info("s300 emulator: pause", seconds=seconds, hangup=hangup)
                if hangup:
                    self.unplug()
                now = yield now + seconds
                if hangup:
                    self.replug()
                sent, line_free = math.floor((now - t0) / SCAN_PERIOD_S + 1e-6) - 2, now
                continue
            sent = scan
            queued, held = self.faults._pop("burst")
            if queued:
                sent, line_free = yield from self._burst(held, t0, sent)
                continue
            data, line_s = self._scan_bytes(t0 + sent * SCAN_PERIOD_S)
            line_free = ready + line_s
            yield from self._send(data, ready, line_s)

    def _scan_bytes(self, t: float) -> tuple[bytes, float]:
        """The next scan's bytes as the host will see them (b"" while it hears nothing), and their line time."""
        host_baud = self._host_baud()
        line_s = self._last_length * _BITS_PER_BYTE / self.baud
        if host_baud is None:
            return b"", line_s
        if host_baud != self.baud:
            if self._mismatched_scans == 0:
                _log.warning("s300 emulator: host baud differs from the scanner's", host_baud=host_baud, baud=self.baud)
            self._mismatched_scans += 1
            if self.on_baud_mismatch == "silence":
                return b"", line_s
            return self._rng.bytes(max(1, round(self._last_length * host_baud / self.baud))), line_s
        if self._mismatched_scans:
            _log.info("s300 emulator: host baud matches again", baud=self.baud, mismatched_scans=self._mismatched_scans)
            self._mismatched_scans = 0
        data = self.generator.next_scan(t)
        if data:
            self._last_length = len(data)
        return data, len(data) * _BITS_PER_BYTE / self.baud

    def _burst(self, n: int, t0: float, first: int) -> Generator[float, float, tuple[int, float]]:
        """Hold the telegrams of n scans as they finish, then write them in one go; the last scan and when."""
        held = [self._scan_bytes(t0 + first * SCAN_PERIOD_S)[0]]
        scan = first
        now = t0 + (first + 1) * SCAN_PERIOD_S
        while len(held) < n:
            scan += 1
            now = yield t0 + (scan + 1) * SCAN_PERIOD_S
            held.append(self._scan_bytes(t0 + scan * SCAN_PERIOD_S)[0])
        data = b"".join(held)
        _log.info("s300 emulator: burst", telegrams=n, bytes=len(data))
        self._write(data)
        return scan, now

    def _pieces(self, length: int) -> list[tuple[int, float]]:
        """(end offset, extra delay) of each piece the bytes are delivered in."""
        if self.chunking == "whole":
            return [(length, 0.0)]
        if self.chunking == "usb64":
            return [(min(end, length), 0.0) for end in range(USB_PIECE, length + USB_PIECE, USB_PIECE)]
        ends = np.cumsum(self._rng.integers(1, _RANDOM_PIECE_MAX + 1, size=length))
        ends = np.append(ends[ends < length], length)
        return [(int(end), float(self._rng.uniform(0.0, _RANDOM_JITTER_S))) for end in ends]

    def _send(self, data: bytes, start: float, line_s: float) -> Schedule:
        """Write the bytes piece by piece, each once the line has carried it."""
        begin = 0
        for end, jitter in self._pieces(len(data)) if data else ():
            yield start + line_s * end / len(data) + jitter
            self._write(data[begin:end])
            begin = end


class PtyS300Emulator(_S300Line):
    """The scanner's line behind a real pseudo-terminal, paced in ``clock`` time by a writer thread."""

    def __init__(
        self,
        scene: Scene | None = None,
        *,
        baud: int = 500000,
        variant: str = "1.03-fields",
        chunking: str = "usb64",
        faults: S300Faults | None = None,
        clock: Callable[[], float] = time.monotonic,
        seed: int = 0,
        name: str = "s300",
        on_baud_mismatch: str = "garbage",
    ) -> None:
        super().__init__(
            scene, baud=baud, variant=variant, chunking=chunking, faults=faults, seed=seed, on_baud_mismatch=on_baud_mismatch
        )
        self._clock = clock
        self._link = PtyLink(name, baud=baud)
        self.port = self._link.port
        self._link_lock = threading.Lock()  # the writer thread and unplug()/replug() share the link
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._origin = (0.0, 0.0)  # (clock, host monotonic) at start, to measure the clock's rate

    def start(self) -> None:
        """Start streaming (idempotent)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="s300-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop streaming and remove the port."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._link_lock:
            self._link.close()

    def __enter__(self) -> PtyS300Emulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def unplug(self) -> None:
        """Pull the adapter: the port vanishes and the host's open handle fails."""
        with self._link_lock:
            self._link.unplug()
        _log.info("s300 emulator unplugged", port=self.port)

    def replug(self) -> None:
        """Plug the adapter back in at the same port path."""
        with self._link_lock:
            self._link.replug()
        _log.info("s300 emulator replugged", port=self.port)

    def _host_baud(self) -> int | None:
        with self._link_lock:
            return self._link.line_settings().baud if self._link.connected else None

    def _write(self, data: bytes) -> None:
        with self._link_lock:
            self._link.write(data)

    # --- the writer thread -------------------------------------------------------------------------

    def _run(self) -> None:
        t0 = self._clock()
        self._origin = (t0, time.monotonic())
        schedule = self._schedule(t0)
        wake = next(schedule)
        while True:
            self._sleep_until(wake)
            if self._stop.is_set():
                break
            wake = schedule.send(self._clock())

    def _clock_rate(self) -> float:
        """Clock seconds per host second (1 until measurable), so a sped-up clock is slept for correctly."""
        c0, m0 = self._origin
        elapsed = time.monotonic() - m0
        return 1.0 if elapsed < 0.1 else max((self._clock() - c0) / elapsed, 1e-3)

    def _sleep_until(self, t: float) -> None:
        """Sleep until clock time t (or stop), counting whatever the host writes meanwhile."""
        while not self._stop.is_set():
            remaining = t - self._clock()
            if remaining <= 0:
                return
            with self._link_lock:
                written = self._link.read(0.0)
            self._heard(written)
            self._stop.wait(min(remaining / self._clock_rate(), 0.05))


class InProcessS300Emulator(_S300Line):
    """The scanner's line behind an in-process ``emu://`` port on a virtual clock (same pacing, same faults
    as :class:`PtyS300Emulator`); it runs whenever the host touches the line. Streams from construction."""

    def __init__(
        self,
        scene: Scene | None = None,
        *,
        clock: VirtualClock,
        baud: int = 500000,
        variant: str = "1.03-fields",
        chunking: str = "usb64",
        faults: S300Faults | None = None,
        seed: int = 0,
        name: str = "s300",
        on_baud_mismatch: str = "garbage",
    ) -> None:
        super().__init__(
            scene, baud=baud, variant=variant, chunking=chunking, faults=faults, seed=seed, on_baud_mismatch=on_baud_mismatch
        )
        self.clock = clock
        self._link = InProcessLink(clock, self, name, baud=baud)
        self.port = self._link.port
        self.lock = self._link.lock
        self._schedule_run = self._schedule(clock())
        self._wake = next(self._schedule_run)

    def start(self) -> None:
        """Nothing runs in the background (the line is run when the host touches it); for the same calls as
        :class:`PtyS300Emulator`."""

    def stop(self) -> None:
        """Remove the port (final)."""
        self._link.close()

    def __enter__(self) -> InProcessS300Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def unplug(self) -> None:
        """Pull the adapter: the port vanishes and the host's open handle fails."""
        self._link.unplug()
        _log.info("s300 emulator unplugged", port=self.port)

    def replug(self) -> None:
        """Plug the adapter back in at the same port path."""
        self._link.replug()
        _log.info("s300 emulator replugged", port=self.port)

    def _host_baud(self) -> int | None:
        return self._link.line_settings().baud if self._link.connected else None

    def _write(self, data: bytes) -> None:
        self._link.write(data)

    def run_to(self, now: float) -> None:
        while self._wake <= now:
            self._wake = self._schedule_run.send(self._wake)

    def next_due(self) -> float:
        return self._wake

    def receive(self, now: float, data: bytes) -> None:
        self._heard(data)
