"""`pfd diag biclops`: version, sample time, position, link quality and command rate of a Biclops unit."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from pfd.config import PfdConfig
from pfd.drivers.biclops import Biclops
from pfd.drivers.sleeper import WALL, Sleeper
from pfd.errors import NotHomedError

CYCLES = 50
"""Pan-rate command + position read cycles timed by the diagnostic."""
SWEEP_DEG = 30.0
"""The sweep test turns the pan axis this far each way and back to 0."""
SWEEP_SPEED_DEG = 60.0


def diagnose_biclops(
    cfg: PfdConfig,
    *,
    home: bool = False,
    sweep: bool = False,
    clock: Callable[[], float] = time.monotonic,
    sleeper: Sleeper = WALL,
) -> dict[str, Any]:
    """Connect to the unit described by ``cfg.biclops`` and exercise it; raises a DeviceError on failure.

    Durations and rates are on ``clock`` (an emulated unit's virtual clock: the emulated link's own rate).
    """
    b = cfg.biclops
    report: dict[str, Any] = {"ok": False, "port": b.port, "baud": b.power_on_baud}
    with Biclops(b, cfg.pan, clock=clock, sleeper=sleeper) as unit:
        report["baud"] = unit.link.baud
        assert unit.version is not None and unit.sample_time_s is not None  # set by open()
        report["version"] = str(unit.version)
        report["sample_time_us"] = round(unit.sample_time_s * 1e6, 1)
        report["estop"] = unit.read_user_io().estop
        if not all(unit.homed):
            unit.configure()  # leaves the motors off; a homed unit keeps its state
        if home:
            started = clock()
            unit.home()
            report["homing_s"] = round(clock() - started, 2)
        homed = all(unit.homed)
        report["homed"] = dict(zip(("pan", "tilt"), unit.homed))
        report["events"] = {axis: hex(int(status.events)) for axis, status in unit.read_status().items()}
        if homed:
            unit.enable()
        started = clock()
        for _ in range(CYCLES):
            if homed:
                unit.set_velocity(0.0)  # holds the axis where it is
            else:
                unit.read_status()  # motion needs a homed unit: time reads only
            unit.read_position()
        report["cycle_test"] = "pan-rate command + position read" if homed else "status + position read (not homed: add --home)"
        report["cycles_per_s"] = round(CYCLES / (clock() - started), 1)
        if sweep:
            if not homed:
                raise NotHomedError("the sweep moves the pan axis, which needs a homed unit: add --home")
            report["sweep_max_error_deg"] = round(_sweep(unit), 2)
            unit.halt()
        sample = unit.read_position()
        report["pan_deg"] = round(math.degrees(sample.pan), 3)
        report["tilt_deg"] = round(math.degrees(sample.tilt), 3)
        stats = unit.link.stats
        report["link"] = {
            "transactions": stats.transactions,
            "retries": stats.retries,
            "resyncs": stats.resyncs,
            "timeouts": stats.timeouts,
            "checksum_errors": stats.checksum_errors,
        }
    report["ok"] = True
    return report


def _sweep(unit: Biclops) -> float:
    """Move to -SWEEP, +SWEEP and back to 0; the largest distance from each target once there (deg)."""
    speed = math.radians(SWEEP_SPEED_DEG)
    worst = 0.0
    for target_deg in (-SWEEP_DEG, SWEEP_DEG, 0.0):
        unit.move_to(math.radians(target_deg), 0.0, speed=speed, wait=True, timeout=10.0)
        worst = max(worst, abs(math.degrees(unit.read_position().pan) - target_deg))
    return worst
