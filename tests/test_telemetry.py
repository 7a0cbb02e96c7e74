"""MCAP telemetry: what the writer records, and what the reader rebuilds from it."""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import signal
import stat
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from google.protobuf.message import Message as ProtobufMessage
from google.protobuf.unknown_fields import UnknownFieldSet
from mcap.decoder import DecoderFactory
from mcap.reader import SeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from pfd.config import PfdConfig, load_config, render_toml, with_overrides
from pfd.formats.mcap_schemas import SCHEMAS
from pfd.daemon.loop import ControlLoop
from pfd.formats.mcap_recording import RecordedTick, read_recording
from pfd.daemon.telemetry import TelemetryWriter
from pfd.formats.mcap_messages import CHANNELS, ENCODINGS, TOPIC_SCAN, TOPIC_SCAN_INFO, TOPIC_TICK
from pfd.drivers.interfaces import BaseStatus, LaserScan, Odometry, PanState
from pfd.errors import ConfigError, DataFormatError
from pfd.evaluation.trials import build_bench, build_pipeline
from pfd.geometry import Pose2D
from pfd.perception.tracker import TrackState
from pfd.pipeline import FollowPipeline, TickInputs, TickOutputs
from pfd.sim_drivers.course import load_course

SECONDS = 4.0
WALL_START = 1_700_000_000.0

Tick = tuple[TickInputs, TickOutputs]


class _Tap:
    """A pipeline that keeps every tick's inputs and outputs, as the daemon's loop hands them over."""

    def __init__(self, pipeline: FollowPipeline) -> None:
        self.pipeline = pipeline
        self.ticks: list[Tick] = []

    def step(self, inp: TickInputs) -> TickOutputs:
        out = self.pipeline.step(inp)
        self.ticks.append((inp, out))
        return out


@pytest.fixture(scope="module")
def sim_ticks() -> list[Tick]:
    """A few seconds of the short course on the simulated bench, through the daemon's own tick."""
    cfg = load_config(None)
    course = load_course("short")
    bench, devices = build_bench(course, cfg, seed=1)
    tap = _Tap(build_pipeline(course, cfg, seed=1))
    loop = ControlLoop(devices, tap, cfg.loop.rate_hz, before_tick=lambda t: bench.advance(t - bench.t))  # type: ignore[arg-type]
    devices.pan.home()
    for k in range(int(SECONDS * cfg.loop.rate_hz)):
        loop.tick(k / cfg.loop.rate_hz)
    return tap.ticks


def _cfg(directory: Path, **telemetry: object) -> PfdConfig:
    return with_overrides(load_config(None), telemetry={"directory": str(directory), **telemetry})


def _record(cfg: PfdConfig, ticks: list[Tick], **kwargs: object) -> TelemetryWriter:
    """Write ``ticks`` and close; waits for the writer now and then, as a loop at 30 Hz would."""
    writer = TelemetryWriter(cfg, wall_clock=lambda: WALL_START, **kwargs)  # type: ignore[arg-type]
    with writer:
        for k, (inp, out) in enumerate(ticks):
            writer.write_tick(inp, out)
            if k % 20 == 19:
                writer.flush()
    assert writer.stats.dropped == 0
    return writer


def _same_array(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape and a.dtype == b.dtype
    assert np.array_equal(a, b, equal_nan=True)


def _millimetres(depth_m: np.ndarray) -> np.ndarray:
    """A depth image as REP 118's 16UC1 images hold it: whole millimetres, 0 where there is no depth."""
    return np.where(np.isfinite(depth_m) & (depth_m > 0), np.round(depth_m.astype(np.float64) * 1000.0), 0).astype(np.uint16)


def _to_the_millimetre(depth_m: np.ndarray) -> np.ndarray:
    """The image read back from a recording: to the millimetre, in metres, NaN where there was no depth."""
    mm = _millimetres(depth_m)
    return np.where(mm > 0, mm.astype(np.float32) * np.float32(0.001), np.float32(np.nan)).astype(np.float32)


def _same_inputs(got: TickInputs, want: TickInputs, stride: int) -> bool:
    """Assert every field of a rebuilt TickInputs; True when its frame carries a recorded image."""
    assert got.t == want.t
    assert got.odometry == want.odometry and got.pan == want.pan
    if want.base is None:
        assert got.base is None
    else:
        assert got.base is not None
        assert (got.base.t, got.base.enabled, got.base.estop, got.base.error) == (want.base.t, want.base.enabled, want.base.estop, want.base.error)
        assert got.base.battery_v == want.base.battery_v or (math.isnan(got.base.battery_v) and math.isnan(want.base.battery_v))
    if want.scan is None:
        assert got.scan is None
    else:
        assert got.scan is not None
        assert (got.scan.t, got.scan.sequence, got.scan.range_max, got.scan.fault) == (want.scan.t, want.scan.sequence, want.scan.range_max, want.scan.fault)
        _same_array(got.scan.angles, want.scan.angles)
        _same_array(got.scan.ranges, want.scan.ranges)
    if want.frame is None:
        assert got.frame is None
        return False
    assert got.frame is not None
    assert (got.frame.t, got.frame.sequence, got.frame.source) == (want.frame.t, want.frame.sequence, want.frame.source)
    if got.frame.depth_m.size == 0:
        assert got.frame.depth_m.dtype == np.float32
        assert got.frame.intrinsics == want.frame.intrinsics and got.frame.decimation == want.frame.decimation
        return False
    _same_array(got.frame.depth_m, _to_the_millimetre(want.frame.depth_m[::stride, ::stride]))
    assert got.frame.intrinsics == want.frame.intrinsics.scaled(stride)
    assert got.frame.decimation == want.frame.decimation * stride
    return True


def test_a_run_reads_back_exactly_as_the_pipeline_saw_it(sim_ticks: list[Tick], tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    writer = _record(cfg, sim_ticks, meta={"course": "short"})
    assert writer.stats.ticks == len(sim_ticks) and writer.stats.files == 1

    rec = read_recording(writer.files[0])
    assert not rec.truncated and rec.tick_count == len(sim_ticks)
    assert rec.metadata["course"] == "short" and rec.metadata["pfd_version"]
    assert rec.config_toml == render_toml(cfg) and rec.config() == cfg
    ticks = list(rec.ticks())
    assert len(ticks) == len(sim_ticks)
    imaged: set[int] = set()
    for got, (inp, out) in zip(ticks, sim_ticks, strict=True):
        if _same_inputs(got.inputs, inp, cfg.telemetry.depth_stride):
            imaged.add(inp.frame.sequence)  # type: ignore[union-attr]
        o = got.outputs
        assert (o["v"], o["omega"], o["pan_rate"], o["mode"], o["stop_reason"]) == (out.v, out.omega, out.pan_rate, out.mode, out.stop_reason)
        assert (o["n_detections"], o["frame_processed"], o["gap"]) == (out.n_detections, out.frame_processed, out.gap)
        assert o["person_f0"] == (None if out.person_f0 is None else out.person_f0.tolist())
        assert np.array_equal(np.reshape(o["new_path"], (-1, 2)), out.new_path)
        if out.frame_processed:
            assert got.detections_fk is not None and np.array_equal(got.detections_fk[:, :2], out.detections_fk)
            assert np.array_equal(got.detections_fk[:, 2:], out.bodies, equal_nan=True)  # height, shoulder width
        else:
            assert got.detections_fk is None
    assert any(out.track is not None and not out.track.lost for _, out in sim_ticks), "the run should follow someone"
    # Depth images at 2 Hz of the processed frames: one every 15th frame at 30 Hz.
    processed = sum(out.frame_processed for _, out in sim_ticks)
    assert len(imaged) == pytest.approx(processed / 15, abs=1)


def test_a_replay_with_the_recorded_detections_decides_the_same(sim_ticks: list[Tick], tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    rec = read_recording(_record(cfg, sim_ticks).files[0])
    course = load_course("short")
    current: list[RecordedTick] = []

    def recorded(frame: object, expected: object = None) -> np.ndarray:
        detections = current[0].detections_fk
        assert detections is not None, "the pipeline asked for a frame the run did not process"
        return detections

    replay = build_pipeline(course, rec.config(), seed=1)
    replay.detector = recorded
    for tick in rec.ticks():
        current[:] = [tick]
        out = replay.step(tick.inputs)
        assert (out.v, out.omega, out.pan_rate, out.mode) == (tick.outputs["v"], tick.outputs["omega"], tick.outputs["pan_rate"], tick.outputs["mode"])


class _JsonDecoderFactory(DecoderFactory):
    def decoder_for(self, message_encoding: str, schema: object) -> object:
        return json.loads if message_encoding == "json" else None


def _read(path: Path, topics: list[str] | None = None) -> list[tuple[str, int, object]]:
    """(topic, log time, message) of every message, decoded by readers other than pfd's and foxglove-sdk's:
    mcap's own reader, with mcap-protobuf-support building the protobuf classes from the descriptors the file
    holds, and json for pfd's channels."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), _JsonDecoderFactory()])
        return [(c.topic, m.log_time, decoded) for _, c, m, decoded in reader.iter_decoded_messages(topics=topics)]


FOXGLOVE_PROTOBUF_FILES = {
    "foxglove.LaserScan": "foxglove/LaserScan.proto",
    "foxglove.RawImage": "foxglove/RawImage.proto",
    "foxglove.CameraCalibration": "foxglove/CameraCalibration.proto",
    "foxglove.FrameTransforms": "foxglove/FrameTransforms.proto",
    "foxglove.SceneUpdate": "foxglove/SceneUpdate.proto",
    "foxglove.Log": "foxglove/Log.proto",
}
"""Where Foxglove publishes each schema pfd writes (foxglove-sdk's schemas/proto/foxglove/): a reader knows the
channel by its schema name, and the descriptor must be Foxglove's own file of it."""


def _no_unknown_fields(message: object) -> None:
    """Every byte of the message was a field of its schema, down to the nested messages."""
    assert len(UnknownFieldSet(message)) == 0  # type: ignore[arg-type]
    for field, value in message.ListFields():  # type: ignore[attr-defined]
        if field.message_type is None:
            continue
        for item in [value] if isinstance(value, ProtobufMessage) else value:
            _no_unknown_fields(item)


def test_every_message_is_valid_for_an_independent_reader(sim_ticks: list[Tick], tmp_path: Path) -> None:
    """Foxglove's own TypeScript reader and schemas once found 841 of 3,154 messages of a short run invalid
    (JSON scans with null ranges, scene entities without their primitive arrays): now Foxglove's channels are
    protobuf in Foxglove's own schemas, and pfd's JSON satisfies the JSON Schema published with it."""
    from mcap.records import Schema as McapSchema
    from mcap.stream_reader import StreamReader
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    cfg = _cfg(tmp_path)
    writer = TelemetryWriter(cfg, wall_clock=lambda: WALL_START)
    with writer:
        writer.write_event(0.0, "info", "started", state="STARTING")
        for k, (inp, out) in enumerate(sim_ticks[45:105]):
            writer.write_tick(inp, out)
            writer.write_truth(inp.t, Pose2D(0.1 * k, 0.0, 0.0), None if k % 2 else (1.0, 2.0))
    path = writer.files[0]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    schemas = {s.id: s for s in summary.schemas.values()}
    published = {c.topic: (c.message_encoding, schemas[c.schema_id]) for c in summary.channels.values()}
    assert {topic: schema.name for topic, (_, schema) in published.items()} == CHANNELS
    validators = {}
    for topic, (encoding, schema) in published.items():
        assert encoding == ENCODINGS[topic]
        if encoding == "protobuf":
            assert schema.encoding == "protobuf"
            files = {fd.name for fd in FileDescriptorSet.FromString(schema.data).file}
            assert FOXGLOVE_PROTOBUF_FILES[schema.name] in files
        else:
            assert schema.encoding == "jsonschema" and schema.name.startswith("pfd.")
            document = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(document)
            assert document == SCHEMAS[schema.name]
            validators[topic] = jsonschema.Draft202012Validator(document)
    raw = {}
    with open(path, "rb") as f:
        for record in StreamReader(f).records:
            if isinstance(record, McapSchema):
                continue
            if type(record).__name__ == "Message":
                raw.setdefault(record.channel_id, []).append(record.data)
    by_topic = {c.topic: raw.get(c.id, []) for c in summary.channels.values()}
    seen: dict[str, int] = {}
    for topic, _, message in _read(path):
        k = seen.get(topic, 0)
        seen[topic] = k + 1
        if topic in validators:
            validators[topic].validate(message)
        else:
            _no_unknown_fields(message)
            assert message.SerializeToString(deterministic=True) == by_topic[topic][k]  # type: ignore[attr-defined]
    assert set(seen) == set(CHANNELS)
    assert seen == {topic: len(messages) for topic, messages in by_topic.items()}


def test_log_times_are_the_first_ticks_wall_clock_plus_loop_time(sim_ticks: list[Tick], tmp_path: Path) -> None:
    writer = _record(_cfg(tmp_path), sim_ticks[:40])
    t0 = sim_ticks[0][0].t
    ticks = _read(writer.files[0], [TOPIC_TICK])
    assert len(ticks) == 40
    for _, log_time, tick in ticks:
        assert log_time == round(WALL_START * 1e9) + round((tick["t"] - t0) * 1e9)  # type: ignore[index]
    (_, _, info), (_, _, first) = _read(writer.files[0], [TOPIC_SCAN_INFO, TOPIC_SCAN])[:2]
    assert first.timestamp.seconds * 10**9 + first.timestamp.nanos == round(WALL_START * 1e9) + round((info["t"] - t0) * 1e9)  # type: ignore[attr-defined, index]


def test_depth_images_are_subsampled_and_calibrated_for_foxglove(sim_ticks: list[Tick], tmp_path: Path) -> None:
    writer = _record(_cfg(tmp_path, depth_stride=4), sim_ticks[:40])
    messages = _read(writer.files[0], ["/pfd/depth", "/pfd/depth/calibration", "/pfd/detections"])
    frames = {inp.frame.sequence: inp.frame for inp, _ in sim_ticks[:40] if inp.frame is not None}
    images = [m for topic, _, m in messages if topic == "/pfd/depth"]
    # The intrinsics never change; they are repeated with each key tick (mcap_messages.KEY_TICK_S), so a
    # reader that starts after a damaged chunk, or a viewer that seeks, has them: 40 frames at 30 Hz, two.
    calibrations = [m for topic, _, m in messages if topic == "/pfd/depth/calibration"]
    for c in calibrations:
        c.ClearField("timestamp")  # type: ignore[attr-defined]
    assert len(calibrations) == 2 and calibrations[0] == calibrations[1]
    calibration = calibrations[0]
    assert len(images) == 3  # 40 frames at 30 Hz, images at 2 Hz
    image = images[0]
    position = next(i for i, (topic, _, _) in enumerate(messages) if topic == "/pfd/depth")
    topic, _, frame_info = messages[position - 1]  # the frame's detections go just before its image
    assert topic == "/pfd/detections" and frame_info["image_stride"] == 4  # type: ignore[index]
    stamp = frame_info["timestamp"]  # type: ignore[index]
    assert stamp["sec"] * 10**9 + stamp["nsec"] == image.timestamp.seconds * 10**9 + image.timestamp.nanos  # type: ignore[attr-defined]
    frame = frames[frame_info["sequence"]]  # type: ignore[index]
    k = frame.intrinsics.scaled(4)
    # 16-bit millimetres with 0 for no depth, as ROS (REP 118) and Foxglove's RawImage "16UC1" want depth.
    assert (image.encoding, image.width, image.height) == ("16UC1", k.width, k.height)  # type: ignore[attr-defined]
    assert image.step == 2 * k.width and image.frame_id == calibration.frame_id == "kinect_optical"  # type: ignore[attr-defined]
    assert np.array_equal(np.frombuffer(image.data, dtype="<u2").reshape(k.height, k.width), _millimetres(frame.depth_m[::4, ::4]))  # type: ignore[attr-defined]
    assert (calibration.width, calibration.height) == (k.width, k.height)  # type: ignore[attr-defined]
    assert list(calibration.K) == [k.fx, 0.0, k.cx - k.pixel_offset, 0.0, k.fy, k.cy - k.pixel_offset, 0.0, 0.0, 1.0]  # type: ignore[attr-defined]


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_every_compression_reads_back(compression: str, sim_ticks: list[Tick], tmp_path: Path) -> None:
    writer = _record(_cfg(tmp_path, compression=compression), sim_ticks[:45])
    with open(writer.files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.chunk_indexes
    assert {c.compression for c in summary.chunk_indexes} == {"" if compression == "none" else compression}
    rec = read_recording(writer.files[0])
    assert [t.inputs.t for t in rec.ticks()] == [inp.t for inp, _ in sim_ticks[:45]]


def test_recordings_rotate_by_size_and_each_file_stands_alone(sim_ticks: list[Tick], tmp_path: Path) -> None:
    earlier = _record(_cfg(tmp_path), sim_ticks[:10])  # another run in the same directory
    writer = _record(_cfg(tmp_path, rotate_mb=0.1), sim_ticks)
    assert writer.stats.files >= 3
    assert all(re.fullmatch(r"pfd-\d{8}-\d{6}-\d{3}\.mcap", p.name) for p in writer.files)
    assert all(p.stat().st_size < 0.1 * 2**20 + 2**18 for p in writer.files[:-1])
    assert not set(earlier.files) & set(writer.files)
    whole = read_recording(tmp_path)  # the directory: its newest run
    assert whole.files == tuple(writer.files) and not whole.truncated
    assert [t.inputs.t for t in whole.ticks()] == [inp.t for inp, _ in sim_ticks]
    parts = [read_recording(p) for p in writer.files]
    assert sum(p.tick_count for p in parts) == len(sim_ticks)
    for part in parts:  # each file's first tick finds its scan and frame in that file
        first = next(part.ticks())
        assert first.inputs.scan is not None and first.inputs.frame is not None


WRITER_SCRIPT = """
import sys, time
from pfd.config import load_config, with_overrides
from pfd.daemon.loop import read_inputs, send_outputs
from pfd.daemon.telemetry import TelemetryWriter
from pfd.evaluation.trials import build_bench, build_pipeline
from pfd.log import configure_logging
from pfd.sim_drivers.course import load_course

configure_logging(stream=sys.stderr)
cfg = with_overrides(load_config(None), telemetry={"directory": sys.argv[1], "flush_interval_s": 0.2})
course = load_course("short")
bench, devices = build_bench(course, cfg, seed=0)
pipeline = build_pipeline(course, cfg, seed=0)
devices.pan.home()
writer = TelemetryWriter(cfg)
period = 1.0 / cfg.loop.rate_hz
flushed, k = -1, 0
while True:
    bench.advance(k * period - bench.t)
    inp = read_inputs(devices, k * period)
    out = pipeline.step(inp)
    send_outputs(devices, out)
    writer.write_tick(inp, out)
    k += 1
    if writer.stats.flushed_ticks != flushed:
        flushed = writer.stats.flushed_ticks
        print(flushed, flush=True)
    time.sleep(period / 2)
"""


def test_a_writer_killed_with_sigkill_leaves_everything_up_to_its_last_flush(tmp_path: Path) -> None:
    script = tmp_path / "writer.py"
    script.write_text(WRITER_SCRIPT)
    out_dir = tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, str(script), str(out_dir)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "0"  # recording
        started = time.monotonic()
        flushed = 0
        while time.monotonic() - started < 0.6:
            line = proc.stdout.readline()
            assert line, "the writer died"
            flushed = int(line)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert flushed >= 5  # a few flushes at 0.2 s
    rec = read_recording(out_dir)
    assert rec.truncated
    assert rec.tick_count >= flushed
    assert len(list(rec.ticks())) == rec.tick_count


def test_a_file_cut_anywhere_reads_up_to_its_last_complete_chunk(sim_ticks: list[Tick], tmp_path: Path) -> None:
    path = _record(_cfg(tmp_path), sim_ticks).files[0]
    data = path.read_bytes()
    counts = []
    for fraction in (0.3, 0.6, 0.95):
        cut = tmp_path / f"cut-{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        rec = read_recording(cut)
        assert rec.truncated
        ticks = list(rec.ticks())
        assert len(ticks) == rec.tick_count
        assert [t.inputs.t for t in ticks] == [inp.t for inp, _ in sim_ticks[: len(ticks)]]
        counts.append(len(ticks))
    assert 0 < counts[0] < counts[1] <= counts[2] <= len(sim_ticks)


def test_a_file_that_is_not_a_recording_gets_one_clear_line(sim_ticks: list[Tick], tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("hello, this is not MCAP\n")
    header_cut = tmp_path / "header.mcap"
    header_cut.write_bytes(_record(_cfg(tmp_path / "rec"), sim_ticks[:3]).files[0].read_bytes()[:20])
    magic_cut = tmp_path / "magic.mcap"
    magic_cut.write_bytes(header_cut.read_bytes()[:5])
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    reasons = {text: "no MCAP magic at the start", header_cut: "cut short in its header", magic_cut: "cut short in its header", empty: "empty file"}
    for path, reason in reasons.items():
        with pytest.raises(DataFormatError) as err:
            read_recording(path)
        assert str(err.value) == f"{path}: not an MCAP recording ({reason})"
    (tmp_path / "nothing").mkdir()
    with pytest.raises(DataFormatError, match="no pfd recordings"):
        read_recording(tmp_path / "nothing")


def test_a_directory_that_cannot_be_created_is_a_config_error(tmp_path: Path) -> None:
    (tmp_path / "plain-file").write_text("")
    with pytest.raises(ConfigError) as err:
        TelemetryWriter(_cfg(tmp_path / "plain-file" / "recordings"))
    assert err.value.key == "telemetry.directory"
    assert "cannot write recordings there" in str(err.value)


def test_a_stalled_disk_drops_ticks_without_blocking_and_the_file_stays_consistent(
    sim_ticks: list[Tick], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    disk = threading.Event()
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (disk.wait(10), real_fsync(fd)))
    writer = TelemetryWriter(_cfg(tmp_path), clock=itertools.count(step=10).__next__)  # every tick is past its flush time
    with writer:
        calls = []
        for inp, out in sim_ticks[:90]:
            started = time.perf_counter()
            writer.write_tick(inp, out)
            calls.append(time.perf_counter() - started)
        assert max(calls) < 0.01
        assert writer.stats.dropped > 0
        disk.set()
        writer.flush()
        for inp, out in sim_ticks[90:]:
            writer.write_tick(inp, out)
    stats = writer.stats
    assert stats.ticks + stats.dropped == len(sim_ticks)
    rec = read_recording(writer.files[0])
    ticks = list(rec.ticks())  # raises if a tick refers to a scan or frame the file lacks
    assert len(ticks) == stats.ticks
    assert all(t.inputs.scan is not None for t in ticks)
    events = rec.events()  # one per run of dropped ticks
    assert events and all(e.level == "warning" and "dropped ticks" in e.message for e in events)
    assert sum(e.fields["dropped"] for e in events) == stats.dropped


def _still(t: float, scan: LaserScan) -> Tick:
    inp = TickInputs(t, Odometry(t, Pose2D(), 0.0, 0.0), PanState(t, 0.0, 0.0), scan, None, BaseStatus(t, True, False))
    out = TickOutputs(t, 0.0, 0.0, 0.0, "idle", "", None, -1, np.zeros((0, 2)), 1.0, None, pose=Pose2D())
    return inp, out


def test_uniform_beams_are_not_listed_and_beams_without_return_are_infinite(tmp_path: Path) -> None:
    """A beam with no return is +inf in the foxglove.LaserScan: Foxglove's schema has ranges as float64[]
    ("Distance of detections from origin", https://docs.foxglove.dev/docs/visualization/message-schemas/laser-scan),
    a number, which protobuf's double holds at infinity and JSON could not (pfd once wrote null there); +inf
    is the convention of the ROS LaserScan that Foxglove's reads beside it for "nothing within range" (REP 117)."""
    angles = np.linspace(-2.0, 2.0, 401)
    ranges = np.full(401, 3.25)
    ranges[::3] = np.inf
    ranges[1] = np.nan  # a reading that is not a number is a beam without return too
    ticks = [_still(0.1 * k, LaserScan(0.1 * k, angles, ranges, 29.5, sequence=k)) for k in range(5)]
    writer = _record(_cfg(tmp_path), ticks)
    infos = [m for _, _, m in _read(writer.files[0], [TOPIC_SCAN_INFO])]
    assert len(infos) == 5 and all(info["angles_uniform"] and "angles" not in info for info in infos)  # type: ignore[index, operator]
    scans = [m for _, _, m in _read(writer.files[0], [TOPIC_SCAN])]
    assert list(scans[0].ranges)[:4] == [math.inf, math.inf, 3.25, math.inf]  # type: ignore[attr-defined]
    assert (scans[0].start_angle, scans[0].end_angle) == (-2.0, 2.0)  # type: ignore[attr-defined]
    ranges[1] = np.inf  # what comes back
    for got, (inp, _) in zip(read_recording(writer.files[0]).ticks(), ticks, strict=True):
        _same_inputs(got.inputs, inp, 1)
        assert math.isnan(got.inputs.base.battery_v)  # type: ignore[union-attr]


def _scene_updates(path: Path) -> list:
    return [m for _, _, m in _read(path, ["/pfd/scene"])]


def test_the_scene_changes_only_when_the_person_or_the_path_does(tmp_path: Path) -> None:
    scan = LaserScan(0.0, np.linspace(-1.0, 1.0, 3), np.ones(3), 29.5)

    def tick(k: int, person: tuple[float, float] | None, lost: bool = False, path: list | None = None, replanned: bool = False) -> Tick:
        inp, out = _still(0.1 * k, scan)
        track = None if person is None else TrackState(0.1 * k, np.array(person), np.zeros(2), 0.0, lost, 1, 0, True)
        points = np.zeros((0, 2)) if path is None else np.array(path, dtype=float)
        person_f0 = None if person is None else np.array(person)
        return inp, replace(out, track=track, person_f0=person_f0, new_path=points, replanned=replanned)

    ticks = [
        tick(0, (2.0, 0.0), path=[[0.0, 0.0], [0.5, 0.0]]),
        tick(1, (2.005, 0.0)),  # moved less than 1 cm: nothing to draw
        tick(2, (2.005, 0.0), path=[[0.52, 0.0]]),
        tick(3, (2.005, 0.0), lost=True),
        tick(4, None),
        tick(5, None, path=[[3.0, 3.0], [3.1, 3.0]], replanned=True),
    ]
    updates = _scene_updates(_record(_cfg(tmp_path), ticks).files[0])
    summary = [([(e.id, len(e.cylinders), [(p.x, p.y) for line in e.lines for p in line.points]) for e in u.entities],
                [d.id for d in u.deletions]) for u in updates]
    assert summary == [
        ([("person", 1, []), ("path-0", 0, [(0.0, 0.0), (0.5, 0.0)])], []),
        ([("path-1", 0, [(0.5, 0.0), (0.52, 0.0)])], []),  # the new stretch, joined to the last one
        ([("person", 1, [])], []),  # lost: drawn in another colour
        ([], ["person"]),
        ([("path-2", 0, [(3.0, 3.0), (3.1, 3.0)])], ["path-0", "path-1"]),  # a new plan replaces the path
    ]
    assert updates[2].entities[0].cylinders[0].color != updates[0].entities[0].cylinders[0].color


def test_events_and_ground_truth_read_back(tmp_path: Path) -> None:
    writer = TelemetryWriter(_cfg(tmp_path), wall_clock=lambda: WALL_START)
    with writer:
        with pytest.raises(ValueError, match="unknown log level"):
            writer.write_event(0.0, "loud", "x")
        writer.write_event(0.5, "warning", "laser scan stale", age_s=0.25, device=Path("/dev/ttyUSB1"))
        writer.write_truth(0.5, Pose2D(1.0, 2.0, 0.5), (3.0, 4.0))
        writer.write_truth(0.6, Pose2D(1.5, 2.0, 0.5), None)
    writer.close()  # idempotent
    writer.write_event(1.0, "info", "after close")  # ignored
    rec = read_recording(writer.files[0])
    (event,) = rec.events()
    assert event == (0.5, "warning", "laser scan stale age_s=0.25 device=/dev/ttyUSB1", {"age_s": 0.25, "device": "/dev/ttyUSB1"})
    first, second = rec.truth()
    assert first.t == 0.5 and first.robot == Pose2D(1.0, 2.0, 0.5) and np.array_equal(first.person, [3.0, 4.0])
    assert second.person is None
    assert rec.tick_count == 0 and not rec.truncated


@pytest.mark.parametrize("umask", [0o022, 0o000])
def test_recordings_are_private_to_their_owner_and_group_whatever_the_umask(sim_ticks: list[Tick], tmp_path: Path, umask: int) -> None:
    """Recordings hold depth images of people: 0640 files in 0750 folders, not 0644 in 0755 as a run
    outside systemd once made them. A folder that already exists keeps the mode its owner gave it."""
    existing = stat.S_IMODE(tmp_path.stat().st_mode)
    old = os.umask(umask)
    try:
        target = tmp_path / "runs" / "today"
        writer = _record(_cfg(target, rotate_mb=0.1), sim_ticks[:60])
    finally:
        os.umask(old)
    assert writer.files and all(stat.S_IMODE(p.stat().st_mode) == 0o640 for p in writer.files)
    assert stat.S_IMODE(target.stat().st_mode) == stat.S_IMODE((tmp_path / "runs").stat().st_mode) == 0o750
    assert stat.S_IMODE(tmp_path.stat().st_mode) == existing  # it existed: left as it was


def test_a_damaged_chunk_is_passed_over_and_the_rest_of_the_file_read(sim_ticks: list[Tick], tmp_path: Path) -> None:
    """One bad block in the first chunk once lost the whole rest of the file (and blamed an abrupt stop):
    the summary's chunk index leads past it, and the reader says what it passed over."""
    writer = _record(_cfg(tmp_path, rotate_mb=1.0), sim_ticks)
    path = writer.files[0]
    whole = read_recording(path)
    all_ticks = [t.inputs.t for t in whole.ticks()]
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3 and whole.skipped_chunks == 0 and not whole.truncated
    first = chunks[0]
    data = bytearray(path.read_bytes())
    middle = first.chunk_start_offset + first.chunk_length // 2
    data[middle : middle + 16] = bytes(16)  # a block of zeros inside the first chunk's compressed records
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    rec = read_recording(damaged)
    ticks = [t.inputs.t for t in rec.ticks()]
    assert rec.skipped_chunks == 1 and not rec.truncated
    assert 0 < len(ticks) < len(all_ticks) and ticks == all_ticks[len(all_ticks) - len(ticks) :]  # the rest, in order
    assert rec.tick_count == len(ticks)


FULL_DISK_SCRIPT = """
import resource, signal, sys, time
from pfd.config import load_config, with_overrides
from pfd.daemon.loop import read_inputs, send_outputs
from pfd.daemon.telemetry import TelemetryWriter
from pfd.evaluation.trials import build_bench, build_pipeline
from pfd.sim_drivers.course import load_course

cfg = with_overrides(load_config(None), telemetry={"directory": sys.argv[1]})
course = load_course("short")
bench, devices = build_bench(course, cfg, seed=0)
pipeline = build_pipeline(course, cfg, seed=0)
devices.pan.home()
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, resource.RLIM_INFINITY))  # full within the 4 s run
writer = TelemetryWriter(cfg)
slowest = 0.0
for k in range(120):
    bench.advance(k / 30 - bench.t)
    inp = read_inputs(devices, k / 30)
    out = pipeline.step(inp)
    send_outputs(devices, out)
    started = time.perf_counter()
    writer.write_tick(inp, out)
    slowest = max(slowest, time.perf_counter() - started)
    if k % 30 == 29:
        writer.flush()
writer.close()
print(writer.stats.error)
print(writer.stats.dropped, writer.stats.flushed_ticks, slowest)
"""


def test_a_full_disk_stops_the_recording_not_the_loop(tmp_path: Path) -> None:
    """foxglove-sdk's writer reports a failed write as its own error when the chunk is flushed: it stops the
    recording, which stays readable up to its last good flush, and the loop goes on."""
    script = tmp_path / "full.py"
    script.write_text(FULL_DISK_SCRIPT)
    out_dir = tmp_path / "rec"
    done = subprocess.run([sys.executable, str(script), str(out_dir)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    error, counts = done.stdout.strip().splitlines()[-2:]
    dropped, flushed, slowest = counts.split()
    assert "pfd-" in error and ("I/O" in error or "large" in error), error
    assert int(dropped) > 0 and float(slowest) < 0.05
    assert "telemetry stopped: cannot write the recording" in done.stdout + done.stderr
    rec = read_recording(out_dir)
    assert rec.truncated and 0 < rec.tick_count <= int(flushed)
    assert len(list(rec.ticks())) == rec.tick_count
