"""The Kinect v2 depth camera: libfreenect2 through pylibfreenect2 (``kinect2``), or recorded frames (``replay``).

Both backends are a frame source (:mod:`pfd.drivers.freenect2.sources`) under one worker thread. The thread
blocks in the source's wait (the libfreenect2 listener, or the replay schedule) with a timeout, stamps each
frame, and keeps the newest frames. Frames are stamped with
the time of their exposure: the device's own timestamps (0.125 ms ticks) mapped to the host's monotonic
clock with an offset and drift estimate, less ``kinect.latency_s`` (:mod:`pfd.drivers.device_clock`), so
the depth pipeline's and USB's delay does not place people where they were a frame ago. The control loop
takes :meth:`KinectCamera.latest` (never blocking) and judges its age; diagnostics take every frame in order
with :meth:`KinectCamera.read`.

A stream that goes silent after frames were flowing (repeated timeouts) counts as a disconnect: it is
logged once, the device is closed, and the worker reopens it with a growing backoff until it is back.

Time comes from ``clock`` and the worker's own waits (reopen backoff, a replay's schedule) go through
``sleeper`` (:mod:`pfd.drivers.sleeper`), so that a test can run the worker on a virtual clock with the
fake binding's frame waits on the same clock (:mod:`pfd.sim_drivers.virtual_clock`).
"""

from __future__ import annotations

import asyncio
import functools
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pfd.config import PfdConfig
from pfd.drivers.device_clock import DeviceClock
from pfd.core.readings import CameraIntrinsics, DepthFrame
from pfd.drivers.interfaces import DepthCamera
from pfd.drivers.sleeper import WALL, Sleeper
from pfd.drivers.freenect2.sources import (
    EndOfReplay,
    FrameSource,
    Kinect2Source,
    KinectDependencyError,
    KinectDisconnectedError,
    KinectNotFoundError,
    KinectPipelineError,
    RawFrame,
    ReplaySource,
)
from pfd.errors import (
    ConfigError,
    DeviceConnectionError,
    DeviceError,
    DeviceTimeoutError,
)
from pfd.log import get_logger

__all__ = [
    "KinectCamera",
    "KinectDependencyError",
    "KinectDisconnectedError",
    "KinectFrame",
    "KinectHealth",
    "KinectNotFoundError",
    "KinectPipelineError",
    "SequenceTracker",
]

log = get_logger("kinect")

TIMESTAMP_UNIT_S = 0.000125
"""libfreenect2 frame timestamps count 0.125 ms (266 per frame at 30 Hz, 533 at 15 Hz)."""
DISCONNECT_AFTER_TIMEOUTS = 3
"""This many timeouts in a row, after frames were flowing, mean the camera is gone: close and reopen it."""
STARTUP_TIMEOUTS = 10
"""... and this many when no frame has come since the device was opened (it may be slow to start)."""
REOPEN_BACKOFF_S = (0.1, 2.0)
"""First and longest wait between attempts to reopen a lost camera."""
QUEUE_FRAMES = 30
"""Frames kept for :meth:`KinectCamera.read` (1 s at 30 Hz); a reader further behind skips the oldest, counted."""
RATE_WINDOW_S = 2.0
"""The frame rate in :meth:`KinectCamera.health` is measured over this much recent time."""
TIMESTAMP_MODULO = 2**32
"""libfreenect2's frame timestamps are 32-bit."""
FIT_TICKS = 80_000
"""Device ticks (10 s) the stamp window must span before the device clock's drift is fitted."""
LAG_FRAMES = 90
"""Frames (3 s) over which health reports the arrival lag and its jitter."""


@dataclass(frozen=True)
class KinectFrame(DepthFrame):
    """A depth frame with the sensor's own time (s, from its timestamp; None for replays).

    ``t`` is the exposure on the host's monotonic clock, from the device's timestamp (a replay's: its
    arrival less kinect.latency_s); ``received`` is when the frame arrived.
    """

    device_time_s: float | None = None
    received: float | None = None


@dataclass(frozen=True)
class KinectHealth:
    """What the driver has seen, for diagnostics and supervision."""

    backend: str
    connected: bool
    pipeline: str
    serial: str
    frames: int
    fps: float
    dropped_frames: int
    """Sequence numbers the camera skipped (frames lost in the library or on USB)."""
    repeated_frames: int
    """Frames delivered twice (same sequence and timestamp), passed on once."""
    timeouts: int
    disconnects: int
    reconnects: int
    skipped_by_reader: int
    """Frames :meth:`KinectCamera.read` never returned because its caller fell more than the queue behind."""
    frame_interval_ms: float | None
    """Sensor frame period from the device timestamps: about 33.3 ms at 30 Hz, 66.6 ms in dark scenes."""
    latency_ms: float | None
    """Median time from exposure to arrival over the last frames: kinect.latency_s plus the delay beyond it."""
    arrival_jitter_ms: float | None
    """Spread (standard deviation) of that time: how unevenly frames are delivered."""
    valid_fraction: float | None
    """Share of pixels with depth in the newest frame."""
    ended: bool
    """A replay without looping has played its last frame."""
    last_error: str


class SequenceTracker:
    """Counts frames the sensor skipped (sequence gaps) and delivered twice, and the sensor's frame period."""

    def __init__(self) -> None:
        self.dropped = 0
        self.repeated = 0
        self.period_ticks: float | None = None
        self._last: tuple[int, int | None] | None = None

    def observe(self, sequence: int, ticks: int | None) -> bool:
        """Account for one frame; False for a repeat of the previous one (pass it on no further)."""
        last = self._last
        if last is not None:
            step = sequence - last[0]
            if step == 0 or (ticks is not None and ticks == last[1]):
                self.repeated += 1
                return False
            if step > 0:  # a smaller number is a restarted device: a new count, not a gap
                self.dropped += step - 1
                if ticks is not None and last[1] is not None and ticks > last[1]:
                    self.period_ticks = (ticks - last[1]) / step
        self._last = (sequence, ticks)
        return True


# --- The driver ------------------------------------------------------------------------------------


class KinectCamera(DepthCamera):
    """The configured depth camera behind pfd's :class:`~pfd.drivers.interfaces.DepthCamera` interface."""

    def __init__(self, cfg: PfdConfig, *, clock: Callable[[], float] = time.monotonic, sleeper: Sleeper = WALL) -> None:
        self.cfg = cfg.kinect
        self.backend = cfg.kinect.backend
        self._clock = clock
        self._sleeper = sleeper
        self._source: FrameSource | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._cond = threading.Condition()
        self._frames: deque[KinectFrame] = deque(maxlen=QUEUE_FRAMES)
        self._latest: KinectFrame | None = None
        self._produced = 0
        self._cursor = 0
        self._skipped = 0
        self._arrivals: deque[float] = deque()
        self._sequences = SequenceTracker()
        self._device_clock = self._new_clock()
        self._lags: deque[float] = deque(maxlen=LAG_FRAMES)
        self._valid_fraction: float | None = None
        self._timeouts = 0
        self._consecutive = 0
        self._flowing = False
        self._disconnects = 0
        self._reconnects = 0
        self._connected = False
        self._ended = False
        self._error = ""
        self._outage: set[str] = set()
        self.intrinsics: CameraIntrinsics | None = None
        self.pipeline = ""
        self.serial = ""

    # -- lifecycle ------------------------------------------------------------------------------

    def open(self) -> None:
        """Open the source (raising its typed error: missing binding, no device, pipeline, replay path) and start."""
        if self._thread is not None:
            return
        self._stopping.clear()
        source = self._new_source()
        source.open()
        self._adopt(source)
        self._ended = False
        self._thread = threading.Thread(target=self._run, name=f"kinect-{self.backend}", daemon=True)
        self._thread.start()
        log.info("kinect_opened", backend=self.backend, serial=self.serial, pipeline=self.pipeline, replay=self.cfg.replay_path or None)

    def close(self) -> None:
        """Stop the worker, which stops the stream and closes the device (a second close does nothing)."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stopping.set()
        thread.join()
        with self._cond:
            self._connected = False
            self._cond.notify_all()

    async def start(self) -> None:
        await asyncio.to_thread(self.open)

    async def stop(self) -> None:
        await asyncio.to_thread(self.close)

    def __enter__(self) -> KinectCamera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- consumers ------------------------------------------------------------------------------

    def latest(self) -> KinectFrame | None:
        """The newest frame, or None before the first; never blocks."""
        return self._latest

    def read(self, timeout: float | None = None) -> KinectFrame:
        """The next frame in order (each once), waiting at most ``timeout`` (default kinect.timeout_s).

        Raises DeviceTimeoutError when none comes in time, and DeviceConnectionError while the camera is
        lost, closed, or a replay has ended. The timeout is on the camera's clock, which the reader never
        moves: the worker wakes it at every frame and timeout (on a virtual clock, whenever time has passed),
        and it looks at the clock again once what is left of the timeout has passed on the wall (while the
        worker sits in the library's wait).
        """
        wait = self.cfg.timeout_s if timeout is None else timeout
        deadline = self._clock() + wait
        with self._cond:
            while self._produced <= self._cursor:
                if self._thread is None:
                    raise DeviceConnectionError(f"the {self.backend} camera is closed; open() it first")
                if self._ended:
                    raise DeviceConnectionError(
                        f"the replay of {self.cfg.replay_path} ended after {self._produced} frames (kinect.replay_loop is false)"
                    )
                if not self._connected:
                    raise KinectDisconnectedError(self._error or f"the {self.backend} camera is lost; it is being reopened")
                left = deadline - self._clock()
                if left <= 0:
                    raise DeviceTimeoutError(self._timeout_message(wait))
                self._cond.wait(left)
            oldest = self._produced - len(self._frames)
            if self._cursor < oldest:
                self._skipped += oldest - self._cursor
                self._cursor = oldest
            frame = self._frames[self._cursor - oldest]
            self._cursor += 1
            return frame

    def health(self) -> KinectHealth:
        now = self._clock()
        with self._cond:
            recent = [t for t in self._arrivals if now - t <= RATE_WINDOW_S]
            produced, skipped, connected = self._produced, self._skipped, self._connected
        fps = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 2 and recent[-1] > recent[0] else 0.0
        period = self._sequences.period_ticks
        with self._cond:
            lags = np.array(self._lags)
        return KinectHealth(
            backend=self.backend,
            connected=connected,
            pipeline=self.pipeline,
            serial=self.serial,
            frames=produced,
            fps=fps,
            dropped_frames=self._sequences.dropped,
            repeated_frames=self._sequences.repeated,
            timeouts=self._timeouts,
            disconnects=self._disconnects,
            reconnects=self._reconnects,
            skipped_by_reader=skipped,
            frame_interval_ms=None if period is None else period * TIMESTAMP_UNIT_S * 1000.0,
            latency_ms=None if not lags.size else (self.cfg.latency_s + float(np.median(lags))) * 1000.0,
            arrival_jitter_ms=None if lags.size < 2 else float(np.std(lags)) * 1000.0,
            valid_fraction=self._valid_fraction,
            ended=self._ended,
            last_error=self._error,
        )

    # -- worker thread --------------------------------------------------------------------------

    def _new_source(self) -> FrameSource:
        if self.backend == "replay":
            return ReplaySource(self.cfg, self._clock, functools.partial(self._sleeper.wait, self._stopping))
        return Kinect2Source(self.cfg)

    def _new_clock(self) -> DeviceClock:
        return DeviceClock(self.cfg.latency_s, TIMESTAMP_UNIT_S, TIMESTAMP_MODULO, FIT_TICKS)

    def _adopt(self, source: FrameSource) -> None:
        with self._cond:
            self._source = source
            self._connected = True
        self._device_clock = self._new_clock()  # a reopened device starts its clock again
        self._flowing = False
        self._consecutive = 0
        self.intrinsics, self.pipeline, self.serial = source.intrinsics, source.pipeline, source.serial

    def _run(self) -> None:
        backoff = REOPEN_BACKOFF_S[0]
        while not self._stopping.is_set():
            source = self._source
            if source is None:
                if self._sleeper.wait(self._stopping, backoff):
                    break
                if not self._reopen():
                    backoff = min(2 * backoff, REOPEN_BACKOFF_S[1])
                    continue
                backoff = REOPEN_BACKOFF_S[0]
                source = self._source
                assert source is not None
            try:
                raw = source.wait(self.cfg.timeout_s)
            except EndOfReplay:
                self._finish()
                break
            except Exception as exc:  # whatever the binding raises, the worker recovers
                if not self._stopping.is_set():
                    self._lost(exc)
                continue
            if raw is not None:
                self._publish(raw)
            elif not self._stopping.is_set():
                self._timed_out()
        source, self._source = self._source, None
        if source is not None:
            source.close()

    def _reopen(self) -> bool:
        source = self._new_source()
        try:
            source.open()
        except Exception as exc:  # not back yet (or a new fault): try again later
            self._note(exc)
            source.close()
            return False
        self._adopt(source)
        self._reconnects += 1
        log.debug("kinect_reopened", backend=self.backend, serial=self.serial, reconnects=self._reconnects)
        return True

    def _publish(self, raw: RawFrame) -> None:
        arrival = self._clock()
        self._consecutive = 0
        if not self._sequences.observe(raw.sequence, raw.ticks):
            return
        self._flowing = True
        if self._outage:  # recovered once frames flow again, not when the device merely reopens
            log.info(
                "kinect_recovered", backend=self.backend, serial=self.serial, reconnects=self._reconnects,
                disconnects=self._disconnects, timeouts=self._timeouts, dropped_frames=self._sequences.dropped,
            )  # fmt: skip
            self._outage.clear()
        depth = raw.depth_m
        depth.setflags(write=False)
        self._valid_fraction = 1.0 - float(np.count_nonzero(np.isnan(depth))) / max(1, depth.size)
        assert self.intrinsics is not None
        if raw.ticks is None:
            exposure, lag = arrival - self.cfg.latency_s, None
        else:
            exposure = self._device_clock.stamp(raw.ticks, arrival)
            lag = self._device_clock.lag
        frame = KinectFrame(
            t=exposure,
            depth_m=depth,
            intrinsics=self.intrinsics,
            sequence=raw.sequence,
            source=self.backend,
            device_time_s=None if raw.ticks is None else raw.ticks * TIMESTAMP_UNIT_S,
            received=arrival,
        )
        with self._cond:
            self._frames.append(frame)
            self._produced += 1
            self._latest = frame
            self._arrivals.append(arrival)
            if lag is not None:
                self._lags.append(lag)
            while self._arrivals and arrival - self._arrivals[0] > RATE_WINDOW_S:
                self._arrivals.popleft()
            self._cond.notify_all()

    def _timed_out(self) -> None:
        with self._cond:
            self._timeouts += 1
            self._cond.notify_all()  # a reader whose deadline has passed on the camera's clock gives up now
        self._consecutive += 1
        if self._consecutive == 1:
            self._note(DeviceTimeoutError(self._timeout_message(self.cfg.timeout_s)))
        limit = DISCONNECT_AFTER_TIMEOUTS if self._flowing else STARTUP_TIMEOUTS
        if self._consecutive >= limit:
            what = "stopped sending frames" if self._flowing else "never sent a frame after opening"
            self._lost(
                KinectDisconnectedError(
                    f"the {self.backend} camera {self.serial} {what} ({self._consecutive} timeouts of "
                    f"{self.cfg.timeout_s:.2f} s in a row); is its USB cable or power supply loose? It is reopened when it is back"
                )
            )

    def _lost(self, exc: BaseException) -> None:
        """Close the source and let the worker reopen it."""
        self._note(exc)
        source, self._source = self._source, None
        if source is not None:
            source.close()
        with self._cond:
            self._connected = False
            self._disconnects += 1
            self._cond.notify_all()

    def _finish(self) -> None:
        with self._cond:
            self._ended = True
            self._connected = False
            self._cond.notify_all()
        log.info("kinect_replay_ended", replay=self.cfg.replay_path, frames=self._produced)

    def _note(self, exc: BaseException) -> None:
        """Remember the error; log it once per kind until the camera has recovered."""
        self._error = str(exc)
        kind = type(exc).__name__
        if kind in self._outage:
            return
        self._outage.add(kind)
        if isinstance(exc, (DeviceError, ConfigError)):
            log.warning("kinect_fault", backend=self.backend, kind=kind, error=str(exc))
        else:
            log.error("kinect_worker_error", backend=self.backend, kind=kind, error=str(exc))

    def _timeout_message(self, waited: float) -> str:
        if self.backend == "replay":
            return f"no replayed depth frame within {waited:.2f} s (kinect.replay_rate_hz = {self.cfg.replay_rate_hz})"
        return (
            f"no depth frame from the Kinect v2 {self.serial} ({self.pipeline} pipeline) within {waited:.2f} s; is it "
            "powered by its own supply and on a USB 3 port? The cpu pipeline is slow: raise kinect.timeout_s or use cl or cuda"
        )
