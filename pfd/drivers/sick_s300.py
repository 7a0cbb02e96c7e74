"""SICK S300 driver: a listen-only reader of the scanner's continuous data output over RS-422.

A reader thread drains the port into :class:`~pfd.drivers.s300.telegram.S300Parser` all the time (so the
OS buffer never overflows) and turns each distance telegram into an :class:`S300Scan` in metres and
REP-103 radians. Callers take scans in order (:meth:`S300Laser.read`), the newest one
(:meth:`S300Laser.read_latest`), or by callback. The driver never writes to the scanner: continuous output
needs no request, and a stray byte must not reach a safety device.

When the USB adapter is pulled out, the reader reports it, keeps trying to reopen the same port with a
growing backoff, and carries on when the adapter comes back.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import serial
from numpy.typing import NDArray

from pfd.config import PfdConfig, S300Config
from pfd.drivers.device_clock import DeviceClock
from pfd.drivers.interfaces import LaserScan, LaserScanner
from pfd.drivers.s300.telegram import SCAN_NUMBER_MODULO, S300Parser, S300Telegram
from pfd.drivers.serial_port import open_serial
from pfd.drivers.sleeper import WALL, Sleeper
from pfd.errors import DeviceConnectionError, DeviceTimeoutError
from pfd.log import get_logger

log = get_logger("s300")

SCAN_PERIOD_S = 0.04
"""The S300 scans (and counts scan numbers) every 40 ms."""
STALE_BACKLOG_BYTES = 1200
"""More than this waiting in the OS buffer after a read means the scans are getting old."""
STALE_QUIET_S = 1.0
"""A stale episode ends (and is logged as over) after this long without a stale read; so does an episode
of telegrams failing their CRC, after this long of clean ones."""
READ_POLL_S = 0.05
"""Longest a port read blocks, so the reader notices close() promptly."""
REOPEN_BACKOFF_S = (0.05, 1.0)
"""First and longest wait between attempts to reopen a vanished port."""
QUEUE_SCANS = 250
"""Scans kept for :meth:`S300Laser.read` (10 s); a reader further behind skips the oldest, counted."""
RATE_WINDOW_S = 2.0
"""Telegram rate in :meth:`S300Laser.health` is measured over this much recent time."""
FIT_SCANS = 250
"""Scans (10 s) a stamp window must span before the scanner's period is fitted instead of assumed."""


@dataclass(frozen=True, eq=False)
class S300Scan:
    """One scan in the scanner's frame: REP-103 angles (rad), ranges in metres (``inf`` where invalid).

    ``stamp`` estimates the host monotonic time at which the sweep started. Beam k was measured at
    ``stamp + k * time_increment`` for an upright scanner; an inverted one lists the beams against the
    sweep, which ``time_increment < 0`` says (then the last beam is measured first).
    """

    stamp: float
    received: float
    scan_number: int
    telegram_number: int
    field_id: int
    angles: NDArray[np.float64]
    angle_min: float
    angle_increment: float
    time_increment: float
    scan_time: float
    range_max: float
    ranges_m: NDArray[np.float64]
    intensities: NDArray[np.float32]
    protective: NDArray[np.bool_]
    warning: NDArray[np.bool_]
    lockout: bool
    standby: bool


@dataclass(frozen=True)
class S300Health:
    """What the driver has seen, for diagnostics and supervision."""

    connected: bool
    telegrams_per_s: float
    telegrams: int
    crc_failures: int
    bytes_received: int
    bytes_discarded: int
    resyncs: int
    dropped_scans: int
    """Scan numbers skipped on the line (the scanner's counter jumped, or telegrams were lost)."""
    repeated_scans: int
    foreign_blocks: int
    refused_fields: int
    skipped_by_reader: int
    """Scans :meth:`S300Laser.read` never returned because its caller fell more than the queue behind."""
    stale: bool
    """The last read left more than 1200 bytes waiting in the OS buffer."""
    stale_reads: int
    """Reads that left more than 1200 bytes waiting (scans delivered late, e.g. by a buffering adapter)."""
    backlog_bytes: int
    last_status: str
    """"ok", "lockout", "standby" or "none" (no scan yet)."""
    variant: str | None
    losses: int
    """Times the port vanished."""
    reconnects: int
    last_error: str


def scan_clock(latency_s: float) -> DeviceClock:
    """Scan starts from scan numbers: one count is one 40 ms scan."""
    return DeviceClock(latency_s, SCAN_PERIOD_S, SCAN_NUMBER_MODULO, FIT_SCANS)


class S300Laser:
    """The scanner on one port; opened exclusively, read by a thread, never written to."""

    def __init__(
        self, cfg: S300Config, *, clock: Callable[[], float] = time.monotonic, port: str | None = None, sleeper: Sleeper = WALL
    ) -> None:
        self.cfg = cfg
        self.port = port or cfg.port
        self._clock = clock
        self._sleeper = sleeper
        self._parser = S300Parser(strict=cfg.strict)
        self._scan_clock = scan_clock(cfg.latency_s)
        self._angles: dict[int, NDArray[np.float64]] = {}
        self._serial: serial.Serial | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._cond = threading.Condition()
        self._scans: deque[S300Scan] = deque(maxlen=QUEUE_SCANS)
        self._produced = 0
        self._cursor = 0
        self._skipped = 0
        self._arrivals: deque[float] = deque()
        self._callbacks: list[Callable[[S300Scan], None]] = []
        self._last_scan_number: int | None = None
        self._backlog = 0
        self._stale = False
        self._stale_reads = 0
        self._stale_episode: tuple[float, int] | None = None  # (last stale read, stale reads before the episode)
        self._crc_episode: tuple[float, int] | None = None  # (last CRC failure, CRC failures before the episode)
        self._losses = 0
        self._reconnects = 0
        self._error = ""
        self._connected = False

    # -- lifecycle --------------------------------------------------------------------------------

    def open(self) -> None:
        """Open the port (8N1, exclusive) and start the reader; raises DeviceConnectionError if it is missing."""
        if self._thread is not None:
            return
        self._serial = self._open_port()
        self._serial.reset_input_buffer()  # what the scanner sent before we listened is old: start with fresh scans
        self._connected = True
        self._closing.clear()
        self._thread = threading.Thread(target=self._run, name=f"s300-reader {self.port}", daemon=True)
        self._thread.start()
        log.info("S300 port opened", port=self.port, baud=self.cfg.baud)

    def close(self) -> None:
        """Stop the reader and release the port."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._closing.set()
        thread.join()
        with self._cond:
            self._connected = False
            self._cond.notify_all()

    def __enter__(self) -> S300Laser:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- consumers --------------------------------------------------------------------------------

    def read(self, timeout: float | None = None) -> S300Scan:
        """The next scan in order (every scan once), waiting at most ``timeout`` (default cfg.timeout_s).

        Raises DeviceTimeoutError when none arrives in time, DeviceConnectionError while the port is gone.
        """
        wait = self.cfg.timeout_s if timeout is None else timeout
        deadline = time.monotonic() + wait
        with self._cond:
            while self._produced <= self._cursor:
                if not self._connected:
                    raise self._connection_error()
                left = deadline - time.monotonic()
                if left <= 0:
                    raise self._timeout_error(wait)
                self._cond.wait(left)
            oldest = self._produced - len(self._scans)
            if self._cursor < oldest:
                self._skipped += oldest - self._cursor
                self._cursor = oldest
            scan = self._scans[self._cursor - oldest]
            self._cursor += 1
            return scan

    def read_latest(self, max_age: float | None = None) -> S300Scan | None:
        """The newest scan, or None if there is none or it started more than ``max_age`` s ago."""
        with self._cond:
            scan = self._scans[-1] if self._scans else None
        if scan is None or (max_age is not None and self._clock() - scan.stamp > max_age):
            return None
        return scan

    def scans(self, timeout: float | None = None) -> Iterator[S300Scan]:
        """Every scan in order until the driver is closed (timeouts and a lost port raise as in :meth:`read`)."""
        while self._thread is not None:
            try:
                yield self.read(timeout)
            except DeviceConnectionError:
                if self._thread is None:
                    return
                raise

    def add_callback(self, callback: Callable[[S300Scan], None]) -> Callable[[], None]:
        """Call ``callback(scan)`` from the reader thread for each new scan; returns a function that removes it.

        Keep callbacks short: the reader waits for them. An exception in one is logged and the reader goes on.
        """
        with self._cond:
            self._callbacks = [*self._callbacks, callback]

        def remove() -> None:
            with self._cond:
                self._callbacks = [c for c in self._callbacks if c is not callback]

        return remove

    def health(self) -> S300Health:
        c = self._parser.counters
        now = self._clock()
        with self._cond:
            recent = [t for t in self._arrivals if now - t <= RATE_WINDOW_S]
            last = self._scans[-1] if self._scans else None
            skipped = self._skipped
        rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 2 and recent[-1] > recent[0] else 0.0
        status = "none" if last is None else "standby" if last.standby else "lockout" if last.lockout else "ok"
        return S300Health(
            connected=self._connected,
            telegrams_per_s=rate,
            telegrams=c.telegrams,
            crc_failures=c.crc_failures,
            bytes_received=c.bytes_received,
            bytes_discarded=c.bytes_discarded,
            resyncs=c.resyncs,
            dropped_scans=c.scans_missed,
            repeated_scans=c.scans_repeated,
            foreign_blocks=c.foreign_blocks,
            refused_fields=c.refused_fields,
            skipped_by_reader=skipped,
            stale=self._stale,
            stale_reads=self._stale_reads,
            backlog_bytes=self._backlog,
            last_status=status,
            variant=self._parser.variant,
            losses=self._losses,
            reconnects=self._reconnects,
            last_error=self._error,
        )

    # -- reader thread ----------------------------------------------------------------------------

    def _open_port(self) -> serial.Serial:
        return open_serial(
            self.port, self.cfg.baud, timeout=READ_POLL_S, device="the S300 laser scanner", key="s300.port"
        )

    def _run(self) -> None:
        backoff = REOPEN_BACKOFF_S[0]
        while not self._closing.is_set():
            ser = self._serial
            if ser is None:
                if self._sleeper.wait(self._closing, backoff):
                    break
                try:
                    ser = self._open_port()
                except DeviceConnectionError:
                    backoff = min(2 * backoff, REOPEN_BACKOFF_S[1])
                    continue
                backoff = REOPEN_BACKOFF_S[0]
                self._reconnects += 1
                self._serial = ser
                with self._cond:
                    self._connected = True
                log.info("S300 port reopened", port=self.port, reconnects=self._reconnects, losses=self._losses)
            try:
                data = ser.read(max(1, ser.in_waiting))
                backlog = ser.in_waiting
            except (serial.SerialException, OSError) as exc:
                if self._closing.is_set():
                    break
                self._lost(ser, exc)
                continue
            if data:
                self._ingest(data, self._clock(), backlog)
        ser = self._serial
        self._serial = None
        if ser is not None:
            ser.close()

    def _lost(self, ser: serial.SerialBase, exc: Exception) -> None:
        """The port vanished: report it and let the loop reopen it."""
        self._losses += 1
        self._serial = None
        with contextlib.suppress(serial.SerialException, OSError):
            ser.close()
        with self._cond:
            self._connected = False
            self._error = str(exc)
            self._cond.notify_all()
        log.warning(
            "S300 port lost; reopening when it comes back: is the USB-RS422 adapter plugged in and the scanner powered?",
            port=self.port, error=str(exc), losses=self._losses,
        )  # fmt: skip

    def _ingest(self, data: bytes, arrival: float, backlog: int) -> None:
        self._backlog = backlog
        stale = backlog > STALE_BACKLOG_BYTES
        episode = self._stale_episode
        if stale:
            if episode is None:
                log.warning(
                    "S300 scans are getting stale: the reader is behind (a busy host?)", port=self.port, backlog_bytes=backlog
                )
            self._stale_episode = (arrival, self._stale_reads if episode is None else episode[1])
            self._stale_reads += 1
        elif episode is not None and arrival - episode[0] > STALE_QUIET_S:
            log.info("S300 reader caught up", port=self.port, stale_reads=self._stale_reads - episode[1])
            self._stale_episode = None
        self._stale = stale
        failures = self._parser.counters.crc_failures
        telegrams = self._parser.feed(data)
        self._watch_crc(arrival, failures)
        for telegram in telegrams:
            if telegram.scan_number == self._last_scan_number:
                continue  # the same scan again on the line: deliver each scan once
            self._last_scan_number = telegram.scan_number
            scan = self._scan(telegram, arrival)
            with self._cond:
                self._scans.append(scan)
                self._produced += 1
                self._arrivals.append(arrival)
                while self._arrivals and arrival - self._arrivals[0] > RATE_WINDOW_S:
                    self._arrivals.popleft()
                callbacks = self._callbacks
                self._cond.notify_all()
            for callback in callbacks:
                try:
                    callback(scan)
                except Exception as exc:  # a consumer's bug must not stop the reader
                    log.exception("S300 scan callback failed", error=str(exc))

    def _watch_crc(self, arrival: float, before: int) -> None:
        """Log an episode of telegrams failing their CRC once as it starts, and once as it ends."""
        failures = self._parser.counters.crc_failures
        episode = self._crc_episode
        if failures > before:
            if episode is None:
                log.warning(
                    "S300 telegrams failing their CRC: check the RS-422 cable and its termination, and that s300.baud is the scanner's",
                    port=self.port, baud=self.cfg.baud, crc_failures=failures,
                )  # fmt: skip
            self._crc_episode = (arrival, before if episode is None else episode[1])
        elif episode is not None and arrival - episode[0] > STALE_QUIET_S:
            log.info("S300 telegrams clean again", port=self.port, crc_failures=failures - episode[1])
            self._crc_episode = None

    def _scan(self, telegram: S300Telegram, arrival: float) -> S300Scan:
        """Convert units once, here: centimetres to metres, beam index to REP-103 radians."""
        cfg = self.cfg
        order = slice(None, None, -1) if cfg.inverted else slice(None)
        n = telegram.words.size
        ranges = telegram.distances_cm[order] / 100.0
        ranges[ranges > cfg.range_max] = np.inf
        ranges.setflags(write=False)
        step = cfg.sweep_time_s / max(n - 1, 1)
        return S300Scan(
            stamp=self._scan_clock.stamp(telegram.scan_number, arrival),
            received=arrival,
            scan_number=telegram.scan_number,
            telegram_number=telegram.telegram_number,
            field_id=telegram.field_id,
            angles=self._beam_angles(n),
            angle_min=math.radians(cfg.angle_min_deg),
            angle_increment=math.radians(cfg.angle_increment_deg),
            time_increment=-step if cfg.inverted else step,
            scan_time=SCAN_PERIOD_S,
            range_max=cfg.range_max,
            ranges_m=ranges,
            intensities=telegram.reflector[order].astype(np.float32),
            protective=telegram.protective[order],
            warning=telegram.warning[order],
            lockout=telegram.is_lockout,
            standby=telegram.is_standby,
        )

    def _beam_angles(self, n: int) -> NDArray[np.float64]:
        angles = self._angles.get(n)
        if angles is None:
            angles = np.radians(self.cfg.angle_min_deg + self.cfg.angle_increment_deg * np.arange(n))
            angles.setflags(write=False)
            self._angles[n] = angles
        return angles

    def _timeout_error(self, waited: float) -> DeviceTimeoutError:
        c = self._parser.counters
        return DeviceTimeoutError(
            f"no valid S300 telegram on {self.port} at {self.cfg.baud} baud for {waited:.2f} s "
            f"({c.bytes_received} bytes received, {c.crc_failures} CRC failures); is the scanner in continuous "
            "output at this baud? (set s300.baud to the rate configured in CDS)"
        )

    def _connection_error(self) -> DeviceConnectionError:
        if self._thread is None:
            return DeviceConnectionError(f"S300 driver on {self.port} is closed; open() it first")
        reason = f" ({self._error})" if self._error else ""
        return DeviceConnectionError(
            f"S300 port {self.port} is gone{reason}; is the USB-RS422 adapter plugged in? "
            "The driver reopens it when it comes back."
        )


class S300LaserScanner(LaserScanner):
    """The S300 behind the daemon's :class:`~pfd.drivers.interfaces.LaserScanner` interface."""

    def __init__(
        self, cfg: PfdConfig, *, clock: Callable[[], float] = time.monotonic, port: str | None = None, sleeper: Sleeper = WALL
    ) -> None:
        self.laser = S300Laser(cfg.s300, clock=clock, port=port, sleeper=sleeper)
        self._last: tuple[S300Scan, LaserScan] | None = None
        self._blind: dict[int, NDArray[np.float64]] = {}

    async def start(self) -> None:
        """Open the port and wait for the first scan, so a wrong port or baud stops the daemon at once."""
        await asyncio.to_thread(self.laser.open)
        try:
            await asyncio.to_thread(self.laser.read)
        except BaseException:
            await asyncio.to_thread(self.laser.close)
            raise

    async def stop(self) -> None:
        await asyncio.to_thread(self.laser.close)

    def latest(self) -> LaserScan | None:
        """The newest scan; in standby or lockout it carries that fault and every range is ``inf``."""
        scan = self.laser.read_latest()
        if scan is None:
            return None
        if self._last is not None and self._last[0] is scan:
            return self._last[1]
        fault = "lockout" if scan.lockout else "standby" if scan.standby else ""
        ranges = self._blind_ranges(scan.ranges_m.size) if fault else scan.ranges_m
        out = LaserScan(scan.stamp, scan.angles, ranges, scan.range_max, sequence=scan.scan_number, fault=fault)
        self._last = (scan, out)
        return out

    def health(self) -> S300Health:
        return self.laser.health()

    def _blind_ranges(self, n: int) -> NDArray[np.float64]:
        ranges = self._blind.get(n)
        if ranges is None:
            ranges = np.full(n, np.inf)
            ranges.setflags(write=False)
            self._blind[n] = ranges
        return ranges
