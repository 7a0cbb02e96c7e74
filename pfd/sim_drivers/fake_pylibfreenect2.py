"""A stand-in for the pylibfreenect2 binding, so pfd's Kinect v2 backend runs unchanged without a Kinect.

:class:`FakeFreenect2` holds what a test or the bench configures (devices on the bus, compiled-in
pipelines, frame content, timing, faults); its :attr:`~FakeFreenect2.module` has the binding's import
names and call shapes, and :func:`installed` puts that module in ``sys.modules["pylibfreenect2"]`` for
the length of a ``with`` block.

Three traits of the real binding are kept on purpose because backends trip on them: ``Frame.asarray()`` is
a view of the listener's buffer, which this fake overwrites with :data:`POISON_MM` on ``release()`` (a
backend that forgets to copy reads a wall at 0.777 m instead of the scene); camera parameters read all
zeros until the device is started; and every image is mirrored, left and right swapped, with camera
parameters for the mirrored image, as libfreenect2's are (OpenKinect/libfreenect2 issue #172: "all images
are mirrored"). A scene source renders what the camera sees the right way round; the fake mirrors it. Depth is float32 millimetres, 424 x 512, with values outside
0.5-4.5 m set to 0 as libfreenect2's default depth configuration does.
"""

from __future__ import annotations

import math
import sys
import threading
import time
import types
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from enum import IntEnum
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from pfd.core.readings import KINECT_V2_DEPTH, CameraIntrinsics
from pfd.formats.pcd import PointCloud, read_pcd

MODULE_NAME = "pylibfreenect2"
WIDTH, HEIGHT = 512, 424
COLOR_WIDTH, COLOR_HEIGHT = 1920, 1080
TICKS_30HZ = 266
"""Device timestamp step per frame at 30 Hz, in libfreenect2's units of 0.125 ms."""
TICKS_15HZ = 533
"""... and at 15 Hz, the rate the sensor drops to in dark scenes."""
POISON_MM = 777.0
"""What a released depth buffer holds: plausible depth, so a reader that kept the view sees a wrong wall."""
MIN_MM, MAX_MM = 500.0, 4500.0
"""libfreenect2's default MinDepth and MaxDepth: anything outside reads 0 (no data)."""
DEFAULT_SERIAL = "003726551947"

_MIRRORED = KINECT_V2_DEPTH.mirrored()
DEVICE_IR_PARAMS: dict[str, float] = {
    "fx": _MIRRORED.fx, "fy": _MIRRORED.fy, "cx": _MIRRORED.cx, "cy": _MIRRORED.cy,
    "k1": 0.0905474, "k2": -0.26819, "k3": 0.0950862, "p1": 0.0, "p2": 0.0,
}
"""IR parameters the fake device reports after start: those of the mirrored image of a camera that sees as
:data:`KINECT_V2_DEPTH`, which scene sources project with (pass ``ir_params`` to tell a device's own
values from the defaults)."""
DEVICE_COLOR_PARAMS: dict[str, float] = {"fx": 1059.9718, "fy": 1059.9718, "cx": 975.7193, "cy": 545.9533}

PIPELINE_CLASSES = {
    "cpu": "CpuPacketPipeline",
    "cl": "OpenCLPacketPipeline",
    "gl": "OpenGLPacketPipeline",
    "cuda": "CudaPacketPipeline",
}
DEFAULT_PIPELINES = {"cpu": "ok", "cl": "ok", "gl": "absent", "cuda": "absent"}
"""Each pipeline is "ok", "absent" (not compiled in: the class does not exist) or "fail" (construction raises)."""
PIPELINE_FAILURES = {
    "cpu": "CPU depth processor failed to allocate its tables",
    "cl": "OpenCLDepthPacketProcessor: no OpenCL platform found",
    "gl": "Failed to initialize GLFW. (No monitors found)",
    "cuda": "CUDADepthPacketProcessor: no CUDA-capable device is detected",
}

DepthSource = Callable[[int, float], NDArray[np.float32]]
"""``source(sequence, t) -> (424, 512) float32 millimetres``: the scene in front of the fake sensor."""


class FrameType(IntEnum):
    """The binding's frame type flags (combine with ``|``)."""

    Color = 1
    Ir = 2
    Depth = 4


class LoggerLevel(IntEnum):
    NONE = 0
    Error = 1
    Warning = 2
    Info = 3
    Debug = 4


_KEYS = {"color": FrameType.Color, "ir": FrameType.Ir, "depth": FrameType.Depth}


def v2_depth_from_cloud(cloud: PointCloud, intrinsics: CameraIntrinsics = KINECT_V2_DEPTH) -> NDArray[np.float32]:
    """An organised cloud (metres, optical frame) seen by a Kinect v2: (H, W) float32 millimetres, 0 = no data.

    Each point lands on pixel ``(fx x / z + cx - offset, fy y / z + cy - offset)``, rounded; where several
    land on one pixel the nearest is kept. Pixels nothing lands on stay 0, as invalid depth does.
    """
    x, y, z = (np.asarray(cloud.fields[k], dtype=np.float64).ravel() for k in ("x", "y", "z"))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(z) & (z > 0)
    x, y, z = x[ok], y[ok], z[ok]
    u = np.rint(intrinsics.fx * x / z + intrinsics.cx - intrinsics.pixel_offset).astype(np.intp)
    v = np.rint(intrinsics.fy * y / z + intrinsics.cy - intrinsics.pixel_offset).astype(np.intp)
    inside = (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    zbuf = np.full(intrinsics.width * intrinsics.height, np.inf)
    np.minimum.at(zbuf, v[inside] * intrinsics.width + u[inside], z[inside] * 1000.0)
    zbuf[~np.isfinite(zbuf)] = 0.0
    return apply_v2_rules(zbuf.reshape(intrinsics.height, intrinsics.width).astype(np.float32))


def apply_v2_rules(mm: NDArray[np.floating], out: NDArray[np.float32] | None = None) -> NDArray[np.float32]:
    """Depth as libfreenect2 delivers it: float32 mm, with anything outside 0.5-4.5 m (or not finite) as 0."""
    out = np.empty(np.shape(mm), dtype=np.float32) if out is None else out
    np.copyto(out, mm, casting="unsafe")
    out[~((out >= MIN_MM) & (out <= MAX_MM))] = 0.0
    return out


def person_source(path: str | Path) -> DepthSource:
    """A still scene: the person.pcd capture (or any organised cloud in metres) reprojected into the v2 image."""
    mm = v2_depth_from_cloud(read_pcd(path))
    mm.setflags(write=False)
    return lambda sequence, t: mm


PERSON_PCD = Path(__file__).resolve().parents[2] / "tests" / "data" / "person.pcd"
"""The capture the default scene is made of (it ships with pfd's source tree)."""


# --- The binding's value classes -----------------------------------------------------------------


class IrCameraParams:
    """Depth-camera intrinsics and distortion, as libfreenect2 reads them from the device."""

    def __init__(self, values: Mapping[str, float] | None = None) -> None:
        v = values or {}
        for key in ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2"):
            setattr(self, key, float(v.get(key, 0.0)))


class ColorCameraParams:
    def __init__(self, values: Mapping[str, float] | None = None) -> None:
        v = values or {}
        for key in ("fx", "fy", "cx", "cy"):
            setattr(self, key, float(v.get(key, 0.0)))


class Frame:
    """One frame of a wait: a view over the listener's buffer, as the binding's frames are."""

    def __init__(self, data: NDArray[np.uint8], frame_type: FrameType, width: int, height: int) -> None:
        self._data = data
        self.frame_type = frame_type
        self.width = width
        self.height = height
        self.bytes_per_pixel = 4
        self.timestamp = 0
        self.sequence = 0
        self.exposure = 0.0
        self.gain = 0.0
        self.gamma = 0.0

    def asarray(self, dtype: Any = None) -> NDArray[Any]:
        """A view (never a copy) of the frame's buffer: (H, W) float32 for depth and IR, (H, W, 4) uint8 for colour."""
        if dtype is None:
            dtype = np.uint8 if self.frame_type == FrameType.Color else np.float32
        if dtype == np.uint8:
            return self._data.reshape(self.height, self.width, 4)
        if dtype == np.float32:
            return self._data.view(np.float32).reshape(self.height, self.width)
        raise ValueError("np.uint8 or np.float32 is only supported")


class FrameMap(Mapping[Any, Frame]):
    """The frames of one wait, by ``"depth"``, ``FrameType.Depth`` or ``4`` (and likewise ir, color)."""

    def __init__(self, frames: dict[FrameType, Frame]) -> None:
        self._frames = frames

    def __getitem__(self, key: object) -> Frame:
        kind = _KEYS.get(key.lower()) if isinstance(key, str) else key
        if kind not in self._frames:
            raise KeyError(key)
        return self._frames[FrameType(cast(int, kind))]  # one of the keys, so a FrameType or its int

    def __iter__(self) -> Iterator[FrameType]:
        return iter(self._frames)

    def __len__(self) -> int:
        return len(self._frames)


class PacketPipeline:
    """Base of the depth-processing pipelines; ``name`` is libfreenect2's short name (cpu, cl, gl, cuda)."""

    name = ""

    def __init__(self, *args: object, **kwargs: object) -> None:
        """Takes the real classes' arguments (device_id, debug) and has no use for them."""


class _FailingPipeline(PacketPipeline):
    error = ""

    def __init__(self, *args: object, **kwargs: object) -> None:
        raise RuntimeError(self.error)


class _Logger:
    def __init__(self, level: int) -> None:
        self._level = LoggerLevel(level)

    def level(self) -> LoggerLevel:
        return self._level


# --- The listener and the device -----------------------------------------------------------------


class SyncMultiFrameListener:
    """Hands out the device's newest frames; ``release`` must follow every successful wait."""

    def __init__(self, frame_types: int = FrameType.Color | FrameType.Ir | FrameType.Depth) -> None:
        self.frame_types = int(frame_types)
        self._device: Freenect2Device | None = None
        self._buffers: dict[FrameType, NDArray[np.uint8]] = {}
        self._outstanding: FrameMap | None = None
        self.releases = 0

    def hasNewFrame(self) -> bool:
        return self._device is not None and self._device._frame_ready()

    def waitForNewFrame(self, frame_map: FrameMap | None = None, milliseconds: int | None = None) -> FrameMap | None:
        """The next frames, or None when none came within ``milliseconds`` (None: wait for ever)."""
        if frame_map is not None and not isinstance(frame_map, FrameMap):
            raise TypeError(f"Argument 'frame_map' has incorrect type (expected FrameMap, got {type(frame_map).__name__})")
        if self._outstanding is not None:
            raise RuntimeError("waitForNewFrame called again before release() of the previous frames")
        if self._device is None:
            raise RuntimeError("this listener is not attached to a device: it would wait for ever")
        frames = self._device._wait(self, milliseconds)
        if frames is not None and frame_map is not None:  # the C++ style: fill the caller's map
            frame_map._frames, frames = frames._frames, frame_map
        self._outstanding = frames
        return frames

    def release(self, frame_map: FrameMap) -> None:
        """Give the buffers back: the fake poisons them, as reuse by the next frame would overwrite them."""
        for kind, frame in frame_map._frames.items():
            if kind == FrameType.Color:
                frame._data[:] = 0x7F
            else:
                frame._data.view(np.float32)[:] = POISON_MM
        if frame_map is self._outstanding:
            self._outstanding = None
            self.releases += 1

    def _buffer(self, kind: FrameType) -> NDArray[np.uint8]:
        if kind not in self._buffers:
            w, h = (COLOR_WIDTH, COLOR_HEIGHT) if kind == FrameType.Color else (WIDTH, HEIGHT)
            self._buffers[kind] = np.zeros(w * h * 4, dtype=np.uint8)
        return self._buffers[kind]


class Freenect2Device:
    """One opened fake Kinect v2: a depth stream paced at 30 Hz (15 Hz when dark) or stepped."""

    def __init__(self, fake: FakeFreenect2, serial: str, pipeline: str) -> None:
        self.fake = fake
        self.serial = serial
        self.pipeline = pipeline
        self.started = False
        self.closed = False
        self.dead = False
        """Unplugged while open: the handle never streams again, even after the device is back."""
        self.has_started = False
        """The parameters are read from the device at the first start and kept."""
        self.streams: tuple[bool, bool] = (False, False)
        self.listeners: dict[str, SyncMultiFrameListener] = {}
        self.frames_delivered = 0
        self._sequence = -1
        self._timestamp = 0
        self._t = 0.0
        self._due = 0.0
        self._last: tuple[int, int, float, NDArray[np.float32]] | None = None
        self._rng = np.random.default_rng(fake.seed)

    def getSerialNumber(self) -> bytes:
        return self.serial.encode()

    def getFirmwareVersion(self) -> bytes:
        return b"2.3.3913.0"

    def getIrCameraParams(self) -> IrCameraParams:
        return IrCameraParams(self.fake.ir_params if self.has_started else None)

    def getColorCameraParams(self) -> ColorCameraParams:
        return ColorCameraParams(DEVICE_COLOR_PARAMS if self.has_started else None)

    def setColorFrameListener(self, listener: SyncMultiFrameListener) -> None:
        self._attach("color", listener)

    def setIrAndDepthFrameListener(self, listener: SyncMultiFrameListener) -> None:
        self._attach("depth", listener)

    def start(self) -> None:
        self.startStreams(rgb=True, depth=True)

    def startStreams(self, rgb: bool, depth: bool) -> None:
        if self.closed:
            raise RuntimeError("the device is closed")
        self.started = self.has_started = True
        self.streams = (bool(rgb), bool(depth))
        self._t = self._due = self.fake.clock()
        self._due += self.fake.period

    def stop(self) -> None:
        self.started = False

    def close(self) -> None:
        self.started, self.closed = False, True

    def _attach(self, stream: str, listener: SyncMultiFrameListener) -> None:
        if not isinstance(listener, SyncMultiFrameListener):
            raise TypeError("expected a SyncMultiFrameListener")
        self.listeners[stream] = listener
        listener._device = self

    def _streaming(self) -> bool:
        return self.started and self.streams[1] and not (self.closed or self.dead)

    def _frame_ready(self) -> bool:
        return self._streaming() and (self.fake.step or self.fake.clock() >= self._due)

    def _idle(self, milliseconds: int | None) -> None:
        """Nothing comes: a wait lasts its whole timeout (at once in step mode)."""
        if milliseconds is None:
            raise RuntimeError("no frame will ever come, and the wait has no timeout")
        if not self.fake.step:
            self.fake.sleep(milliseconds / 1000.0)

    def _next_frame(self, deadline: float) -> bool:
        """Advance to the newest sensor frame due by ``deadline``; older undelivered ones are lost (gaps)."""
        fake = self.fake
        if fake.step:
            self._advance(1)
            return True
        while True:
            now = fake.clock()
            if now >= self._due:
                missed = int((now - self._due) // fake.period)
                self._due += missed * fake.period
                self._advance(missed + 1)
                return True
            if self._due > deadline:
                fake.sleep(max(0.0, deadline - now))
                return False
            fake.sleep(self._due - now)

    def _advance(self, n: int) -> None:
        fake = self.fake
        self._sequence += n
        self._timestamp += n * (TICKS_15HZ if fake.dark else TICKS_30HZ)
        if fake.step:
            self._t += n * fake.period
        else:
            self._t = self._due
            self._due += fake.period

    def _wait(self, listener: SyncMultiFrameListener, milliseconds: int | None) -> FrameMap | None:
        fake = self.fake
        if not self._streaming() or fake._take("timeouts"):
            self._idle(milliseconds)
            return None
        if self._last is not None and fake._take("repeat"):
            sequence, timestamp, t, mm = self._last
        else:
            deadline = math.inf if milliseconds is None else fake.clock() + milliseconds / 1000.0
            while True:
                if not self._next_frame(deadline):
                    return None
                if not fake._take("drop"):
                    break
            sequence, timestamp, t = self._sequence, self._timestamp, self._t
            mm = apply_v2_rules(fake.render(sequence, t))
            if fake.mirror:
                mm = mm[:, ::-1]
            burst = fake._take("invalid")
            if burst:
                fraction, value = burst
                mm[self._rng.random(mm.shape) < fraction] = value
            self._last = (sequence, timestamp, t, mm)
        self.frames_delivered += 1
        return self._frame_map(listener, mm, sequence, timestamp)

    def _frame_map(self, listener: SyncMultiFrameListener, mm: NDArray[np.float32], sequence: int, timestamp: int) -> FrameMap:
        frames: dict[FrameType, Frame] = {}
        wanted = listener.frame_types
        for kind in (FrameType.Depth, FrameType.Ir, FrameType.Color):
            if not wanted & kind or (kind == FrameType.Color and not self.streams[0]):
                continue
            data = listener._buffer(kind)
            if kind == FrameType.Color:
                w, h = COLOR_WIDTH, COLOR_HEIGHT
                data[:] = 128
            else:
                w, h = WIDTH, HEIGHT
                view = data.view(np.float32)
                view[:] = mm.ravel() if kind == FrameType.Depth else np.where(mm.ravel() > 0, 1500.0, 0.0)
            frame = Frame(data, kind, w, h)
            frame.sequence, frame.timestamp = sequence, timestamp
            frame.exposure, frame.gain, frame.gamma = 10.0, 1.0, 1.0
            frames[kind] = frame
        return FrameMap(frames)


class _Freenect2:
    """The library context: enumerates and opens the fake devices on the bus."""

    _fake: FakeFreenect2

    def enumerateDevices(self) -> int:
        self._fake.enumerated_at.append(self._fake.clock())
        return len(self._fake.visible_serials())

    def getDeviceSerialNumber(self, idx: int) -> bytes:
        serials = self._fake.visible_serials()
        return serials[idx].encode() if 0 <= idx < len(serials) else b""

    def getDefaultDeviceSerialNumber(self) -> bytes:
        return self.getDeviceSerialNumber(0)

    def openDevice(self, name: int | str | bytes, pipeline: PacketPipeline | None = None) -> Freenect2Device | None:
        """The device by index or serial, or None (libfreenect2's NULL) when it is absent or will not open."""
        if pipeline is not None and not isinstance(pipeline, PacketPipeline):
            raise TypeError("Argument 'pipeline' has incorrect type (expected PacketPipeline)")
        serials = self._fake.visible_serials()
        if isinstance(name, bool) or not isinstance(name, (int, str, bytes)):
            raise ValueError("device name must be of str, bytes or integer type")  # as the binding does
        if isinstance(name, int):
            serial = serials[name] if 0 <= name < len(serials) else None
        else:
            text = name.decode() if isinstance(name, bytes) else name
            serial = text if text in serials else None
        if serial is None or self._fake._take("open_failures"):
            return None
        device = Freenect2Device(self._fake, serial, pipeline.name if pipeline is not None else self._fake.default_pipeline())
        self._fake.devices.append(device)
        return device

    def openDefaultDevice(self, pipeline: PacketPipeline | None = None) -> Freenect2Device | None:
        return self.openDevice(0, pipeline)


# --- The configurable fake -----------------------------------------------------------------------


class FakeFreenect2:
    """What the fake binding pretends: devices, pipelines, frame content and timing, and injected faults.

    ``source(sequence, t)`` renders each frame in millimetres (``t`` is the frame's time on ``clock``), the
    right way round: the fake mirrors it, as libfreenect2 does, unless ``mirror=False``. The default is
    person.pcd as a Kinect v2 sees it. ``step=True`` makes every wait return the next frame at
    once; otherwise frames come at 30 Hz (15 Hz after :meth:`set_dark`) on ``clock``, waited for with
    ``sleep``: the wall clock's, or a virtual clock's in tests of a driver's thread.
    Fault hooks may be called from any thread.
    """

    def __init__(
        self,
        *,
        serials: tuple[str, ...] | list[str] = (DEFAULT_SERIAL,),
        source: DepthSource | None = None,
        step: bool = False,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        pipelines: Mapping[str, str] | None = None,
        ir_params: Mapping[str, float] | None = None,
        seed: int = 0,
        mirror: bool = True,
    ) -> None:
        self.serials = list(serials)
        self.source = source
        self.step = step
        self.clock = clock
        self.sleep = sleep
        self.pipelines = {**DEFAULT_PIPELINES, **(pipelines or {})}
        for name, state in self.pipelines.items():
            if name not in PIPELINE_CLASSES or state not in ("ok", "absent", "fail"):
                raise ValueError(f"pipeline {name!r}: {state!r} (names: {', '.join(PIPELINE_CLASSES)}; states: ok, absent, fail)")
        self.ir_params = {**DEVICE_IR_PARAMS, **(ir_params or {})}
        self.seed = seed
        self.mirror = mirror
        self.dark = False
        self.devices: list[Freenect2Device] = []
        self.enumerated_at: list[float] = []
        """When (on ``clock``) the bus was listed: every attempt of a driver to open a device starts so."""
        self.logger_level: LoggerLevel | None = LoggerLevel.Info
        self._lock = threading.Lock()
        self._unplugged: set[str] = set()
        self._faults: dict[str, Any] = {"timeouts": 0, "drop": 0, "repeat": 0, "open_failures": 0, "invalid": []}
        self.module = self._build_module()

    @property
    def period(self) -> float:
        return 1.0 / (15.0 if self.dark else 30.0)

    def render(self, sequence: int, t: float) -> NDArray[np.float32]:
        if self.source is None:
            self.source = person_source(PERSON_PCD)
        return self.source(sequence, t)

    def visible_serials(self) -> list[str]:
        with self._lock:
            return [s for s in self.serials if s not in self._unplugged]

    def default_pipeline(self) -> str:
        """What libfreenect2 would pick without an explicit pipeline: the first of gl, cuda, cl, cpu compiled in."""
        return next((n for n in ("gl", "cuda", "cl", "cpu") if self.pipelines[n] == "ok"), "cpu")

    # Fault hooks.

    def time_out(self, n: int = 1) -> None:
        """The next ``n`` waits return None after their full timeout."""
        self._add("timeouts", n)

    def drop_frames(self, n: int = 1) -> None:
        """The next ``n`` frames are produced but never delivered: a gap of ``n`` in the sequence numbers."""
        self._add("drop", n)

    def repeat_frames(self, n: int = 1) -> None:
        """The next ``n`` waits deliver the previous frame again (same sequence and timestamp)."""
        self._add("repeat", n)

    def fail_open(self, n: int = 1) -> None:
        """The next ``n`` openDevice calls return None, as a device another program holds does."""
        self._add("open_failures", n)

    def invalid_burst(self, frames: int = 1, fraction: float = 0.3, value: float = 0.0) -> None:
        """In the next ``frames`` frames, about ``fraction`` of the pixels read ``value`` (0 or NaN: no data)."""
        with self._lock:
            self._faults["invalid"].extend([(fraction, value)] * frames)

    def unplug(self, serial: str | None = None) -> None:
        """The device leaves the bus: open devices get only timeouts, and enumeration no longer lists it."""
        with self._lock:
            self._unplugged.update([serial] if serial else self.serials)
            for device in self.devices:
                device.dead = device.dead or device.serial in self._unplugged

    def replug(self, serial: str | None = None) -> None:
        """The device is back on the bus; it must be opened again to stream."""
        with self._lock:
            self._unplugged.difference_update([serial] if serial else self.serials)

    def set_dark(self, dark: bool = True) -> None:
        """The sensor switches to 15 Hz (timestamps +533 per frame), as in a dark scene; False goes back."""
        self.dark = dark

    def _add(self, kind: str, n: int) -> None:
        with self._lock:
            self._faults[kind] += n

    def _take(self, kind: str) -> Any:
        """Consume one pending fault of this kind: a truthy value if there was one."""
        with self._lock:
            pending = self._faults[kind]
            if kind == "invalid":
                return pending.pop(0) if pending else None
            if pending > 0:
                self._faults[kind] = pending - 1
                return True
            return False

    def _set_logger(self, logger: _Logger | None = None) -> None:
        self.logger_level = None if logger is None else logger.level()

    def _build_module(self) -> types.ModuleType:
        mod = types.ModuleType(MODULE_NAME, "pfd's fake pylibfreenect2: the binding's names over an emulated Kinect v2")
        names: dict[str, Any] = {
            "__version__": "0.1.4",
            "FrameType": FrameType,
            "LoggerLevel": LoggerLevel,
            "Frame": Frame,
            "FrameMap": FrameMap,
            "SyncMultiFrameListener": SyncMultiFrameListener,
            "Freenect2Device": Freenect2Device,
            "Freenect2": type("Freenect2", (_Freenect2,), {"_fake": self}),
            "IrCameraParams": IrCameraParams,
            "ColorCameraParams": ColorCameraParams,
            "PacketPipeline": PacketPipeline,
            "createConsoleLogger": _Logger,
            "createConsoleLoggerWithDefaultLevel": lambda: _Logger(LoggerLevel.Info),
            "getGlobalLogger": lambda: _Logger(self.logger_level or LoggerLevel.NONE),
            "setGlobalLogger": self._set_logger,
        }
        for short, cls_name in PIPELINE_CLASSES.items():
            state = self.pipelines[short]
            if state == "ok":
                names[cls_name] = type(cls_name, (PacketPipeline,), {"name": short})
            elif state == "fail":
                names[cls_name] = type(cls_name, (_FailingPipeline,), {"name": short, "error": PIPELINE_FAILURES[short]})
        for key, value in names.items():
            setattr(mod, key, value)
        return mod


_MISSING = object()


@contextmanager
def installed(fake: FakeFreenect2 | None = None) -> Iterator[FakeFreenect2]:
    """Make ``import pylibfreenect2`` give the fake's module inside the block; whatever was there comes back after."""
    fake = fake if fake is not None else FakeFreenect2()
    saved = sys.modules.get(MODULE_NAME, _MISSING)
    sys.modules[MODULE_NAME] = fake.module
    try:
        yield fake
    finally:
        if saved is _MISSING:
            sys.modules.pop(MODULE_NAME, None)
        else:
            sys.modules[MODULE_NAME] = saved  # type: ignore[assignment]
