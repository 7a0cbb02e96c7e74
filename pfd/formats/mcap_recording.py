"""Reading pfd's MCAP recordings back: every tick's inputs as the pipeline saw them, events, ground truth.

A replay feeds :attr:`RecordedTick.inputs` to a fresh pipeline, with the recorded detections in place of
the detector. Inputs are rebuilt exactly: the same floats, arrays, sequence numbers and times. A scan is its
``foxglove.LaserScan`` (protobuf: the ranges as float64) with the ``pfd.ScanInfo`` written just before it; a
depth frame carries the recorded image when one was written for it (a ``foxglove.RawImage`` subsampled by the
recording's stride, with intrinsics and decimation to match), else a zero-size image with the frame's own
intrinsics. Protobuf messages are decoded with foxglove-sdk's own descriptors of Foxglove's schemas, once
each channel has said it is in the encoding pfd writes it in.

A file whose writer was killed has no footer: it is read up to its last complete chunk and the recording
says it was :attr:`Recording.truncated`. Files are read in order, record by record, so a recording of any
length is never held in memory.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property, partial
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

import numpy as np
import zstandard
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC

from pfd.config import PfdConfig, config_from_dict, parse_toml_text
from pfd.formats.mcap_messages import FILE_PATTERN, METADATA_NAME
from pfd.formats.mcap_messages import (
    CHANNELS,
    ENCODINGS,
    LOG_LEVELS,
    PROTOBUF_SCHEMAS,
    TOPIC_DEPTH,
    TOPIC_DETECTIONS,
    TOPIC_EVENT_DETAIL,
    TOPIC_SCAN,
    TOPIC_SCAN_INFO,
    TOPIC_TICK,
    TOPIC_TRUTH,
)
from pfd.core.readings import BaseStatus, CameraIntrinsics, DepthFrame, LaserScan, Odometry, PanState
from pfd.errors import DataFormatError
from pfd.formats.depth_files import depth_to_metres
from pfd.geometry import FloatArray, Pose2D
from pfd.pipeline import TickInputs

_DAMAGED = (McapError, struct.error, ValueError, RuntimeError, zstandard.ZstdError)
"""What reading a cut or damaged record raises (RuntimeError: lz4; ValueError: a CRC mismatch)."""



def _protobuf_class(schema: Any) -> Any:
    """The protobuf message class of a foxglove-sdk schema (its FileDescriptorSet)."""
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


_DECODERS = {topic: _protobuf_class(PROTOBUF_SCHEMAS[topic].get_schema()) for topic in (TOPIC_SCAN, TOPIC_DEPTH)}
"""The protobuf topics a reader decodes: the scan's ranges and the depth images."""


@dataclass(frozen=True)
class RecordedTick:
    """One recorded tick: its inputs, its outputs as written (``pfd.Tick``'s ``out``), and the people
    the detector saw in the frame processed on this tick (None: no frame was processed): (N, 4) positions
    with height and shoulder width (NaN where not measured, or not recorded)."""

    inputs: TickInputs
    outputs: dict[str, Any]
    detections_fk: FloatArray | None


class TruthSample(NamedTuple):
    """Ground truth of a simulated run at loop time ``t``."""

    t: float
    robot: Pose2D
    person: FloatArray | None


class RecordedEvent(NamedTuple):
    """A daemon event."""

    t: float
    level: str
    message: str
    fields: dict[str, Any]


class _Bounded:
    """A recording file whose reads never ask for more than is left of it: a damaged length field asks
    for gigabytes, and a plain read allocates what it is asked for before it finds the file shorter."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.size = os.fstat(f.fileno()).st_size

    def read(self, n: int | None = -1) -> bytes:
        left = max(self.size - self._f.tell(), 0)
        return self._f.read(left if n is None or n < 0 else min(n, left))

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()


def _records(f: BinaryIO, validate_crcs: bool = False) -> Iterator[Any]:
    """The MCAP records of an open file, read within its size (no record, string or array longer)."""
    bounded = _Bounded(f)
    return StreamReader(bounded, validate_crcs=validate_crcs, record_size_limit=bounded.size).records  # type: ignore[arg-type]


def _not_mcap(path: Path, reason: str) -> DataFormatError:
    return DataFormatError(f"{path}: not an MCAP recording ({reason})")


def _read_metadata(path: Path) -> dict[str, str]:
    """The pfd metadata record that follows a recording's header; the one-line error if there is none."""
    try:
        f = open(path, "rb")  # closed below
    except FileNotFoundError:
        raise DataFormatError(f"{path}: no such file") from None
    except OSError as exc:
        raise DataFormatError(f"{path}: cannot read ({exc.strerror})") from None
    with f:
        magic = f.read(len(MCAP0_MAGIC))
        if not magic:
            raise _not_mcap(path, "empty file")
        if not MCAP0_MAGIC.startswith(magic):
            raise _not_mcap(path, "no MCAP magic at the start")
        f.seek(0)
        records = _records(f)
        try:
            header = next(records)
        except (*_DAMAGED, StopIteration):
            raise _not_mcap(path, "cut short in its header") from None
        if not isinstance(header, Header):
            raise _not_mcap(path, "no header record")
        try:
            metadata = next(records)
        except (*_DAMAGED, StopIteration):
            metadata = None
        if not isinstance(metadata, Metadata) or metadata.name != METADATA_NAME:
            raise DataFormatError(f"{path}: an MCAP file but not a pfd recording (no {METADATA_NAME!r} metadata record)")
        return dict(metadata.metadata)


@dataclass
class _Outcome:
    truncated: bool = False
    skipped_chunks: int = 0  # damaged chunks passed over, the rest of the file read


def _messages(path: Path, topics: set[str], outcome: _Outcome) -> Iterator[tuple[str, bytes]]:
    """(topic, data) of the messages on ``topics`` in file order. A file with its summary intact is read
    chunk by chunk from the summary's index, a damaged chunk passed over (counted in ``outcome``); one
    without (its writer was killed) is read up to its end or its first damaged record."""
    with open(path, "rb") as f:
        summary = _summary(f)
        if summary is not None and summary.chunk_indexes:
            yield from _indexed_messages(path, f, summary, topics, outcome)
            return
        f.seek(0)
        channels: dict[int, str] = {}
        try:
            for record in _records(f, validate_crcs=True):
                if isinstance(record, Message):
                    topic = channels.get(record.channel_id, "")
                    if topic in topics:
                        yield topic, record.data
                elif isinstance(record, Channel):
                    channels[record.id] = _checked(path, record).topic
                elif isinstance(record, Footer):
                    return
        except _DAMAGED:
            outcome.truncated = True


def _no_constant(name: str) -> Any:
    """NaN and Infinity are not JSON (pfd writes null where a number is missing): a message with them is refused."""
    raise ValueError(f"{name} is not JSON")


GAP = ""
"""The topic :func:`_messages` yields (with no data) where it passed over a damaged chunk."""


def _summary(f: BinaryIO) -> Any:
    """The file's summary section (channels, chunk index), or None when it is missing or damaged."""
    try:
        return SeekingReader(_Bounded(f), validate_crcs=True).get_summary()  # type: ignore[arg-type]
    except (*_DAMAGED, EOFError, OSError):
        return None


def _indexed_messages(path: Path, f: BinaryIO, summary: Any, topics: set[str], outcome: _Outcome) -> Iterator[tuple[str, bytes]]:
    channels = {c.id: _checked(path, c).topic for c in summary.channels.values()}
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        try:
            f.seek(index.chunk_start_offset)
            chunk = next(StreamReader(_Bounded(f), skip_magic=True, emit_chunks=True, validate_crcs=True, record_size_limit=index.chunk_length).records)  # type: ignore[arg-type]
            if not isinstance(chunk, Chunk):
                raise ValueError("no chunk where the index points")
            records = breakup_chunk(chunk, validate_crc=True)
        except (*_DAMAGED, StopIteration):
            outcome.skipped_chunks += 1
            yield GAP, b""
            continue
        for record in records:
            if isinstance(record, Message) and channels.get(record.channel_id, "") in topics:
                yield channels[record.channel_id], record.data


def _checked(path: Path, channel: Channel) -> Channel:
    """A channel of one of pfd's topics in the encoding pfd writes it in (recordings by a pfd from before
    Foxglove's protobuf schemas had JSON scans and images: this reader does not read them)."""
    want = ENCODINGS.get(channel.topic)
    if want is not None and channel.message_encoding != want:
        raise DataFormatError(
            f"{path}: its {channel.topic} messages are {channel.message_encoding or 'unencoded'}, not {want} "
            f"({CHANNELS[channel.topic]}): not a recording this version of pfd reads"
        )
    return channel


def _stamp_ns(stamp: dict[str, int]) -> int:
    return int(stamp["sec"]) * 1_000_000_000 + int(stamp["nsec"])


def _protobuf_ns(stamp: Any) -> int:
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)


def _with_bodies(people: FloatArray, bodies: list[list[float | None]] | None) -> FloatArray:
    """Positions and (where recorded) heights and shoulder widths, side by side; None is NaN."""
    body = np.full((len(people), 2), np.nan)
    if bodies is not None and len(bodies) == len(people):
        body = np.array([[np.nan if v is None else v for v in row] for row in bodies], dtype=float).reshape(-1, 2)
    return np.hstack([people, body])


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


class _ScanInfo(NamedTuple):
    stamp: int  # ns, as in the foxglove.LaserScan it goes with
    t: float
    sequence: int
    range_max: float
    fault: str
    angles_uniform: bool


class _Rebuilder:
    """Rebuilds one file's readings in the order they were written; ticks refer to the latest ones."""

    def __init__(self, path: Path, resuming: bool = False) -> None:
        self.path = path
        self.resuming = resuming
        """After a damaged chunk: readings not yet complete are waited for, ticks until then passed over."""
        self._angles: FloatArray | None = None
        self._scan_info: _ScanInfo | None = None
        self._scan: LaserScan | None = None
        self._frame: DepthFrame | None = None
        self._frame_stamp = -1
        self._image_stride: int | None = None  # of the image due after the frame's detections
        self._people: list[list[float]] | None = None
        self._bodies: list[list[float | None]] | None = None

    def scan_info(self, m: dict[str, Any]) -> None:
        """What the next foxglove.LaserScan needs to be pfd's scan again."""
        if "angles" in m:
            self._angles = _readonly(np.array(m["angles"], dtype=float))
        info = _ScanInfo(_stamp_ns(m["timestamp"]), float(m["t"]), int(m["sequence"]), float(m["range_max"]), str(m["fault"]), bool(m["angles_uniform"]))
        self._scan_info = info

    def scan(self, m: Any) -> None:
        info, self._scan_info = self._scan_info, None
        ranges = _readonly(np.array(m.ranges, dtype=float))
        if info is None or info.stamp != _protobuf_ns(m.timestamp):
            if self.resuming:
                self._scan = None  # its pfd.ScanInfo was in the chunk passed over
                return
            raise DataFormatError(f"{self.path}: a {TOPIC_SCAN} message without the {TOPIC_SCAN_INFO} that goes with it")
        if info.angles_uniform:
            angles = _readonly(np.linspace(m.start_angle, m.end_angle, len(ranges)))
        else:
            if self._angles is None or len(self._angles) != len(ranges):
                if self.resuming:
                    self._scan = None  # its angles were in the chunk passed over: wait for a scan that repeats them
                    return
                raise DataFormatError(f"{self.path}: scan {info.sequence} has no beam angles to go with its ranges")
            angles = self._angles
        self._scan = LaserScan(info.t, angles, ranges, info.range_max, info.sequence, info.fault)

    def detections(self, m: dict[str, Any]) -> None:
        empty = _readonly(np.zeros((0, 0), dtype=np.float32))
        fields: dict[str, Any] = {k: float(v) if k not in ("width", "height") else int(v) for k, v in m["intrinsics"].items()}
        intrinsics = CameraIntrinsics(**fields)
        self._frame = DepthFrame(float(m["t"]), empty, intrinsics, int(m["sequence"]), str(m["source"]), int(m["decimation"]))
        self._frame_stamp = _stamp_ns(m["timestamp"])
        stride = m["image_stride"]
        self._image_stride = None if stride is None else int(stride)
        self._people = m["people"]
        self._bodies = m["bodies"]

    def depth(self, m: Any) -> None:
        frame, stride = self._frame, self._image_stride
        if frame is None or stride is None or _protobuf_ns(m.timestamp) != self._frame_stamp:
            return  # the image of a frame whose identity was not kept
        if m.encoding != "16UC1" or m.step != 2 * m.width:
            raise ValueError(f"a {m.encoding} image of step {m.step} for width {m.width}; pfd writes 16UC1")
        image = _readonly(depth_to_metres(np.frombuffer(m.data, dtype="<u2").reshape(m.height, m.width)))
        self._frame = DepthFrame(frame.t, image, frame.intrinsics.scaled(stride), frame.sequence, frame.source, frame.decimation * stride)
        self._image_stride = None

    def take(self, topic: str, m: Any) -> RecordedTick | None:
        """Feed one message; the tick it is, once rebuilt (None for the readings ticks refer to)."""
        if topic == TOPIC_TICK:
            return self.tick(m)
        if topic == TOPIC_SCAN_INFO:
            self.scan_info(m)
        elif topic == TOPIC_SCAN:
            self.scan(m)
        elif topic == TOPIC_DETECTIONS:
            self.detections(m)
        else:
            self.depth(m)
        return None

    def tick(self, m: dict[str, Any]) -> RecordedTick | None:
        """The tick ``m`` with the readings it refers to; None while resuming and they are not all held."""
        if self.resuming:
            if not all(self._holds(m[kind], reading) for kind, reading in (("scan", self._scan), ("frame", self._frame))):
                return None
            self.resuming = False
        o, p, b = m["odometry"], m["pan"], m["base"]
        num = float
        inputs = TickInputs(
            t=num(m["t"]),
            odometry=None if o is None else Odometry(num(o["t"]), Pose2D(num(o["x"]), num(o["y"]), num(o["theta"])), num(o["v"]), num(o["omega"])),
            pan=None if p is None else PanState(num(p["t"]), num(p["angle"]), num(p["rate"]), bool(p["homed"])),
            scan=self._referred(m, "scan", self._scan),
            request=m.get("request", ""),
            frame=self._referred(m, "frame", self._frame),
            base=None
            if b is None
            else BaseStatus(num(b["t"]), bool(b["enabled"]), bool(b["estop"]), math.nan if b["battery_v"] is None else num(b["battery_v"]), str(b["error"])),
        )
        out = {**m["out"], **{k: num(m["out"][k]) for k in ("v", "omega", "pan_rate")}}  # what a replay compares with
        people = self._people if out["frame_processed"] else None
        detections = None if people is None else _with_bodies(np.array(people, dtype=float).reshape(-1, 2), self._bodies)
        return RecordedTick(inputs, out, detections)

    @staticmethod
    def _holds(ref: dict[str, Any] | None, reading: Any) -> bool:
        return ref is None or (reading is not None and (reading.sequence, reading.t) == (ref["sequence"], ref["t"]))

    def _referred(self, m: dict[str, Any], kind: str, reading: Any) -> Any:
        ref = m[kind]
        if ref is None:
            return None
        if not self._holds(ref, reading):
            raise DataFormatError(f"{self.path}: the tick at t={m['t']} refers to {kind} {ref['sequence']}, which the file does not hold")
        return reading


def _event(m: dict[str, Any]) -> RecordedEvent:
    if m["level"] not in LOG_LEVELS:
        raise ValueError(f"level {m['level']!r}")
    return RecordedEvent(float(m["t"]), m["level"], str(m["message"]), dict(m["fields"]))


class Recording:
    """A recorded run: one file, or the files it was rotated into, in order."""

    def __init__(self, files: Sequence[Path], metadata: Sequence[dict[str, str]]) -> None:
        self.files = tuple(files)
        self._file_metadata = tuple(metadata)

    @property
    def metadata(self) -> dict[str, str]:
        """The metadata record of the first file (version, configuration, start time, course, ...)."""
        return dict(self._file_metadata[0])

    @property
    def config_toml(self) -> str:
        text = self._file_metadata[0].get("config")
        if text is None:
            raise DataFormatError(f"{self.files[0]}: the recording's metadata holds no configuration (a damaged record?)")
        return text

    def config(self) -> PfdConfig:
        """The configuration the run was recorded with."""
        source = f"{self.files[0]} (recorded configuration)"
        return config_from_dict(parse_toml_text(self.config_toml, source), source)

    def _decoded(self, topics: set[str], outcome: _Outcome | None = None) -> Iterator[tuple[Path, str, Any]]:
        """(file, topic, message): a dict of a JSON message, a protobuf message of a Foxglove one."""
        for path in self.files:
            for topic, data in _messages(path, topics, outcome if outcome is not None else _Outcome()):
                if topic == GAP:
                    yield path, GAP, {}
                    continue
                decoder = _DECODERS.get(topic)
                if decoder is not None:
                    try:
                        yield path, topic, decoder.FromString(data)
                    except DecodeError:
                        raise DataFormatError(f"{path}: a {topic} message that is not a {CHANNELS[topic]}") from None
                    continue
                try:
                    message = json.loads(data, parse_constant=_no_constant)
                except ValueError:  # UnicodeDecodeError too
                    raise DataFormatError(f"{path}: a {topic} message that is not JSON (pfd writes no NaN or Infinity)") from None
                if not isinstance(message, dict):
                    raise DataFormatError(f"{path}: a {topic} message that is not a JSON object")
                yield path, topic, message

    def ticks(self) -> Iterator[RecordedTick]:
        """Every readable tick, in order."""
        rebuilder: _Rebuilder | None = None
        for path, topic, m in self._decoded({TOPIC_SCAN_INFO, TOPIC_SCAN, TOPIC_DETECTIONS, TOPIC_DEPTH, TOPIC_TICK}):
            if rebuilder is None or rebuilder.path != path:
                rebuilder = _Rebuilder(path)  # every file starts with the readings its first tick refers to
            if topic == GAP:
                rebuilder = _Rebuilder(path, resuming=True)  # from the next tick that repeats its readings
                continue
            tick = self._parsed(path, topic, m, partial(rebuilder.take, topic))
            if tick is not None:
                yield tick

    def truth(self) -> list[TruthSample]:
        """Ground truth of a simulated run (empty for a run on the robot)."""
        return [
            self._parsed(path, TOPIC_TRUTH, m, lambda m: TruthSample(m["t"], Pose2D(**m["robot"]), None if m["person"] is None else np.array(m["person"], dtype=float)))
            for path, topic, m in self._decoded({TOPIC_TRUTH}) if topic != GAP
        ]  # fmt: skip

    def events(self) -> list[RecordedEvent]:
        """The daemon's events: state changes, faults, recoveries."""
        return [
            self._parsed(path, TOPIC_EVENT_DETAIL, m, _event)
            for path, topic, m in self._decoded({TOPIC_EVENT_DETAIL}) if topic != GAP
        ]  # fmt: skip

    @staticmethod
    def _parsed(path: Path, topic: str, m: Any, make: Callable[[Any], Any]) -> Any:
        try:
            return make(m)
        except (KeyError, TypeError, ValueError, IndexError) as exc:  # well-formed, but not what pfd writes
            raise DataFormatError(f"{path}: a {topic} message pfd did not write ({type(exc).__name__}: {exc})") from None

    @cached_property
    def _survey(self) -> tuple[int, bool, int]:
        outcome = _Outcome()
        count = 0
        for path in self.files:
            count += sum(1 for topic, _ in _messages(path, {TOPIC_TICK}, outcome) if topic != GAP)
        if outcome.skipped_chunks:  # the ticks just after a gap wait for their readings: count what is read
            count = sum(1 for _ in self.ticks())
        return count, outcome.truncated, outcome.skipped_chunks

    @property
    def tick_count(self) -> int:
        """How many ticks can be read."""
        return self._survey[0]

    @property
    def truncated(self) -> bool:
        """True when a file ends early (its writer was killed) or has a damaged record; what precedes it is read."""
        return self._survey[1]

    @property
    def skipped_chunks(self) -> int:
        """Damaged chunks of complete files passed over (what came before and after them is read)."""
        return self._survey[2]


def _run_files(directory: Path) -> tuple[list[Path], list[dict[str, str]]]:
    """The files of the newest run in a directory, in order."""
    paths = sorted(directory.glob(FILE_PATTERN))
    if not paths:
        raise DataFormatError(f"{directory}: no pfd recordings ({FILE_PATTERN}) in this directory")
    heads = [(path, _read_metadata(path)) for path in paths]
    run = heads[-1][1].get("run_id")
    ours = sorted((h for h in heads if h[1].get("run_id") == run), key=lambda h: int(h[1].get("part", "0")))
    return [p for p, _ in ours], [m for _, m in ours]


def read_recording(source: str | Path | Sequence[str | Path]) -> Recording:
    """Open a recording: a file, the files of one run in order, or a directory (its newest run).

    Raises :class:`DataFormatError` with one line naming the file when it is not a pfd recording.
    """
    if isinstance(source, (str, Path)) and Path(source).is_dir():
        return Recording(*_run_files(Path(source)))
    paths = [Path(source)] if isinstance(source, (str, Path)) else [Path(s) for s in source]
    if not paths:
        raise DataFormatError("no recording files given")
    return Recording(paths, [_read_metadata(p) for p in paths])
