"""Kinect v2 driver against the fake pylibfreenect2, the replay backend, the fake itself, and `pfd diag kinect`."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import usb.core
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from structlog.testing import capture_logs

from pfd.config import DetectorConfig, PfdConfig, with_overrides
from pfd.diag.kinect import diagnose_kinect, list_usb_kinects
from pfd.core.readings import KINECT_V1_REGISTERED, KINECT_V2_DEPTH
from pfd.drivers.interfaces import DepthCamera
from pfd.drivers.kinect import (
    TIMESTAMP_UNIT_S,
    KinectCamera,
    KinectDependencyError,
    KinectDisconnectedError,
    KinectNotFoundError,
    KinectPipelineError,
    SequenceTracker,
)
from pfd.drivers.freenect2.sources import binding_error, pipeline_order
from pfd.formats.depth_files import depth_to_metres
from pfd.errors import (
    ConfigError,
    DataFormatError,
    DeviceConnectionError,
    DeviceError,
    DeviceInitError,
)
from pfd.perception.close_range import nearest_blob
from pfd.perception.detector import detect_people
from pfd.formats.pcd import depth_frame_from_pcd, read_pcd
from pfd.sim_drivers.fake_pylibfreenect2 import (
    MAX_MM,
    MIN_MM,
    POISON_MM,
    TICKS_15HZ,
    TICKS_30HZ,
    FakeFreenect2,
    FrameType,
    apply_v2_rules,
    installed,
)

PERSON_PCD = Path(__file__).parent / "data" / "person.pcd"
SHAPE = (424, 512)


def kinect_cfg(**values: Any) -> PfdConfig:
    return with_overrides(PfdConfig(), kinect=values)


def numbered_source(sequence: int, t: float) -> np.ndarray:
    """A wall at (1000 + sequence) mm with a hole in one corner: every frame tells which one it is."""
    mm = np.full(SHAPE, 1000.0 + sequence, dtype=np.float32)
    mm[:40, :50] = 0.0
    return mm


def wait_until(condition: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.005)


@pytest.fixture(autouse=True)
def _headless(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "LIBFREENECT2_PIPELINE"):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def fake() -> Iterator[FakeFreenect2]:
    with installed(FakeFreenect2(step=True, source=numbered_source)) as f:
        yield f


@pytest.fixture
def camera(fake: FakeFreenect2) -> Iterator[KinectCamera]:
    cam = KinectCamera(kinect_cfg())
    cam.open()
    yield cam
    cam.close()


class ManualClock:
    """A clock that only moves when the fake sleeps on it."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(0.0, seconds)


def started(fake: FakeFreenect2, types: int = FrameType.Depth) -> tuple[Any, Any]:
    lib = fake.module
    context = lib.Freenect2()
    device = context.openDevice(context.getDeviceSerialNumber(0), pipeline=lib.CpuPacketPipeline())
    listener = lib.SyncMultiFrameListener(types)
    device.setIrAndDepthFrameListener(listener)
    device.startStreams(rgb=False, depth=True)
    return device, listener


# --- The fake binding ----------------------------------------------------------------------------------


def test_camera_parameters_are_zero_until_the_device_starts() -> None:
    fake = FakeFreenect2(step=True, source=numbered_source)
    lib = fake.module
    context = lib.Freenect2()
    assert context.enumerateDevices() == 1 and isinstance(context.getDeviceSerialNumber(0), bytes)
    device = context.openDevice(0)
    assert vars(device.getIrCameraParams()) == dict.fromkeys(("fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2"), 0.0)
    assert device.getColorCameraParams().fx == 0.0
    device.startStreams(rgb=False, depth=True)
    assert device.getIrCameraParams().fx == pytest.approx(KINECT_V2_DEPTH.fx)
    assert device.getColorCameraParams().fx > 1000


def test_a_reader_that_skips_the_copy_sees_poison() -> None:
    """The check the driver must pass: a view kept past release() holds no depth any more."""
    fake = FakeFreenect2(step=True)  # the default scene: person.pcd seen by a Kinect v2
    _, listener = started(fake)
    frames = listener.waitForNewFrame(milliseconds=100)
    naive = frames["depth"].asarray()  # a view, as pylibfreenect2 gives
    copied = frames[FrameType.Depth].asarray().copy()
    assert naive.shape == SHAPE and naive.dtype == np.float32
    with pytest.raises(RuntimeError, match="before release"):
        listener.waitForNewFrame(milliseconds=100)
    listener.release(frames)
    assert np.all(naive == POISON_MM)
    assert np.all(depth_to_metres(naive) == np.float32(POISON_MM / 1000))  # a false wall, not the scene
    valid = copied[copied > 0]
    assert 0.5 < (copied > 0).mean() < 0.6 and valid.min() == pytest.approx(607.0) and valid.max() <= MAX_MM


def test_pipelines_can_be_absent_or_failing() -> None:
    fake = FakeFreenect2(pipelines={"gl": "fail", "cuda": "absent"})
    lib = fake.module
    with pytest.raises(RuntimeError, match="GLFW"):
        lib.OpenGLPacketPipeline()
    with installed(fake), pytest.raises(ImportError):
        from pylibfreenect2 import CudaPacketPipeline  # noqa: F401
    assert lib.CpuPacketPipeline().name == "cpu" and lib.OpenCLPacketPipeline().name == "cl"


def test_real_time_pacing_late_readers_and_dark_scenes() -> None:
    clock = ManualClock()
    fake = FakeFreenect2(clock=clock, sleep=clock.sleep, source=numbered_source)
    _, listener = started(fake)
    t0 = clock.now

    def take(ms: int) -> tuple[int, int] | None:
        frames = listener.waitForNewFrame(milliseconds=ms)
        if frames is None:
            return None
        depth = frames["depth"]
        out = (depth.sequence, depth.timestamp)
        listener.release(frames)
        return out

    assert take(100) == (0, TICKS_30HZ) and clock.now == pytest.approx(t0 + 1 / 30)
    assert take(10) is None and clock.now == pytest.approx(t0 + 1 / 30 + 0.01)  # a timeout lasts its timeout
    assert take(100) == (1, 2 * TICKS_30HZ) and clock.now == pytest.approx(t0 + 2 / 30)
    clock.now += 0.11  # the reader is late: only the newest frame is there, two are lost
    assert take(100) == (4, 5 * TICKS_30HZ)
    fake.set_dark()
    assert take(200) == (5, 5 * TICKS_30HZ + TICKS_15HZ)
    before = clock.now
    assert take(200) == (6, 5 * TICKS_30HZ + 2 * TICKS_15HZ) and clock.now - before == pytest.approx(1 / 15)


def test_fault_hooks_of_the_fake() -> None:
    fake = FakeFreenect2(step=True, source=numbered_source)
    _, listener = started(fake, FrameType.Depth | FrameType.Ir)

    def take() -> tuple[int, np.ndarray] | None:
        frames = listener.waitForNewFrame(milliseconds=50)
        if frames is None:
            return None
        assert set(frames) == {FrameType.Depth, FrameType.Ir}
        out = (frames["depth"].sequence, frames["depth"].asarray().copy())
        listener.release(frames)
        return out

    assert take()[0] == 0
    fake.drop_frames(2)
    assert take()[0] == 3
    fake.repeat_frames(1)
    assert take()[0] == 3
    fake.time_out(1)
    assert take() is None
    fake.invalid_burst(1, fraction=0.5, value=float("nan"))
    seq, mm = take()
    assert seq == 4 and 0.4 < np.isnan(mm).mean() < 0.6
    fake.unplug()
    assert take() is None and fake.module.Freenect2().enumerateDevices() == 0
    fake.replug()
    assert take() is None  # the old handle stays dead
    fake.fail_open()
    assert fake.module.Freenect2().openDevice(0) is None
    assert fake.module.Freenect2().openDevice(0) is not None


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float32, (6, 7), elements=st.floats(width=32, allow_nan=True, allow_infinity=True)))
def test_v2_rules_keep_only_the_sensor_range(mm: np.ndarray) -> None:
    out = apply_v2_rules(mm)
    inside = (mm >= MIN_MM) & (mm <= MAX_MM)
    assert np.array_equal(out[inside], mm[inside])
    assert np.all(out[~inside] == 0)


# --- Pure parts of the driver ----------------------------------------------------------------------------


@settings(max_examples=80, deadline=None)
@given(hnp.arrays(np.float32, (5, 9), elements=st.floats(width=32, allow_nan=True, allow_infinity=True)))
def test_depth_in_mm_becomes_metres_with_nan_for_no_data(mm: np.ndarray) -> None:
    m = depth_to_metres(mm)
    assert m.dtype == np.float32 and m.shape == mm.shape and not np.shares_memory(m, mm)
    scaled = mm * np.float32(0.001)
    valid = np.isfinite(scaled) & (scaled > 0)
    assert np.array_equal(np.isnan(m), ~valid)
    assert np.array_equal(m[valid], scaled[valid])


@settings(max_examples=80, deadline=None)
@given(st.lists(st.integers(0, 4), min_size=1, max_size=40))
def test_sequence_gaps_and_repeats_are_counted(steps: list[int]) -> None:
    tracker = SequenceTracker()
    seq, accepted = 7, 0
    for step in steps:
        seq += step
        accepted += tracker.observe(seq, seq * TICKS_30HZ)
    assert tracker.repeated == steps[1:].count(0)
    assert tracker.dropped == sum(s - 1 for s in steps[1:] if s > 0)
    assert accepted == len(steps) - tracker.repeated
    if any(s > 0 for s in steps[1:]):
        assert tracker.period_ticks == TICKS_30HZ


def test_a_restarted_device_is_a_new_count_not_a_gap() -> None:
    tracker = SequenceTracker()
    assert tracker.observe(500, 1000) and tracker.observe(0, 266) and tracker.observe(1, 532)
    assert tracker.dropped == 0 and tracker.repeated == 0


@pytest.mark.parametrize(
    ("choice", "display", "env", "order"),
    [
        ("auto", False, "", ("cuda", "cl", "cpu")),
        ("auto", True, "", ("cuda", "cl", "gl", "cpu")),
        ("auto", False, "cpu", ("cpu",)),
        ("auto", False, "bogus", ("cuda", "cl", "cpu")),
        ("gl", False, "cpu", ("gl",)),
    ],
)
def test_pipeline_order(choice: str, display: bool, env: str, order: tuple[str, ...]) -> None:
    assert pipeline_order(choice, display=display, env=env) == order


# --- kinect2 against the fake ------------------------------------------------------------------------------


def test_streams_100_frames_in_order_copied_before_release() -> None:
    params = {"fx": 361.5, "fy": 362.0, "cx": 256.1, "cy": 207.9}
    with installed(FakeFreenect2(step=True, source=numbered_source, ir_params=params)) as fake:
        cam = KinectCamera(kinect_cfg())
        assert isinstance(cam, DepthCamera) and cam.latest() is None
        cam.open()
        frames = [cam.read(1.0) for _ in range(100)]
        health = cam.health()
        cam.close()
    (device,) = fake.devices
    assert device.streams == (False, True) and device.closed and device.pipeline == "cl"  # no display: OpenCL
    assert fake.logger_level == fake.module.LoggerLevel.Warning
    intr = frames[0].intrinsics
    # The device's parameters are for libfreenect2's mirrored image: the principal point comes back mirrored.
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.cy, intr.pixel_offset) == (512, 424, 361.5, 362.0, 207.9, 0.5)
    assert intr.cx == pytest.approx(512 - 256.1)
    sequences = [f.sequence for f in frames]
    assert sequences == sorted(set(sequences))
    for f in frames:  # every frame still shows its own wall: nothing read the buffer after release
        assert f.depth_m.dtype == np.float32 and f.depth_m.shape == SHAPE and not f.depth_m.flags.writeable
        assert f.depth_m[300, 300] == pytest.approx((1000 + f.sequence) / 1000, abs=1e-6)
        assert np.isnan(f.depth_m[:40, :50]).all() and not np.isnan(f.depth_m[40:]).any()
        assert f.device_time_s == pytest.approx((f.sequence + 1) * TICKS_30HZ * TIMESTAMP_UNIT_S)
        assert f.source == "kinect2"
    assert all(b.t >= a.t for a, b in itertools.pairwise(frames))
    assert health.dropped_frames == 0 and health.timeouts == 0 and health.frames >= 100 and health.connected
    assert health.frame_interval_ms == pytest.approx(TICKS_30HZ * 0.125) and health.serial == device.serial
    listener = device.listeners["depth"]
    assert listener.frame_types == FrameType.Depth and listener.releases == device.frames_delivered


def test_missing_binding_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pylibfreenect2", None)  # import fails as when it is not installed
    cam = KinectCamera(kinect_cfg())
    with pytest.raises(KinectDependencyError) as info:
        cam.open()
    assert isinstance(info.value, DeviceInitError) and isinstance(info.value, ImportError)
    message = str(info.value)
    assert 'pip install "pfd[kinect]"' in message and "docs/kinect.md" in message and "\n" not in message
    with pytest.raises(DeviceConnectionError, match="closed"):
        cam.read(0.01)


def test_binding_import_failures_name_their_fix() -> None:
    lib = binding_error(ImportError("libfreenect2.so.0.2: cannot open shared object file: No such file or directory"))
    assert "LD_LIBRARY_PATH" in str(lib)
    assert "setuptools" in str(binding_error(ModuleNotFoundError("No module named 'pkg_resources'", name="pkg_resources")))
    broken = binding_error(ImportError("numpy.core.multiarray failed to import", name="numpy.core.multiarray"))
    assert "rebuild it" in str(broken) and "numpy.core.multiarray" in str(broken)


def test_no_kinect_on_the_bus() -> None:
    with installed(FakeFreenect2(serials=(), step=True)), pytest.raises(KinectNotFoundError) as info:
        KinectCamera(kinect_cfg()).open()
    assert isinstance(info.value, DeviceConnectionError)
    assert "USB 3" in str(info.value) and "udev" in str(info.value)


def test_a_serial_that_is_not_there_names_the_key(fake: FakeFreenect2) -> None:
    with pytest.raises(KinectNotFoundError, match="kinect.serial") as info:
        KinectCamera(kinect_cfg(serial="999")).open()
    assert fake.serials[0] in str(info.value)


def test_open_failure_says_what_to_check(fake: FakeFreenect2) -> None:
    fake.fail_open()
    with pytest.raises(DeviceConnectionError, match="another program"):
        KinectCamera(kinect_cfg()).open()


@pytest.mark.parametrize(
    ("pipelines", "choice", "match"),
    [
        ({"gl": "absent"}, "gl", r"gl is not compiled into libfreenect2.*compiled in: cl, cpu"),
        ({"gl": "fail"}, "gl", r"GLFW.*headless robot use cl, cuda or cpu"),
        ({"cl": "fail", "cpu": "absent"}, "auto", r"cl failed to start.*cpu is not compiled"),
    ],
)
def test_unusable_pipelines_end_with_one_clear_error(pipelines: dict[str, str], choice: str, match: str) -> None:
    with installed(FakeFreenect2(step=True, pipelines=pipelines)) as fake, pytest.raises(KinectPipelineError, match=match) as info:
        KinectCamera(kinect_cfg(pipeline=choice)).open()
    assert "kinect.pipeline" in str(info.value) and not fake.devices


@pytest.mark.parametrize(
    ("pipelines", "display", "choice", "chosen"),
    [
        ({"gl": "ok", "cuda": "ok"}, True, "auto", "cuda"),
        ({"gl": "ok", "cuda": "fail"}, True, "auto", "cl"),
        ({"gl": "ok", "cl": "absent"}, True, "auto", "gl"),
        ({"gl": "ok", "cl": "absent"}, False, "auto", "cpu"),
        ({}, False, "cpu", "cpu"),
    ],
)
def test_pipeline_choice(
    monkeypatch: pytest.MonkeyPatch, pipelines: dict[str, str], display: bool, choice: str, chosen: str
) -> None:
    if display:
        monkeypatch.setenv("DISPLAY", ":0")
    with installed(FakeFreenect2(step=True, source=numbered_source, pipelines=pipelines)) as fake, KinectCamera(kinect_cfg(pipeline=choice)) as cam:
        assert cam.health().pipeline == chosen
    assert fake.devices[0].pipeline == chosen


def test_the_environment_variable_picks_the_pipeline_in_auto(monkeypatch: pytest.MonkeyPatch, fake: FakeFreenect2) -> None:
    monkeypatch.setenv("LIBFREENECT2_PIPELINE", "cpu")
    with KinectCamera(kinect_cfg()):
        pass
    assert fake.devices[0].pipeline == "cpu"


def test_timeouts_drops_repeats_and_bursts_show_in_health(camera: KinectCamera, fake: FakeFreenect2) -> None:
    camera.read(1.0)
    fake.time_out(1)
    fake.drop_frames(3)
    wait_until(lambda: camera.health().timeouts == 1 and camera.health().dropped_frames == 3)
    fake.repeat_frames(2)
    wait_until(lambda: camera.health().repeated_frames == 2)
    fake.invalid_burst(60, fraction=1.0, value=0.0)
    frames = [camera.read(1.0) for _ in range(120)]
    blank = [f for f in frames if np.isnan(f.depth_m).all()]
    assert blank and all(not (f.depth_m == 0).any() for f in frames)  # zeros arrive as NaN
    health = camera.health()
    assert health.connected and health.disconnects == 0 and health.last_error.startswith("no depth frame")
    sequences = [f.sequence for f in frames]
    assert len(set(sequences)) == len(sequences)  # a repeated frame is passed on once


def test_dark_scene_halves_the_frame_rate(camera: KinectCamera, fake: FakeFreenect2) -> None:
    fake.set_dark()
    wait_until(lambda: camera.health().frame_interval_ms == pytest.approx(TICKS_15HZ * 0.125))


def test_disconnect_is_logged_once_and_recovered(camera: KinectCamera, fake: FakeFreenect2) -> None:
    camera.read(1.0)
    with capture_logs() as logs:
        fake.unplug()
        wait_until(lambda: camera.health().disconnects == 1)
        assert not camera.health().connected
        with pytest.raises(KinectDisconnectedError, match="stopped sending frames"):
            while True:  # the frames queued before the loss come first
                camera.read(1.0)
        time.sleep(0.5)  # several attempts to reopen, all finding no device
        fake.replug()
        wait_until(lambda: camera.health().reconnects == 1)
        frame = camera.read(1.0)
    assert frame.sequence < 50 and len(fake.devices) == 2 and fake.devices[0].closed
    faults = [e for e in logs if e["event"] == "kinect_fault"]
    kinds = [e["kind"] for e in faults]
    assert kinds.count("KinectNotFoundError") == 1 and kinds.count("KinectDisconnectedError") == 1
    (back,) = [e for e in logs if e["event"] == "kinect_recovered"]  # once frames flow again
    assert back["disconnects"] == 1 and back["timeouts"] >= 3
    assert camera.health().connected and camera.health().last_error


def test_latest_never_blocks() -> None:
    clock_fake = FakeFreenect2(source=numbered_source)  # real time: the worker sits in 0.5 s waits
    with installed(clock_fake) as fake, KinectCamera(kinect_cfg()) as cam:
        first = cam.read(1.0)
        fake.time_out(100)
        time.sleep(0.05)
        worst = 0.0
        for _ in range(2000):
            t = time.perf_counter()
            latest = cam.latest()
            worst = max(worst, time.perf_counter() - t)
        assert latest is not None and latest.sequence >= first.sequence
        assert worst < 0.005


def test_start_and_stop_are_idempotent(fake: FakeFreenect2) -> None:
    cam = KinectCamera(kinect_cfg())

    async def run() -> None:
        await cam.start()
        await cam.start()
        await asyncio.to_thread(cam.read, 1.0)
        await cam.stop()
        await cam.stop()

    before = threading.active_count()
    asyncio.run(run())
    assert len(fake.devices) == 1 and fake.devices[0].closed
    assert threading.active_count() <= before


# --- Replay ------------------------------------------------------------------------------------------------


def test_replay_of_person_pcd_at_the_configured_rate() -> None:
    expected = depth_frame_from_pcd(read_pcd(PERSON_PCD)).depth_m
    with KinectCamera(kinect_cfg(backend="replay", replay_path=str(PERSON_PCD), replay_rate_hz=20.0)) as cam:
        frames = [cam.read(1.0) for _ in range(8)]
        health = cam.health()
    intervals = np.diff([f.t for f in frames])
    assert np.mean(intervals) == pytest.approx(0.05, rel=0.15)
    assert [f.sequence for f in frames] == list(range(1, 9))  # one file, looped
    for f in frames:
        assert f.intrinsics == KINECT_V1_REGISTERED and f.source == "replay" and f.device_time_s is None
        np.testing.assert_array_equal(f.depth_m, expected)
    assert health.connected and health.fps == pytest.approx(20.0, rel=0.15)


def test_the_detector_finds_the_person_in_the_replayed_capture() -> None:
    with KinectCamera(kinect_cfg(backend="replay", replay_path=str(PERSON_PCD))) as cam:
        frame = cam.read(1.0)
    blob = nearest_blob(frame, DetectorConfig(stride=2))
    assert blob is not None
    assert blob.centroid[2] == pytest.approx(0.754, abs=0.02)
    assert math.degrees(math.atan2(blob.centroid[0], blob.centroid[2])) == pytest.approx(-6.9, abs=0.5)
    near = [p for p in detect_people(frame, 1.3, DetectorConfig()) if p.range < 1.1]
    assert len(near) == 1 and near[0].y > 0


def _write_npy_frames(folder: Path, n: int = 3, shape: tuple[int, int] = SHAPE) -> None:
    folder.mkdir(exist_ok=True)
    for i in range(n):
        depth = np.full(shape, 1.0 + i, dtype=np.float64)
        depth[0, :3] = (0.0, -1.0, np.inf)  # no data, in three spellings
        np.save(folder / f"frame_{i:04d}.npy", depth)


def test_replay_of_a_folder_of_npy_frames_loops(tmp_path: Path) -> None:
    _write_npy_frames(tmp_path)
    with KinectCamera(kinect_cfg(backend="replay", replay_path=str(tmp_path), replay_rate_hz=50.0)) as cam:
        frames = [cam.read(1.0) for _ in range(7)]
    assert [float(f.depth_m[10, 10]) for f in frames] == [1.0, 2.0, 3.0, 1.0, 2.0, 3.0, 1.0]
    assert all(f.intrinsics == KINECT_V2_DEPTH and np.isnan(f.depth_m[0, :3]).all() for f in frames)
    assert np.mean(np.diff([f.t for f in frames])) == pytest.approx(0.02, rel=0.25)


def test_replay_uses_intrinsics_json_and_can_end(tmp_path: Path) -> None:
    _write_npy_frames(tmp_path, shape=(48, 64))
    (tmp_path / "intrinsics.json").write_text(json.dumps({"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24}))
    cfg = kinect_cfg(backend="replay", replay_path=str(tmp_path), replay_rate_hz=100.0, replay_loop=False)
    with KinectCamera(cfg) as cam:
        frames = [cam.read(1.0) for _ in range(3)]
        with pytest.raises(DeviceConnectionError, match="ended after 3 frames"):
            cam.read(1.0)
        assert cam.health().ended
    assert frames[0].intrinsics.fx == 50 and frames[0].intrinsics.pixel_offset == 0.0


@pytest.mark.parametrize("make", ["empty", "missing", "no_frames", "mixed", "not_pcd"])
def test_unusable_replay_paths_name_the_key(tmp_path: Path, make: str) -> None:
    path = {"empty": "", "missing": str(tmp_path / "nope"), "no_frames": str(tmp_path), "mixed": str(tmp_path),
            "not_pcd": str(tmp_path / "a.txt")}[make]
    if make == "mixed":
        _write_npy_frames(tmp_path, 1)
        (tmp_path / "b.pcd").write_bytes(PERSON_PCD.read_bytes())
    if make == "not_pcd":
        Path(path).write_text("x")
    with pytest.raises(ConfigError) as info:
        KinectCamera(kinect_cfg(backend="replay", replay_path=path)).open()
    assert info.value.key == "kinect.replay_path"


def test_a_frame_of_the_wrong_size_stops_the_replay_from_starting(tmp_path: Path) -> None:
    _write_npy_frames(tmp_path, 1, shape=(10, 10))
    with pytest.raises(DataFormatError, match=r"expected \(424, 512\)"):
        KinectCamera(kinect_cfg(backend="replay", replay_path=str(tmp_path))).open()


# --- pfd diag kinect -----------------------------------------------------------------------------------------


class FakeUsbDevice:
    def __init__(self, product: int, bus: int, address: int, speed: int = 4, denied: bool = False) -> None:
        self.idVendor, self.idProduct, self.bus, self.address, self.speed = 0x045E, product, bus, address, speed
        self._denied = denied

    @property
    def serial_number(self) -> str:
        if self._denied:
            raise usb.core.USBError("Access denied (insufficient permissions)", errno=13)
        return "003726551947"


def test_usb_kinects_are_listed_with_a_hint_when_they_cannot_be_opened(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[dict[str, Any]] = []

    def find(**kwargs: Any) -> list[FakeUsbDevice]:
        calls.append(kwargs)
        return [
            FakeUsbDevice(0x02D8, 3, 9, speed=3, denied=True),
            FakeUsbDevice(0x00DB, 1, 2),  # a Microsoft keyboard
            FakeUsbDevice(0x02C4, 2, 4),
            FakeUsbDevice(0x02AE, 1, 5),
        ]

    monkeypatch.setattr(usb.core, "find", find)
    devices = list_usb_kinects()
    assert calls == [{"find_all": True, "idVendor": 0x045E}]
    assert [(d["bus"], d["address"], d["product_id"]) for d in devices] == [(1, 5, "02ae"), (2, 4, "02c4"), (3, 9, "02d8")]
    v1, ok, denied = devices
    assert ok["model"] == "Kinect v2" and ok["openable"] is True and ok["hint"] == "" and ok["speed"] == "super"
    assert denied["openable"] is False and "90-kinect2.rules" in denied["hint"] and "USB 3" in denied["hint"]
    assert v1["model"] == "Kinect v1" and "Kinect v2 only" in v1["hint"]
    json.dumps(devices)


def test_no_usb_backend_gives_an_empty_list(monkeypatch: pytest.MonkeyPatch) -> None:
    def find(**kwargs: Any) -> list[FakeUsbDevice]:
        raise usb.core.NoBackendError("No backend available")

    monkeypatch.setattr(usb.core, "find", find)
    with capture_logs() as logs:
        assert list_usb_kinects() == []
    assert any("libusb" in e.get("note", "") for e in logs)


def test_diagnose_kinect_against_the_fake(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(usb.core, "find", lambda **kwargs: [FakeUsbDevice(0x02C4, 2, 4)])
    with installed(FakeFreenect2(step=True)):  # the default scene: person.pcd as a Kinect v2 sees it
        report = diagnose_kinect(PfdConfig(), frames=20)
    json.dumps(report)
    assert report["ok"] and report["backend"] == "kinect2" and report["frames"] == 20 and report["fps"] > 0
    assert report["usb"][0]["openable"] is True and report["dropped_frames"] == 0
    assert report["intrinsics"]["pixel_offset"] == 0.5 and report["pipeline"] == "cl"
    assert report["depth_m"]["min"] == pytest.approx(0.607, abs=0.002) and report["depth_m"]["max"] <= 4.5
    assert 0.5 < report["valid_fraction"] < 0.6
    assert report["nearest_blob"]["depth"] == pytest.approx(0.76, abs=0.03)
    assert [p for p in report["people"] if p["range"] < 1.1]


def test_diagnose_kinect_fails_with_one_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(usb.core, "find", lambda **kwargs: [])
    with installed(FakeFreenect2(serials=())), pytest.raises(DeviceError, match="finds no Kinect v2"):
        diagnose_kinect(PfdConfig())


def test_diagnose_a_replay() -> None:
    report = diagnose_kinect(kinect_cfg(backend="replay", replay_path=str(PERSON_PCD), replay_rate_hz=60.0), frames=5)
    assert report["ok"] and report["usb"] == [] and report["intrinsics"]["fx"] == 525.0 and report["frames"] == 5
