"""The all-emulated bench: the daemon with every real driver, against emulators tied to one world.

The world and the device emulators run in a process of their own (:mod:`pfd.evaluation.emulated_world`);
this process holds what runs on the robot: the Biclops and S300 drivers on their pseudo-terminals, the
robuLAB10 driver on UDP, the Kinect driver on the camera emulator (the fake libfreenect2 binding, fed
with the frames the world renders), the pipeline and the loop. Both processes read the host's monotonic
clock from the same origin, so readings from either side carry comparable times.

The world starts once the devices are up (connected, baud switched, pan homed), so the person does not
walk off while the pan unit is still homing. Faults of :mod:`pfd.evaluation.faults` are injected with
:meth:`EmulatedBench.inject`: the emulators' ones in the world process, the camera's in this one.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import itertools
import multiprocessing
import resource
import threading
import time

import numpy as np

from pfd.config import PfdConfig, with_overrides
from pfd.daemon.devices import robot_devices
from pfd.daemon.loop import Devices, ScaledClock
from pfd.errors import DeviceError
from pfd.evaluation.emulated_world import Endpoints, run_world
from pfd.evaluation.faults import BaseCommand, Fault, FaultEpisode, FrameSilence
from pfd.evaluation.trials import TrialResult
from pfd.pipeline import TickOutputs
from pfd.sim_drivers.course import Course
from pfd.sim_drivers.fake_pylibfreenect2 import FakeFreenect2, installed

WORLD_START_TIMEOUT_S = 30.0
"""The world process has this long to bring its emulators up."""
SENSOR_SHAPE = (424, 512)
"""The Kinect v2 depth image; the world renders every decimation-th pixel of it."""
FRAME_WAIT_S = 0.25
"""The camera emulator waits this long for the world's next frame before it delivers an empty one."""
FAST_HOMING = {"pan_home_speed_deg": 180.0, "pan_home_accel_deg": 2000.0, "tilt_home_speed_deg": 120.0, "tilt_home_accel_deg": 2000.0}
"""Biclops homing profiles quicker than the vendor's (the same search), for bench runs that should spend
their time following rather than homing."""
REPLY_TIMEOUT_S = 2.0
"""The world process answers a question on its control pipe within this long."""


class FrameFeed:
    """Receives what the world process sends: rendered frames (newest kept), reports on the faults it was
    given (filled into their :class:`FaultEpisode`), answers about the base, and the run's result."""

    def __init__(self, conn: multiprocessing.connection.Connection) -> None:
        self._conn = conn
        self._cond = threading.Condition()
        self._frame: tuple[float, int, np.ndarray] | None = None
        self.result: TrialResult | None = None
        self.done = threading.Event()
        self.episodes: dict[int, FaultEpisode] = {}
        self._base: list[BaseCommand] | None = None
        self._thread = threading.Thread(target=self._run, name="pfd-frame-feed", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while True:
                message = self._conn.recv()
                if message[0] == "frame":
                    _, t, sequence, decimation, depth_m = message
                    with self._cond:
                        self._frame = (t, sequence, _sensor_image_mm(depth_m, decimation))
                        self._cond.notify_all()
                elif message[0] == "fault":
                    _, key, what, t = message
                    setattr(self.episodes[key], f"{what}_at", t)
                elif message[0] == "base":
                    with self._cond:
                        self._base = message[1]
                        self._cond.notify_all()
                elif message[0] == "done":
                    self.result = message[1]
                    self.done.set()
        except (EOFError, OSError):
            self.done.set()

    def base_reply(self, timeout: float) -> list[BaseCommand] | None:
        """The world's next answer about the base (taken: each answers one question)."""
        with self._cond:
            self._cond.wait_for(lambda: self._base is not None, timeout)
            reply, self._base = self._base, None
        return reply

    def next_frame(self, after: int, timeout: float) -> tuple[float, int, np.ndarray] | None:
        """The newest frame with a sequence above ``after``, waiting at most ``timeout`` s for one."""
        with self._cond:
            self._cond.wait_for(lambda: self._frame is not None and self._frame[1] > after, timeout)
            frame = self._frame
        return frame if frame is not None and frame[1] > after else None


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)  # this process only: the world's is a child
    return usage.ru_utime + usage.ru_stime


def _sensor_image_mm(depth_m: np.ndarray, decimation: int) -> np.ndarray:
    """The full-resolution image in millimetres (0 = no data) from every decimation-th pixel."""
    full = np.repeat(np.repeat(depth_m, decimation, axis=0), decimation, axis=1)[: SENSOR_SHAPE[0], : SENSOR_SHAPE[1]]
    return np.nan_to_num(full * 1000.0, nan=0.0).astype(np.float32)


class EmulatedWorld:
    """The world process with its emulators, and where the drivers find them (:meth:`config`)."""

    def __init__(self, course: Course, cfg: PfdConfig, seed: int, origin: float) -> None:
        """``origin``: the host monotonic time at which the daemon's loop clock reads 0."""
        self._origin = origin
        self._keys = itertools.count()
        ctx = multiprocessing.get_context("spawn")
        self._data, world_data = ctx.Pipe(duplex=False)
        world_control, self._control = ctx.Pipe(duplex=False)
        self._process = ctx.Process(
            target=run_world, args=(course, cfg, seed, origin, world_control, world_data), name="pfd-world", daemon=True
        )
        self._world_ends = (world_control, world_data)
        self.endpoints: Endpoints | None = None
        self.feed: FrameFeed | None = None

    async def start(self) -> Endpoints:
        """Start the process; return once its emulators listen."""
        self._process.start()
        for end in self._world_ends:
            end.close()
        if not await asyncio.to_thread(self._data.poll, WORLD_START_TIMEOUT_S):
            raise DeviceError(f"the emulated world did not come up within {WORLD_START_TIMEOUT_S:.0f} s")
        self.endpoints = self._data.recv()
        self.feed = FrameFeed(self._data)
        return self.endpoints

    def config(self, cfg: PfdConfig) -> PfdConfig:
        """``cfg`` with the Biclops, S300 and robuLAB10 sections pointing at this world's emulators."""
        ends = self.endpoints
        if ends is None:
            raise RuntimeError("the emulated world is not started")
        host, port = ends.robulab
        return with_overrides(
            cfg,
            biclops={"port": ends.biclops_port, "pan_counts_per_rev": ends.pan_counts_per_rev, "tilt_counts_per_rev": ends.tilt_counts_per_rev},
            s300={"port": ends.s300_port},
            robulab={"host": host, "port": port, "local_host": "127.0.0.1", "local_port": 0},
        )

    def go(self) -> None:
        """The daemon's devices are up: the person may start walking."""
        self._control.send("start")

    def inject(self, fault: Fault) -> FaultEpisode:
        """Have the world apply ``fault`` to its emulators now; the episode fills in as the world reports."""
        if self.feed is None:
            raise RuntimeError("the emulated world is not started")
        if not fault.kind.in_world:
            raise ValueError(f"{fault.name} acts in the daemon's process: inject it on the bench")
        episode = FaultEpisode(next(self._keys), fault, time.monotonic() - self._origin)
        self.feed.episodes[episode.key] = episode
        self._control.send(("fault", episode.key, fault))
        return episode

    async def base_commands(self, after: float) -> list[BaseCommand]:
        """The base emulator's drive targets from loop time ``after`` on (the one then in force first)."""
        if self.feed is None:
            raise RuntimeError("the emulated world is not started")
        self._control.send(("base", after))
        reply = await asyncio.to_thread(self.feed.base_reply, REPLY_TIMEOUT_S)
        if reply is None:
            raise DeviceError(f"the emulated world did not say what its base was told within {REPLY_TIMEOUT_S:.0f} s")
        return reply

    async def stop(self) -> None:
        if self._process.is_alive():
            try:
                self._control.send("stop")
            except OSError:
                pass
            await asyncio.to_thread(self._process.join, 10.0)
        if self._process.is_alive():
            self._process.kill()


class EmulatedBench:
    """The daemon's devices: the four real drivers, against the emulators of a world in its own process."""

    def __init__(self, course: Course, cfg: PfdConfig, seed: int) -> None:
        self.course, self.seed = course, seed
        self.clock = ScaledClock(1.0)
        self.world = EmulatedWorld(course, cfg, seed, time.monotonic() - self.clock.now())
        self.cfg = cfg
        self._devices: Devices | None = None
        self._binding = contextlib.ExitStack()
        self._last_frame = -1
        self._silence = FrameSilence(self.clock.now)
        self._keys = itertools.count(-1, -1)  # the camera's episodes; the world numbers its own from 0
        self.walking_at = float("inf")
        """Loop time at which the person starts walking (after :meth:`start`)."""
        self._cpu_mark: tuple[float, float] | None = None
        self.cpu_fraction: float | None = None
        """CPU time of this (the daemon's) process over wall time, from the world's start to :meth:`stop`."""

    @property
    def feed(self) -> FrameFeed | None:
        return self.world.feed

    @property
    def devices(self) -> Devices:
        """The daemon's four devices (after :meth:`start`)."""
        if self._devices is None:
            raise RuntimeError("the emulated bench is not started")
        return self._devices

    async def start(self) -> None:
        """Start the world process and its emulators, bring the real drivers up, then start the world."""
        await self.world.start()
        self.cfg = with_overrides(self.world.config(self.cfg), kinect={"backend": "kinect2"})
        # The camera emulator: the fake libfreenect2 binding, one frame per frame the world renders.
        fake = self._binding.enter_context(installed(FakeFreenect2(source=self._world_frame, step=True)))
        self._silence.install(fake)
        devices = robot_devices(self.cfg, clock=self.clock.now)
        for device in devices.all():
            await device.start()
        self._devices = devices
        self.world.go()
        self.walking_at = self.clock.now() + self.course.person.start_after
        self._cpu_mark = (_cpu_seconds(), time.monotonic())

    def inject(self, fault: Fault) -> FaultEpisode:
        """Apply ``fault`` now: in the world process, or (the camera's) to this process's camera emulator."""
        if fault.kind.in_world:
            return self.world.inject(fault)
        start, end = self._silence.begin(fault.duration_s)
        return FaultEpisode(next(self._keys), fault, start, start, end)

    def _world_frame(self, sequence: int, t: float) -> np.ndarray:
        assert self.feed is not None
        frame = self.feed.next_frame(self._last_frame, FRAME_WAIT_S)
        if frame is None:
            return np.zeros(SENSOR_SHAPE, np.float32)
        self._last_frame = frame[1]
        return frame[2]

    def running(self, out: TickOutputs) -> bool:
        """After each tick: False once the world says the run is over."""
        return self.feed is not None and not self.feed.done.is_set()

    def result(self, loss_events: int, stalls: int) -> TrialResult | None:
        """The run's metrics from the world's ground truth, with the daemon's loss-of-track and stall counts."""
        if self.feed is None or self.feed.result is None:
            return None
        return dataclasses.replace(self.feed.result, loss_of_track_events=loss_events, stalls=stalls)

    async def stop(self) -> None:
        """Stop the drivers (they leave the devices safe), then the world and its emulators."""
        if self._cpu_mark is not None:
            cpu, wall = self._cpu_mark
            self.cpu_fraction = (_cpu_seconds() - cpu) / max(time.monotonic() - wall, 1e-9)
            self._cpu_mark = None
        if self._devices is not None:
            for device in reversed(self._devices.all()):
                await device.stop()
        await self.world.stop()
        self._binding.close()
