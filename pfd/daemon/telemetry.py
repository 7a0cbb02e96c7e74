"""MCAP telemetry: every control tick's readings and decisions, for Foxglove and for `pfd replay`.

The loop calls :meth:`TelemetryWriter.write_tick` once per tick. That call only hands the tick's
(immutable) readings and outputs to a writer thread through a bounded queue: building a 541-beam scan and a
depth image into messages, compressing chunks and writing the disk take milliseconds, which the loop cannot
spend. When the queue is full the tick is dropped and counted, never waited for; the next tick written
then repeats the scan and frame it refers to, so the file stays consistent.

Each tick writes what changed (a new scan, a new frame with its detections and, at a reduced rate, its
depth image), the tick itself, the transforms and, when the person or the path moved, the scene. The
writer thread ends the chunk and flushes it to the disk every ``flush_interval_s``, so a killed process
leaves a file readable up to that point, and starts a new file past ``rotate_mb``; every file starts with
the readings its first tick refers to, so each one replays on its own.

Messages are made by :mod:`pfd.formats.mcap_messages` (Foxglove's protobuf schemas through foxglove-sdk,
and pfd's own JSON ones) and logged to foxglove-sdk channels in a context of the recording's own; its sinks
are the current file (foxglove-sdk's MCAP writer) and the live view, so both get the same messages, encoded
once. Log times are the wall-clock time of the first tick plus the loop time elapsed since, so Foxglove shows
real dates; the loop time ``t`` is in pfd's messages as well.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from types import MappingProxyType
from typing import Any

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from pfd import __version__
from pfd.config import PfdConfig, TelemetryConfig, render_toml
from pfd.daemon.live_view import LiveView
from pfd.formats.mcap_messages import (
    LOG_LEVELS,
    METADATA_NAME,
    TOPIC_TRUTH,
    Encoder,
    Epoch,
    Message,
    event_messages,
    open_channels,
    truth_message,
)
from pfd.errors import ConfigError
from pfd.geometry import Pose2D
from pfd.log import get_logger
from pfd.pipeline import TickInputs, TickOutputs

log = get_logger("telemetry")


QUEUE_SECONDS = 2.0
"""The writer thread may fall this far behind the loop before ticks are dropped."""

_COMPRESSION = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}
_MAX_CHUNK = 1 << 20
_MIN_CHUNK = 4096
_CLOSE_TIMEOUT_S = 10.0

@dataclass(frozen=True)
class TelemetryStats:
    """Counters of a recording."""

    ticks: int = 0  # ticks handed to the writer thread
    messages: int = 0  # messages written to files
    bytes: int = 0  # bytes written to files, all files together
    files: int = 0  # files started
    flushes: int = 0  # chunks ended and flushed to the disk
    flushed_ticks: int = 0  # ticks on the disk as of the last flush
    dropped: int = 0  # ticks the writer was too far behind for, and anything lost to a bad value or a failed disk
    error: str = ""  # why the recording stopped, if it did


class _NoFiles:
    """Where messages go when only the live view wants them: nowhere on the disk."""

    paths: list[Path] = []
    closed_bytes = size = 0
    rotate_bytes = math.inf

    def flush(self) -> None:
        pass

    def close_current(self) -> None:
        pass

    def open_next(self) -> None:
        """Never called: with rotate_bytes infinite there is never a next file."""


RECORDING_MODE = 0o640
FOLDER_MODE = 0o750
"""Recordings hold depth images of people: readable by their owner and group (pfd's, on the robot) only,
whatever the umask of whoever started the run."""


def _make_private_folder(directory: Path) -> None:
    """``directory`` and the parents pfd creates for it, 0750; an existing one is left as its owner set it."""
    missing = [d for d in (directory, *directory.parents) if not d.exists()]
    for d in reversed(missing):
        try:
            d.mkdir(mode=FOLDER_MODE)
        except FileExistsError:  # made meanwhile by someone else: theirs
            continue
        os.chmod(d, FOLDER_MODE)  # mkdir's mode goes through the umask


def _sdk_io(step: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """A foxglove-sdk MCAP call; the SDK reports a failed write of the file as a RuntimeError: an OSError here,
    which stops the recording (and never the loop)."""
    try:
        return step(*args, **kwargs)
    except RuntimeError as exc:
        raise OSError(str(exc).removeprefix("FoxgloveError: ")) from exc


class _Files:
    """The files of one recording: named, opened, flushed, rotated and closed on the writer thread; each is a
    foxglove-sdk MCAP writer on the recording's context while it is the current one."""

    def __init__(self, directory: Path, tel: TelemetryConfig, metadata: dict[str, str], start: float, context: Any) -> None:
        self.directory = directory
        self._context = context
        self._stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(start))
        self._metadata = metadata
        self._compression = _COMPRESSION[tel.compression]
        self.rotate_bytes = int(tel.rotate_mb * (1 << 20))
        self._chunk_size = max(_MIN_CHUNK, min(_MAX_CHUNK, self.rotate_bytes // 8))
        self.paths: list[Path] = []
        self.closed_bytes = 0
        self._name_index = 0
        self._fd: int | None = None  # pfd's own descriptor of the current file: its mode, size and fsync
        self._writer: Any = None

    def open_next(self) -> None:
        """Start the next file; its header and metadata reach the disk at once.

        pfd creates the file (exclusively, not through a symlink, 0640 whatever the umask: a recording holds
        depth images of people) and the SDK's writer opens that very file again through /proc/self/fd, not
        by a name someone could have swapped meanwhile: its writes then never come back to Python, where
        they would hold the interpreter the loop runs in."""
        while True:
            path = self.directory / f"pfd-{self._stamp}-{self._name_index:03d}.mcap"
            self._name_index += 1
            try:
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, RECORDING_MODE)
            except FileExistsError:  # a run started in the same second: keep its files
                continue
            break
        try:
            os.fchmod(fd, RECORDING_MODE)
            options = MCAPWriteOptions(compression=self._compression, chunk_size=self._chunk_size, profile="", compression_threads=0)
            writer = _sdk_io(foxglove.open_mcap, f"/proc/self/fd/{fd}", allow_overwrite=True, context=self._context, writer_options=options)
            _sdk_io(writer.write_metadata, METADATA_NAME, {**self._metadata, "part": str(len(self.paths))})
            _sdk_io(writer.flush)
        except BaseException:
            os.close(fd)
            raise
        self._fd, self._writer = fd, writer
        self.paths.append(path)

    @property
    def size(self) -> int:
        """Bytes of the current file written so far (the chunk being built is not counted)."""
        return os.fstat(self._fd).st_size if self._fd is not None else 0

    def flush(self) -> None:
        """End the chunk and push it through the OS to the disk."""
        if self._writer is not None and self._fd is not None:
            _sdk_io(self._writer.flush)
            os.fsync(self._fd)

    def close_current(self) -> None:
        """Write the summary and footer, and close the file."""
        if self._writer is None or self._fd is None:
            return
        fd, writer = self._fd, self._writer
        self._fd = self._writer = None
        try:
            _sdk_io(writer.close)
            os.fsync(fd)
            self.closed_bytes += os.fstat(fd).st_size
        finally:
            os.close(fd)


@dataclass(frozen=True)
class _TickJob:
    inp: TickInputs
    out: TickOutputs
    dropped_before: int  # ticks lost just before this one


@dataclass(frozen=True)
class _Encoded:
    messages: list[Message]


@dataclass(frozen=True)
class _FlushRequest:
    done: threading.Event


_Job = _TickJob | _Encoded | _FlushRequest | None  # None stops the writer thread


class TelemetryWriter:
    """Records a run as MCAP files in ``directory`` (default ``cfg.telemetry.directory``).

    ``meta`` adds entries to the metadata record (the course of a simulated run, ...). ``wall_clock``
    dates the recording; ``clock`` (host monotonic time) paces the flushes. The directory is created if
    missing; one that cannot be written raises :class:`ConfigError` naming ``telemetry.directory``.
    """

    def __init__(
        self,
        cfg: PfdConfig,
        directory: Path | str | None = None,
        *,
        meta: Mapping[str, str] = MappingProxyType({}),
        wall_clock: Callable[[], float] = time.time,
        clock: Callable[[], float] = time.monotonic,
        files: bool = True,
        live: bool = False,
    ) -> None:
        """``files`` False writes nothing to the disk (for ``live`` alone); ``live`` serves every message to
        Foxglove as well (:class:`pfd.daemon.live_view.LiveView`)."""
        tel = cfg.telemetry
        self._clock = clock
        self._flush_interval = tel.flush_interval_s
        self._epoch = Epoch(wall_clock)
        start = wall_clock()
        metadata = {
            "pfd_version": __version__,
            "config": render_toml(cfg),
            "start_time": datetime.fromtimestamp(start, tz=timezone.utc).isoformat(timespec="milliseconds"),
            "run_id": uuid.uuid4().hex,
        }
        clash = sorted(set(meta) & (set(metadata) | {"part"}))
        if clash:
            raise ValueError(f"metadata keys {clash} are pfd's own")
        directory = Path(directory if directory is not None else tel.directory)
        self._context = foxglove.Context()  # the recording's own: its sinks get these channels and no others
        self._live = LiveView(cfg, self._context) if live else None
        self._channels = open_channels(self._context)
        self._files: _Files | _NoFiles = _Files(directory, tel, {**metadata, **meta}, start, self._context) if files else _NoFiles()
        try:
            if isinstance(self._files, _Files):
                _make_private_folder(directory)
                self._files.open_next()
        except OSError as exc:
            if self._live is not None:
                self._live.close()
            raise ConfigError(str(directory), "telemetry.directory", f"cannot write recordings there ({exc.strerror or exc})") from None
        self._encoder = Encoder(cfg, self._epoch.ns)
        # A C-level queue: putting never waits on a lock the writer thread could be holding.
        self._queue: queue.SimpleQueue[_Job] = queue.SimpleQueue()
        self._capacity = max(4, math.ceil(QUEUE_SECONDS * cfg.loop.rate_hz))  # tick jobs waiting at most
        self._closed = False
        self._unreported_drops = 0
        # Counters, each written by one thread only: the loop's ...
        self._ticks = 0
        self._dropped = 0
        # ... and the writer thread's.
        self._ticks_taken = 0
        self._messages = 0
        self._flushes = 0
        self._ticks_written = 0
        self._flushed_ticks = 0
        self._discarded = 0
        self._bytes = 0
        self._error = ""
        self._thread = threading.Thread(target=self._run, name="pfd-telemetry", daemon=True)
        self._thread.start()
        if self._files.paths:
            log.info("recording", file=str(self._files.paths[0]))

    # --- the caller's side ------------------------------------------------------------------

    def write_tick(self, inp: TickInputs, out: TickOutputs) -> None:
        """Record one tick (from the loop's thread); never blocks: with the writer too far behind, the tick is
        dropped and counted."""
        if self._closed:
            return
        self._epoch.start(inp.t)
        if self._ticks - self._ticks_taken >= self._capacity:
            self._dropped += 1
            if self._unreported_drops == 0:
                log.warning("telemetry falling behind; dropping ticks", dropped=self._dropped)
            self._unreported_drops += 1
            return
        self._queue.put(_TickJob(inp, out, self._unreported_drops))
        self._ticks += 1
        self._unreported_drops = 0

    def write_event(self, t: float, level: str, message: str, **fields: Any) -> None:
        """Record a daemon event (``level``: debug, info, warning, error or fatal) at loop time ``t``."""
        if level not in LOG_LEVELS:
            raise ValueError(f"unknown log level {level!r}; use one of {', '.join(LOG_LEVELS)}")
        if self._closed:
            return
        self._epoch.start(t)
        ns = self._epoch.ns(t)
        self._queue.put(_Encoded(event_messages(ns, t, level, message, fields)))

    def write_truth(self, t: float, robot: Pose2D, person_xy: Any) -> None:
        """Record the ground truth of a simulated run at loop time ``t`` (``person_xy`` None: no person)."""
        if self._closed:
            return
        self._epoch.start(t)
        ns = self._epoch.ns(t)
        self._queue.put(_Encoded([(TOPIC_TRUTH, ns, truth_message(ns, t, robot, person_xy))]))

    def flush(self, timeout: float = _CLOSE_TIMEOUT_S) -> None:
        """Wait until everything recorded so far is on the disk (not for the loop: the writer flushes by itself)."""
        if self._closed:
            return
        done = threading.Event()
        self._queue.put(_FlushRequest(done))
        if not done.wait(timeout):
            log.warning("telemetry writer not responding; flush not confirmed")

    def close(self) -> None:
        """Write what is queued, finish the file (summary and footer) and stop the writer thread. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join(_CLOSE_TIMEOUT_S)
        if self._thread.is_alive():
            log.error("telemetry writer not responding; the recording ends without its footer", file=str(self.files[-1]))

    def __enter__(self) -> TelemetryWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def files(self) -> list[Path]:
        """The files of this recording, in order."""
        return list(self._files.paths)

    @property
    def live(self) -> LiveView | None:
        """The live view it feeds, if any."""
        return self._live

    @property
    def stats(self) -> TelemetryStats:
        return TelemetryStats(
            ticks=self._ticks,
            messages=self._messages,
            bytes=self._bytes,
            files=len(self._files.paths),
            flushes=self._flushes,
            flushed_ticks=self._flushed_ticks,
            dropped=self._dropped + self._discarded,
            error=self._error,
        )

    # --- the writer thread ------------------------------------------------------------------

    def _run(self) -> None:
        next_flush = self._clock() + self._flush_interval
        dirty = False  # messages written since the last flush
        while True:
            timeout = max(0.0, next_flush - self._clock()) if dirty else None
            try:
                job = self._queue.get(timeout=timeout)
            except queue.Empty:
                job = _FlushRequest(threading.Event())  # the interval is up and the loop sent nothing new
            if job is None:
                break
            if isinstance(job, _TickJob):
                self._ticks_taken += 1
            if isinstance(job, _FlushRequest):
                flush_now = True
            elif self._error:
                self._discarded += 1
                continue
            else:
                dirty |= self._guarded(self._handle, job)
                flush_now = self._clock() >= next_flush
            if flush_now:
                if dirty:
                    self._guarded(self._flush)
                dirty = False
                next_flush = self._clock() + self._flush_interval
            if isinstance(job, _FlushRequest):
                job.done.set()
        if self._live is not None:
            with contextlib.suppress(Exception):
                self._live.close()
        if not self._error:
            self._guarded(self._files.close_current)
        self._bytes = self._files.closed_bytes + self._files.size

    def _guarded(self, step: Callable[..., None], *args: Any) -> bool:
        """Run a step; a failed disk stops the recording (never the loop), a bad tick is skipped."""
        try:
            step(*args)
        except OSError as exc:
            self._error = f"{self._files.paths[-1]}: {exc}"
            self._discarded += 1
            log.error("telemetry stopped: cannot write the recording", error=self._error)
            with contextlib.suppress(OSError):
                self._files.close_current()
            return False
        except Exception:
            self._discarded += 1
            self._encoder.resend = True
            if self._discarded == 1:
                log.exception("telemetry could not record a tick; it is skipped")
            return False
        return True

    def _handle(self, job: _Job) -> None:
        if isinstance(job, _TickJob):
            if job.dropped_before:
                self._encoder.resend = True
                ns = self._epoch.ns(job.inp.t)
                text = "telemetry dropped ticks: the disk could not keep up"
                self._write(event_messages(ns, job.inp.t, "warning", text, {"dropped": job.dropped_before}))
            self._write(self._encoder.tick(job.inp, job.out))
            self._ticks_written += 1
            if self._files.size >= self._files.rotate_bytes:
                self._rotate()
        elif isinstance(job, _Encoded):
            self._write(job.messages)

    def _write(self, messages: list[Message]) -> None:
        """Log each message once: the SDK encodes it and hands it to every sink (the file, the live view)."""
        channels = self._channels
        for topic, ns, message in messages:
            channels[topic].log(message, log_time=ns)
        self._messages += len(messages)
        self._bytes = self._files.closed_bytes + self._files.size

    def _flush(self) -> None:
        self._files.flush()
        self._flushes += 1
        self._flushed_ticks = self._ticks_written
        self._bytes = self._files.closed_bytes + self._files.size

    def _rotate(self) -> None:
        self._files.close_current()
        self._flushes += 1
        self._flushed_ticks = self._ticks_written
        self._files.open_next()
        self._encoder.resend = True
        log.info("recording continues in a new file", file=str(self._files.paths[-1]))


def open_telemetry(cfg: PfdConfig, directory: Path | str | None = None, *, meta: Mapping[str, str] = MappingProxyType({})) -> TelemetryWriter | None:
    """The telemetry the configuration asks for: a recording (telemetry.record), the live view (telemetry.live),
    both, or None."""
    tel = cfg.telemetry
    if not (tel.record or tel.live):
        return None
    return TelemetryWriter(cfg, directory, meta=meta, files=tel.record, live=tel.live)
