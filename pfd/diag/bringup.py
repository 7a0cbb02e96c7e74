"""`pfd diag bringup`: the first run on the real robot, one sign at a time, with the wheels off the ground.

Every frame convention pfd relies on can be wrong on a new robot without any test noticing: a scanner
mounted upside down, a pan motor wired the other way, the Kinect's mirrored images, a base whose turn
sign differs. Each step here is one command that moves or reads one device and says what to look for;
a wrong sign is named with the key that fixes it. Nothing is written.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from pfd.config import PfdConfig
from pfd.drivers.biclops import Biclops
from pfd.drivers.robulab import RobulabBase
from pfd.drivers.sick_s300 import S300Laser
from pfd.drivers.sleeper import WALL, Sleeper

PAN_TEST_DEG = 10.0
BASE_TEST_OMEGA = 0.3
"""rad/s: a slow turn in place, for the wheels off the ground."""
BASE_TEST_S = 1.5
LASER_NEAR_M = 2.0
"""The object held beside the robot is the nearest return within this range."""


@dataclass(frozen=True)
class Step:
    name: str
    title: str
    setup: str
    look_for: str


STEPS = (
    Step("laser", "Laser orientation", "Hold a box or stand 0.5-1.5 m from the robot's left side, nothing else that near.",
         "The nearest return is on the left (a positive angle). If it reads right, set s300.inverted = true."),
    Step("pan", "Pan sign", "Nothing near the camera's mast; the unit is homed (or homes now: it moves).",
         "The camera turns 10 deg to the robot's left (counter-clockwise seen from above) and the unit reads +10 deg. "
         "If it turns right, flip biclops.pan_sign."),
    Step("kinect", "Kinect mirroring", "Stand 1-2 m in front of the camera, half a metre to its left, nobody nearer.",
         "The nearest blob is on the left (a positive bearing). If it reads right, the images are mirrored: check kinect.mirrored."),
    Step("base", "Base turn sign", "THE WHEELS OFF THE GROUND. The base is commanded a slow left turn in place for 1.5 s.",
         "The wheels turn as for a left turn (the right wheel forward, the left backward) and the odometry reports a "
         "positive turn rate. If not, flip robulab.omega_sign."),
    Step("estop", "E-stop", "Press the base's e-stop, run this step, release the e-stop, run it again.",
         "Pressed, the base reports the e-stop and is not enabled; released, it is enabled again."),
)  # fmt: skip
BY_NAME = {s.name: s for s in STEPS}


def checklist() -> list[dict[str, str]]:
    """The steps in order, each with its command."""
    return [{"step": s.name, "title": s.title, "command": f"pfd diag bringup {s.name}", "setup": s.setup, "look_for": s.look_for} for s in STEPS]


def run_step(
    name: str, cfg: PfdConfig, *, clock: Callable[[], float] = time.monotonic, sleeper: Sleeper = WALL
) -> dict[str, Any]:
    """Run one step against the configured device; the report says what was measured and what it means.

    ``clock`` and ``sleeper`` are the pan unit's (an emulated unit's virtual clock).
    """
    step = BY_NAME[name]
    pan = partial(_pan, clock=clock, sleeper=sleeper)
    steps: dict[str, Callable[[PfdConfig], dict[str, Any]]] = {"laser": _laser, "pan": pan, "kinect": _kinect, "base": _base, "estop": _estop}
    measured = steps[name](cfg)
    return {"step": name, "title": step.title, "setup": step.setup, "look_for": step.look_for, **measured}


def _side(angle: float) -> str:
    return "left" if angle > 0 else "right"


def _laser(cfg: PfdConfig) -> dict[str, Any]:
    """The nearest return of a few scans, by its angle (REP-103: positive to the left)."""
    with S300Laser(cfg.s300) as laser:
        scans = [laser.read(cfg.s300.timeout_s) for _ in range(5)]
    ranges = np.vstack([np.where(np.isfinite(s.ranges_m), s.ranges_m, np.inf) for s in scans]).min(axis=0)
    i = int(np.argmin(ranges))
    if not math.isfinite(ranges[i]) or ranges[i] > LASER_NEAR_M:
        return {"ok": False, "verdict": f"nothing within {LASER_NEAR_M:g} m: hold something beside the robot"}
    angle = float(scans[-1].angles[i])
    return {"ok": angle > 0, "nearest_m": round(float(ranges[i]), 3), "angle_deg": round(math.degrees(angle), 1), "verdict": _side(angle)}


def _pan(cfg: PfdConfig, *, clock: Callable[[], float], sleeper: Sleeper) -> dict[str, Any]:
    """Move the pan to +10 deg and back; the unit's own reading says which way it went."""
    with Biclops(cfg.biclops, cfg.pan, clock=clock, sleeper=sleeper) as unit:
        unit.prepare()
        unit.move_to(math.radians(PAN_TEST_DEG), 0.0, wait=True, timeout=5.0)
        angle = unit.read_position().pan
        unit.move_to(0.0, 0.0, wait=True, timeout=5.0)
    ok = abs(math.degrees(angle) - PAN_TEST_DEG) < 1.0
    return {"ok": ok, "commanded_deg": PAN_TEST_DEG, "read_deg": round(math.degrees(angle), 2), "verdict": _side(angle) + " (read back)"}


def _kinect(cfg: PfdConfig) -> dict[str, Any]:
    from pfd.diag.kinect import diagnose_kinect

    report = diagnose_kinect(cfg, frames=5)
    blob = report.get("nearest_blob")
    if blob is None:
        return {"ok": False, "verdict": "no blob within 2 m in front of the camera: stand closer"}
    return {"ok": blob["bearing_deg"] > 0, "bearing_deg": blob["bearing_deg"], "depth_m": blob["depth"],
            "verdict": report["nearest_blob_side"]}  # fmt: skip


def _base(cfg: PfdConfig) -> dict[str, Any]:
    return asyncio.run(_base_turn(cfg))


async def _base_turn(cfg: PfdConfig) -> dict[str, Any]:
    async with RobulabBase(cfg) as base:
        rates = []
        end = time.monotonic() + BASE_TEST_S
        while time.monotonic() < end:
            base.command(0.0, BASE_TEST_OMEGA)
            odom = base.odometry()
            if odom is not None:
                rates.append(odom.omega)
            await asyncio.sleep(0.05)
        base.command(0.0, 0.0)
        await asyncio.sleep(0.2)
    turned = max(rates, key=abs) if rates else 0.0
    return {"ok": turned > 0.5 * BASE_TEST_OMEGA, "commanded_omega": BASE_TEST_OMEGA, "odometry_omega_max": round(turned, 3),
            "verdict": "left" if turned > 0 else "right" if turned < 0 else "no turn: is the base enabled?"}  # fmt: skip


def _estop(cfg: PfdConfig) -> dict[str, Any]:
    return asyncio.run(_estop_state(cfg))


async def _estop_state(cfg: PfdConfig) -> dict[str, Any]:
    async with RobulabBase(cfg) as base:
        base.command(0.0, 0.0)
        await asyncio.sleep(0.3)
        status = base.status()
    pressed = status.estop
    return {"ok": pressed != status.enabled, "estop": pressed, "enabled": status.enabled,
            "verdict": "e-stop pressed: the base refuses motion" if pressed and not status.enabled else
            "e-stop released: the base is enabled" if not pressed and status.enabled else
            "the e-stop and the drive's state disagree: check the base before driving"}  # fmt: skip
