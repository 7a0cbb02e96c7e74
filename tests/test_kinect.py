"""Kinect v2 driver against the fake pylibfreenect2, the replay backend, the fake itself, and `pfd diag kinect`.

Tests of the camera's worker thread run it on a held virtual clock, with the fake binding's frames paced
on the same clock (:class:`Rig`): the worker is the only thread that moves time, as far as the test lets
it, so frame times and counts are exact. One test measures on the wall clock (``realtime``).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import sys
import threading
import time
from collections.abc import Iterator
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
    REOPEN_BACKOFF_S,
    TIMESTAMP_UNIT_S,
    KinectCamera,
    KinectDependencyError,
    KinectDisconnectedError,
    KinectFrame,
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
    DeviceTimeoutError,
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
from pfd.sim_drivers.virtual_clock import STALL_S, VirtualClock

PERSON_PCD = Path(__file__).parent / "data" / "person.pcd"
SHAPE = (424, 512)


def kinect_cfg(**values: Any) -> PfdConfig:
    return with_overrides(PfdConfig(), kinect=values)


def numbered_source(sequence: int, t: float) -> np.ndarray:
    """A wall at (1000 + sequence) mm with a hole in one corner: every frame tells which one it is."""
    mm = np.full(SHAPE, 1000.0 + sequence, dtype=np.float32)
    mm[:40, :50] = 0.0
    return mm


@pytest.fixture(autouse=True)
def _headless(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "LIBFREENECT2_PIPELINE"):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def fake() -> Iterator[FakeFreenect2]:
    with installed(FakeFreenect2(step=True, source=numbered_source)) as f:
        yield f


START_S = 100.0
"""Where the virtual clocks of these tests start."""
PERIOD_S = 1 / 30
"""The fake sensor's frame period in a lit scene."""
STEP_S = 0.01
"""Virtual time :meth:`Rig.read` lets run between looks for a frame (less than a frame period)."""


class Rig:
    """A camera and the fake binding on one held virtual clock; a context manager (installs the fake and
    opens the camera, then closes both).

    The fake's frame waits and the worker's own waits are on the clock, and the worker is the only thread
    moving it, as far as :meth:`run` lets it; the test then takes what has arrived (reads that never wait),
    so every time and count is exact and no wall time is waited for.
    """

    def __init__(self, cfg: PfdConfig | None = None, **fake_options: Any) -> None:
        self.clock = VirtualClock(START_S)
        self.clock.hold()
        options = {"source": numbered_source, **fake_options}
        self.fake = FakeFreenect2(clock=self.clock, sleep=self.clock.sleep, **options)
        self.camera = KinectCamera(cfg or kinect_cfg(), clock=self.clock, sleeper=self.clock)
        self._binding = contextlib.ExitStack()

    def __enter__(self) -> Rig:
        self._binding.enter_context(installed(self.fake))
        self.camera.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.clock.release()  # the worker, held in a wait, goes on and sees that it is stopping
        self.camera.close()
        self._binding.close()

    def run(self, seconds: float) -> None:
        """Let the worker run on for ``seconds`` of virtual time (a worker that has ended, as a replay
        without looping does, waits no more: release the clock instead)."""
        self.clock.advance(seconds)

    def arrived(self) -> list[KinectFrame]:
        """The frames the camera holds and no read has taken yet, in order."""
        out = []
        while True:
            try:
                out.append(self.camera.read(0.0))
            except DeviceTimeoutError:
                return out

    def read(self, timeout: float = 1.0) -> KinectFrame:
        """The next frame, letting virtual time run up to ``timeout``; the camera's errors as :meth:`KinectCamera.read`."""
        deadline = self.clock() + timeout
        while True:
            try:
                return self.camera.read(0.0)
            except DeviceTimeoutError:
                if self.clock() >= deadline:
                    raise
            self.run(STEP_S)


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
    clock = VirtualClock(START_S)  # free-running: the fake's waits move it
    fake = FakeFreenect2(clock=clock, sleep=clock.sleep, source=numbered_source)
    _, listener = started(fake)
    t0 = clock()

    def take(ms: int) -> tuple[int, int] | None:
        frames = listener.waitForNewFrame(milliseconds=ms)
        if frames is None:
            return None
        depth = frames["depth"]
        out = (depth.sequence, depth.timestamp)
        listener.release(frames)
        return out

    assert take(100) == (0, TICKS_30HZ) and clock() == pytest.approx(t0 + 1 / 30)
    assert take(10) is None and clock() == pytest.approx(t0 + 1 / 30 + 0.01)  # a timeout lasts its timeout
    assert take(100) == (1, 2 * TICKS_30HZ) and clock() == pytest.approx(t0 + 2 / 30)
    clock.sleep(0.11)  # the reader is late: only the newest frame is there, two are lost
    assert take(100) == (4, 5 * TICKS_30HZ)
    fake.set_dark()
    assert take(200) == (5, 5 * TICKS_30HZ + TICKS_15HZ)
    before = clock()
    assert take(200) == (6, 5 * TICKS_30HZ + 2 * TICKS_15HZ) and clock() - before == pytest.approx(1 / 15)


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


def test_streams_100_frames_in_order_at_30_hz_copied_before_release() -> None:
    params = {"fx": 361.5, "fy": 362.0, "cx": 256.1, "cy": 207.9}
    rig = Rig(ir_params=params)
    assert isinstance(rig.camera, DepthCamera) and rig.camera.latest() is None
    with rig:
        frames = [rig.read() for _ in range(100)]
        health = rig.camera.health()
    fake = rig.fake
    (device,) = fake.devices
    assert device.streams == (False, True) and device.closed and device.pipeline == "cl"  # no display: OpenCL
    assert fake.logger_level == fake.module.LoggerLevel.Warning
    intr = frames[0].intrinsics
    # The device's parameters are for libfreenect2's mirrored image: the principal point comes back mirrored.
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.cy, intr.pixel_offset) == (512, 424, 361.5, 362.0, 207.9, 0.5)
    assert intr.cx == pytest.approx(512 - 256.1)
    assert [f.sequence for f in frames] == list(range(100))
    first = frames[0]
    for f in frames:  # every frame still shows its own wall: nothing read the buffer after release
        assert f.depth_m.dtype == np.float32 and f.depth_m.shape == SHAPE and not f.depth_m.flags.writeable
        assert f.depth_m[300, 300] == pytest.approx((1000 + f.sequence) / 1000, abs=1e-6)
        assert np.isnan(f.depth_m[:40, :50]).all() and not np.isnan(f.depth_m[40:]).any()
        assert f.device_time_s == pytest.approx((f.sequence + 1) * TICKS_30HZ * TIMESTAMP_UNIT_S)
        assert f.received == pytest.approx(START_S + (f.sequence + 1) * PERIOD_S)
        # Stamped on the device's clock from the first frame's arrival less kinect.latency_s.
        assert f.t == pytest.approx(first.received - 0.02 + (f.device_time_s - first.device_time_s))
        assert f.source == "kinect2"
    assert all(b.t > a.t for a, b in itertools.pairwise(frames))
    assert health.frames == 100 and health.dropped_frames == 0 and health.repeated_frames == 0 and health.timeouts == 0
    assert health.connected and health.skipped_by_reader == 0 and health.fps == pytest.approx(30.0)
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


def test_drops_repeats_timeouts_and_bursts_show_in_health() -> None:
    """Drops and bursts start with the frame the worker waits for, timeouts and repeats with its next wait;
    frame n is due n + 1 periods after the start."""
    timeout = 0.25  # 7.5 frame periods: a timeout never ends on a frame's time
    with Rig(kinect_cfg(timeout_s=timeout)) as rig:
        camera, fake = rig.camera, rig.fake

        def take(seconds: float) -> list[int]:
            rig.run(seconds)
            return [f.sequence for f in rig.arrived()]

        assert take(0.25) == list(range(7))
        fake.drop_frames(3)
        assert take(0.24) == [10, 11, 12, 13] and camera.health().dropped_frames == 3
        fake.repeat_frames(2)
        assert take(0.10) == [14, 15, 16]  # 14 came three times, passed on once
        assert camera.health().repeated_frames == 2
        fake.time_out(1)
        rig.run(0.5)
        late = rig.arrived()
        # 17, then a wait that lasts its whole timeout; the sensor ran on, and the listener has its newest frame.
        assert [f.sequence for f in late] == [17, *range(24, 32)]
        assert late[1].received - late[0].received == pytest.approx(timeout)
        health = camera.health()
        assert health.timeouts == 1 and health.dropped_frames == 3 + 6 and health.last_error.startswith("no depth frame")
        fake.invalid_burst(60, fraction=1.0, value=0.0)
        frames = [rig.read() for _ in range(120)]
        health = camera.health()
    assert [f.sequence for f in frames] == list(range(32, 152))  # no repeat or loss in between
    assert [bool(np.isnan(f.depth_m).all()) for f in frames] == [True] * 60 + [False] * 60
    assert not any((f.depth_m == 0).any() for f in frames)  # zeros arrive as NaN
    assert health.connected and health.disconnects == 0 and health.timeouts == 1
    assert health.dropped_frames == 9 and health.repeated_frames == 2
    assert health.valid_fraction == pytest.approx(1 - 40 * 50 / (SHAPE[0] * SHAPE[1]))


def test_dark_scene_halves_the_frame_rate() -> None:
    with Rig() as rig:
        rig.run(0.51)
        lit = rig.arrived()
        assert len(lit) == 15 and rig.camera.health().frame_interval_ms == pytest.approx(TICKS_30HZ * 0.125)
        rig.fake.set_dark()
        dark = [rig.read() for _ in range(40)]  # the frame the worker waits for is the first at 15 Hz
        health = rig.camera.health()
    assert [f.sequence for f in lit + dark] == list(range(55))
    assert dark[0].received == pytest.approx(START_S + 16 * PERIOD_S)
    assert np.diff([f.received for f in dark]) == pytest.approx([1 / 15] * 39)
    assert np.diff([f.device_time_s for f in lit[-1:] + dark]) == pytest.approx([TICKS_15HZ * TIMESTAMP_UNIT_S] * 40)
    assert health.frame_interval_ms == pytest.approx(TICKS_15HZ * 0.125)
    assert health.fps == pytest.approx(15.0) and health.dropped_frames == 0


def test_disconnect_is_logged_once_and_recovered() -> None:
    with Rig() as rig, capture_logs() as logs:
        camera, fake = rig.camera, rig.fake
        rig.run(0.51)
        assert len(rig.arrived()) == 15
        fake.unplug()
        # The frame in flight arrives; then three timeouts of kinect.timeout_s (0.5 s) in a row are a loss.
        lost = START_S + 16 * PERIOD_S + 3 * 0.5
        rig.clock.run_until(lost - 0.01)
        health = camera.health()
        assert health.connected and health.timeouts == 2 and health.disconnects == 0
        rig.clock.run_until(lost + 0.01)
        health = camera.health()
        assert not health.connected and health.timeouts == 3 and health.disconnects == 1
        assert camera.read(0.0).sequence == 15  # the frames queued before the loss come first
        with pytest.raises(KinectDisconnectedError, match="stopped sending frames"):
            camera.read(0.0)
        # Attempts to reopen with a doubling backoff (0.1, 0.2, 0.4 s), all finding no device on the bus.
        first = REOPEN_BACKOFF_S[0]
        rig.clock.run_until(lost + 10 * first)
        assert fake.enumerated_at == pytest.approx([START_S, lost + first, lost + 3 * first, lost + 7 * first])
        assert camera.health().reconnects == 0 and len(fake.devices) == 1
        fake.replug()
        back_at = lost + 15 * first  # the next attempt, 8 * first later, opens it
        rig.clock.run_until(back_at + 0.01)
        health = camera.health()
        assert health.reconnects == 1 and health.connected and fake.enumerated_at[4:] == pytest.approx([back_at])
        frame = rig.read()
    assert frame.sequence == 0 and frame.received == pytest.approx(back_at + PERIOD_S)  # a new device counts anew
    assert len(fake.devices) == 2 and fake.devices[0].closed
    kinds = [e["kind"] for e in logs if e["event"] == "kinect_fault"]
    assert kinds == ["DeviceTimeoutError", "KinectDisconnectedError", "KinectNotFoundError"]  # each once
    (back,) = [e for e in logs if e["event"] == "kinect_recovered"]  # once frames flow again
    assert back["disconnects"] == 1 and back["timeouts"] == 3 and back["reconnects"] == 1
    assert health.last_error  # what went wrong stays readable after the recovery


def test_a_reader_in_another_thread_waits_on_the_cameras_clock() -> None:
    """read() moves no clock: the worker wakes it, with a frame or with a timeout past the reader's deadline."""
    timeout = 5.0
    rig = Rig()
    deadline_read = threading.Event()

    def clock() -> float:
        if threading.current_thread().name == "reader":
            deadline_read.set()
        return rig.clock()

    rig.camera = KinectCamera(kinect_cfg(timeout_s=timeout), clock=clock, sleeper=rig.clock)
    with rig:

        def read(wait: float) -> tuple[int | None, int]:
            """The frame's sequence (None after a timeout) and the camera's timeouts so far, when read() returns."""
            try:
                sequence: int | None = rig.camera.read(wait).sequence
            except DeviceTimeoutError:
                sequence = None
            return sequence, rig.camera.health().timeouts

        first = asyncio.run(rig.clock.pace(asyncio.to_thread(read, 60.0), tick=STEP_S))
        assert first == (0, 0)  # when the first frame came, 1/30 s in
        rig.fake.time_out(3)  # the waits after the one the worker is in last the whole timeout: no frame comes
        rig.run(0.04)
        last = rig.arrived()[-1].received  # the frame the worker was waiting for
        results: list[tuple[int | None, int]] = []
        reader = threading.Thread(target=lambda: results.append(read(1.5 * timeout)), name="reader")
        reader.start()
        assert deadline_read.wait(STALL_S)  # before time moves on
        rig.clock.run_until(last + timeout + 0.01)
        assert reader.is_alive() and rig.camera.health().timeouts == 1  # woken, and waiting on
        rig.clock.run_until(last + 2 * timeout + 0.01)
        reader.join(STALL_S)
    assert results == [(None, 2)]


@pytest.mark.realtime
def test_latest_never_blocks_on_an_idle_machine() -> None:
    """On the wall clock: while the worker sits in the library's wait, latest() answers at once."""
    waiting = threading.Event()

    def sleep(seconds: float) -> None:
        waiting.set()
        time.sleep(seconds)

    with installed(FakeFreenect2(source=numbered_source, sleep=sleep)) as fake, KinectCamera(kinect_cfg()) as cam:
        first = cam.read(1.0)
        fake.time_out(100)  # from the next wait on, each lasts kinect.timeout_s (0.5 s)
        waiting.clear()
        assert waiting.wait(1.0)  # the worker is in a wait
        worst = 0.0
        for _ in range(2000):
            t = time.perf_counter()
            latest = cam.latest()
            worst = max(worst, time.perf_counter() - t)
        assert latest is not None and latest.sequence >= first.sequence
        assert worst < 0.005


def test_start_and_stop_are_idempotent() -> None:
    clock = VirtualClock(START_S)
    fake = FakeFreenect2(source=numbered_source, clock=clock, sleep=clock.sleep)
    cam = KinectCamera(kinect_cfg(), clock=clock, sleeper=clock)

    async def run() -> KinectFrame:
        await clock.pace(cam.start())
        await clock.pace(cam.start())
        frame = await clock.pace(asyncio.to_thread(cam.read, 1.0))
        await clock.pace(cam.stop(), last=True)
        await cam.stop()
        return frame

    before = threading.active_count()
    with installed(fake):
        frame = asyncio.run(run())
    assert frame.sequence == 0 and frame.received == pytest.approx(START_S + PERIOD_S)
    assert len(fake.devices) == 1 and fake.devices[0].closed and cam.latest() is not None
    assert threading.active_count() <= before


# --- Replay ------------------------------------------------------------------------------------------------


def test_replay_of_person_pcd_at_the_configured_rate() -> None:
    expected = depth_frame_from_pcd(read_pcd(PERSON_PCD)).depth_m
    with Rig(kinect_cfg(backend="replay", replay_path=str(PERSON_PCD), replay_rate_hz=20.0)) as rig:
        frames = [rig.read() for _ in range(8)]
        health = rig.camera.health()
    assert [f.received for f in frames] == pytest.approx([START_S + 0.05 * i for i in range(8)])  # the first at once
    assert [f.t for f in frames] == pytest.approx([f.received - 0.02 for f in frames])  # arrival less kinect.latency_s
    assert [f.sequence for f in frames] == list(range(1, 9))  # one file, looped
    for f in frames:
        assert f.intrinsics == KINECT_V1_REGISTERED and f.source == "replay" and f.device_time_s is None
        np.testing.assert_array_equal(f.depth_m, expected)
    assert health.connected and health.fps == pytest.approx(20.0) and health.frames == 8 and health.timeouts == 0


def test_the_detector_finds_the_person_in_the_replayed_capture() -> None:
    with Rig(kinect_cfg(backend="replay", replay_path=str(PERSON_PCD))) as rig:
        frame = rig.read()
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
    with Rig(kinect_cfg(backend="replay", replay_path=str(tmp_path), replay_rate_hz=50.0)) as rig:
        frames = [rig.read() for _ in range(7)]
    assert [float(f.depth_m[10, 10]) for f in frames] == [1.0, 2.0, 3.0, 1.0, 2.0, 3.0, 1.0]
    assert all(f.intrinsics == KINECT_V2_DEPTH and np.isnan(f.depth_m[0, :3]).all() for f in frames)
    assert np.diff([f.t for f in frames]) == pytest.approx([0.02] * 6)  # the loop keeps the pace


def test_replay_uses_intrinsics_json_and_can_end(tmp_path: Path) -> None:
    _write_npy_frames(tmp_path, shape=(48, 64))
    (tmp_path / "intrinsics.json").write_text(json.dumps({"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24}))
    cfg = kinect_cfg(backend="replay", replay_path=str(tmp_path), replay_rate_hz=100.0, replay_loop=False)
    with Rig(cfg) as rig:
        frames = [rig.read() for _ in range(3)]
        rig.clock.release()  # the worker ends: let it run to its end on its own
        with pytest.raises(DeviceConnectionError, match="ended after 3 frames"):
            rig.camera.read(1.0)
        assert rig.camera.health().ended
        assert rig.clock() == pytest.approx(START_S + 0.03)  # when the fourth frame would have been due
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
