"""Where the Kinect camera's frames come from: a Kinect v2 through pylibfreenect2, or recorded files.

A source opens (raising a typed error that says what to check), then hands out one frame per ``wait`` in
float32 metres with NaN where there is no data, and closes. It blocks; :class:`~pfd.drivers.kinect.KinectCamera`
calls it from its worker thread, never from the control loop.

pylibfreenect2 is imported only when a Kinect v2 is opened, because it has no wheels and needs
libfreenect2 built from source (docs/kinect.md). Its ``asarray()`` is a view of the listener's buffer,
which the library reuses after ``release()``; the conversion to metres makes a new array before the release.

libfreenect2 delivers every image mirrored, left and right swapped (OpenKinect/libfreenect2 issue #172;
ROS's iai_kinect2 flips each one), with camera parameters for the mirrored image. Unflipped, a person on
the camera's left would be placed on its right and pan control would turn away from them. With
``kinect.mirrored`` (the default) the source flips the columns back and mirrors the intrinsics, so its
frames are in the camera's own view, as every other source's are. Replays are recordings of such frames.
"""

from __future__ import annotations

import importlib
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from pfd.config import KinectConfig
from pfd.core.readings import KINECT_V1_REGISTERED, KINECT_V2_DEPTH, CameraIntrinsics
from pfd.errors import (
    ConfigError,
    DataFormatError,
    DeviceConnectionError,
    DeviceInitError,
)
from pfd.formats.depth_files import depth_to_metres, read_npy_depth, replay_files
from pfd.formats.pcd import depth_frame_from_pcd, read_pcd
from pfd.log import get_logger

log = get_logger("kinect")

BINDING = "pylibfreenect2"
PIPELINES = {"cuda": "CudaPacketPipeline", "cl": "OpenCLPacketPipeline", "gl": "OpenGLPacketPipeline", "cpu": "CpuPacketPipeline"}
"""libfreenect2's short pipeline names (as in LIBFREENECT2_PIPELINE) and the binding's classes."""
AUTO_ORDER = ("cuda", "cl", "gl", "cpu")
"""What ``pipeline = "auto"`` tries, fastest first; gl only when there is a display (it needs one)."""
REPLAY_CACHE_FRAMES = 300
"""Replays of at most this many files keep them decoded; longer ones decode each file when it is due."""


class KinectDependencyError(DeviceInitError, ImportError):
    """pylibfreenect2, or the libfreenect2 library it loads, cannot be imported; the message says how to fix it."""


class KinectPipelineError(DeviceInitError):
    """No requested depth pipeline is compiled into libfreenect2, or the ones that are failed to start."""


class KinectNotFoundError(DeviceConnectionError):
    """libfreenect2 sees no Kinect v2 (or not the configured serial)."""


class KinectDisconnectedError(DeviceConnectionError):
    """Frames had been flowing and stopped: the camera is being reopened."""


# --- Conversions and choices ----------------------------------------------------------------------


def intrinsics_from_ir(params: Any, width: int = 512, height: int = 424) -> CameraIntrinsics | None:
    """libfreenect2's IR camera parameters as intrinsics with its +0.5 pixel centre; None if they are unset (zeros)."""
    fx, fy, cx, cy = (float(getattr(params, k)) for k in ("fx", "fy", "cx", "cy"))
    if not (math.isfinite(fx + fy + cx + cy) and fx > 0 and fy > 0):
        return None
    return CameraIntrinsics(width, height, fx, fy, cx, cy, pixel_offset=0.5)


def pipeline_order(choice: str, *, display: bool, env: str = "") -> tuple[str, ...]:
    """Pipelines to try in turn: the configured one, else LIBFREENECT2_PIPELINE's, else the automatic order."""
    if choice != "auto":
        return (choice,)
    if env in PIPELINES:
        return (env,)
    return tuple(name for name in AUTO_ORDER if name != "gl" or display)


def binding_error(exc: ImportError) -> KinectDependencyError:
    """The failed import of pylibfreenect2 as one line saying what to install or set."""
    text = str(exc)
    if "libfreenect2.so" in text or "shared object" in text:
        hint = (
            f"pylibfreenect2 is installed but cannot load libfreenect2 ({text}); add libfreenect2's lib folder to "
            "LD_LIBRARY_PATH, e.g. export LD_LIBRARY_PATH=$HOME/freenect2/lib (see docs/kinect.md)"
        )
    elif exc.name == "pkg_resources":
        hint = (
            "pylibfreenect2 imports pkg_resources, which the installed setuptools no longer provides; install a "
            "setuptools that still has it, or patch pylibfreenect2/__init__.py to use importlib.metadata (see docs/kinect.md)"
        )
    elif exc.name == BINDING:
        hint = (
            'pylibfreenect2 is not installed: build libfreenect2 v0.2.1 from source, then pip install "pfd[kinect]" '
            '(see docs/kinect.md); or set kinect.backend = "replay" to play recorded frames'
        )
    else:
        hint = (
            f"pylibfreenect2 is installed but does not import ({text}); rebuild it in this environment, against "
            "this Python and numpy (see docs/kinect.md)"
        )
    return KinectDependencyError(hint)


def import_binding() -> ModuleType:
    """pylibfreenect2, imported on first use; a KinectDependencyError says how to install it."""
    try:
        return importlib.import_module(BINDING)
    except ImportError as exc:
        raise binding_error(exc) from exc


def make_pipeline(lib: ModuleType, choice: str, *, display: bool, env: str = "") -> tuple[str, Any]:
    """Construct the first usable pipeline of :func:`pipeline_order`: (short name, pipeline object)."""
    order = pipeline_order(choice, display=display, env=env)
    problems = []
    for name in order:
        cls = getattr(lib, PIPELINES[name], None)
        if cls is None:
            problems.append(f"{name} is not compiled into libfreenect2")
            continue
        try:
            return name, cls()
        except Exception as exc:  # the binding raises whatever the C++ side threw
            problems.append(f"{name} failed to start ({exc})")
    compiled = ", ".join(n for n in AUTO_ORDER if hasattr(lib, PIPELINES[n])) or "none"
    headless = "; OpenGL needs a display, so on a headless robot use cl, cuda or cpu" if "gl" in order else ""
    key = "the LIBFREENECT2_PIPELINE environment variable" if choice == "auto" and env in PIPELINES else "kinect.pipeline"
    raise KinectPipelineError(
        f"no usable libfreenect2 depth pipeline: {'; '.join(problems)}{headless}; compiled in: {compiled} (check {key})"
    )


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _text(value: bytes | str) -> str:
    return value.decode(errors="replace") if isinstance(value, bytes) else str(value)


# --- Frame sources ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class RawFrame:
    """One frame from a source: depth in metres (NaN = no data), its sequence number, its device timestamp."""

    depth_m: NDArray[np.float32]
    sequence: int
    ticks: int | None


class EndOfReplay(Exception):
    """The last replayed frame has been delivered and the replay does not loop."""


class FrameSource(Protocol):
    """What the camera's worker needs from a backend; ``wait`` returns None when no frame came in time."""

    intrinsics: CameraIntrinsics
    pipeline: str
    serial: str

    def open(self) -> None: ...

    def wait(self, timeout: float) -> RawFrame | None: ...

    def close(self) -> None: ...


_NOT_FOUND_HINT = (
    "is it plugged into a USB 3 port (an Intel or NEC controller; ASMedia ones do not work) with its own power "
    "supply on, and may this user open it (install libfreenect2's udev rules, then replug)? `pfd diag kinect` "
    "lists the Kinects on the USB bus"
)


class Kinect2Source:
    """A Kinect v2 through pylibfreenect2: depth stream only, in the configured pipeline."""

    def __init__(self, cfg: KinectConfig) -> None:
        self.cfg = cfg
        self.intrinsics = KINECT_V2_DEPTH
        self.pipeline = ""
        self.serial = cfg.serial
        self._context: Any = None  # the Freenect2 object owns the device: keep it alive with it
        self._device: Any = None
        self._listener: Any = None

    def open(self) -> None:
        lib = import_binding()
        lib.setGlobalLogger(lib.createConsoleLogger(lib.LoggerLevel.Warning))  # libfreenect2 chats on stderr
        context = lib.Freenect2()
        serials = [_text(context.getDeviceSerialNumber(i)) for i in range(context.enumerateDevices())]
        if not serials:
            raise KinectNotFoundError(f"libfreenect2 finds no Kinect v2; {_NOT_FOUND_HINT}")
        if self.cfg.serial and self.cfg.serial not in serials:
            raise KinectNotFoundError(
                f"no Kinect v2 with serial {self.cfg.serial} (found {', '.join(serials)}); check kinect.serial"
            )
        serial = self.cfg.serial or serials[0]
        name, pipeline = make_pipeline(lib, self.cfg.pipeline, display=_has_display(), env=os.environ.get("LIBFREENECT2_PIPELINE", ""))
        try:
            device = context.openDevice(serial.encode(), pipeline=pipeline)
        except Exception as exc:
            raise DeviceConnectionError(f"libfreenect2 cannot open the Kinect v2 {serial} ({exc}); {_NOT_FOUND_HINT}") from exc
        if device is None:
            raise DeviceConnectionError(
                f"libfreenect2 found the Kinect v2 {serial} but cannot open it; is another program using it "
                f"(Protonect, a ROS driver)? LIBUSB_ERROR_ACCESS in its log means the udev rules are missing; {_NOT_FOUND_HINT}"
            )
        listener = lib.SyncMultiFrameListener(lib.FrameType.Depth)
        try:
            device.setIrAndDepthFrameListener(listener)
            device.startStreams(rgb=False, depth=True)
            params = device.getIrCameraParams()  # read from the device: valid only once it has started
        except Exception as exc:
            _close_device(device)
            raise DeviceInitError(f"the Kinect v2 {serial} opened but its depth stream did not start ({exc}); replug it") from exc
        self._context, self._device, self._listener = context, device, listener
        self.serial, self.pipeline = serial, name
        intrinsics = intrinsics_from_ir(params)
        distortion = {k: float(getattr(params, k)) for k in ("k1", "k2", "k3", "p1", "p2")}
        if intrinsics is None:
            log.warning("kinect_intrinsics_missing", serial=serial, note="the device reported none; using the offline defaults")
            intrinsics = KINECT_V2_DEPTH.mirrored()  # the defaults are for the image the right way round
        else:
            log.debug(  # every (re)open; `pfd diag kinect` shows them
                "kinect_intrinsics", serial=serial, fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx, cy=intrinsics.cy, **distortion
            )
        self.intrinsics = intrinsics.mirrored() if self.cfg.mirrored else intrinsics

    def wait(self, timeout: float) -> RawFrame | None:
        frames = self._listener.waitForNewFrame(milliseconds=max(1, round(timeout * 1000)))
        if frames is None:
            return None
        try:
            depth = frames["depth"]
            # The conversion writes a new array: the view from asarray() is reused once released.
            image = depth.asarray(np.float32)
            image = image[:, ::-1] if self.cfg.mirrored else image
            return RawFrame(depth_to_metres(image), int(depth.sequence), int(depth.timestamp))
        finally:
            self._listener.release(frames)

    def close(self) -> None:
        device, self._device, self._listener, self._context = self._device, None, None, None
        if device is not None:
            _close_device(device)


def _close_device(device: Any) -> None:
    for step in (device.stop, device.close):
        try:
            step()
        except Exception as exc:  # a vanished device may fail to stop; it is released anyway
            log.debug("kinect_close_step_failed", step=step.__name__, error=str(exc))


class ReplaySource:
    """Recorded depth played at a fixed rate: .pcd captures, .npy images in metres, or one .pcd file."""

    def __init__(self, cfg: KinectConfig, clock: Callable[[], float], sleep: Callable[[float], bool]) -> None:
        self.cfg = cfg
        self.intrinsics = KINECT_V2_DEPTH
        self.pipeline = ""
        self.serial = ""
        self._clock = clock
        self._sleep = sleep  # returns True when interrupted (the driver is closing)
        self._files: list[Path] = []
        self._kind = ""
        self._cache: dict[int, NDArray[np.float32]] = {}
        self._index = 0
        self._sequence = 0
        self._due = 0.0
        self._reported: set[Path] = set()

    def open(self) -> None:
        self._files, self._kind, intrinsics = replay_files(self.cfg.replay_path)
        if intrinsics is None:  # PCD captures without intrinsics.json: known sizes only
            cloud = read_pcd(self._files[0])
            sizes = {(640, 480): KINECT_V1_REGISTERED, (512, 424): KINECT_V2_DEPTH}
            intrinsics = sizes.get((cloud.width, cloud.height))
            if intrinsics is None:
                raise ConfigError(
                    "<config>", "kinect.replay_path", f"{self._files[0]} is {cloud.width}x{cloud.height}; put an intrinsics.json next to it"
                )
        self.intrinsics = intrinsics
        self._load(0)  # a bad first file stops the start, not the replay
        self._index = 0
        self._due = self._clock()

    def wait(self, timeout: float) -> RawFrame | None:
        """The next file's frame when it is due (the replay keeps its own schedule, so it never times out)."""
        delay = self._due - self._clock()
        if delay > 0 and self._sleep(delay):
            return None
        for _ in range(len(self._files)):
            if self._index >= len(self._files):
                if not self.cfg.replay_loop:
                    raise EndOfReplay
                self._index = 0
            index, self._index = self._index, self._index + 1
            try:
                depth = self._load(index)
            except (DataFormatError, OSError, ValueError) as exc:
                if self._files[index] not in self._reported:
                    self._reported.add(self._files[index])
                    log.warning("kinect_replay_file_skipped", file=str(self._files[index]), error=str(exc))
                continue
            self._due = max(self._due + 1.0 / self.cfg.replay_rate_hz, self._clock())  # late: no burst to catch up
            self._sequence += 1
            return RawFrame(depth, self._sequence, None)
        raise KinectDisconnectedError(f"no file of the replay {self.cfg.replay_path} can be read any more (kinect.replay_path)")

    def close(self) -> None:
        self._cache.clear()

    def _load(self, index: int) -> NDArray[np.float32]:
        if index in self._cache:
            return self._cache[index]
        path = self._files[index]
        if self._kind == "pcd":
            depth = depth_frame_from_pcd(read_pcd(path), self.intrinsics).depth_m
        else:
            depth = read_npy_depth(path, self.intrinsics)
        depth.setflags(write=False)
        if len(self._files) <= REPLAY_CACHE_FRAMES:
            self._cache[index] = depth
        return depth


