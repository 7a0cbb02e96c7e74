"""The world side of the all-emulated bench: one simulation and every device emulator, in a process of its own.

The daemon's process then holds only what runs on the robot (the real drivers, the pipeline, the loop),
so its CPU use is the daemon's. This process owns the world and steps it in real time; the Biclops and
S300 emulators (pseudo-terminals) and the robuLAB10 emulator (UDP on 127.0.0.1) are tied to it: the base
emulator drives the world's robot, the pan axis turns the world's camera, the scanner streams the world's
scans. Depth frames rendered by the world go to the daemon's process over a pipe, for the camera
emulator there.

Two pipes: on ``data`` this process sends :class:`Endpoints` once its emulators listen, then
``("frame", t, sequence, decimation, depth_m)`` for each rendered frame, ``("fault", key, "applied" |
"ended", t)`` as it begins and ends each injected fault, ``("base", [BaseCommand, ...])`` when asked, and
``("done", TrialResult)`` when the run is over; on ``control`` it receives ``"start"`` (the daemon's
devices are up), ``("fault", key, Fault)`` (apply it to the emulators now), ``("base", t)`` (the base
emulator's drive targets from loop time t on) and ``"stop"``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np

from pfd.config import PfdConfig
from pfd.evaluation.faults import CommandWatch, WorldFaults
from pfd.evaluation.trials import TrialRecorder
from pfd.geometry import Pose2D
from pfd.sim_drivers.biclops_emulator import (
    BiclopsEmulatorCore,
    BiclopsEmulatorOptions,
    PtyBiclopsEmulator,
)
from pfd.sim_drivers.course import Course
from pfd.sim_drivers.robulab_emulator import (
    DriveProperties,
    PureEmulatorCore,
    UdpPureEmulator,
)
from pfd.sim_drivers.s300_emulator import PtyS300Emulator, words_from_ranges
from pfd.sim_drivers.twins import SimBench
from pfd.sim_drivers.world import S300_ANGLES, World

STEP_S = 0.005
"""The world is brought to the clock this often (s)."""
EMULATED_COUNTS_PER_REV = 12000
"""Encoder resolution the emulated Biclops has when the configuration leaves it unset."""
PAN_START_SPREAD_DEG = 40.0
"""The emulated pan unit powers on somewhere within +/- this angle of its home (seeded)."""


@dataclass(frozen=True)
class Endpoints:
    """Where the daemon finds the emulated devices."""

    biclops_port: str
    s300_port: str
    robulab: tuple[str, int]
    pan_counts_per_rev: int
    tilt_counts_per_rev: int


def biclops_emulator(
    cfg: PfdConfig,
    *,
    clock: Callable[[], float] = time.monotonic,
    seed: int = 0,
    start_angle_deg: tuple[float, float] = (0.0, 0.0),
) -> PtyBiclopsEmulator:
    """An emulated unit built as ``cfg.biclops`` describes the real one, on a pty (not started)."""
    return PtyBiclopsEmulator(biclops_core(cfg, seed=seed, start_angle_deg=start_angle_deg), clock=clock)


def biclops_core(cfg: PfdConfig, *, seed: int = 0, start_angle_deg: tuple[float, float] = (0.0, 0.0)) -> BiclopsEmulatorCore:
    """The emulated unit (sans-IO) built as ``cfg.biclops`` describes the real one."""
    b = cfg.biclops
    pan_counts = b.pan_counts_per_rev or EMULATED_COUNTS_PER_REV
    options = BiclopsEmulatorOptions(
        power_on_baud=b.power_on_baud,
        counts_per_rev=(pan_counts, b.tilt_counts_per_rev or pan_counts),
        start_angle_deg=start_angle_deg,
        home_width_counts=(b.pan_home_width_counts, b.tilt_home_width_counts),
        home_active_low=(b.pan_home_active_low, b.tilt_home_active_low),
        hard_stop_deg=(b.pan_hard_limit_deg, b.tilt_hard_limit_deg),
        seed=seed,
    )
    return BiclopsEmulatorCore(options)


def drive_properties(cfg: PfdConfig) -> DriveProperties:
    """What the emulated base reports as its limits: the robot the configuration describes."""
    r = cfg.robot
    return DriveProperties(
        max_v=r.max_v, min_v=-r.max_v, max_omega=r.max_omega, min_omega=-r.max_omega,
        accel=r.max_accel, decel=r.max_accel, alpha=r.max_alpha, alpha_decel=r.max_alpha, width=r.width,
    )  # fmt: skip


class WorldRobot:
    """The emulated base's robot model: the world's own robot (before the world starts, at rest at its start).

    ``watch`` notes when the drive's target changes (the emulator sets it on every 10 ms cycle).
    """

    def __init__(self, course: Course, watch: CommandWatch) -> None:
        self.world: World | None = None
        self.commanded = (0.0, 0.0)
        self.watch = watch
        self._start = course.robot_pose
        self._offset = Pose2D(0.0, 0.0, 0.0)  # reported pose = offset composed with the world's odometry

    def attach(self, world: World) -> None:
        self.world = world
        world.command_base(*self.commanded)

    def command(self, v: float, omega: float) -> None:
        self.commanded = (float(v), float(omega))
        self.watch.update(*self.commanded)
        if self.world is not None:
            self.world.command_base(v, omega)

    def step(self, dt: float) -> None:
        """The world is stepped by its owner, not by the base emulator."""

    def twist(self) -> tuple[float, float]:
        if self.world is None:
            return 0.0, 0.0
        odom = self.world.odometry()
        return odom.v, odom.omega

    def _odometry(self) -> Pose2D:
        return self._start if self.world is None else self.world.odometry().pose

    def pose(self) -> tuple[float, float, float]:
        p = self._offset.compose(self._odometry())
        return p.x, p.y, p.theta

    def set_pose(self, x: float, y: float, theta: float) -> None:
        self._offset = Pose2D(x, y, theta).compose(self._odometry().inverse())


def run_world(course: Course, cfg: PfdConfig, seed: int, origin: float, control: Connection, data: Connection) -> None:
    """The world process: emulators up, wait for the daemon, then run the course in real time."""
    clock = lambda: time.monotonic() - origin  # noqa: E731 - the daemon's process uses the same origin
    sim: SimBench | None = None
    no_return = words_from_ranges(np.full(len(S300_ANGLES), np.inf))

    def scene(scan_number: int, t: float) -> np.ndarray:
        scan = sim.laser.latest() if sim is not None else None
        return no_return if scan is None else words_from_ranges(scan.ranges)

    rng = np.random.default_rng(seed)
    start = (float(rng.uniform(-PAN_START_SPREAD_DEG, PAN_START_SPREAD_DEG)), float(rng.uniform(-10.0, 10.0)))
    pan = biclops_emulator(cfg, clock=clock, seed=seed, start_angle_deg=start)
    laser = PtyS300Emulator(scene, baud=cfg.s300.baud, clock=clock, seed=seed)
    robot = WorldRobot(course, CommandWatch(clock))
    base = UdpPureEmulator(PureEmulatorCore(props=drive_properties(cfg), model=robot), clock=clock)
    emulators = (pan, laser, base)
    faults = WorldFaults(pan, laser, base)
    for emulator in emulators:
        emulator.start()
    try:
        counts = pan.core.options.counts_per_rev
        data.send(Endpoints(pan.port, laser.port, base.address, counts[0], counts[1]))
        if control.recv() != "start":
            return
        world = World(course, cfg, seed, t0=clock())
        sim = SimBench(world, cfg)
        robot.attach(world)
        recorder = TrialRecorder(course, cfg, world, seed, lambda: 0)
        sign = cfg.biclops.pan_sign
        frame_seq = -1
        done = False
        next_step = clock()
        while _serve_control(control, data, faults, robot, clock):
            now = clock()
            for key in faults.end_due(now):
                data.send(("fault", key, "ended", now))
            with pan.lock:
                angle, rate = pan.core.axis_angle(0), pan.core.axis_rate(0)
            world.set_pan_state(sign * angle, sign * rate)
            sim.advance(max(0.0, clock() - sim.t))
            frame = sim.camera.latest()
            if frame is not None and frame.sequence != frame_seq:
                frame_seq = frame.sequence
                data.send(("frame", frame.t, frame.sequence, frame.decimation, frame.depth_m))
            if not done and not recorder.record(robot.commanded[0]):
                done = True
                data.send(("done", recorder.result()))
            next_step += STEP_S
            time.sleep(max(0.0, next_step - clock()))
            next_step = max(next_step, clock() - STEP_S)  # late: do not try to catch up in a burst
    finally:
        for emulator in reversed(emulators):
            emulator.stop()
        data.close()


def _serve_control(control: Connection, data: Connection, faults: WorldFaults, robot: WorldRobot, clock: Callable[[], float]) -> bool:
    """Handle what the daemon's process sent since the last step; False once it says stop (or is gone)."""
    try:
        while control.poll():
            message = control.recv()
            if isinstance(message, tuple) and message[0] == "base":
                data.send(("base", robot.watch.since(message[1])))
            elif isinstance(message, tuple) and message[0] == "fault":
                _, key, fault = message
                now = clock()
                faults.apply(key, fault, now)
                data.send(("fault", key, "applied", now))
            else:
                return False
    except (EOFError, OSError):
        return False
    return True
