"""The Kinect v2 emulator for `pfd diag kinect --emulate`: the fake libfreenect2 binding, showing the world.

Frames are rendered from a world simulation (the built-in short course by default: the robot at its start,
the person walking away in front of it), at the sensor's full 512 x 424, through the same binding calls a
real Kinect answers, so the real driver code runs against it.
"""

from __future__ import annotations

import contextlib

import numpy as np
from numpy.typing import NDArray

from pfd.config import PfdConfig
from pfd.sim_drivers.course import Course, load_course
from pfd.sim_drivers.fake_pylibfreenect2 import FakeFreenect2, installed
from pfd.sim_drivers.world import World

FRAME_PERIOD_S = 1.0 / 30.0


class WorldCameraEmulator:
    """Installs the fake binding while started; each frame is the world one sensor period later."""

    def __init__(self, cfg: PfdConfig, course: str | Course = "short", seed: int = 0) -> None:
        self.world = World(load_course(course) if isinstance(course, str) else course, cfg, seed)
        self.fake = FakeFreenect2(source=self._render)
        self._binding = contextlib.ExitStack()

    def _render(self, sequence: int, t: float) -> NDArray[np.float32]:
        self.world.step(FRAME_PERIOD_S)
        depth = self.world.depth_frame(stride=1).depth_m
        return np.nan_to_num(depth * 1000.0, nan=0.0).astype(np.float32)

    def start(self) -> None:
        self._binding.enter_context(installed(self.fake))

    def stop(self) -> None:
        self._binding.close()


def world_camera_emulator(cfg: PfdConfig) -> WorldCameraEmulator:
    """The emulator `pfd diag kinect --emulate` starts (not yet started)."""
    return WorldCameraEmulator(cfg)
