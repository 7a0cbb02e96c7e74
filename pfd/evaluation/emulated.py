"""The simulated bench with the real serial drivers: what runs on the robot, minus the hardware.

The Biclops and S300 drivers talk to their emulators over pseudo-terminals, byte for byte as they would
talk to the devices; the emulators are tied to one world simulation running on the loop's clock (the
pan unit's axis turns the world's camera, the scanner streams the world's scans). The camera and the base
are the in-process twins until their own drivers and emulators exist.

The world starts once the devices are up (connected, baud switched, pan homed), so the person does not
walk off while the pan unit is still homing.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from pfd.config import PfdConfig, with_overrides
from pfd.daemon.loop import Devices, ScaledClock
from pfd.drivers.biclops_pan_unit import BiclopsPanUnit
from pfd.drivers.sick_s300 import S300LaserScanner
from pfd.sim_drivers.biclops_emulator import (
    BiclopsEmulatorCore,
    BiclopsEmulatorOptions,
    PtyBiclopsEmulator,
)
from pfd.sim_drivers.course import Course
from pfd.sim_drivers.s300_emulator import PtyS300Emulator, words_from_ranges
from pfd.sim_drivers.twins import SimBench
from pfd.sim_drivers.world import S300_ANGLES, World

EMULATED_COUNTS_PER_REV = 12000
"""Encoder resolution the emulated unit has when the configuration leaves it unset."""
PAN_START_SPREAD_DEG = 40.0
"""The emulated pan unit powers on somewhere within +/- this angle of its home (seeded)."""


def biclops_emulator(
    cfg: PfdConfig,
    *,
    clock: Callable[[], float] = time.monotonic,
    seed: int = 0,
    start_angle_deg: tuple[float, float] = (0.0, 0.0),
) -> PtyBiclopsEmulator:
    """An emulated unit built as ``cfg.biclops`` describes the real one (not started)."""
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
    return PtyBiclopsEmulator(BiclopsEmulatorCore(options), clock=clock)


class EmulatedBench:
    """One world, the Biclops and S300 emulators tied to it, the real drivers on their pseudo-terminals."""

    def __init__(self, course: Course, cfg: PfdConfig, seed: int, clock: ScaledClock | None = None) -> None:
        self.course = course
        self.seed = seed
        self.clock = clock if clock is not None else ScaledClock(1.0)
        rng = np.random.default_rng(seed)
        spread = PAN_START_SPREAD_DEG
        start = (float(rng.uniform(-spread, spread)), float(rng.uniform(-spread, spread) / 4))
        self.pan_emulator = biclops_emulator(cfg, clock=self.clock.now, seed=seed, start_angle_deg=start)
        pan_counts, tilt_counts = self.pan_emulator.core.options.counts_per_rev
        self.laser_emulator = PtyS300Emulator(self._scene, baud=cfg.s300.baud, clock=self.clock.now, seed=seed)
        self.cfg = with_overrides(
            cfg,
            biclops={"port": self.pan_emulator.port, "pan_counts_per_rev": pan_counts, "tilt_counts_per_rev": tilt_counts},
            s300={"port": self.laser_emulator.port},
        )
        self.pan = BiclopsPanUnit(self.cfg, clock=self.clock.now)
        self.laser = S300LaserScanner(self.cfg, clock=self.clock.now)
        self.sim: SimBench | None = None
        self._no_return = words_from_ranges(np.full(len(S300_ANGLES), np.inf))

    @property
    def devices(self) -> Devices:
        """The daemon's four devices (after :meth:`start`)."""
        if self.sim is None:
            raise RuntimeError("the emulated bench is not started")
        return Devices(pan=self.pan, laser=self.laser, camera=self.sim.camera, base=self.sim.base)

    async def start(self) -> None:
        """Start the emulators, bring the real drivers up against them, then start the world."""
        self.pan_emulator.start()
        self.laser_emulator.start()
        await self.pan.start()
        await self.laser.start()
        self.sim = SimBench(World(self.course, self.cfg, self.seed, t0=self.clock.now()), self.cfg)

    async def stop(self) -> None:
        """Stop the drivers (they leave the devices safe), then the emulators."""
        await self.laser.stop()
        await self.pan.stop()
        self.laser_emulator.stop()
        self.pan_emulator.stop()

    def before_tick(self, t: float) -> None:
        """Bring the world to the loop's time, its camera turned to where the emulated pan axis is."""
        assert self.sim is not None
        emulator = self.pan_emulator
        with emulator.lock:
            angle, rate = emulator.core.axis_angle(0), emulator.core.axis_rate(0)
        sign = self.cfg.biclops.pan_sign  # the unit's counts turn the camera this way in the robot's frame
        self.sim.world.set_pan_state(sign * angle, sign * rate)
        self.sim.advance(t - self.sim.t)

    def _scene(self, scan_number: int, t: float) -> np.ndarray:
        """What the emulated scanner sees: the world's newest scan (nothing before the world starts)."""
        scan = self.sim.laser.latest() if self.sim is not None else None
        return self._no_return if scan is None else words_from_ranges(scan.ranges)
