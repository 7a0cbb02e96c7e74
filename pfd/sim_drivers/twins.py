"""In-process twins of the robot's devices over a simulated :class:`~pfd.sim_drivers.world.World`.

They implement the same interfaces as the real drivers, so the pipeline runs unchanged against the
simulation. :class:`SimBench` owns the world's clock: it steps the physics and has the laser and the camera
take readings at their own rates, each stamped with the simulated time at which it was taken.
"""

from __future__ import annotations

import math

from pfd.config import PfdConfig, RobotConfig
from pfd.core.readings import BaseLimits, BaseStatus, DepthFrame, LaserScan, Odometry, PanState
from pfd.drivers.interfaces import DepthCamera, LaserScanner, MobileBase, PanUnit
from pfd.sim_drivers.world import World

SIM_BATTERY_V = 25.0
"""Battery voltage the simulated base reports (a charged robuLAB10 pack)."""

_EPS = 1e-9


class SimPanUnit(PanUnit):
    """The pan axis of the world; always homed."""

    def __init__(self, world: World) -> None:
        self._world = world
        self._parking = False

    def state(self) -> PanState:
        return PanState(self._world.t, self._world.pan_angle, self._world.pan_rate, homed=True)

    def command_rate(self, rate: float) -> None:
        self._parking = False
        self._world.command_pan_rate(rate)

    def home(self) -> None:
        self._world.reset_pan()

    def park(self) -> None:
        self._parking = True
        self._world.command_pan_angle(0.0)

    async def stop(self) -> None:
        """Halt the axis, unless it is on its way to park (then it finishes parking and holds)."""
        if not self._parking:
            self._world.command_pan_rate(0.0)


class SimLaserScanner(LaserScanner):
    """The S300 of the world; holds the scan taken at the latest :meth:`capture`."""

    def __init__(self, world: World) -> None:
        self._world = world
        self._latest: LaserScan | None = None

    def capture(self) -> LaserScan:
        """Take a scan now."""
        self._latest = self._world.scan()
        return self._latest

    def latest(self) -> LaserScan | None:
        return self._latest


class SimDepthCamera(DepthCamera):
    """The Kinect v2 of the world, rendering every ``stride``-th pixel; holds the frame of the latest capture."""

    def __init__(self, world: World, stride: int) -> None:
        self._world = world
        self.stride = stride
        self._latest: DepthFrame | None = None

    def capture(self) -> DepthFrame:
        """Render a frame now."""
        self._latest = self._world.depth_frame(self.stride)
        return self._latest

    def latest(self) -> DepthFrame | None:
        return self._latest


class SimMobileBase(MobileBase):
    """The robot base of the world: always enabled, no e-stop, a charged battery."""

    def __init__(self, world: World, robot: RobotConfig) -> None:
        self._world = world
        self._limits = BaseLimits(robot.max_v, robot.max_omega, robot.max_accel, robot.max_alpha, track_width=robot.width)

    def command(self, v: float, omega: float) -> None:
        self._world.command_base(v, omega)

    def odometry(self) -> Odometry:
        return self._world.odometry()

    def status(self) -> BaseStatus:
        return BaseStatus(self._world.t, enabled=True, estop=False, battery_v=SIM_BATTERY_V)

    def limits(self) -> BaseLimits:
        return self._limits

    async def stop(self) -> None:
        self._world.command_base(0.0, 0.0)


class SimBench:
    """A world and the four twins over it, advanced together on the simulated clock.

    Scans are taken at t = n / laser_rate_hz and frames at t = n / camera_rate_hz (n = 0, 1, ...); the world
    is stepped exactly to each of those instants, so readings carry exact times and frames are rendered only
    when one is due.
    """

    def __init__(self, world: World, cfg: PfdConfig, render_stride: int | None = None) -> None:
        self.world = world
        self.cfg = cfg
        self.pan = SimPanUnit(world)
        self.laser = SimLaserScanner(world)
        self.camera = SimDepthCamera(world, cfg.sim.render_stride if render_stride is None else render_stride)
        self.base = SimMobileBase(world, cfg.robot)
        # Readings fall at n / rate on the world's clock, the first at or after the world's start.
        self._scans = math.ceil(world.t * cfg.sim.laser_rate_hz - _EPS)
        self._frames = math.ceil(world.t * cfg.sim.camera_rate_hz - _EPS)

    @property
    def t(self) -> float:
        """Simulated time (s)."""
        return self.world.t

    def advance(self, dt: float) -> None:
        """Advance the simulation by ``dt`` seconds, taking every scan and frame that falls due on the way."""
        target = self.world.t + dt
        sim = self.cfg.sim
        while True:
            scan_at = self._scans / sim.laser_rate_hz
            frame_at = self._frames / sim.camera_rate_hz
            t_next = min(scan_at, frame_at)
            if t_next > target + _EPS:
                break
            self.world.step(max(t_next - self.world.t, 0.0))
            if math.isclose(scan_at, t_next, abs_tol=_EPS):
                self.laser.capture()
                self._scans += 1
            if math.isclose(frame_at, t_next, abs_tol=_EPS):
                self.camera.capture()
                self._frames += 1
        self.world.step(max(target - self.world.t, 0.0))
