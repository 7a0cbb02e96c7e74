"""`pfd diag robulab`: the Directory, limits, pose, statuses, round-trip time and stream rates of a robuLAB10.

The short test commands zero for a second and checks that the drive status keeps flowing and the base
stays still: it never moves the robot.
"""

from __future__ import annotations

import asyncio
import statistics
from dataclasses import asdict
from typing import Any

from pfd.config import PfdConfig
from pfd.drivers.pure import codec as pc
from pfd.drivers.robulab import RobulabBase

RTT_REQUESTS = 20
"""Pose GETs timed for the round-trip figure."""
RATE_WINDOW_S = 1.0
ZERO_TEST_S = 1.0
COMMAND_HZ = 30.0
"""The zero command is given at the daemon's loop rate, as the daemon would."""
STILL_V = 0.02
STILL_OMEGA = 0.05
"""Largest measured speeds (m/s, rad/s) that count as standing still during the zero test."""


def diagnose_robulab(cfg: PfdConfig) -> dict[str, Any]:
    """Connect to the base described by ``cfg.robulab`` and report on it; raises a DeviceError if it does not answer."""
    return asyncio.run(diagnose(RobulabBase(cfg)))


async def diagnose(base: RobulabBase) -> dict[str, Any]:
    """Start ``base``, report on it and stop it; the report's times are on the running loop's clock."""
    r = base.cfg.robulab
    report: dict[str, Any] = {"ok": False, "host": r.host, "port": r.port, "variant": r.variant}
    await base.start()
    try:
        assert base.services is not None and base.properties is not None  # set by start()
        report["services"] = _services(base.services)
        report["using"] = {
            name: {"instance": i, "found_by": base.services.found_by[name]}
            for name, i in base.services.instances.items()
        }
        report["properties"] = _rounded(base.properties._asdict())
        report["limits"] = _rounded(asdict(base.limits()))
        report["rtt_ms"], report["rtt_max_ms"] = await _round_trip(base)
        counts = {name: s["count"] for name, s in base.health()["streams"].items()}
        await asyncio.sleep(RATE_WINDOW_S)
        report["rates_hz"] = {
            name: round((s["count"] - counts[name]) / RATE_WINDOW_S, 1) for name, s in base.health()["streams"].items()
        }
        report["zero_test"] = await _zero_test(base)
        odom = base.odometry()
        report["pose"] = (
            None if odom is None else _rounded({"x": odom.pose.x, "y": odom.pose.y, "theta": odom.pose.theta})
        )
        report["drive_status"] = _drive_status(base)
        battery = base.battery()
        report["battery"] = None if battery is None else {"state": battery[0].name, "percent": battery[1]}
        status = base.status()
        report["status"] = {"enabled": status.enabled, "error": status.error}
        report["health"] = base.health()
    finally:
        await base.stop()
    report["ok"] = bool(report["zero_test"]["ok"]) and not report["status"]["error"]
    return report


def _services(services: pc.ServiceMap) -> list[dict[str, Any]]:
    return [
        {
            "instance": e.instance,
            "type": f"0x{e.type:04X}",
            "type_name": _type_name(e.type),
            "name": services.names.get(e.instance, ""),
        }
        for e in services.entries
    ]


def _type_name(code: int) -> str:
    try:
        return pc.ServiceType(code).name
    except ValueError:
        return "unknown"


async def _round_trip(base: RobulabBase) -> tuple[float, float]:
    """Median and largest time of a pose GET (retries included, as the driver lives with them)."""
    assert base.services is not None
    instance = base.services.instances["localization"]
    clock = asyncio.get_running_loop().time
    times = []
    for _ in range(RTT_REQUESTS):
        started = clock()
        await base.client.request(pc.Action.GET, instance)
        times.append(clock() - started)
    return round(statistics.median(times) * 1e3, 3), round(max(times) * 1e3, 3)


async def _zero_test(base: RobulabBase) -> dict[str, Any]:
    """Command zero for ZERO_TEST_S: the drive status must keep coming, Enabled, and the base stay still."""
    before = base.health()["streams"]["drive"]["count"]
    loop = asyncio.get_running_loop()
    end = loop.time() + ZERO_TEST_S
    fastest_v = fastest_omega = 0.0
    errors: set[str] = set()
    while loop.time() < end:
        base.command(0.0, 0.0)
        odom, status = base.odometry(), base.status()
        if odom is not None:
            fastest_v, fastest_omega = max(fastest_v, abs(odom.v)), max(fastest_omega, abs(odom.omega))
        if status.error:
            errors.add(status.error)
        await asyncio.sleep(1.0 / COMMAND_HZ)
    statuses = base.health()["streams"]["drive"]["count"] - before
    expected = ZERO_TEST_S / max(base.cfg.robulab.drive_period * pc.TICK_S, pc.TICK_S)
    enabled = base.status().enabled
    still = fastest_v <= STILL_V and fastest_omega <= STILL_OMEGA
    return {
        "ok": statuses >= expected / 2 and enabled and still and not errors,
        "seconds": ZERO_TEST_S,
        "drive_statuses": statuses,
        "enabled": enabled,
        "max_abs_v": round(fastest_v, 4),
        "max_abs_omega": round(fastest_omega, 4),
        "errors": sorted(errors),
    }


def _drive_status(base: RobulabBase) -> dict[str, Any] | None:
    status = base.drive_status()
    if status is None:
        return None
    return {
        "timestamp_ticks": status.timestamp,
        "state": None if status.state is None else status.state.name,
        **_rounded(
            {
                "target_v": status.target_v,
                "current_v": status.current_v,
                "target_omega": status.target_omega,
                "current_omega": status.current_omega,
            }
        ),
    }


def _rounded(values: dict[str, Any]) -> dict[str, Any]:
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in values.items()}
