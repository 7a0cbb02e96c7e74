"""The Biclops as pfd's pan unit: a worker thread streams the requested rate and reads the angle back."""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pfd.config import PfdConfig
from pfd.drivers.biclops import Biclops
from pfd.drivers.biclops_axes import PAN
from pfd.drivers.interfaces import PanState, PanUnit
from pfd.drivers.sleeper import WALL, Sleeper
from pfd.errors import (
    ChecksumError,
    DeviceConnectionError,
    DeviceError,
    DeviceTimeoutError,
)
from pfd.log import get_logger

log = get_logger("biclops")

_BACKOFF_MIN_S = 0.1
_BACKOFF_MAX_S = 2.0
FAULT_CHECK_PERIOD_S = 0.2
"""The pan worker checks the unit for E-stop, auto-stop and a lost zero this often (s), not at every command."""
_LINK_ERRORS = (DeviceTimeoutError, DeviceConnectionError, ChecksumError)


@dataclass
class _Health:
    errors: Counter[str] = field(default_factory=Counter)
    recoveries: int = 0
    rehomes: int = 0
    last_error: str = ""
    connected: bool = False


class BiclopsPanUnit(PanUnit):
    """The Biclops as pfd's pan unit: a worker thread streams the requested rate and reads the angle back.

    Tilt is held at 0. Requests never block: :meth:`command_rate` stores the rate, :meth:`home` and
    :meth:`park` queue work for the worker. A park asked for before :meth:`stop` is finished there, waited
    for up to ``biclops.park_timeout_s``, before the axes are halted: stopping the worker at once would
    halt the axis wherever the park move had got to. On a fault the worker halts the axes if it can, stops
    publishing (readings go stale, which stops the robot), and reconnects and re-homes with backoff.
    """

    def __init__(
        self, cfg: PfdConfig, *, clock: Callable[[], float] = time.monotonic, port: str | None = None, sleeper: Sleeper = WALL
    ) -> None:
        self.device = Biclops(cfg.biclops, cfg.pan, port=port, clock=clock, sleeper=sleeper)
        self._sleeper = sleeper
        self._poll_s = 1.0 / cfg.biclops.poll_hz
        self._horizon_s = cfg.biclops.command_horizon_s
        self._max_rate = cfg.pan.max_rate
        self._clock = clock
        self._lock = threading.Lock()
        self._rate = 0.0
        self._parked = False
        self._park_on_stop = False
        self._aimed = -math.inf  # when the last rate command went out
        self._park_timeout_s = cfg.biclops.park_timeout_s
        self._requests: deque[str] = deque()
        self._latest: PanState | None = None
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._health = _Health()
        self._outage: set[str] = set()

    def state(self) -> PanState | None:
        return self._latest

    def command_rate(self, rate: float) -> None:
        rate = min(max(rate, -self._max_rate), self._max_rate) if math.isfinite(rate) else 0.0
        with self._lock:
            self._rate = rate
            self._parked = self._park_on_stop = False

    def home(self) -> None:
        self._requests.append("home")

    def park(self) -> None:
        with self._lock:
            self._park_on_stop = True
        self._requests.append("park")

    def health(self) -> dict[str, Any]:
        """Link counters, error counts by kind, recoveries and the last error, for diagnostics."""
        stats = self.device.link.stats
        return {
            "connected": self._health.connected,
            "transactions": stats.transactions,
            "retries": stats.retries,
            "resyncs": stats.resyncs,
            "timeouts": stats.timeouts,
            "checksum_errors": stats.checksum_errors,
            "device_errors": stats.device_errors,
            "last_transaction_s": stats.last_call_s,
            "call_times_s": dict(self.device.call_times),
            "errors": dict(self._health.errors),
            "recoveries": self._health.recoveries,
            "rehomes": self._health.rehomes,
            "last_error": self._health.last_error,
        }

    async def start(self) -> None:
        """Connect, configure and home (or restore) in a thread, take a first reading, then start the worker."""
        if self._thread is not None:
            return
        try:
            await asyncio.to_thread(self.device.prepare)
            angle, t = await asyncio.to_thread(self.device.read_pan)
            self._latest = PanState(t, angle, 0.0, homed=self.device.homed[PAN])  # a reading as soon as it is up
        except BaseException:
            await asyncio.to_thread(self.device.close)
            raise
        self._health.connected = True
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name="biclops-pan", daemon=True)
        self._thread.start()

    async def stop(self) -> None:
        """Stop the worker, finish a requested park, halt both axes, store the home state and close (once: a
        second stop does nothing)."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stopping.set()
        await asyncio.to_thread(thread.join)
        await asyncio.to_thread(self._shutdown)

    def _shutdown(self) -> None:
        dev = self.device
        try:
            if not dev.is_open:
                dev.open()
            if self._park_on_stop:
                self._park_and_wait()
            dev.halt()
            dev.wait_stopped()
            if all(dev.homed):
                dev.save_home()
        except DeviceError as exc:
            log.warning("biclops_stop_incomplete", error=str(exc))
        finally:
            dev.close()
            self._health.connected = False

    def _park_and_wait(self) -> None:
        """Move to the park angle and wait for it, bounded; a park that cannot finish is logged, then halted."""
        t0 = self._clock()
        try:
            self.device.move_to(0.0, 0.0, wait=True, timeout=self._park_timeout_s)
        except DeviceError as exc:
            angle = self._latest.angle if self._latest is not None else None
            log.warning(
                "biclops_park_incomplete", error=str(exc), timeout_s=self._park_timeout_s,
                last_angle_deg=None if angle is None else round(math.degrees(angle), 1),
            )  # fmt: skip
            return
        log.info("biclops_parked", seconds=round(self._clock() - t0, 2))

    # The worker.

    def _run(self) -> None:
        backoff = _BACKOFF_MIN_S
        up = True
        sent: float | None = None
        prev: PanState | None = None
        next_check = next_tick = self._clock()
        while not self._stopping.is_set():
            try:
                if not up:
                    if self.device.prepare(stored=False):  # the home file is stale once the pan has moved
                        self._health.rehomes += 1
                    self._recovered()
                    up, sent, prev, backoff = True, None, None, _BACKOFF_MIN_S
                sent = self._command(sent)
                angle, t = self.device.read_pan()
                rate = 0.0 if prev is None or t <= prev.t else (angle - prev.angle) / (t - prev.t)
                prev = self._latest = PanState(t, angle, rate, homed=self.device.homed[PAN])
                if self._clock() >= next_check:
                    self.device.check_faults()
                    next_check = self._clock() + FAULT_CHECK_PERIOD_S
            except Exception as exc:  # the worker must outlive any fault and leave the pan at rest
                self._fault(exc)
                up = False
                self._sleeper.wait(self._stopping, backoff)
                backoff = min(2 * backoff, _BACKOFF_MAX_S)
                continue
            next_tick += self._poll_s
            delay = next_tick - self._clock()
            if delay > 0:
                self._sleeper.wait(self._stopping, delay)
            else:
                next_tick = self._clock()

    def _command(self, sent: float | None) -> float | None:
        """Serve a queued request, then send the requested rate if it changed, or if it must be renewed: with
        a command horizon, a moving axis is re-aimed once half the horizon has passed since the last aim."""
        dev = self.device
        request = self._requests.popleft() if self._requests else None
        if request == "home":
            dev.home()
            sent = None
        elif request == "park":
            dev.move_to(0.0, 0.0)
            with self._lock:
                self._parked = True
            sent = None
        with self._lock:
            rate, parked = self._rate, self._parked
        renew = self._horizon_s > 0 and rate != 0.0 and self._clock() - self._aimed >= self._horizon_s / 2
        if parked or (rate == sent and not renew):
            return sent
        dev.set_velocity(rate, 0.0, checked=True)  # the loop runs check_faults itself
        self._aimed = self._clock()
        return rate

    def _fault(self, exc: Exception) -> None:
        """Count and log (once per kind and outage), halt if the link still carries it, drop a dead link."""
        kind = type(exc).__name__
        health = self._health
        health.errors[kind] += 1
        health.last_error = str(exc)
        first = kind not in self._outage
        self._outage.add(kind)
        if first and isinstance(exc, DeviceError):
            log.warning("biclops_fault", kind=kind, error=str(exc))
        elif first:
            log.exception("biclops_worker_error", kind=kind)
        dev = self.device
        try:
            if dev.is_open:
                dev.halt()
        except Exception as halt_exc:  # whatever happens, carry on recovering
            if first:
                log.warning(
                    "biclops_halt_failed",
                    error=str(halt_exc),
                    note="the pan stops at its pseudo-velocity target (soft limit or command horizon)",
                )
        if isinstance(exc, _LINK_ERRORS) or not isinstance(exc, DeviceError):
            dev.close()
            health.connected = False

    def _recovered(self) -> None:
        self._health.recoveries += 1
        self._health.connected = True
        log.info(
            "biclops_recovered",
            recoveries=self._health.recoveries,
            errors=dict(self._health.errors),
            rehomes=self._health.rehomes,
        )
        self._outage.clear()
